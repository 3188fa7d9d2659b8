"""Fit a model's noise scales by gradient ascent on the particle filter's log-evidence.

The filter runs with the stop-gradient resampling estimator (Scibior & Wood 2021), whose gradient
of ``log Z_hat`` is unbiased and converges to the exact one (the Kalman filter's, in the
linear-Gaussian case) as N grows. Any learnable ``nn.Parameter`` of the model is fitted: make a
scale learnable with ``learnable=True`` in :mod:`torchpf.models`.

Example: learn the radar's noise from a recorded sequence::

    obs = RangeBearingObservation(0.2, 0.2, learnable=True)   # a wrong initial guess
    model = StateSpaceModel(prior, dynamics, obs)
    history = fit_noise(model, observations, controls, num_particles=256, iterations=200)
    obs.scale()  # close to the true (range, bearing) sigmas
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchpf.filter import ParticleFilter


def fit_noise(model: nn.Module, observations: Tensor, controls: Tensor | None = None, *,
              num_particles: int = 256, iterations: int = 200, lr: float = 0.05,
              resampling: str = "systematic", generator: torch.Generator | None = None,
              verbose: bool = False) -> list[float]:
    """Maximise the mean per-step log-evidence of ``observations [T, *B, Z]`` over the model's
    learnable parameters with Adam. Returns the per-iteration mean log-evidence per step.

    Raises ``ValueError`` if the model has no learnable parameter or the evidence becomes NaN.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("model has no learnable parameter: build its noise scales with learnable=True")
    if observations.dim() < 2:
        raise ValueError(f"observations must be [T, *B, Z], got shape {tuple(observations.shape)}")
    if iterations <= 0:
        raise ValueError(f"iterations must be positive, got {iterations!r}")
    pf = ParticleFilter(model, num_particles=num_particles, resampling=resampling, gradient="stop_gradient")
    opt = torch.optim.Adam(params, lr=lr)
    steps = observations.shape[0]
    history = []
    for it in range(iterations):
        opt.zero_grad()
        _, state = pf.run(observations, controls, generator=generator)
        objective = state.log_evidence.mean() / steps
        if not torch.isfinite(objective):
            raise ValueError(f"log-evidence became {objective.item()} at iteration {it}: the data are "
                             "impossible under the current parameters (check units and the prior)")
        (-objective).backward()
        opt.step()
        history.append(objective.item())
        if verbose and (it % max(1, iterations // 10) == 0 or it == iterations - 1):
            print(f"fit {it + 1}/{iterations}: log-evidence per step {history[-1]:.4f}")
    if any(math.isnan(h) for h in history):
        raise ValueError("NaN in the fitting history")
    return history
