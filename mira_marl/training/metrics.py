"""The paper's convergence metrics (section 5.2.1) and the smoothing of its figures."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

# The paper's smoothing is also what ``logging.smoothing_sigma = 0`` stands for, so it is
# defined below the config; the figures' code takes it from here.
from mira_marl.core.defaults import paper_sigma  # noqa: F401

#: Numbers to summarise: a sequence or a 1-D array.
Floats = Sequence[float] | np.ndarray


def gaussian_smooth(values: Floats, sigma: float) -> np.ndarray:
    """1-D Gaussian filter (truncated at 4 sigma, edges reflected), as scipy's
    ``gaussian_filter1d`` used for the paper's curves."""
    x = np.asarray(values, dtype=np.float64)
    if sigma <= 0 or x.size < 2:
        return x.copy()
    radius = int(4.0 * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.sum()
    # 'reflect' mode (d c b a | a b c d | d c b a), repeated for kernels wider than x.
    idx = np.arange(-radius, x.size + radius)
    period = 2 * x.size
    idx = np.mod(idx, period)
    idx = np.where(idx >= x.size, period - 1 - idx, idx)
    return np.convolve(x[idx], kernel, mode="valid")


def convergence_reward(returns: Floats, window: int = 100) -> float:
    """CR: mean episode return over the last ``window`` episodes."""
    x = np.asarray(returns, dtype=np.float64)
    if x.size == 0:
        return math.nan
    return float(x[-window:].mean())


def convergence_duration(
    returns: Floats, *, sigma: float = 15.0, tolerance: float = 0.025, window: int = 100
) -> int:
    """CD: episodes until the smoothed curve enters and then stays within +-tolerance of CR.

    Returns the number of episodes before the first index from which every smoothed value
    lies in ``[CR - tol*|CR|, CR + tol*|CR|]`` (0 if the curve is always inside; the
    curve length if it never settles).
    """
    x = np.asarray(returns, dtype=np.float64)
    if x.size == 0:
        return 0
    cr = convergence_reward(x, window)
    smooth = gaussian_smooth(x, sigma)
    band = tolerance * abs(cr)
    outside = np.abs(smooth - cr) > band
    if not outside.any():
        return 0
    return int(np.nonzero(outside)[0][-1] + 1)


def episodes_to_reach(returns: Floats, target: float, *, sigma: float) -> int | None:
    """Sample efficiency at a fixed return: the number of episodes after which the
    smoothed curve (``gaussian_smooth``, ``sigma``) first reaches ``target`` (so 1 if its
    first value does), or None if it never does."""
    smooth = gaussian_smooth(np.asarray(returns, dtype=np.float64), sigma)
    hit = np.nonzero(smooth >= target)[0]
    return int(hit[0] + 1) if hit.size else None


def late_metric_summary(
    rows: Sequence[dict], key: str, late: float = 0.5
) -> dict[str, float] | None:
    """A sparsely logged metric (e.g. ``z/probe_gain``) over the last ``late`` fraction of a
    run's episodes: mean of the logged values, a 95% t-interval of that mean (values
    logged a few thousand updates apart, treated as independent), and their count.
    ``None`` when the run never logged it there."""
    if not rows:
        return None
    end = max(float(r.get("episodes", 0)) for r in rows)
    vals = np.array(
        [
            float(r[key])
            for r in rows
            if key in r
            and isinstance(r[key], (int, float))
            and math.isfinite(float(r[key]))
            and float(r.get("episodes", 0)) > (1 - late) * end
        ]
    )
    if vals.size == 0:
        return None
    mean, lo, hi = t_interval(vals)
    return {"mean": mean, "ci_low": lo, "ci_high": hi, "n": int(vals.size)}


def t_interval(values: Floats) -> tuple[float, float, float]:
    """Mean of ``values`` and its two-sided 95% Student-t interval (NaN bounds for one value)."""
    x = np.asarray(values, dtype=np.float64)
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan, math.nan
    half = float(t975(x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mean, mean - half, mean + half


# Two-sided 95% quantiles of Student's t for 1..30 degrees of freedom.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t975(df: int) -> float:
    """The 97.5% quantile of Student's t with ``df`` degrees of freedom (normal beyond 30)."""
    if df < 1:
        raise ValueError(f"df must be >= 1, got {df}")
    return _T975[df - 1] if df <= len(_T975) else 1.96
