"""Figures: learning curves smoothed with a 1-D Gaussian filter, as in the paper."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mira_marl.training.io import atomic_write_bytes
from mira_marl.training.metrics import gaussian_smooth


def plot_learning_curve(
    run_dir: Path, returns: Sequence[float], sigma: float, title: str = ""
) -> Path:
    """``learning_curve.png``: raw episode returns (faint) and their Gaussian smoothing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(1, len(returns) + 1)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    if len(returns):
        ax.plot(x, returns, color="tab:blue", alpha=0.2, linewidth=0.6, label="episode return")
        ax.plot(
            x,
            gaussian_smooth(returns, sigma),
            color="tab:blue",
            linewidth=1.8,
            label=f"smoothed (sigma={sigma:g})",
        )
    ax.set_xlabel("episode")
    ax.set_ylabel("episode return (sum over learning agents)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    path = Path(run_dir) / "learning_curve.png"
    atomic_write_bytes(path, buf.getvalue())
    return path
