"""The batched bootstrap (SIR) particle filter (paper Sec. "Particle filter").

One :meth:`ParticleFilter.step` per time step, for every row of any batch shape at once:

1. resample the rows whose ESS fell below ``ess_threshold * N`` at the end of the last step
   (adaptive, branch-free: a per-row mask selects resampled or kept particles);
2. predict: ``s' = f(s, u) + w`` (reparameterised);
3. weight: ``lw += log p(z | s')``, normalise with ``logsumexp``; the normaliser is the row's
   log-evidence increment ``log p(z_t | z_<t)``.

A model with a ``propose(particles, control, observation, generator) -> (particles, log-weight
increments)`` method (:class:`torchpf.models.OptimalProposalModel`) does steps 2 and 3 its own way: it
moves the particles given the reading and returns their weights' increments.

Resampling is done lazily at the start of the next step so that the state a step returns (and
its estimate, the weighted mean) comes from the weighted particles, before resampling noise.

Collapse: where every likelihood of a row is zero (below float64's smallest normal number, about
``exp(-708)``, see ``collapse_log_likelihood``), NaN or inf (an outlier, a NaN reading), the row keeps
its predicted particles and previous weights, adds nothing to its evidence and counts one collapse in
``state.collapses``; where the model's prior is drawn around a reading (``prior.uses_observation``, as the
car's per-radar filter's is), a row that collapses on a finite reading is drawn afresh around it instead, so
a reading the prediction missed by far is never thrown away. A NaN or infinite control is a failed step
too: the row keeps the cloud it had before the step, adds nothing to its evidence and counts one collapse.
No NaN or inf ever reaches the outputs.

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
    >>> pf.estimate(state).shape, state.ess.shape
    (torch.Size([8, 2]), torch.Size([8]))
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from torchpf import resampling as _resampling
from torchpf import rng
from torchpf.models import StateSpaceModel

GRADIENT_MODES = (None, "stop_gradient", "soft")
# A step over many rows runs in chunks of about this many particles: every temporary of a chunk then
# stays in cache and is reused by the memory allocator instead of being mapped afresh from the system.
CHUNK_PARTICLES = 2**19


def failed_controls(control, batch_shape: torch.Size) -> tuple[Tensor | None, Tensor | None]:
    """``(rows [*B] whose control has a NaN or inf, the control with those entries zeroed)``;
    ``(None, control)`` when every control is finite (or there is no control tensor). The particle and the
    Kalman filter both keep such rows as they were and count a collapse."""
    if not isinstance(control, Tensor) or not control.is_floating_point():
        return None, control
    finite = torch.isfinite(control)
    if bool(finite.all()):
        return None, control
    rows = ~finite.all(-1) if control.dim() > 0 else ~finite
    if rows.shape != batch_shape[: rows.dim()]:  # a control shared by every row, or shaped otherwise
        rows = (~finite).any().expand(batch_shape)
    rows = rows.reshape(*rows.shape, *([1] * (len(batch_shape) - rows.dim()))).expand(batch_shape)
    return rows, torch.where(finite, control, torch.zeros_like(control))


def _log_normaliser(joint: Tensor, floor: float) -> Tensor | None:
    """``logsumexp`` over the last dim ``[*B, 1]``, or ``None`` if any row's is not finite (a NaN or +inf
    somewhere, or every entry -inf) or below ``floor``: the caller then takes the careful path."""
    lse = torch.logsumexp(joint, dim=-1, keepdim=True)
    if not bool((torch.isfinite(lse) & (lse >= floor)).all()):
        return None
    return lse


def _gather_particles(particles: Tensor, idx: Tensor) -> Tensor:
    """``particles[..., idx, :]`` for ``[*B, N, D]`` particles and ``[*B, N]`` ancestors, keeping the
    particle-last layout (a row gather along contiguous memory) when the particles have it."""
    d = particles.shape[-1]
    if particles.dim() >= 2 and particles.transpose(-1, -2).is_contiguous():
        store = particles.transpose(-1, -2)  # [*B, D, N], contiguous
        return store.gather(-1, idx.unsqueeze(-2).expand(*idx.shape[:-1], d, idx.shape[-1])).transpose(-1, -2)
    return particles.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, d))


def _resample_rows(particles: Tensor, rows: Tensor, ancestors: Tensor) -> Tensor:
    """``particles [*B, N, D]`` (particle-last) with the flat ``rows [R]`` replaced by their clouds
    gathered at ``ancestors [R, N]``; the other rows copied."""
    n, d = particles.shape[-2:]
    store = particles.transpose(-1, -2).reshape(-1, d, n)  # [B, D, N] view
    picked = store.index_select(0, rows).gather(-1, ancestors.unsqueeze(-2).expand(rows.numel(), d, n))
    return store.index_put((rows,), picked).reshape(*particles.shape[:-2], d, n).transpose(-1, -2)


def _with_identity(drawn: Tensor, rows: Tensor, need: Tensor) -> Tensor:
    """Ancestors ``[*B, N]``: ``drawn [R, N]`` in the flat ``rows``, the identity in the others."""
    n = drawn.shape[-1]
    identity = torch.arange(n, device=drawn.device).expand(need.numel(), n).clone()
    return identity.index_put_((rows,), drawn).reshape(need.shape + (n,))


def _empty_like_layout(t: Tensor) -> Tensor:
    """An uninitialised tensor like ``t``, particle-last (``[..., D, N]`` in memory) when ``t`` is."""
    if t.dim() >= 2 and not t.is_contiguous() and t.transpose(-1, -2).is_contiguous():
        return t.new_empty((*t.shape[:-2], t.shape[-1], t.shape[-2])).transpose(-1, -2)
    return t.new_empty(t.shape)


class _StoredState(NamedTuple):
    particles: Tensor
    log_weights: Tensor
    log_evidence: Tensor
    collapses: Tensor


class FilterState(_StoredState):
    """The per-row state of a particle filter: a value, built once and never edited in place.

    Stored (what iterating the state, ``FilterState._fields`` and a tensordict hold):
    ``particles [*B, N, D]``, normalised ``log_weights [*B, N]``, running ``log_evidence [*B]``
    (``log p(z_1..t)``), ``collapses [*B]`` (int64 count of failed steps).

    Derived from ``log_weights`` and carried by every state a filter returns: ``weights [*B, N]``
    (``exp(log_weights)``, detached, floored at ``exp(-80)``; see
    :func:`torchpf.resampling.linear_weights`) and ``ess [*B]``, the effective sample size the next
    step's resampling decision reads. A state built from its four stored tensors (as through a
    tensordict), or by ``_replace``, has ``weights = ess = None``; the filter then derives them the same
    way, so it steps bit for bit like the state it was copied from.
    """

    weights: Tensor | None = None
    ess: Tensor | None = None

    def __new__(cls, particles: Tensor, log_weights: Tensor, log_evidence: Tensor, collapses: Tensor,
                weights: Tensor | None = None, ess: Tensor | None = None):
        state = super().__new__(cls, particles, log_weights, log_evidence, collapses)
        if weights is not None and ess is not None:
            state.weights, state.ess = weights, ess
        return state


def _derive(log_weights: Tensor) -> tuple[Tensor, Tensor]:
    """``(weights, ess)`` of normalised ``log_weights [*B, N]``: the values a state carries."""
    weights = _resampling.linear_weights(log_weights.detach())
    return weights, _resampling.ess_from_weights(weights)


def _with_derived(particles: Tensor, log_weights: Tensor, log_evidence: Tensor, collapses: Tensor) -> FilterState:
    return FilterState(particles, log_weights, log_evidence, collapses, *_derive(log_weights))


def _derived(state: FilterState) -> tuple[Tensor, Tensor]:
    """The state's ``(weights, ess)``: carried, or derived from its log-weights."""
    if state.weights is not None and state.ess is not None:
        return state.weights, state.ess
    return _derive(state.log_weights)


class ParticleFilter(nn.Module):
    """Bootstrap particle filter over ``[*B, N, D]`` particles with log-weights ``[*B, N]``.

    Args:
        model: a :class:`torchpf.models.StateSpaceModel` (or anything with its methods).
        num_particles: N, a positive int.
        resampling: one of ``"systematic"`` (default), ``"stratified"``, ``"multinomial"``, ``"residual"``.
        ess_threshold: resample a row when ``ESS < ess_threshold * N``; in ``[0, 1]`` (0: never).
        gradient: ``None``, ``"stop_gradient"`` or ``"soft"`` (see the module docstring).
        soft_alpha: the mixing weight of soft resampling, in ``(0, 1]``.
        compile: opt-in ``torch.compile`` of the weights' normaliser (off by default; compiling costs
            tens of seconds per shape on a small CPU).
        collapse_log_likelihood: a row collapses when no particle's log-likelihood reaches this
            value (or every one is NaN/inf). ``None`` (default): the log of float64's smallest normal
            number (-708.4): every linear likelihood would be zero even in double precision (a reading
            ~37 sigma from the best particle), which is what makes linear-weight filters divide 0 by 0.
            (float32's -87.3, a 13-sigma miss, was measured to skip informative readings of the radar
            model at large process noise and cost the PF its edge over the EKF.) ``-inf``: only
            impossible (``-inf``/NaN) likelihoods collapse; use it for filters that must be able to
            re-localise from far off (the step then always reweights in log space).

    Rows are independent filters: the model may couple only the trailing dims of its own
    ``batch_shape`` (the car's five radars), never two rows of the env batch. A step over many rows
    runs in chunks of rows (see ``CHUNK_PARTICLES``); every chunk is resampled before any is
    predicted, so the random draws come in the order of an unchunked step and the results do not
    depend on the chunking (for models that draw their noise in one call per step, on CPU). A
    ``generator`` that is a :class:`torchpf.rng.BlockGenerators` draws block by block instead, unchunked.

    Speed notes (the results do not depend on them): clouds are kept particle-last in memory
    (``[*B, D, N]`` storage behind the public ``[*B, N, D]`` view, see
    :func:`torchpf.models.particle_layout`); the weights and ESS a step computes travel in the
    state it returns (:class:`FilterState`), so :meth:`estimate` and the next step's resampling
    decision reuse them.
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
        self._log_normaliser = torch.compile(_log_normaliser, dynamic=False) if self.compile else _log_normaliser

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
        collapses = torch.zeros(batch_shape, dtype=torch.long, device=particles.device)
        if observation is None:
            return _with_derived(particles, lw, zeros, collapses)
        self._check_observation(observation, lw)
        return self._update(FilterState(particles, lw, zeros, collapses), observation)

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
            self._check_observation(observation, state.log_weights)
            obs_rows = observation.reshape(batch_shape.numel(), *observation.shape[len(batch_shape):])[rows]
        fresh = self.init((rows.numel(),), observation=obs_rows,
                          generator=rng.select(generator, rows, batch_shape.numel()))

        def merge(old: Tensor, new: Tensor) -> Tensor:
            flat = old.reshape(batch_shape.numel(), *old.shape[len(batch_shape):]).clone()
            flat[rows] = new.to(flat.dtype)
            return flat.reshape(old.shape)

        merged = [merge(old, new) for old, new in zip(state, fresh)]
        if state.weights is not None and state.ess is not None:
            merged += [merge(state.weights, fresh.weights), merge(state.ess, fresh.ess)]
        return FilterState(*merged)

    # ------------------------------------------------------------------------------------------
    def step(self, state: FilterState, observation: Tensor | None, control: Tensor | None = None,
             generator: torch.Generator | None = None) -> FilterState:
        """One filter step: maybe resample, predict with ``control [*B, C]``, weight by
        ``observation [*B, Z]`` (``None``: predict only)."""
        if observation is not None:
            self._check_observation(observation, state.log_weights)
        failed, control = failed_controls(control, state.log_weights.shape[:-1])
        # Chunks draw chunk by chunk; blocks of rows with their own generators draw block by block.
        chunks = None if isinstance(generator, rng.BlockGenerators) else self._chunks(state, observation, control)
        if chunks is not None:
            new = self._step_in_chunks(state, chunks, generator)
        else:
            new = self._predict_and_weight(self._maybe_resample(state, generator), observation, control, generator)
        new = new if failed is None else self._keep_rows(state, new, failed)
        if observation is not None and getattr(getattr(self.model, "prior", None), "uses_observation", False):
            new = self._reseed(new, state.collapses, observation, generator)
        return new

    def _reseed(self, new: FilterState, collapses_before: Tensor, observation: Tensor, generator) -> FilterState:
        """The rows that collapsed at this step with a finite reading, drawn afresh from the prior around it
        (for a model whose prior takes the reading); their evidence and collapse count are kept."""
        rows = (new.collapses > collapses_before) & torch.isfinite(observation).all(-1)
        if not bool(rows.any()):
            return new
        fresh = self.reset(new, rows, observation, generator)
        return FilterState(fresh.particles, fresh.log_weights, new.log_evidence, new.collapses, fresh.weights,
                           fresh.ess)

    def update(self, state: FilterState, observation: Tensor) -> FilterState:
        """Weight by ``log p(z | s)``, normalise, accumulate the evidence, handle collapse."""
        self._check_observation(observation, state.log_weights)
        return self._update(state, observation)

    def maybe_resample(self, state: FilterState, generator: torch.Generator | None = None) -> FilterState:
        """Resample the rows whose ESS is below ``ess_threshold * N``; keep the others as they are."""
        return self._maybe_resample(state, generator)

    # -- the steps of a step -------------------------------------------------------------------
    @staticmethod
    def _check_observation(observation: Tensor, log_weights: Tensor) -> None:
        batch_shape = log_weights.shape[:-1]
        if observation.shape[: len(batch_shape)] != batch_shape:
            raise ValueError(f"observation shape {tuple(observation.shape)} does not match the "
                             f"filter's batch shape {tuple(batch_shape)} (log-weights {tuple(log_weights.shape)})")

    def _maybe_resample(self, state: FilterState, generator) -> FilterState:
        """The state with its rows below the ESS threshold resampled.

        Only the rows that need it are drawn for (the scheme's random draws are theirs alone), the same
        way in every gradient mode, so that ``"stop_gradient"`` and ``None`` give the same forward pass
        for the same generator.
        """
        if self.ess_threshold <= 0.0:
            return state
        weights, ess = _derived(state)
        need = ess < self.ess_threshold * self.num_particles
        count = int(need.sum())
        if count == 0:
            return state
        rows = None if count == need.numel() else need.reshape(-1).nonzero().squeeze(-1)
        drawn = self._draw_ancestors(state.log_weights, weights, rows, generator)
        plain = self.gradient is None or (self.gradient == "stop_gradient" and not (
            torch.is_grad_enabled() and state.log_weights.requires_grad))  # the resampled weights are -log N
        if rows is not None and plain and state.particles.transpose(-1, -2).is_contiguous():
            # Gradient-free, some rows: gather the clouds of those rows alone, copy the others.
            particles = _resample_rows(state.particles, rows, drawn)
            log_weights = torch.where(need.unsqueeze(-1), -math.log(self.num_particles), state.log_weights)
            return FilterState(particles, log_weights, state.log_evidence, state.collapses)
        ancestors = drawn if rows is None else _with_identity(drawn, rows, need)
        log_weights = self._resampled_log_weights(state.log_weights, ancestors, need)
        particles = _gather_particles(state.particles, ancestors)
        return FilterState(particles, log_weights, state.log_evidence, state.collapses)

    def _soft_proposal(self, log_weights: Tensor) -> Tensor:
        """Soft resampling's ``log q = log(alpha w + (1 - alpha) / N)`` (detached), ``[*B, N]``."""
        n, alpha = self.num_particles, self.soft_alpha
        floor = math.log((1.0 - alpha) / n) if alpha < 1.0 else -math.inf
        return torch.logaddexp(log_weights.detach() + math.log(alpha), torch.full_like(log_weights, floor))

    def _draw_ancestors(self, log_weights: Tensor, weights: Tensor, rows: Tensor | None,
                        generator: torch.Generator | None) -> Tensor:
        """The scheme's ancestors for the flat ``rows`` (``[R, N]``), or for every row (``[*B, N]``) when
        ``rows`` is ``None``: its random draws are those rows' alone.

        The scheme reads the state's ``weights`` (float32, floored at exp(-80) ~ 1e-35; it builds its
        CDF in float64, so counts and the never-index-N guarantee are those of exact weights), or soft
        resampling's proposal.
        """
        if self.gradient == "soft":
            scheme, weights = self._resample, self._soft_proposal(log_weights)
        else:
            scheme = self._resample_weights
        if rows is None:
            return scheme(weights, generator)
        flat = weights.reshape(-1, weights.shape[-1])
        return scheme(flat.index_select(0, rows), rng.select(generator, rows, flat.shape[0]))

    def _resampled_log_weights(self, log_weights: Tensor, ancestors: Tensor, need: Tensor) -> Tensor:
        """The log-weights after resampling: ``-log N``, reweighted by soft resampling's ``w / q`` or
        carrying the stop-gradient correction; those of the rows kept, unchanged."""
        n = self.num_particles
        if self.gradient == "soft":
            picked = log_weights.gather(-1, ancestors) - self._soft_proposal(log_weights).gather(-1, ancestors)
            new = _resampling.normalise(picked)
        elif self.gradient == "stop_gradient" and torch.is_grad_enabled() and log_weights.requires_grad:
            picked = log_weights.gather(-1, ancestors)
            new = -math.log(n) + picked - picked.detach()
        else:
            new = -math.log(n)
        return torch.where(need.unsqueeze(-1), new, log_weights)

    def _predict_and_weight(self, state: FilterState, observation: Tensor | None, control,
                            generator: torch.Generator | None) -> FilterState:
        propose = getattr(self.model, "propose", None)
        if observation is not None and propose is not None:  # a model with its own proposal (optimal)
            particles, ll = propose(state.particles, control, observation.to(state.particles.dtype), generator)
            return self._update(state._replace(particles=particles), observation, ll)
        particles = self.model.propagate(state.particles, control, generator=generator)
        if observation is None:
            return FilterState(particles, *state[1:], state.weights, state.ess)
        return self._update(state._replace(particles=particles), observation)

    def _update(self, state: FilterState, observation: Tensor, ll: Tensor | None = None) -> FilterState:
        """``log w + log p(z | s)`` (or the proposal's increments ``ll``), normalised. Every row is computed the
        same way (a just-resampled row, with its ``-log N`` weights, too) on either path, so a row's bits depend
        on its own values alone, whatever the other rows of the batch hold or how the batch is split."""
        particles, lw = state.particles, state.log_weights
        if ll is None:
            ll = self.model.log_likelihood(observation.to(particles.dtype), particles)
        if ll.shape != lw.shape:
            raise ValueError(f"log-likelihood has shape {tuple(ll.shape)}, expected {tuple(lw.shape)}")
        floor = self._collapse_floor(ll.dtype)
        if not (torch.is_grad_enabled() and (ll.requires_grad or lw.requires_grad)):
            # Fast path: one logsumexp. A finite normaliser proves there is no NaN / +inf / all -inf;
            # and since the weights sum to 1, increment <= max log-likelihood, so increment >= floor
            # proves that no row collapsed.
            joint = lw + ll
            lse = self._log_normaliser(joint, floor)
            if lse is not None:
                return _with_derived(particles, joint.sub_(lse), state.log_evidence + lse.squeeze(-1),
                                     state.collapses)
        # NaN (and +inf) likelihoods count as impossible; the safe value keeps gradients NaN-free.
        bad = torch.isnan(ll) | (ll == math.inf)
        ll = torch.where(bad, torch.full_like(ll, -math.inf), ll)
        joint = lw + ll
        increment = torch.logsumexp(joint, dim=-1)
        collapsed = ~torch.isfinite(increment) | ~(ll.detach().amax(-1) >= floor)
        safe_inc = torch.where(collapsed, torch.zeros_like(increment), increment)
        new_lw = torch.where(collapsed.unsqueeze(-1), lw, joint - safe_inc.unsqueeze(-1))
        return _with_derived(particles, new_lw, state.log_evidence + safe_inc, state.collapses + collapsed.long())

    def _collapse_floor(self, dtype: torch.dtype) -> float:
        if self.collapse_log_likelihood is not None:
            return float(self.collapse_log_likelihood)
        return math.log(torch.finfo(torch.float64).tiny) if dtype.is_floating_point else -math.inf

    @staticmethod
    def _keep_rows(old: FilterState, new: FilterState, rows: Tensor) -> FilterState:
        """``new``, except that ``rows [*B]`` keep ``old``'s cloud and evidence and count one collapse."""
        def pick(a: Tensor, b: Tensor) -> Tensor:
            return torch.where(rows.reshape(*rows.shape, *([1] * (a.dim() - rows.dim()))), a, b)

        kept = [pick(a, b) for a, b in zip((*old[:3], *_derived(old)), (*new[:3], *_derived(new)))]
        return FilterState(*kept[:3], torch.where(rows, old.collapses + 1, new.collapses), *kept[3:])

    # -- chunks of rows ------------------------------------------------------------------------
    def _env_dims(self, batch: torch.Size) -> int:
        """How many leading dims of the filter batch are env rows (those before the model's ``batch_shape``)."""
        inner = tuple(getattr(self.model, "batch_shape", ()))
        if len(inner) > len(batch) or batch[len(batch) - len(inner):] != inner:
            return len(batch)
        return len(batch) - len(inner)

    def _chunks(self, state: FilterState, observation: Tensor | None, control) -> list[tuple] | None:
        """``[(state, observation, control)]`` for consecutive chunks of the env rows, flattened; ``None``
        when one chunk would hold them all, when a gradient may be needed (chunks are written in place),
        or when the control is not shaped per row."""
        batch = state.log_weights.shape[:-1]
        outer = batch[: self._env_dims(batch)]
        rows = outer.numel()
        # A multiple of 16 rows: torch draws normals in blocks of 16, so noise drawn chunk by chunk is the
        # noise of one draw for the whole batch.
        size = max(16, CHUNK_PARTICLES // max(1, batch[len(outer):].numel() * self.num_particles) // 16 * 16)
        shaped = control is None or (isinstance(control, Tensor) and control.shape[: len(outer)] == outer)
        params = self.model.parameters() if isinstance(self.model, nn.Module) else ()
        grad = torch.is_grad_enabled() and any(
            isinstance(t, Tensor) and t.requires_grad for t in (*state, observation, control, *params))
        if rows <= size or not shaped or grad:
            return None

        def pieces(t: Tensor | None) -> list:
            flat = None if t is None else t.reshape(rows, *t.shape[len(outer):])
            return [None if t is None else flat[i:i + size] for i in range(0, rows, size)]

        fields = [pieces(t) for t in (*state, state.weights, state.ess, observation, control)]
        return [(FilterState(*f[:6]), *f[6:]) for f in zip(*fields)]

    def _step_in_chunks(self, state: FilterState, chunks: list[tuple], generator) -> FilterState:
        """A gradient-free step, chunk by chunk, each chunk's results written into the new state's tensors
        as soon as they are made (no full-size temporary). Every chunk is resampled before any is
        predicted, so the random draws come in the order of an unchunked step."""
        batch = state.log_weights.shape[:-1]
        outer = batch[: self._env_dims(batch)]
        flat = [t.reshape(outer.numel(), *t.shape[len(outer):]) for t in state]
        out = [_empty_like_layout(t) for t in (*flat, flat[1], flat[2])]  # the stored fields, weights, ess
        sources, start = [], 0
        for chunk, _, _ in chunks:
            rows = slice(start, start + chunk.log_weights.shape[0])
            resampled = self._maybe_resample(chunk, generator)
            if resampled is not chunk:  # park the resampled rows in the new state's tensors
                out[0][rows].copy_(resampled.particles)
                out[1][rows].copy_(resampled.log_weights)
                resampled = FilterState(out[0][rows], out[1][rows], *chunk[2:])
            sources.append((rows, resampled))
            start = rows.stop
        for (rows, source), (_, observation, control) in zip(sources, chunks):
            new = self._predict_and_weight(source, observation, control, generator)
            for buffer, value in zip(out, (*new, *_derived(new))):
                buffer[rows].copy_(value)
        return FilterState(*(t.reshape(*outer, *t.shape[1:]) for t in out))

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def weights(state: FilterState) -> Tensor:
        """Normalised linear weights ``[*B, N]`` (log-weights floored first: no denormal slow path),
        with gradients to the log-weights; ``state.weights`` is their detached value."""
        return state.log_weights.clamp_min(_resampling.LOG_WEIGHT_FLOOR).exp()

    def _normalised_weights(self, state: FilterState) -> Tensor:
        lw = state.log_weights
        w = self.weights(state) if torch.is_grad_enabled() and lw.requires_grad else _derived(state)[0]
        return w / w.sum(-1, keepdim=True)

    def estimate(self, state: FilterState) -> Tensor:
        """The model's point estimate (weighted mean by default) ``[*B, D]``."""
        lw, particles = state.log_weights, state.particles
        if (type(self.model).estimate is StateSpaceModel.estimate and particles.dim() >= 2
                and not (torch.is_grad_enabled() and (lw.requires_grad or particles.requires_grad))):
            # The default weighted mean: normalise the [*B, D] result instead of the [*B, N] weights.
            w = _derived(state)[0]
            return (w.unsqueeze(-2).to(particles.dtype) @ particles).squeeze(-2) / w.sum(-1, keepdim=True)
        return self.model.estimate(particles, self._normalised_weights(state))

    def covariance(self, state: FilterState) -> Tensor:
        """Weighted covariance of the particles ``[*B, D, D]``: ``sum_i w_i (s_i - m)(s_i - m)^T``."""
        w = self._normalised_weights(state)
        mean = (w.unsqueeze(-1) * state.particles).sum(-2, keepdim=True)
        centred = state.particles - mean
        return (w.unsqueeze(-1) * centred).mT @ centred

    @staticmethod
    def ess(state: FilterState) -> Tensor:
        """Effective sample size ``[*B]``: the one the next step's resampling decision reads
        (:func:`torchpf.resampling.effective_sample_size` of the log-weights, up to round-off)."""
        return _derived(state)[1]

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
