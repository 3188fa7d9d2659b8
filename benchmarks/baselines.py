"""The paper's way of filtering, made fair: one bootstrap particle filter per env in NumPy, vectorised
over its particles (no Python loop over particles), stepped one env at a time.

The benchmarks measure :mod:`torchpf` against it: ``benchmarks.filter`` (a loop over B such filters),
``benchmarks.env`` (one per grid env) and ``benchmarks.qtable`` (one per Q-learning episode).
"""

from __future__ import annotations

import math

import numpy as np


class NumpyParticleFilter:
    """One 2-D bootstrap particle filter: ``s' = s + u + N(0, process_sigma^2 I)``, systematic
    resampling when ESS < N / 2, log-weights normalised with a log-sum-exp, estimate = weighted mean.

    The sensor is Cartesian (``z = s + N(0, obs_sigma^2 I)``) when ``obs_sigma`` is given, else the
    range-bearing radar at ``site`` (range and bearing noise ``range_sigma``, ``bearing_sigma``; the
    bearing residual wrapped to ``[-pi, pi)``). The prior is ``N(start, process_sigma^2 I)``.
    """

    def __init__(self, num_particles: int, start, process_sigma: float, rng: np.random.Generator, *,
                 obs_sigma: float | None = None, range_sigma: float | None = None,
                 bearing_sigma: float | None = None, site=(0.0, 0.0)):
        if obs_sigma is None and (range_sigma is None or bearing_sigma is None):
            raise ValueError("give obs_sigma (Cartesian sensor) or range_sigma and bearing_sigma (radar)")
        self.n, self.rng = int(num_particles), rng
        self.start = np.asarray(start, dtype=np.float64)
        self.sp, self.sz, self.sr, self.sb = process_sigma, obs_sigma, range_sigma, bearing_sigma
        self.site = np.asarray(site, dtype=np.float64)
        self.p = np.empty((self.n, 2))
        self.lw = np.full(self.n, -math.log(self.n))

    def reset(self, z: np.ndarray) -> np.ndarray:
        """A fresh cloud from the prior, weighted by the first reading ``z [2]``; returns the estimate."""
        self.p = self.start + self.sp * self.rng.standard_normal((self.n, 2))
        self.lw = np.full(self.n, -math.log(self.n))
        return self.update(z)

    def step(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Resample if needed, move by the control ``u [2]``, weight by ``z [2]``; returns the estimate."""
        n = self.n
        w = np.exp(self.lw)
        if 1.0 / (w @ w) < 0.5 * n:
            cdf = np.cumsum(w)
            cdf[-1] = 1.0
            idx = np.minimum(np.searchsorted(cdf, (self.rng.random() + np.arange(n)) / n), n - 1)
            self.p, self.lw = self.p[idx], np.full(n, -math.log(n))
        self.p = self.p + u + self.sp * self.rng.standard_normal((n, 2))
        return self.update(z)

    def update(self, z: np.ndarray) -> np.ndarray:
        """Weight the cloud by the reading ``z [2]`` and normalise; returns the weighted mean ``[2]``."""
        if self.sz is not None:
            r = self.p - z
            ll = -0.5 / self.sz**2 * (r * r).sum(-1)
        else:
            d = self.p - self.site
            db = np.remainder(z[1] - np.arctan2(d[:, 1], d[:, 0]) + math.pi, 2 * math.pi) - math.pi
            ll = -0.5 * (((z[0] - np.hypot(d[:, 0], d[:, 1])) / self.sr) ** 2 + (db / self.sb) ** 2)
        lw = self.lw + ll
        m = lw.max()
        self.lw = lw - (m + math.log(np.exp(lw - m).sum()))
        return np.exp(self.lw) @ self.p
