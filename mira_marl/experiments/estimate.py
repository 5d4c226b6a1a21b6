"""What a sweep will cost, from a short calibration run of each distinct trial shape.

``mira reproduce --profile paper --estimate`` (or ``estimate(groups)``) groups the trials
by everything that changes the cost of an episode (algorithm, scenario and every
override but the budget, the seed and the logging), trains each shape for a few episodes
after a short warm-up, measures the wall time per training episode, and extrapolates to
every trial's budget. Reported: seconds per episode and core-hours per shape, total
core-hours (trial time x torch threads), and the wall time on this machine with as many
parallel trials as the cores allow. Evaluation rounds and the warm-up are left out (a
few percent of a run at the default schedule), so the estimate is a lower bound of that
size; the calibration runs on this machine's CPU, and a GPU, where one is used, has to be
calibrated there.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mira_marl.experiments.sweep import (
    SeedBatch,
    SweepGroup,
    Trial,
    expand,
    members,
    seed_batches,
    validate_trials,
)
from mira_marl.training.runner import Runner
from mira_marl.training.seed_batch import SeedBatchRunner
from mira_marl.training.train_args import parse_train_args

#: Overrides that do not change what an episode costs.
_FREE = ("schedule.episodes", "schedule.warmup_steps", "schedule.buffer_size")


@dataclass
class ShapeCost:
    """One distinct trial shape: its calibration and what its trials will cost."""

    key: str
    trials: int
    episodes: int
    """Training episodes of all its processes together (a seed batch's episode is one
    episode of each of its seeds, taken together)."""
    seconds_per_episode: float
    threads: int
    processes: int = 0
    """Processes its trials run in (0: one per trial; fewer with ``--batch-seeds``)."""
    seeds: int = 1
    """Seeds per process (seed-batched shapes: more than 1)."""

    @property
    def core_hours(self) -> float:
        return self.episodes * self.seconds_per_episode * self.threads / 3600.0


def cost_key(trial: Trial) -> str:
    """What decides an episode's cost: algorithm, scenario and the overrides that matter."""
    kept = [
        f"{k}={v}" for k, v in trial.overrides if k not in _FREE and not k.startswith("logging.")
    ]
    return " ".join([trial.algo, trial.env, *kept])


def calibrate(trial: Trial, episodes: int, threads: int, seeds: Sequence[int] = ()) -> float:
    """Seconds per training episode of ``trial``'s shape: ``episodes`` episodes after a
    warm-up of two batches, timed between the first and the last logging row after it.
    ``seeds``: of a seed-batched process training these seeds (one episode of each)."""
    cfg = parse_train_args(trial.args(), quiet=True)
    # system.compile=auto as the whole trial decides it, not the short calibration run
    # (the compile itself falls before the first timed row).
    cfg.system.compile = cfg.compile_choice()[0]
    sched = cfg.schedule
    batch = sched.num_envs
    warm_episodes = 2 * batch
    sched.episodes = warm_episodes + max(episodes, 2 * batch)
    sched.warmup_steps = warm_episodes * sched.max_cycles
    cfg.logging.log_every = batch
    cfg.logging.eval_every = 0
    cfg.logging.checkpoint_every = 10**9
    cfg.logging.progress = "off"
    cfg.system.threads = threads
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="mira-estimate-") as tmp:
        cfg.run_dir = Path(tmp) / "run"
        cfg.seeds = list(seeds)
        cfg.validate()
        with contextlib.redirect_stdout(io.StringIO()):  # its "done:" line is not the user's
            if seeds:
                batch = SeedBatchRunner(cfg)
                batch.run()
                rows = batch.runners[0].rows
            else:
                Runner(cfg, on_log=rows.append).run()
    # At least two rows follow the warm-up (its budget is two or more logging intervals).
    timed = [r for r in rows if r["episodes"] > warm_episodes]
    first, last = timed[0], timed[-1]
    return (last["wall_time"] - first["wall_time"]) / (last["episodes"] - first["episodes"])


def estimate(
    groups: Sequence[SweepGroup],
    *,
    calibration_episodes: int = 48,
    threads: int = 1,
    echo: Callable[[str], None] = print,
    measure: Callable[..., float] = calibrate,
    batch_seeds: bool = False,
) -> list[ShapeCost]:
    """The cost of every trial shape of ``groups`` (see the module docstring).
    ``batch_seeds``: as ``mira sweep --batch-seeds`` would run them, each seed batch a
    shape of its own, calibrated as one seed-batched process."""
    if calibration_episodes < 1:
        raise ValueError(f"calibration_episodes must be >= 1, got {calibration_episodes}")
    trials = expand(groups)
    validate_trials(trials)
    units = seed_batches(None, trials) if batch_seeds else list(trials)
    shapes: dict[str, list[Trial | SeedBatch]] = {}
    for u in units:
        key = cost_key(members(u)[0])
        if isinstance(u, SeedBatch):
            key += f" [{len(u.trials)} seeds in one process]"
        shapes.setdefault(key, []).append(u)
    out = []
    for i, (key, group) in enumerate(shapes.items(), 1):
        t0 = time.monotonic()
        first = group[0]
        if isinstance(first, SeedBatch):
            seeds = [t.seed for t in first.trials]
            rate = measure(first.trials[0], calibration_episodes, threads, seeds=seeds)
        else:
            seeds = [first.seed]
            rate = measure(first, calibration_episodes, threads)
        echo(
            f"calibrated {i}/{len(shapes)} {key}: {rate:.3f} s/episode ({time.monotonic() - t0:.0f} s)"
        )
        # A process's budget: its trial's, or (all seeds in lockstep) its first seed's.
        budget = sum(dict(members(u)[0].overrides).get("schedule.episodes", 5000) for u in group)
        trials_here = sum(len(members(u)) for u in group)
        out.append(ShapeCost(key, trials_here, int(budget), rate, threads, len(group), len(seeds)))
    return out


def format_estimate(costs: Sequence[ShapeCost], threads: int, cores: int | None = None) -> str:
    """The estimate as a table, with the totals and the wall time on ``cores`` cores."""
    cores = cores or os.cpu_count() or 1
    jobs = max(1, cores // threads)
    lines = [
        "| trial shape | trials | episodes | s/episode | core-hours |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c in costs:
        lines.append(
            f"| {c.key} | {c.trials} | {c.episodes} | {c.seconds_per_episode:.3f} | {c.core_hours:.1f} |"
        )
    total = sum(c.core_hours for c in costs)
    # The trials spread over ``jobs`` parallel slots; no slot can finish before the longest
    # single trial, which bounds the wall time from below.
    longest = max(c.episodes / (c.processes or c.trials) * c.seconds_per_episode for c in costs)
    longest /= 3600.0
    wall = max(total / (jobs * threads), longest)
    lines += [
        "",
        f"total: {total:.1f} core-hours ({sum(c.trials for c in costs)} trials, "
        f"{threads} torch thread(s) each); on this machine ({cores} cores, {jobs} trials "
        f"at a time) about {wall:.1f} h of wall time. Calibrated on this CPU with the "
        "machine as loaded as it is now; evaluation rounds and the warm-up are not counted.",
    ]
    return "\n".join(lines)
