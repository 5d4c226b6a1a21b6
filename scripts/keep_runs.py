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
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from mira_marl.experiments.sweep import Trial, is_finished, load_manifest, trial_dir
from mira_marl.training.io import atomic_write_bytes

TABLES = ("episodes.csv", "metrics.csv", "summary.json")
#: config.json entries that name this machine's run directories.
RUN_PATHS = ("run_dir", "resume")
FIELD = re.compile(r"\{([^{}]+)\}")


def run_name(template: str, trial: Trial) -> str:
    """The kept run's directory name: the template's fields filled from the trial."""
    fields = {
        "env": trial.env,
        "algo": trial.algo,
        "seed": trial.seed,
        "label": trial.label,
        "tag": trial.tag,
        **dict(trial.overrides),
    }

    def fill(m: re.Match) -> str:
        key = m.group(1)
        if key not in fields:
            raise ValueError(
                f"--name field {{{key}}} is not one of trial {trial.name}'s: "
                + ", ".join(sorted(fields))
            )
        return str(fields[key])

    name = FIELD.sub(fill, template)
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"--name {template!r} gives {name!r} for {trial.name}, not a name")
    return name


def kept_files(run: Path) -> dict[str, bytes]:
    """What is kept of a finished run: its tables as they are, its config without paths."""
    files = {name: (run / name).read_bytes() for name in TABLES if (run / name).exists()}
    config = json.loads((run / "config.json").read_text())
    for key in RUN_PATHS:  # absent reads as None, its default
        config.pop(key, None)
    files["config.json"] = (json.dumps(config, indent=2) + "\n").encode()
    return files


def keep(sweep: Path, out: Path, template: str | None, force: bool = False) -> dict[str, list]:
    """Copy every finished trial of ``sweep`` to ``out/<name>``. Returns the names kept,
    already there (same files) and the trials not finished."""
    _, trials = load_manifest(sweep)
    names = {t.name: run_name(template, t) if template else t.name for t in trials}
    clash = {n for n in names.values() if list(names.values()).count(n) > 1}
    if clash:
        raise ValueError(
            f"--name {template!r} gives several trials one name ({', '.join(sorted(clash))}); "
            "add a field that tells them apart"
        )
    plan, result = {}, {"kept": [], "same": [], "unfinished": []}
    for t in trials:
        run = trial_dir(sweep, t)
        if not is_finished(run):
            result["unfinished"].append(t.name)
            continue
        files, dst = kept_files(run), out / names[t.name]
        entries = list(dst.iterdir()) if dst.is_dir() else []
        if (dst.exists() and not dst.is_dir()) or any(not p.is_file() for p in entries):
            # A file, or a directory with folders in it (a whole run, with checkpoints?):
            # not a kept run, and never replaced.
            raise ValueError(f"{dst} exists and is not a kept run's directory; pick another --name")
        old = {p.name: p.read_bytes() for p in entries}
        if old == files:
            result["same"].append(names[t.name])
            continue
        if old and not force:
            raise ValueError(
                f"{dst} already holds a different run (not {t.name}'s files); "
                "pick another --name or replace it with --force"
            )
        plan[dst] = (files, set(old) - set(files))
    for dst, (files, stale) in plan.items():  # every check passed: write
        dst.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            atomic_write_bytes(dst / name, data)
        for name in stale:  # --force replaces the whole kept run
            (dst / name).unlink()
        result["kept"].append(dst.name)
    return result


def main(argv: list[str] | None = None) -> dict[str, list]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweep", type=Path, help="a directory written by mira sweep")
    p.add_argument("out", type=Path, help="where the runs go (one directory each)")
    p.add_argument("--name", default=None, help='e.g. "{env}-s{seed}" (default: trial names)')
    p.add_argument("--force", action="store_true", help="replace kept runs whose files differ")
    args = p.parse_args(argv)
    try:
        result = keep(args.sweep, args.out, args.name, args.force)
    except ValueError as e:
        p.exit(2, f"keep_runs: {e}\n")
    for key, label in (("kept", "kept"), ("same", "already kept"), ("unfinished", "unfinished")):
        if result[key]:
            print(f"{label} ({len(result[key])}): {', '.join(result[key])}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
