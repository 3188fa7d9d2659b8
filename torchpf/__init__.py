"""torchpf: batched, differentiable-friendly particle filters for TorchRL agents under sensor noise.

* :mod:`torchpf.models` - state-space models (prior, dynamics, observation likelihood).
* :mod:`torchpf.resampling` - systematic, stratified, multinomial, residual; ESS.
* :class:`ParticleFilter` - the batched bootstrap filter; :class:`KalmanFilter` - the exact reference.
* :func:`fit_noise` - fit noise scales by gradient ascent on the log-evidence; :class:`OnlineNoiseFit` - fit
  them online inside :class:`ParticleFilterTransform` (``fit_noise=``).
* :class:`ParticleFilterTransform`, :class:`KalmanFilterTransform` - TorchRL transforms;
  :func:`seed_filters` seeds every filter inside an env.
"""

from torchpf import models, resampling
from torchpf.filter import FilterState, ParticleFilter
from torchpf.fit import OnlineNoiseFit, fit_noise
from torchpf.kalman import KalmanFilter, KalmanState
from torchpf.resampling import effective_sample_size
from torchpf.transforms import KalmanFilterTransform, ParticleFilterTransform, seed_filters

__all__ = [
    "FilterState",
    "KalmanFilter",
    "KalmanFilterTransform",
    "KalmanState",
    "OnlineNoiseFit",
    "ParticleFilter",
    "ParticleFilterTransform",
    "effective_sample_size",
    "fit_noise",
    "models",
    "resampling",
    "seed_filters",
]
