"""The paper's convergence metrics (section 5.2.1) and the smoothing of its figures."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def paper_sigma(env: str) -> float:
    """The smoothing the paper's figures use: sigma 35 on predator-prey, 15 otherwise."""
    return 35.0 if env in ("predator_prey", "simple_tag") else 15.0


def gaussian_smooth(values: Sequence[float], sigma: float) -> np.ndarray:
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


def convergence_reward(returns: Sequence[float], window: int = 100) -> float:
    """CR: mean episode return over the last ``window`` episodes."""
    x = np.asarray(returns, dtype=np.float64)
    if x.size == 0:
        return math.nan
    return float(x[-window:].mean())


def convergence_duration(
    returns: Sequence[float], *, sigma: float = 15.0, tolerance: float = 0.025, window: int = 100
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
