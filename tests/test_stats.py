"""The shared statistics against hand computations and on constructed data."""

import math

import numpy as np
import pytest
from scipy import stats as st

from trainers import stats


def test_wilson_against_the_formula():
    k, n, z = 37, 50, 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = stats.wilson_interval(k, n)
    assert lo == pytest.approx(centre - half, abs=1e-9) and hi == pytest.approx(centre + half, abs=1e-9)
    with pytest.raises(ValueError, match="k=5"):
        stats.wilson_interval(5, 3)


def test_mean_ci_by_hand():
    x = [1.0, 2.0, 4.0]
    r = stats.mean_ci(x)
    sd = np.std(x, ddof=1)
    half = 4.302652729911275 * sd / math.sqrt(3)  # t(0.975, 2)
    assert r["mean"] == pytest.approx(7 / 3) and r["lo"] == pytest.approx(7 / 3 - half)
    assert r["hi"] == pytest.approx(7 / 3 + half)
    assert math.isnan(stats.mean_ci([3.0])["lo"])


def test_sliding_mean_and_phase_stats_by_hand():
    assert stats.sliding_mean([1, 2, 3, 4], 2).tolist() == [1.5, 2.5, 3.5]
    assert stats.sliding_mean([1, 2], 3).size == 0
    s = stats.phase_stats([2.0, 4.0, 6.0], zero_tol=2.0)
    assert s["mean"] == 4.0 and s["variance"] == pytest.approx(8 / 3)
    assert s["cv"] == pytest.approx(math.sqrt(8 / 3) / 4) and s["cv_meaningful"]
    noisy = stats.phase_stats([-5.0, 5.1, -5.0, 5.0], zero_tol=2.0)
    assert not noisy["cv_meaningful"]


def test_paired_difference_by_hand():
    a, b = np.array([5.0, 6.0, 7.0, 9.0]), np.array([4.0, 4.5, 6.0, 7.0])
    d = a - b
    r = stats.difference(a, b, paired=True)
    half = 3.182446305284263 * d.std(ddof=1) / 2  # t(0.975, 3) sd / sqrt(4)
    assert r["diff"] == pytest.approx(d.mean())
    assert r["lo"] == pytest.approx(d.mean() - half) and r["hi"] == pytest.approx(d.mean() + half)
    assert r["effect_size"] == pytest.approx(d.mean() / d.std(ddof=1))


def test_verdicts_on_constructed_data():
    rng = np.random.default_rng(0)
    base = rng.normal(0, 1, 20)
    better = base + 3 + rng.normal(0, 0.5, 20)
    worse = base - 3 + rng.normal(0, 0.5, 20)
    noise = base + rng.normal(0, 0.5, 20)
    assert stats.verdict(stats.difference(better, base, paired=True))["verdict"] == "supported"
    assert stats.verdict(stats.difference(worse, base, paired=True))["verdict"] == "contradicted"
    v = stats.verdict(stats.difference(noise, base, paired=True))
    assert v["verdict"] == "inconclusive"
    # lower-is-better claims flip the direction
    assert stats.verdict(stats.difference(worse, base, paired=True), higher_is_better=False)["verdict"] == "supported"
    welch = stats.difference(rng.normal(2, 1, 15), rng.normal(0, 1, 12), paired=False)
    assert stats.verdict(welch)["verdict"] == "supported"


def test_proportion_difference():
    r = stats.proportion_difference(95, 100, 60, 100)
    assert r["diff"] == pytest.approx(0.35) and 0 < r["lo"] < 0.35 < r["hi"] < 1
    assert stats.verdict(r)["verdict"] == "supported"
    same = stats.proportion_difference(50, 100, 52, 100)
    assert same["lo"] < 0 < same["hi"]


# ---- multiplicity: Holm's step-down adjustment ----------------------------------------------------
def test_holm_on_the_textbook_example():
    """Four tests: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 are 0.02, 0.03, 0.06, 0.04; the last is raised to
    the 0.06 before it (step-down: a larger p never gets a smaller adjusted p)."""
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02], rtol=1e-12)
    # one test: nothing to adjust
    np.testing.assert_allclose(stats.holm([0.03]), [0.03], rtol=1e-12)


def test_holm_is_monotone_never_below_the_raw_p_and_capped_at_one():
    np.testing.assert_allclose(stats.holm([0.01, 0.011, 0.5]), [0.03, 0.03, 0.5], rtol=1e-12)  # carried forward
    np.testing.assert_allclose(stats.holm([0.6, 0.7]), [1.0, 1.0])  # 2 x 0.6 = 1.2: capped
    p = np.random.default_rng(3).uniform(0, 0.2, 12)
    adjusted = stats.holm(p)
    order = np.argsort(p)
    assert np.all(np.diff(adjusted[order]) >= 0)  # the order of the raw p-values is kept
    assert np.all(adjusted >= p) and np.all(adjusted <= 1.0)
    assert np.all(adjusted <= np.minimum(len(p) * p, 1.0))  # never above Bonferroni


def test_holm_leaves_nan_out_of_the_family():
    """A claim without a test keeps NaN and does not count: two tests, not three."""
    got = stats.holm([0.01, math.nan, 0.04])
    assert math.isnan(got[1])
    np.testing.assert_allclose(got[[0, 2]], [0.02, 0.04], rtol=1e-12)
    assert np.isnan(stats.holm([math.nan, math.nan])).all() and stats.holm([]).size == 0
    with pytest.raises(ValueError, match="p_values"):
        stats.holm([0.5, 1.5])


# ---- power: seeds to decide ------------------------------------------------------------------------
def power_by_hand(e: float, n: int, paired: bool, alpha: float = 0.05) -> float:
    """The two-sided t-test's power from the noncentral t: paired df n - 1, noncentrality e sqrt(n); two samples
    of n, df 2n - 2, noncentrality e sqrt(n / 2)."""
    df, nc = (n - 1, e * math.sqrt(n)) if paired else (2 * n - 2, e * math.sqrt(n / 2))
    c = st.t.ppf(1 - alpha / 2, df)
    return float(st.nct.sf(c, df, nc) + st.nct.cdf(-c, df, nc))


@pytest.mark.parametrize("paired", [True, False])
def test_seeds_to_decide_at_80_percent_power_is_about_twice_the_50_percent_count(paired):
    n50 = stats.seeds_to_decide(0.5, paired, power=0.5)
    n80 = stats.seeds_to_decide(0.5, paired)  # 80 % is the default
    assert 1.7 < n80 / n50 < 2.3, (n50, n80)
    for n, target in ((n50, 0.5), (n80, 0.8)):  # the first n whose power reaches the target
        assert power_by_hand(0.5, n, paired) >= target > power_by_hand(0.5, n - 1, paired)
    # a stricter alpha (a family of 10 claims: 0.05 / 10) needs more seeds
    assert stats.seeds_to_decide(0.5, paired, confidence=1 - 0.005) > n80
    assert stats.seeds_to_decide(-0.5, paired) == n80  # the direction does not matter


def test_seeds_to_decide_matches_a_simulated_power():
    """34 paired seeds for d_z = 0.5: simulated paired t-tests reject at 5 % in about 80 % of experiments."""
    n = stats.seeds_to_decide(0.5, paired=True)
    d = np.random.default_rng(0).normal(0.5, 1.0, (20_000, n))
    t = d.mean(1) / (d.std(1, ddof=1) / math.sqrt(n))
    power = np.mean(np.abs(t) > st.t.ppf(0.975, n - 1))
    assert power == pytest.approx(0.8, abs=0.015) and power >= power_by_hand(0.5, n - 1, True) - 0.01


def test_seeds_to_decide_has_no_answer_without_an_effect_or_past_the_limit():
    for e in (0.0, math.inf, -math.inf, math.nan):
        assert stats.seeds_to_decide(e, paired=True) is None
    n = stats.seeds_to_decide(0.3, paired=True)
    assert stats.seeds_to_decide(0.3, paired=True, limit=n) == n
    assert stats.seeds_to_decide(0.3, paired=True, limit=n - 1) is None
    assert stats.seeds_to_decide(100.0, paired=False) == 2  # the fewest seeds there can be
    with pytest.raises(ValueError, match="power=1"):
        stats.seeds_to_decide(0.5, paired=True, power=1)


# ---- verdicts on the adjusted p --------------------------------------------------------------------
def test_verdict_is_decided_on_the_adjusted_p():
    base = np.linspace(0, 1, 12)
    gain = np.array([1.0, -0.2, 0.9, 0.3, 1.2, -0.5, 0.8, 0.1, 0.6, 0.4, -0.1, 0.7])
    d = stats.difference(base + gain, base, paired=True)
    assert 0.005 < d["p"] < 0.05  # decided alone, not in a family of 10
    assert stats.verdict(d)["verdict"] == "supported"
    assert stats.verdict(d, higher_is_better=False)["verdict"] == "contradicted"
    # in a family of 10 its adjusted p is above 0.05: inconclusive, with the seeds for 80 % power at 0.05 / 10
    v = stats.verdict(d, p_adjusted=min(1.0, 10 * d["p"]), family_size=10)
    assert v["verdict"] == "inconclusive" and v["p_adjusted"] == pytest.approx(min(1.0, 10 * d["p"]))
    assert v["seeds_to_decide"] == stats.seeds_to_decide(d["effect_size"], True, confidence=1 - 0.005)
    assert v["seeds_to_decide"] > stats.seeds_to_decide(d["effect_size"], True)
    assert stats.verdict({**d, "p": math.nan}) == {"verdict": "inconclusive", "p_adjusted": pytest.approx(math.nan,
                                                                                                           nan_ok=True),
                                                   "seeds_to_decide": None}


# ---- equivalence: TOST ---------------------------------------------------------------------------
def test_tost_shows_equivalence_within_the_margin_and_not_when_shifted():
    rng = np.random.default_rng(2)
    base = rng.normal(10, 1, 15)
    level = base + rng.normal(0.02, 0.05, 15)  # paired differences ~0.02 +- 0.05: well inside +-0.2
    t = stats.tost(level, base, margin=0.2, paired=True)
    d = level - base
    se = d.std(ddof=1) / math.sqrt(15)
    assert t["p_lower"] == pytest.approx(st.t.sf((d.mean() + 0.2) / se, 14), rel=1e-9)
    assert t["p_upper"] == pytest.approx(st.t.cdf((d.mean() - 0.2) / se, 14), rel=1e-9)
    assert t["p"] == max(t["p_lower"], t["p_upper"]) and t["equivalent"] is True
    half = st.t.ppf(0.95, 14) * se  # the 90 % interval
    assert (t["lo"], t["hi"]) == pytest.approx((d.mean() - half, d.mean() + half))
    assert -0.2 < t["lo"] and t["hi"] < 0.2
    shifted = stats.tost(level + 0.3, base, margin=0.2, paired=True)  # the difference now ~0.32: outside
    assert shifted["equivalent"] is False and shifted["p"] > 0.05 and shifted["hi"] > 0.2
    assert stats.equivalence_verdict(t)["verdict"] == "equivalent"
    assert stats.equivalence_verdict(t, p_adjusted=0.2)["verdict"] == "not shown equivalent"
    assert stats.equivalence_verdict(shifted)["verdict"] == "not shown equivalent"
    # unpaired: Welch's standard error; two arms of the same spread around the same mean are level at a wide margin
    welch = stats.tost(rng.normal(5, 0.1, 20), rng.normal(5, 0.1, 20), margin=0.2, paired=False)
    assert welch["equivalent"] is True and welch["paired"] is False
    assert stats.tost([1.0], [1.0, 2.0], margin=1.0, paired=False)["equivalent"] is False
    with pytest.raises(ValueError, match="margin=0"):
        stats.tost(base, base, margin=0, paired=True)


# ---- counts: Fisher's exact test ---------------------------------------------------------------------
def test_fisher_exact_on_tables_computed_by_hand():
    """3 of 4 against 1 of 4 (margins 4, 4, 4): the hypergeometric probabilities of 0..4 are 1, 16, 36, 16, 1 over
    70; two-sided p sums those no likelier than the observed 16/70: 34/70. 5 of 5 against 0 of 5: 2/252."""
    r = stats.fisher_exact(3, 4, 1, 4)
    assert r["p"] == pytest.approx(34 / 70, rel=1e-9) and r["odds_ratio"] == pytest.approx(9.0)
    newcombe = stats.proportion_difference(3, 4, 1, 4)
    assert (r["diff"], r["lo"], r["hi"], r["effect_size"]) == pytest.approx(
        (0.5, newcombe["lo"], newcombe["hi"], newcombe["effect_size"]))
    assert (r["k_a"], r["n_a"], r["k_b"], r["n_b"]) == (3, 4, 1, 4)
    assert stats.fisher_exact(5, 5, 0, 5)["p"] == pytest.approx(2 / 252, rel=1e-9)
    assert stats.fisher_exact(0, 5, 0, 5)["p"] == 1.0
    with pytest.raises(ValueError, match="k_b=6"):
        stats.fisher_exact(1, 5, 6, 5)


# ---- the sliding mean's effective sample size and the CV flag -------------------------------------------
def test_sliding_mean_effective_sample_size():
    assert stats.sliding_mean_n_eff(500, 1) == 500  # a window of one: the values themselves
    assert stats.sliding_mean_n_eff(1, 50) == 1.0 and stats.sliding_mean_n_eff(0, 50) == 0.0
    assert stats.sliding_mean_n_eff(10_000, 50) == pytest.approx(10_000 / 50, rel=0.02)  # about n / window
    # by simulation: the mean of m sliding values of unit white noise varies as their variance (1 / w) over n_eff
    w, m = 10, 200
    raw = np.random.default_rng(4).normal(0, 1, (4000, m + w - 1))
    smooth = np.lib.stride_tricks.sliding_window_view(raw, w, axis=1).mean(-1)
    assert smooth.mean(1).var() == pytest.approx(1 / w / stats.sliding_mean_n_eff(m, w), rel=0.08)
    with pytest.raises(ValueError, match="window must be > 0, got 0"):
        stats.sliding_mean_n_eff(10, 0)


def test_cv_flag_of_a_sliding_mean_counts_the_overlapping_windows_once():
    """White noise around a mean of 0.01, its 50-episode sliding mean: counted as 10 000 independent values the
    mean is ~7 standard errors from zero; over the effective ~200 it is under one, so its CV means nothing."""
    rng = np.random.default_rng(5)
    raw = rng.normal(0, 1, 10_049)
    raw += 0.01 - raw.mean()
    smooth = stats.sliding_mean(raw, 50)
    naive, corrected = stats.phase_stats(smooth, zero_tol=2.0), stats.phase_stats(smooth, zero_tol=2.0, window=50)
    assert naive["cv_meaningful"] and not corrected["cv_meaningful"]
    assert corrected["n_eff"] == pytest.approx(stats.sliding_mean_n_eff(smooth.size, 50))
    assert corrected["cv"] == naive["cv"]  # the CV itself is the same; only whether it means anything changes
    clear = stats.phase_stats(stats.sliding_mean(raw + 1.0, 50), zero_tol=2.0, window=50)
    assert clear["cv_meaningful"]  # a mean of ~1 is far from zero at any count
    assert stats.cv_meaningful(0.01, 0.14, 10_000, 2.0) and not stats.cv_meaningful(0.01, 0.14, 10_000, 2.0, 50)
