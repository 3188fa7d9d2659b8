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
is built in float64 with its last entry set to exactly 1, so float32 round-off at the top of the
CDF can never yield index N.
"""

from __future__ import annotations

import torch
from torch import Tensor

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


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """ESS ``= 1 / sum(w^2)`` of (possibly unnormalised) log-weights ``[*B, N]`` -> ``[*B]``.

    Computed as ``exp(2 logsumexp(lw) - logsumexp(2 lw))``: invariant to adding a constant, finite
    for log-weights near ``-1e4`` in float32, and ``N`` (uniform) for a row of all ``-inf``.
    """
    lw = normalise(log_weights)
    return torch.exp(-torch.logsumexp(2.0 * lw, dim=-1))


def _weights64(log_weights: Tensor) -> Tensor:
    return normalise(log_weights.detach().double()).exp()


def _cdf(log_weights: Tensor) -> Tensor:
    cdf = torch.cumsum(_weights64(log_weights), dim=-1)
    cdf[..., -1] = 1.0  # exactly 1: no point can fall beyond the last particle
    return cdf


def _indices_from_counts_end(ends: Tensor) -> Tensor:
    """Ancestors from per-particle cumulative counts ``ends [*B, N]`` (``ends[..., -1] == N``).

    Particle ``j`` fills slots ``[ends[j-1], ends[j])``. A 1 is scattered at each interval end and a
    cumulative sum turns the markers into indices.
    """
    n = ends.shape[-1]
    marks = torch.zeros(*ends.shape[:-1], n + 1, dtype=torch.long, device=ends.device)
    marks.scatter_add_(-1, ends.clamp(0, n), torch.ones_like(ends))
    return torch.cumsum(marks[..., :n], dim=-1).clamp_(max=n - 1)


def _uniform(shape, device, generator) -> Tensor:
    return torch.rand(shape, generator=generator, device=device, dtype=torch.float64)


def systematic(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Systematic resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    n = log_weights.shape[-1]
    u = _uniform((*log_weights.shape[:-1], 1), log_weights.device, generator)
    # points (i + u)/N below cdf_j: i < N cdf_j - u  =>  count = ceil(N cdf_j - u), clipped.
    ends = torch.ceil(n * _cdf(log_weights) - u).clamp_(0, n).long()
    ends[..., -1] = n
    return _indices_from_counts_end(ends)


def stratified(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Stratified resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    n = log_weights.shape[-1]
    u = _uniform(log_weights.shape, log_weights.device, generator)
    scaled = n * _cdf(log_weights)
    # points below cdf_j: all k strata below floor(N cdf_j), plus stratum k's if (k + u_k) < N cdf_j.
    k = torch.floor(scaled).clamp_(0, n - 1).long()
    extra = (k.double() + u.gather(-1, k)) < scaled
    ends = (k + extra.long()).clamp_(0, n)
    ends[..., -1] = n
    return _indices_from_counts_end(ends)


def _multinomial_draws(weights: Tensor, num: int, generator) -> Tensor:
    flat = weights.reshape(-1, weights.shape[-1])
    empty = flat.sum(-1, keepdim=True) <= 0
    flat = torch.where(empty, torch.ones_like(flat), flat)
    idx = torch.multinomial(flat, num, replacement=True, generator=generator)
    return idx.reshape(*weights.shape[:-1], num)


def multinomial(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Multinomial resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    return _multinomial_draws(_weights64(log_weights), log_weights.shape[-1], generator)


def residual(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Residual resampling: ``[*B, N]`` log-weights -> ``[*B, N]`` ancestor indices."""
    n = log_weights.shape[-1]
    nw = n * _weights64(log_weights)
    floors = torch.floor(nw)
    det_ends = torch.cumsum(floors.long(), dim=-1)  # deterministic copies fill slots [0, S)
    num_det = det_ends[..., -1:]
    det = _indices_from_counts_end(det_ends)
    rest = _multinomial_draws(nw - floors, n, generator)
    slot = torch.arange(n, device=log_weights.device)
    return torch.where(slot < num_det, det, rest)


_FUNCTIONS = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial,
              "residual": residual}


def get(name: str):
    """The resampling function called ``name`` (one of :data:`SCHEMES`)."""
    try:
        return _FUNCTIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown resampling scheme {name!r}; expected one of {SCHEMES}") from None
