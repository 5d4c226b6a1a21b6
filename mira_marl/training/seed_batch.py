"""Seed-batched training: S runs of one configuration in one process, ``mira train --seeds``.

The seeds share every kernel launch: one algorithm instance holds all of them, stacked
in front of each network's groups (``Algorithm.seeds``), so that an update, an action
draw and an optimiser step are one call for all seeds. Everything else stays per seed:
each seed is an ordinary ``Runner`` (its env batch, replay buffer, random streams,
counters, logs, TensorBoard and checkpoints) writing the ordinary run directory
``RUN_DIR/s<seed>``, so that ``mira eval``, ``mira report`` and even a single-seed
``--resume`` read it like any run. Before each evaluation, checkpoint and probe the
seed's slice of the stacked algorithm is copied into that runner's own (unstacked)
instance, with what the seed's logs still need from the stacked one (MIRA's acting
statistics: ``Algorithm.hand_over_interval``).

Independence: a seed's random draws come from its own generators only (the env's, the
buffer's, the warm-up's and, in the algorithm, one per seed), and every stacked kernel
computes each seed's slice exactly as it would alone (Adam uses the foreach kernel for
that, see ``Algorithm.adam``), so a seed's run is bit for bit the same whichever seeds
share its process (tests). Elementwise ops whose scalar tail would depend on the seeds in
the tensor run one seed's block at a time for that (``nn.per_seed``); docs/training.md
names the sizes where a last-bit difference remains. A seed's run here is the one
``mira train --seed s`` gives (an ordinary run is this loop's one-seed case,
``training.loop``). Model-based data (MAMBPO, MIRA's ``model_data``) runs for all
seeds at once too, each seed's rollouts going to its own model buffer.

The seeds move in lockstep (the same budget, env count and schedule), so every one of
them logs, evaluates and checkpoints at the same step. The parent directory holds
``seed_batch.json`` (the configuration and the seeds) and its own lock; ``mira train
--resume RUN_DIR`` continues all seeds from the newest checkpoint they all have.
"""

from __future__ import annotations

import copy
import json
import sys
from collections.abc import Collection
from datetime import datetime
from pathlib import Path
from typing import Any

from mira_marl.core.provenance import provenance
from mira_marl.envs import check_env_trusted
from mira_marl.training import io, limits
from mira_marl.training.config import TrainConfig, saved_config
from mira_marl.training.loop import TrainingLoop, stacked_algorithm
from mira_marl.training.resume import adopt_recorded_compile, record_changes
from mira_marl.training.runner import Runner

MANIFEST = "seed_batch.json"


def seed_dir(parent: Path, seed: int) -> Path:
    return Path(parent) / f"s{seed}"


def seed_config(cfg: TrainConfig, seed: int, parent: Path) -> TrainConfig:
    """The ordinary run configuration of one seed of a seed-batched run."""
    one = copy.deepcopy(cfg)
    one.seed, one.seeds = seed, []
    one.run_dir = seed_dir(parent, seed)
    one.resume = one.run_dir if cfg.resume is not None else None
    return one


def is_seed_batch_dir(path: Path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def load_seed_batch_config(parent: Path, trust_env: Collection[str] = ()) -> TrainConfig:
    """The configuration a seed-batched run recorded in ``parent``; a ``MODULE:FACTORY``
    env in it is refused unless ``trust_env`` names it (``envs.check_env_trusted``)."""
    data = json.loads((Path(parent) / MANIFEST).read_text())
    cfg = saved_config(data["config"])
    # Unpickling a checkpoint's env state runs code named in the file, so a run directory
    # cannot opt in for itself: only the resuming command line can (--system.pickle_env_state).
    cfg.system.pickle_env_state = False
    check_env_trusted(cfg.env, f"seed-batched run {str(parent)!r} ({MANIFEST})", trust_env)
    cfg.run_dir = Path(parent)
    cfg.checkpoint = None  # the resuming command's choice, never a recorded one
    return cfg


def common_checkpoint(parent: Path, seeds: list[int]) -> int:
    """The newest checkpoint episode every seed has (a kill between two seeds' checkpoints
    leaves the first seeds one checkpoint ahead)."""
    per_seed = []
    for seed in seeds:
        paths = io.checkpoint_paths(seed_dir(parent, seed))
        per_seed.append({io.checkpoint_episode(p) for p in paths})
    common = set.intersection(*per_seed) if per_seed else set()
    if not common:
        raise FileNotFoundError(
            f"{str(parent)!r}: no checkpoint episode that every seed {seeds} has; "
            "resume the seeds one by one (mira train --resume RUN_DIR/s<seed>)"
        )
    return max(common)


class SeedBatchRunner:
    """Runs ``cfg`` (with ``cfg.seeds``) to completion under ``cfg.run_dir``."""

    def __init__(self, cfg: TrainConfig, *, resume: bool = False) -> None:
        cfg.validate()
        if not cfg.seeds:
            raise ValueError("seeds: a seed-batched run needs at least one seed")
        self.cfg = cfg
        self.seeds = list(cfg.seeds)
        if cfg.run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            cfg.run_dir = Path("runs") / f"{cfg.env}-{cfg.algo}-seeds-{stamp}"
        self.run_dir = Path(cfg.run_dir)
        self.lock = io.RunLock(self.run_dir).acquire()
        self.runners: list[Runner] = []
        try:
            self._setup(cfg, resume)
        except BaseException:
            self._release()
            raise

    def _setup(self, cfg: TrainConfig, resume: bool) -> None:
        # The whole batch against the machine, once and before anything is written: its
        # seeds' runs and the stacked copy of their networks (each seed's Runner then
        # skips its own check).
        first = seed_config(cfg, self.seeds[0], self.run_dir)
        Runner._resolve_schedule(first, announce=False)
        limits.check_run_memory(first, seeds_in_process=len(self.seeds))
        if resume:
            if not is_seed_batch_dir(self.run_dir):
                raise ValueError(f"{str(self.run_dir)!r} holds no seed-batched run ({MANIFEST})")
            # The batch's recorded choice for auto (each seed's resume then checks it).
            adopt_recorded_compile(cfg, json.loads((self.run_dir / MANIFEST).read_text())["config"])
        compile_note = Runner._resolve_compile(cfg)  # once, for every seed, after the checks
        if resume:
            episode = common_checkpoint(self.run_dir, self.seeds)
        else:
            left = sorted(p.name for p in self.run_dir.iterdir() if p.name != io.LOCK_FILE)
            if left:
                raise ValueError(
                    f"run_dir {str(self.run_dir)!r} is not empty ({', '.join(left[:4])}); "
                    "pick another directory, or resume it with --resume"
                )
            io.write_json(
                self.run_dir / MANIFEST,
                {"seeds": self.seeds, "config": cfg.to_dict(), "provenance": provenance()},
            )
        note = {"seed_batch": {"seeds": self.seeds, "parent": ".."}}
        for seed in self.seeds:
            one = seed_config(cfg, seed, self.run_dir)
            if resume:
                assert one.run_dir is not None  # seed_config sets it
                paths = io.checkpoint_paths(one.run_dir)
                if io.checkpoint_episode(paths[-1]) != episode:  # the newer one is set aside
                    one.checkpoint = next(
                        p.name for p in paths if io.checkpoint_episode(p) == episode
                    )
            self.runners.append(
                Runner(one, resume=resume, provenance_extra=note, check_sizes=False, own_loop=False)
            )
        steps = {(r.env_steps, r.episodes, r.updates) for r in self.runners}
        if len(steps) > 1:
            raise ValueError(
                f"{str(self.run_dir)!r}: the seeds' checkpoints are at different points "
                f"(env steps, episodes, updates) {sorted(steps)}; resume them one by one"
            )
        lead = self.runners[0]
        warning = limits.batch_warning(lead.cfg, lead.algo, lead.buffer.capacity)
        if warning:  # the same for every seed: said once
            print(warning, file=sys.stderr, flush=True)
        if resume:
            # Every seed checked its checkpoint's config; the permitted changes (the same
            # for all, a longer budget say) go into the batch's own record too, so that
            # the next --resume of the batch starts from them.
            record_changes(self.run_dir / MANIFEST, lead.resume_changes, under="config")
        self.algo = stacked_algorithm(cfg, self.runners, self.seeds)
        self.loop = TrainingLoop(self.runners, self.algo, self.run_dir, batch=True)
        if compile_note and not resume:  # once the batch is set up: its errors come alone
            print(compile_note, file=sys.stderr)

    def _release(self) -> None:
        for r in self.runners:
            r.lock.release()
        self.lock.release()

    def run(self) -> list[dict[str, Any]]:
        """Train every seed to the budget; returns their summaries, in seed order."""
        try:
            return self.loop.run()
        finally:
            self._release()


def train_seeds(cfg: TrainConfig, *, resume: bool = False) -> list[dict[str, Any]]:
    """Run (or resume) a seed-batched run; returns each seed's summary."""
    return SeedBatchRunner(cfg, resume=resume).run()
