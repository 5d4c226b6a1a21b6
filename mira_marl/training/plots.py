"""Figures: learning curves smoothed with a 1-D Gaussian filter, as in the paper."""

from __future__ import annotations

import io
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mira_marl.training.io import atomic_write_bytes
from mira_marl.training.metrics import Floats, gaussian_smooth

YLABEL = "episode return (sum over learning agents)"


def plot_curves(
    path: Path,
    curves: Mapping[str, Sequence[Floats]],
    sigma: float,
    title: str = "",
    raw: bool = False,
    reference: Mapping[str, float] | None = None,
) -> Path:
    """Write a PNG of Gaussian-smoothed curves: for each label, the mean over its runs
    (seeds) with a min-max band. ``raw=True`` also draws a single run's unsmoothed returns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    for label, runs in curves.items():
        runs = [r for r in runs if len(r)]
        if not runs:
            continue
        n = min(len(r) for r in runs)
        smooth = np.stack([gaussian_smooth(r[:n], sigma) for r in runs])
        x = np.arange(1, n + 1)
        if raw:
            ax.plot(x, runs[0][:n], alpha=0.2, linewidth=0.6, label="episode return")
        (line,) = ax.plot(x, smooth.mean(0), linewidth=1.8, label=label)
        if len(runs) > 1:
            ax.fill_between(x, smooth.min(0), smooth.max(0), color=line.get_color(), alpha=0.25)
    # Reference levels (the random policy's mean return) as dashed horizontal lines.
    for i, (label, level) in enumerate((reference or {}).items()):
        ax.axhline(
            level, color="0.35", linestyle=("--", ":", "-.")[i % 3], linewidth=1.2, label=label
        )
    ax.set_xlabel("episode")
    ax.set_ylabel(YLABEL)
    # Long titles on two lines rather than off the figure (about 64 characters fit).
    ax.set_title("\n".join(textwrap.wrap(title, 64)))
    ax.grid(alpha=0.3)
    ax.legend(loc="best")  # the corner the curves leave free
    return save_figure(fig, path)


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    """Write a matplotlib figure as a PNG atomically and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def plot_learning_curve(run_dir: Path, returns: Floats, sigma: float, title: str = "") -> Path:
    """``learning_curve.png`` of one run: raw episode returns and their smoothing."""
    return plot_curves(
        Path(run_dir) / "learning_curve.png",
        {f"smoothed (sigma={sigma:g})": [list(returns)]},
        sigma,
        title,
        raw=True,
    )
