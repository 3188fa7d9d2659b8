"""The batched bootstrap (SIR) particle filter (paper Sec. "Particle filter"; SPEC "torchpf").

One :meth:`ParticleFilter.step` per time step, for every row of any batch shape at once:

1. resample the rows whose ESS fell below ``ess_threshold * N`` at the end of the last step
   (adaptive, branch-free: a per-row mask selects resampled or kept particles);
2. predict: ``s' = f(s, u) + w`` (reparameterised);
3. weight: ``lw += log p(z | s')``, normalise with ``logsumexp``; the normaliser is the row's
   log-evidence increment ``log p(z_t | z_<t)``.

Resampling is done lazily at the start of the next step so that the state a step returns (and
its estimate, the weighted mean) comes from the weighted particles, before resampling noise.

Collapse: where every likelihood of a row is zero (below float64's smallest normal number, about
``exp(-708)``, see ``collapse_log_likelihood``), NaN or inf (an outlier, a NaN reading), the row keeps its predicted
particles and previous weights, adds nothing to its evidence and counts one collapse in
``state.collapses``; no NaN or inf ever reaches the outputs.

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
from torchpf.models import StateSpaceModel

GRADIENT_MODES = (None, "stop_gradient", "soft")
_LOG_FLOOR = -80.0  # exp() below ~-88 in float32 hits denormals: a slow path, and weights of 0 anyway


def _normalise_fast(joint: Tensor, floor: float) -> tuple[Tensor, Tensor] | None:
    """``(joint - logsumexp, logsumexp)`` over the last dim, or ``None`` if any row's normaliser is not
    finite (a NaN or +inf somewhere, or every entry -inf) or below ``floor``: the caller then takes
    the careful path."""
    lse = torch.logsumexp(joint, dim=-1, keepdim=True)
    if not bool((torch.isfinite(lse) & (lse >= floor)).all()):
        return None
    return joint - lse, lse.squeeze(-1)


def _gather_particles(particles: Tensor, idx: Tensor) -> Tensor:
    """``particles[..., idx, :]`` for ``[*B, N, D]`` particles and ``[*B, N]`` ancestors, keeping the
    particle-last layout (a row gather along contiguous memory) when the particles have it."""
    d = particles.shape[-1]
    if particles.dim() >= 2 and particles.transpose(-1, -2).is_contiguous():
        store = particles.transpose(-1, -2)  # [*B, D, N], contiguous
        return store.gather(-1, idx.unsqueeze(-2).expand(*idx.shape[:-1], d, idx.shape[-1])).transpose(-1, -2)
    return particles.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, d))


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
        compile: opt-in ``torch.compile`` of the weighting step (off by default; compiling costs
            tens of seconds per shape on a small CPU).
        collapse_log_likelihood: a row collapses when no particle's log-likelihood reaches this
            value (or every one is NaN/inf). ``None`` (default): the log of float64's smallest normal
            number (-708.4): every linear likelihood would be zero even in double precision (a reading
            ~37 sigma from the best particle), which is what makes linear-weight filters divide 0 by 0.
            (float32's -87.3, a 13-sigma miss, was measured to skip informative readings of the radar
            model at large process noise and cost the PF its edge over the EKF.) ``-inf``: only
            impossible (``-inf``/NaN) likelihoods collapse; use it for filters that must be able to
            re-localise from far off (the step then always reweights in log space).

    Speed notes (the results do not depend on them): clouds are kept particle-last in memory
    (``[*B, D, N]`` storage behind the public ``[*B, N, D]`` view, see
    :func:`torchpf.models.particle_layout`); the linear weights and ESS computed when a step
    normalises are remembered for the state it returns, so :meth:`estimate` and the next step's
    resampling decision reuse them (the same function of the log-weights either way, so a state
    rebuilt from its tensors gives bit-identical results).
    """

    def __init__(self, model: nn.Module, num_particles: int = 500, resampling: str = "systematic",
                 ess_threshold: float = 0.5, gradient: str | None = None, soft_alpha: float = 0.5,
                 compile: bool = False, collapse_log_likelihood: float | None = None):
        super().__init__()
        if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles <= 0:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        if (isinstance(ess_threshold, bool) or not isinstance(ess_threshold, (int, float))
                or not 0.0 <= float(ess_threshold) <= 1.0):
            raise ValueError(f"ess_threshold must be in [0, 1], got {ess_threshold!r}")
        if gradient not in GRADIENT_MODES:
            raise ValueError(f"gradient must be one of {GRADIENT_MODES}, got {gradient!r}")
        if not isinstance(soft_alpha, (int, float)) or not 0.0 < float(soft_alpha) <= 1.0:
            raise ValueError(f"soft_alpha must be in (0, 1], got {soft_alpha!r}")
        if collapse_log_likelihood is not None and (
                not isinstance(collapse_log_likelihood, (int, float)) or math.isnan(collapse_log_likelihood)
                or collapse_log_likelihood == math.inf):
            raise ValueError(f"collapse_log_likelihood must be a float < inf or None, got "
                             f"{collapse_log_likelihood!r}")
        self.collapse_log_likelihood = collapse_log_likelihood
        self.model = model
        self.num_particles = num_particles
        self.resampling = resampling
        self._resample = _resampling.get(resampling)
        self._resample_weights = _resampling.get_from_weights(resampling)
        self.ess_threshold = float(ess_threshold)
        self.gradient = gradient
        self.soft_alpha = float(soft_alpha)
        self.compile = bool(compile)
        self._normalise = torch.compile(_normalise_fast, dynamic=False) if self.compile else _normalise_fast
        # (log_weights, weights, weight sums, ess, version) of the last state made: see _weights_ess.
        self._cache: tuple | None = None

    # ------------------------------------------------------------------------------------------
    def init(self, batch_shape: Sequence[int] = (), observation: Tensor | None = None,
             generator: torch.Generator | None = None) -> FilterState:
        """A fresh state of ``batch_shape`` rows drawn from the prior; weighted by ``observation``
        (``[*B, Z]``, the reading at time 0) when one is given."""
        batch_shape = torch.Size(batch_shape)
        particles = self.model.sample_prior(batch_shape, self.num_particles, generator=generator,
                                            observation=observation)
        n = self.num_particles
        if particles.shape[:-1] != (*batch_shape, n):
            raise ValueError(f"the prior returned particles of shape {tuple(particles.shape)}, expected "
                             f"{(*batch_shape, n, 'D')}")
        lw = particles.new_full((*batch_shape, n), -math.log(n))
        zeros = particles.new_zeros(batch_shape)
        state = FilterState(particles, lw, zeros, torch.zeros(batch_shape, dtype=torch.long,
                                                                   device=particles.device))
        if observation is not None:
            state = self._update(state, observation, uniform=not lw.requires_grad)
        return state

    def reset(self, state: FilterState, mask: Tensor, observation: Tensor | None = None,
              generator: torch.Generator | None = None) -> FilterState:
        """Re-initialise the rows where ``mask [*B]`` is True; every other row is left bit-identical.

        Prior draws are made for the masked rows only. ``observation [*B, Z]``, if given, weights
        the fresh rows (its other rows are ignored).
        """
        batch_shape = state.log_weights.shape[:-1]
        mask = torch.as_tensor(mask, device=state.log_weights.device)
        if mask.numel() != batch_shape.numel():
            raise ValueError(f"reset mask must have shape {tuple(batch_shape)} (or that many entries), "
                             f"got {tuple(mask.shape)}")
        rows = mask.reshape(-1).bool().nonzero().squeeze(-1)
        if rows.numel() == 0:
            return state
        obs_rows = None
        if observation is not None:
            if observation.shape[: len(batch_shape)] != batch_shape:
                raise ValueError(f"observation shape {tuple(observation.shape)} does not match the "
                                 f"filter's batch shape {tuple(batch_shape)}")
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
        state, uniform = self._maybe_resample(state, generator)
        particles = self.model.propagate(state.particles, control, generator=generator)
        state = state._replace(particles=particles)
        return state if observation is None else self._update(state, observation, uniform=uniform)

    def update(self, state: FilterState, observation: Tensor) -> FilterState:
        """Weight by ``log p(z | s)``, normalise, accumulate the evidence, handle collapse."""
        return self._update(state, observation, uniform=False)

    def _update(self, state: FilterState, observation: Tensor, uniform: bool) -> FilterState:
        """``uniform``: every row's log-weights are exactly ``-log N`` with no gradient (just resampled),
        so ``log w + log p(z | s)`` need not be formed: only the evidence increment shifts."""
        particles, lw = state.particles, state.log_weights
        batch_shape = lw.shape[:-1]
        if observation.shape[: len(batch_shape)] != batch_shape:
            raise ValueError(f"observation shape {tuple(observation.shape)} does not match the "
                             f"filter's batch shape {tuple(batch_shape)} (particles {tuple(particles.shape)})")
        ll = self.model.log_likelihood(observation.to(particles.dtype), particles)
        if ll.shape != lw.shape:
            raise ValueError(f"log-likelihood has shape {tuple(ll.shape)}, expected {tuple(lw.shape)}")
        floor = self._collapse_floor(ll.dtype)
        needs_grad = torch.is_grad_enabled() and (ll.requires_grad or lw.requires_grad)
        if not needs_grad:
            # Fast path: one logsumexp. A finite normaliser proves there is no NaN / +inf / all -inf;
            # and since the weights sum to 1, increment <= max log-likelihood, so increment >= floor
            # proves that no row collapsed.
            shift = -math.log(self.num_particles) if uniform else 0.0
            fast = self._normalise(ll if uniform else lw + ll, floor - shift)
            if fast is not None:
                new_lw, increment = fast
                if uniform:
                    increment = increment + shift
                self._cache = None
                self._weights_ess(new_lw, remember=True)
                return FilterState(particles, new_lw, state.log_evidence + increment, state.collapses)
        # NaN (and +inf) likelihoods count as impossible; the safe value keeps gradients NaN-free.
        bad = torch.isnan(ll) | (ll == math.inf)
        ll = torch.where(bad, torch.full_like(ll, -math.inf), ll)
        joint = lw + ll
        increment = torch.logsumexp(joint, dim=-1)
        collapsed = ~torch.isfinite(increment) | ~(ll.detach().amax(-1) >= floor)
        safe_inc = torch.where(collapsed, torch.zeros_like(increment), increment)
        new_lw = torch.where(collapsed.unsqueeze(-1), lw, joint - safe_inc.unsqueeze(-1))
        self._cache = None
        if not new_lw.requires_grad:
            self._weights_ess(new_lw, remember=True)
        return FilterState(particles, new_lw, state.log_evidence + safe_inc,
                           state.collapses + collapsed.long())

    def _collapse_floor(self, dtype: torch.dtype) -> float:
        if self.collapse_log_likelihood is not None:
            return float(self.collapse_log_likelihood)
        return math.log(torch.finfo(torch.float64).tiny) if dtype.is_floating_point else -math.inf

    def _weights_ess(self, log_weights: Tensor, remember: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """``(w, sum w, ESS)`` with ``w = exp(max(lw, floor))`` (detached; ``[*B, N]``, ``[*B, 1]``,
        ``[*B]``), reused from the last state this filter made when ``log_weights`` is its tensor."""
        cache = self._cache
        if cache is not None and cache[0] is log_weights and cache[4] == log_weights._version:
            return cache[1], cache[2], cache[3]
        w = log_weights.detach().clamp_min(_LOG_FLOOR).exp()
        total = w.sum(-1, keepdim=True)
        ess = total.squeeze(-1).square() / (w * w).sum(-1)
        if remember:
            self._cache = (log_weights, w, total, ess, log_weights._version)  # in-place edits invalidate
        return w, total, ess

    def maybe_resample(self, state: FilterState, generator: torch.Generator | None = None) -> FilterState:
        """Resample the rows whose ESS is below ``ess_threshold * N``; keep the others as they are."""
        return self._maybe_resample(state, generator)[0]

    def _maybe_resample(self, state: FilterState, generator: torch.Generator | None) -> tuple[FilterState, bool]:
        """The resampled state, and whether every row now has exactly uniform gradient-free weights.

        Only the rows that need it are resampled (the scheme's work, and its random draws, are for
        those rows alone), the same way in every gradient mode, so that ``"stop_gradient"`` and
        ``None`` give the same forward pass for the same generator.
        """
        if self.ess_threshold <= 0.0:
            return state, False
        particles, lw = state.particles, state.log_weights
        n = self.num_particles
        w, _, ess = self._weights_ess(lw)
        need = ess < self.ess_threshold * n
        num_need = int(need.sum())
        if num_need == 0:
            return state, False
        every_row = num_need == need.numel()
        rows = None if every_row else need.reshape(-1).nonzero().squeeze(-1)

        def ancestors(scheme, weights):  # [*B, N] or, for a subset of rows, [R, N]
            return scheme(weights if rows is None else weights.reshape(-1, n).index_select(0, rows), generator)

        soft = self.gradient == "soft"
        track_grad = (self.gradient == "stop_gradient" and torch.is_grad_enabled() and lw.requires_grad)
        if soft:
            log_q = torch.logaddexp(lw.detach() + math.log(self.soft_alpha),
                                    torch.full_like(lw, math.log((1.0 - self.soft_alpha) / n))
                                    if self.soft_alpha < 1.0 else torch.full_like(lw, -math.inf))
            idx = ancestors(self._resample, log_q)
        else:
            # The weights this filter already holds (float32, clamped at exp(-80) ~ 1e-35): the CDF
            # is still built in float64, so counts and the never-index-N guarantee are unchanged.
            idx = ancestors(self._resample_weights, w)
        if rows is not None and not soft and not track_grad and particles.transpose(-1, -2).is_contiguous():
            return self._resample_rows(state, idx, rows, need), False
        if rows is not None:  # expand to every row: identity ancestry for the rows that keep theirs
            full = torch.arange(n, device=idx.device).expand(need.numel(), n).clone()
            idx = full.index_put((rows,), idx).reshape(lw.shape)
        if soft:
            new_lw = _resampling.normalise(lw.gather(-1, idx) - log_q.gather(-1, idx))
        elif track_grad:
            picked = lw.gather(-1, idx)
            new_lw = -math.log(n) + picked - picked.detach()
        else:
            new_lw = lw.new_full(lw.shape, -math.log(n))
        if rows is not None:
            new_lw = torch.where(need.unsqueeze(-1), new_lw, lw)
        uniform = every_row and not soft and not track_grad
        return state._replace(particles=_gather_particles(particles, idx), log_weights=new_lw), uniform

    def _resample_rows(self, state: FilterState, idx: Tensor, rows: Tensor, need: Tensor) -> FilterState:
        """Gradient-free: gather new clouds for ``rows`` only (ancestors ``idx [R, N]``); copy the others."""
        particles, lw = state.particles, state.log_weights
        n, d = self.num_particles, particles.shape[-1]
        batch = lw.shape[:-1]
        store = particles.transpose(-1, -2).reshape(-1, d, n)  # [B, D, N] view (particle-last layout)
        picked = store.index_select(0, rows).gather(-1, idx.unsqueeze(-2).expand(idx.shape[0], d, n))
        new_store = store.index_put((rows,), picked)
        new_lw = lw.masked_fill(need.unsqueeze(-1), -math.log(n))
        return state._replace(particles=new_store.reshape(*batch, d, n).transpose(-1, -2),
                              log_weights=new_lw)

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def weights(state: FilterState) -> Tensor:
        """Normalised linear weights ``[*B, N]`` (log-weights clamped first: no denormal slow path)."""
        return state.log_weights.clamp_min(_LOG_FLOOR).exp()

    def _normalised_weights(self, state: FilterState) -> Tensor:
        lw = state.log_weights
        if torch.is_grad_enabled() and lw.requires_grad:
            w = lw.clamp_min(_LOG_FLOOR).exp()
            return w / w.sum(-1, keepdim=True)
        w, total, _ = self._weights_ess(lw)
        return w / total

    def estimate(self, state: FilterState) -> Tensor:
        """The model's point estimate (weighted mean by default) ``[*B, D]``."""
        lw, particles = state.log_weights, state.particles
        if (type(self.model).estimate is StateSpaceModel.estimate and particles.dim() >= 2
                and not (torch.is_grad_enabled() and (lw.requires_grad or particles.requires_grad))):
            # The default weighted mean: normalise the [*B, D] result instead of the [*B, N] weights.
            w, total, _ = self._weights_ess(lw)
            return (w.unsqueeze(-2).to(particles.dtype) @ particles).squeeze(-2) / total
        return self.model.estimate(particles, self._normalised_weights(state))

    def covariance(self, state: FilterState) -> Tensor:
        """Weighted covariance of the particles ``[*B, D, D]``."""
        w = self._normalised_weights(state)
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
