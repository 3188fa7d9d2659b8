"""The shared statistics against hand computations and on constructed data."""

import math

import numpy as np
import pytest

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


def test_seeds_to_decide_grows_as_the_effect_shrinks():
    big, small = stats.seeds_to_decide(2.0, paired=True), stats.seeds_to_decide(0.3, paired=True)
    assert big < small
    # at the returned n the t half-width falls below the effect; at n - 1 it does not
    from scipy import stats as st

    assert st.t.ppf(0.975, small - 1) / math.sqrt(small) < 0.3 <= st.t.ppf(0.975, small - 2) / math.sqrt(small - 1)
    assert stats.seeds_to_decide(0.0, paired=True) is None


def test_proportion_difference():
    r = stats.proportion_difference(95, 100, 60, 100)
    assert r["diff"] == pytest.approx(0.35) and 0 < r["lo"] < 0.35 < r["hi"] < 1
    assert stats.verdict(r)["verdict"] == "supported"
    same = stats.proportion_difference(50, 100, 52, 100)
    assert same["lo"] < 0 < same["hi"]
