"""Multi-seed learning check: train, then tabulate CR / CD and plot curves over seeds.

    python scripts/learning_check.py --algo masac --seeds 0 1 2 --jobs 2 --out results/masac
    python scripts/learning_check.py --algo mira --out results/mira --compare mira-w=RUNS/masac

Each (scenario, seed) is an ordinary ``mira train`` run under ``RUNS/<env>-s<seed>``;
finished runs are reused, so an interrupted check picks up where it stopped. Writes
``OUT/learning_check.md`` (CR mean +- std over seeds, CD, eval return, wall time) and
``OUT/<env>.png`` (Gaussian-smoothed curves, mean and min-max band over seeds).
"""

from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mira_marl.core.provenance import provenance
from mira_marl.training.io import read_csv
from mira_marl.training.metrics import late_metric_summary, paper_sigma
from mira_marl.training.plots import plot_curves


def run_one(algo: str, env: str, seed: int, episodes: int, out: Path, extra: list[str]) -> Path:
    run = out / f"{env}-s{seed}"
    if (run / "summary.json").exists():
        return run
    cmd = [
        sys.executable,
        "-m",
        "mira_marl.cli",
        "train",
        "--algo",
        algo,
        "--env",
        env,
        "--seed",
        str(seed),
        "--schedule.episodes",
        str(episodes),
        "--logging.progress",
        "lines",
        *extra,
    ]
    if (run / "checkpoints").is_dir():
        cmd = [sys.executable, "-m", "mira_marl.cli", "train", "--resume", str(run)]
    else:
        cmd += ["--run-dir", str(run)]
    log = out / f"{env}-s{seed}.log"
    with open(log, "a") as f:
        subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=True)
    return run


def run_commits(runs) -> list[str]:
    """The code commits the runs record (short hashes, "+dirty" where they were), once each."""
    seen = []
    for run in runs:
        prov = json.loads((Path(run) / "config.json").read_text()).get("provenance", {})
        commit = str(prov.get("git_commit") or prov.get("commit") or "unknown")[:7]
        tag = commit + ("+dirty" if prov.get("dirty") else "")
        if tag not in seen:
            seen.append(tag)
    return seen


@functools.cache
def episode_returns(run: Path) -> list[float]:
    """A run's training-episode returns (read once, however many figures show it)."""
    return [r["return"] for r in read_csv(run / "episodes.csv")]


def curves_figure(env: str, groups: dict[str, list[Path]], path: Path, title: str) -> None:
    """Smoothed curves of each group of runs: mean over seeds, min-max band."""
    curves = {
        f"{label}: mean of {len(runs)} seeds (band: min-max)": [episode_returns(r) for r in runs]
        for label, runs in groups.items()
    }
    plot_curves(path, curves, paper_sigma(env), title)


def summary_row(runs: list[Path]) -> dict:
    """CR over seeds, and each run's summary with its z probe gain (from metrics.csv, so
    that runs whose summary predates the probe summary are read the same way)."""
    sums = []
    for run in runs:
        s = json.loads((run / "summary.json").read_text())
        metrics = read_csv(run / "metrics.csv") if (run / "metrics.csv").exists() else []
        for key in ("z/probe_gain", "z/critic_sensitivity"):
            late = late_metric_summary(metrics, key)
            if late is not None:
                s[key.replace("/", "_")] = late
        sums.append(s)
    cr = np.array([x["convergence_reward"] for x in sums])
    return {"cr_mean": float(cr.mean()), "cr_std": float(cr.std()), "summaries": sums}


def table_line(name: str, row: dict) -> str:
    """One Markdown row from ``summary_row``'s result."""
    sums = row["summaries"]
    cr = [x["convergence_reward"] for x in sums]
    cds = ", ".join(str(x["convergence_duration"]) for x in sums)
    evals = ", ".join(f"{x['final_eval_return']:.1f}" for x in sums)
    walls = ", ".join(f"{x['wall_time_s']:.0f}" for x in sums)
    crs = ", ".join(f"{c:.1f}" for c in cr)
    gains = ", ".join(
        f"{g['mean']:.3f} [{g['ci_low']:.3f}, {g['ci_high']:.3f}]"
        if (g := x.get("z_probe_gain"))
        else "-"
        for x in sums
    )
    return (
        f"| {name} | {row['cr_mean']:.2f} +- {row['cr_std']:.2f} | {crs} | {cds} | {evals} "
        f"| {walls} | {gains} |"
    )


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", default="masac")
    p.add_argument("--envs", nargs="+", default=["predator_prey", "cooperative_navigation"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=5000)
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel (one torch thread each)")
    p.add_argument(
        "--out", type=Path, default=Path("results/learning_check"), help="tables and figures"
    )
    p.add_argument(
        "--runs-dir", type=Path, default=None, help="run directories (default: OUT/runs)"
    )
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="LABEL=RUNS_DIR",
        help="another check's run directories (same <env>-s<seed> layout) to tabulate and "
        "plot alongside, e.g. mira-w=results/masac/runs (repeatable)",
    )
    p.add_argument("extra", nargs="*", help="extra 'mira train' flags after --")
    args = p.parse_args(argv)
    compare: dict[str, Path] = {}
    for item in args.compare:
        label, sep, where = item.partition("=")
        if not sep or not label or not Path(where).is_dir():
            p.error(f"--compare wants LABEL=RUNS_DIR with an existing directory, got {item!r}")
        compare[label] = Path(where)
    # Compared runs must be finished before this check spends hours on its own runs.
    for label, where in compare.items():
        missing = [
            str(where / f"{env}-s{s}")
            for env in args.envs
            for s in args.seeds
            if not (where / f"{env}-s{s}" / "summary.json").exists()
        ]
        if missing:
            p.error(f"--compare {label}: unfinished or missing runs: {missing}")
    args.out.mkdir(parents=True, exist_ok=True)
    runs_dir = args.runs_dir or args.out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(env, s) for env in args.envs for s in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {
            job: pool.submit(
                run_one, args.algo, job[0], job[1], args.episodes, runs_dir, args.extra
            )
            for job in jobs
        }
        runs = {job: f.result() for job, f in futures.items()}
    label_of_runs = " ".join([args.algo, *args.extra])  # e.g. "mira --encoder-input imagined"
    table = {}
    lines = [
        f"# {args.algo} learning check ({args.episodes} episodes, seeds {args.seeds})"
        + (f", with `{' '.join(args.extra)}`" if args.extra else ""),
        "",
        f"Code: {provenance()}.",
        "",
        f"Runs: code {', '.join(run_commits(runs.values()))} (from each run's config.json).",
        "",
        "| scenario | CR mean +- std | CR per seed | CD per seed | final eval | wall s per run "
        "| z/probe_gain per seed (second half, 95% CI) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for env in args.envs:
        table[env] = summary_row([runs[(env, s)] for s in args.seeds])
        lines.append(table_line(env, table[env]))
        curves_figure(
            env,
            {label_of_runs: [runs[(env, s)] for s in args.seeds]},
            args.out / f"{env}.png",
            f"{args.algo} on {env}",
        )
        for label, where in compare.items():
            other = [where / f"{env}-s{s}" for s in args.seeds]
            table[env][label] = summary_row(other)
            lines.append(table_line(f"{env} ({label})", table[env][label]))
            curves_figure(
                env,
                {label_of_runs: [runs[(env, s)] for s in args.seeds], label: other},
                args.out / f"{env}_vs_{label}.png",
                f"{args.algo} and {label} on {env}",
            )
    (args.out / "learning_check.md").write_text("\n".join(lines) + "\n")
    (args.out / "learning_check.json").write_text(json.dumps(table, indent=2) + "\n")
    print("\n".join(lines))
    return table


if __name__ == "__main__":
    main()
