"""Typed experiment configuration, config files and validation.

``TrainConfig`` holds the runner's settings and one field per algorithm config group
(the command line shows each as its own group, e.g. ``--masac.lr-actor``), which each
algorithm's module declares with the algorithm (``mira_marl.algos.registry``); every
check of an algorithm's name, groups or capabilities reads that registry. A JSON or
TOML file with the same nesting can be loaded and then overridden by flags.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import json
import math
import os
import shutil
import types
import typing
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import tyro

from mira_marl.algos.registry import ALGORITHMS, GROUPS, AlgoEntry, config_groups
from mira_marl.core.config_options import parse_options, parse_value
from mira_marl.core.defaults import MAX_EPISODES, check_int_range, paper_sigma
from mira_marl.core.errors import UserError
from mira_marl.core.extras import wandb_module
from mira_marl.core.validation import check_ints
from mira_marl.envs import env_factory, is_factory_name, scenario_class, scenario_options

if TYPE_CHECKING:
    from mira_marl.algos.base import Algorithm


@dataclass
class ScheduleConfig:
    """How long to train and how collection and updates interleave."""

    episodes: int = 5000
    """Training budget in episodes, summed over the parallel envs."""
    num_envs: int = 8
    """Parallel training envs (episodes run in lockstep batches of this size)."""
    max_cycles: int = 25
    """Episode length in steps."""
    warmup_steps: int | None = None
    """Env steps (summed over envs) of uniformly random actions before learning starts;
    None: 5,000, but at most a fifth of the run's env steps, so that a short run still
    trains (the run's config.json records the number used)."""
    updates_per_step: float = 2.0
    """Gradient updates per vector env step (fractions spread updates over steps); the
    default, with 8 envs, is one update per 4 transitions."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (Table 1), capped at what the run can fill."""

    #: The warm-up when ``warmup_steps`` is None, and its cap as a share of the budget.
    DEFAULT_WARMUP_STEPS: typing.ClassVar[int] = 5000
    DEFAULT_WARMUP_SHARE: typing.ClassVar[float] = 0.2

    def rounded_episodes(self) -> int:
        """The episodes the run trains: ``episodes`` rounded up to a multiple of
        ``num_envs``, as the envs finish their episodes together."""
        return -(-self.episodes // self.num_envs) * self.num_envs

    def effective_warmup(self) -> int:
        """``warmup_steps``, or the default capped at a fifth of the budget's env steps."""
        if self.warmup_steps is not None:
            return self.warmup_steps
        budget = self.rounded_episodes() * self.max_cycles
        return min(self.DEFAULT_WARMUP_STEPS, int(self.DEFAULT_WARMUP_SHARE * budget))

    def gradient_updates(self) -> int:
        """About how many gradient updates the run makes: ``updates_per_step`` per vector
        step of ``num_envs`` envs once the warm-up is over."""
        learning_steps = max(0, self.rounded_episodes() * self.max_cycles - self.effective_warmup())
        return int(learning_steps / self.num_envs * self.updates_per_step)

    def validate(self) -> None:
        check_ints(
            self,
            "schedule.",
            {"episodes": 1, "num_envs": 1, "max_cycles": 1, "buffer_size": 1},
        )
        # No machine trains past this budget (10^12 episodes once started with an ETA of
        # 16 million hours); the memory check sizes the rest before the run starts.
        check_int_range("schedule.episodes", self.episodes, 1, MAX_EPISODES)
        if self.warmup_steps is not None:
            check_ints(self, "schedule.", {"warmup_steps": 0})
        if not (self.updates_per_step > 0 and math.isfinite(self.updates_per_step)):
            raise UserError(
                f"schedule.updates_per_step must be a positive number, got {self.updates_per_step!r}"
            )


@dataclass
class LoggingConfig:
    """Evaluation, metrics, checkpoints and progress."""

    eval_every: int = 500
    """Evaluate every this many training episodes (0: only at the end)."""
    eval_episodes: int = 32
    """Episodes per evaluation, run as one batch with deterministic actions."""
    log_every: int = 50
    """Write a metrics row every this many training episodes."""
    checkpoint_every: int = 500
    """Checkpoint every this many training episodes (and always at the end)."""
    keep_checkpoints: int = 2
    """Newest checkpoints to keep."""
    smoothing_sigma: float = 0.0
    """Gaussian sigma (episodes) for the curve and CD; 0 picks the paper's (35 predator_prey, 15 otherwise)."""
    progress: Literal["auto", "bar", "lines", "off"] = "auto"
    """Progress display: a live line on a terminal, periodic lines otherwise."""
    wandb: bool = False
    """Also send each metrics row to Weights & Biases (one W&B run per run directory,
    continued on --resume); needs the wandb extra: pip install 'mira-marl[wandb]'.
    TensorBoard is written either way."""
    wandb_project: str = "mira-marl"
    """The W&B project of --logging.wandb."""
    wandb_entity: str | None = None
    """The W&B entity (user or team) of --logging.wandb (default: wandb's own default)."""

    def validate(self) -> None:
        check_ints(
            self,
            "logging.",
            {
                "eval_every": 0,
                "eval_episodes": 1,
                "log_every": 1,
                "checkpoint_every": 1,
                "keep_checkpoints": 1,
            },
        )
        if self.smoothing_sigma < 0:
            raise UserError(f"logging.smoothing_sigma must be >= 0, got {self.smoothing_sigma}")
        if self.progress not in ("auto", "bar", "lines", "off"):
            raise UserError(
                f"logging.progress must be auto, bar, lines or off, got {self.progress!r}"
            )
        if not isinstance(self.wandb_project, str) or not self.wandb_project.strip():
            raise UserError(
                f"logging.wandb_project must be a non-empty name, got {self.wandb_project!r}"
            )
        if self.wandb:
            wandb_module()  # the one-line message where the package is missing, before any work


@dataclass
class SystemConfig:
    """Where and how fast."""

    threads: int = 1
    """torch intra-op threads of the process (docs/training.md measures 1 against more)."""
    device: str = "cpu"
    """Torch device for envs and networks."""
    compile: bool | Literal["auto"] = "auto"
    """torch.compile the training update: for MASAC, MADDPG and masac-noise the whole
    update (losses, gradients, clipping, Adam, soft target update) as one graph; for
    MIRA's encoder readings the posterior, critic and encoder losses plus the actor step;
    for the other algorithms the loss functions (fullgraph); and MIRA's act-path latent.
    True (``--system.compile``) or False (``--system.no_compile``) forces it; auto
    compiles on CPU where TorchInductor can build (a C++ compiler on PATH, and a tiny
    kernel compiled once as a probe), every algorithm the run trains has a
    compiled path checked against eager (masac, mira-w, masac-noise, mira, maddpg), and
    the run makes at least 20,000 gradient updates, enough to repay the 20-70 s compile.
    config.json records the choice (docs/training.md, "Compiled updates")."""
    compile_env: bool = False
    """Compile the MPE env's step into one TorchInductor graph (action checks, physics,
    rewards, observations; it matches eager to float rounding; speed and compile time:
    docs/environments.md, "The compiled step"); eager is the default."""
    flush_denormal: bool = True
    """Flush denormal floats (below about 1e-38) to zero on CPU, where arithmetic on them
    is slow (docs/training.md, "Denormal floats")."""
    pickle_env_state: bool = False
    """PettingZoo MODULE:FACTORY envs only, for an env whose episode its reset seed and the
    actions do not determine: checkpoints also hold the envs pickled, and --resume
    unpickles them. Unpickling runs whatever code the checkpoint names, so on --resume the
    run's recorded value is not used: give the flag again, and only for a run you trust.
    Off (and for envs that pickle only their arguments, as mpe2's): a resume replays each
    env's episode in progress from its seed and the saved actions, which is exact for a
    deterministic env (and says so where the replay differs)."""

    def validate(self) -> None:
        check_ints(self, "system.", {"threads": 1})
        if not (isinstance(self.compile, bool) or self.compile == "auto"):
            raise UserError(f"system.compile must be true, false or auto, got {self.compile!r}")
        if not (self.device == "cpu" or self.device.startswith(("cuda", "mps"))):
            raise UserError(f"system.device must be cpu, cuda[:i] or mps, got {self.device!r}")
        if self.device != "cpu":
            available = device_available(self.device)
            if available is not True:
                raise UserError(
                    f"system.device={self.device!r} is not available: {available}; "
                    "allowed on this machine: cpu"
                )


#: ``system.compile="auto"`` compiles only a run of at least this many gradient updates.
#: The whole compiled MASAC update saves about 6 ms of eager's 15.6 ms (docs/training.md,
#: "Compiled updates"), so 20,000 updates save about 2 minutes, more than a cold compile
#: (20-70 s); the default 5,000-episode schedule makes 30,000. Shorter runs (tests, smoke
#: runs, screens of a few hundred episodes) stay eager, where the compile would not pay.
AUTO_COMPILE_MIN_UPDATES = 20_000

#: How ``compile_choice`` begins its reason where auto trains eager for want of a working
#: toolchain (no compiler, or the probe failed): the runner says so on stderr.
TOOLCHAIN_EAGER = "auto: eager, as "


def cxx_compiler() -> str | None:
    """The C++ compiler TorchInductor would build CPU kernels with (``$CXX``, else the
    usual names on PATH), or None: without one a compiled CPU update cannot run."""
    names = [os.environ["CXX"]] if os.environ.get("CXX") else []
    for name in (*names, "g++", "c++", "clang++"):
        found = shutil.which(name)
        if found:
            return found
    return None


@functools.cache
def inductor_cpu_problem() -> str | None:
    """Why TorchInductor cannot build a CPU kernel here (its error's first line), or None
    where it can: a tiny function compiled and run once per process, as a compiler on
    PATH may still lack what the build needs (headers, OpenMP, a writable cache). Costs a
    few seconds (about 20 cold), paid only by a run that ``auto`` would compile."""
    import torch

    def probe(x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x * 2.0 + 1.0).sum()

    try:
        out = torch.compile(probe, fullgraph=True, dynamic=False)(torch.arange(4.0))
    except Exception as exc:  # any failure means: train eager
        lines = str(exc).strip().splitlines()
        return f"{type(exc).__name__}: {lines[0] if lines else ''}"[:200]
    return None if float(out) == 16.0 else f"the probe computed {float(out)}, not 16.0"


def device_available(device: str) -> bool | str:
    """True, or why this torch cannot use ``device`` (checked before any work starts)."""
    import torch

    if device.startswith("mps"):
        mps = getattr(torch.backends, "mps", None)
        return True if mps is not None and mps.is_available() else "torch sees no MPS device"
    if torch.version.cuda is None:
        return f"torch {torch.__version__} is a CPU-only build"
    if not torch.cuda.is_available():
        return f"torch {torch.__version__} sees no CUDA device"
    _, _, index = device.partition(":")
    if index and (not index.isdigit() or int(index) >= torch.cuda.device_count()):
        return f"this machine has {torch.cuda.device_count()} CUDA device(s)"
    return True


_C = typing.TypeVar("_C", bound=type)


def _with_config_groups(cls: _C) -> _C:
    """``cls`` with one field per registered config group after its own, for
    ``@dataclass`` to make fields of: each algorithm's module declares its group
    (``registry.config_group``), and importing the registry (above) imported every
    built-in algorithm's module."""
    for group in config_groups():
        if group.name in cls.__annotations__:
            raise TypeError(f"config group {group.name!r} would hide the setting of that name")
        cls.__annotations__[group.name] = group.config_cls
        setattr(cls, group.name, field(default_factory=group.config_cls))
    return cls


@dataclass
@_with_config_groups
class TrainConfig:
    """Train one algorithm on one scenario."""

    algo: str = "masac"
    """Algorithm to train (masac and mira-w are the same: MIRA without world model or z)."""
    env: str = "predator_prey"
    """Scenario: predator_prey or cooperative_navigation (see mira envs), or any PettingZoo
    ParallelEnv factory as MODULE:FACTORY (e.g. mpe2.simple_spread_v3:parallel_env),
    called with env_option as keyword arguments. A factory imports and runs that module's
    code: given here or in a --config file it is your own choice; read back from a saved
    run (--resume, mira eval) it needs --trust-env MODULE:FACTORY."""
    env_option: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """Scenario option as key=value, e.g. num_predators=4 or prey_policy=flee (repeatable)."""
    team_algo: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """A team that learns with its own algorithm, as TEAM=ALGO, e.g. prey=masac with
    prey_policy=None (repeatable); the other learners use --algo. Off-policy algorithms only."""
    team_set: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """A setting for one team's own algorithm, as TEAM:group.field=value, e.g.
    prey:masac.lr_actor=0.001 (repeatable); the team starts from this run's settings."""
    env_team: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """A PettingZoo factory env's learning agent and its team, as AGENT=TEAM, e.g.
    speaker_0=speaker (repeatable): for agents whose name does not tell their team.
    Otherwise an agent's team is its name without a trailing _<number> (adversary_0 is on
    team adversary); learners on two or more teams make a competitive run, reported per
    team."""
    seed: int = 0
    """Seeds the networks, the envs and the replay sampling."""
    seeds: list[int] = field(default_factory=list)
    """Seed-batched training: train these seeds in one process, stacked in every network,
    optimiser and env batch (replaces --seed); each writes the ordinary run directory
    RUN_DIR/s<seed>. For the algorithms with the seed_batch capability."""
    actions: Literal["auto", "continuous", "discrete"] = "auto"
    """Action space: auto takes continuous (Box) when the algorithm supports it, else discrete."""
    run_dir: Path | None = None
    """Run directory (default: runs/<env>-<algo>-s<seed>-<time>)."""
    config: Path | None = None
    """Load settings from this JSON or TOML file first; flags given as well override it.
    The file is your own choice, so a MODULE:FACTORY env in it is built without
    --trust-env (pass only files you trust)."""
    resume: Path | None = None
    """Continue the interrupted run in this directory (its saved config is used), from its
    newest intact checkpoint."""
    checkpoint: str | None = None
    """With --resume: continue from this checkpoint instead (a file name in
    RUN/checkpoints, or a path); the newer ones are set aside as ``*.superseded``."""
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    """Budget and schedule."""
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    """Evaluation, metrics, checkpoints, progress."""
    system: SystemConfig = field(default_factory=SystemConfig)
    """Device and speed."""
    # One field per algorithm config group follows (``masac``, ``mira``, ...), added from
    # the registry by ``_with_config_groups``.

    @classmethod
    def from_settings(cls, settings: dict[str, Any]) -> TrainConfig:
        """A config from settings by their dotted names, as the CLI, config files and
        sweeps name them: ``TrainConfig.from_settings({"env": "cooperative_navigation",
        "schedule.episodes": 2000, "mira.rollout_horizon": 3})``. Unknown names and
        ill-typed values are all reported at once."""
        nested: dict[str, Any] = {}
        errors = []
        for key, value in settings.items():
            try:
                name = resolve_setting(key)
            except ValueError as exc:
                errors.append(str(exc))
                continue
            *groups, leaf = name.split(".")
            node = nested
            for g in groups:
                node = node.setdefault(g, {})
            node[leaf] = value
        try:
            cfg = from_dict(cls, nested)
        except ValueError as exc:
            errors.append(str(exc))
        if errors:
            raise UserError("; ".join(errors))
        return cfg

    def algo_config(self) -> Any:
        """The algorithm's own config with its preset applied."""
        entry = ALGORITHMS[self.algo]
        return dataclasses.replace(getattr(self, entry.config_field), **dict(entry.preset))

    def compile_choice(self) -> tuple[bool, str]:
        """Whether the run compiles its update, and why: ``system.compile`` as given, or
        for ``auto`` the rule its docstring states (each condition named where it fails)."""
        value = self.system.compile
        if value != "auto":
            return bool(value), f"system.compile={value}"
        algos = [self.algo, *self.team_algos().values()]
        unchecked = [a for a in algos if not ALGORITHMS[a].compile_checked]
        checked = sorted(a for a, e in ALGORITHMS.items() if e.compile_checked)
        updates = self.schedule.gradient_updates()
        if self.system.device != "cpu":
            return (
                False,
                f"auto: eager on {self.system.device} (compiled runs are measured on CPU only)",
            )
        if unchecked:
            return (
                False,
                f"auto: eager for {', '.join(unchecked)} (compiled by default: {', '.join(checked)})",
            )
        if updates < AUTO_COMPILE_MIN_UPDATES:
            return False, (
                f"auto: eager for a run of about {updates:,} gradient updates (compiled from "
                f"{AUTO_COMPILE_MIN_UPDATES:,}, where the compile time pays)"
            )
        if cxx_compiler() is None:
            return False, TOOLCHAIN_EAGER + "no C++ compiler (g++, c++, clang++ or $CXX) is on PATH"
        problem = inductor_cpu_problem()
        if problem is not None:
            return False, f"{TOOLCHAIN_EAGER}TorchInductor cannot build here ({problem})"
        return True, f"auto: compiled ({', '.join(algos)}, about {updates:,} gradient updates)"

    def team_algos(self) -> dict[str, str]:
        """``team_algo`` as {team: algorithm}; ValueError naming a malformed entry."""
        out: dict[str, str] = {}
        for item in self.team_algo:
            team, sep, algo = item.partition("=")
            if not sep or not team or algo not in ALGORITHMS:
                raise UserError(
                    f"team_algo {item!r} must be TEAM=ALGO with ALGO one of {sorted(ALGORITHMS)}"
                )
            out[team] = algo
        return out

    def team_config(self, team: str) -> TrainConfig:
        """This run's config as ``team`` learns with it: its own algorithm (``team_algo``)
        and settings (``team_set``) on top of everything else."""
        cfg = copy.deepcopy(self)
        cfg.algo = self.team_algos().get(team, self.algo)
        cfg.team_algo, cfg.team_set = [], []
        for item in self.team_set:
            who, key, raw = _team_setting(item)
            if who != team:
                continue
            group_name, _, name = key.replace("-", "_").partition(".")
            group = getattr(cfg, group_name, None)
            if not dataclasses.is_dataclass(group) or not hasattr(group, name):
                raise UserError(
                    f"team_set {item!r}: no setting {key!r}; groups: "
                    f"{sorted(f.name for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(getattr(cfg, f.name)))}"
                )
            default = getattr(group, name)
            value = parse_value(raw)  # the one value syntax of every entry point
            if isinstance(default, tuple) and isinstance(value, list | int):
                value = tuple(value) if isinstance(value, list) else (value,)
            elif (
                isinstance(default, float)
                and isinstance(value, int)
                and not isinstance(value, bool)
            ):
                value = float(value)
            hint = setting_types()[f"{group_name}.{name}"]
            if typing.get_origin(hint) in (typing.Union, types.UnionType):
                # Each arm in turn (system.compile: true, false or auto), as config files are read.
                value = _coerce(value, hint, f"team_set {item!r}: {key}")
            elif type(value) is not type(default) and default is not None:
                raise UserError(
                    f"team_set {item!r}: {key} must be {type(default).__name__} like "
                    f"{default!r}, got {value!r}"
                )
            setattr(group, name, value)
        if cfg.system.compile == "auto":  # a team's own auto: decided for its algorithm
            cfg.system.compile = cfg.compile_choice()[0]
        return cfg

    def sigma(self) -> float:
        if self.logging.smoothing_sigma > 0:
            return self.logging.smoothing_sigma
        return paper_sigma(self.env)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field, its value and what is allowed."""
        if self.algo not in ALGORITHMS:
            raise UserError(f"algo must be one of {sorted(ALGORITHMS)}, got {self.algo!r}")
        if self.checkpoint is not None and self.resume is None:
            raise UserError(
                f"checkpoint={self.checkpoint!r} needs --resume RUN (it picks the checkpoint "
                "a resumed run continues from)"
            )
        self._validate_env()
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise UserError(f"seed must be an integer, got {self.seed!r}")
        if self.system.compile_env and is_factory_name(self.env):
            raise UserError(
                f"system.compile_env compiles mira-marl's own MPE step; env {self.env!r} is a "
                "PettingZoo factory (drop --system.compile_env)"
            )
        if self.seeds:
            self._validate_seeds()
        self._validate_actions()
        entry = ALGORITHMS[self.algo]
        self._validate_preset()
        self.schedule.validate()
        self._validate_teams()
        self.logging.validate()
        self.system.validate()
        # Groups other algorithms build from (MIRA's variants train with masac's too) are
        # checked on every run; each config knows its flag prefix.
        for group in GROUPS.values():
            if group.shared:
                getattr(self, group.name).validate()
        self.algo_config().validate()
        # What the algorithm needs of the env (masac-oracle: a hidden prey type), now.
        refusal = _algo_class(entry).env_refusal(self)
        if refusal is not None:
            raise UserError(refusal)

    def env_teams(self) -> dict[str, str]:
        """``env_team`` as agent -> team (checked by ``validate``)."""
        return dict(item.split("=", 1) for item in self.env_team)

    def _validate_env(self) -> None:
        opts = parse_options(self.env_option)
        seen: set[str] = set()
        for item in self.env_team:
            agent, sep, team = str(item).partition("=")
            if not (sep and agent.strip() and team.strip()) or agent != agent.strip():
                raise UserError(f"env_team {item!r} must be AGENT=TEAM, e.g. speaker_0=speaker")
            if agent in seen:
                raise UserError(f"env_team names agent {agent!r} twice; give each agent once")
            seen.add(agent)
        if is_factory_name(self.env):  # a PettingZoo factory takes env_option as kwargs
            env_factory(self.env)
        else:
            if self.env_team:
                raise UserError(
                    f"env_team {self.env_team} applies to PettingZoo MODULE:FACTORY envs; "
                    f"{self.env!r} is a built-in scenario, whose teams are fixed"
                )
            scenario_class(self.env)
            allowed = set(scenario_options(self.env)) - {"continuous_actions", "max_cycles"}
            unknown = sorted(set(opts) - allowed)
            if unknown:
                raise UserError(
                    f"env_option {unknown} unknown for {self.env!r}; allowed: {sorted(allowed)}"
                )

    def _validate_seeds(self) -> None:
        bad = [s for s in self.seeds if isinstance(s, bool) or not isinstance(s, int)]
        if bad:
            raise UserError(f"seeds must be integers, got {bad[0]!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise UserError(f"seeds must differ from one another, got {self.seeds}")
        if not _algo_class(ALGORITHMS[self.algo]).capabilities.seed_batch:
            able = sorted(
                n for n, e in ALGORITHMS.items() if _algo_class(e).capabilities.seed_batch
            )
            raise UserError(
                f"seeds: seed-batched training is built for {', '.join(able)}; got "
                f"algo={self.algo!r} (train its seeds as separate runs, e.g. mira sweep)"
            )
        reason = seed_batch_refusal(self)
        if reason is not None:
            raise UserError(
                f"seeds: {reason} (algo {self.algo!r}; train its seeds as separate runs)"
            )

    def _validate_actions(self) -> None:
        if self.actions not in ("auto", "continuous", "discrete"):
            raise UserError(f"actions must be auto, continuous or discrete, got {self.actions!r}")
        caps = _algo_class(ALGORITHMS[self.algo]).capabilities
        supported = [
            k
            for k, ok in (
                ("continuous", caps.continuous_actions),
                ("discrete", caps.discrete_actions),
            )
            if ok
        ]
        if self.actions != "auto" and self.actions not in supported:
            raise UserError(
                f"actions={self.actions!r} is not supported by {self.algo}; allowed: {supported}"
            )

    def _validate_preset(self) -> None:
        # A preset fixes some fields; a flag asking for another value is a contradiction.
        entry = ALGORITHMS[self.algo]
        own = getattr(self, entry.config_field)
        defaults = type(own)()
        for key, value in entry.preset:
            given = getattr(own, key)
            if given != getattr(defaults, key) and given != value:
                raise UserError(
                    f"--algo {self.algo} fixes {key}={value!r}, but {key}={given!r} was asked for; "
                    f"drop that setting or pick another --algo (e.g. mira)"
                )

    def _validate_teams(self) -> None:
        teams = self.team_algos()
        set_teams = {_team_setting(item)[0] for item in self.team_set}  # the form first
        for team in sorted(set_teams - set(teams)):
            raise UserError(
                f"team_set names team {team!r}, which has no team_algo; give --team-algo "
                f"{team}=ALGO (teams without one share --algo with the other learners)"
            )
        for team, algo in teams.items():
            for name in (algo, self.algo):
                if not _off_policy(ALGORITHMS[name]):
                    off_policy = sorted(a for a, e in ALGORITHMS.items() if _off_policy(e))
                    raise UserError(
                        f"team_algo {team}={algo} with --algo {self.algo}: teams with their own "
                        f"algorithm must all learn off-policy; {name} does not (allowed: {off_policy})"
                    )
            self.team_config(team).validate()

    def to_dict(self) -> dict[str, Any]:
        return _asdict(self)


def _asdict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _asdict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (list, tuple)):
        return [_asdict(v) for v in obj]
    return obj


# --------------------------------------------------------------- the settings tree
#
# Every setting has one dotted name: its path in ``TrainConfig`` (``seed``,
# ``schedule.episodes``, ``masac.lr_actor``, ``mira.rollout_horizon``). The same name is
# the command-line flag (``--schedule.episodes``; hyphens are accepted for underscores),
# the config file's key (``[schedule] episodes = ...``) and a sweep override key
# (``schedule.episodes = 2000``).


def _walk(cls: type, prefix: str = "") -> dict[str, Any]:
    hints = typing.get_type_hints(cls, include_extras=True)
    out: dict[str, Any] = {}
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_walk(type(value), f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = hints[f.name]
    return out


@functools.cache
def setting_types() -> dict[str, Any]:
    """Every setting's dotted name -> its type annotation."""
    return _walk(TrainConfig)


def setting_group(name: str) -> str:
    """The group a dotted name belongs to ("" for a top-level setting)."""
    return name.split(".", 1)[0] if "." in name else ""


def resolve_setting(key: str, where: str = "setting") -> str:
    """``key`` (dotted, hyphens or underscores) -> its dotted name; ``ValueError`` naming
    the key with the closest names for an unknown one."""
    name = key.replace("-", "_")
    if name in setting_types():
        return name
    raise UserError(f"unknown {where} {key!r}{did_you_mean(name)}")


def did_you_mean(name: str) -> str:
    """``"; did you mean 'schedule.episodes'?"`` for the closest setting names, or ""."""
    names = setting_types()
    close = difflib.get_close_matches(name, list(names), n=3, cutoff=0.6)
    # The leaf alone too: "episods" is close to "schedule.episodes" by its last part.
    leaves: dict[str, list[str]] = {}
    for n in names:
        leaves.setdefault(n.rsplit(".", 1)[-1], []).append(n)
    for leaf in difflib.get_close_matches(name.rsplit(".", 1)[-1], list(leaves), n=3, cutoff=0.75):
        close += leaves[leaf]
    # Never the name itself: a name that exists but was given in the wrong place (a
    # dotted key nested under its own group) would otherwise be suggested back to itself.
    close = [c for c in dict.fromkeys(close) if c != name][:3]
    return f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


def algo_groups(algo: str) -> set[str]:
    """The algorithm-specific setting groups ``algo`` reads (MIRA's variants read masac's
    soft actor-critic settings besides their own: ``AlgoEntry.reads``)."""
    return set(ALGORITHMS[algo].groups)


def group_readers(group: str) -> list[str]:
    """The algorithms that read the algorithm-specific setting group ``group``."""
    return [a for a in ALGORITHMS if group in algo_groups(a)]


def unread_settings(names: Iterable[str], algos: Iterable[str]) -> list[str]:
    """The dotted settings among ``names`` that none of ``algos`` reads: an algorithm
    group (``mira.*``, ``maddpg.*``, ...) that no algorithm of the run has. A preset's
    fixed fields are not counted here (``TrainConfig.validate`` names a contradiction)."""
    algos = [a for a in algos if a in ALGORITHMS]
    read = set().union(*(algo_groups(a) for a in algos)) if algos else set()
    out = []
    for name in names:
        group = setting_group(name)
        if group not in ("", "schedule", "logging", "system") and group not in read:
            out.append(name)
    return list(dict.fromkeys(out))


def unread_message(names: Sequence[str], who: str, how: str, flags: bool = False) -> str:
    """One line: the settings ``names`` (``unread_settings``), given ``how`` (``"config
    file 'x.toml' sets"``), change nothing in a run of ``who`` (``"--algo masac"``); with
    the algorithms that do read each group. ``flags``: name them as flags (``--mira.x``)."""
    groups = list(dict.fromkeys(setting_group(n) for n in names))
    readers = "; ".join(f"{g}.* is read by {', '.join(group_readers(g))}" for g in groups)
    it = "it" if len(names) == 1 else "them"
    shown = ", ".join(f"--{n}" if flags else n for n in names)
    return (
        f"{how} {shown}, but {who} does not read {it} ({readers}); drop {it} or pick one "
        "of those algorithms"
    )


def changed_settings(cfg: TrainConfig) -> list[str]:
    """The dotted settings in which ``cfg`` differs from the defaults."""
    default = _flat(TrainConfig().to_dict())
    return [k for k, v in _flat(cfg.to_dict()).items() if default.get(k) != v]


def _flat(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def setting_applies(name: str, algo: str) -> bool:
    """Whether the dotted setting ``name`` can change a run of ``algo``: the run's own
    settings (top level, schedule, logging, system) always; an algorithm group only for
    the algorithms that read it, and not where ``algo``'s preset fixes the field."""
    group = setting_group(name)
    if group in ("", "schedule", "logging", "system"):
        return True
    if group not in algo_groups(algo):
        return False
    entry = ALGORITHMS[algo]
    return not (group == entry.config_field and name.split(".", 1)[1] in dict(entry.preset))


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """``value`` as the type ``hint`` describes, or ValueError naming the setting."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _coerce(value, args[0], name)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arm, name)
            except ValueError as exc:
                errors.append(str(exc))
        arms = [a for a in args if a is not type(None)]
        if all(a is bool or typing.get_origin(a) is Literal for a in arms):  # bool | "auto"
            allowed = [
                w for a in arms for w in (("true", "false") if a is bool else typing.get_args(a))
            ]
            raise UserError(
                f"{name} must be {', '.join(allowed[:-1])} or {allowed[-1]}, got {value!r}"
            )
        raise UserError(errors[0])
    if origin is Literal:
        if value not in args:
            raise UserError(f"{name} must be one of {list(args)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise UserError(f"{name} must be a list, got {value!r}")
        item = args[0] if args else Any
        items = [_coerce(v, item, f"{name}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise UserError(f"{name} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{name} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise UserError(f"{name} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise UserError(f"{name} must be a string, got {value!r}")
        return value
    if hint is Path:
        if not isinstance(value, str | Path):
            raise UserError(f"{name} must be a path (a string), got {value!r}")
        return Path(value)
    return value


def from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Build dataclass ``cls`` from nested ``data`` (a config file, a saved config.json).

    Keys may use hyphens for underscores. Every unknown key and every ill-typed value is
    reported at once, in one ``ValueError`` line, unknown keys with the closest names."""
    errors: list[str] = []
    obj = _from_dict(cls, data, where, errors)
    if errors:
        raise UserError("; ".join(errors))
    return obj


def _nest_dotted(cls: type, data: dict[str, Any], where: str, errors: list[str]) -> dict[str, Any]:
    """``data`` with its dotted keys nested under their group: ``{"schedule.episodes": 16}``
    -> ``{"schedule": {"episodes": 16}}``, so that a file may name a setting by its dotted
    name (as the command line and sweeps do) as well as by its table. A key whose first
    part is no group of ``cls`` is kept as it is (and reported as unknown); one setting
    given both ways is an error."""
    defaults = cls()
    groups = {
        f.name
        for f in dataclasses.fields(cls)
        if dataclasses.is_dataclass(getattr(defaults, f.name))
    }
    out: dict[str, Any] = {}
    for raw_key, value in data.items():
        head, dot, rest = str(raw_key).partition(".")
        group = head.replace("-", "_")
        if group in groups and (dot or isinstance(value, dict)):
            table = out.setdefault(group, {})
            if not isinstance(table, dict):
                errors.append(
                    f"config key {where + group!r} must be a table of settings, got {table!r}"
                )
                continue
            items = [(rest, value)] if dot else list(value.items())
            for key, item in items:
                _merge_setting(table, str(key), item, where + group, errors)
        else:
            out[str(raw_key)] = value  # a setting, or a key reported as unknown
    return out


def _merge_setting(
    table: dict[str, Any], key: str, value: Any, group: str, errors: list[str]
) -> None:
    """``table[key] = value`` (a copy of the file's table, never the file's own), or an
    error if ``table`` holds that setting already."""
    norm = key.replace("-", "_")
    if any(str(k).replace("-", "_") == norm for k in table):
        errors.append(
            f"config key {f'{group}.{key}'!r} is given twice (as a dotted key and in its "
            "table); give it once"
        )
        return
    table[key] = value


def _from_dict(cls: type, data: dict[str, Any], where: str, errors: list[str]) -> Any:
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    defaults = cls()
    kwargs = {}
    data = _nest_dotted(cls, data, where, errors)
    for raw_key, value in data.items():
        key = str(raw_key).replace("-", "_")
        name = where + key
        if key not in names:
            errors.append(f"unknown config key {where + str(raw_key)!r}{did_you_mean(name)}")
            continue
        default = getattr(defaults, key)
        if dataclasses.is_dataclass(default):
            if not isinstance(value, dict):
                errors.append(f"config key {name!r} must be a table of settings, got {value!r}")
                continue
            kwargs[key] = _from_dict(type(default), value, f"{name}.", errors)
            continue
        try:
            kwargs[key] = _coerce(value, hints[key], name)
        except ValueError as exc:
            errors.append(str(exc))
    return cls(**kwargs)


def _algo_class(entry: AlgoEntry) -> type[Algorithm]:
    return entry.algorithm


def _off_policy(entry: AlgoEntry) -> bool:
    return _algo_class(entry).capabilities.off_policy


def _team_setting(item: str) -> tuple[str, str, str]:
    """``"prey:masac.lr_actor=0.001"`` -> ``("prey", "masac.lr_actor", "0.001")``."""
    who, sep, assignment = item.partition(":")
    key, eq, raw = assignment.partition("=")
    if not who or not sep or not eq or "." not in key:
        raise UserError(
            f"team_set {item!r} must look like TEAM:group.field=value, e.g. "
            "prey:masac.lr_actor=0.001"
        )
    return who, key, raw


def read_table_file(path: Path, what: str) -> dict[str, Any]:
    """A JSON or TOML file's top-level table; ValueError naming the file (and, for a
    syntax error, the line) for a missing, unreadable or malformed file."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{what} {str(path)!r} does not exist")
    if path.suffix not in (".json", ".toml"):
        raise UserError(f"{what} must be .json or .toml, got {str(path)!r}")
    text = path.read_text()
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UserError(
                f"{what} {str(path)!r}, line {exc.lineno}, column {exc.colno}: {exc.msg}"
            ) from None
    else:
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            # tomllib's message ends "(at line L, column C)".
            raise UserError(f"{what} {str(path)!r}: {exc}") from None
    if not isinstance(data, dict):
        raise UserError(f"{what} {str(path)!r} must hold a table, got {type(data).__name__}")
    return data


def load_config_file(path: Path) -> TrainConfig:
    """Read a JSON (``.json``) or TOML (``.toml``) config file."""
    data = read_table_file(path, "config file")
    try:
        return from_dict(TrainConfig, data)
    except ValueError as exc:
        raise UserError(f"config file {str(path)!r}: {exc}") from None


def seed_batch_refusal(cfg: TrainConfig) -> str | None:
    """Why ``cfg``'s seeds cannot train seed-batched (``mira train --seeds``), or None where
    they can: the algorithm's capability, then its own settings
    (``Algorithm.seed_batch_refusal``)."""
    refusal = _algo_class(ALGORITHMS[cfg.algo]).seed_batch_refusal(cfg.algo_config())
    for team, name in cfg.team_algos().items():  # with team_algo: every team's own
        if refusal is not None:
            break
        team_cfg = cfg.team_config(team)
        refusal = _algo_class(ALGORITHMS[name]).seed_batch_refusal(team_cfg.algo_config())
        if refusal is not None:
            refusal = f"team {team!r}: {refusal}"
    return refusal


#: Settings added after runs had already been saved, with the value the code behaved as
#: before the setting existed (not today's default): a saved config.json without the key
#: is read with this value, so that evaluating or resuming an older run rebuilds the
#: algorithm it trained. ``mira.history_others``: the history encoder read the other
#: agents' real past actions until the setting was added.
PREDATES: dict[str, tuple[str, Any]] = {"mira.history_others": ("mira", "true")}


def saved_config(data: dict[str, Any]) -> TrainConfig:
    """A ``TrainConfig`` from a saved run's settings (config.json, seed_batch.json), with
    the settings it predates filled as the code that wrote it behaved (``PREDATES``)."""
    data = dict(data)
    for key, (group, then) in PREDATES.items():
        name = key.split(".", 1)[1]
        section = data.get(group)
        if isinstance(section, dict) and name not in section:
            data[group] = {**section, name: then}
    return from_dict(TrainConfig, data)
