"""Write the part of a sweep file that is not kept yet, as a sweep file of its own.

A sweep on a fresh machine trains every trial of its file again, kept or not. For a sweep
run in pieces across machines whose run directories do not last (results/nonstationary/),
this writes the same groups cut to the trials whose kept run (``scripts/keep_runs.py``,
``mira sweep --keep``) is missing from ``KEPT``, or, with ``--evaluated``, lacks the
evaluation its setting stores (``crossplay.run_evaluations``):

    python scripts/sweep_left.py results/nonstationary/sweeps/mira-cost.toml \\
        results/nonstationary/runs --name "{tag}-{algo}-s{seed}" --evaluated \\
        --out RUNS/mira-cost-left.json

Every trial of the written file is a trial of the original, with the same name, label and
``mira train`` arguments (checked before it is written), so what it trains is kept under
the same names. A grid group is cut one grid value at a time, which names each trial as
the whole grid does. Prints each trial left, one per line; writes nothing, and exits 0,
when none is left.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mira_marl.analysis.crossplay import run_evaluations
from mira_marl.experiments import keep as _keep
from mira_marl.experiments.sweep import SweepGroup, Trial, expand, load_sweep_file


def is_kept(run: Path, trial: Trial, evaluated: bool) -> bool:
    """A kept run with its tables, and with ``evaluated`` the evaluations of its setting."""
    if not all((run / name).exists() for name in (*_keep.TABLES, "config.json")):
        return False
    if not evaluated:
        return True
    opponents_learn = bool(dict(trial.overrides).get("team_algo"))
    return all((run / name).exists() for name in run_evaluations(trial.tag, opponents_learn))


def left_groups(
    groups: list[SweepGroup], kept: Path, template: str | None, evaluated: bool
) -> tuple[list[SweepGroup], list[Trial]]:
    """The groups cut to their trials not kept in ``kept``, and those trials."""
    trials = expand(groups)
    names = _keep.kept_names(trials, template)
    missing = {t.name for t in trials if not is_kept(kept / names[t.name], t, evaluated)}
    out: list[SweepGroup] = []
    for group in groups:
        combos: list[dict] = [{}]
        for key, values in group.grid.items():
            combos = [{**c, key: [v]} for c in combos for v in values]
        for algo in group.algos:
            for env in group.envs:
                for grid in combos:
                    one = SweepGroup([algo], [env], list(group.seeds), group.set, grid, group.tag)
                    seeds = [t.seed for t in expand([one]) if t.name in missing]
                    if seeds:
                        out.append(SweepGroup([algo], [env], seeds, group.set, grid, group.tag))
    left = expand(out)
    # The cut must be the original's trials, name for name and argument for argument.
    original = {t.name: t for t in trials}
    assert all(original.get(t.name) == t for t in left), "a cut trial differs from its original"
    assert {t.name for t in left} == missing
    return out, left


def main(argv: list[str] | None = None) -> list[Trial]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_file", type=Path, help="a TOML or JSON sweep file")
    p.add_argument("kept", type=Path, help="where its runs are kept (one directory each)")
    p.add_argument("--name", default=None, help='the kept names, e.g. "{tag}-{algo}-s{seed}"')
    p.add_argument(
        "--evaluated",
        action="store_true",
        help="count a kept run as done only with its setting's stored evaluations",
    )
    p.add_argument("--out", type=Path, required=True, help="the sweep file to write (.json)")
    args = p.parse_args(argv)
    if args.out.suffix != ".json":
        p.exit(2, f"sweep_left: --out must end in .json, got {str(args.out)!r}\n")
    try:
        groups, left = left_groups(
            load_sweep_file(args.sweep_file), args.kept, args.name, args.evaluated
        )
    except ValueError as e:
        p.exit(2, f"sweep_left: {e}\n")
    for trial in left:
        print(trial.name)
    if not left:
        print(f"sweep_left: every trial of {args.sweep_file} is kept in {args.kept}")
        return left
    data = {"group": [{k: v for k, v in vars(g).items() if v or k == "seeds"} for g in groups]}
    args.out.write_text(json.dumps(data, indent=2) + "\n")
    print(f"sweep_left: {len(left)} trial(s) left, written to {args.out}", file=sys.stderr)
    return left


if __name__ == "__main__":
    main(sys.argv[1:])
