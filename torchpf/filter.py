"""The batched bootstrap (SIR) particle filter (paper Sec. "Particle filter"; SPEC "torchpf").

One :meth:`ParticleFilter.step` per time step, for every row of any batch shape at once:

1. resample the rows whose ESS fell below ``ess_threshold * N`` at the end of the last step
   (adaptive, branch-free: a per-row mask selects resampled or kept particles);
2. predict: ``s' = f(s, u) + w`` (reparameterised);
3. weight: ``lw += log p(z | s')``, normalise with ``logsumexp``; the normaliser is the row's
   log-evidence increment ``log p(z_t | z_<t)``.

Resampling is done lazily at the start of the next step so that the state a step returns (and
its estimate, the weighted mean) comes from the weighted particles, before resampling noise.

Collapse: where every likelihood of a row is zero, NaN or inf (an outlier, a NaN reading), the
row keeps its predicted particles and previous weights, adds nothing to its evidence and counts
one collapse in ``state.collapses``; no NaN or inf ever reaches the outputs.

Gradients (``gradient=``): ``None`` detaches the weights at resampling; ``"stop_gradient"`` uses
the estimator of Scibior & Wood (2021), ``lw = -log N + lw[a] - stop_grad(lw[a])``, which leaves
the forward pass unchanged and gives unbiased gradients of the log-evidence; ``"soft"`` is soft
resampling (Karkus et al. 2018): draw from ``q = alpha w + (1 - alpha) / N`` and reweight by
``w / q``.

Example::

    >>> import torch
    >>> from torchpf import ParticleFilter
    >>> from torchpf.models import *
    >>> model = StateSpaceModel(GaussianPrior(torch.zeros(2), 1.0), LinearGaussianDynamics(2, 0.1),
    ...                         LinearGaussianObservation(2, 0.5))
    >>> pf = ParticleFilter(model, num_particles=256)
    >>> state = pf.init((8,))
    >>> state = pf.step(state, observation=torch.zeros(8, 2))
    >>> pf.estimate(state).shape
    torch.Size([8, 2])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from torchpf import resampling as _resampling

GRADIENT_MODES = (None, "stop_gradient", "soft")
_LOG_FLOOR = -80.0  # exp() below ~-88 in float32 hits denormals: a slow path, and weights of 0 anyway


class FilterState(NamedTuple):
    """The per-row state of a particle filter.

    ``particles [*B, N, D]``, normalised ``log_weights [*B, N]``, running ``log_evidence [*B]``
    (``log p(z_1..t)``), ``collapses [*B]`` (int64 count of steps where every likelihood failed).
    """

    particles: Tensor
    log_weights: Tensor
    log_evidence: Tensor
    collapses: Tensor


class ParticleFilter(nn.Module):
    """Bootstrap particle filter over ``[*B, N, D]`` particles with log-weights ``[*B, N]``.

    Args:
        model: a :class:`torchpf.models.StateSpaceModel` (or anything with its methods).
        num_particles: N, a positive int.
        resampling: one of ``"systematic"`` (default), ``"stratified"``, ``"multinomial"``, ``"residual"``.
        ess_threshold: resample a row when ``ESS < ess_threshold * N``; in ``[0, 1]`` (0: never).
        gradient: ``None``, ``"stop_gradient"`` or ``"soft"`` (see the module docstring).
        soft_alpha: the mixing weight of soft resampling, in ``(0, 1]``.
    """

    def __init__(self, model: nn.Module, num_particles: int = 500, resampling: str = "systematic",
                 ess_threshold: float = 0.5, gradient: str | None = None, soft_alpha: float = 0.5):
        super().__init__()
        if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles <= 0:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        if not isinstance(ess_threshold, (int, float)) or not 0.0 <= float(ess_threshold) <= 1.0:
            raise ValueError(f"ess_threshold must be in [0, 1], got {ess_threshold!r}")
        if gradient not in GRADIENT_MODES:
            raise ValueError(f"gradient must be one of {GRADIENT_MODES}, got {gradient!r}")
        if not 0.0 < float(soft_alpha) <= 1.0:
            raise ValueError(f"soft_alpha must be in (0, 1], got {soft_alpha!r}")
        self.model = model
        self.num_particles = num_particles
        self.resampling = resampling
        self._resample = _resampling.get(resampling)
        self.ess_threshold = float(ess_threshold)
        self.gradient = gradient
        self.soft_alpha = float(soft_alpha)

    # ------------------------------------------------------------------------------------------
    def init(self, batch_shape: Sequence[int] = (), observation: Tensor | None = None,
             generator: torch.Generator | None = None) -> FilterState:
        """A fresh state of ``batch_shape`` rows drawn from the prior; weighted by ``observation``
        (``[*B, Z]``, the reading at time 0) when one is given."""
        batch_shape = torch.Size(batch_shape)
        particles = self.model.sample_prior(batch_shape, self.num_particles, generator=generator,
                                            observation=observation)
        n = self.num_particles
        lw = particles.new_full((*batch_shape, n), -math.log(n))
        zeros = particles.new_zeros(batch_shape)
        state = FilterState(particles, lw, zeros, torch.zeros(batch_shape, dtype=torch.long,
                                                                   device=particles.device))
        if observation is not None:
            state = self.update(state, observation)
        return state

    def reset(self, state: FilterState, mask: Tensor, observation: Tensor | None = None,
              generator: torch.Generator | None = None) -> FilterState:
        """Re-initialise the rows where ``mask [*B]`` is True; every other row is left bit-identical.

        Prior draws are made for the masked rows only. ``observation [*B, Z]``, if given, weights
        the fresh rows (its other rows are ignored).
        """
        batch_shape = state.log_weights.shape[:-1]
        if mask.numel() != batch_shape.numel():
            raise ValueError(f"reset mask must have shape {tuple(batch_shape)} (or that many entries), "
                             f"got {tuple(mask.shape)}")
        rows = mask.reshape(-1).nonzero().squeeze(-1)
        if rows.numel() == 0:
            return state
        obs_rows = None
        if observation is not None:
            obs_rows = observation.reshape(batch_shape.numel(), *observation.shape[len(batch_shape):])[rows]
        fresh = self.init((rows.numel(),), observation=obs_rows, generator=generator)
        out = []
        for old, new in zip(state, fresh):
            flat = old.reshape(batch_shape.numel(), *old.shape[len(batch_shape):]).clone()
            flat[rows] = new.to(flat.dtype)
            out.append(flat.reshape(old.shape))
        return FilterState(*out)

    # ------------------------------------------------------------------------------------------
    def step(self, state: FilterState, observation: Tensor | None, control: Tensor | None = None,
             generator: torch.Generator | None = None) -> FilterState:
        """One filter step: maybe resample, predict with ``control [*B, C]``, weight by
        ``observation [*B, Z]`` (``None``: predict only)."""
        state = self.maybe_resample(state, generator)
        particles = self.model.propagate(state.particles, control, generator=generator)
        state = state._replace(particles=particles)
        return state if observation is None else self.update(state, observation)

    def update(self, state: FilterState, observation: Tensor) -> FilterState:
        """Weight by ``log p(z | s)``, normalise, accumulate the evidence, handle collapse."""
        particles, lw = state.particles, state.log_weights
        batch_shape = lw.shape[:-1]
        if observation.shape[: len(batch_shape)] != batch_shape:
            raise ValueError(f"observation shape {tuple(observation.shape)} does not match the "
                             f"filter's batch shape {tuple(batch_shape)} (particles {tuple(particles.shape)})")
        ll = self.model.log_likelihood(observation.to(particles.dtype), particles)
        if ll.shape != lw.shape:
            raise ValueError(f"log-likelihood has shape {tuple(ll.shape)}, expected {tuple(lw.shape)}")
        # NaN (and +inf) likelihoods count as impossible; the safe value keeps gradients NaN-free.
        bad = torch.isnan(ll) | (ll == math.inf)
        ll = torch.where(bad, torch.full_like(ll, -math.inf), ll)
        joint = lw + ll
        increment = torch.logsumexp(joint, dim=-1)
        collapsed = ~torch.isfinite(increment)
        safe_inc = torch.where(collapsed, torch.zeros_like(increment), increment)
        new_lw = torch.where(collapsed.unsqueeze(-1), lw, joint - safe_inc.unsqueeze(-1))
        return FilterState(particles, new_lw, state.log_evidence + safe_inc,
                           state.collapses + collapsed.long())

    def maybe_resample(self, state: FilterState, generator: torch.Generator | None = None) -> FilterState:
        """Resample the rows whose ESS is below ``ess_threshold * N``; keep the others as they are."""
        if self.ess_threshold <= 0.0:
            return state
        need = _resampling.effective_sample_size(state.log_weights.detach()) < self.ess_threshold * self.num_particles
        if not bool(need.any()):
            return state
        particles, lw = state.particles, state.log_weights
        n = self.num_particles
        if self.gradient == "soft":
            log_q = torch.logaddexp(lw.detach() + math.log(self.soft_alpha),
                                    torch.full_like(lw, math.log((1.0 - self.soft_alpha) / n))
                                    if self.soft_alpha < 1.0 else torch.full_like(lw, -math.inf))
            idx = self._resample(log_q, generator)
            new_lw = _resampling.normalise(lw.gather(-1, idx) - log_q.gather(-1, idx))
        else:
            idx = self._resample(lw, generator)
            new_lw = lw.new_full(lw.shape, -math.log(n))
            if self.gradient == "stop_gradient":
                picked = lw.gather(-1, idx)
                new_lw = new_lw + picked - picked.detach()
        new_p = particles.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, particles.shape[-1]))
        m = need.unsqueeze(-1)
        return state._replace(particles=torch.where(m.unsqueeze(-1), new_p, particles),
                              log_weights=torch.where(m, new_lw, lw))

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def weights(state: FilterState) -> Tensor:
        """Normalised linear weights ``[*B, N]`` (log-weights clamped first: no denormal slow path)."""
        return state.log_weights.clamp_min(_LOG_FLOOR).exp()

    def estimate(self, state: FilterState) -> Tensor:
        """The model's point estimate (weighted mean by default) ``[*B, D]``."""
        w = self.weights(state)
        return self.model.estimate(state.particles, w / w.sum(-1, keepdim=True))

    def covariance(self, state: FilterState) -> Tensor:
        """Weighted covariance of the particles ``[*B, D, D]``."""
        w = self.weights(state)
        w = w / w.sum(-1, keepdim=True)
        mean = (w.unsqueeze(-1) * state.particles).sum(-2, keepdim=True)
        centred = state.particles - mean
        return (w.unsqueeze(-1) * centred).mT @ centred

    @staticmethod
    def ess(state: FilterState) -> Tensor:
        """Effective sample size ``[*B]``."""
        return _resampling.effective_sample_size(state.log_weights)

    def run(self, observations: Tensor, controls: Tensor | None = None,
            generator: torch.Generator | None = None, batch_shape: Sequence[int] | None = None):
        """Filter a whole sequence ``observations [T, *B, Z]`` (controls ``[T, *B, C]`` for the
        transitions into each time). The first observation weights the prior (no prediction).

        Returns ``(estimates [T, *B, D], final_state)``.
        """
        if batch_shape is None:
            batch_shape = observations.shape[1:-1]
        state = self.init(batch_shape, observation=observations[0], generator=generator)
        estimates = [self.estimate(state)]
        for t in range(1, observations.shape[0]):
            u = None if controls is None else controls[t]
            state = self.step(state, observations[t], u, generator=generator)
            estimates.append(self.estimate(state))
        return torch.stack(estimates), state
