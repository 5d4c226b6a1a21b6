"""The experiment runner: collect, store, update, evaluate, log, checkpoint, resume.

Algorithms only act and update (``mira_marl.algos.base.Algorithm``); everything else
lives here and is the same for every algorithm. What differs is read from the
algorithm's ``capabilities`` (action kind, replay windows), never from its name.
"""

from __future__ import annotations

import math
import random
import sys
import time
from collections.abc import Callable, Mapping
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mira_marl.algos.base import Acting, EnvSpec, ModelDataSpec, act_in
from mira_marl.core.buffers import Batch, ModelBuffer, ReplayBuffer, mix_batches
from mira_marl.core.provenance import provenance
from mira_marl.envs import factory_name
from mira_marl.envs.vec_env import VecEnv
from mira_marl.training import io, limits
from mira_marl.training.build import (
    build_algorithm,
    build_envs,
    replay_capacity,
)
from mira_marl.training.config import (
    ALGORITHMS,
    TOOLCHAIN_EAGER,
    TrainConfig,
    seed_batch_refusal,
)
from mira_marl.training.errors import NonFiniteError
from mira_marl.training.loop import (
    OneRun,
    TrainingLoop,
    all_finite,
    loss_metrics,
    stacked_algorithm,
    take_marker,
)
from mira_marl.training.metrics import (
    convergence_duration,
    convergence_reward,
    late_metric_summary,
)
from mira_marl.training.plots import plot_learning_curve
from mira_marl.training.resume import (
    adopt_recorded_compile,
    check_resume_config,
    config_hash,
    config_record,
    load_algorithm_state,
    record_changes,
)
from mira_marl.training.wandb_log import open_scalar_writer

#: The counters a checkpoint holds (``Runner._checkpoint_state``), restored on resume.
CHECKPOINT_COUNTERS = (
    "env_steps",
    "episodes",
    "updates",
    "wall_time",
    "process_time",
    "update_credit",
    "next_log",
    "next_eval",
    "next_ckpt",
)


def numpy_rng_state() -> dict[str, Any]:
    """NumPy's global random state as plain data for a checkpoint: the MT19937 key as an
    int64 tensor ``[624]`` instead of a NumPy array, which the safe loader refuses."""
    st = np.random.get_state(legacy=False)
    return {
        "bit_generator": str(st["bit_generator"]),
        "key": torch.from_numpy(np.asarray(st["state"]["key"]).astype(np.int64)),
        "pos": int(st["state"]["pos"]),
        "has_gauss": int(st["has_gauss"]),
        "gauss": float(st["gauss"]),
    }


def set_numpy_rng_state(plain: dict[str, Any], path: Path) -> None:
    """The inverse of ``numpy_rng_state``; a malformed entry is one line naming ``path``."""
    try:
        np.random.set_state(
            {
                "bit_generator": str(plain["bit_generator"]),
                "state": {
                    "key": plain["key"].numpy().astype(np.uint32),
                    "pos": int(plain["pos"]),
                },
                "has_gauss": int(plain["has_gauss"]),
                "gauss": float(plain["gauss"]),
            }
        )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(
            f"checkpoint {path.name}: rng.numpy is not a NumPy random state "
            f"(bit_generator, key [624], pos, has_gauss, gauss): {exc}"
        ) from None


#: A run with fewer gradient updates is reported as not trained (summary "trained": false).
MIN_TRAINED_UPDATES = 1000

METRICS_FILE, EPISODES_FILE, SUMMARY_FILE, CONFIG_FILE = (
    "metrics.csv",
    "episodes.csv",
    "summary.json",
    "config.json",
)
ROW_COLUMNS = (
    "episodes",
    "env_steps",
    "updates",
    "wall_time",
    "train_return",
    "train_return_std",
    "eval_return",
    "eval_return_std",
    "env_steps_per_s",
)


def random_actions(env: VecEnv, generator: torch.Generator) -> torch.Tensor:
    """Uniform actions over the action space, for warm-up."""
    e, n = env.num_envs, env.num_agents
    if env.continuous_actions:
        low, high = env.action_bounds()
        u = torch.rand(
            (e, n, env.action_dim), generator=generator, device=env.device, dtype=env.dtype
        )
        return low + u * (high - low)
    return torch.randint(0, env.action_dim, (e, n), generator=generator, device=env.device)


def fill_random(env: VecEnv, buffer: ReplayBuffer, steps: int, seed: int = 0) -> None:
    """Store ``steps`` vector steps of uniformly random play (tests and benchmarks)."""
    gen = torch.Generator(device=env.device).manual_seed(seed)
    obs, state = env.reset(seed=seed)
    for _ in range(steps):
        action = random_actions(env, gen)
        out = env.step(action)
        buffer.add_step(obs, state, action, out)
        obs, state = out.obs, out.state


@torch.no_grad()
def evaluate_agents(
    algo: Acting, env: VecEnv, episodes: int, deterministic: bool = True
) -> torch.Tensor:
    """Returns ``[episodes, N]``: each learning agent's return in each episode.

    Runs ``env.num_envs`` episodes at a time from a fresh reset (every env restarts
    together, so each batch is exactly one episode per env).
    """
    returns: list[torch.Tensor] = []
    saved = algo.act_state()  # training's held latents and histories come back afterwards
    while sum(r.shape[0] for r in returns) < episodes:
        obs, state = env.reset()
        algo.reset_episodes(torch.ones(env.num_envs, dtype=torch.bool, device=env.device))
        total = torch.zeros(env.num_envs, env.num_agents, device=env.device)
        finished = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
        while not bool(finished.all()):
            out = env.step(act_in(algo, env, obs, state, deterministic))
            total += torch.where(finished[:, None], 0.0, out.reward.float())
            finished |= out.done
            algo.reset_episodes(out.done)
            obs, state = out.obs, out.state
        returns.append(total)
    algo.load_act_state(saved)
    return torch.cat(returns)[:episodes].cpu()


def evaluate(algo: Acting, env: VecEnv, episodes: int, deterministic: bool = True) -> torch.Tensor:
    """Returns ``[episodes]`` of episode returns summed over learning agents."""
    return evaluate_agents(algo, env, episodes, deterministic).sum(-1)


def team_returns(returns: torch.Tensor, teams: list[str]) -> dict[str, torch.Tensor]:
    """``[..., N]`` per-agent returns -> {team: ``[...]`` summed over its agents}."""
    return {
        name: returns[..., [i for i, t in enumerate(teams) if t == name]].sum(-1)
        for name in dict.fromkeys(teams)
    }


#: What ``Runner._restore`` reads of a checkpoint (``Runner._checkpoint_state`` writes
#: all of it); ``seed_batch`` is optional, as a seed resumed alone may lack it.
CHECKPOINT_PARTS = (
    "algo",
    "buffer",
    "env",
    "eval_env",
    "rng",
    "counters",
    "ep_return",
    "ep_step",
    "model_buffer",
    "ep_team_return",
    "rows",
    "episode_log",
    "team_log",
    "interval",
)
CHECKPOINT_RNG = ("torch", "numpy", "python", "action", "diagnostics", "model")


def _check_checkpoint_parts(path: Path, ck: Mapping[str, Any]) -> None:
    """One line naming what a checkpoint lacks of what this version writes, before any of
    it is restored (a checkpoint of an earlier format is not read)."""
    missing = [k for k in CHECKPOINT_PARTS if k not in ck]
    if not missing:
        rng, counters = ck["rng"], ck["counters"]
        missing = [f"rng.{k}" for k in CHECKPOINT_RNG if k not in rng]
        missing += [f"counters.{k}" for k in CHECKPOINT_COUNTERS if k not in counters]
    if missing:
        raise ValueError(
            f"checkpoint {path.name} lacks {', '.join(missing)}: it was written in an earlier "
            "format, which this version does not resume"
        )


class Runner:
    """Runs ``cfg`` to completion in ``cfg.run_dir``; ``resume=True`` continues it."""

    def __init__(
        self,
        cfg: TrainConfig,
        *,
        resume: bool = False,
        on_log: Callable[[dict], None] | None = None,
        provenance_extra: dict[str, Any] | None = None,
        check_sizes: bool = True,
        own_loop: bool = True,
    ) -> None:
        """``provenance_extra``: more to record under config.json's provenance (a
        seed-batched run's seeds). ``check_sizes``: check the run's memory against the
        machine's and warn of a batch it can never draw (``mira_marl.training.limits``) in
        setup; False where the caller checks them (a seed batch, for all its seeds).
        ``own_loop``: build the run's training loop (``loop``) now; False for a seed of
        a seed batch, which runs in the batch's loop."""
        cfg.validate()
        self.check_sizes = check_sizes
        self.provenance_extra = dict(provenance_extra or {})
        self.cfg = cfg
        self.on_log = on_log
        self.last_eval: torch.Tensor | None = None
        #: Seed-batched runs (``training.seed_batch``): what the run adds to each of its
        #: checkpoints, and what it finds there on resume.
        self.seed_batch_state: Callable[[], Any] | None = None
        self.restored_seed_batch: Any = None
        self.resumed = resume
        self._loop: TrainingLoop | None = None
        #: On resume: the settings that took new values (``RESUME_MAY_CHANGE``), as
        #: dotted name -> (recorded, new).
        self.resume_changes: dict[str, tuple[Any, Any]] = {}
        if cfg.run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            cfg.run_dir = Path("runs") / f"{cfg.env}-{cfg.algo}-s{cfg.seed}-{stamp}"
        self.run_dir = Path(cfg.run_dir)
        # One writer per run directory, taken before anything is written.
        self.lock = io.RunLock(self.run_dir).acquire()
        try:
            self._setup(cfg, resume)
            if own_loop:  # built with the run, as its algorithm is (on the run's device)
                self.loop()
        except BaseException:
            self.lock.release()
            raise

    def _setup(self, cfg: TrainConfig, resume: bool) -> None:
        self._check_run_dir(resume)
        # Disk full, read-only or not ours: one line now, not a traceback after the setup.
        io.probe_writable(self.run_dir)
        self._resolve_schedule(cfg, announce=not resume)
        # The checkpoint comes first on resume: a config it was not trained with is refused
        # before anything is built.
        resumed = self._open_resume_checkpoint(cfg) if resume else None
        # What the run will hold against what the machine has: a setting with a few zeros
        # too many is one line now, before the envs, networks and buffer exist. The check
        # reads the env's spec from one env; the run reuses it.
        spec = limits.check_run_memory(cfg) if self.check_sizes else None
        torch.set_num_threads(cfg.system.threads)
        torch.set_flush_denormal(cfg.system.flush_denormal)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        random.seed(cfg.seed)

        self.env = build_envs(cfg, cfg.schedule.num_envs, cfg.seed)
        self.eval_env = build_envs(cfg, cfg.logging.eval_episodes, cfg.seed + 1_000_003)
        self.spec = spec if spec is not None else EnvSpec.from_env(self.env)
        # Decided after the input checks (a run auto compiles probes the compiler first).
        compile_note = self._resolve_compile(cfg)
        self.algo = build_algorithm(cfg, self.spec)
        # Record the preset's effective settings, so config.json says what really ran.
        entry = ALGORITHMS[cfg.algo]
        setattr(cfg, entry.config_field, cfg.algo_config())
        self._build_buffers(cfg)
        self._init_counters(cfg)
        self.obs, self.state = self.env.reset(seed=cfg.seed)
        self._reset_interval()
        self.next_log = cfg.logging.log_every
        self.next_eval = cfg.logging.eval_every if cfg.logging.eval_every > 0 else math.inf
        self.next_ckpt = cfg.logging.checkpoint_every
        if resume:
            assert resumed is not None  # opened above
            self._restore(*resumed)
            # The permitted changes (a longer budget, say) go into config.json, which then
            # records what the run continues with.
            record_changes(self.run_dir / CONFIG_FILE, self.resume_changes)
        else:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            io.write_json(
                self.run_dir / CONFIG_FILE,
                {**cfg.to_dict(), "provenance": {**provenance(), **self.provenance_extra}},
            )

        # purge_step drops the events a crashed run logged after its checkpoint, those past
        # its env step; the checkpoint's own step stays, as its row (a finished run's last
        # row, say, which an extended run keeps) was logged before it was written.
        self.tb = open_scalar_writer(self.cfg, self.run_dir, self.env_steps + 1 if resume else None)
        if compile_note and not resume:  # once the run is set up: its errors come alone
            print(compile_note, file=sys.stderr)

    def _check_run_dir(self, resume: bool) -> None:
        """A fresh run needs an empty directory; a resumed one drops half-written files."""
        if resume:
            # Files a killed writer left half-written; ours now, as we hold the lock.
            io.remove_stale_tmp(self.run_dir)
        if not resume and io.checkpoint_paths(self.run_dir):
            raise ValueError(
                f"run_dir {str(self.run_dir)!r} already holds a run; resume it with --resume or pick another"
            )
        if not resume:
            left = sorted(p.name for p in self.run_dir.iterdir() if p.name != io.LOCK_FILE)
            if left:
                raise ValueError(
                    f"run_dir {str(self.run_dir)!r} is not empty ({', '.join(left[:4])}"
                    f"{', ...' if len(left) > 4 else ''}) and has no checkpoint to resume; "
                    "pick another directory or remove it"
                )

    def _build_buffers(self, cfg: TrainConfig) -> None:
        """The replay (and model-data) buffers and the run's own generators."""
        self.window, self.back = self.algo.window_length, self.algo.window_back
        capacity = replay_capacity(cfg, self.algo)
        self.on_policy = not self.algo.capabilities.off_policy
        self.replay_batches = self.algo.replay_batches if self.on_policy else 0
        # Model-based data (MAMBPO-style): the runner schedules model training, branched
        # rollouts and mixed batches; the replay also keeps each step's index in its
        # episode, so that rollouts stop at the step limit.
        self.model_spec = self.algo.model_data_spec() if self.algo.capabilities.model_data else None
        extras = dict(self.algo.replay_extras())
        if self.model_spec is not None:
            if self.on_policy:
                raise ValueError(f"{cfg.algo}: model data needs an off-policy update")
            extras["episode_step"] = ((), torch.long)
        self.buffer = ReplayBuffer.for_env(self.env, capacity, seed=cfg.seed, extra=extras)
        if self.check_sizes:
            warning = limits.batch_warning(cfg, self.algo, self.buffer.capacity)
            if warning:  # said now, not after a whole run without an update
                print(warning, file=sys.stderr, flush=True)
        self.ep_step = torch.zeros(cfg.schedule.num_envs, dtype=torch.long, device=self.env.device)
        self.model_buffer = None
        if self.model_spec is not None:
            self.model_buffer = ModelBuffer(
                self.model_spec.buffer_size,
                self.env.num_agents,
                self.env.obs_dim,
                self.env.state_dim,
                self.env.action_dim,
                continuous_actions=self.env.continuous_actions,
                device=self.env.device,
                seed=cfg.seed + 41,
                extra=self.model_spec.extra,
            )
        # Start states and model batches have their own stream: the real replay's
        # sampling is the same with model data on or off.
        self.model_gen = torch.Generator(device=self.env.device).manual_seed(cfg.seed + 43)
        self.action_gen = torch.Generator(device=self.env.device).manual_seed(cfg.seed + 17)
        # Diagnostics draw their replay samples with their own generator, so that
        # switching them on or off leaves the training batches unchanged.
        self.diag_gen = torch.Generator(device=self.env.device).manual_seed(cfg.seed + 29)

    def _init_counters(self, cfg: TrainConfig) -> None:
        """Counters and logs (all restored on resume)."""
        self.env_steps = self.episodes = self.updates = 0
        self.wall_time = 0.0
        #: This run's share of the processes it trained in: each stretch of wall time over
        #: the runs its process trained then (a seed batch's S seeds share it; a member
        #: resumed alone pays its own).
        self.process_time = 0.0
        self.update_credit = 0.0
        self.rows: list[dict[str, Any]] = []
        self.episode_log: list[tuple[int, int, float]] = []  # (episode, env_steps, return)
        self.ep_return = torch.zeros(cfg.schedule.num_envs, device=self.env.device)
        # Competitive runs (learners on several teams) also log each team's return.
        learner_teams = self.env.learner_teams()
        self.team_names = list(dict.fromkeys(learner_teams))
        self.team_matrix: torch.Tensor | None
        if len(self.team_names) > 1:
            index = torch.tensor([self.team_names.index(t) for t in learner_teams])
            self.team_matrix = torch.nn.functional.one_hot(index, len(self.team_names)).to(
                device=self.env.device, dtype=torch.float32
            )  # [N, teams]: sums each agent's reward into its team
        else:
            self.team_names, self.team_matrix = [], None
        self.ep_team_return = torch.zeros(
            cfg.schedule.num_envs, len(self.team_names), device=self.env.device
        )
        self.team_log: list[tuple[float, ...]] = []  # per episode, aligned with episode_log

    @staticmethod
    def _resolve_schedule(cfg: TrainConfig, announce: bool) -> None:
        """Fix the numbers the run will really use, so that config.json records them: the
        episode budget rounded up to whole batches of envs, and the warm-up."""
        sched = cfg.schedule
        rounded = sched.rounded_episodes()
        if announce and rounded != sched.episodes:
            print(
                f"mira: note: schedule.episodes={sched.episodes} is not a multiple of "
                f"schedule.num_envs={sched.num_envs} (the envs finish their episodes "
                f"together): training {rounded} episodes",
                file=sys.stderr,
            )
        sched.episodes = rounded
        warmup = sched.effective_warmup()
        budget = rounded * sched.max_cycles
        if announce and warmup >= budget:
            print(
                f"mira: note: the warm-up ({warmup} env steps of random actions) covers the "
                f"whole budget ({budget} env steps): nothing will be learned; lower "
                "schedule.warmup_steps or raise schedule.episodes",
                file=sys.stderr,
            )
        sched.warmup_steps = warmup

    @staticmethod
    def _resolve_compile(cfg: TrainConfig) -> str | None:
        """``system.compile=auto`` decided for this run (``TrainConfig.compile_choice``),
        so that config.json records what ran. Returns the note to print once the run's
        setup has passed (where auto compiles, as the first update then waits for the
        compile, or lacks a working toolchain), else None."""
        on, why = cfg.compile_choice()
        note = None
        if cfg.system.compile == "auto" and (on or why.startswith(TOOLCHAIN_EAGER)):
            off = "; --system.no_compile trains eager" if on else ""
            note = f"mira: note: system.compile {why}{off}"
        cfg.system.compile = on
        return note

    # ---------------------------------------------------------------- bookkeeping
    def _reset_interval(self) -> None:
        self.interval_returns: list[float] = []
        # Sums and counts per key: some metrics (diagnostics) come from only some updates.
        self.interval_metrics: dict[str, torch.Tensor] = {}
        self.interval_counts: dict[str, int] = {}
        self.interval_updates = 0
        self.time_collect = self.time_update = 0.0
        self.interval_start = (time.monotonic(), self.env_steps)

    def _checkpoint_state(self) -> dict[str, Any]:
        record = config_record(self.cfg)
        return {
            # The settings the run trains with, for --resume to compare against (plain
            # JSON data), and their hash.
            "config": record,
            "config_hash": config_hash(record),
            "algo": self.algo.train_state(),
            "buffer": self.buffer.state_dict(),
            "env": self.env.get_state(),
            "eval_env": self.eval_env.get_state(),
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy": numpy_rng_state(),
                "python": random.getstate(),  # (version, 625 ints, None): plain already
                "action": self.action_gen.get_state(),
                "diagnostics": self.diag_gen.get_state(),
                "model": self.model_gen.get_state(),
            },
            "counters": {k: getattr(self, k) for k in CHECKPOINT_COUNTERS},
            "ep_return": self.ep_return.clone(),
            "ep_step": self.ep_step.clone(),
            "model_buffer": None if self.model_buffer is None else self.model_buffer.state_dict(),
            "ep_team_return": self.ep_team_return.clone(),
            # A seed-batched run's own state of this seed (its algorithm's generator).
            "seed_batch": self.seed_batch_state() if self.seed_batch_state else None,
            "rows": list(self.rows),
            "episode_log": list(self.episode_log),
            "team_log": list(self.team_log),
            # The logging interval in progress (empty at the regular checkpoints, which follow
            # a row; partial at an interrupt), so the resumed run's next row is the same.
            "interval": {
                "returns": list(self.interval_returns),
                "metrics": {k: v.clone() for k, v in self.interval_metrics.items()},
                "counts": dict(self.interval_counts),
                "updates": self.interval_updates,
            },
        }

    def _load_interval(self, state: dict[str, Any]) -> None:
        self.interval_returns = list(state["returns"])
        self.interval_metrics = dict(state["metrics"])
        self.interval_counts = dict(state["counts"])
        self.interval_updates = int(state["updates"])

    def _open_resume_checkpoint(self, cfg: TrainConfig) -> tuple[Path, dict[str, Any]]:
        """The checkpoint a resume continues from, after checking that ``cfg`` is the
        config it was trained with (``resume.check_resume_config``)."""
        if cfg.checkpoint is not None:
            path, ck = io.load_checkpoint(self.run_dir, cfg.checkpoint)
        else:
            path, ck, skipped = io.load_newest_intact(self.run_dir)
            io.warn_skipped(skipped, path)
            # A damaged file is kept for inspection, but out of the rotation: the resumed run
            # writes its own checkpoint of that episode again.
            for bad, _ in skipped:
                io.set_aside(bad, "corrupt")
        where = f"--resume {str(self.run_dir)!r} ({path.name})"
        adopt_recorded_compile(cfg, ck.get("config"))
        self.resume_changes = check_resume_config(ck, cfg, where)
        return path, ck

    def _restore(self, path: Path, ck: dict[str, Any]) -> None:
        _check_checkpoint_parts(path, ck)
        load_algorithm_state(
            self.algo, ck["algo"], f"run {str(self.run_dir)!r}, checkpoint {path.name},"
        )
        self.restored_seed_batch = ck.get("seed_batch")
        self.buffer.load_state_dict(ck["buffer"])
        self.env.set_state(ck["env"])
        self.eval_env.set_state(ck["eval_env"])
        self.obs, self.state = self.env.current()
        rng = ck["rng"]
        torch.set_rng_state(rng["torch"])
        set_numpy_rng_state(rng["numpy"], path)
        random.setstate(rng["python"])
        self.action_gen.set_state(rng["action"])
        self.diag_gen.set_state(rng["diagnostics"])
        self.model_gen.set_state(rng["model"])
        self.ep_step = ck["ep_step"].to(self.ep_step)
        if self.model_buffer is not None:
            if ck.get("model_buffer") is None:
                raise ValueError(
                    f"checkpoint {path.name} holds no model buffer to resume {self.cfg.algo} with"
                )
            self.model_buffer.load_state_dict(ck["model_buffer"])
        # Only the known counters: a checkpoint's data never sets any other attribute.
        for k in CHECKPOINT_COUNTERS:
            setattr(self, k, ck["counters"][k])
        if self.cfg.checkpoint is not None:
            # A checkpoint picked by hand: the newer ones belong to a future this run no
            # longer has. They leave the rotation (kept, renamed), so that the resumed run
            # neither overwrites them nor prunes its own checkpoints in their favour.
            for newer in io.checkpoint_paths(self.run_dir):
                if io.checkpoint_episode(newer) > io.checkpoint_episode(path):
                    io.set_aside(newer, "superseded")
        self.ep_return = ck["ep_return"].to(self.ep_return)
        self.rows, self.episode_log = list(ck["rows"]), list(ck["episode_log"])
        self.ep_team_return = ck["ep_team_return"].to(self.ep_team_return)
        self.team_log = list(ck["team_log"])
        # A PettingZoo env restores by replaying its episodes in progress (read by
        # ``current`` above); what it has to say about that, and whether it had to start
        # new episodes instead.
        note = getattr(self.env, "restore_note", None)
        if note is not None:
            print(f"mira: note: {note}", file=sys.stderr, flush=True)
        fresh = getattr(self.env, "fresh_restart", None)
        if fresh is not None:
            self._drop_episodes_in_progress(fresh)
        summary = self.run_dir / SUMMARY_FILE
        if summary.exists() and self.episodes < self.cfg.schedule.episodes:
            # A finished run that trains on (a larger budget, or an earlier checkpoint): its
            # summary no longer describes it, and until the new one is written the run must
            # not read as finished (sweeps and reports go by summary.json). Kept, renamed.
            io.set_aside(summary, "superseded")
        # Rows a crashed run wrote after this checkpoint are dropped; they will be redone.
        self._write_tables()
        self._reset_interval()
        self._load_interval(ck["interval"])
        print(f"resumed {self.run_dir} from {path.name} at episode {self.episodes}", flush=True)

    def _drop_episodes_in_progress(self, why: str) -> None:
        """The envs restarted fresh on resume (a PettingZoo env that could not replay
        its episodes in progress, ``why``): the episodes in progress at the checkpoint are gone, so their
        partial returns and step counts are dropped, stateful actors start over, and the
        replay's last stored step of each env becomes a truncation (the episode did go
        on, but its next steps are not in the replay), so no window joins it to the next."""
        print(
            f"mira: note: {why}; the envs restart fresh at episode {self.episodes}, and the "
            "episodes in progress there are dropped",
            file=sys.stderr,
            flush=True,
        )
        self.ep_return.zero_()
        self.ep_team_return.zero_()
        self.ep_step.zero_()
        self.algo.reset_episodes(
            torch.ones(self.env.num_envs, dtype=torch.bool, device=self.env.device)
        )
        buf = self.buffer
        if buf.filled:
            last = (buf.ptr - 1) % buf.steps
            open_ = (buf.data["terminated"][last] + buf.data["truncated"][last]) == 0  # [E]
            buf.data["truncated"][last] = torch.where(open_, 1.0, buf.data["truncated"][last])

    def _write_tables(self) -> None:
        io.write_csv(self.run_dir / METRICS_FILE, self.rows, ROW_COLUMNS)
        team_cols = tuple(f"return/{t}" for t in self.team_names)
        rows = []
        for i, (e, s, r) in enumerate(self.episode_log):
            row = {"episode": e, "env_steps": s, "return": r}
            if team_cols:
                row.update(zip(team_cols, self.team_log[i], strict=True))
            rows.append(row)
        io.write_csv(
            self.run_dir / EPISODES_FILE, rows, ("episode", "env_steps", "return", *team_cols)
        )

    # ----------------------------------------------------------------------- loop
    def _collect_step(
        self, actions: torch.Tensor | None = None, extras: dict[str, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """One vector step: act (or take ``actions`` and the act ``extras``, a seed-batched
        run's for this seed), step the envs, store, count episodes. Returns the ``[E]``
        done mask."""
        # Warm-up is random play for the replay buffer; on-policy data must come from the policy.
        if actions is None and self._warming_up():
            actions = random_actions(self.env, self.action_gen)
        elif actions is None:
            actions = act_in(self.algo, self.env, self.obs, self.state)
            extras = self.algo.act_extras()
        if self.model_spec is not None:
            extras = {**(extras or {}), "episode_step": self.ep_step}
        out = self.env.step(actions)
        self.buffer.add_step(self.obs, self.state, actions, out, extras)
        self.ep_return += out.reward.sum(-1)
        if self.team_matrix is not None:
            self.ep_team_return += out.reward.float() @ self.team_matrix  # [E, teams]
        done = out.done
        if self.model_spec is not None:  # only model data reads the step in the episode
            self.ep_step = torch.where(done, 0, self.ep_step + 1)
        self.algo.reset_episodes(done)
        self.env_steps += self.env.num_envs
        if bool(done.any()):
            for r in self.ep_return[done].tolist():
                self.episodes += 1
                self.episode_log.append((self.episodes, self.env_steps, r))
                self.interval_returns.append(r)
            self.ep_return = torch.where(done, torch.zeros_like(self.ep_return), self.ep_return)
            if self.team_matrix is not None:
                self.team_log.extend(tuple(t) for t in self.ep_team_return[done].tolist())
                self.ep_team_return = torch.where(
                    done[:, None], torch.zeros_like(self.ep_team_return), self.ep_team_return
                )
        self.obs, self.state = out.obs, out.state
        return done

    def _warming_up(self) -> bool:
        return not self.on_policy and self.env_steps < self.cfg.schedule.effective_warmup()

    def rollout_due(self) -> bool:
        """On-policy: a rollout of ``rollout_length`` vector steps has just been collected
        (on-policy runs have no warm-up, so vector steps so far = env_steps / num_envs)."""
        return (self.env_steps // self.env.num_envs) % self.algo.rollout_length == 0

    def on_policy_data(self) -> tuple[Batch, list[Batch] | None]:
        """On-policy: the latest rollout ``[T, E]`` and, for algorithms that also learn from
        the replay (COMA's critic), ``replay_batches`` minibatches of ``batch_size`` drawn
        from this run's buffer (None otherwise)."""
        rollout = self.buffer.latest(self.algo.rollout_length)
        k = self.replay_batches
        if not k:
            return rollout, None
        return rollout, self.buffer.sample(k * self.algo.batch_size).chunks(k)

    def diagnose(self) -> None:
        """The diagnostics the algorithm asks for after an update, on replay windows of the
        runner's own diagnostics stream (so that probing never moves training's)."""
        request = self.algo.diagnostics_request()
        if request is not None:
            count, back, length = request
            probe = self.buffer.sample_windows(
                count, length, pad=True, back=back, generator=self.diag_gen
            )
            self._record(self.algo.diagnose(probe), count_update=False)

    def learning_ready(self) -> bool:
        """Off-policy: past the warm-up, with a batch (and a window) in the replay."""
        if self.env_steps < self.cfg.schedule.effective_warmup():
            return False
        if len(self.buffer) < self.algo.batch_size:
            return False
        return not (self.window and self.buffer.filled < self.window)

    def _model_data(self) -> None:
        """Train the world model and roll it out when their vector step comes round."""
        train, rollout = self.model_data_due()
        if train:
            for _ in range(self._model_spec().train_steps):
                metrics = self.algo.model_update(self.model_train_batch())
                self._check_finite(metrics)
                self._record(metrics, count_update=False)
        if rollout:
            made = self.algo.model_transitions(self.model_starts())
            assert not isinstance(made, list)  # one batch: a list is a seed batch's
            self.store_model_rows(made)

    def _model_spec(self) -> ModelDataSpec:
        """``model_spec`` of a run that makes model data (the only runs that ask)."""
        assert self.model_spec is not None, "this run makes no model data"
        return self.model_spec

    def model_data_due(self) -> tuple[bool, bool]:
        """Whether this vector step trains the world model and whether it rolls it out."""
        spec, vstep = self._model_spec(), self.env_steps // self.env.num_envs
        return vstep % spec.train_every == 0, vstep % spec.rollout_every == 0

    def model_train_batch(self) -> Batch:
        """Real transitions for one world-model step, from the model's own stream."""
        return self.buffer.sample(self._model_spec().train_batch, generator=self.model_gen)

    def model_starts(self) -> Batch:
        """The start states of a branched rollout, from the model's own stream: replay
        windows with their past where the algorithm reads windows (MIRA infers z from it)."""
        batch = self._model_spec().rollout_batch
        if self.window:
            return self._update_windows(batch, self.model_gen)
        return self.buffer.sample(batch, generator=self.model_gen)

    def store_model_rows(self, made: Batch | None) -> None:
        """Keep a rollout's transitions (None: the model is not ready) in the model buffer,
        after checking that they are finite."""
        buffer = self.model_buffer
        assert buffer is not None  # a run that makes model data has one
        if made is not None:
            if not bool(torch.isfinite(made.next_state).all() & torch.isfinite(made.reward).all()):
                raise NonFiniteError(
                    f"model transitions hold NaN or inf at env step {self.env_steps} "
                    f"(episode {self.episodes}); the world model diverged"
                )
            buffer.add(made)
        self._record(
            {"charts/model_buffer": torch.tensor(float(len(buffer)), device=self.env.device)},
            count_update=False,
        )

    def _update_windows(self, count: int, generator: torch.Generator | None = None) -> Batch:
        """``count`` padded replay windows as the update reads them: ``back`` steps of
        history, then the transition and the ``window`` steps after it."""
        return self.buffer.sample_windows(
            count, self.back + self.window, pad=True, back=self.back, generator=generator
        )

    def sample_update_batch(self) -> tuple[Batch, Batch | None]:
        """One update's data: the batch, and the padded replay windows around it for
        algorithms that need windows (the transition sits at step ``back``, after its
        history, and those steps are the batch). With model data: ``real_ratio`` of the
        batch from the replay and the rest from the model buffer, once it holds any; the
        real rows come first (``mix_batches``). With windows too, ``windows`` stays a whole
        batch of real windows (for the world model and the encoder) and the batch's real
        rows are its first ones."""
        b = self.algo.batch_size
        spec, model_rows = self.model_spec, self.model_buffer  # both or neither
        n_real = b
        if spec is not None and model_rows is not None and len(model_rows) > 0:
            n_real = min(b, max(0, round(spec.real_ratio * b)))
        windows = None
        if self.window:
            windows = self._update_windows(b)
            real = windows.step(self.back)
            if n_real < b:
                real = real.map(lambda v: v[:n_real])
        else:
            real = self.buffer.sample(n_real)
        if n_real == b:
            return real, windows
        assert model_rows is not None  # n_real < b: mixed
        return mix_batches(real, model_rows.sample(b - n_real)), windows

    def _check_finite(self, metrics: dict[str, torch.Tensor]) -> None:
        """Stop at the first update whose losses or parameters are NaN or inf.

        One fused check per update: every ``losses/*`` metric, and the norm of every
        parameter tensor (a NaN or inf gradient reaches the parameters through the
        optimiser step, so this also catches the gradient)."""
        if not hasattr(self, "_params"):  # the parameter list is fixed: gather it once
            self._params = [p.detach() for p in self.algo.parameters()]
        if all_finite(metrics, self._params, take_marker(metrics)):
            return
        losses = loss_metrics(metrics)
        norms = torch._foreach_norm(self._params) if self._params else []
        bad = next(
            (f"{k} = {v.detach().float().reshape(-1)[0].item()}" for k, v in losses.items()
             if not bool(torch.isfinite(v).all())),
            None,
        )  # fmt: skip
        if bad is None:
            names = [n for n, _ in self.algo.named_parameters()]
            bad = next(
                f"parameter {n}" for n, x in zip(names, norms, strict=True) if not torch.isfinite(x)
            )
        ckpts = io.checkpoint_paths(self.run_dir)
        self._write_tables()
        self.tb.flush()
        raise NonFiniteError(
            f"{self.cfg.algo}: non-finite {bad} at update {self.updates + 1}, episode "
            f"{self.episodes}; the run stopped. Last good checkpoint: "
            + (f"{ckpts[-1]} (resume with --resume {self.run_dir})" if ckpts else "none")
        )

    def _record(
        self, metrics: dict[str, torch.Tensor], count_update: bool = True, check: bool = True
    ) -> None:
        """Add an update's (or, with ``count_update=False``, a diagnostic's) metrics to the
        interval; ``check=False``: the caller has checked them for NaN already."""
        if count_update and check:
            self._check_finite(metrics)
        for k, v in metrics.items():
            self.interval_metrics[k] = self.interval_metrics.get(k, 0.0) + v.detach()
            self.interval_counts[k] = self.interval_counts.get(k, 0) + 1
        if count_update:
            self.updates += 1
            self.interval_updates += 1

    def _log_row(self, eval_returns: torch.Tensor | None) -> dict[str, Any]:
        now, steps0 = time.monotonic(), self.interval_start[1]
        rets = np.asarray(self.interval_returns, dtype=np.float64)
        dt = max(now - self.interval_start[0], 1e-9)
        row: dict[str, Any] = {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_time": round(self.wall_time, 3),
            "env_steps_per_s": (self.env_steps - steps0) / dt,
        }
        # What was not measured this interval is left out (a blank cell in metrics.csv);
        # a NaN that was measured is written as nan.
        if rets.size:
            row["train_return"] = float(rets.mean())
            row["train_return_std"] = float(rets.std())
        if self.team_names and rets.size:
            per_team = np.asarray(self.team_log[len(self.team_log) - rets.size :])  # [n, teams]
            for j, name in enumerate(self.team_names):
                row[f"train_return/{name}"] = float(per_team[:, j].mean())
        if eval_returns is not None:  # [episodes, N]
            total = eval_returns.sum(-1)
            row["eval_return"] = float(total.mean())
            row["eval_return_std"] = float(total.std(unbiased=False))
            if self.team_names:
                for name, ret in team_returns(eval_returns, self.env.learner_teams()).items():
                    row[f"eval_return/{name}"] = float(ret.mean())
        for k, v in self.interval_metrics.items():
            row[k] = float(v) / self.interval_counts[k]
        row["time/collect_s"] = round(self.time_collect, 4)
        row["time/update_s"] = round(self.time_update, 4)
        row.update(self.algo.interval_metrics())
        step = self.env_steps
        scalars = {
            (k if "/" in k else f"charts/{k}"): v
            for k, v in row.items()
            if k not in ("episodes", "env_steps") and isinstance(v, float) and math.isfinite(v)
        }
        self.tb.add_row(scalars, step)  # TensorBoard, and W&B with --logging.wandb
        fresh = len(self.episode_log) - rets.size
        for _ep, s, r in self.episode_log[fresh:] if rets.size else []:
            self.tb.add_scalar("charts/episode_return", r, s)
        if self.team_names and rets.size:
            for (_ep, s, _r), teams in zip(
                self.episode_log[fresh:], self.team_log[fresh:], strict=True
            ):
                for name, value in zip(self.team_names, teams, strict=True):
                    self.tb.add_scalar(f"charts/episode_return/{name}", value, s)
        self.rows.append(row)
        return row

    def run(self) -> dict[str, Any]:
        """Train to the episode budget and write the summary; the run directory's lock is
        released when this returns or raises. SIGINT or SIGTERM stops it after the current
        step with a checkpoint of that step (``RunInterrupted``)."""
        try:
            return self.loop().run()[0]
        finally:
            self.lock.release()

    def loop(self) -> TrainingLoop:
        """This run's training loop (built once): the seed-batched loop's one-seed case,
        so that the run is the one ``--seeds SEED`` gives its seed; with the unstacked
        instance where the settings cannot stack (``config.seed_batch_refusal``) or the
        run was checkpointed by a loop that did not stack, which it continues as begun."""
        if self._loop is None:
            stacks = seed_batch_refusal(self.cfg) is None and (
                not self.resumed or self.restored_seed_batch is not None
            )
            algo = (
                stacked_algorithm(self.cfg, [self], [self.cfg.seed])
                if stacks
                else OneRun(self.algo)
            )
            self._loop = TrainingLoop([self], algo, self.run_dir, batch=False)
        return self._loop

    def _add_time(self, collect: float, update: float, wall: float, company: int = 1) -> None:
        """Count a stretch of training time; ``company``: the runs this process trained in it."""
        self.time_collect += collect
        self.time_update += update
        self.wall_time += wall
        self.process_time += wall / company

    def mean_rate(self) -> float:
        """Env steps per second over the whole run (every session of a resumed one)."""
        return self.env_steps / self.wall_time if self.wall_time > 0 else 0.0

    def interval_rate(self, now: float) -> float:
        """Env steps per second over the logging interval so far."""
        return (self.env_steps - self.interval_start[1]) / max(now - self.interval_start[0], 1e-9)

    def periodic_due(self) -> bool:
        """Whether a logging row (and maybe evaluation and a checkpoint) is due now."""
        return self.episodes >= self.next_log or self.episodes >= self.cfg.schedule.episodes

    def _periodic(self) -> None:
        """The logging row, with an evaluation and a checkpoint when theirs are due."""
        cfg = self.cfg
        eval_returns = None
        if self.episodes >= self.next_eval or self.episodes >= cfg.schedule.episodes:
            eval_returns = self.last_eval = evaluate_agents(
                self.algo, self.eval_env, cfg.logging.eval_episodes
            )  # [episodes, N]
            while self.next_eval <= self.episodes:
                self.next_eval += cfg.logging.eval_every
        row = self._log_row(eval_returns)
        while self.next_log <= self.episodes:
            self.next_log += cfg.logging.log_every
        self._write_tables()
        if self.on_log is not None:
            self.on_log(row)
        self._reset_interval()
        if self.episodes >= self.next_ckpt or self.episodes >= cfg.schedule.episodes:
            while self.next_ckpt <= self.episodes:
                self.next_ckpt += cfg.logging.checkpoint_every
            self._save_checkpoint()

    def _stop_with_checkpoint(self, write: bool = True) -> Path | None:
        """The tables, a checkpoint of the step just finished (unless not ``write``), and
        TensorBoard closed."""
        self._write_tables()
        path = self._save_checkpoint() if write else None
        self.tb.close()
        return path

    def _save_checkpoint(self) -> Path:
        return io.save_checkpoint(
            self.run_dir, self.episodes, self._checkpoint_state(), self.cfg.logging.keep_checkpoints
        )

    def finish(self, last_eval: torch.Tensor | None = None) -> dict[str, Any]:
        """Write summary.json and the learning-curve PNG; print CR and CD."""

        returns = [r for _, _, r in self.episode_log]
        sigma = self.cfg.sigma()
        evals = [r for r in self.rows if math.isfinite(r.get("eval_return", math.nan))]
        summary: dict[str, Any] = {
            "algo": self.cfg.algo,
            "env": self.cfg.env,
            "seed": self.cfg.seed,
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_time_s": round(self.wall_time, 2),
            # The run's cost: its share of its processes' time (``process_time``).
            "process_time_s": round(self.process_time, 2),
            "convergence_reward": convergence_reward(returns),
            "convergence_duration": convergence_duration(returns, sigma=sigma),
            "smoothing_sigma": sigma,
            "final_eval_return": evals[-1]["eval_return"] if evals else math.nan,
            "final_eval_return_std": evals[-1]["eval_return_std"] if evals else math.nan,
            # Below MIN_TRAINED_UPDATES the policy is (nearly) the untrained one: CR and eval
            # say so little that the summary flags it, and so does the last line.
            "trained": self.updates >= MIN_TRAINED_UPDATES,
            "provenance": provenance(),
        }
        if self.team_names:
            # Competitive runs: "return" sums both sides, which means little; each team's CR and CD.
            per_team = np.asarray(self.team_log, dtype=np.float64).reshape(-1, len(self.team_names))
            summary["teams"] = {
                name: {
                    "algo": self.cfg.team_algos().get(name, self.cfg.algo),
                    "convergence_reward": convergence_reward(per_team[:, j].tolist()),
                    "convergence_duration": convergence_duration(
                        per_team[:, j].tolist(), sigma=sigma
                    ),
                    "final_eval_return": evals[-1].get(f"eval_return/{name}", math.nan)
                    if evals
                    else math.nan,
                }
                for j, name in enumerate(self.team_names)
            }
        # Information in MIRA's z over the second half of training (mean of the probes
        # there, with a 95% t-interval), per run.
        for key in ("z/probe_gain", "z/probe_capacity", "z/critic_sensitivity"):
            late = late_metric_summary(self.rows, key)
            if late is not None:
                summary[key.replace("/", "_")] = late
        # Per probe target (e.g. prey_type on a mixture prey), with the probe's capacity effect.
        logged = {k for row in self.rows for k in row}
        for kind in ("gain", "capacity"):
            prefix = f"z/probe_{kind}/"
            per_target = {
                k.removeprefix(prefix): late_metric_summary(self.rows, k)
                for k in sorted(logged)
                if k.startswith(prefix)
            }
            per_target = {k: v for k, v in per_target.items() if v is not None}
            if per_target:
                summary[f"z_probe_{kind}_targets"] = per_target
        io.write_json(self.run_dir / SUMMARY_FILE, summary)
        plot_learning_curve(
            self.run_dir,
            returns,
            sigma,
            title=f"{self.cfg.algo} on {self.cfg.env} (seed {self.cfg.seed})",
        )
        print(
            f"done: {self.episodes} episodes, {self.env_steps} env steps in {summary['wall_time_s']:.0f}s | "
            f"CR {summary['convergence_reward']:.2f}  CD {summary['convergence_duration']} episodes | "
            + "".join(
                f"{name} CR {t['convergence_reward']:.2f} | "
                for name, t in summary.get("teams", {}).items()
            )
            + f"eval {summary['final_eval_return']:.2f} +- {summary['final_eval_return_std']:.2f} | {self.run_dir}"
            + (
                ""
                if summary["trained"]
                else f"\nNOT TRAINED: only {self.updates} gradient updates (fewer than "
                f"{MIN_TRAINED_UPDATES}); CR and eval describe a nearly untrained policy. "
                "Raise schedule.episodes (or lower schedule.warmup_steps)."
            ),
            flush=True,
        )
        return summary


def train(
    cfg: TrainConfig, *, resume: bool = False, env_fn: Callable[..., Any] | None = None
) -> dict[str, Any]:
    """Run (or resume) one training run; returns its summary, with its ``run_dir``.

    ``env_fn``: a PettingZoo ParallelEnv factory to train on instead of ``cfg.env``
    (called with ``cfg.env_option`` as keyword arguments). The run records it by
    reference, as the ``MODULE:FACTORY`` that imports it (``envs.factory_name``), so that
    ``mira eval`` and ``--resume`` can rebuild the env; a lambda or a local function is
    refused in one line."""
    if env_fn is not None:
        cfg.env = factory_name(env_fn)
    runner = Runner(cfg, resume=resume)
    return {**runner.run(), "run_dir": str(runner.run_dir)}
