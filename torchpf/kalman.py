"""The Kalman filter: the exact reference for linear-Gaussian models, and an extended Kalman
filter (EKF) for a nonlinear observation such as the range-bearing radar.

Same calling convention as :class:`torchpf.ParticleFilter` (``init``/``step``/``reset``/
``estimate``/``run``), batched over any leading shape, differentiable end to end (so its exact
log-evidence gradient is the oracle the particle filter's gradient is tested against).

The model must give ``prior.moments``, ``dynamics.jacobian``/``dynamics.covariance(control)`` and
``observation.jacobian`` (exact for the linear classes of :mod:`torchpf.models`);
``observation.residual`` wraps angle innovations. :func:`check_model` says, in one line, what a
model lacks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from torchpf.filter import failed_controls
from torchpf.models import AdditiveGaussianDynamics, GaussianObservation


class KalmanState(NamedTuple):
    """``mean [*B, D]``, ``cov [*B, D, D]``, ``log_evidence [*B]``, ``collapses [*B]`` (rows where an
    observation was not finite and the update was skipped)."""

    mean: Tensor
    cov: Tensor
    log_evidence: Tensor
    collapses: Tensor


_STUBS = (AdditiveGaussianDynamics.jacobian, GaussianObservation.jacobian)  # raise NotImplementedError


def _implements(obj, name: str) -> bool:
    method = getattr(type(obj), name, None)
    return callable(method) and method not in _STUBS


def check_model(model: nn.Module) -> None:
    """Raise ``ValueError`` (one line) when ``model`` lacks what the (extended) Kalman filter needs."""
    missing = [f"{part}.{name}()" for part, name in (("prior", "moments"), ("dynamics", "jacobian"),
                                                     ("dynamics", "covariance"), ("observation", "jacobian"),
                                                     ("observation", "covariance"))
               if not _implements(getattr(model, part, None), name)]
    if missing:
        raise ValueError(f"the Kalman filter cannot run {type(model).__name__}: it lacks {', '.join(missing)} "
                         "(a Gaussian prior and differentiable dynamics and sensor); use the particle filter")


class KalmanFilter(nn.Module):
    """Kalman filter (EKF where the observation is nonlinear) for a :class:`StateSpaceModel`.

    Args:
        model: the state-space model (see :func:`check_model` for what it must give).
        gate: a reading is used only when its innovation's Mahalanobis distance ``sqrt(r^T S^-1 r)`` is at
            most ``gate`` (a chi-square gate on ``r^T S^-1 r`` at ``gate^2``; the default 7 is a tail
            probability of ~3e-12 for one dimension); ``None``: no gate. A reading that fails it, or whose
            innovation or distance is not finite (NaN, inf, or so large it overflows), is skipped: the row keeps
            its predicted mean and covariance, adds nothing to its evidence and counts one collapse; where
            the prior is drawn around a reading (``prior.uses_observation``, as the car's per-radar model's
            is), a finite reading that fails the gate starts the row afresh from that prior instead.

    A control that is not finite keeps the row's mean and covariance and counts one collapse; a control of
    another floating dtype is cast to the state's (as the particle filter promotes). Raises ``ValueError`` at
    construction when the model cannot be Kalman-filtered (see :func:`check_model`).
    """

    def __init__(self, model: nn.Module, gate: float | None = 7.0):
        super().__init__()
        check_model(model)
        if gate is not None and (isinstance(gate, bool) or not isinstance(gate, (int, float))
                                 or not math.isfinite(gate) or gate <= 0):
            raise ValueError(f"gate must be a finite number > 0 (a Mahalanobis distance) or None, got {gate!r}")
        self.model = model
        self.gate = None if gate is None else float(gate)

    def init(self, batch_shape: Sequence[int] = (), observation: Tensor | None = None,
             generator: torch.Generator | None = None) -> KalmanState:
        """The prior of ``batch_shape`` rows, updated with ``observation`` if one is given."""
        batch_shape = torch.Size(batch_shape)
        mean, cov = self.model.prior.moments(batch_shape, observation=observation)
        state = KalmanState(mean, cov, mean.new_zeros(batch_shape),
                            torch.zeros(batch_shape, dtype=torch.long, device=mean.device))
        return state if observation is None else self.update(state, observation)

    def reset(self, state: KalmanState, mask: Tensor, observation: Tensor | None = None,
              generator: torch.Generator | None = None) -> KalmanState:
        """Re-initialise the rows where ``mask [*B]`` is True; other rows are unchanged."""
        batch_shape = state.log_evidence.shape
        if mask.numel() != batch_shape.numel():
            raise ValueError(f"reset mask must have shape {tuple(batch_shape)}, got {tuple(mask.shape)}")
        mask = mask.reshape(batch_shape)
        fresh = self.init(batch_shape, observation=observation)
        out = []
        for old, new in zip(state, fresh):
            m = mask.reshape(*batch_shape, *([1] * (old.dim() - len(batch_shape))))
            out.append(torch.where(m, new, old))
        return KalmanState(*out)

    def predict(self, state: KalmanState, control: Tensor | None = None) -> KalmanState:
        dyn = self.model.dynamics
        if isinstance(control, Tensor) and control.is_floating_point():
            control = control.to(state.mean.dtype)
        failed, control = failed_controls(control, state.log_evidence.shape)
        jac = dyn.jacobian(state.mean, control)
        mean = dyn.mean(state.mean, control)
        cov = jac @ state.cov @ jac.mT + dyn.covariance(control).to(mean)
        if failed is None:
            return state._replace(mean=mean, cov=cov)
        keep = failed.unsqueeze(-1)
        return KalmanState(torch.where(keep, state.mean, mean), torch.where(keep.unsqueeze(-1), state.cov, cov),
                           state.log_evidence, state.collapses + failed.long())

    def update(self, state: KalmanState, observation: Tensor) -> KalmanState:
        obs = self.model.observation
        z = observation.to(state.mean.dtype)
        if z.shape[:-1] != state.mean.shape[:-1]:
            raise ValueError(f"observation shape {tuple(z.shape)} does not match the filter's batch "
                             f"shape {tuple(state.mean.shape[:-1])}")
        h = obs.jacobian(state.mean)
        innov = obs.residual(z, obs.predict(state.mean))
        s = h @ state.cov @ h.mT + obs.covariance().to(z)
        chol = torch.linalg.cholesky(s)
        # K = P H^T S^-1
        gain = torch.cholesky_solve(h @ state.cov, chol).mT
        seen = torch.isfinite(innov).all(-1)
        innov_safe = torch.where(seen.unsqueeze(-1), innov, torch.zeros_like(innov))
        sol = torch.cholesky_solve(innov_safe.unsqueeze(-1), chol).squeeze(-1)
        distance2 = (innov_safe * sol).sum(-1)                   # r^T S^-1 r: chi-square with Z dof
        finite = seen & torch.isfinite(distance2)
        if self.gate is not None:
            finite = finite & (distance2 <= self.gate ** 2)
        innov_safe = torch.where(finite.unsqueeze(-1), innov_safe, torch.zeros_like(innov_safe))
        distance2 = torch.where(finite, distance2, torch.zeros_like(distance2))
        mean = state.mean + (gain @ innov_safe.unsqueeze(-1)).squeeze(-1)
        eye = torch.eye(mean.shape[-1], dtype=mean.dtype, device=mean.device)
        ikh = eye - gain @ h
        cov = ikh @ state.cov @ ikh.mT + gain @ obs.covariance().to(z) @ gain.mT  # Joseph form
        logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        ll = -0.5 * (distance2 + logdet + z.shape[-1] * math.log(2 * math.pi))
        m = finite.unsqueeze(-1)
        new = KalmanState(torch.where(m, mean, state.mean), torch.where(m.unsqueeze(-1), cov, state.cov),
                          state.log_evidence + torch.where(finite, ll, torch.zeros_like(ll)),
                          state.collapses + (~finite).long())
        prior = self.model.prior
        reseed = ~finite & torch.isfinite(z).all(-1)
        if getattr(prior, "uses_observation", False) and bool(reseed.any()):
            # as the particle filter does: a finite reading the prediction cannot explain starts the row afresh
            fresh_mean, fresh_cov = prior.moments(state.log_evidence.shape, observation=z)
            r = reseed.unsqueeze(-1)
            new = new._replace(mean=torch.where(r, fresh_mean.to(mean), new.mean),
                               cov=torch.where(r.unsqueeze(-1), fresh_cov.to(cov), new.cov))
        return new

    def step(self, state: KalmanState, observation: Tensor | None, control: Tensor | None = None,
             generator: torch.Generator | None = None) -> KalmanState:
        state = self.predict(state, control)
        return state if observation is None else self.update(state, observation)

    @staticmethod
    def estimate(state: KalmanState) -> Tensor:
        return state.mean

    @staticmethod
    def covariance(state: KalmanState) -> Tensor:
        return state.cov

    def run(self, observations: Tensor, controls: Tensor | None = None, generator=None,
            batch_shape: Sequence[int] | None = None):
        """Filter ``observations [T, *B, Z]``; returns ``(means [T, *B, D], final_state)``."""
        if batch_shape is None:
            batch_shape = observations.shape[1:-1]
        state = self.init(batch_shape, observation=observations[0])
        means = [state.mean]
        for t in range(1, observations.shape[0]):
            state = self.step(state, observations[t], None if controls is None else controls[t])
            means.append(state.mean)
        return torch.stack(means), state
