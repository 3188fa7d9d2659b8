"""Statistics the trainers and the report share: intervals, sliding means, phase statistics, differences
between arms, tests of equivalence and of counts, the multiplicity correction and the verdict rule.

Distributions come from ``scipy.stats``. A claim "arm A beats arm B" is tested two-sided (a t-test over
seeds, a z-test or Fisher's exact test on counts); the report tests all its claims as one family, so each
p-value is Holm-adjusted (:func:`holm`) over that family, and :func:`verdict` decides on the adjusted p:
``supported`` when it is below alpha and the difference lies in the claimed direction, ``contradicted``
when it is below alpha the other way, ``inconclusive`` otherwise, with the number of seeds per arm at
which a t-test would reach 80 % power for the observed effect at the family's conservative alpha / m.
A claim "A and B are level" is a TOST equivalence test (:func:`tost`) within a stated margin.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize
from scipy import stats as st

NAN = float("nan")


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of the binomial proportion ``k / n``."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k!r}, n={n!r}")
    ci = st.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def mean_ci(values, confidence: float = 0.95) -> dict:
    """Mean with its Student-t interval over ``values`` (one per seed); ``lo``/``hi`` are NaN for one value."""
    x = np.asarray(values, dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return {"n": 0, "mean": NAN, "std": NAN, "lo": NAN, "hi": NAN}
    mean = float(x.mean())
    if n == 1:
        return {"n": 1, "mean": mean, "std": NAN, "lo": NAN, "hi": NAN}
    std = float(x.std(ddof=1))
    half = float(st.t.ppf(0.5 + confidence / 2, n - 1)) * std / math.sqrt(n)
    return {"n": n, "mean": mean, "std": std, "lo": mean - half, "hi": mean + half}


def sliding_mean(x, window: int) -> np.ndarray:
    """Mean of each run of ``window`` consecutive values: ``len(x) - window + 1`` values (empty if too short)."""
    x = np.asarray(x, dtype=np.float64)
    if window <= 0:
        raise ValueError(f"window must be > 0, got {window!r}")
    if x.size < window:
        return np.zeros(0)
    c = np.concatenate([[0.0], np.cumsum(x)])
    return (c[window:] - c[:-window]) / window


def sliding_mean_n_eff(n: int, window: int) -> float:
    """Effective sample size of the mean of ``n`` consecutive values of a ``window``-value sliding mean.

    Overlapping windows share values, so the sliding means are correlated: for uncorrelated raw values the
    sliding mean is a moving average whose autocorrelation at lag ``k`` is ``1 - k / window`` (``k <
    window``, 0 beyond), and the variance of the mean of ``n`` of its values is its variance over
    ``n_eff = n / (1 + 2 * sum_{k=1}^{n-1} (1 - k / n) * rho_k)``: about ``n / window`` when ``n`` is much
    larger than ``window``, ``n`` for a window of 1 (the values themselves).
    """
    if window <= 0:
        raise ValueError(f"window must be > 0, got {window!r}")
    if n <= 0:
        return 0.0
    k = np.arange(1, min(n, window))
    return float(n / (1 + 2 * np.sum((1 - k / n) * (1 - k / window))))


def cv_meaningful(mean: float, std: float, n: int, zero_tol: float, window: int = 1) -> bool:
    """Whether a CV of ``std / |mean|`` means anything: |mean| is at least ``zero_tol`` standard errors of the
    mean (``std / sqrt(n_eff)``, :func:`sliding_mean_n_eff`; ``window`` > 1 for a sliding mean of that
    window, whose ``n`` overlapping values count as about ``n / window``). Below that the mean cannot be told
    from zero and dividing by it says nothing."""
    if n <= 0 or not (math.isfinite(mean) and math.isfinite(std)) or mean == 0:
        return False
    return bool(abs(mean) >= zero_tol * std / math.sqrt(sliding_mean_n_eff(n, window)))


def phase_stats(x, zero_tol: float, window: int = 1) -> dict:
    """Mean, variance (``ddof=0``), std, CV = std / |mean| and whether that CV means anything.

    A CV is flagged ``cv_meaningful: False`` when |mean| is below ``zero_tol`` standard errors of the mean
    (:func:`cv_meaningful`). ``x`` is raw values (``window=1``) or a ``window``-value sliding mean, whose
    overlapping values are not independent: its standard error uses the effective sample size ``n_eff``
    (:func:`sliding_mean_n_eff`), about ``n / window``, which the result holds.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "mean": NAN, "variance": NAN, "std": NAN, "cv": NAN, "cv_meaningful": False,
                "n_eff": 0.0, "min": NAN, "max": NAN}
    mean, std = float(x.mean()), float(x.std())
    return {"n": int(x.size), "mean": mean, "variance": std**2, "std": std,
            "cv": std / abs(mean) if mean != 0 else math.inf,
            "cv_meaningful": cv_meaningful(mean, std, int(x.size), zero_tol, window),
            "n_eff": sliding_mean_n_eff(int(x.size), window), "min": float(x.min()), "max": float(x.max())}


def difference(a, b, paired: bool, confidence: float = 0.95) -> dict:
    """The difference of means ``a - b`` with its interval, p-value and effect size.

    ``paired=True`` (the arms share each seed's draws): a paired t-test on ``a[i] - b[i]``, effect size
    the mean difference over its standard deviation (Cohen's d_z). ``paired=False``: Welch's t-test,
    effect size Cohen's d with the pooled standard deviation.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    out = {"n_a": int(a.size), "n_b": int(b.size), "paired": bool(paired), "confidence": confidence}
    if paired and a.size != b.size:
        raise ValueError(f"a paired difference needs as many values in each arm, got {a.size} and {b.size}")
    if a.size == 0 or b.size == 0:
        return {**out, "diff": NAN, "lo": NAN, "hi": NAN, "p": NAN, "effect_size": NAN}
    diff = float(a.mean() - b.mean())
    if paired:
        d = a - b
        if d.size < 2 or float(d.std(ddof=1)) == 0.0:
            same = d.size >= 2
            return {**out, "diff": diff, "lo": diff if same else NAN, "hi": diff if same else NAN,
                    "p": (0.0 if diff != 0 else 1.0) if same else NAN,
                    "effect_size": (math.copysign(math.inf, diff) if diff != 0 else 0.0) if same else NAN}
        res = st.ttest_rel(a, b)
        sd = float(d.std(ddof=1))
    else:
        if a.size < 2 or b.size < 2:
            return {**out, "diff": diff, "lo": NAN, "hi": NAN, "p": NAN, "effect_size": NAN}
        res = st.ttest_ind(a, b, equal_var=False)
        sd = math.sqrt(((a.size - 1) * a.var(ddof=1) + (b.size - 1) * b.var(ddof=1)) / (a.size + b.size - 2))
    ci = res.confidence_interval(confidence_level=confidence)
    return {**out, "diff": diff, "lo": float(ci.low), "hi": float(ci.high), "p": float(res.pvalue),
            "effect_size": diff / sd if sd > 0 else (math.copysign(math.inf, diff) if diff != 0 else 0.0)}


def proportion_difference(k_a: int, n_a: int, k_b: int, n_b: int, confidence: float = 0.95) -> dict:
    """The difference of proportions ``k_a / n_a - k_b / n_b`` with Newcombe's interval (from the two Wilson
    intervals), a two-sided p-value (pooled z-test) and Cohen's h as the effect size."""
    pa, pb = k_a / n_a, k_b / n_b
    la, ua = wilson_interval(k_a, n_a, confidence)
    lb, ub = wilson_interval(k_b, n_b, confidence)
    diff = pa - pb
    lo = diff - math.sqrt((pa - la) ** 2 + (ub - pb) ** 2)
    hi = diff + math.sqrt((ua - pa) ** 2 + (pb - lb) ** 2)
    pooled = (k_a + k_b) / (n_a + n_b)
    se = math.sqrt(pooled * (1 - pooled) * (1 / n_a + 1 / n_b))
    p = float(2 * st.norm.sf(abs(diff) / se)) if se > 0 else (0.0 if diff != 0 else 1.0)
    h = 2 * math.asin(math.sqrt(pa)) - 2 * math.asin(math.sqrt(pb))
    return {"n_a": n_a, "n_b": n_b, "paired": False, "confidence": confidence, "diff": diff, "lo": lo, "hi": hi,
            "p": p, "effect_size": h}


def fisher_exact(k_a: int, n_a: int, k_b: int, n_b: int, confidence: float = 0.95) -> dict:
    """Fisher's exact test of ``k_a`` of ``n_a`` against ``k_b`` of ``n_b`` (the 2 x 2 table of successes and
    failures per arm): its two-sided p-value and the odds ratio, with the difference of proportions, its
    Newcombe interval and Cohen's h as :func:`proportion_difference` gives them. Exact at any count, so fit
    for a handful of runs per arm where the z-test's normal approximation is not."""
    for name, k, n in (("a", k_a, n_a), ("b", k_b, n_b)):
        if n <= 0 or not 0 <= k <= n:
            raise ValueError(f"need 0 <= k_{name} <= n_{name} and n_{name} > 0, got k_{name}={k!r}, n_{name}={n!r}")
    res = st.fisher_exact([[k_a, n_a - k_a], [k_b, n_b - k_b]], alternative="two-sided")
    out = proportion_difference(k_a, n_a, k_b, n_b, confidence)
    return {**out, "k_a": int(k_a), "k_b": int(k_b), "p": min(float(res.pvalue), 1.0),
            "odds_ratio": float(res.statistic)}


def tost(a, b, margin: float, paired: bool, alpha: float = 0.05) -> dict:
    """Two one-sided tests (TOST) of "the means of ``a`` and ``b`` differ by less than ``margin``".

    Tests ``H0: a - b <= -margin`` (``p_lower``) and ``H0: a - b >= margin`` (``p_upper``), each one-sided
    at ``alpha``: paired t-tests on ``a[i] - b[i]`` with ``paired=True``, Welch's otherwise. The overall p
    is the larger of the two; the arms are ``equivalent`` when it is below ``alpha``, which is the same as
    the ``1 - 2 alpha`` (90 %) interval of the difference (``lo``, ``hi``) lying inside ``(-margin, margin)``.
    Without spread the difference is exact: equivalent when it lies inside the margin. NaN with fewer than
    two values in an arm.
    """
    if not margin > 0:
        raise ValueError(f"margin must be > 0, got margin={margin!r}")
    if not 0 < alpha < 0.5:
        raise ValueError(f"alpha must be in (0, 0.5), got alpha={alpha!r}")
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if paired and a.size != b.size:
        raise ValueError(f"a paired test needs as many values in each arm, got {a.size} and {b.size}")
    out = {"n_a": int(a.size), "n_b": int(b.size), "paired": bool(paired), "margin": float(margin),
           "alpha": alpha, "confidence": 1 - 2 * alpha}
    if a.size < 2 or b.size < 2:
        diff = float(a.mean() - b.mean()) if a.size and b.size else NAN
        return {**out, "diff": diff, "lo": NAN, "hi": NAN, "p_lower": NAN, "p_upper": NAN, "p": NAN,
                "equivalent": False}
    diff = float(a.mean() - b.mean())
    if paired:
        d = a - b
        se, df = float(d.std(ddof=1)) / math.sqrt(d.size), d.size - 1
    else:
        va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
        se = math.sqrt(va + vb)
        df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1)) if se > 0 else math.inf
    if se == 0:
        p_lower, p_upper, half = float(diff <= -margin), float(diff >= margin), 0.0
    else:
        p_lower = float(st.t.sf((diff + margin) / se, df))
        p_upper = float(st.t.cdf((diff - margin) / se, df))
        half = float(st.t.ppf(1 - alpha, df)) * se
    p = max(p_lower, p_upper)
    return {**out, "diff": diff, "lo": diff - half, "hi": diff + half, "p_lower": p_lower, "p_upper": p_upper,
            "p": p, "equivalent": bool(p < alpha)}


def holm(p_values) -> np.ndarray:
    """Holm-Bonferroni step-down adjusted p-values of a family of tests, in the order given.

    With the ``m`` finite p-values sorted, ``p_(1) <= ... <= p_(m)``, the adjusted ``p_(i)`` is
    ``max_{j <= i} min(1, (m - j + 1) p_(j))``: monotone in the raw p, never below it, at most 1. Rejecting
    where it is below alpha holds the family-wise error rate at alpha for any dependence between the tests.
    A NaN (a claim without a test) stays NaN and is not counted in ``m``.
    """
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != 1:
        raise ValueError(f"p_values must be one-dimensional, got shape {p.shape}")
    tested = ~np.isnan(p)
    if np.any((p[tested] < 0) | (p[tested] > 1)):
        raise ValueError(f"p_values must lie in [0, 1], got p_values={p.tolist()!r}")
    out = np.full(p.shape, NAN)
    m = int(tested.sum())
    order = np.argsort(p[tested], kind="stable")
    stepped = np.minimum(np.maximum.accumulate(p[tested][order] * (m - np.arange(m))), 1.0)
    ranked = np.empty(m)
    ranked[order] = stepped
    out[tested] = ranked
    return out


def t_test_power(effect_size: float, n, paired: bool, alpha: float = 0.05):
    """Power of the two-sided t-test at level ``alpha`` with ``n`` seeds per arm for a true effect of
    ``effect_size`` standard deviations, from the noncentral t distribution: paired (one-sample on the
    differences, ``df = n - 1``, noncentrality ``e sqrt(n)``) or two samples of ``n`` with a common standard
    deviation (``df = 2n - 2``, noncentrality ``e sqrt(n / 2)``). ``n`` may be an array (real values allowed)."""
    n = np.asarray(n, dtype=np.float64)
    df = n - 1 if paired else 2 * n - 2
    nc = abs(effect_size) * (np.sqrt(n) if paired else np.sqrt(n / 2))
    crit = st.t.ppf(1 - alpha / 2, df)
    # the lower tail P(T < -crit) as the upper tail of -T (noncentrality -nc): nct.cdf is NaN deep in its tail
    power = st.nct.sf(crit, df, nc) + st.nct.sf(crit, df, -nc)
    return float(power) if power.ndim == 0 else power


def seeds_to_decide(effect_size: float, paired: bool, confidence: float = 0.95, power: float = 0.8,
                    limit: int = 10_000) -> int | None:
    """Seeds per arm at which a two-sided t-test at ``alpha = 1 - confidence`` detects a true effect of
    ``effect_size`` (standard deviations) with probability ``power`` (:func:`t_test_power`); ``None`` for no
    effect or past ``limit``.

    Power grows with ``n``, so the answer is the root of ``power(n) = power`` over real ``n``, rounded up.
    At 50 % power this is about where the interval's half-width equals the effect; 80 % needs about twice as
    many seeds. For a family of ``m`` claims pass ``confidence = 1 - alpha / m`` (Holm's strictest threshold,
    the conservative figure).
    """
    if not math.isfinite(effect_size) or effect_size == 0:
        return None
    if not 0 < power < 1:
        raise ValueError(f"power must be in (0, 1), got power={power!r}")
    alpha = 1 - confidence
    if t_test_power(effect_size, 2, paired, alpha) >= power:
        return 2
    if t_test_power(effect_size, limit, paired, alpha) < power:
        return None
    root = optimize.brentq(lambda n: t_test_power(effect_size, n, paired, alpha) - power, 2, limit, xtol=1e-9)
    n = math.ceil(root)
    # the root is found to within xtol: step to the integer where the power first reaches the target
    if n > 2 and t_test_power(effect_size, n - 1, paired, alpha) >= power:
        n -= 1
    elif t_test_power(effect_size, n, paired, alpha) < power:
        n += 1
    return n


def verdict(diff: dict, higher_is_better: bool = True, p_adjusted: float | None = None, family_size: int = 1,
            alpha: float = 0.05) -> dict:
    """The verdict on "the first arm is better" from a :func:`difference`, :func:`proportion_difference` or
    :func:`fisher_exact` result, decided on ``p_adjusted`` (its p-value Holm-adjusted over a family of
    ``family_size`` claims; the raw p when not given, a family of one).

    ``supported`` when the adjusted p is below ``alpha`` and the difference lies in the claimed direction,
    ``contradicted`` when it is below ``alpha`` the other way, ``inconclusive`` otherwise (also without a
    p-value); an inconclusive verdict says how many seeds per arm would give 80 % power for the observed
    effect at ``alpha / family_size`` (:func:`seeds_to_decide`).
    """
    p = diff["p"] if p_adjusted is None else p_adjusted
    p = NAN if p is None else float(p)
    d = diff["diff"]
    if math.isfinite(p) and p < alpha and d is not None and math.isfinite(d) and d != 0:
        better = d > 0 if higher_is_better else d < 0
        return {"verdict": "supported" if better else "contradicted", "p_adjusted": p, "seeds_to_decide": None}
    e = diff.get("effect_size")
    decide = (seeds_to_decide(e, diff["paired"], 1 - alpha / max(family_size, 1))
              if math.isfinite(p) and e is not None else None)
    return {"verdict": "inconclusive", "p_adjusted": p, "seeds_to_decide": decide}


def equivalence_verdict(test: dict, p_adjusted: float | None = None, alpha: float = 0.05) -> dict:
    """The verdict on "the arms are level" from a :func:`tost` result, decided on ``p_adjusted`` (the TOST p
    Holm-adjusted over the report's family; the raw p when not given): ``equivalent`` when it is below
    ``alpha``, ``not shown equivalent`` otherwise (also without a test)."""
    p = test["p"] if p_adjusted is None else p_adjusted
    p = NAN if p is None else float(p)
    return {"verdict": "equivalent" if math.isfinite(p) and p < alpha else "not shown equivalent",
            "p_adjusted": p, "seeds_to_decide": None}
