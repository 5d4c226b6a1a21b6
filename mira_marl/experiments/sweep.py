"""Sweeps: algorithms x scenarios x seeds x overrides, each trial an ordinary run directory.

A sweep is a list of groups; a group is a cartesian product

    algos x envs x seeds x grid (every combination of the grid's values)

with fixed ``set`` overrides on top. Overrides are settings' dotted names, as ``mira
train`` flags without the dashes and as config-file keys (``schedule.episodes``,
``mira.rollout_horizon``, ``masac.lr_actor``). A key applies only to the algorithms that
have the setting. A sweep file (TOML or JSON) holds one or more groups::

    [[group]]
    algos = ["mira", "mira-w"]
    envs = ["predator_prey"]
    seeds = [0, 1, 2]
    set = { "schedule.episodes" = 2000 }
    grid = { "mira.rollout_horizon" = [1, 3, 5, 10] }

Every trial is validated (names and values, exactly as ``mira train`` would) before any
runs. ``SWEEP_DIR/sweep.json`` records the trials; ``SWEEP_DIR/status.json`` their state.
Trials run as ``mira train`` subprocesses, locally in a pool sized to the cores or as Ray
tasks (``backend="ray"``). Running a sweep again skips finished trials, resumes
interrupted ones from their last checkpoint and retries failed ones; a trial that fails
``1 + max_retries`` times is reported and the others go on.
"""

from __future__ import annotations

import dataclasses
import io as _io
import itertools
import json
import math
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Collection, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import redirect_stderr, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mira_marl.core.config_options import parse_value, split_top_level
from mira_marl.core.errors import UserError
from mira_marl.core.provenance import provenance
from mira_marl.envs import check_env_trusted, is_factory_name
from mira_marl.experiments.sweep_ray import run_ray
from mira_marl.training import io
from mira_marl.training.config import (
    ALGORITHMS,
    read_table_file,
    resolve_setting,
    seed_batch_refusal,
    setting_applies,
)
from mira_marl.training.errors import PARENT_ENV, RunInterrupted, SignalScope
from mira_marl.training.errors import die_with_parent as die_with_parent  # trials call it
from mira_marl.training.seed_batch import common_checkpoint, is_seed_batch_dir
from mira_marl.training.train_args import parse_train_args

#: Settings a sweep sets itself on every trial.
RESERVED = {"run_dir", "resume", "checkpoint", "config", "algo", "env", "seed"}


def canonical_key(key: str, where: str) -> str:
    """An override key (a setting's dotted name; hyphens work for underscores) -> its
    dotted name; ValueError naming the key, where it was given and the closest names."""
    if key.startswith("-"):
        raise UserError(f"{where}: override {key!r}: write setting names without dashes")
    name = resolve_setting(key, f"override ({where})")
    if name in RESERVED:
        raise UserError(
            f"{where}: override {key!r} is set by the sweep itself (use the group's "
            "algos/envs/seeds)"
        )
    return name


# ------------------------------------------------------------------------- spec
@dataclass
class SweepGroup:
    """One cartesian product of trials."""

    algos: list[str]
    envs: list[str]
    seeds: list[int]
    set: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    tag: str = ""
    """Names the group's setting (e.g. ``mixture`` for a mixture prey): it goes into each
    trial's name and label, so groups of the same algorithms under different fixed
    settings stay apart (and the report can tell them apart)."""

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "group") -> SweepGroup:
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise UserError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
        for key in ("algos", "envs", "seeds"):
            if key not in data:
                raise UserError(f"{where}: missing {key!r} (a list)")
        group = cls(**data)
        for key in ("algos", "envs", "seeds"):
            value = getattr(group, key)
            if isinstance(value, (str, int)):
                setattr(group, key, [value])
            elif not isinstance(value, list) or not value:
                raise UserError(f"{where}.{key} must be a non-empty list, got {value!r}")
        for s in group.seeds:
            if isinstance(s, bool) or not isinstance(s, int):
                raise UserError(f"{where}.seeds must be integers, got {s!r}")
        if not isinstance(group.tag, str) or group.tag != _safe(group.tag):
            raise UserError(
                f"{where}.tag must be a string of letters, digits and -_.=+, got {group.tag!r}"
            )
        if not isinstance(group.set, dict) or not isinstance(group.grid, dict):
            raise UserError(f"{where}: 'set' and 'grid' must be tables of flag = value(s)")
        for key, values in group.grid.items():
            if not isinstance(values, list) or not values:
                raise UserError(
                    f"{where}.grid.{key} must be a non-empty list of values, got {values!r}"
                )
        return group


@dataclass(frozen=True)
class Trial:
    """One ``mira train`` run of a sweep."""

    name: str
    """Directory name under ``SWEEP_DIR/trials``."""
    algo: str
    env: str
    seed: int
    label: str
    """Variant: the algorithm plus its grid values (what the report groups seeds by)."""
    overrides: tuple[tuple[str, Any], ...]
    """Every override (set and grid), in flag-name form."""
    tag: str = ""
    """The group's setting name (``SweepGroup.tag``), or empty."""

    def args(self) -> list[str]:
        """``mira train`` arguments, without the run directory."""
        argv = ["--algo", self.algo, "--env", self.env, "--seed", str(self.seed)]
        for key, value in self.overrides:
            argv += flag_args(key, value)
        return argv

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["overrides"] = [list(kv) for kv in self.overrides]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Trial:
        return cls(**{**d, "overrides": tuple(tuple(kv) for kv in d["overrides"])})


#: ``mira train`` settings given once per value (``--env_option a=1 --env_option b=2``).
REPEATED_FLAGS = {"env_option", "team_algo", "team_set"}


def flag_args(key: str, value: Any) -> list[str]:
    """One override as ``mira train`` arguments (booleans as ``--x`` / ``--no_x``)."""
    if isinstance(value, bool):
        if value:
            return [f"--{key}"]
        prefix, _, name = key.rpartition(".")
        return [f"--{prefix + '.' if prefix else ''}no_{name}"]
    if key.replace("-", "_") in REPEATED_FLAGS:
        values = value if isinstance(value, (list, tuple)) else [value]
        return [arg for v in values for arg in (f"--{key}", str(v))]
    if isinstance(value, (list, tuple)):
        return [f"--{key}", *(str(v) for v in value)]
    return [f"--{key}", str(value)]


def _value_label(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "+".join(str(v) for v in value)
    return str(value)


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=+" else "_" for c in text)


def expand(groups: Sequence[SweepGroup], notes: list[str] | None = None) -> list[Trial]:
    """Every trial of every group, in order; a trial listed twice is kept once.

    A set or grid key applies only to the algorithms that have the setting
    (``config.setting_applies``): ``--algos mira mira-w --grid
    mira.rollout_horizon=1,3,5,10`` runs four MIRA trials per seed and one MIRA-w trial,
    and says so in ``notes``. Overrides are stored by their dotted names; names and
    labels keep the keys as written, so a sweep recorded earlier resumes unchanged."""
    trials: dict[str, Trial] = {}
    for gi, group in enumerate(groups):
        where = f"group[{gi}]"
        names = {k: canonical_key(k, f"{where}.set") for k in group.set}
        names |= {k: canonical_key(k, f"{where}.grid") for k in group.grid}
        seen: dict[str, str] = {}
        for key, name in names.items():
            if name in seen:
                raise UserError(
                    f"{where}: {seen[name]!r} and {key!r} both set {name!r}; give it once"
                )
            seen[name] = key
        known = [a for a in group.algos if a in ALGORITHMS]
        unused = [
            k for k in group.set if known and not any(setting_applies(names[k], a) for a in known)
        ]
        if unused and notes is not None:
            notes.append(
                f"{where}: set key(s) {unused} apply to none of the group's algorithms "
                f"({', '.join(known)}): they change no trial"
            )
        for algo in group.algos:
            if algo not in ALGORITHMS:
                continue  # validate_trials names it
            skipped = [k for k in group.grid if not setting_applies(names[k], algo)]
            if skipped and notes is not None:
                notes.append(
                    f"{where}: grid key(s) {skipped} do not apply to {algo}: "
                    f"it runs once per seed and env for them"
                )
        for algo, env, combo, seed in itertools.product(
            group.algos, group.envs, itertools.product(*group.grid.values()), group.seeds
        ):
            # An unknown algorithm keeps every key (validate_trials then names it).
            applies = {
                k: algo not in ALGORITHMS or setting_applies(name, algo)
                for k, name in names.items()
            }
            grid = {k: v for k, v in zip(group.grid, combo, strict=True) if applies[k]}
            variant = algo + "".join(f" {k}={_value_label(v)}" for k, v in grid.items())
            label = f"{variant} @{group.tag}" if group.tag else variant
            fixed = {k: v for k, v in group.set.items() if applies[k]}
            overrides = tuple((names[k], v) for k, v in {**fixed, **grid}.items())
            tag = f"{group.tag}__" if group.tag else ""
            name = _safe(f"{env}__{tag}{variant.replace(' ', '__')}__s{seed}")
            trial = Trial(name, algo, env, seed, label, overrides, group.tag)
            if name in trials and trials[name] != trial:
                raise UserError(
                    f"two trials named {name!r} differ in their fixed settings; "
                    "give one of them a grid value that tells them apart"
                )
            trials[name] = trial
    return list(trials.values())


def validate_trials(trials: Sequence[Trial], trust_env: Collection[str] | None = None) -> None:
    """Raise ``ValueError`` naming the trial and the override or value ``mira train`` would
    reject, before anything runs.

    ``trust_env``: for a sweep read back from its sweep.json (``mira sweep --resume``),
    the ``MODULE:FACTORY`` envs its trials may build; any other factory a trial's command
    line comes to is refused before it is imported (``envs.check_env_trusted``). None:
    the sweep is the user's own file or command line, whose factories are their choice."""
    if not trials:
        raise UserError("the sweep has no trials")
    for trial in trials:
        for key, _ in trial.overrides:
            canonical_key(key, f"trial {trial.name}")
        err = _io.StringIO()
        try:
            with redirect_stderr(err):
                cfg = parse_train_args(trial.args(), quiet=True)
            if trust_env is not None:
                # The trial's env, and the parsed one too: an override's value could carry
                # another --env onto the trial's command line.
                for env in dict.fromkeys((trial.env, cfg.env)):
                    check_env_trusted(env, "sweep.json", trust_env)
            cfg.validate()  # imports a factory env's module
        except SystemExit:
            # tyro's message is a box of lines (the flag, its help text): kept as drawn,
            # under one line naming the trial and its command.
            box = err.getvalue().strip()
            raise UserError(
                f"trial {trial.name}: mira train rejects {shlex.join(trial.args())}"
                + (f":\n{box}" if box else "")
            ) from None
        except ValueError as exc:
            raise UserError(f"trial {trial.name}: {exc}") from None


def command_line_groups(
    file: Path | None,
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: Sequence[int],
    fixed: dict[str, Any],
    swept: dict[str, list[Any]],
) -> list[SweepGroup]:
    """The sweep a command line names: a sweep file, or one group of ``--algos``,
    ``--envs``, ``--seeds`` with ``--set`` / ``--grid`` (``fixed`` / ``swept``, as
    ``parse_assignments`` reads them). ``mira sweep`` and ``scripts/restore_sweep.py``."""
    if file is not None:
        if algos or envs or fixed or swept:
            raise UserError("give either a sweep file or --algos/--envs/--set/--grid, not both")
        return load_sweep_file(file)
    if not algos or not envs:
        raise UserError("a sweep needs a sweep file, or --algos and --envs")
    return [
        SweepGroup(algos=list(algos), envs=list(envs), seeds=list(seeds), set=fixed, grid=swept)
    ]


def load_sweep_file(path: Path) -> list[SweepGroup]:
    """Groups from a TOML or JSON sweep file (``[[group]]`` tables, or one group's keys at
    the top level)."""
    path = Path(path)
    # A missing file, another suffix or a syntax error (with its line): one line each.
    data = read_table_file(path, "sweep file")
    if "group" in data:
        extra = sorted(set(data) - {"group"})
        if extra:
            raise UserError(f"{path}: keys {extra} outside [[group]] tables")
        return [SweepGroup.from_dict(g, f"group[{i}]") for i, g in enumerate(data["group"])]
    return [SweepGroup.from_dict(data, "sweep")]


def parse_assignments(items: Sequence[str], what: str, as_list: bool) -> dict[str, Any]:
    """``key=value`` (``key=v1,v2`` for a grid) from the command line, each value in the
    one value syntax of every entry point (``config_options.parse_value``: ``3``,
    ``true``, ``[64,64]``, ``flee``). A grid's values are split at the commas outside
    brackets and quotes, so ``masac.hidden=[64,64],[32,32]`` sweeps two widths."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise UserError(
                f"--{what} expects key=value with no spaces around '=', got {item!r} "
                f"(e.g. --{what} schedule.episodes={'1000,2000' if as_list else '2000'})"
            )
        if as_list:
            out[key.strip()] = [parse_value(v) for v in split_top_level(raw)]
        else:
            out[key.strip()] = parse_value(raw)
    return out


# -------------------------------------------------------------------- running
@dataclass
class TrialStatus:
    state: str = "pending"  # pending | running | done | failed | interrupted
    attempts: int = 0
    wall_s: float = 0.0
    error: str = ""


class TrialKeeper(Protocol):
    """Keeps finished trials somewhere that outlasts the sweep directory
    (``mira_marl.experiments.keep.Keeper``, ``mira sweep --keep``)."""

    errors: dict[str, str]
    """Trial name -> why it could not be kept (empty when every keep succeeded)."""

    def keep(self, trials: Sequence[Trial]) -> list[str]:
        """Keep the finished ones of ``trials``; returns the names newly kept."""
        ...


class SweepState:
    """``status.json``: each trial's state, written atomically after every change."""

    def __init__(self, sweep_dir: Path, trials: Sequence[Trial]) -> None:
        self.path = Path(sweep_dir) / "status.json"
        self.lock = threading.Lock()
        old = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.status = {t.name: TrialStatus(**old.get(t.name, {})) for t in trials}
        self.keeper: TrialKeeper | None = None
        """Where a trial goes once it is done (``run_sweep``'s ``keeper``)."""

    def update(self, name: str, **changes: Any) -> None:
        with self.lock:
            self.status[name] = dataclasses.replace(self.status[name], **changes)
            io.write_json(self.path, {k: dataclasses.asdict(v) for k, v in self.status.items()})


def trial_dir(sweep_dir: Path, trial: Trial) -> Path:
    return Path(sweep_dir) / "trials" / trial.name


def is_finished(run_dir: Path) -> bool:
    return (run_dir / "summary.json").exists()


def _trust_args(trial: Trial) -> list[str]:
    """``--trust-env`` for a trial's own ``MODULE:FACTORY`` env: ``run_sweep`` has checked
    that every trial's factory is the user's choice or trusted (``validate_trials``), so
    its resume may read the factory back from the trial's config.json, and no other."""
    return ["--trust-env", trial.env] if is_factory_name(trial.env) else []


#: Settings the sweep gives every trial's process after the trial's own (``--threads``,
#: and progress lines for the status display): what a run's config.json holds for these
#: is the sweep's, whatever the trial set.
SWEEP_SET = ("system.threads", "logging.progress")


def _sweep_tail(threads: int) -> list[str]:
    return ["--system.threads", str(threads), "--logging.progress", "lines"]


def trial_command(sweep_dir: Path, trial: Trial, threads: int) -> list[str]:
    """The ``mira train`` command of a trial's next attempt: a resume where a checkpoint
    exists; otherwise a fresh start (a half-made directory without one is cleared)."""
    run = trial_dir(sweep_dir, trial)
    base = [sys.executable, "-m", "mira_marl.cli", "train"]
    tail = _sweep_tail(threads)
    if io.checkpoint_paths(run) and (run / "config.json").exists():
        return [*base, "--resume", str(run), *_trust_args(trial), *tail]
    if run.exists():
        shutil.rmtree(run)
    return [*base, *trial.args(), "--run-dir", str(run), *tail]


@dataclass(frozen=True)
class SeedBatch:
    """Trials that differ only in their seed, trained in one process (``mira train
    --seeds``, ``mira sweep --batch-seeds``). The process writes the seeds' runs under
    ``SWEEP_DIR/batches/<name>/s<seed>``; each member's ``trials/<name>`` is a link to its
    seed's directory, so everything that reads trials finds them there."""

    trials: tuple[Trial, ...]

    @property
    def name(self) -> str:
        base = self.trials[0].name.rsplit("__s", 1)[0]
        return f"{base}__seeds-" + "-".join(str(t.seed) for t in self.trials)

    def args(self) -> list[str]:
        """``mira train`` arguments, without the run directory."""
        argv = self.trials[0].args()
        at = argv.index("--seed")
        del argv[at : at + 2]
        return [*argv, "--seeds", *[str(t.seed) for t in self.trials]]


def members(unit: Trial | SeedBatch) -> tuple[Trial, ...]:
    return unit.trials if isinstance(unit, SeedBatch) else (unit,)


def batch_dir(sweep_dir: Path, batch: SeedBatch) -> Path:
    return Path(sweep_dir) / "batches" / batch.name


def seed_batches(sweep_dir: Path | None, trials: Sequence[Trial]) -> list[Trial | SeedBatch]:
    """``--batch-seeds``: the trials that differ only in their seed, whose algorithm trains
    seeds stacked with the trial's settings (``config.seed_batch_refusal``), as one unit
    each; every other trial alone, and so is one that has a run directory of its own
    already (an earlier attempt without ``--batch-seeds``: it resumes as it started).
    ``sweep_dir`` None: no directory to look at (an estimate)."""
    units: list[Trial | SeedBatch] = []
    shared: dict[str, list[Trial]] = {}
    for t in trials:
        own = None if sweep_dir is None else trial_dir(sweep_dir, t)
        # The trial's own settings decide (config.seed_batch_refusal names what cannot).
        batchable = seed_batch_refusal(parse_train_args(t.args(), quiet=True)) is None
        if not batchable or (own is not None and own.exists() and not own.is_symlink()):
            units.append(t)
            continue
        key = json.dumps([t.algo, t.env, t.label, t.overrides, t.tag], default=str)
        shared.setdefault(key, []).append(t)
    for group in shared.values():
        units.append(SeedBatch(tuple(group)) if len(group) > 1 else group[0])
    return units


def batch_command(sweep_dir: Path, batch: SeedBatch, threads: int) -> list[str]:
    """The ``mira train --seeds`` command of a batch's next attempt (a resume where every
    seed has a common checkpoint, else a fresh start), after linking each member's trial
    directory and log to the batch's."""
    run = batch_dir(sweep_dir, batch)
    logs = Path(sweep_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for t in batch.trials:
        link = trial_dir(sweep_dir, t)
        if not link.is_symlink():
            if link.exists():  # half made, no checkpoint (seed_batches kept those alone)
                shutil.rmtree(link)
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(Path("..") / "batches" / batch.name / f"s{t.seed}")
        log = logs / f"{t.name}.log"  # the status display reads each member's progress there
        if not log.is_symlink():
            log.unlink(missing_ok=True)
            log.symlink_to(f"{batch.name}.log")
    base = [sys.executable, "-m", "mira_marl.cli", "train"]
    tail = _sweep_tail(threads)
    if is_seed_batch_dir(run):
        try:
            common_checkpoint(run, [t.seed for t in batch.trials])
            return [*base, "--resume", str(run), *_trust_args(batch.trials[0]), *tail]
        except FileNotFoundError:
            pass
    if run.exists():
        shutil.rmtree(run)
    return [*base, *batch.args(), "--run-dir", str(run), *tail]


def unit_command(sweep_dir: Path, unit: Trial | SeedBatch, threads: int) -> list[str]:
    if isinstance(unit, SeedBatch):
        return batch_command(sweep_dir, unit, threads)
    return trial_command(sweep_dir, unit, threads)


class SweepStop(SignalScope):
    """SIGINT or SIGTERM to a sweep: no new attempt starts, every running trial gets the
    same signal (it checkpoints its current step and exits), the sweep waits for them,
    marks them ``interrupted`` and exits 128 + signal.

    Trials run in their own process groups, so a terminal's Ctrl-C reaches only the sweep,
    which forwards it once (a trial that got two would abort without its checkpoint)."""

    def __init__(self) -> None:
        super().__init__()
        self._procs: set[subprocess.Popen] = set()
        self._lock = threading.Lock()

    def _handle(self, signum: int, frame: Any) -> None:
        import signal

        first = not self.signum
        self.signum = self.signum or signum
        if first:
            print(
                f"\nmira: {signal.Signals(signum).name}: stopping the sweep; running trials "
                "checkpoint and stop (resume with mira sweep --resume)",
                file=sys.stderr,
                flush=True,
            )
        self.forward(signum)

    def forward(self, signum: int) -> None:
        with self._lock:
            procs = list(self._procs)
        for proc in procs:
            with suppress(ProcessLookupError, PermissionError):  # it had just ended
                os.killpg(proc.pid, signum)

    def spawn(self, command: list[str], **kwargs: Any) -> subprocess.Popen | None:
        """Start a trial process unless the sweep is stopping (then None)."""
        with self._lock:
            if self.signum:
                return None
            proc = subprocess.Popen(command, process_group=0, **kwargs)
            self._procs.add(proc)
            return proc

    def done(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.discard(proc)


#: The stop of the sweep running in this process (local trials register with it).
_STOP = SweepStop()


def run_trial_process(command: list[str], log_path: str) -> tuple[int, float, str]:
    """Run one attempt, appending its output to ``log_path``. Returns (exit code, wall
    seconds, last lines of output); exit code ``-SIGINT`` or ``-SIGTERM`` (negative) when the
    sweep was already stopping and the attempt never started."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())}
    try:
        # Never through a link, and only a regular file: a sweep directory may be shared,
        # and a link planted at a log's name would have the trial append to its target.
        log = open(log_path, "a+", errors="replace", opener=io.regular_file_opener)  # noqa: SIM115 (the with below)
    except io.RunDirError as exc:  # this attempt fails in one line; the others go on
        return 2, 0.0, f"mira sweep: error: {exc}"
    with log:  # the one place it is closed
        log.write(f"\n$ {shlex.join(command)}\n")
        log.flush()
        proc = _STOP.spawn(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        if proc is None:
            return -_STOP.signum, 0.0, "not started: the sweep was interrupted"
        try:
            rc = proc.wait()
        finally:
            _STOP.done(proc)
        log.seek(0)  # the file just written, not whatever the name points at by now
        tail = log.read().strip().splitlines()[-5:]
    return rc, time.time() - start, "\n".join(tail)


def stopping() -> int:
    """The signal that is stopping this process's sweep (0: none)."""
    return _STOP.signum


@dataclass
class SweepResult:
    done: list[str]
    failed: dict[str, str]
    skipped: list[str]
    not_kept: dict[str, str] = dataclasses.field(default_factory=dict)
    """Finished trials the keeper refused (``--keep``): name -> why."""

    @property
    def ok(self) -> bool:
        return not self.failed and not self.not_kept


def write_manifest(sweep_dir: Path, trials: Sequence[Trial], groups: Sequence[SweepGroup]) -> None:
    """Record the sweep; a directory already holding a different sweep is refused."""
    sweep_dir = Path(sweep_dir)
    path = sweep_dir / "sweep.json"
    data = {
        "groups": [dataclasses.asdict(g) for g in groups],
        "trials": [t.to_dict() for t in trials],
        "provenance": provenance(),  # of the code that (last) launched the sweep
    }
    if path.exists():
        old = json.loads(path.read_text())
        old_names = {t["name"] for t in old["trials"]}
        if not old_names <= {t.name for t in trials}:
            raise UserError(
                f"{sweep_dir} holds another sweep (trials {sorted(old_names)[:3]}...); "
                "resume it with `mira sweep --resume DIR` or choose a new --out"
            )
    sweep_dir.mkdir(parents=True, exist_ok=True)
    io.write_json(path, data)


def load_manifest(sweep_dir: Path) -> tuple[list[SweepGroup], list[Trial]]:
    path = Path(sweep_dir) / "sweep.json"
    if not path.exists():
        raise UserError(f"{str(sweep_dir)!r} is not a sweep directory (no sweep.json)")
    data = json.loads(path.read_text())
    groups = [SweepGroup(**g) for g in data["groups"]]
    return groups, [Trial.from_dict(t) for t in data["trials"]]


# --------------------------------------------------------------- random reference
#: ``SWEEP_DIR/random_reference.json``: the uniform random policy's return in each setting
#: of the sweep's finished trials, measured when the sweep ends (``store_random_reference``).
#: The report reads it and measures nothing, so a report is a function of the directory.
RANDOM_REFERENCE = "random_reference.json"
RANDOM_EPISODES = 2000
RANDOM_SEED = 12345
#: Episodes of a CR: the reference's ``cr_se`` is the standard error of such a mean.
CR_WINDOW = 100


def reference_setting(config: dict[str, Any]) -> dict[str, Any]:
    """What the random policy's return depends on, from a run's config.json (scenario,
    options, episode length, action kind; the algorithm resolves ``actions=auto``)."""
    keep = ("algo", "env", "env_option", "team_algo", "actions")
    return {
        **{k: config[k] for k in keep if k in config},
        "schedule": {"max_cycles": config.get("schedule", {}).get("max_cycles", 25)},
    }


def reference_key(config: dict[str, Any]) -> str:
    """A setting's name in random_reference.json. The algorithm is left out, so runs of
    several algorithms in one setting share the measurement of the first of them."""
    setting = reference_setting(config)
    return json.dumps({k: v for k, v in setting.items() if k != "algo"}, sort_keys=True)


def store_random_reference(
    sweep_dir: Path, trials: Sequence[Trial], trust_env: Collection[str]
) -> Path:
    """Measure the random policy once per setting of the finished ``trials`` (in their
    order) and write ``RANDOM_REFERENCE``. A setting whose env is a ``MODULE:FACTORY``
    outside ``trust_env`` is not built (building it runs that code); it is listed as
    ``not_measured``, and the report says so."""
    # lazy: the random policy's measurement, needed only once trials have finished
    from mira_marl.training.config import TrainConfig, from_dict
    from mira_marl.training.evaluation import random_reference  # lazy: as above

    measured: dict[str, dict[str, Any]] = {}
    skipped: set[str] = set()
    for t in trials:
        run = trial_dir(sweep_dir, t)
        if not is_finished(run):
            continue
        config = json.loads((run / "config.json").read_text(encoding="utf-8"))
        key, setting = reference_key(config), reference_setting(config)
        env = str(setting.get("env", ""))
        if key in measured or env in skipped:
            continue
        if is_factory_name(env) and env not in trust_env:
            skipped.add(env)
            continue
        cfg = from_dict(TrainConfig, setting)
        ref = random_reference(cfg, RANDOM_EPISODES, window=CR_WINDOW, seed=RANDOM_SEED)
        measured[key] = {"setting": setting, **ref}
    path = Path(sweep_dir) / RANDOM_REFERENCE
    io.write_json(
        path,
        {
            "what": "the uniform random policy's episode return per setting: mean, std, and "
            f"cr_se, the standard error of a {CR_WINDOW}-episode mean",
            "episodes": RANDOM_EPISODES,
            "seed": RANDOM_SEED,
            "settings": list(measured.values()),
            "not_measured": sorted(skipped),
            "provenance": provenance(),
        },
    )
    return path


# ------------------------------------------------------------------ live status
_PROGRESS = re.compile(r"episodes (\d+)/(\d+)")


def trial_progress(log: Path) -> tuple[int, int] | None:
    """(episodes done, budget) from the last progress line of a trial's log, or None."""
    try:
        # A seed batch's members' logs are links to its own (followed: read only); a FIFO
        # or device at a log's name would block the reader, so only a regular file is read.
        fd = os.open(log, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        with open(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                return None
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            tail = f.read().decode("utf-8", "replace")
    except OSError:
        return None
    found = _PROGRESS.findall(tail)
    return (int(found[-1][0]), int(found[-1][1])) if found else None


@dataclass
class SweepStatus:
    """A snapshot of a running sweep, for the status display."""

    counts: dict[str, int]
    """Trials per state (pending, running, done, failed, interrupted)."""
    running: list[tuple[str, float, float]]
    """(trial or seed batch, fraction done, seconds running) per running process."""
    eta_s: float
    """Seconds until every trial is done (nan while nothing is measured)."""


def sweep_status(
    sweep_dir: Path,
    units: Sequence[Trial | SeedBatch],
    state: SweepState,
    workers: int,
    started: dict[str, tuple[float, float]],
    now: float,
) -> SweepStatus:
    """Counts of trials, the running processes' progress (their logs' last progress lines)
    and an ETA: each running process's remaining time extrapolated from its own rate, plus
    the pending ones at the mean duration of the processes measured so far, over
    ``workers``. A seed batch is one process: its seeds count as trials but its time once.
    ``started`` holds, per running process, the time and fraction done when it was first
    seen running: the rate is measured from there, so a trial that resumed at 80% is not
    projected to finish in a quarter of the time it has run since."""
    counts = dict.fromkeys(("pending", "running", "done", "failed", "interrupted"), 0)
    running, totals, pending = [], [], 0
    for unit in units:
        first = state.status[members(unit)[0].name]  # a batch's members share their state
        for t in members(unit):
            st = state.status[t.name].state
            counts[st] = counts.get(st, 0) + 1
        if first.state in ("pending", "failed", "interrupted"):
            pending += 1
        if first.state == "done" and first.wall_s > 0:
            totals.append(first.wall_s)
        if first.state != "running":
            started.pop(unit.name, None)
            continue
        prog = trial_progress(Path(sweep_dir) / "logs" / f"{unit.name}.log")
        frac = prog[0] / prog[1] if prog and prog[1] else 0.0
        t0, frac0 = started.setdefault(unit.name, (now, frac))
        since = now - t0
        running.append((unit.name, frac, since))
        if frac - frac0 > 0.02 and since > 0:
            totals.append(since / (frac - frac0))  # this process's projected duration
    typical = float(np.mean(totals)) if totals else math.nan
    remaining = 0.0
    for name, frac, since in running:
        ran = frac - started[name][1]  # the fraction run since it was first seen
        if ran > 0.02 and since > 0:
            remaining += since * (1.0 - frac) / ran
        else:  # too little measured yet: the typical process's time, less what it has run
            remaining += max(typical * (1.0 - frac) - since, 0.0)
    eta = (remaining + pending * typical) / max(workers, 1)
    return SweepStatus(counts, running, eta)


def format_status(status: SweepStatus, table: bool) -> str:
    """One line (logs, pipes) or a small table (a terminal)."""
    c = status.counts
    eta = "--:--" if not math.isfinite(status.eta_s) else _hms(status.eta_s)
    line = (
        f"sweep: {c['running']} running, {c['done']} done, {c['failed']} failed, "
        f"{c['pending'] + c['interrupted']} to run; eta {eta}"
    )
    if not table:
        return line
    rows = [line] + [
        f"  {name[:60]:<60} {100 * frac:5.1f}%  {_hms(since)}"
        for name, frac, since in status.running
    ]
    return "\n".join(rows)


def _hms(seconds: float) -> str:
    s = int(max(seconds, 0))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


class SweepMonitor:
    """Shows the sweep's status while it runs: on a terminal a table redrawn every
    ``tty_every_s`` (the trials' own done/failed lines print above it), otherwise one
    status line every ``every_s``."""

    def __init__(
        self,
        sweep_dir: Path,
        units: Sequence[Trial | SeedBatch],
        state: SweepState,
        workers: int,
        echo: Callable[[str], None],
        *,
        stream=None,
        every_s: float = 60.0,
        tty_every_s: float = 2.0,
    ) -> None:
        self.sweep_dir, self.units, self.state, self.workers = sweep_dir, units, state, workers
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = tty_every_s if self.tty else every_s
        self._echo, self._lock, self._drawn = echo, threading.Lock(), 0
        self._started: dict[str, tuple[float, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def echo(self, line: str) -> None:
        """A line of the sweep's own (done, failed) printed above the live table."""
        with self._lock:
            self._clear()
            self._echo(line)
            self._draw()

    def _clear(self) -> None:
        if self.tty and self._drawn:
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0

    def _draw(self) -> None:
        status = sweep_status(
            self.sweep_dir, self.units, self.state, self.workers, self._started, time.time()
        )
        text = format_status(status, self.tty)
        self.stream.write(text + "\n")
        self.stream.flush()
        if self.tty:
            self._drawn = text.count("\n") + 1

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            with self._lock:
                self._clear()
                self._draw()

    def __enter__(self) -> SweepMonitor:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        with self._lock:
            self._clear()


def run_sweep(
    sweep_dir: Path,
    groups: Sequence[SweepGroup],
    *,
    backend: str = "local",
    jobs: int = 0,
    threads: int = 1,
    max_retries: int = 1,
    address: str | None = None,
    echo: Callable[[str], None] = print,
    status_every_s: float = 60.0,
    batch_seeds: bool = False,
    trust_env: Collection[str] | None = None,
    keeper: TrialKeeper | None = None,
) -> SweepResult:
    """Validate, record and run every trial; returns what finished and what failed.
    ``batch_seeds``: trials that differ only in their seed run as one seed-batched
    process where their algorithm can (``seed_batches``). ``trust_env``: the
    ``MODULE:FACTORY`` envs a sweep read back from its sweep.json may build (None: the
    groups are the user's own; see ``validate_trials``). ``keeper``: keeps each trial's
    tables as it finishes (and the finished ones at the start and the end), so a sweep
    whose directory does not last loses no finished run."""
    _check_sweep_options(backend, jobs, threads, max_retries)
    notes: list[str] = []
    trials = expand(groups, notes)
    for note in notes:
        print(f"mira sweep: {note}", file=sys.stderr)
    validate_trials(trials, trust_env)
    sweep_dir = Path(sweep_dir)
    write_manifest(sweep_dir, trials, groups)
    state = SweepState(sweep_dir, trials)
    skipped, todo, units, batch_seeds = _plan_units(sweep_dir, trials, state, batch_seeds)
    batches = sum(isinstance(u, SeedBatch) for u in units)
    echo(
        f"sweep {sweep_dir}: {len(trials)} trials, {len(skipped)} finished, {len(todo)} to run "
        f"({backend} backend, {threads} torch thread(s) per trial, up to {max_retries} retries"
        + (f"; {batches} seed batch(es), {len(units)} processes" if batch_seeds else "")
        + ")"
    )
    if keeper is not None:
        _echo_kept(echo, keeper.keep(trials))
        state.keeper = keeper
    _STOP.signum = 0
    workers = jobs or max(1, (os.cpu_count() or 1) // threads)
    monitor = SweepMonitor(sweep_dir, units, state, workers, echo, every_s=status_every_s)
    with _STOP, monitor:
        if backend == "ray":
            failed = run_ray(
                sweep_dir,
                units,
                state,
                threads,
                max_retries,
                address,
                monitor.echo,
                pool=run_pool,
                run_trial=run_trial_process,
                stopping=stopping,
            )
        else:
            failed = run_pool(sweep_dir, units, state, threads, max_retries, workers, monitor.echo)
    not_kept: dict[str, str] = {}
    if keeper is not None:  # what a refused keep left out, tried once more
        _echo_kept(echo, keeper.keep(trials))
        not_kept = dict(keeper.errors)
        for name, why in not_kept.items():
            echo(f"not kept: {name}: {why}")
    done = _sweep_outcome(sweep_dir, trials, state, failed, echo)
    return SweepResult(done=done, failed=failed, skipped=skipped, not_kept=not_kept)


def _echo_kept(echo: Callable[[str], None], names: Sequence[str]) -> None:
    if names:
        echo(f"kept   {', '.join(names)}")


def _plan_units(
    sweep_dir: Path, trials: Sequence[Trial], state: SweepState, batch_seeds: bool
) -> tuple[list[str], list[Trial], list[Trial | SeedBatch], bool]:
    """(finished trials, trials to run, the processes that run them, whether seeds are
    batched): a sweep with unfinished seed batches continues them batched."""
    skipped = [t.name for t in trials if is_finished(trial_dir(sweep_dir, t))]
    for name in skipped:
        if state.status[name].state != "done":
            state.update(name, state="done")
    todo = [t for t in trials if t.name not in skipped]
    if not batch_seeds and any(trial_dir(sweep_dir, t).is_symlink() for t in todo):
        # Trials started in a seed batch continue in it, as a whole from the newest
        # checkpoint all its seeds have (alone each would give the same numbers, but
        # from its own newest checkpoint, one process per seed).
        batch_seeds = True
        print(
            f"mira sweep: {sweep_dir} has unfinished seed batches; they resume seed-batched "
            "(as if --batch-seeds were given)",
            file=sys.stderr,
        )
    units: list[Trial | SeedBatch] = seed_batches(sweep_dir, todo) if batch_seeds else list(todo)
    return skipped, todo, units, batch_seeds


def _check_sweep_options(backend: str, jobs: int, threads: int, max_retries: int) -> None:
    if backend not in ("local", "ray"):
        raise UserError(f"backend must be 'local' or 'ray', got {backend!r}")
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        raise UserError(f"max_retries must be an integer >= 0, got {max_retries!r}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise UserError(f"threads must be an integer >= 1, got {threads!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 0:
        raise UserError(f"jobs must be an integer >= 0 (0: cores / threads), got {jobs!r}")


def _sweep_outcome(
    sweep_dir: Path,
    trials: Sequence[Trial],
    state: SweepState,
    failed: dict[str, str],
    echo: Callable[[str], None],
) -> list[str]:
    """Raise on a stop, else say what finished and failed (and store the report's
    random-policy reference); returns the trials done."""
    done = [t.name for t in trials if state.status[t.name].state == "done"]
    if _STOP.signum:
        import signal

        stopped = [t.name for t in trials if state.status[t.name].state == "interrupted"]
        raise RunInterrupted(
            f"{signal.Signals(_STOP.signum).name}: sweep {sweep_dir} stopped; {len(done)} "
            f"trial(s) done, {len(stopped)} interrupted (checkpointed); continue with: "
            f"mira sweep --resume {sweep_dir}",
            _STOP.signum,
        )
    if failed:
        echo(f"{len(failed)} trial(s) failed; logs under {sweep_dir / 'logs'}:")
        for name, err in failed.items():
            echo(f"  {name}: {err.splitlines()[-1] if err else 'no output'}")
    else:
        echo(f"sweep {sweep_dir}: all {len(done)} trials finished")
    if done:  # the report's random reference; every trial's env passed validate_trials above
        try:
            path = store_random_reference(sweep_dir, trials, {t.env for t in trials})
            echo(f"random-policy reference: {path}")
        except (OSError, ValueError) as exc:  # the trials are done; the report says it is missing
            echo(f"random-policy reference not stored: {exc}")
    return done


def _attempt_loop(
    sweep_dir: Path,
    unit: Trial | SeedBatch,
    state: SweepState,
    threads: int,
    max_retries: int,
    echo: Callable[[str], None],
    launch: Callable[[list[str], str], tuple[int, float, str]],
) -> str | None:
    """Attempts of one trial (or one batch of seeds) until it finishes or runs out of
    retries; error or None."""
    log = str(Path(sweep_dir) / "logs" / f"{unit.name}.log")
    trials = members(unit)
    dirs = [batch_dir(sweep_dir, unit)] if isinstance(unit, SeedBatch) else []
    dirs += [trial_dir(sweep_dir, t) for t in trials]

    def mark(**changes: Any) -> None:
        for t in trials:
            state.update(t.name, **changes)

    if isinstance(unit, Trial):
        _own_log(Path(log))
    err = ""
    for attempt in range(1, max_retries + 2):
        if stopping():  # interrupted before this attempt: leave the trial as it is
            return None
        # The trial of a sweep that was killed may still be writing its last checkpoint
        # (it got SIGTERM when that sweep died): let it finish rather than fail on its lock.
        for d in dirs:
            io.wait_unlocked(d, timeout=60)
        mark(state="running", attempts=state.status[trials[0].name].attempts + 1)
        rc, wall, tail = launch(unit_command(sweep_dir, unit, threads), log)
        finished = rc == 0 and all(is_finished(trial_dir(sweep_dir, t)) for t in trials)
        total = state.status[trials[0].name].wall_s + wall
        if finished:
            # The run's own training time counts every attempt, also one that died with its
            # sweep (a SIGKILL leaves this sweep's count without it).
            for t in trials:
                own = _run_wall_s(trial_dir(sweep_dir, t))
                state.update(t.name, state="done", wall_s=max(total, own), error="")
            echo(f"done   {unit.name} ({wall:.0f} s)")
            if state.keeper is not None:
                _echo_kept(echo, state.keeper.keep(trials))
            return None
        if stopping():  # the trial checkpointed and stopped on the sweep's signal
            # A Ray trial may still be writing its checkpoint: its lock says when it is done.
            for d in dirs:
                io.wait_unlocked(d, timeout=300)
            mark(state="interrupted", wall_s=total, error="")
            echo(f"interrupted {unit.name} (exit code {rc})")
            return None
        err = f"exit code {rc}\n{tail}"
        mark(state="failed", wall_s=total, error=err)
        more = "retrying" if attempt <= max_retries else "giving up"
        echo(f"failed {unit.name} (attempt {attempt}, exit code {rc}); {more}")
    return err


def _own_log(log: Path) -> None:
    """A trial that runs alone writes a log of its own. An earlier seed-batched attempt
    left a link there to its batch's log (``batch_command``); that link is removed (which
    leaves the batch's log as it is). Any other link stays, and the attempt refuses it."""
    if not log.is_symlink():
        return
    target = os.readlink(log)
    if os.sep not in target and target.endswith(".log") and "__seeds-" in target:
        log.unlink()


def _run_wall_s(run: Path) -> float:
    """A finished run's training time over all its attempts (``summary.json``), or 0."""
    try:
        return float(json.loads((run / "summary.json").read_text()).get("wall_time_s", 0.0))
    except (OSError, ValueError, TypeError):
        return 0.0


def run_pool(
    sweep_dir: Path,
    todo: Sequence[Trial | SeedBatch],
    state: SweepState,
    threads: int,
    max_retries: int,
    workers: int,
    echo: Callable[[str], None],
    launch: Callable[[list[str], str], tuple[int, float, str]] = run_trial_process,
) -> dict[str, str]:
    """Every trial's (or batch's) attempt loop on ``workers`` threads, each attempt
    started by ``launch`` (a local subprocess, or a Ray task); returns the failed trials'
    errors."""
    failed: dict[str, str] = {}
    if not todo:
        return failed
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {
            pool.submit(_attempt_loop, sweep_dir, t, state, threads, max_retries, echo, launch): t
            for t in todo
        }
        for fut, unit in futures.items():
            err = fut.result()
            if err is not None:
                for t in members(unit):
                    failed[t.name] = err
    return failed
