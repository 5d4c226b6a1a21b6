"""The ``mira`` command line: each command's signature and help, which tyro reads, and
the one place that runs a command (``_run``), importing what it needs only then."""

from __future__ import annotations

import os
import shlex
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from mira_marl.core.config_options import bool_flag_value_error, expand_list_values
from mira_marl.core.errors import UserError
from mira_marl.core.provenance import provenance
from mira_marl.training.errors import PARENT_ENV, NonFiniteError, RunInterrupted, die_with_parent


def _run(command: str, *args: Any, **kwargs: Any) -> None:
    """Run ``command``'s work: ``mira_marl.cli.commands.<command>`` with the parsed arguments."""
    # lazy: the commands import torch, the envs and every algorithm, which mira --help,
    # mira COMMAND --help and a mistyped command never need
    from mira_marl.cli import commands

    getattr(commands, command)(*args, **kwargs)


def render(
    env: str = "predator_prey",
    out: Path = Path("episode.gif"),
    seed: int = 0,
    steps: int | None = None,
    discrete: bool = False,
    env_option: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    fps: int = 10,
) -> None:
    """Write one episode of random actions as a GIF (or MP4 with the video extra).

    Args:
        env: scenario name (predator_prey, cooperative_navigation).
        out: output file, .gif or .mp4.
        seed: seeds the reset and the random actions.
        steps: steps to draw (default: the episode length; at most 1000, as every frame is held until the video is written).
        discrete: use Discrete(5) actions instead of continuous ones.
        env_option: scenario option as key=value, e.g. num_predators=4, as mira train takes it.
        fps: frames per second of the video.
    """
    _run("render", **locals())


def envs() -> None:
    """List the built-in scenarios with their options and defaults."""
    _run("envs")


def evaluate(
    run_dir: Path,
    /,
    checkpoint: str | None = None,
    episodes: int = 100,
    seed: int = 0,
    backend: Literal["mira", "mpe2"] = "mira",
    stochastic: bool = False,
    render: Path | None = None,
    env_option: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    trust_env: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
) -> None:
    """Evaluate a trained run: mean +- std episode return over K episodes.

    Args:
        run_dir: the run directory written by mira train.
        checkpoint: checkpoint file name in run_dir/checkpoints (default: the newest).
        episodes: number of evaluation episodes K.
        seed: seeds the evaluation envs.
        backend: mira (our batched env) or mpe2 (the reference env through PettingZoo).
        stochastic: sample actions instead of taking the deterministic (mean) action.
        render: also write one episode of the policy to this .gif/.mp4 file.
        env_option: scenario option key=value overriding the run's, e.g. prey_policy=flee; it must keep the learners' observation and action shapes.
        trust_env: let the run's saved config.json build this MODULE:FACTORY env (building it imports and runs that module's code, so a factory read from a run directory is refused without this flag); give each factory exactly as the run names it.
    """
    _run("evaluate", **locals())


def export(
    run_dir: Path,
    out: Path,
    /,
    checkpoint: str | None = None,
    trust_env: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
) -> None:
    """Write a run's policy as plain data for torch.load(weights_only=True) (docs/api.md).

    The file holds the weights and what rebuilding the actors needs (algorithm, agent
    names, observation and action spaces, config), no optimiser state or replay;
    mira_marl.load_exported(path) acts with it.

    Args:
        run_dir: the run directory written by mira train.
        out: the file to write, e.g. policy.pt.
        checkpoint: checkpoint file name in run_dir/checkpoints (default: the newest).
        trust_env: let the run's saved config.json build this MODULE:FACTORY env (to read its spaces; building it imports and runs that module's code, so a factory read from a run directory is refused without this flag); give each factory exactly as the run names it.
    """
    _run("export", **locals())


def crossplay(
    runs: Annotated[list[str], tyro.conf.Positional],
    /,
    prey_types: list[str] = ["random", "flee", "still", "circle", "landmark"],  # noqa: B006
    episodes: int = 100,
    seed: int = 0,
    checkpoint: str | None = None,
    out: Path = Path("crossplay"),
    switch: int = 0,
    pool: list[str] = [],  # noqa: B006
    trust_env: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
) -> None:
    """Trained teams against other opponents: a return matrix with 95% CIs.

    predator_prey runs with a scripted prey play every prey type. Runs with two learning
    teams (a learning prey, or a competitive PettingZoo env such as simple_adversary_v3)
    play team against team: each label's first team against each label's second team.

    Args:
        runs: run directories, as RUN_DIR or LABEL=RUN_DIR; runs sharing a label are one team's seeds (the CI is then over seeds, else over episodes; team against team: over the pairings of runs).
        prey_types: prey types to play against (scripted policies, or mixture); types a team did not meet in training show how it generalises. Scripted-prey runs only.
        episodes: evaluation episodes per run and prey type.
        seed: seeds the evaluation envs.
        checkpoint: checkpoint file name (default: each run's newest).
        out: directory for crossplay.md/.csv/.json/.png (and adaptation.* with --switch; team_crossplay.* for team against team).
        switch: also measure adaptation: the prey's hidden type switches every this many steps (0: no adaptation measurement). Scripted-prey runs only.
        pool: the types the switching prey draws from (default: prey_types without mixture).
        trust_env: let the runs' saved config.json build this MODULE:FACTORY env (building it imports and runs that module's code, so a factory read from a run directory is refused without this flag); give each factory exactly as the run names it.
    """
    _run("crossplay", **locals())


def train(argv: Sequence[str]) -> None:
    """Train an algorithm on a scenario (mira train --help for every option)."""
    _run("train", argv)


def sweep(
    file: Path | None = None,
    /,
    algos: list[str] = [],  # noqa: B006
    envs: list[str] = [],  # noqa: B006
    seeds: list[int] = [0, 1, 2],  # noqa: B006
    set: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    grid: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    out: Path | None = None,
    resume: Path | None = None,
    backend: Literal["local", "ray"] = "local",
    address: str | None = None,
    jobs: int = 0,
    threads: int = 1,
    max_retries: int = 1,
    report: bool = True,
    dry_run: bool = False,
    batch_seeds: bool = False,
    trust_env: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    keep: Path | None = None,
    keep_name: str | None = None,
) -> None:
    """Run algorithms x scenarios x seeds x overrides, one run directory per trial.

    Either a sweep file (TOML/JSON, see docs/sweeps.md) or --algos/--envs/--seeds with
    --set and --grid. Running it again (or --resume DIR) skips finished trials, resumes
    interrupted ones and retries failed ones.

    Args:
        file: sweep file with [[group]] tables (algos, envs, seeds, set, grid).
        algos: algorithms (mira train --algo values).
        envs: scenarios.
        seeds: seeds of every combination.
        set: fixed override for every trial, as setting=value with the setting's dotted name (schedule.episodes=2000, masac.hidden=[64,64]).
        grid: swept override as setting=v1,v2,... (mira.rollout_horizon=1,3,5,10, masac.hidden=[64,64],[32,32]); every combination runs.
        out: sweep directory (default: sweeps/<time>).
        resume: continue the sweep recorded in this directory.
        backend: local (a process pool on this machine) or ray (Ray tasks; needs mira-marl[ray]).
        address: Ray cluster to join (default: start a local one on 127.0.0.1).
        jobs: parallel trials on the local backend (0: cores / threads).
        threads: torch threads per trial.
        max_retries: further attempts of a failed trial (each resumes from its checkpoint).
        report: write the sweep's report (mira report) when it ends.
        dry_run: validate and list the trials' commands, run nothing.
        batch_seeds: run the trials that differ only in their seed as one seed-batched process (mira train --seeds) where their settings allow it (every built-in algorithm, with or without a team_algo).
        trust_env: with --resume: let the recorded sweep (sweep.json, the trials' config.json) build this MODULE:FACTORY env, which imports and runs that module's code; refused without this flag, as a sweep directory may come from someone else. A factory in your own sweep file or --envs needs no flag. Give each factory exactly as the runs name it.
        keep: copy each trial's tables (episodes.csv, metrics.csv, summary.json, config.json; no checkpoints) into this directory as soon as it finishes, for a sweep directory that may not last (scratch disk, a machine that goes away); as scripts/keep_runs.py; give it again with --resume to keep on. A different run already kept under a trial's name is left alone, reported, and makes the sweep exit 1.
        keep_name: with --keep: the kept directories' names, a template of the trial's fields ({env}, {algo}, {seed}, {label}, {tag}, any override such as {mira.rollout_horizon}); default: the trial's own name.
    """
    _run("sweep", **locals())


def report(
    sweep_dir: Path,
    /,
    out: Path | None = None,
    sigma: float = 0.0,
    last: int = 100,
    bootstrap: int = 10_000,
    margin: float = 15.0,
) -> None:
    """Write a sweep's Markdown report with PNG figures and CSV tables.

    The report reads the sweep directory only, and runs nothing: the random-policy
    reference and a non-stationarity sweep's crossplay and adaptation are those the sweep
    stored when it finished; one that is missing is a line naming the command that stores
    it (mira sweep --resume SWEEP_DIR).

    Args:
        sweep_dir: directory written by mira sweep (or mira reproduce).
        out: report directory (default: SWEEP_DIR/report).
        sigma: Gaussian smoothing of the curves in episodes (0: the paper's 35 predator_prey, 15 otherwise).
        last: episodes at the end of training that CR and the box plots use.
        bootstrap: resamples of the 95% bootstrap confidence intervals (1 to 1,000,000).
        margin: equivalence margin of the pairwise comparisons' TOST, in CR units (the primary endpoint's: 15 for the MIRA against MASAC protocol).
    """
    _run("report", **locals())


def reproduce(
    profile: Literal["quick", "paper", "nonstationary", "nonstationary-full"] = "quick",
    out: Path | None = None,
    backend: Literal["local", "ray"] = "local",
    address: str | None = None,
    jobs: int = 0,
    threads: int = 1,
    max_retries: int = 1,
    dry_run: bool = False,
    estimate: bool = False,
    calibration_episodes: int = 48,
    batch_seeds: bool = False,
    keep: Path | None = None,
    keep_name: str | None = None,
) -> None:
    """Run the paper's comparison, ablations and H sweep, then write the report.

    quick: a reduced budget that fits a 2-core machine in about 1.5 hours (trends, not the
    paper's numbers). paper: 5 seeds at the paper's episode counts (5x10^4 predator-prey,
    4x10^4 navigation), for a cluster or a long night. nonstationary: MIRA, MIRA-literal,
    MIRA-w, MADDPG and the masac-noise, masac-rnn and masac-oracle controls against a
    mixture, a switching and a learning prey, with crossplay against a held-out type
    (quick budget: 1,000 episodes, 2 seeds; nonstationary-full: 5,000 episodes, 5 seeds).
    Re-running resumes.

    Args:
        profile: quick, paper, nonstationary or nonstationary-full (see docs/sweeps.md for what each runs).
        out: sweep directory (default: sweeps/reproduce-<profile>).
        backend: local or ray.
        address: Ray cluster to join (default: a local one).
        jobs: parallel trials on the local backend (0: cores / threads).
        threads: torch threads per trial.
        max_retries: further attempts of a failed trial.
        dry_run: list the trials and exit.
        estimate: print the predicted core-hours and wall time from a short calibration run of each distinct trial shape, and exit (runs nothing of the sweep).
        calibration_episodes: training episodes timed per trial shape for --estimate.
        batch_seeds: run each variant's seeds as one seed-batched process (mira train --seeds) where its settings allow it (every built-in algorithm, with or without a team_algo).
        keep: copy each trial's tables into this directory as soon as it finishes (as mira sweep --keep).
        keep_name: with --keep: the kept directories' names (as mira sweep --keep-name).
    """
    _run("reproduce", **locals())


#: Subcommands taking parsed arguments (tyro builds their --help from the signature).
COMMANDS: dict[str, Callable[..., Any]] = {
    "eval": evaluate,
    "export": export,
    "crossplay": crossplay,
    "render": render,
    "envs": envs,
    "sweep": sweep,
    "report": report,
    "reproduce": reproduce,
}


def version_line() -> str:
    """``mira --version``: the package version, its git commit where known, and torch's."""
    p = provenance()
    commit = p.get("git_commit") or "unknown commit"
    dirty = " (modified)" if p.get("dirty") else ""
    return f"mira-marl {p['version']} ({commit}{dirty}), torch {p.get('torch', '?')}"


def _usage() -> str:
    lines = [
        "usage: mira [--version] {train,eval,export,crossplay,render,envs,sweep,report,reproduce} ...",
        "",
        "MIRA and multi-agent RL baselines on a batched, mpe2-exact MPE.",
        "",
        "commands:",
    ]
    for name, fn in {"train": train, **COMMANDS}.items():
        summary = (fn.__doc__ or "").splitlines()  # no docstrings under python -OO
        lines.append(f"  {name:<11}{summary[0] if summary else ''}")
    lines.append("")
    lines.append("Run 'mira COMMAND --help' for a command's options.")
    lines.append("--debug (anywhere, or MIRA_DEBUG=1) shows an error's traceback.")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    args, debug = _take_debug(args)
    if not args:  # a command is required: usage on stderr, exit 2 (as argparse does)
        print(_usage(), file=sys.stderr)
        raise SystemExit(2)
    if args[0] in ("-h", "--help"):
        print(_usage())
        return
    if args[0] in ("-V", "--version"):
        print(version_line())
        return
    cmd, rest = args[0], args[1:]
    if cmd != "train" and cmd not in COMMANDS:
        print(_usage(), file=sys.stderr)
        print(
            f"mira: error: unknown command {cmd!r}; choose from train, {', '.join(COMMANDS)}",
            file=sys.stderr,
        )
        raise SystemExit(2)
    try:
        if cmd == "train":
            if argv is None:  # this process's own command line: it exits when train ends
                _run("exit_after_sigterm_stop")
            die_with_parent()  # a sweep's trial never outlives the sweep
            train(rest)
        else:
            tyro.cli(COMMANDS[cmd], args=_command_args(COMMANDS[cmd], rest), prog=f"mira {cmd}")
    except RunInterrupted as exc:  # SIGINT / SIGTERM: checkpointed, resumable
        print(f"mira: {exc}", file=sys.stderr)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:  # before the loop started, or a second Ctrl-C
        print("mira: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except NonFiniteError as exc:
        print(f"mira: error: {exc}", file=sys.stderr)
        raise SystemExit(3) from None
    except BrokenPipeError:  # `mira train --help | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(0) from None
    except Exception as exc:
        if debug:
            raise  # the traceback, as Python prints it
        # An allocation the size checks did not foresee (or a machine that filled up
        # meanwhile): one line, like a user error.
        message = _out_of_memory(exc) if isinstance(exc, MemoryError | RuntimeError) else None
        if message is None and is_user_error(exc):
            message = _one_line(exc)
        if message is not None:
            print(f"mira: error: {message}", file=sys.stderr)
            raise SystemExit(2) from None
        # A bug: said to be one, with its traceback kept in a file to attach to a report.
        path = write_traceback(exc, args)
        if os.environ.get(PARENT_ENV):  # a sweep's trial (training.errors.PARENT_ENV):
            # its log is its record (and may be all that comes back from a Ray worker).
            import traceback

            traceback.print_exception(exc, file=sys.stderr)
        first = (str(exc).strip().splitlines() or [""])[0]
        print(
            f"mira: internal error, please report it with the traceback in {path}: "
            f"{type(exc).__name__}: {first} (MIRA_DEBUG=1 or --debug prints it)",
            file=sys.stderr,
        )
        raise SystemExit(1) from None


#: ``--debug`` (or ``MIRA_DEBUG=1``): errors raise with their traceback.
DEBUG_FLAG, DEBUG_ENV = "--debug", "MIRA_DEBUG"


def _take_debug(args: list[str]) -> tuple[list[str], bool]:
    """``args`` without ``--debug`` (anywhere before a ``--``), and whether tracebacks are
    wanted; ``--debug`` sets ``MIRA_DEBUG=1`` for the processes this one starts (a sweep's
    trials), so that their logs hold tracebacks too."""
    end = args.index("--") if "--" in args else len(args)
    flagged = DEBUG_FLAG in args[:end]
    if flagged:
        args = [a for a in args[:end] if a != DEBUG_FLAG] + args[end:]
        os.environ[DEBUG_ENV] = "1"
    return args, flagged or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def _command_args(fn, args: list[str]) -> list[str]:
    """A subcommand's arguments in the one value syntax: a list flag may take ``[a,b]``
    (``--seeds [0,1,2]``) as well as separate words; a switch given a value
    (``--dry-run false``) is refused with the pair to write instead."""
    hints = typing.get_type_hints(fn, include_extras=True)
    lists = {n for n, h in hints.items() if typing.get_origin(h) in (list, tuple)}
    switches = {n for n, h in hints.items() if h is bool}
    hint = bool_flag_value_error(args, switches.__contains__, positionals=True)
    if hint is not None:
        raise UserError(hint)
    return expand_list_values(args, lists.__contains__)


#: This package's directory: a ``raise`` statement in a file under it is a check.
_PACKAGE_DIR = Path(__file__).resolve().parents[1]  # mira_marl/cli/__init__.py -> mira_marl


def is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` reports something the user gave (one line, exit 2) rather than a
    bug: a ``UserError``; an ``OSError`` (a missing file, a full disk, a permission) or
    ``ImportError`` (a missing extra); or a ``ValueError`` / ``TypeError`` that a
    ``raise`` statement of this package raised (its checks, written before ``UserError``
    existed). The same types raised inside a library (torch, numpy), or a call with the
    wrong arguments, are bugs of ours."""
    if isinstance(exc, UserError | OSError | ImportError):
        return True
    if not isinstance(exc, ValueError | TypeError):
        return False
    import linecache

    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:  # the innermost frame: where it was raised
        tb = tb.tb_next
    filename = tb.tb_frame.f_code.co_filename
    try:
        ours = Path(filename).resolve().is_relative_to(_PACKAGE_DIR)
    except (OSError, ValueError):
        ours = False
    return ours and linecache.getline(filename, tb.tb_lineno).lstrip().startswith("raise")


def write_traceback(exc: BaseException, args: Sequence[str]) -> str:
    """Write ``exc``'s traceback, with the command line and versions, to a new file in
    the temporary directory; returns its path."""
    import tempfile
    import traceback

    text = "".join(traceback.format_exception(exc))
    try:
        header = version_line()
    except Exception:  # the report must not fail on the version lookup
        header = "mira-marl (version unknown)"
    fd, path = tempfile.mkstemp(prefix="mira-traceback-", suffix=".txt")
    with os.fdopen(fd, "w") as f:
        f.write(f"{header}\n$ mira {shlex.join(args)}\n\n{text}")
    return path


#: What torch's allocators say when an allocation fails (CPU, CUDA, MPS).
_ALLOCATION_FAILURES = ("can't allocate memory", "out of memory", "DefaultCPUAllocator")


def _out_of_memory(exc: BaseException) -> str | None:
    """The one-line message for a failed allocation, or None if ``exc`` is not one."""
    import re

    text = str(exc)
    if not isinstance(exc, MemoryError) and not any(s in text for s in _ALLOCATION_FAILURES):
        return None
    asked = re.search(r"allocate (\d+) bytes", text)
    if asked:
        # lazy: limits imports the config and the algorithms; only a failed allocation
        # (after they were imported) reads it
        from mira_marl.training.limits import human_bytes

        size = f" of {human_bytes(int(asked.group(1)))}"
    else:
        size = ""
    return (
        f"out of memory: an allocation{size} failed ({type(exc).__name__}); lower the "
        "sizes (schedule.num_envs, schedule.buffer_size, logging.eval_episodes, the network "
        "widths) or free memory"
    )


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.strerror}: {exc.filename!r}"
    return str(exc)
