"""Copy a sweep's finished runs into a results directory: each run's ``episodes.csv``,
``metrics.csv``, ``summary.json`` and ``config.json`` (without its run paths), without
checkpoints, TensorBoard events or figures, under names made from a template.

    python scripts/keep_runs.py RUNS/hsweep results/mira-literal-hsweep/runs \\
        --name "{mira.rollout_horizon}-s{seed}"
    python scripts/keep_runs.py RUNS/model-data results/mira-model-data/runs --name "{env}-s{seed}"

Template fields: ``env``, ``algo``, ``seed``, ``label``, ``tag`` and any override of the
sweep by its flag name (``mira.rollout_horizon``); the default is the trial's own name.
Unfinished trials are listed and skipped, so running it again after more trials finish
adds only those. A run already kept under its name is left alone where its files are the
same, and refused where they differ (``--force`` replaces it): nothing kept is lost by a
second call. Seed-batched trials are read through their links, as the report reads them.
``mira sweep --keep OUT --keep-name TEMPLATE`` does the same as each trial finishes.

``--evaluate`` first stores, in each finished run of a non-stationarity sweep's mixture
and switching settings, its own crossplay and adaptation evaluations
(``mira_marl.analysis.crossplay.evaluate_sweep``, from the run's final checkpoint), and
keeps them beside its tables: a sweep restored from the kept runs
(``scripts/restore_sweep.py``) then gives the report's crossplay heatmap and adaptation
curves without any checkpoint. ``--trust-env`` as for ``mira crossplay``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mira_marl.analysis.crossplay import evaluate_sweep
from mira_marl.experiments import keep as _keep
from mira_marl.experiments.sweep import load_manifest


def keep(sweep: Path, out: Path, template: str | None, force: bool = False) -> dict[str, list]:
    """Copy every finished trial of ``sweep`` to ``out/<name>``
    (``mira_marl.experiments.keep``). Returns the names kept, already there (same files)
    and the trials not finished."""
    _, trials = load_manifest(sweep)
    return _keep.keep(sweep, trials, out, _keep.kept_names(trials, template), force)


def main(argv: list[str] | None = None) -> dict[str, list]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweep", type=Path, help="a directory written by mira sweep")
    p.add_argument("out", type=Path, help="where the runs go (one directory each)")
    p.add_argument("--name", default=None, help='e.g. "{env}-s{seed}" (default: trial names)')
    p.add_argument("--force", action="store_true", help="replace kept runs whose files differ")
    p.add_argument(
        "--evaluate",
        action="store_true",
        help="store each finished run's crossplay and adaptation first, and keep them too",
    )
    p.add_argument("--trust-env", action="append", default=[], help="as mira crossplay's")
    args = p.parse_args(argv)
    try:
        _, trials = load_manifest(args.sweep)
        _keep.kept_names(trials, args.name)  # a bad template fails before any evaluation
        if args.evaluate:
            for path in evaluate_sweep(args.sweep, trust_env=args.trust_env):
                print(f"evaluated: {path}")
        result = keep(args.sweep, args.out, args.name, args.force)
    except ValueError as e:
        p.exit(2, f"keep_runs: {e}\n")
    for key, label in (("kept", "kept"), ("same", "already kept"), ("unfinished", "unfinished")):
        if result[key]:
            print(f"{label} ({len(result[key])}): {', '.join(result[key])}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
