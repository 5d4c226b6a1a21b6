"""What each ``mira`` command does, once ``mira_marl.cli`` has parsed its arguments.

The command line's own module (``cli``) holds each command's signature and help, which
tyro reads, and imports this module only to run a command: so ``mira --help``, every
``mira COMMAND --help`` and a mistyped command import neither torch nor the algorithms.
Each function here takes its command's parameters by the same names.
"""

from __future__ import annotations

import shlex
import signal
import sys
import time
from collections.abc import Collection, Sequence
from importlib.util import find_spec
from pathlib import Path

from mira_marl.algos.base import act_in
from mira_marl.analysis import crossplay as cp
from mira_marl.analysis import team_crossplay as tc
from mira_marl.analysis.report import build_report
from mira_marl.core.config_options import parse_options
from mira_marl.core.defaults import MAX_RENDER_STEPS, check_int_range
from mira_marl.core.errors import UserError
from mira_marl.envs import (
    SCENARIOS,
    SCRIPTED_POLICIES,
    is_factory_name,
    make_vec_env,
    scenario_options,
)
from mira_marl.envs.render import rollout_frames, write_video
from mira_marl.experiments import sweep as sw
from mira_marl.experiments.estimate import estimate as run_estimate
from mira_marl.experiments.estimate import format_estimate
from mira_marl.experiments.keep import Keeper
from mira_marl.experiments.profiles import PROFILES
from mira_marl.training import evaluation
from mira_marl.training.build import build_envs
from mira_marl.training.loop import StopOnSignal
from mira_marl.training.resume import check_not_finished
from mira_marl.training.runner import train as run_training
from mira_marl.training.seed_batch import seed_dir, train_seeds
from mira_marl.training.train_args import parse_train_args

#: What ``mira eval --render`` writes.
VIDEO_SUFFIXES = (".gif", ".mp4")


def check_video_path(what: str, path: Path) -> None:
    """Refuse, before any work, a video file that cannot be written: another extension,
    or an .mp4 without the video extra."""
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise UserError(f"{what} must end in .gif or .mp4, got {str(path)!r}")
    if suffix == ".mp4" and (find_spec("imageio") is None or find_spec("imageio_ffmpeg") is None):
        raise UserError(
            f"{what}: writing MP4 needs the video extra: pip install 'mira-marl[video]' "
            "(or write a .gif)"
        )


def render(
    env: str,
    out: Path,
    seed: int,
    steps: int | None,
    discrete: bool,
    env_option: list[str],
    fps: int,
) -> None:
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
    for name in SCENARIOS:
        opts = ", ".join(f"{k}={v!r}" for k, v in scenario_options(name).items())
        print(f"{name}: {opts}")
    print(f"scripted policies: {', '.join(sorted(SCRIPTED_POLICIES))}")


def evaluate(
    run_dir: Path,
    checkpoint: str | None,
    episodes: int,
    seed: int,
    backend: str,
    stochastic: bool,
    render: Path | None,
    env_option: list[str],
    trust_env: list[str],
) -> None:
    if render is not None:  # before the evaluation, which may take minutes
        check_video_path("render", render)
    overrides = parse_options(env_option)
    res = evaluation.evaluate_run(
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
        cfg, algo, _ = evaluation.load_policy(run_dir, checkpoint, trust_env)
        # render=True: a PettingZoo factory is asked for render_mode="rgb_array". Its
        # episode length is the env's own, so draw until the episode ends (within the cap).
        env = build_envs(cfg, 1, seed, overrides, render=True)
        steps = MAX_RENDER_STEPS if is_factory_name(cfg.env) else None
        frames = rollout_frames(
            env, lambda o, s: act_in(algo, env, o, s, not stochastic), steps=steps, seed=seed
        )
        env.close()
        print(f"wrote {len(frames)} frames to {write_video(frames, render)}")


def export(run_dir: Path, out: Path, checkpoint: str | None, trust_env: list[str]) -> None:
    policy = evaluation.load_run_policy(run_dir, checkpoint, trust_env)
    path = policy.save(out)
    print(
        f"wrote {path} ({policy.algo_name}, {policy.source['checkpoint']}, agents "
        f"{', '.join(policy.agents)}; {path.stat().st_size / 1e6:.2f} MB); load it with "
        "mira_marl.load_exported or torch.load(path, weights_only=True)"
    )


def crossplay(
    runs: list[str],
    prey_types: list[str],
    episodes: int,
    seed: int,
    checkpoint: str | None,
    out: Path,
    switch: int,
    pool: list[str],
    trust_env: list[str],
) -> None:
    teams = cp.parse_teams(runs, trust_env)
    first = evaluation.load_run_config(teams[0][1][0], trust_env)
    if len(set(tc.learner_teams(first))) > 1:  # a competitive run: team against team
        if switch or pool:
            raise UserError(
                f"switch={switch}, pool={pool}: adaptation measures predators against a "
                f"switching scripted prey; run {str(teams[0][1][0])!r} is a game of learning "
                "teams (drop --switch and --pool)"
            )
        res = tc.team_crossplay(
            teams, episodes=episodes, seed=seed, checkpoint=checkpoint, trust_env=trust_env
        )
        print(f"team crossplay: {tc.write_team_crossplay(res, out)}")
        return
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


def exit_after_sigterm_stop() -> None:
    """``mira train`` in its own process, which exits when training ends: once a SIGTERM
    has stopped the run, the rest of a burst of them is ignored (``StopOnSignal``)."""
    StopOnSignal.after_sigterm_stop = signal.SIG_IGN


def train(argv: Sequence[str]) -> None:
    cfg = parse_train_args(argv)
    cfg.validate()
    if cfg.resume is not None:  # a finished run says so rather than finishing again
        runs = [seed_dir(cfg.resume, s) for s in cfg.seeds] if cfg.seeds else [cfg.resume]
        check_not_finished(cfg, runs)
    if cfg.seeds:  # seed-batched: every seed in this one process
        train_seeds(cfg, resume=cfg.resume is not None)
        return
    run_training(cfg, resume=cfg.resume is not None)


def sweep(
    file: Path | None,
    algos: list[str],
    envs: list[str],
    seeds: list[int],
    set: list[str],
    grid: list[str],
    out: Path | None,
    resume: Path | None,
    backend: str,
    address: str | None,
    jobs: int,
    threads: int,
    max_retries: int,
    report: bool,
    dry_run: bool,
    batch_seeds: bool,
    trust_env: list[str],
    keep: Path | None = None,
    keep_name: str | None = None,
) -> None:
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
    out = out or Path("sweeps") / time.strftime("%Y%m%d-%H%M%S")
    if dry_run:
        make_keeper(out, groups, keep, keep_name)  # --keep/--keep-name checked, nothing kept
        list_trials(groups, trusted if resume is not None else None)
        return
    run_and_report(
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
        keep_to=keep,
        keep_name=keep_name,
    )


def make_keeper(
    out: Path,
    groups: Sequence[sw.SweepGroup],
    keep_to: Path | None,
    keep_name: str | None,
    trust_env: Collection[str] = (),
) -> Keeper | None:
    """``--keep DIR [--keep-name TEMPLATE]``: the keeper of the sweep in ``out``, its names
    checked before anything runs (None without --keep). It stores each finished run's
    own evaluations (a non-stationarity sweep's: ``crossplay.evaluate_run``, which may
    build the ``trust_env`` envs) before keeping it."""
    if keep_to is None:
        if keep_name is not None:
            raise ValueError(f"--keep-name {keep_name!r} needs --keep DIR (where the runs go)")
        return None
    sweep_dir, kept = Path(out).resolve(), Path(keep_to).resolve()
    if kept == sweep_dir or sweep_dir in kept.parents:
        raise ValueError(
            f"--keep {keep_to} is inside the sweep directory {out}; it must be outside it, "
            "as it is meant to outlast it"
        )

    def evaluate(trial: sw.Trial, run_dir: Path) -> None:
        cp.evaluate_run(run_dir, trial.tag, trust_env=trust_env)

    return Keeper(out, sw.expand(groups), keep_to, keep_name, evaluate)


def run_and_report(
    out: Path,
    groups: Sequence[sw.SweepGroup],
    report: bool,
    backend: str,
    address: str | None,
    jobs: int,
    threads: int,
    max_retries: int,
    batch_seeds: bool = False,
    trust_env: list[str] | None = None,
    report_trust: list[str] | None = None,
    keep_to: Path | None = None,
    keep_name: str | None = None,
) -> None:
    """Run a sweep, store its evaluations and write its report, exit 1 if any trial
    failed or could not be kept. ``trust_env``: the ``MODULE:FACTORY`` envs a recorded
    sweep may build (None: the sweep is the user's own file or command line);
    ``report_trust``: those its stored evaluations (crossplay, adaptation) may build. The
    report itself builds nothing. ``keep_to``, ``keep_name``: ``--keep``, ``--keep-name``."""
    keeper = make_keeper(out, groups, keep_to, keep_name, report_trust or ())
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
        keeper=keeper,
    )
    if result.done:  # a non-stationarity sweep's crossplay and adaptation, for its report
        for path in cp.evaluate_sweep(out, trust_env=report_trust or ()):
            print(f"stored: {path}")
        if keeper is not None:  # the runs' own evaluations, beside their kept tables
            keeper.keep()
            for name, why in keeper.errors.items():
                print(f"not kept: {name}: {why}")
    if report and result.done:
        print(f"report: {build_report(out)}")
    if not result.ok or (keeper is not None and keeper.errors):
        raise SystemExit(1)


def list_trials(groups: Sequence[sw.SweepGroup], trust_env: list[str] | None = None) -> None:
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
    out: Path | None,
    sigma: float,
    last: int,
    bootstrap: int,
    margin: float,
) -> None:
    path = build_report(
        sweep_dir, out=out, sigma=sigma, last=last, bootstrap=bootstrap, margin=margin
    )
    print(f"report: {path}")


def reproduce(
    profile: str,
    out: Path | None,
    backend: str,
    address: str | None,
    jobs: int,
    threads: int,
    max_retries: int,
    dry_run: bool,
    estimate: bool,
    calibration_episodes: int,
    batch_seeds: bool,
    keep: Path | None = None,
    keep_name: str | None = None,
) -> None:
    groups = PROFILES[profile]()
    out = out or Path("sweeps") / f"reproduce-{profile}"
    if dry_run:
        make_keeper(out, groups, keep, keep_name)  # --keep/--keep-name checked, nothing kept
        list_trials(groups)
        return
    if estimate:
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
    run_and_report(
        out,
        groups,
        True,
        backend,
        address,
        jobs,
        threads,
        max_retries,
        batch_seeds,
        keep_to=keep,
        keep_name=keep_name,
    )
