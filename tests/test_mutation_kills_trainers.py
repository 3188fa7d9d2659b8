"""Exact values for the trainers' statistics, verdicts and Q-update: every branch and key of what they return,
the boundaries of their comparisons and the messages of their errors, against hand computations. Written to kill
the mutants the behaviour tests let through (``tests/mutate.sh trainers.stats``; docs/MUTATION.md)."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
from scipy import stats as st

from trainers import stats

NAN, INF = math.nan, math.inf
X32 = np.float32([0.1, 0.2, 0.4, 0.7, 1.3])  # float32 values whose float32 mean/std/cumsum differ from float64's


def same(got: dict, want: dict) -> None:
    """``got`` has exactly ``want``'s keys and values: NaN where NaN, floats to 1e-12, the rest (ints, bools,
    None, strings) equal and of the same type."""
    assert list(got) == list(want)
    for k, w in want.items():
        g = got[k]
        if isinstance(w, float) and math.isnan(w):
            assert isinstance(g, float) and math.isnan(g), (k, g)
        elif isinstance(w, float):
            assert isinstance(g, float) and g == pytest.approx(w, rel=1e-12, abs=1e-15), (k, g, w)
        else:
            assert type(g) is type(w) and g == w, (k, g, w)


def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    z = float(st.norm.ppf(0.5 + confidence / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


# ---- intervals, sliding means, phase statistics --------------------------------------------------
@pytest.mark.parametrize("k, n", [(0, 1), (1, 1), (0, 7), (7, 7), (3, 7)])
def test_wilson_at_the_ends_of_the_range(k, n):
    assert stats.wilson_interval(k, n) == pytest.approx(wilson(k, n), abs=1e-12)
    assert stats.wilson_interval(k, n, confidence=0.8) == pytest.approx(wilson(k, n, 0.8), abs=1e-12)


@pytest.mark.parametrize("k, n", [(0, 0), (1, 0), (-1, 5), (6, 5), (0, -2)])
def test_wilson_refuses_impossible_counts_naming_them(k, n):
    with pytest.raises(ValueError, match=re.escape(f"need 0 <= k <= n and n > 0, got k={k!r}, n={n!r}")):
        stats.wilson_interval(k, n)


def test_mean_ci_every_branch_exactly():
    same(stats.mean_ci([]), {"n": 0, "mean": NAN, "std": NAN, "lo": NAN, "hi": NAN})
    same(stats.mean_ci([3.0]), {"n": 1, "mean": 3.0, "std": NAN, "lo": NAN, "hi": NAN})
    x = [1.0, 2.0, 4.0]
    sd = float(np.std(x, ddof=1))
    half = float(st.t.ppf(0.95, 2)) * sd / math.sqrt(3)
    same(stats.mean_ci(x, confidence=0.9), {"n": 3, "mean": 7 / 3, "std": sd, "lo": 7 / 3 - half, "hi": 7 / 3 + half})


def test_statistics_of_float32_values_are_computed_in_float64():
    """Returns come out of torch as float32 (``tensor.numpy()``): the statistics must not inherit that precision."""
    x64 = X32.astype(np.float64)
    assert stats.mean_ci(X32) == stats.mean_ci(x64)
    assert stats.phase_stats(X32, 2.0) == stats.phase_stats(x64, 2.0)
    assert stats.sliding_mean(X32, 2).tolist() == stats.sliding_mean(x64, 2).tolist()
    assert stats.sliding_mean(X32, 2).dtype == np.float64
    for paired in (True, False):
        assert stats.difference(X32, X32[::-1] * 2, paired) == stats.difference(x64, x64[::-1] * 2, paired)


def test_sliding_mean_windows_at_the_boundaries():
    assert stats.sliding_mean([1.0, 2.0, 4.0], 1).tolist() == [1.0, 2.0, 4.0]
    assert stats.sliding_mean([1.0, 2.0, 4.0], 3).tolist() == [7 / 3]  # as long as the data: one value
    assert stats.sliding_mean([1.0, 2.0, 4.0], 4).tolist() == []
    for w in (0, -1):
        with pytest.raises(ValueError, match=re.escape(f"window must be > 0, got {w!r}")):
            stats.sliding_mean([1.0, 2.0], w)


PHASE_KEYS = ("n", "mean", "variance", "std", "cv", "cv_meaningful", "n_eff", "min", "max")


def phase(n, mean, std, cv, meaningful, lo, hi, n_eff=None) -> dict:
    return dict(zip(PHASE_KEYS, (n, mean, std**2, std, cv, meaningful, float(n) if n_eff is None else n_eff, lo, hi)))


def test_phase_stats_every_branch_exactly():
    same(stats.phase_stats([], 2.0), phase(0, NAN, NAN, NAN, False, NAN, NAN))
    same(stats.phase_stats([5.0], 2.0), phase(1, 5.0, 0.0, 0.0, True, 5.0, 5.0))  # one value: a mean, no spread
    same(stats.phase_stats([0.0, 0.0], 2.0), phase(2, 0.0, 0.0, INF, False, 0.0, 0.0))  # zero mean: no CV
    same(stats.phase_stats([0.5, 1.5], 2.0), phase(2, 1.0, 0.5, 0.5, True, 0.5, 1.5))  # mean 1: a CV of std / 1
    same(stats.phase_stats([0.5, 0.5], 2.0), phase(2, 0.5, 0.0, 0.0, True, 0.5, 0.5))  # |mean| < 1 can be meaningful
    same(stats.phase_stats([-3.0, 1.0], 2.0), phase(2, -1.0, 2.0, 2.0, False, -3.0, 1.0))


def test_phase_stats_meaningful_exactly_at_zero_tol_standard_errors():
    """mean 1, std 1 over 4 values: |mean| is exactly 2 standard errors (2 * 1 / sqrt(4)), which counts."""
    assert stats.phase_stats([0.0, 2.0, 0.0, 2.0], zero_tol=2.0)["cv_meaningful"] is True
    assert stats.phase_stats([0.0, 2.0, 0.0, 2.0], zero_tol=2.0000001)["cv_meaningful"] is False
    # a large spread around a small mean: 1 < 2 * 11 / sqrt(2), not meaningful (however it is scaled)
    assert stats.phase_stats([-10.0, 12.0], zero_tol=2.0)["cv_meaningful"] is False


def test_sliding_mean_n_eff_by_hand():
    """n / (1 + 2 sum_{k < min(n, w)} (1 - k / n)(1 - k / w)): 4 values of a window of 2, 4 / (1 + 2 * 3/4 * 1/2);
    3 values of a window of 5, 3 / (1 + 2 * (2/3 * 4/5 + 1/3 * 3/5))."""
    assert stats.sliding_mean_n_eff(4, 2) == pytest.approx(4 / 1.75, rel=1e-12)
    assert stats.sliding_mean_n_eff(3, 5) == pytest.approx(3 / (1 + 2 * (2 / 3 * 4 / 5 + 1 / 3 * 3 / 5)), rel=1e-12)
    assert stats.sliding_mean_n_eff(7, 1) == 7.0 and stats.sliding_mean_n_eff(1, 9) == 1.0
    assert stats.sliding_mean_n_eff(0, 3) == 0.0 and stats.sliding_mean_n_eff(-2, 3) == 0.0
    for w in (0, -1):
        with pytest.raises(ValueError, match=re.escape(f"window must be > 0, got {w!r}")):
            stats.sliding_mean_n_eff(5, w)


def test_phase_stats_of_a_sliding_mean_exactly_at_zero_tol_standard_errors():
    """[0, 2, 0, 2] as a sliding mean of window 2: mean 1, std 1, n_eff 4 / 1.75, so |mean| is sqrt(n_eff)
    standard errors: meaningful at that zero_tol, not just above it (as raw values: 2 standard errors)."""
    x, n_eff = [0.0, 2.0, 0.0, 2.0], 4 / 1.75
    same(stats.phase_stats(x, zero_tol=2.0, window=2), phase(4, 1.0, 1.0, 1.0, False, 0.0, 2.0, n_eff))
    assert stats.phase_stats(x, zero_tol=math.sqrt(n_eff) * (1 - 1e-9), window=2)["cv_meaningful"] is True
    assert stats.phase_stats(x, zero_tol=math.sqrt(n_eff) * (1 + 1e-9), window=2)["cv_meaningful"] is False
    same(stats.phase_stats([], 2.0, window=3), phase(0, NAN, NAN, NAN, False, NAN, NAN, 0.0))


def test_cv_meaningful_every_branch():
    assert stats.cv_meaningful(1.0, 1.0, 4, 2.0) is True  # exactly 2 standard errors counts
    assert stats.cv_meaningful(-1.0, 1.0, 4, 2.0) is True  # |mean|
    assert stats.cv_meaningful(1.0, 1.0, 4, 2.0 + 1e-9) is False
    assert stats.cv_meaningful(1.0, 0.0, 1, 2.0) is True  # no spread: any nonzero mean
    for mean, std, n in ((0.0, 0.0, 4), (1.0, 1.0, 0), (NAN, 1.0, 4), (1.0, NAN, 4), (INF, 1.0, 4)):
        assert stats.cv_meaningful(mean, std, n, 2.0) is False, (mean, std, n)
    assert stats.cv_meaningful(1.0, 1.0, 4, 1.5, window=2) is True  # sqrt(n_eff) = sqrt(4 / 1.75) = 1.512
    assert stats.cv_meaningful(1.0, 1.0, 4, 1.52, window=2) is False


# ---- differences ----------------------------------------------------------------------------
def diff_out(n_a, n_b, paired, confidence=0.95, **values) -> dict:
    return {"n_a": n_a, "n_b": n_b, "paired": paired, "confidence": confidence, **values}


def test_difference_with_an_empty_arm_is_nan_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for a, b, paired in (([], [1.0, 2.0], False), ([1.0, 2.0], [], False), ([], [], True)):
            same(stats.difference(a, b, paired),
                 diff_out(len(a), len(b), paired, diff=NAN, lo=NAN, hi=NAN, p=NAN, effect_size=NAN))


def test_difference_with_one_value_in_an_arm_has_a_difference_and_no_interval():
    nan_rest = {"lo": NAN, "hi": NAN, "p": NAN, "effect_size": NAN}
    same(stats.difference([1.0], [0.0, 1.0], False), diff_out(1, 2, False, diff=0.5, **nan_rest))
    same(stats.difference([0.0, 1.0], [2.0], False), diff_out(2, 1, False, diff=-1.5, **nan_rest))
    same(stats.difference([3.0], [1.0], True), diff_out(1, 1, True, diff=2.0, **nan_rest))


def test_paired_difference_without_spread():
    """Every seed differs by the same amount: the interval is that amount and the effect infinite."""
    same(stats.difference([2.0, 3.0, 5.0], [1.0, 2.0, 4.0], True),
         diff_out(3, 3, True, diff=1.0, lo=1.0, hi=1.0, p=0.0, effect_size=INF))
    same(stats.difference([1.0, 2.0, 4.0], [2.0, 3.0, 5.0], True),
         diff_out(3, 3, True, diff=-1.0, lo=-1.0, hi=-1.0, p=0.0, effect_size=-INF))
    same(stats.difference([1.0, 2.0], [1.0, 2.0], True), diff_out(2, 2, True, diff=0.0, lo=0.0, hi=0.0, p=1.0,
                                                                   effect_size=0.0))


def test_paired_difference_needs_equal_arms():
    msg = "a paired difference needs as many values in each arm, got 2 and 3"
    with pytest.raises(ValueError, match=re.escape(msg)):
        stats.difference([1.0, 2.0], [1.0, 2.0, 3.0], paired=True)


def test_welch_difference_by_hand():
    a, b = np.array([5.0, 6.0, 8.0, 9.5]), np.array([4.0, 4.5, 4.0, 6.0, 3.0, 5.5])
    va, vb, na, nb = a.var(ddof=1), b.var(ddof=1), a.size, b.size
    se = math.sqrt(va / na + vb / nb)
    df = (va / na + vb / nb) ** 2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    d = a.mean() - b.mean()
    half = float(st.t.ppf(0.95, df)) * se
    pooled = math.sqrt(((na - 1) * va + (nb - 1) * vb) / (na + nb - 2))
    same(stats.difference(a, b, paired=False, confidence=0.9),
         diff_out(4, 6, False, 0.9, diff=d, lo=d - half, hi=d + half, p=float(2 * st.t.sf(d / se, df)),
                  effect_size=d / pooled))


def test_paired_difference_by_hand_at_another_confidence():
    a, b = np.array([5.0, 6.0, 7.0, 9.0]), np.array([4.0, 4.5, 6.0, 7.0])
    d = a - b
    sd = d.std(ddof=1)
    half = float(st.t.ppf(0.9, 3)) * sd / 2
    t = d.mean() / (sd / 2)
    same(stats.difference(a, b, paired=True, confidence=0.8),
         diff_out(4, 4, True, 0.8, diff=d.mean(), lo=d.mean() - half, hi=d.mean() + half,
                  p=float(2 * st.t.sf(t, 3)), effect_size=d.mean() / sd))


def test_paired_difference_of_two_seeds_has_an_interval():
    a, b = np.array([3.0, 5.0]), np.array([1.0, 2.0])  # differences 2 and 3: mean 2.5, sd sqrt(0.5), df 1
    half = float(st.t.ppf(0.975, 1)) * math.sqrt(0.5) / math.sqrt(2)
    t = 2.5 / (math.sqrt(0.5) / math.sqrt(2))
    same(stats.difference(a, b, paired=True), diff_out(2, 2, True, diff=2.5, lo=2.5 - half, hi=2.5 + half,
                                                        p=float(2 * st.t.sf(t, 1)), effect_size=2.5 / math.sqrt(0.5)))


def test_unpaired_difference_without_spread_has_an_infinite_or_zero_effect():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns about the zero variance
        assert stats.difference([2.0, 2.0], [1.0, 1.0], False)["effect_size"] == INF
        assert stats.difference([1.0, 1.0], [2.0, 2.0], False)["effect_size"] == -INF
        assert stats.difference([1.0, 1.0], [1.0, 1.0], False)["effect_size"] == 0.0


@pytest.mark.parametrize("ka, na, kb, nb", [(30, 50, 10, 80), (3, 40, 25, 30)])
def test_proportion_difference_by_hand(ka, na, kb, nb):
    for confidence in (0.95, 0.8):
        pa, pb = ka / na, kb / nb
        (la, ua), (lb, ub) = wilson(ka, na, confidence), wilson(kb, nb, confidence)
        pooled = (ka + kb) / (na + nb)
        z = abs(pa - pb) / math.sqrt(pooled * (1 - pooled) * (1 / na + 1 / nb))
        same(stats.proportion_difference(ka, na, kb, nb, confidence),
             diff_out(na, nb, False, confidence, diff=pa - pb,
                      lo=pa - pb - math.sqrt((pa - la) ** 2 + (ub - pb) ** 2),
                      hi=pa - pb + math.sqrt((ua - pa) ** 2 + (pb - lb) ** 2),
                      p=math.erfc(z / math.sqrt(2)),
                      effect_size=2 * math.asin(math.sqrt(pa)) - 2 * math.asin(math.sqrt(pb))))


@pytest.mark.parametrize("k", [0, 1])
def test_proportion_difference_of_two_certain_arms(k):
    """Both arms all failures (or all successes): no spread, no difference, p = 1."""
    r = stats.proportion_difference(k * 20, 20, k * 30, 30)
    assert (r["diff"], r["p"], r["effect_size"]) == (0.0, 1.0, 0.0)
    assert r["lo"] < 0 < r["hi"]


# ---- multiplicity, equivalence, counts ----------------------------------------------------------------
def test_holm_exactly():
    """By hand: 0.04, 0.001, 0.02, 0.03 sorted are 0.001, 0.02, 0.03, 0.04, times 4, 3, 2, 1: 0.004, 0.06, 0.06,
    0.04 -> carried forward 0.004, 0.06, 0.06, 0.06; ties keep their order."""
    got = stats.holm([0.04, 0.001, 0.02, 0.03])
    assert got.dtype == np.float64 and got.tolist() == pytest.approx([0.06, 0.004, 0.06, 0.06], rel=1e-12)
    assert stats.holm([0.02, 0.02]).tolist() == pytest.approx([0.04, 0.04])
    assert stats.holm([0.0, 1.0]).tolist() == [0.0, 1.0]  # the ends of the range
    assert stats.holm([0.3, 0.4]).tolist() == pytest.approx([0.6, 0.6])
    assert stats.holm([0.51, 0.9]).tolist() == [1.0, 1.0]
    got = stats.holm([NAN, 0.01, NAN, 0.02, 0.03])
    assert np.isnan(got[[0, 2]]).all() and got[[1, 3, 4]].tolist() == pytest.approx([0.03, 0.04, 0.04])
    for bad in ([-0.1], [1.01]):
        with pytest.raises(ValueError, match=re.escape(f"got p_values={bad!r}")):
            stats.holm(bad)
    with pytest.raises(ValueError, match=re.escape("p_values must be one-dimensional, got shape (1, 2)")):
        stats.holm([[0.1, 0.2]])


TOST_KEYS = ("n_a", "n_b", "paired", "margin", "alpha", "confidence", "diff", "lo", "hi", "p_lower", "p_upper", "p",
             "equivalent")


def test_tost_paired_and_welch_by_hand():
    a, b = np.array([5.0, 6.1, 7.0, 9.2]), np.array([5.1, 6.0, 7.2, 9.0])
    d = a - b
    se = d.std(ddof=1) / 2
    pl, pu = float(st.t.sf((d.mean() + 0.5) / se, 3)), float(st.t.cdf((d.mean() - 0.5) / se, 3))
    half = float(st.t.ppf(0.9, 3)) * se  # alpha 0.1: the 80 % interval
    same(stats.tost(a, b, 0.5, paired=True, alpha=0.1),
         dict(zip(TOST_KEYS, (4, 4, True, 0.5, 0.1, 0.8, d.mean(), d.mean() - half, d.mean() + half, pl, pu,
                              max(pl, pu), max(pl, pu) < 0.1))))
    b = np.array([4.0, 4.5, 4.0, 6.0, 3.0, 5.5])
    va, vb = a.var(ddof=1) / 4, b.var(ddof=1) / 6
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 5)
    diff = a.mean() - b.mean()
    pl, pu = float(st.t.sf((diff + 4.0) / se, df)), float(st.t.cdf((diff - 4.0) / se, df))
    half = float(st.t.ppf(0.95, df)) * se
    same(stats.tost(a, b, 4.0, paired=False),
         dict(zip(TOST_KEYS, (4, 6, False, 4.0, 0.05, 0.9, diff, diff - half, diff + half, pl, pu, max(pl, pu),
                              max(pl, pu) < 0.05))))


def test_tost_without_spread_or_values():
    # every seed differs by exactly 0.5: inside a margin of 1, not inside a margin of 0.5 (the bound is excluded)
    inside = stats.tost([1.5, 2.5, 3.5], [1.0, 2.0, 3.0], 1.0, paired=True)
    assert (inside["p_lower"], inside["p_upper"], inside["p"], inside["equivalent"]) == (0.0, 0.0, 0.0, True)
    assert (inside["lo"], inside["hi"]) == (0.5, 0.5)
    edge = stats.tost([1.5, 2.5, 3.5], [1.0, 2.0, 3.0], 0.5, paired=True)
    assert (edge["p_lower"], edge["p_upper"], edge["equivalent"]) == (0.0, 1.0, False)
    below = stats.tost([0.0, 0.0], [1.0, 1.0], 1.0, paired=False)  # -1 is on the lower bound: not inside
    assert (below["p_lower"], below["p_upper"], below["equivalent"]) == (1.0, 0.0, False)
    one = stats.tost([1.0], [1.0, 2.0], 1.0, paired=False)
    same(one, dict(zip(TOST_KEYS, (1, 2, False, 1.0, 0.05, 0.9, -0.5, NAN, NAN, NAN, NAN, NAN, False))))
    assert math.isnan(stats.tost([], [1.0, 2.0], 1.0, paired=False)["diff"])
    for margin in (0.0, -1.0, NAN):
        with pytest.raises(ValueError, match=re.escape(f"got margin={margin!r}")):
            stats.tost([1.0, 2.0], [1.0, 2.0], margin, paired=True)
    for alpha in (0.0, 0.5):
        with pytest.raises(ValueError, match=re.escape(f"got alpha={alpha!r}")):
            stats.tost([1.0, 2.0], [1.0, 2.0], 1.0, paired=True, alpha=alpha)
    with pytest.raises(ValueError, match="got 2 and 3"):
        stats.tost([1.0, 2.0], [1.0, 2.0, 3.0], 1.0, paired=True)


def test_fisher_exact_exactly():
    """2 of 6 against 5 of 6, 7 successes in all: the first arm holds x = 1..6 of them in C(6, x) C(6, 7 - x) of the
    C(12, 7) = 792 ways, 6, 90, 300, 300, 90, 6; the two-sided p sums those no likelier than the observed 90:
    (6 + 90 + 90 + 6) / 792."""
    r = stats.fisher_exact(2, 6, 5, 6, confidence=0.9)
    want = stats.proportion_difference(2, 6, 5, 6, confidence=0.9)
    assert list(r) == [*want, "k_a", "k_b", "odds_ratio"]
    assert {k: r[k] for k in want} == {**want, "p": r["p"]}
    assert r["p"] == pytest.approx(float(st.fisher_exact([[2, 4], [5, 1]]).pvalue), rel=1e-12)
    assert r["p"] == pytest.approx((6 + 90 + 90 + 6) / 792, rel=1e-9)
    assert r["odds_ratio"] == pytest.approx(2 * 1 / (4 * 5)) and (r["k_a"], r["k_b"]) == (2, 5)
    for args, name in (((0, 0, 1, 2), "n_a=0"), ((3, 2, 1, 2), "k_a=3"), ((1, 2, -1, 2), "k_b=-1"),
                       ((1, 2, 1, 0), "n_b=0")):
        with pytest.raises(ValueError, match=re.escape(name)):
            stats.fisher_exact(*args)


# ---- power, seeds to decide and verdicts -------------------------------------------------------------
def power_by_hand(e: float, n: float, paired: bool, alpha: float = 0.05) -> float:
    df, nc = (n - 1, abs(e) * math.sqrt(n)) if paired else (2 * n - 2, abs(e) * math.sqrt(n / 2))
    c = float(st.t.ppf(1 - alpha / 2, df))
    return float(st.nct.sf(c, df, nc)) + float(st.nct.sf(c, df, -nc))


def first_n(e: float, paired: bool, confidence: float, power: float = 0.8) -> int:
    """The defining property, searched by hand: the first n whose power reaches ``power``."""
    n = 2
    while power_by_hand(e, n, paired, 1 - confidence) < power:
        n += 1
    return n


@pytest.mark.parametrize("paired", [True, False])
def test_t_test_power_by_hand(paired):
    for e, n, alpha in ((0.5, 10, 0.05), (-1.2, 3, 0.01), (0.3, 57.5, 0.1)):
        assert stats.t_test_power(e, n, paired, alpha) == pytest.approx(power_by_hand(e, n, paired, alpha), rel=1e-12)
    ns = np.arange(2, 10_001)
    got = stats.t_test_power(0.5, ns, paired)
    assert isinstance(got, np.ndarray) and np.isfinite(got).all() and np.all(np.diff(got) >= 0)  # no NaN in the tail
    assert isinstance(stats.t_test_power(0.5, 10, paired), float)
    assert stats.t_test_power(0.0, 10, paired) == pytest.approx(0.05, rel=1e-9)  # no effect: the test's size


@pytest.mark.parametrize("paired", [True, False])
def test_seeds_to_decide_by_hand(paired):
    for e, confidence, power in ((100.0, 0.95, 0.8), (1.5, 0.95, 0.8), (0.8, 0.9, 0.8), (-0.8, 0.9, 0.5),
                                 (0.8, 0.99, 0.9)):
        assert stats.seeds_to_decide(e, paired, confidence, power) == first_n(e, paired, confidence, power)
    assert stats.seeds_to_decide(100.0, paired) == 2  # a huge effect decides with the fewest seeds there can be
    n = first_n(0.8, paired, 0.95)
    assert stats.seeds_to_decide(0.8, paired, limit=n) == n and stats.seeds_to_decide(0.8, paired, limit=n - 1) is None
    for e in (0.0, INF, -INF, NAN):
        assert stats.seeds_to_decide(e, paired) is None
    for power in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match=re.escape(f"got power={power!r}")):
            stats.seeds_to_decide(0.5, paired, power=power)


@pytest.mark.parametrize("paired", [True, False])
@pytest.mark.parametrize("n", [3, 7, 10_000])
def test_seeds_to_decide_at_the_boundary(paired, n):
    """The effect whose power at n seeds is exactly 80 %: just above it is decided at n, just below at n + 1 (past
    the default limit of 10 000 seeds: no answer)."""
    from scipy import optimize

    e = optimize.brentq(lambda e: power_by_hand(e, n, paired) - 0.8, 1e-4, 100, xtol=1e-14)
    assert stats.seeds_to_decide(e * (1 + 1e-7), paired) == n
    assert stats.seeds_to_decide(e * (1 - 1e-7), paired) == (n + 1 if n < 10_000 else None)


def claimed(p, diff=1.0, effect=1.0, paired=True, confidence=0.95) -> dict:
    return {"diff": diff, "lo": NAN, "hi": NAN, "p": p, "effect_size": effect, "paired": paired,
            "confidence": confidence}


def decided(verdict, p, seeds=None) -> dict:
    return {"verdict": verdict, "p_adjusted": p, "seeds_to_decide": seeds}


def test_verdict_rule_on_constructed_p_values():
    same(stats.verdict(claimed(0.01)), decided("supported", 0.01))
    same(stats.verdict(claimed(0.01, diff=-2.0)), decided("contradicted", 0.01))
    same(stats.verdict(claimed(0.01), higher_is_better=False), decided("contradicted", 0.01))
    same(stats.verdict(claimed(0.01, diff=-2.0), higher_is_better=False), decided("supported", 0.01))
    # 0.05 itself does not count; the adjusted p decides, not the raw one
    same(stats.verdict(claimed(0.05, effect=0.8)), decided("inconclusive", 0.05, stats.seeds_to_decide(0.8, True)))
    same(stats.verdict(claimed(0.01), p_adjusted=0.05), decided("inconclusive", 0.05, stats.seeds_to_decide(1.0, True)))
    same(stats.verdict(claimed(0.3), p_adjusted=0.049), decided("supported", 0.049))
    # the seeds to decide at alpha / family size, for the claim's pairing
    same(stats.verdict(claimed(0.2, effect=0.8, paired=False), family_size=4),
         decided("inconclusive", 0.2, stats.seeds_to_decide(0.8, False, 1 - 0.05 / 4)))
    same(stats.verdict(claimed(0.07), alpha=0.1), decided("supported", 0.07))
    same(stats.verdict(claimed(0.2), alpha=0.1, family_size=2),
         decided("inconclusive", 0.2, stats.seeds_to_decide(1.0, True, 1 - 0.1 / 2)))
    # no direction, no p-value, no effect size: nothing decided
    same(stats.verdict(claimed(0.0, diff=0.0, effect=0.0)), decided("inconclusive", 0.0))
    for p in (NAN, None):
        same(stats.verdict(claimed(p)), decided("inconclusive", NAN))
    same(stats.verdict(claimed(0.01, diff=NAN)), decided("inconclusive", 0.01, stats.seeds_to_decide(1.0, True)))
    same(stats.verdict({**claimed(0.5), "effect_size": None}), decided("inconclusive", 0.5))


def test_equivalence_verdict_on_constructed_p_values():
    same(stats.equivalence_verdict({"p": 0.01}), decided("equivalent", 0.01))
    same(stats.equivalence_verdict({"p": 0.01}, p_adjusted=0.05), decided("not shown equivalent", 0.05))
    same(stats.equivalence_verdict({"p": 0.07}, alpha=0.1), decided("equivalent", 0.07))
    for p in (NAN, None):
        same(stats.equivalence_verdict({"p": p}), decided("not shown equivalent", NAN))


# ---- the report's cells, claims and verdicts ------------------------------------------------------
def test_report_cells_exactly():
    from trainers import report

    m = stats.mean_ci([0.2, 0.6])
    same(report.ci([0.2, None, 0.6], note="n"), {**m, "pct": False, "note": "n"})  # None: a run without the value
    same(report.ci([0.2, 0.6], pct=True), {**m, "lo": 0.0, "hi": 1.0, "pct": True, "note": ""})
    same(report.ci([0.2, 0.6], low=-1.0), {**m, "lo": -1.0, "pct": False, "note": ""})
    same(report.ci([0.2, 0.6], low=-100.0), {**m, "pct": False, "note": ""})  # clipped only where it passes the bound
    same(report.ci([0.7, 0.8, 0.75], pct=True), {**stats.mean_ci([0.7, 0.8, 0.75]), "pct": True, "note": ""})
    same(report.ci([1.0], pct=True, low=0.5), {**stats.mean_ci([1.0]), "pct": True, "note": ""})  # NaN stays NaN
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same(report.ci([0.5], low=0.0), {**stats.mean_ci([0.5]), "pct": False, "note": ""})


def eval_run(seed: int, rate: float, episodes: int = 200, **metrics) -> dict:
    k = round(rate * episodes)
    return {"config": {"seed": seed},
            "metrics": {"eval": {"success_rate": k / episodes, "successes": k, "episodes": episodes,
                                 "ci95": list(stats.wilson_interval(k, episodes))}, **metrics}}


def test_success_cell_one_seed_is_its_wilson_interval():
    from trainers import report

    r = eval_run(0, 0.3)
    lo, hi = stats.wilson_interval(60, 200)
    same(report.success_cell([r]), {"n": 1, "mean": 0.3, "lo": lo, "hi": hi, "pct": True, "note": "1 seed, Wilson"})
    runs = [eval_run(0, 0.3), eval_run(1, 0.5)]
    same(report.success_cell(runs), report.ci([0.3, 0.5], pct=True))


def rate(r):
    return r["metrics"]["eval"]["success_rate"]


def counts(r):
    return r["metrics"]["eval"]["successes"], r["metrics"]["eval"]["episodes"]


def test_claim_pairs_the_arms_by_seed():
    """Seeds listed in different orders: the paired difference matches each seed with itself."""
    from trainers import report

    a = [eval_run(2, 0.9), eval_run(0, 0.5), eval_run(1, 0.7)]
    b = [eval_run(0, 0.4), eval_run(1, 0.65), eval_run(2, 0.7)]
    c = report.claim("x.id", "A beats B", "rate", ("pf", a), ("none", b), rate, pct=True, counts=counts, low=0.0)
    want = stats.difference([0.5, 0.7, 0.9], [0.4, 0.65, 0.7], paired=True)
    assert list(c) == ["id", "claim", "measure", "higher_is_better", "pct", "a", "b", "difference", "method", "kind",
                       "p", "verdict", "p_adjusted", "seeds_to_decide", "family_size"]
    assert (c["id"], c["claim"], c["measure"], c["higher_is_better"], c["pct"]) == ("x.id", "A beats B", "rate", True,
                                                                                    True)
    same(c["difference"], want)
    same(c["a"], {"arm": "pf", **report.ci([0.5, 0.7, 0.9], True, low=0.0)})
    same(c["b"], {"arm": "none", **report.ci([0.4, 0.65, 0.7], True, low=0.0)})
    assert c["method"] == "paired t over seeds" and c["kind"] == "difference" and c["p"] == want["p"]
    assert {k: c[k] for k in ("verdict", "p_adjusted", "seeds_to_decide")} == stats.verdict(want)
    assert c["family_size"] == 1  # alone until the report adjusts it over its family


def test_claim_over_different_seeds_is_welch_and_keeps_the_direction():
    from trainers import report

    a = [eval_run(0, 0.2), eval_run(1, 0.3), eval_run(2, 0.25)]
    b = [eval_run(3, 0.6), eval_run(4, 0.7), eval_run(5, 0.65)]
    c = report.claim("x", "t", "m", ("pf", a), ("none", b), rate, higher_is_better=False)
    want = stats.difference([0.2, 0.3, 0.25], [0.6, 0.7, 0.65], paired=False)
    same(c["difference"], want)
    assert c["method"] == "Welch t over seeds" and c["higher_is_better"] is False and c["pct"] is False
    assert c["verdict"] == "supported" == stats.verdict(want, higher_is_better=False)["verdict"]
    same(c["a"], {"arm": "pf", **report.ci([0.2, 0.3, 0.25])})
    # same seeds, in one arm only one run: not paired
    c = report.claim("x", "t", "m", ("pf", a[:1]), ("none", [eval_run(0, 0.6), eval_run(1, 0.7)]), rate)
    assert c["method"] == "one run in an arm: no interval" and c["difference"]["paired"] is False
    c = report.claim("x", "t", "m", ("pf", a[:1]), ("none", [eval_run(0, 0.6)]), rate)
    assert c["method"] == "one run in an arm: no interval" and c["difference"]["paired"] is False
    assert c["verdict"] == "inconclusive"


def test_claim_with_one_seed_pools_the_evaluation_episodes():
    from trainers import report

    a = [eval_run(0, 0.3, episodes=100)]
    b = [eval_run(0, 0.6, episodes=100), eval_run(1, 0.5, episodes=300)]
    c = report.claim("x", "t", "m", ("pf", a), ("none", b), rate, pct=True, counts=counts)
    want = stats.proportion_difference(30, 100, 60 + 150, 400)
    same(c["difference"], want)
    assert c["method"] == "Newcombe interval over evaluation episodes"
    assert c["verdict"] == "contradicted" == stats.verdict(want)["verdict"]
    c = report.claim("x", "t", "m", ("none", b), ("pf", a), rate, pct=True, counts=counts)
    same(c["difference"], stats.proportion_difference(210, 400, 30, 100))


def test_not_tested_and_both_tasks_exactly():
    from trainers import report

    assert report.not_tested("n.p", "a claim", "why not") == {"id": "n.p", "claim": "a claim", "verdict": "not tested",
                                                              "why": "why not"}
    q = {"id": "qtable.success", "verdict": "supported"}
    n1 = {"id": "neat.retest.pf-vs-none@deterministic/10/25", "verdict": "contradicted"}
    n2 = {"id": "neat.retest.pf-vs-none@deterministic/20/50", "verdict": "supported"}
    act = {"id": "neat.retest.pf-vs-none@actuation/20/50", "verdict": "contradicted"}
    other = {"id": "neat.robust.pf-vs-none@deterministic/20/50", "verdict": "contradicted"}
    pose = {"id": "neat.retest.pose-vs-none@deterministic/20/50", "verdict": "contradicted"}
    text = ("Both tasks: a gap between filtered and unfiltered runs (state estimation is a critical component, "
            "not preprocessing)")
    assert report.both_tasks([q, n1, n2, act, other, pose]) == {
        "id": "both_tasks", "claim": text, "from": ["qtable.success", n2["id"]], "verdict": "supported",
        "why": f"qtable.success: supported; {n2['id']}: supported"}
    assert report.both_tasks([q, act])["from"] == ["qtable.success", act["id"]]  # no deterministic car: any car
    for qv, nv, want in (("supported", "inconclusive", "inconclusive"),
                         ("inconclusive", "supported", "inconclusive"),
                         ("contradicted", "supported", "contradicted"),
                         ("inconclusive", "contradicted", "contradicted"),
                         ("inconclusive", "inconclusive", "inconclusive")):
        got = report.both_tasks([{**q, "verdict": qv}, {**n2, "verdict": nv}])
        assert got["verdict"] == want and got["why"] == f"qtable.success: {qv}; {n2['id']}: {nv}"
    assert report.both_tasks([n1, n2]) is None and report.both_tasks([q, other, pose]) is None


def test_holm_adjust_decides_the_tested_claims_once_over_the_family():
    """Three tested claims (one without a p-value), two untested: the family is the two with a p-value."""
    from trainers import report

    a, b = [eval_run(s, r) for s, r in enumerate((0.5, 0.7, 0.9))], [eval_run(s, r) for s, r in enumerate((0.4, 0.6,
                                                                                                         0.85))]
    diff = report.claim("d", "A beats B", "rate", ("pf", a), ("none", b), rate, pct=True)
    level = report.equivalence_claim("e", "A and B are level", "rate", ("pf", a), ("kf", b), rate, margin=0.5)
    lone = report.claim("l", "one run", "rate", ("pf", a[:1]), ("none", b[:1]), rate)
    untested = [report.not_tested("n", "x", "y"), {"id": "r", "claim": "runs", "verdict": "runs", "why": "w"}]
    claims = [diff, untested[0], level, lone, untested[1]]
    assert report.holm_adjust(claims) == 2
    adjusted = stats.holm([diff["p"], level["p"]])
    assert (diff["p_adjusted"], level["p_adjusted"]) == pytest.approx(tuple(adjusted))
    assert diff["family_size"] == level["family_size"] == lone["family_size"] == 2
    assert diff["verdict"] == stats.verdict(diff["difference"], True, adjusted[0], 2)["verdict"]
    assert level["verdict"] == stats.equivalence_verdict(level["equivalence"], adjusted[1])["verdict"] == "equivalent"
    assert lone["verdict"] == "inconclusive" and math.isnan(lone["p_adjusted"])
    assert untested == claims[1:2] + claims[4:] and all("p_adjusted" not in c for c in untested)


def test_count_cell_and_learned_claim_exactly():
    from trainers import report

    lo, hi = stats.wilson_interval(2, 5)
    same(report.count_cell(2, 5, "runs learned"), {"n": 5, "mean": 0.4, "lo": lo, "hi": hi, "pct": True,
                                                   "note": "2 of 5 runs learned"})
    same(report.count_cell(0, 0, "runs"), {"n": 0, "mean": NAN, "lo": NAN, "hi": NAN, "pct": True,
                                           "note": "0 of 0 runs"})
    runs = [{"config": {"seed": s}, "metrics": {"success_rate": r}} for s, r in enumerate((0.5, 0.49, 0.9, 0.0))]
    c = report.learned_claim("x", "A learns more", ("pf", runs[:3]), ("none", runs[3:]), report.learned)
    same(c["difference"], stats.fisher_exact(2, 3, 0, 1))  # 0.5 counts as learned, 0.49 does not
    assert (c["a"]["note"], c["b"]["note"], c["kind"], c["p"]) == ("2 of 3 runs learned", "0 of 1 runs learned",
                                                                    "difference", c["difference"]["p"])
    assert c["measure"] == "runs that learned (final greedy success >= 50%)" and c["higher_is_better"] is True


# ---- the Q-update, epsilon and the state index -----------------------------------------------------
def test_q_update_by_hand_returns_the_td_errors():
    import torch

    from trainers import qtable

    q = torch.tensor([[1.0, 2.0, -1.0], [0.5, -3.0, 4.0], [0.0, 0.0, 0.0]])  # float32 table, float64 rewards
    s, a, s_next = torch.tensor([0, 1, 0, 2]), torch.tensor([1, 2, 1, 0]), torch.tensor([1, 0, 2, 1])
    r = torch.tensor([1.0, -1.0, 0.5, 2.0], dtype=torch.float64)
    terminated = torch.tensor([False, False, True, False])
    alpha, gamma = 0.25, 0.8
    # TD errors from the table before the step: r + gamma * max Q(s') (0 when terminated) - Q(s, a)
    want_delta = torch.tensor([1 + 0.8 * 4 - 2, -1 + 0.8 * 2 - 4, 0.5 - 2, 2 + 0.8 * 4 - 0])
    want = q.clone()
    want[0, 1] += alpha * (want_delta[0] + want_delta[2]) / 2  # hit twice: alpha x the mean of its errors
    want[1, 2] += alpha * want_delta[1]
    want[2, 0] += alpha * want_delta[3]
    delta = qtable.q_update(q, s, a, r, s_next, terminated, alpha, gamma)
    assert delta.dtype == torch.float32
    torch.testing.assert_close(delta, want_delta, rtol=0, atol=1e-6)
    torch.testing.assert_close(q, want, rtol=0, atol=1e-6)


def test_epsilon_schedule_by_hand():
    from trainers import qtable

    cfg = {"epsilon_start": 0.5, "epsilon_end": 0.02, "episodes": 40}
    for finished, frac in ((0, 0.0), (10, 0.25), (40, 1.0), (41, 1.0), (400, 1.0)):  # past the run: epsilon_end
        assert qtable.epsilon_at(cfg, finished) == pytest.approx(0.5 * 0.04 ** frac, rel=1e-12)


def test_state_index_by_hand():
    """Domain [-5, 5] with 21 points per axis: a cell per half unit, the estimate rounded to the nearest and
    clamped into the grid."""
    from types import SimpleNamespace

    import torch

    from trainers import qtable

    grid = SimpleNamespace(lo=-5.0, hi=5.0, num_nodes=3)
    obs = torch.tensor([[-5.0, -5.0], [5.0, 5.0], [-1.6, 2.4], [-9.0, 7.0], [0.3, -4.7], [4.6, -5.2]])
    cells = [(0, 0), (20, 20), (7, 15), (0, 20), (11, 1), (19, 0)]
    flat = [cx * 21 + cy for cx, cy in cells]
    target = torch.tensor([0, 2, 1, 2, 0, 1])
    cfg = {"grid_points": 21, "node_index": False}
    assert qtable.state_index(obs, target, grid, cfg).tolist() == flat
    got = qtable.state_index(obs, target.to(torch.int32), grid, {**cfg, "node_index": True})
    assert got.dtype == torch.int64 and got.tolist() == [f * 3 + int(t) for f, t in zip(flat, target)]


def test_phase_metrics_of_a_run_too_short_for_phases():
    import torch

    from trainers import qtable

    cfg = {**qtable.training_defaults(), "window": 3, "cv_zero_tol": 2.0}
    ph = qtable.phase_metrics(cfg, torch.tensor([1.0, 2.0], dtype=torch.float64), torch.tensor([True, False]))
    for name, span in (("early", [0, 0]), ("late", [2, 2])):
        assert ph[name]["episodes"] == span and ph[name]["train_success_rate"] is None
        assert ph[name]["raw"]["n"] == 0 and ph[name]["sliding_mean"]["n"] == 0
