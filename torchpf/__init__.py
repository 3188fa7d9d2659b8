"""torchpf: batched, differentiable-friendly particle filters for TorchRL agents under sensor noise.

* :mod:`torchpf.models` - state-space models (prior, dynamics, observation likelihood).
* :mod:`torchpf.resampling` - systematic, stratified, multinomial, residual; ESS.
* :class:`ParticleFilter` - the batched bootstrap filter; :class:`KalmanFilter` - the exact reference.
* :func:`fit_noise` - fit noise scales by gradient ascent on the log-evidence; :class:`OnlineNoiseFit` - fit
  them online inside :class:`ParticleFilterTransform` (``fit_noise=``).
* :class:`ParticleFilterTransform`, :class:`KalmanFilterTransform` - TorchRL transforms;
  :func:`seed_filters` seeds every filter inside an env.
* :class:`BlockGenerators` (:mod:`torchpf.rng`) - a generator per block of rows: independent runs share
  one batch and each draws what it draws alone.
"""

from torchpf import models, resampling, rng
from torchpf.filter import FilterState, ParticleFilter
from torchpf.fit import OnlineNoiseFit, fit_noise
from torchpf.kalman import KalmanFilter, KalmanState
from torchpf.resampling import effective_sample_size
from torchpf.rng import BlockGenerators
from torchpf.transforms import KalmanFilterTransform, ParticleFilterTransform, seed_filters

__all__ = [
    "BlockGenerators",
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
    "rng",
    "seed_filters",
]
