"""Statistics over seeds: bootstrap confidence intervals and the interquartile mean.

With few seeds (the paper used 5) a mean +- std hides how uncertain the mean is; the
report adds a percentile-bootstrap 95% confidence interval of the mean and the IQM
(Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"), the mean of
the middle 50% of the values, which is robust to one outlying seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean after cutting ``floor(n / 4)`` values at each end
    (``scipy.stats.trim_mean(values, 0.25)``)."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    if x.size == 0:
        return math.nan
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def bootstrap_ci(
    values: Sequence[float],
    *,
    confidence: float = 0.95,
    resamples: int = 10_000,
    statistic: str = "mean",
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean (or IQM) of ``values``.

    Resamples the values with replacement ``resamples`` times; the interval is the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the statistic.
    One value gives a zero-width interval at that value; none gives (nan, nan).
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"statistic must be 'mean' or 'iqm', got {statistic!r}")
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    samples = x[rng.integers(0, x.size, size=(resamples, x.size))]  # [R, n]
    if statistic == "mean":
        stats = samples.mean(1)
    else:
        samples.sort(axis=1)
        cut = int(0.25 * x.size)
        stats = samples[:, cut : x.size - cut].mean(1)
    lo, hi = np.quantile(stats, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def summarize(values: Sequence[float], resamples: int = 10_000) -> dict[str, float]:
    """n, mean, std (population, as the learning checks report), 95% CI of the mean, IQM."""
    x = np.asarray(values, dtype=np.float64)
    lo, hi = bootstrap_ci(x, resamples=resamples)
    return {
        "n": int(x.size),
        "mean": float(x.mean()) if x.size else math.nan,
        "std": float(x.std()) if x.size else math.nan,
        "ci_low": lo,
        "ci_high": hi,
        "iqm": iqm(x),
    }


def indistinguishable(values: Sequence[float], ref_mean: float, ref_se: float) -> str:
    """ "random" if the mean of ``values`` is within 1.96 standard errors of ``ref_mean``
    (the values' own standard error, 0 for a single value, combined with ``ref_se``),
    else "above" or "below"."""
    x = np.asarray(values, dtype=np.float64)
    se_x = float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0
    se = float(np.hypot(se_x, ref_se))
    diff = float(x.mean()) - ref_mean
    if abs(diff) <= 1.96 * se:
        return "random"
    return "above" if diff > 0 else "below"
