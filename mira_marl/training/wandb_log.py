"""Optional Weights & Biases logging (``--logging.wandb``), beside TensorBoard.

wandb is not a dependency (the ``mira-marl[wandb]`` extra installs it): it is imported
only when a run asks for it, and its absence is one line before any work starts. W&B
gets each metrics row (the scalars TensorBoard gets under ``charts/``, ``losses/``, ...,
at the row's env step); the per-episode returns stay TensorBoard's and episodes.csv's,
as W&B keeps one row per step and its steps only go forward.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mira_marl.core.extras import wandb_module
from mira_marl.training.io import atomic_write_text

#: The W&B run id of a run directory, so that ``--resume`` continues the same W&B run.
WANDB_ID_FILE = "wandb_run_id.txt"


def run_id(run_dir: Path) -> str:
    """The run directory's W&B run id: written on first use, read back on resume."""
    path = Path(run_dir) / WANDB_ID_FILE
    if path.exists():
        text = path.read_text().strip()
        if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", text):
            return text
    new = uuid.uuid4().hex[:16]
    atomic_write_text(path, new + "\n")
    return new


class ScalarWriter:
    """TensorBoard's ``SummaryWriter`` and, where asked for, a W&B run, behind the calls
    the runner makes: ``add_scalar`` (TensorBoard only: the per-episode series),
    ``add_row`` (a metrics row: both), ``flush`` and ``close``."""

    def __init__(self, tb: Any, wandb_run: Any = None) -> None:
        self.tb, self.wandb_run = tb, wandb_run

    def add_scalar(self, key: str, value: float, step: int) -> None:
        self.tb.add_scalar(key, value, step)

    def add_row(self, scalars: Mapping[str, float], step: int) -> None:
        for key, value in scalars.items():
            self.tb.add_scalar(key, value, step)
        if self.wandb_run is not None and scalars:
            self.wandb_run.log(dict(scalars), step=step)

    def flush(self) -> None:
        self.tb.flush()

    def close(self) -> None:
        self.tb.close()
        if self.wandb_run is not None:  # once: an interrupt closes, and so may the caller
            run, self.wandb_run = self.wandb_run, None
            run.finish()


def open_scalar_writer(cfg: Any, run_dir: Path, purge_step: int | None) -> ScalarWriter:
    """The run's scalar writer: TensorBoard in ``RUN/tb`` (``purge_step``: drop the events
    a crashed run logged at or after it), and a W&B run with ``logging.wandb``."""
    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(Path(run_dir) / "tb"), purge_step=purge_step)
    if not cfg.logging.wandb:
        return ScalarWriter(tb)
    wandb = wandb_module()
    run = wandb.init(
        project=cfg.logging.wandb_project,
        entity=cfg.logging.wandb_entity,
        name=Path(run_dir).name,
        id=run_id(run_dir),
        resume="allow",  # --resume continues the same W&B run
        dir=str(run_dir),
        config=cfg.to_dict(),
        # A seed-batched process trains one run per seed, each its own W&B run.
        reinit="create_new",
    )
    return ScalarWriter(tb, run)
