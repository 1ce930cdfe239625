"""stats.py — the interval statistics the docs' tables print: a 95 % Wilson score interval for a success rate
(`wilson`), a percentile-bootstrap interval of a mean across seeds (`bootstrap_ci`) and the interquartile mean
(`iqm`, after rliable: Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"). A leaf: numpy only.
"""
from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054   # the standard normal's 97.5 % quantile


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (lo, hi) of a success probability from `successes` of `n` trials (95 % by default);
    equal to scipy.stats.binomtest(successes, n).proportion_ci(method="wilson")."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson: need 0 <= successes <= n and n > 0, got {successes} of {n}")
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def iqm(x) -> float:
    """The interquartile mean: the mean of the middle 50 % of the values (scipy.stats.trim_mean(x, 0.25))."""
    x = np.sort(np.asarray(x, float).ravel())
    n = len(x)
    if n == 0:
        raise ValueError("iqm: no values")
    cut = int(0.25 * n)
    return float(np.mean(x[cut:n - cut]))


def bootstrap_ci(x, stat=np.mean, n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) of `stat` over the values x (e.g. one success rate per seed): resample
    x with replacement n_boot times; the (1 - level)/2 and (1 + level)/2 quantiles of the statistic. Seeded."""
    x = np.asarray(x, float).ravel()
    if len(x) == 0:
        raise ValueError("bootstrap_ci: no values")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), (n_boot, len(x)))
    s = np.array([stat(row) for row in x[idx]]) if stat is not np.mean else x[idx].mean(1)
    a = (1 - level) / 2
    return float(np.quantile(s, a)), float(np.quantile(s, 1 - a))


def fmt_rate(successes: int, n: int) -> str:
    """'83.3 [66.4, 92.7]': the success rate in % with its 95 % Wilson interval."""
    lo, hi = wilson(successes, n)
    return f"{100 * successes / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
