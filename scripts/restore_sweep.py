"""Rebuild a sweep directory from kept runs (the way back from ``scripts/keep_runs.py``), so
that ``mira report`` draws a sweep again from what results/ holds, without its checkpoints
or the machine that ran it (and, for a non-stationarity sweep, its crossplay and
adaptation from the runs' kept evaluations: ``keep_runs.py --evaluate``):

    python scripts/restore_sweep.py results/mira-literal-hsweep/runs RUNS/hsweep \\
        --name "{mira.rollout_horizon}-s{seed}" \\
        --algos mira-literal --envs predator_prey --seeds 1 2 0 \\
        --set schedule.episodes=5000 --grid mira.rollout_horizon=auto,1,3,5,10
    mira report RUNS/hsweep --out results/mira-literal-hsweep/report

The sweep is given as ``mira sweep`` takes it (``--algos/--envs/--seeds/--set/--grid``, or
a sweep file), or as a ``mira reproduce`` profile (``--profile nonstationary-full``: the
suite kept in results/nonstationary/runs, whichever chunks ran it); ``--name`` is the
template the runs were kept under. Each trial whose kept run exists gets its four files in
``SWEEP/trials/<trial>/``; the rest stay unfinished (the report lists them). A kept run
whose config.json disagrees with its trial (algorithm, scenario, seed or any override) is
refused, and so is an output directory that already holds anything: nothing is
overwritten. The random policy's reference per setting is
measured again (``sweep.store_random_reference``, the same seed and episodes as the sweep
used, so the same numbers); a ``MODULE:FACTORY`` env is built only with ``--trust-env``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mira_marl.analysis.crossplay import evaluate_sweep
from mira_marl.experiments import sweep as sw
from mira_marl.experiments.keep import run_name
from mira_marl.experiments.profiles import PROFILES
from mira_marl.training.io import atomic_write_bytes

_MISSING = object()


def _lookup(config: dict[str, Any], dotted: str) -> Any:
    """``config["mira"]["rollout_horizon"]`` for ``mira.rollout_horizon``."""
    node: Any = config
    for part in dotted.replace("-", "_").split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def mismatch(trial: sw.Trial, config: dict[str, Any]) -> str | None:
    """What in a kept run's config disagrees with ``trial``, or None."""
    for key, want in (("algo", trial.algo), ("env", trial.env), ("seed", trial.seed)):
        if config.get(key) != want:
            return f"{key} is {config.get(key)!r}, the trial's is {want!r}"
    for key, want in trial.overrides:
        if key in sw.SWEEP_SET:  # the sweep's own value, not the trial's
            continue
        got = _lookup(config, key)
        if got is _MISSING:
            return f"its config has no {key} (the trial sets {want!r})"
        if got != want and str(got) != str(want):
            return f"{key} is {got!r}, the trial sets {want!r}"
    return None


def restore(kept: Path, out: Path, template: str, groups: list[sw.SweepGroup]) -> dict[str, list]:
    """Write ``out`` as a sweep of ``groups`` holding the runs kept in ``kept`` under
    ``template``. Returns the trial names restored and those with no kept run."""
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} already holds files; restore into a new directory")
    trials = sw.expand(groups)
    names = {t.name: run_name(template, t) for t in trials}
    plan: dict[str, dict[str, bytes]] = {}
    result: dict[str, list[str]] = {"restored": [], "missing": []}
    for t in trials:
        src = kept / names[t.name]
        if not (src / "summary.json").is_file():
            result["missing"].append(t.name)
            continue
        files = {p.name: p.read_bytes() for p in src.iterdir() if p.is_file()}
        if "config.json" not in files:
            raise ValueError(f"{src} has no config.json: not a kept run")
        why = mismatch(t, json.loads(files["config.json"]))
        if why:
            raise ValueError(f"{src} is not trial {t.name}'s run: {why}")
        plan[t.name] = files
    if not plan:
        raise ValueError(f"no run of this sweep is kept in {kept} under --name {template!r}")
    sw.write_manifest(out, trials, groups)  # every check passed: write
    for t in trials:
        if t.name in plan:
            run = sw.trial_dir(out, t)
            run.mkdir(parents=True)
            for name, data in plan[t.name].items():
                atomic_write_bytes(run / name, data)
            result["restored"].append(t.name)
    return result


def main(argv: list[str] | None = None) -> dict[str, list]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("kept", type=Path, help="a directory of kept runs (scripts/keep_runs.py)")
    p.add_argument("out", type=Path, help="the sweep directory to write (new or empty)")
    p.add_argument("--name", required=True, help="the template the runs were kept under")
    p.add_argument("--file", type=Path, default=None, help="a sweep file, as mira sweep takes")
    p.add_argument(
        "--profile",
        default=None,
        choices=sorted(PROFILES),
        help="the sweep of a mira reproduce profile (instead of --file or --algos ...)",
    )
    p.add_argument("--algos", nargs="*", default=[])
    p.add_argument("--envs", nargs="*", default=[])
    p.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    p.add_argument("--set", nargs="*", default=[], help="key=value, as mira sweep --set")
    p.add_argument("--grid", nargs="*", default=[], help="key=v1,v2, as mira sweep --grid")
    p.add_argument(
        "--trust-env",
        action="append",
        default=[],
        help="a MODULE:FACTORY env the random reference may build (as mira sweep's)",
    )
    args = p.parse_args(argv)
    try:
        fixed = sw.parse_assignments(args.set, "set", as_list=False)
        swept = sw.parse_assignments(args.grid, "grid", as_list=True)
        if args.profile is not None:
            if args.file is not None or args.algos or args.envs or fixed or swept:
                raise ValueError(
                    "--profile is the whole sweep: give no --file, --algos, "
                    "--envs, --set or --grid with it"
                )
            groups = PROFILES[args.profile]()
        else:
            groups = sw.command_line_groups(
                args.file, args.algos, args.envs, args.seeds, fixed, swept
            )
        result = restore(args.kept, args.out, args.name, groups)
    except ValueError as e:
        p.exit(2, f"restore_sweep: {e}\n")
    print(f"restored ({len(result['restored'])}): {', '.join(result['restored'])}")
    if result["missing"]:
        print(f"no kept run ({len(result['missing'])}): {', '.join(result['missing'])}")
    # The random policy's reference per setting, as a finished sweep stores it (seconds
    # of simulation; kept runs do not hold it): what the report reads every CR against.
    _, trials = sw.load_manifest(args.out)
    print(f"stored: {sw.store_random_reference(args.out, trials, args.trust_env)}")
    # A non-stationarity sweep's crossplay and adaptation, from the runs' kept evaluations
    # (nothing to do for other sweeps): what mira report draws its heatmap and curves from.
    try:
        for path in evaluate_sweep(args.out):
            print(f"stored: {path}")
    except ValueError as e:
        p.exit(1, f"restore_sweep: restored, but {e}\n")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
