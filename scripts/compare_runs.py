"""Side-by-side table and curves of run directories, finished or not (screens, pilots).

    python scripts/compare_runs.py --env predator_prey --out results/latent-screen \
        masac-noise=runs/masac-noise/predator_prey-s0 \
        "history, target next=runs/mira-history-next/predator_prey-s0" ...

Several runs under one label (repeat the label) are seeds of one variant. Labels and run
paths may hold "=" (``H=1=RUNS/hsweep/trials/...horizon=1__s0``): the label ends where a
run directory follows. For each run:
episodes done, CR (mean of the last 100 training episodes; only for finished runs), mean
training return over consecutive windows of ``--window`` episodes (so unfinished runs
compare at equal episodes), the probe gain and critic sensitivity of z over the second
half of the episodes it has (``late_metric_summary``), and the code it ran; with
``--reach R``, the episodes each run's smoothed curve (the figure's smoothing) took to
first reach a return of R, and per variant their mean. For every two variants with
finished runs: the difference of their mean CRs with a Welch 95% CI, an exact permutation
p and the TOST equivalence verdict at ``--margin`` (``mira_marl.analysis.stats.compare_arms``, as
``mira report`` prints them); with ``--decide N``, also the verdict in the words of the
pre-registered rule (``stats.decision``), "not yet tested" while an arm has fewer than N
finished runs. ``--secondary`` also compares every two variants, with the same three
tests, on the secondary endpoints of results/mira-vs-masac/protocol.md: the mean training
return over all episodes, the episodes to reach ``--reach`` (a run that never reaches it
counts as its length) and the final deterministic evaluation (``summary.json``'s
``final_eval_return``). Writes ``OUT/compare.md``, ``OUT/compare.json``,
``OUT/comparisons.json`` (the comparisons' numbers; ``OUT/secondary.json`` with
``--secondary``; ``OUT/comparisons_at.json`` with ``--at E``: every two variants on the
mean return of the 100 episodes ending at episode E, the curves at equal episodes) and
``OUT/<env>.png``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from mira_marl.analysis.stats import (
    COMPARISON_HEADER,
    MAX_EXACT_SPLITS,
    compare_pairs,
    comparison_cells,
    decision,
)
from mira_marl.core.provenance import provenance
from mira_marl.training.io import read_csv
from mira_marl.training.metrics import (
    convergence_reward,
    episodes_to_reach,
    late_metric_summary,
    paper_sigma,
)
from mira_marl.training.plots import plot_curves


def describe(run: Path, window: int, reach: float | None = None, sigma: float = 0.0) -> dict:
    returns = [r["return"] for r in read_csv(run / "episodes.csv")]
    metrics = read_csv(run / "metrics.csv") if (run / "metrics.csv").exists() else []
    summary = run / "summary.json"
    finished = summary.exists()
    out = {
        "run": run.name,
        "episodes": len(returns),
        "finished": finished,
        "cr": convergence_reward(returns) if finished else math.nan,
        "windows": [
            float(np.mean(returns[i : i + window])) for i in range(0, len(returns), window)
        ],
        "returns": returns,
    }
    if reach is not None:
        reached = episodes_to_reach(returns, reach, sigma=sigma)
        out["reach"] = reached
        out["reach_or_length"] = float(len(returns) if reached is None else reached)
    logged = sorted({k for row in metrics for k in row if k.startswith("z/")})
    for key in logged:
        out[key] = late_metric_summary(metrics, key)
    if finished:
        saved = json.loads(summary.read_text())
        out["provenance"] = saved.get("provenance")
        out["mean_return"] = float(np.mean(returns)) if returns else math.nan
        final = saved.get("final_eval_return")
        out["final_eval"] = float(final) if isinstance(final, (int, float)) else math.nan
    return out


def cell(summary: dict | None) -> str:
    if summary is None:
        return "-"
    if math.isnan(summary["ci_low"]):
        return f"{summary['mean']:.3f}"
    return f"{summary['mean']:.3f} [{summary['ci_low']:.3f}, {summary['ci_high']:.3f}]"


def reference_lines(groups: dict[str, list[dict]], references: dict[str, float]) -> list[str]:
    """Each variant's mean CR (finished runs) as a fraction of each reference CR."""
    if not references:
        return []
    lines = [
        "",
        "Mean CR (finished runs) against each reference:",
        "",
        "| variant | runs | mean CR | "
        + " | ".join(f"of {k} ({v:g})" for k, v in references.items())
        + " |",
        "| --- " * (3 + len(references)) + "|",
    ]
    for label, runs in groups.items():
        crs = [r["cr"] for r in runs if r["finished"] and math.isfinite(r["cr"])]
        if not crs:
            lines.append(f"| {label} | 0 | - | " + " | ".join("-" for _ in references) + " |")
            continue
        mean = float(np.mean(crs))
        fracs = [f"{100 * mean / v:.0f}%" for v in references.values()]
        lines.append(f"| {label} | {len(crs)} | {mean:.1f} | " + " | ".join(fracs) + " |")
    return lines


def compare_variants(groups: dict[str, list[dict]], margin: float) -> list[dict]:
    """Every two variants compared on the CRs of their finished runs (variants without
    one are left out): ``stats.compare_arms`` with the labels as ``a`` and ``b``."""
    arms = {
        label: [r["cr"] for r in runs if r["finished"] and math.isfinite(r["cr"])]
        for label, runs in groups.items()
    }
    return compare_pairs(arms, margin)


#: Episodes in the window ``--at E`` compares (E - 99 .. E), as many as CR averages.
AT_WINDOW = 100


def compare_at(groups: dict[str, list[dict]], episode: int, margin: float) -> list[dict]:
    """Every two variants compared on the mean training return over the ``AT_WINDOW``
    episodes ending at ``episode``, over the runs (finished or not) that have reached it:
    the curves at equal episodes, where CR compares their ends."""
    arms = {
        label: [
            float(np.mean(r["returns"][episode - AT_WINDOW : episode]))
            for r in runs
            if r["episodes"] >= episode
        ]
        for label, runs in groups.items()
    }
    return compare_pairs(arms, margin, min_runs=2, episode=episode)


def comparison_table(legend: str, heads: list[str], rows: list[list[str]]) -> list[str]:
    """A legend and a Markdown table of comparisons: ``heads`` name the leading columns of
    each row (the statistics columns, ``COMPARISON_HEADER``, follow in every row)."""
    cols = [*heads, *COMPARISON_HEADER]
    lines = ["", legend, "", "| " + " | ".join(cols) + " |", "| --- " * len(cols) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def at_lines(comparisons: list[dict], margin: float) -> list[str]:
    if not comparisons:
        return []
    legend = (
        f"Mean training return over the {AT_WINDOW} episodes ending at each episode given "
        "(`--at`; the runs that reached it), A - B, the same tests as the CR's (TOST at "
        f"+-{margin:g}):"
    )
    rows = [
        [f"{c['episode'] - AT_WINDOW + 1:,}-{c['episode']:,}", c["a"], c["b"], *comparison_cells(c)]
        for c in comparisons
    ]
    return comparison_table(legend, ["episodes", "A", "B"], rows)


#: The secondary endpoints (``--secondary``): key -> (what it is, compared in CR units,
#: so with the TOST margin; the episodes to a return are not).
SECONDARY = {
    "mean_return": ("mean training return over all episodes", True),
    "reach_or_length": ("episodes to reach the return (never reached: the run's length)", False),
    "final_eval": ("final deterministic evaluation (summary.json final_eval_return)", True),
}


def compare_secondary(groups: dict[str, list[dict]], margin: float) -> list[dict]:
    """Every two variants compared on each secondary endpoint of their finished runs (an
    endpoint a run lacks leaves that run out of it: e.g. no final evaluation logged)."""
    out = []
    for key, (what, _) in SECONDARY.items():
        arms = {
            label: [r[key] for r in runs if r["finished"] and math.isfinite(r.get(key, math.nan))]
            for label, runs in groups.items()
        }
        out += compare_pairs(arms, margin, endpoint=key, what=what)
    return out


def secondary_lines(comparisons: list[dict], margin: float) -> list[str]:
    if not comparisons:
        return []
    legend = (
        "Secondary endpoints, A - B, the same tests as the CR's (TOST at +-"
        f"{margin:g} for the endpoints in return units only):"
    )
    rows = []
    for c in comparisons:
        cells = comparison_cells(c)
        if not SECONDARY[c["endpoint"]][1]:
            cells[-1] = "- (not in return units)"
        rows.append([c["what"], c["a"], c["b"], *cells])
    return comparison_table(legend, ["endpoint", "A", "B"], rows)


def comparison_lines(comparisons: list[dict], margin: float) -> list[str]:
    """The comparisons as a Markdown table with its legend (nothing for fewer than 2)."""
    if not comparisons:
        return []
    legend = (
        "CR of every two variants with finished runs, A - B: the difference of the means "
        "with its Welch 95% CI and p, the two-sided permutation p (every split of the runs "
        f"between the arms where there are at most {MAX_EXACT_SPLITS:,}, else a seeded "
        f"Monte-Carlo) and the TOST equivalence test at +-{margin:g} CR (5%):"
    )
    rows = [[c["a"], c["b"], *comparison_cells(c)] for c in comparisons]
    lines = comparison_table(legend, ["A", "B"], rows)
    for note in sorted({c["note"] for c in comparisons if c["note"]}):
        lines += ["", f"Note: {note}."]
    return lines


def decision_lines(comparisons: list[dict], min_runs: int) -> list[str]:
    """Each comparison's verdict (``verdict``: ``stats.decision``'s words) as a table."""
    if not comparisons:
        return []
    lines = [
        "",
        f"Verdict by the pre-registered rule (`stats.decision`; {min_runs} finished runs per "
        "arm required):",
        "",
        "| A | B | verdict |",
        "| --- | --- | --- |",
    ]
    for c in comparisons:
        lines.append(f"| {c['a']} | {c['b']} | {c['verdict']} |")
    return lines


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    p.add_argument("--env", required=True, help="scenario (sets the figure's smoothing)")
    p.add_argument("--window", type=int, default=500, help="episodes per return window")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument(
        "--reach",
        type=float,
        default=None,
        metavar="R",
        help="also the episodes until the smoothed curve first reaches return R",
    )
    p.add_argument(
        "--margin",
        type=float,
        default=15.0,
        help="equivalence margin of the TOST between variants, in CR units (default 15)",
    )
    p.add_argument(
        "--decide",
        type=int,
        default=None,
        metavar="N",
        help="also each comparison's verdict by the pre-registered rule (stats.decision): "
        "better, worse, equivalent within the margin or not distinguishable, and not yet "
        "tested while an arm has fewer than N finished runs",
    )
    p.add_argument(
        "--secondary",
        action="store_true",
        help="also compare on the secondary endpoints (mean return over all episodes, "
        "episodes to --reach, final deterministic evaluation); needs --reach",
    )
    p.add_argument(
        "--at",
        type=int,
        action="append",
        default=[],
        metavar="E",
        help=f"also compare every two variants on the mean return over the {AT_WINDOW} "
        "training episodes ending at episode E, over the runs that reached it (repeatable)",
    )
    p.add_argument(
        "--reference",
        action="append",
        default=[],
        metavar="LABEL=CR",
        help='a published or measured reference CR (e.g. "paper MASAC=330.2"): a dashed '
        "line in the figure, and each variant's mean CR as a fraction of it (repeatable)",
    )
    args = p.parse_args(argv)
    references: dict[str, float] = {}
    for item in args.reference:
        label, _, value = item.rpartition("=")
        try:
            level = float(value)
        except ValueError:
            level = math.nan
        if not label or not math.isfinite(level) or level == 0:
            p.error(f"--reference wants LABEL=CR with a finite, non-zero CR, got {item!r}")
        references[label] = level
    if any(e < AT_WINDOW for e in args.at):
        p.error(f"--at must be >= {AT_WINDOW} (the window it averages), got {min(args.at)}")
    if args.secondary and args.reach is None:
        p.error("--secondary needs --reach R (the episodes-to-return endpoint)")
    if args.decide is not None and args.decide < 2:
        p.error(f"--decide must be >= 2 (finished runs per arm), got {args.decide}")
    if args.window < 1:
        p.error(f"--window must be >= 1, got {args.window}")
    if not (math.isfinite(args.margin) and args.margin > 0):
        p.error(f"--margin must be a finite number > 0 (CR units), got {args.margin}")
    groups: dict[str, list[dict]] = {}
    for item in args.runs:
        # Labels and run paths may both hold "=" (a sweep's trial directory names its grid
        # values): the label ends at the first "=" after which a run directory follows.
        splits = [i for i, c in enumerate(item) if c == "="]
        at = next(
            (i for i in splits if i and (Path(item[i + 1 :]) / "episodes.csv").exists()), None
        )
        if at is None:
            p.error(f"want LABEL=RUN_DIR with a run's episodes.csv, got {item!r}")
        label, run = item[:at], Path(item[at + 1 :])
        groups.setdefault(label, []).append(
            describe(run, args.window, args.reach, paper_sigma(args.env))
        )
    args.out.mkdir(parents=True, exist_ok=True)
    longest = max(len(r["windows"]) for g in groups.values() for r in g)
    heads = [f"{i * args.window}-{(i + 1) * args.window}" for i in range(longest)]
    # z columns: the mean gain, each target's gain, the permutation null, the critic.
    z_keys = sorted({k for g in groups.values() for r in g for k in r if k.startswith("z/")})
    targets = [k for k in z_keys if k.startswith("z/probe_gain/")]
    z_cols = [k for k in ("z/probe_gain", *targets, "z/probe_capacity") if k in z_keys]
    if "z/critic_sensitivity_rel" in z_keys:
        z_cols.append("z/critic_sensitivity_rel")
    z_heads = [
        k.removeprefix("z/probe_gain/").replace("z/critic_sensitivity_rel", "critic sens. (rel)")
        for k in z_cols
    ]
    lines = [
        f"# {args.env}: runs compared",
        "",
        f"Written by `scripts/compare_runs.py` with {provenance()}.",
        "",
        "CR: mean of the last 100 training episodes (finished runs only). Windows: mean "
        f"training return over episodes in each window of {args.window}. z columns: mean "
        "over the probes in the second half of the run's episodes, with a 95% t-interval; "
        "gains are R^2(o, z) - R^2(o, z shuffled across rows); `z/probe_capacity`: "
        "R^2(o, z shuffled) - R^2(o), what the probe's extra inputs alone change.",
        "",
        "| variant | run | episodes | CR | " + " | ".join(heads + z_heads) + " |",
        "| --- " * (4 + longest + len(z_cols)) + "|",
    ]
    for label, runs in groups.items():
        for r in runs:
            wins = [f"{w:.0f}" for w in r["windows"]] + ["-"] * (longest - len(r["windows"]))
            cr = f"{r['cr']:.1f}" if r["finished"] else "(unfinished)"
            zs = [cell(r.get(k)) for k in z_cols]
            lines.append(
                f"| {label} | {r['run']} | {r['episodes']} | {cr} | " + " | ".join(wins + zs) + " |"
            )
    if args.reach is not None:
        lines += [
            "",
            f"Episodes until the smoothed curve (sigma {paper_sigma(args.env):g}) first reaches "
            f"a return of {args.reach:g} (`-`: not reached in the episodes run):",
            "",
            "| variant | per run | mean (runs that reached it) | reached |",
            "| --- | --- | --- | --- |",
        ]
        for label, runs in groups.items():
            hits = [r["reach"] for r in runs]
            got = [h for h in hits if h is not None]
            mean = f"{np.mean(got):.0f}" if got else "-"
            cells = ", ".join("-" if h is None else str(h) for h in hits)
            lines.append(f"| {label} | {cells} | {mean} | {len(got)}/{len(hits)} |")
    lines += reference_lines(groups, references)
    comparisons = compare_variants(groups, args.margin)
    lines += comparison_lines(comparisons, args.margin)
    if args.decide is not None:
        for c in comparisons:  # kept in comparisons.json too
            c["verdict"] = decision(c, args.decide)
        lines += decision_lines(comparisons, args.decide)
    if args.at:
        at_episodes = [c for e in args.at for c in compare_at(groups, e, args.margin)]
        lines += at_lines(at_episodes, args.margin)
        (args.out / "comparisons_at.json").write_text(json.dumps(at_episodes, indent=2) + "\n")
    if args.secondary:
        secondary = compare_secondary(groups, args.margin)
        lines += secondary_lines(secondary, args.margin)
        (args.out / "secondary.json").write_text(json.dumps(secondary, indent=2) + "\n")
    (args.out / "compare.md").write_text("\n".join(lines) + "\n")
    table = {
        label: [{k: v for k, v in r.items() if k != "returns"} for r in runs]
        for label, runs in groups.items()
    }
    (args.out / "compare.json").write_text(json.dumps(table, indent=2) + "\n")
    (args.out / "comparisons.json").write_text(json.dumps(comparisons, indent=2) + "\n")
    plot_curves(
        args.out / f"{args.env}.png",
        {label: [r["returns"] for r in runs] for label, runs in groups.items()},
        paper_sigma(args.env),
        f"{args.env}: training return (smoothed; curves end where the shortest run ends)",
        reference=references,
    )
    print("\n".join(lines))
    return table


if __name__ == "__main__":
    main()
