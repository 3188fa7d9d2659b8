"""Resampling schemes and the effective sample size (torchpf.resampling).

Random weight vectors come from hypothesis; every draw uses a seeded ``torch.Generator``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from torchpf import resampling

SCHEMES = resampling.SCHEMES
TOL = 1e-9  # float64 round-off allowed when comparing counts with floor/ceil of N w

weight_lists = st.lists(
    st.one_of(st.just(0.0), st.floats(1e-6, 1.0), st.floats(1e-300, 1e-6)), min_size=1, max_size=64
).filter(lambda w: sum(w) > 0)
seeds = st.integers(0, 2**31 - 1)


def _log(w, dtype=torch.float64):
    return torch.tensor(w, dtype=torch.float64).log().to(dtype)


def _counts(idx, n):
    return torch.stack([torch.bincount(row, minlength=n) for row in idx.reshape(-1, n)]).reshape(idx.shape)


def _normalised(w):
    w = torch.tensor(w, dtype=torch.float64)
    return w / w.sum()


@settings(max_examples=60, deadline=None)
@given(w=weight_lists, seed=seeds, scheme=st.sampled_from(SCHEMES))
def test_counts_sum_to_n_in_range_and_zero_weights_never_chosen(w, seed, scheme):
    n = len(w)
    lw = _log(w).expand(3, n)
    idx = resampling.get(scheme)(lw, torch.Generator().manual_seed(seed))
    assert idx.shape == (3, n) and idx.dtype == torch.long
    assert int(idx.min()) >= 0 and int(idx.max()) < n
    counts = _counts(idx, n)
    assert (counts.sum(-1) == n).all()
    zero = torch.tensor(w, dtype=torch.float64) == 0
    assert (counts[:, zero] == 0).all(), "a zero-weight particle was chosen"


@settings(max_examples=80, deadline=None)
@given(w=weight_lists, seed=seeds)
def test_systematic_counts_are_floor_or_ceil(w, seed):
    n = len(w)
    nw = n * _normalised(w)
    idx = resampling.systematic(_log(w).expand(4, n), torch.Generator().manual_seed(seed))
    counts = _counts(idx, n).double()
    assert (counts >= torch.floor(nw - TOL)).all() and (counts <= torch.ceil(nw + TOL)).all()


@settings(max_examples=80, deadline=None)
@given(w=weight_lists, seed=seeds)
def test_residual_counts_at_least_floor(w, seed):
    n = len(w)
    nw = n * _normalised(w)
    idx = resampling.residual(_log(w).expand(4, n), torch.Generator().manual_seed(seed))
    assert (_counts(idx, n).double() >= torch.floor(nw - TOL)).all()


@settings(max_examples=40, deadline=None)
@given(w=weight_lists, seed=seeds)
def test_stratified_counts_within_one_of_nw(w, seed):
    # Each stratum holds one point, so a particle's count differs from N w by less than 2.
    n = len(w)
    nw = n * _normalised(w)
    idx = resampling.stratified(_log(w).expand(4, n), torch.Generator().manual_seed(seed))
    assert ((_counts(idx, n).double() - nw).abs() < 2.0).all()


@pytest.mark.parametrize("scheme", ["systematic", "stratified"])
@pytest.mark.parametrize("n", [1, 2, 7, 100, 501])
def test_uniform_weights_give_identity(scheme, n):
    for dtype, lw in [(torch.float32, torch.zeros(16, n)), (torch.float64, torch.full((16, n), -3.0))]:
        idx = resampling.get(scheme)(lw.to(dtype), torch.Generator().manual_seed(n))
        assert torch.equal(idx, torch.arange(n).expand(16, n))


@pytest.mark.parametrize("scheme", SCHEMES)
def test_expected_counts_equal_n_w(scheme):
    # Mean counts over R rows with the same weights equal N w within 4 standard errors of the
    # multinomial (the schemes with lower variance pass the same bound more easily).
    g = torch.Generator().manual_seed(0)
    n, rows = 20, 4000
    w = torch.rand(n, generator=g, dtype=torch.float64) ** 3
    w[3] = 0.0
    w = w / w.sum()
    idx = resampling.get(scheme)(w.log().expand(rows, n), g)
    mean_counts = _counts(idx, n).double().mean(0)
    se = (n * w * (1 - w) / rows).sqrt()
    assert ((mean_counts - n * w).abs() <= 4 * se + 1e-12).all()


def _per_row_chi_square(scheme, rows=1000, n=400, heavy=8, seed=1):
    """Pearson's statistic of every row's offspring counts against that row's own ``N w``: ``[rows]``, with its
    degrees of freedom. Every row has weights of its own: ``heavy`` particles of its own share them (expected
    counts about 17-150 each), the rest weigh 0."""
    g = torch.Generator().manual_seed(seed)
    chosen = torch.rand(rows, n, generator=g).argsort(-1)[:, :heavy]
    w = torch.zeros(rows, n, dtype=torch.float64)
    w.scatter_(-1, chosen, torch.rand(rows, heavy, generator=g, dtype=torch.float64) + 0.5)
    w = w / w.sum(-1, keepdim=True)
    idx = resampling.get(scheme)(w.log(), g)
    counts = torch.zeros(rows, n, dtype=torch.float64).scatter_add_(-1, idx, torch.ones(rows, n, dtype=torch.float64))
    assert (counts.sum(-1) == n).all() and (counts[w == 0] == 0).all(), "a row drew from another row's weights"
    expected = n * w.gather(-1, chosen)
    return ((counts.gather(-1, chosen) - expected) ** 2 / expected).sum(-1), heavy - 1


def test_multinomial_counts_pass_a_chi_square_test_row_by_row():
    # Each row is one multinomial draw from its own weights: its statistic follows chi-square(df). Across rows,
    # their distribution must match chi-square(df) (Kolmogorov-Smirnov), the rows beyond the 95 % point must be
    # a binomial(rows, 5 %) count, and their sum (sensitive to a small bias shared by every row) follows
    # chi-square(rows df).
    chi2, df = _per_row_chi_square("multinomial")
    assert stats.kstest(chi2.numpy(), stats.chi2(df).cdf).pvalue > 1e-3
    exceed = int((chi2 > stats.chi2(df).ppf(0.95)).sum())
    assert stats.binomtest(exceed, chi2.numel(), 0.05).pvalue > 1e-3, exceed
    assert stats.chi2(chi2.numel() * df).sf(float(chi2.sum())) > 1e-3


@pytest.mark.parametrize("scheme", ["systematic", "stratified", "residual"])
def test_row_by_row_chi_square_has_power_against_low_variance_schemes(scheme):
    # The same test rejects schemes whose counts are too regular to be multinomial.
    chi2, df = _per_row_chi_square(scheme)
    assert stats.kstest(chi2.numpy(), stats.chi2(df).cdf).pvalue < 1e-9
    assert float(chi2.mean()) < 0.1 * df


def _systematic_reference(w, u):
    """Row-by-row numpy systematic resampling: points (i + u)/N located in the float64 CDF."""
    n = len(w)
    cdf = np.cumsum(w) / np.sum(w)
    return np.minimum(np.searchsorted(cdf, (np.arange(n) + u) / n, side="right"), n - 1)


def _stratified_reference(w, u):
    n = len(w)
    cdf = np.cumsum(w) / np.sum(w)
    return np.minimum(np.searchsorted(cdf, (np.arange(n) + u) / n, side="right"), n - 1)


@settings(max_examples=30, deadline=None)
@given(rows=st.lists(st.lists(st.floats(1e-3, 1.0), min_size=12, max_size=12), min_size=1, max_size=6),
       seed=seeds)
def test_batched_equals_row_by_row(rows, seed):
    w = torch.tensor(rows, dtype=torch.float64)
    b, n = w.shape
    lw = w.log()
    # the schemes draw their uniforms first from the generator: replay them for the reference
    u_sys = torch.rand((b, 1), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    u_str = torch.rand((b, n), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    got_sys = resampling.systematic(lw, torch.Generator().manual_seed(seed))
    got_str = resampling.stratified(lw, torch.Generator().manual_seed(seed))
    for r in range(b):
        assert np.array_equal(got_sys[r].numpy(), _systematic_reference(w[r].numpy(), float(u_sys[r])))
        assert np.array_equal(got_str[r].numpy(), _stratified_reference(w[r].numpy(), u_str[r].numpy()))
    # any batch shape gives the same as the flat batch, for every scheme
    for scheme in SCHEMES:
        f = resampling.get(scheme)
        flat = f(lw, torch.Generator().manual_seed(seed))
        if b % 2 == 0:
            nested = f(lw.reshape(2, b // 2, n), torch.Generator().manual_seed(seed))
            assert torch.equal(nested.reshape(b, n), flat)


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("u", [0.0, 1.0 - 2.0**-53, 0.5])
def test_float32_cdf_round_off_never_gives_index_n(scheme, u, monkeypatch):
    # float32 weights whose float32 cumulative sum stops short of 1 (1/7 summed: 0.99999994), with the
    # uniform forced to its extremes so the last point (N - 1 + U) / N rounds to 1.
    def extreme_uniform(shape, device, generator):
        return torch.full(shape, u, dtype=torch.float64, device=device)

    monkeypatch.setattr(resampling, "_uniform", extreme_uniform)
    short_of_one = 0
    g = torch.Generator().manual_seed(0)
    for n in (3, 7, 11, 49, 500, 1001):
        w32 = torch.rand(64, n, generator=g)
        w32 = w32 / w32.sum(-1, keepdim=True)
        w32 = w32[w32.cumsum(-1)[:, -1] < 1.0]  # the rows whose float32 CDF stops short of 1
        short_of_one += w32.shape[0]
        if w32.shape[0] == 0:
            continue
        for idx in (resampling.get(scheme)(w32.log()), resampling.get_from_weights(scheme)(w32)):
            assert int(idx.max()) <= n - 1 and int(idx.min()) >= 0
    assert short_of_one > 0  # the trap is really set


def test_all_minus_inf_rows_resample_uniformly():
    lw = torch.full((2, 5), -math.inf)
    lw[1] = torch.tensor([0.0, -1.0, -math.inf, -2.0, 0.5])
    for scheme in SCHEMES:
        idx = resampling.get(scheme)(lw, torch.Generator().manual_seed(0))
        assert int(idx.max()) < 5 and not (idx[1] == 2).any()
    assert torch.equal(resampling.systematic(lw[:1])[0], torch.arange(5))


def test_unknown_scheme_raises():
    with pytest.raises(ValueError, match="'bogus'"):
        resampling.get("bogus")
    with pytest.raises(ValueError, match="'bogus'"):
        resampling.get_from_weights("bogus")


# ---------------------------------------------------------------------------------------------
# Effective sample size
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 10, 500])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ess_uniform_is_n_and_one_hot_is_one(n, dtype):
    assert torch.allclose(resampling.effective_sample_size(torch.zeros(3, n, dtype=dtype)),
                          torch.full((3,), float(n), dtype=dtype))
    one_hot = torch.full((3, n), -math.inf, dtype=dtype)
    one_hot[:, n // 2] = 0.0
    assert torch.allclose(resampling.effective_sample_size(one_hot), torch.ones(3, dtype=dtype))


@settings(max_examples=50, deadline=None)
@given(w=weight_lists.filter(lambda w: max(w) > 1e-6), shift=st.floats(-1e3, 1e3))
def test_ess_invariant_to_adding_a_constant(w, shift):
    lw = _log(w)
    assert torch.allclose(resampling.effective_sample_size(lw + shift), resampling.effective_sample_size(lw),
                          rtol=1e-9)
    p = _normalised(w)
    assert math.isclose(float(resampling.effective_sample_size(lw)), float(1 / (p**2).sum()), rel_tol=1e-9)


def test_ess_finite_for_log_weights_near_minus_1e4_in_float32():
    g = torch.Generator().manual_seed(0)
    lw = -1e4 + torch.randn(4, 500, generator=g)
    ess = resampling.effective_sample_size(lw.float())
    assert torch.isfinite(ess).all() and (ess >= 1).all() and (ess <= 500).all()
    ref = resampling.effective_sample_size(lw.double())
    assert torch.allclose(ess.double(), ref, rtol=1e-3)


def test_ess_defined_when_every_weight_is_minus_inf():
    ess = resampling.effective_sample_size(torch.full((2, 7), -math.inf))
    assert not torch.isnan(ess).any() and torch.allclose(ess, torch.full((2,), 7.0))
