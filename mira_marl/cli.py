"""The ``mira`` command line."""

from __future__ import annotations

import os
import shlex
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from mira_marl.config_options import bool_flag_value_error, expand_list_values, parse_options
from mira_marl.errors import UserError

#: What ``mira eval --render`` writes.
VIDEO_SUFFIXES = (".gif", ".mp4")


def check_video_path(what: str, path: Path) -> None:
    """Refuse, before any work, a video file that cannot be written: another extension,
    or an .mp4 without the video extra."""
    from importlib.util import find_spec

    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise UserError(f"{what} must end in .gif or .mp4, got {str(path)!r}")
    if suffix == ".mp4" and (find_spec("imageio") is None or find_spec("imageio_ffmpeg") is None):
        raise UserError(
            f"{what}: writing MP4 needs the video extra: pip install 'mira-marl[video]' "
            "(or write a .gif)"
        )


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
    from mira_marl.envs import make_vec_env
    from mira_marl.envs.render import rollout_frames, write_video
    from mira_marl.limits import MAX_RENDER_STEPS, check_int_range

    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    if steps is not None:
        check_int_range("steps", steps, 1, MAX_RENDER_STEPS)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"out must end in .gif or .mp4, got {str(out)!r}")
    vec = make_vec_env(
        env, 1, seed=seed, continuous_actions=not discrete, **parse_options(env_option)
    )
    frames = rollout_frames(vec, steps=steps, seed=seed)
    path = write_video(frames, out, fps=fps)
    print(f"wrote {len(frames)} frames to {path}")


def envs() -> None:
    """List the built-in scenarios with their options and defaults."""
    from mira_marl.envs import SCENARIOS, SCRIPTED_POLICIES, scenario_options

    for name in SCENARIOS:
        opts = ", ".join(f"{k}={v!r}" for k, v in scenario_options(name).items())
        print(f"{name}: {opts}")
    print(f"scripted policies: {', '.join(sorted(SCRIPTED_POLICIES))}")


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
    from mira_marl.training.evaluation import evaluate_run, load_policy

    if render is not None:  # before the evaluation, which may take minutes
        check_video_path("render", render)
    overrides = parse_options(env_option)
    res = evaluate_run(
        run_dir,
        checkpoint=checkpoint,
        episodes=episodes,
        seed=seed,
        backend=backend,
        deterministic=not stochastic,
        env_options=overrides,
        trust_env=trust_env,
    )
    against = f" with {overrides}" if overrides else ""
    print(
        f"{res['algo']} {res['checkpoint']} on {res['backend']}{against}: return {res['mean']:.2f} "
        f"+- {res['std']:.2f} over {res['episodes']} episodes "
        f"({'stochastic' if stochastic else 'deterministic'} actions)"
    )
    for name, t in res["teams"].items():
        print(f"  {name}: {t['mean']:.2f} +- {t['std']:.2f}")
    if render is not None:
        from mira_marl.algos.base import act_in
        from mira_marl.envs import is_factory_name
        from mira_marl.envs.render import rollout_frames, write_video
        from mira_marl.limits import MAX_RENDER_STEPS
        from mira_marl.training.runner import build_envs

        cfg, algo, _ = load_policy(run_dir, checkpoint, trust_env)
        # render=True: a PettingZoo factory is asked for render_mode="rgb_array". Its
        # episode length is the env's own, so draw until the episode ends (within the cap).
        env = build_envs(cfg, 1, seed, overrides, render=True)
        steps = MAX_RENDER_STEPS if is_factory_name(cfg.env) else None
        frames = rollout_frames(
            env, lambda o, s: act_in(algo, env, o, s, not stochastic), steps=steps, seed=seed
        )
        env.close()
        print(f"wrote {len(frames)} frames to {write_video(frames, render)}")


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
    from mira_marl.training.evaluation import load_run_policy

    policy = load_run_policy(run_dir, checkpoint, trust_env)
    path = policy.save(out)
    print(
        f"wrote {path} ({policy.algo_name}, {policy.source['checkpoint']}, agents "
        f"{', '.join(policy.agents)}; {path.stat().st_size / 1e6:.2f} MB); load it with "
        "mira_marl.load_exported or torch.load(path, weights_only=True)"
    )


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
    """Trained predator teams against prey types: a return matrix with 95% CIs.

    Args:
        runs: run directories, as RUN_DIR or LABEL=RUN_DIR; runs sharing a label are one team's seeds (the CI is then over seeds, else over episodes).
        prey_types: prey types to play against (scripted policies, or mixture); types a team did not meet in training show how it generalises.
        episodes: evaluation episodes per run and prey type.
        seed: seeds the evaluation envs.
        checkpoint: checkpoint file name (default: each run's newest).
        out: directory for crossplay.md/.csv/.json/.png (and adaptation.* with --switch).
        switch: also measure adaptation: the prey's hidden type switches every this many steps (0: no adaptation measurement).
        pool: the types the switching prey draws from (default: prey_types without mixture).
        trust_env: let the runs' saved config.json build this MODULE:FACTORY env (building it imports and runs that module's code, so a factory read from a run directory is refused without this flag); give each factory exactly as the run names it.
    """
    from mira_marl import crossplay as cp

    teams = cp.parse_teams(runs, trust_env)
    result = cp.crossplay(
        teams, prey_types, episodes=episodes, seed=seed, checkpoint=checkpoint, trust_env=trust_env
    )
    print(f"crossplay: {cp.write_crossplay(result, out)}")
    if switch:
        chosen = pool or [t for t in prey_types if t != "mixture"]
        res = cp.adaptation(
            teams,
            chosen,
            switch,
            episodes=episodes,
            seed=seed,
            checkpoint=checkpoint,
            trust_env=trust_env,
        )
        print(f"adaptation: {cp.write_adaptation(res, out)}")


def train(argv: Sequence[str]) -> None:
    """Train an algorithm on a scenario (mira train --help for every option)."""
    from mira_marl.train_args import parse_train_args
    from mira_marl.training.runner import train as run_training

    cfg = parse_train_args(argv)
    cfg.validate()
    if cfg.resume is not None:  # a finished run says so rather than finishing again
        from mira_marl.training.resume import check_not_finished
        from mira_marl.training.seed_batch import seed_dir

        runs = [seed_dir(cfg.resume, s) for s in cfg.seeds] if cfg.seeds else [cfg.resume]
        check_not_finished(cfg, runs)
    if cfg.seeds:  # seed-batched: every seed in this one process
        from mira_marl.training.seed_batch import train_seeds

        train_seeds(cfg, resume=cfg.resume is not None)
        return
    run_training(cfg, resume=cfg.resume is not None)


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
        batch_seeds: run the trials that differ only in their seed as one seed-batched process (mira train --seeds) where their settings allow it (every built-in algorithm; a trial with a team_algo runs alone).
        trust_env: with --resume: let the recorded sweep (sweep.json, the trials' config.json) build this MODULE:FACTORY env, which imports and runs that module's code; refused without this flag, as a sweep directory may come from someone else. A factory in your own sweep file or --envs needs no flag. Give each factory exactly as the runs name it.
    """
    import time

    from mira_marl import sweep as sw
    from mira_marl.envs import is_factory_name

    # Key=value forms first: "--set episodes 100" would otherwise read 100 as a sweep file.
    fixed = sw.parse_assignments(set, "set", as_list=False)
    swept = sw.parse_assignments(grid, "grid", as_list=True)
    if resume is not None:
        if file is not None or algos or envs or set or grid:
            raise ValueError(
                "--resume takes the recorded sweep; give no file, --algos, --envs, --set or --grid"
            )
        groups, _ = sw.load_manifest(resume)
        out = resume
        # A recorded sweep is a saved file: only the factories named by --trust-env.
        trusted = list(trust_env)
    else:
        groups = sw.command_line_groups(file, algos, envs, seeds, fixed, swept)
        # The user's own sweep file or --envs: its factories are their choice.
        trusted = [*trust_env, *(e for g in groups for e in g.envs if is_factory_name(e))]
    if dry_run:
        _list_trials(groups, trusted if resume is not None else None)
        return
    out = out or Path("sweeps") / time.strftime("%Y%m%d-%H%M%S")
    _run_and_report(
        out,
        groups,
        report,
        backend,
        address,
        jobs,
        threads,
        max_retries,
        batch_seeds,
        trust_env=trusted if resume is not None else None,
        report_trust=trusted,
    )


def _run_and_report(
    out,
    groups,
    report,
    backend,
    address,
    jobs,
    threads,
    max_retries,
    batch_seeds=False,
    trust_env: list[str] | None = None,
    report_trust: list[str] | None = None,
) -> None:
    """Run a sweep, write its report, exit 1 if any trial failed. ``trust_env``: the
    ``MODULE:FACTORY`` envs a recorded sweep may build (None: the sweep is the user's own
    file or command line); ``report_trust``: those the report may build."""
    from mira_marl import sweep as sw

    result = sw.run_sweep(
        out,
        groups,
        backend=backend,
        jobs=jobs,
        threads=threads,
        max_retries=max_retries,
        address=address,
        batch_seeds=batch_seeds,
        trust_env=trust_env,
    )
    if report and result.done:
        from mira_marl.report import build_report

        print(f"report: {build_report(out, trust_env=report_trust or ())}")
    if not result.ok:
        raise SystemExit(1)


def _list_trials(groups, trust_env: list[str] | None = None) -> None:
    from mira_marl import sweep as sw

    notes: list[str] = []
    trials = sw.expand(groups, notes)
    for note in notes:
        print(f"mira sweep: {note}", file=sys.stderr)
    sw.validate_trials(trials, trust_env)
    for t in trials:
        # Shell-quoted: a value such as prey_pool=('random', 'flee') pastes as one word.
        print(f"{t.name}: mira train {shlex.join(t.args())}")
    print(f"{len(trials)} trials (valid)")


def report(
    sweep_dir: Path,
    /,
    out: Path | None = None,
    sigma: float = 0.0,
    last: int = 100,
    bootstrap: int = 10_000,
    crossplay_episodes: int = 64,
    random_episodes: int = 2000,
    trust_env: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    margin: float = 15.0,
) -> None:
    """Write a sweep's Markdown report with PNG figures and CSV tables.

    Args:
        sweep_dir: directory written by mira sweep (or mira reproduce).
        out: report directory (default: SWEEP_DIR/report).
        sigma: Gaussian smoothing of the curves in episodes (0: the paper's 35 predator_prey, 15 otherwise).
        last: episodes at the end of training that CR and the box plots use.
        bootstrap: resamples of the 95% bootstrap confidence intervals (1 to 1,000,000).
        crossplay_episodes: evaluation episodes per run and prey type for the crossplay and adaptation sections of a non-stationarity sweep.
        random_episodes: episodes of the uniform random policy measured per setting, the reference row of every table and the dashed line of every learning-curve figure.
        trust_env: let the runs' saved config.json build this MODULE:FACTORY env for the random-policy reference (and crossplay), which imports and runs that module's code; without it such a setting gets no random reference, with a note. Give each factory exactly as the runs name it.
        margin: equivalence margin of the pairwise comparisons' TOST, in CR units (the primary endpoint's: 15 for the MIRA against MASAC protocol).
    """
    from mira_marl.report import build_report

    if crossplay_episodes < 2:
        raise ValueError(f"crossplay_episodes must be >= 2, got {crossplay_episodes}")
    if random_episodes < 2:
        raise ValueError(f"random_episodes must be >= 2, got {random_episodes}")
    path = build_report(
        sweep_dir,
        out=out,
        sigma=sigma,
        last=last,
        bootstrap=bootstrap,
        crossplay_episodes=crossplay_episodes,
        random_episodes=random_episodes,
        trust_env=trust_env,
        margin=margin,
    )
    print(f"report: {path}")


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
) -> None:
    """Run the paper's comparison, ablations and H sweep, then write the report.

    quick: a reduced budget that fits a 2-core machine in about 1.5 hours (trends, not the
    paper's numbers). paper: 5 seeds at the paper's episode counts (5x10^4 predator-prey,
    4x10^4 navigation), for a cluster or a long night. nonstationary: MIRA, MIRA-w, MADDPG
    and the noise control against a mixture, a switching and a learning prey, with
    crossplay against a held-out type (quick budget: 1,000 episodes, 2 seeds;
    nonstationary-full: 5,000 episodes, 3 seeds). Re-running resumes.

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
        batch_seeds: run each variant's seeds as one seed-batched process (mira train --seeds) where its settings allow it (every built-in algorithm; a trial with a team_algo runs alone).
    """
    from mira_marl.profiles import PROFILES

    groups = PROFILES[profile]()
    out = out or Path("sweeps") / f"reproduce-{profile}"
    if dry_run:
        _list_trials(groups)
        return
    if estimate:
        from mira_marl.estimate import estimate as run_estimate
        from mira_marl.estimate import format_estimate

        costs = run_estimate(
            groups,
            calibration_episodes=calibration_episodes,
            threads=threads,
            batch_seeds=batch_seeds,
        )
        print(f"reproduce --profile {profile}: estimated cost")
        print(format_estimate(costs, threads))
        return
    if profile in ("quick", "nonstationary"):
        print(
            f"reproduce --profile {profile}: a REDUCED budget (see docs/sweeps.md); its numbers show "
            "trends and are not comparable with the paper's tables"
        )
    _run_and_report(out, groups, True, backend, address, jobs, threads, max_retries, batch_seeds)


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
    from mira_marl.provenance import provenance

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
    if cmd == "render" and "--option" in rest:  # the old name of render's --env_option
        print("mira: note: render --option is deprecated; write --env_option", file=sys.stderr)
        rest = ["--env_option" if a == "--option" else a for a in rest]
    if cmd != "train" and cmd not in COMMANDS:
        print(_usage(), file=sys.stderr)
        print(
            f"mira: error: unknown command {cmd!r}; choose from train, {', '.join(COMMANDS)}",
            file=sys.stderr,
        )
        raise SystemExit(2)
    from mira_marl.training.errors import NonFiniteError, RunInterrupted

    try:
        if cmd == "train":
            if argv is None:  # this process's own command line: it exits when train ends
                import signal

                from mira_marl.training.runner import StopOnSignal

                StopOnSignal.after_sigterm_stop = signal.SIG_IGN
            from mira_marl.sweep import die_with_parent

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
        if os.environ.get("MIRA_SWEEP_PARENT_PID"):  # a sweep's trial (sweep.PARENT_ENV):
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
_PACKAGE_DIR = Path(__file__).resolve().parent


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
        from mira_marl.limits import human_bytes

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


if __name__ == "__main__":
    main()
