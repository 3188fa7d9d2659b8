"""Resampling schemes: small pure batched functions of the log-weights.

Each takes normalised or unnormalised log-weights ``[*B, N]`` and returns ancestor indices
``[*B, N]`` (int64), with no Python loop over the batch. Rows whose weights are all zero (every
log-weight ``-inf``) resample uniformly rather than failing.

* :func:`systematic` - one uniform per row, points ``(i + U) / N`` (Kitagawa 1996; Carpenter et al.
  1999). Offspring counts lie in ``{floor(N w), ceil(N w)}``. O(N) per row.
* :func:`stratified` - one uniform per stratum, points ``(i + U_i) / N`` (Kitagawa 1996). O(N).
* :func:`multinomial` - N i.i.d. draws from the weights (Gordon et al. 1993).
* :func:`residual` - ``floor(N w)`` copies, the rest multinomial on the residual ``N w - floor(N w)``
  (Liu & Chen 1998).

The O(N) schemes count how many of the sorted points fall in each particle's CDF interval and
expand the counts into indices with a scatter and a cumulative sum (no ``searchsorted``). The CDF
is built in float64 and the last particle's cumulative count is set to exactly N, so round-off at
the top of the CDF (float32 ``cumsum[-1] = 0.9999999``) can never yield index N.

Each scheme also has a ``*_from_weights`` form taking non-negative linear weights (unnormalised),
which the filter calls with the weights it already holds; :func:`get_from_weights` looks it up.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchpf import rng

SCHEMES = ("systematic", "stratified", "multinomial", "residual")


def normalise(log_weights: Tensor) -> Tensor:
    """Normalised log-weights (``logsumexp = 0`` per row); a row of all ``-inf`` becomes uniform."""
    lse = torch.logsumexp(log_weights, dim=-1, keepdim=True)
    bad = ~torch.isfinite(lse)
    if bad.any():
        n = log_weights.shape[-1]
        uniform = torch.full_like(log_weights, -torch.log(torch.tensor(float(n))).item())
        return torch.where(bad, uniform, log_weights - torch.where(bad, torch.zeros_like(lse), lse))
    return log_weights - lse


# Linear weights are floored at exp(-80) ~ 1.8e-35: float32's exp() slows down sharply in the denormal
# range below about exp(-87), and a weight that small changes no sum of N of them.
LOG_WEIGHT_FLOOR = -80.0


def linear_weights(log_weights: Tensor) -> Tensor:
    """``exp(max(lw, -80))`` of normalised log-weights ``[*B, N]``: the linear weights (summing to 1 up to
    round-off) that the ESS, the estimate and the resampling schemes read."""
    return log_weights.clamp_min(LOG_WEIGHT_FLOOR).exp_()


def ess_from_weights(weights: Tensor) -> Tensor:
    """ESS ``= (sum w)^2 / sum(w^2)`` of non-negative linear weights ``[*B, N]`` -> ``[*B]`` (any scale)."""
    return weights.sum(-1).square() / (weights * weights).sum(-1)


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """ESS ``= 1 / sum(w^2)`` of (possibly unnormalised) log-weights ``[*B, N]`` -> ``[*B]``.

    The log-weights are normalised first, then :func:`ess_from_weights` of :func:`linear_weights`: the
    definition the particle filter's resampling decision uses. Invariant to adding a constant, finite
    for log-weights near ``-1e4`` in float32, and ``N`` (uniform) for a row of all ``-inf``.
    """
    return ess_from_weights(linear_weights(normalise(log_weights)))


def _weights64(log_weights: Tensor) -> Tensor:
    return normalise(log_weights.detach().double()).exp()


def _cdf(weights: Tensor) -> Tensor:
    """Float64 cumulative sum of non-negative ``weights [*B, N]`` (any float dtype, unnormalised).
    Rows whose total is not positive and finite are made uniform (they resample uniformly)."""
    cdf = torch.cumsum(weights.detach(), dim=-1, dtype=torch.float64)
    total = cdf[..., -1:]
    good = (total > 0) & (total < math.inf)  # NaN fails both
    if not bool(good.all()):
        n = weights.shape[-1]
        ramp = torch.arange(1, n + 1, dtype=torch.float64, device=cdf.device)
        cdf = torch.where(good, cdf, ramp)
    return cdf


def _indices_from_counts_end(ends: Tensor) -> Tensor:
    """Ancestors from per-particle cumulative counts ``ends [*B, N]`` (non-decreasing up to
    round-off, values in ``[0, N + 1]``, ``ends[..., -1] == N``).

    Particle ``j`` fills slots ``[ends[j-1], ends[j])``: slot ``i`` gets ``#{j : ends[j] <= i}``.
    A 1 is scattered at each interval end and a cumulative sum turns the markers into indices.
    Since ``ends[..., -1] == N > i`` for every slot, no index can reach N.
    """
    n = ends.shape[-1]
    marks = torch.zeros(*ends.shape[:-1], n + 2, dtype=torch.long, device=ends.device)
    marks.scatter_add_(-1, ends, torch.ones(1, dtype=torch.long, device=ends.device).expand_as(ends))
    return torch.cumsum(marks[..., :n], dim=-1)


def _uniform(shape, device, generator) -> Tensor:
    return rng.rand(shape, generator, device=device, dtype=torch.float64)


# The systematic offset is drawn in [0, 1) and used as v = (1 - u) * (1 - 2^-53), in (0, 1): a
# particle whose cumulative weight is 0 then gets floor(0 + v) = 0 copies, exactly.
_BELOW_ONE = 1.0 - 2.0**-53


def systematic_from_weights(weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Systematic resampling from non-negative (unnormalised) linear ``weights [*B, N]``.

    Points ``(i + u) / N``; particle ``j`` receives ``#points in [c_{j-1}, c_j)`` with ``c`` the float64
    CDF, i.e. ``floor(N c_j + 1 - u) - floor(N c_{j-1} + 1 - u)`` copies (the ``floor`` is the
    truncating cast, values being positive). O(N) per row.
    """
    n = weights.shape[-1]
    cdf = _cdf(weights)
    v = (1.0 - _uniform((*weights.shape[:-1], 1), weights.device, generator)) * _BELOW_ONE
    ends = torch.addcdiv(v, cdf, cdf[..., -1:].clone(), value=float(n), out=cdf).long()
    ends[..., -1] = n
    return _indices_from_counts_end(ends)


def stratified_from_weights(weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Stratified resampling from non-negative (unnormalised) linear ``weights [*B, N]``."""
    n = weights.shape[-1]
    u = _uniform(weights.shape, weights.device, generator)
    cdf = _cdf(weights)
    scaled = cdf * (float(n) / cdf[..., -1:])
    # points below N c_j: all k strata below floor(N c_j), plus stratum k's if (k + u_k) < N c_j.
    k = torch.floor(scaled).clamp_(0, n - 1).long()
    extra = (k.double() + u.gather(-1, k)) < scaled
    ends = (k + extra.long()).clamp_(0, n)
    ends[..., -1] = n
    return _indices_from_counts_end(ends)


def _multinomial_draws(weights: Tensor, num: int, generator) -> Tensor:
    flat = weights.detach().reshape(-1, weights.shape[-1])
    total = flat.sum(-1, keepdim=True)
    empty = ~(total > 0) | ~torch.isfinite(total)
    flat = torch.where(empty, torch.ones_like(flat), flat)
    idx = rng.multinomial(flat, num, replacement=True, generator=generator)
    return idx.reshape(*weights.shape[:-1], num)


def multinomial_from_weights(weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Multinomial resampling from non-negative (unnormalised) linear ``weights [*B, N]``."""
    return _multinomial_draws(weights, weights.shape[-1], generator)


def residual_from_weights(weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Residual resampling from non-negative (unnormalised) linear ``weights [*B, N]``."""
    n = weights.shape[-1]
    w = weights.detach().double()
    total = w.sum(-1, keepdim=True)
    bad = ~(total > 0) | ~torch.isfinite(total)
    if bool(bad.any()):
        w = torch.where(bad, torch.ones_like(w), w)
        total = w.sum(-1, keepdim=True)
    nw = w * (float(n) / total)
    floors = torch.floor(nw)
    det_ends = torch.cumsum(floors.long(), dim=-1)  # deterministic copies fill slots [0, S)
    num_det = det_ends[..., -1:].clone()
    det_ends[..., -1] = n  # slots past S are filled below; keeps the index expansion in range
    det = _indices_from_counts_end(det_ends)
    rest = _multinomial_draws(nw - floors, n, generator)
    slot = torch.arange(n, device=weights.device)
    return torch.where(slot < num_det, det, rest)


def systematic(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Systematic resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    return systematic_from_weights(_weights64(log_weights), generator)


def stratified(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Stratified resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    return stratified_from_weights(_weights64(log_weights), generator)


def multinomial(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Multinomial resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    return multinomial_from_weights(_weights64(log_weights), generator)


def residual(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Residual resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    return residual_from_weights(_weights64(log_weights), generator)


_FUNCTIONS = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial,
              "residual": residual}
_FROM_WEIGHTS = {"systematic": systematic_from_weights, "stratified": stratified_from_weights,
                 "multinomial": multinomial_from_weights, "residual": residual_from_weights}


def get(name: str):
    """The resampling function called ``name`` (one of :data:`SCHEMES`)."""
    try:
        return _FUNCTIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown resampling scheme {name!r}; expected one of {SCHEMES}") from None


def get_from_weights(name: str):
    """The variant of scheme ``name`` that takes non-negative linear weights ``[*B, N]`` (unnormalised)
    instead of log-weights: what the filter calls with the weights it already holds."""
    get(name)
    return _FROM_WEIGHTS[name]
