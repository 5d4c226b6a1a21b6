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
names the sizes where a last-bit difference remains. It is not the same run as ``mira train --seed s``:
there the algorithm draws from the process's global generator. Model-based data
(MAMBPO, MIRA's ``model_data``) runs for all seeds at once too (``_model_data``), each
seed's rollouts going to its own model buffer.

The seeds move in lockstep (the same budget, env count and schedule), so every one of
them logs, evaluates and checkpoints at the same step. The parent directory holds
``seed_batch.json`` (the configuration and the seeds) and its own lock; ``mira train
--resume RUN_DIR`` continues all seeds from the newest checkpoint they all have.
"""

from __future__ import annotations

import copy
import json
import signal
import sys
import time
from collections.abc import Collection
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from mira_marl import limits
from mira_marl.buffers import Batch
from mira_marl.config import TrainConfig, saved_config
from mira_marl.provenance import provenance
from mira_marl.training import io
from mira_marl.training.errors import NonFiniteError, RunInterrupted
from mira_marl.training.runner import Runner, StopOnSignal, algorithm_class, all_finite

MANIFEST = "seed_batch.json"
#: Offset of the algorithm's per-seed generator from the seed (the runner's own streams
#: use +17, +29, +41, +43).
GENERATOR_OFFSET = 59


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
    from mira_marl.envs import check_env_trusted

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
        cls = algorithm_class(cfg.algo)
        if cfg.run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            cfg.run_dir = Path("runs") / f"{cfg.env}-{cfg.algo}-seeds-{stamp}"
        self.run_dir = Path(cfg.run_dir)
        self.lock = io.RunLock(self.run_dir).acquire()
        self.runners: list[Runner] = []
        try:
            self._setup(cfg, cls, resume)
        except BaseException:
            self._release()
            raise

    def _setup(self, cfg: TrainConfig, cls, resume: bool) -> None:
        # The whole batch against the machine, once and before anything is written: its
        # seeds' runs and the stacked copy of their networks (each seed's Runner then
        # skips its own check).
        first = seed_config(cfg, self.seeds[0], self.run_dir)
        Runner._resolve_schedule(first, announce=False)
        limits.check_run_memory(first, seeds_in_process=len(self.seeds))
        if resume:
            if not is_seed_batch_dir(self.run_dir):
                raise ValueError(f"{str(self.run_dir)!r} holds no seed-batched run ({MANIFEST})")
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
                Runner(one, resume=resume, provenance_extra=note, check_sizes=False)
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
            from mira_marl.training.resume import record_changes

            record_changes(self.run_dir / MANIFEST, lead.resume_changes, under="config")
        self.algo = cls.build(lead.spec, cfg, seeds=len(self.seeds))
        # Each runner built its seed's algorithm under that seed (the ordinary
        # initialisation), or loaded it from its checkpoint: stack them.
        self.algo.load_seed_train_states([r.algo.train_state() for r in self.runners])
        device = lead.env.device
        self.generators = [
            torch.Generator(device=device).manual_seed(seed + GENERATOR_OFFSET)
            for seed in self.seeds
        ]
        for i, r in enumerate(self.runners):
            if resume and r.restored_seed_batch is not None:
                self.generators[i].set_state(r.restored_seed_batch["generator"])
            r.seed_batch_state = lambda g=self.generators[i]: {
                "generator": g.get_state(),
                "seeds": self.seeds,
            }
        self.algo.set_seed_generators(self.generators)

    def _release(self) -> None:
        for r in self.runners:
            r.lock.release()
        self.lock.release()

    # ----------------------------------------------------------------------- loop
    def run(self) -> list[dict[str, Any]]:
        """Train every seed to the budget; returns their summaries, in seed order."""
        try:
            with StopOnSignal() as self._stop:
                return self._run()
        finally:
            self._release()

    def _run(self) -> list[dict[str, Any]]:
        cfg, lead = self.cfg, self.runners[0]
        progress = io.Progress(cfg.schedule.episodes, cfg.logging.progress)
        eta = limits.EtaWatch(cfg.schedule.episodes)
        tick = time.monotonic()
        while lead.episodes < cfg.schedule.episodes:
            t0 = time.monotonic()
            self._collect()
            t1 = time.monotonic()
            self._learn()
            now = time.monotonic()
            for r in self.runners:  # the seeds share the process's time
                r._add_time(t1 - t0, now - t1, now - tick, len(self.runners))
            tick = now
            recent = [x for r in self.runners for x in r.interval_returns[-20:]]
            progress.update(
                lead.episodes,
                lead.env_steps,
                float(np.mean(recent)) if recent else float("nan"),
                lead.interval_rate(now) * len(self.runners),
                lead.wall_time,
                warmup=lead._warming_up(),
            )
            eta.update(lead.episodes, warmup=lead._warming_up())
            if lead.periodic_due():
                self.sync()
                for r in self.runners:
                    r._periodic()
                tick = time.monotonic()
            if self._stop.signum and lead.episodes < cfg.schedule.episodes:
                progress.close()
                self._interrupt(self._stop.signum)
        # The last line: the process's mean rate over the run (all its seeds' env steps).
        rate = lead.mean_rate() * len(self.runners)
        progress.update(lead.episodes, lead.env_steps, float("nan"), rate, lead.wall_time, True)
        progress.close()
        summaries = []
        for r in self.runners:
            r.tb.close()
            summaries.append(r.finish(r.last_eval))
        return summaries

    def sync(self) -> None:
        """Copy each seed's slice of the stacked algorithm into its runner's own instance
        (which evaluation and the checkpoints read)."""
        for i, r in enumerate(self.runners):
            r.algo.load_train_state(self.algo.seed_train_state(i, r.algo))
        self.algo.hand_over_interval([r.algo for r in self.runners])

    def _collect(self) -> None:
        lead = self.runners[0]
        if lead._warming_up():  # each seed's own warm-up stream
            self.algo.reset_episodes(torch.stack([r._collect_step() for r in self.runners]))
            return
        obs = torch.stack([r.obs for r in self.runners])  # [S, E, N, D]
        state = torch.stack([r.state for r in self.runners])  # [S, E, state]
        if self.algo.capabilities.hidden_input:  # masac-oracle: each seed's envs' types
            infos = [r.env.current_info() for r in self.runners]
            hidden = {k: torch.stack([i[k] for i in infos]) for k in infos[0]}  # [S, E, ...]
            actions = self.algo.act(obs, state, hidden=hidden, pools=lead.env.hidden_pools())
        else:
            actions = self.algo.act(obs, state)  # [S, E, N, A]
        extras = self.algo.act_extras()  # each [S, E, ...]
        done = [
            r._collect_step(a, {k: v[i] for k, v in extras.items()} or None)
            for i, (r, a) in enumerate(zip(self.runners, actions, strict=True))
        ]
        self.algo.reset_episodes(torch.stack(done))  # [S, E]

    def _learn(self) -> None:
        cfg, lead = self.cfg, self.runners[0]
        if lead.on_policy:
            self._learn_on_policy()
            return
        if not lead.learning_ready():
            return
        if lead.model_spec is not None:
            self._model_data()
        for r in self.runners:
            r.update_credit += cfg.schedule.updates_per_step
        while lead.update_credit >= 1.0:
            batches, windows = [], []
            for r in self.runners:
                r.update_credit -= 1.0
                batch, window = r.sample_update_batch()
                batches.append(batch)
                windows.append(window)
            if any("from_model" in b.extra for b in batches):
                # A seed whose model buffer is still empty trains on real rows only (as it
                # would alone); its rows say so, so that the seeds' batches stack.
                for b in batches:
                    b.extra.setdefault("from_model", b.reward.new_zeros(b.reward.shape[0]).bool())
                common = set.intersection(*(set(b.extra) for b in batches))
                batches = [
                    replace(b, extra={k: v for k, v in b.extra.items() if k in common})
                    for b in batches
                ]
            # Every seed's run samples windows alike: all of them or none.
            stacked = None if windows[0] is None else Batch.stack(cast("list[Batch]", windows))
            metrics = self.algo.update(Batch.stack(batches), stacked)  # each [S]
            self._check_finite(metrics)
            for i, r in enumerate(self.runners):
                r._record({k: v[i] for k, v in metrics.items()}, check=False)
            if self.algo.diagnostics_request() is not None:
                # Each seed probes its own instance (synced to this update) on its own
                # stream, exactly as an ordinary run of it does.
                self.sync()
                for r in self.runners:
                    r.diagnose()
                self.algo.take_diagnoses([r.algo for r in self.runners])

    def _model_data(self) -> None:
        """Model-based data, as each seed's ordinary run makes it (``Runner._model_data``):
        the world-model steps on every seed's real batch from its own model stream,
        stacked ``[S, B]``, and one branched rollout from every seed's start windows,
        whose transitions (one batch per seed) go to each seed's own model buffer."""
        train, rollout = self.runners[0].model_data_due()
        if train:
            for _ in range(self.runners[0]._model_spec().train_steps):
                real = Batch.stack([r.model_train_batch() for r in self.runners])
                metrics = self.algo.model_update(real)  # each [S]
                self._check_finite(metrics)
                for i, r in enumerate(self.runners):
                    r._record({k: v[i] for k, v in metrics.items()}, count_update=False)
        if rollout:
            made = self.algo.model_transitions(
                Batch.stack([r.model_starts() for r in self.runners])
            )
            assert not isinstance(made, Batch)  # seed-batched: one batch per seed
            for i, r in enumerate(self.runners):
                r.store_model_rows(None if made is None else made[i])

    def _learn_on_policy(self) -> None:
        """On-policy (COMA): when a rollout is due, one update on every seed's data as its
        ordinary run would take it (``Runner.on_policy_data``: the latest rollout and,
        with a replay critic, minibatches from the seed's own buffer stream), stacked
        ``[S, T, E]`` and ``[S, B]``."""
        if not self.runners[0].rollout_due():
            return
        data = [r.on_policy_data() for r in self.runners]
        rollout = Batch.stack([d[0] for d in data])
        if data[0][1] is None:
            metrics = self.algo.update(rollout)
        else:
            # Every seed's run draws the same number of minibatches.
            per_seed = [cast("list[Batch]", d[1]) for d in data]
            replay = [Batch.stack([r[j] for r in per_seed]) for j in range(len(per_seed[0]))]
            metrics = self.algo.update(rollout, replay=replay)
        self._check_finite(metrics)
        for i, r in enumerate(self.runners):
            r._record({key: v[i] for key, v in metrics.items()}, check=False)

    def _check_finite(self, metrics: dict[str, torch.Tensor]) -> None:
        """One fused check of every seed's losses and parameters; when it fails, the first
        seed whose own check fails stops the run with that seed's message."""
        if not hasattr(self, "_params"):
            self._params = [p.detach() for p in self.algo.parameters()]
        if all_finite(metrics, self._params):
            return
        self.sync()
        for r in self.runners:
            r._write_tables()
        for i, r in enumerate(self.runners):
            try:
                r._check_finite({k: v[i] for k, v in metrics.items()})
            except NonFiniteError as exc:
                raise NonFiniteError(
                    f"seed {self.seeds[i]}: {exc} (seed-batched: resume all seeds with "
                    f"--resume {self.run_dir})"
                ) from None
        raise NonFiniteError(
            f"non-finite values at update {self.runners[0].updates + 1} in {self.run_dir}"
        )

    def _interrupt(self, signum: int) -> None:
        self.sync()
        lead = self.runners[0]
        # The seeds' checkpoints are one set only if they hold the same step. Where every
        # seed has a checkpoint of this episode count already (a stop soon after the
        # periodic one), it stays: overwriting it seed by seed would leave, if the process
        # died in between, two files of one name that hold different steps. A resume from
        # it replays the steps since, exactly.
        written = all(
            (paths := io.checkpoint_paths(r.run_dir))
            and io.checkpoint_episode(paths[-1]) == r.episodes
            for r in self.runners
        )
        for r in self.runners:
            r._stop_with_checkpoint(write=not written)
        raise RunInterrupted(
            f"{signal.Signals(signum).name}: stopped every seed at episode {lead.episodes} "
            f"(env step {lead.env_steps}), checkpointed; continue with: mira train --resume "
            f"{self.run_dir}",
            signum,
        )


def train_seeds(cfg: TrainConfig, *, resume: bool = False) -> list[dict[str, Any]]:
    """Run (or resume) a seed-batched run; returns each seed's summary."""
    return SeedBatchRunner(cfg, resume=resume).run()
