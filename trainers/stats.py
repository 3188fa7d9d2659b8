"""Statistics the trainers and the report share: intervals, sliding means, phase statistics, differences
between arms and the verdict rule.

Distributions come from ``scipy.stats``. The verdict on a claim "arm A beats arm B" looks at the 95 %
interval of the difference A - B: ``supported`` when it excludes 0 in the claimed direction,
``contradicted`` when it excludes 0 the other way, ``inconclusive`` otherwise, with the number of seeds
per arm that would make the observed effect decide.
"""

from __future__ import annotations

import math

import numpy as np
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


def phase_stats(x, zero_tol: float) -> dict:
    """Mean, variance (``ddof=0``), std, CV = std / |mean| and whether that CV means anything.

    A CV is flagged ``cv_meaningful: False`` when |mean| is below ``zero_tol`` standard errors of the
    mean: the mean cannot be told from zero, so dividing by it says nothing.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "mean": NAN, "variance": NAN, "std": NAN, "cv": NAN, "cv_meaningful": False,
                "min": NAN, "max": NAN}
    mean, std = float(x.mean()), float(x.std())
    meaningful = abs(mean) > 0 and abs(mean) >= zero_tol * std / math.sqrt(x.size)
    return {"n": int(x.size), "mean": mean, "variance": std**2, "std": std,
            "cv": std / abs(mean) if mean != 0 else math.inf, "cv_meaningful": bool(meaningful),
            "min": float(x.min()), "max": float(x.max())}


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


def seeds_to_decide(effect_size: float, paired: bool, confidence: float = 0.95, limit: int = 10_000) -> int | None:
    """Seeds per arm at which an effect of ``effect_size`` (standard deviations) would give an interval that
    excludes 0 (the t-interval's half-width falls below the effect); ``None`` for no effect or past ``limit``."""
    if not math.isfinite(effect_size) or effect_size == 0:
        return None
    e = abs(effect_size)
    for n in range(2, limit + 1):
        df = n - 1 if paired else 2 * n - 2
        scale = 1 / math.sqrt(n) if paired else math.sqrt(2 / n)
        if float(st.t.ppf(0.5 + confidence / 2, df)) * scale < e:
            return n
    return None


def verdict(diff: dict, higher_is_better: bool = True) -> dict:
    """The verdict on "the first arm is better" from a :func:`difference`/:func:`proportion_difference` result."""
    lo, hi = diff["lo"], diff["hi"]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return {"verdict": "inconclusive", "seeds_to_decide": None}
    better = lo > 0 if higher_is_better else hi < 0
    worse = hi < 0 if higher_is_better else lo > 0
    if better or worse:
        return {"verdict": "supported" if better else "contradicted", "seeds_to_decide": None}
    return {"verdict": "inconclusive",
            "seeds_to_decide": seeds_to_decide(diff["effect_size"], diff["paired"], diff.get("confidence", 0.95))}
