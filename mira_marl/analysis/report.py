"""``mira report SWEEP_DIR``: the paper's tables and figures from a sweep's run directories.

Writes ``report.md`` with PNGs under ``figures/`` and CSVs under ``tables/``:

- convergence tables (Tables 2-3): CR and CD per variant and scenario, mean +- std over
  seeds, a 95% bootstrap confidence interval of the mean and the IQM;
- learning curves (Figures 4-5, 6a-b): Gaussian-smoothed, mean and min-max band over seeds;
- box plots of the end-of-training episode returns (Figure 6c-d);
- opponent-model loss per agent (Figures 7-8);
- the H sweep (Table 5, Figure 9): the runs of every algorithm whose runs differ in their
  rollout horizon, grouped by it;
- the ablation table (Table 4) and the wall-clock and env-step cost of every run.

CR and CD are recomputed from each run's ``episodes.csv`` (so ``sigma`` and ``last``
apply to every run alike); unfinished trials are listed and left out.

The report is a function of the sweep directory: it builds no env and runs no policy.
The random policy's reference is what the sweep stored when it finished
(``sweep.RANDOM_REFERENCE``), a non-stationarity sweep's crossplay and adaptation what
``crossplay.evaluate_sweep`` stored (``mira sweep`` runs it when the sweep ends); a
result that is not stored is one line naming the command that computes it.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
from collections import defaultdict
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mira_marl.algos.registry import Ablation
from mira_marl.analysis.stats import (
    COMPARISON_HEADER,
    MAX_EXACT_SPLITS,
    Floats,
    compare_pairs,
    comparison_cells,
    gap_closed,
    indistinguishable,
    summarize,
    welch,
)
from mira_marl.core.provenance import commit_of, provenance
from mira_marl.envs import is_factory_name
from mira_marl.experiments.keep import RUN_AGAINST_PREY
from mira_marl.experiments.sweep import (
    RANDOM_REFERENCE,
    Trial,
    is_finished,
    load_manifest,
    reference_key,
    trial_dir,
)
from mira_marl.training.build import algorithm_class
from mira_marl.training.config import ALGORITHMS
from mira_marl.training.io import (
    atomic_write_bytes,
    atomic_write_text,
    read_csv,
    regular_file_opener,
    write_csv,
)
from mira_marl.training.limits import MAX_BOOTSTRAP, check_int_range
from mira_marl.training.metrics import (
    convergence_duration,
    convergence_reward,
    late_metric_summary,
    paper_sigma,
)
from mira_marl.training.plots import YLABEL, plot_curves, save_figure

#: The settings (``SweepGroup.tag``, as ``profiles.nonstationary_settings`` names them)
#: whose runs a non-stationarity sweep evaluates further: the mixture-trained teams
#: against every prey type (crossplay), the switching-trained after a switch (adaptation).
CROSSPLAY_TAG = "mixture"
ADAPTATION_TAG = "switching"
#: Where those evaluations are stored, under the sweep directory: ``crossplay/crossplay.json``
#: and ``adaptation/adaptation.json`` with their Markdown, CSV and figure beside them.
CROSSPLAY_DIR = "crossplay"
ADAPTATION_DIR = "adaptation"


@dataclass
class RunRecord:
    trial: Trial
    run_dir: Path
    summary: dict[str, Any]
    config: dict[str, Any]
    returns: np.ndarray
    """Every training episode's return: the learners' sum, or in a competitive run (a
    learning prey) the first team's, the predators'."""
    metrics: list[dict[str, float]]
    team_returns: dict[str, np.ndarray]
    """Competitive runs: each team's return per episode (empty otherwise)."""

    @property
    def damage(self) -> str | None:
        """Why the run's returns cannot be reported (no episodes, or NaN or infinite
        returns in episodes.csv), or None for an intact run. Such a run gets no CR and
        its variant no verdict: a NaN CR used to read as "below random"."""
        if self.returns.size == 0:
            return "episodes.csv holds no episodes"
        series = {
            "return": self.returns,
            **{f"return/{k}": v for k, v in self.team_returns.items()},
        }
        for name, values in series.items():
            bad = int((~np.isfinite(values)).sum())
            if bad:
                first = int(np.flatnonzero(~np.isfinite(values))[0]) + 1
                return (
                    f"episodes.csv has {bad} non-finite {name} value(s) of {values.size} "
                    f"(first at episode row {first})"
                )
        return None

    @property
    def horizon(self) -> int | str:
        """The run's rollout horizon H, or ``"auto"``."""
        h = self.config.get("mira", {}).get("rollout_horizon", 0)
        return h if h == "auto" else int(h)

    @property
    def seeds_in_process(self) -> int:
        """How many seeds trained in this run's process (a seed-batched run's members share
        its wall time; their config.json's provenance names the batch's seeds)."""
        batch = self.config.get("provenance", {}).get("seed_batch") or {}
        return max(len(batch.get("seeds", [])), 1)

    @property
    def gridded(self) -> bool:
        return self.trial.label != self.trial.algo


#: The reference of a setting without a stored measurement: no verdict, no dashed line.
NO_REFERENCE = {"mean": math.nan, "std": math.nan, "cr_se": math.nan, "episodes": 0}


@dataclass(frozen=True)
class StoredReferences:
    """The uniform random policy's return in each setting, as the sweep stored it when it
    finished (``sweep.store_random_reference``); the report measures nothing itself."""

    episodes: int | None
    """Episodes per setting; None where the sweep directory holds no stored reference."""
    by_key: Mapping[str, Mapping[str, float]]
    """``sweep.reference_key`` of a setting -> its mean, std, cr_se and episodes."""
    not_measured: frozenset[str]
    """``MODULE:FACTORY`` envs the sweep was not allowed to build."""

    @classmethod
    def load(cls, sweep_dir: Path) -> StoredReferences:
        path = Path(sweep_dir) / RANDOM_REFERENCE
        if not path.exists():  # a directory from before the file existed, or not finished
            return cls(None, {}, frozenset())
        data = read_json_object(path)
        try:
            by_key = {
                reference_key(e["setting"]): {
                    **{k: float(e[k]) for k in ("mean", "std", "cr_se")},
                    "episodes": int(e["episodes"]),
                }
                for e in data["settings"]
            }
            return cls(int(data["episodes"]), by_key, frozenset(data.get("not_measured", ())))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(
                f"{path}: not a stored random reference ({exc!r}); `mira sweep --resume "
                f"{shlex.quote(str(sweep_dir))}` stores it again"
            ) from None

    def of(self, run: RunRecord) -> dict[str, float]:
        """The reference of ``run``'s setting (NaN, no verdict, where none is stored)."""
        return dict(self.by_key.get(reference_key(run.config), NO_REFERENCE))


def read_stored(sweep_dir: Path, name: str) -> dict[str, Any] | None:
    """A stored evaluation, ``SWEEP_DIR/<name>/<name>.json`` (``CROSSPLAY_DIR``,
    ``ADAPTATION_DIR``), or None where there is none."""
    path = Path(sweep_dir) / name / f"{name}.json"
    return read_json_object(path) if path.exists() else None


def tag_teams(runs: Sequence[RunRecord], tag: str) -> list[tuple[str, list[RunRecord]]]:
    """The runs of the setting ``tag`` as teams: one per algorithm, in the order the
    algorithms first appear among the sweep's tagged runs; each team's runs are its seeds."""
    tagged = [r for r in runs if r.trial.tag]
    algos = dict.fromkeys(r.trial.algo for r in tagged)
    teams = [(a, [r for r in tagged if r.trial.tag == tag and r.trial.algo == a]) for a in algos]
    return [(a, group) for a, group in teams if group]


def team_trials(teams: Sequence[tuple[str, Sequence[RunRecord]]]) -> dict[str, list[str]]:
    """Team -> its runs' trial names: what a stored evaluation records it was made from."""
    return {label: [r.trial.name for r in group] for label, group in teams}


def interval_text(mean: float, lo: float, hi: float) -> str:
    """``"9.1 [0.2, 18.1]"``: a mean and its 95% CI (the mean alone where there is none;
    ``n/a`` where there is no mean: a cell that could not be played)."""
    if math.isnan(mean):
        return "n/a"
    if math.isnan(lo):
        return f"{mean:.1f}"
    return f"{mean:.1f} [{lo:.1f}, {hi:.1f}]"


#: Fewer seeds than this: confidence intervals are flagged as unreliable.
MIN_SEEDS_FOR_CI = 3
CI_FLAG = " (n<3)"


def _ci_cell(c: dict[str, float], digits: int = 1) -> str:
    cell = f"[{_fmt(c['ci_low'], digits)}, {_fmt(c['ci_high'], digits)}]"
    return cell + (CI_FLAG if c["n"] < MIN_SEEDS_FOR_CI else "")


def vs_random(crs: Floats, ref: dict[str, float]) -> str:
    """ "random" when the CRs cannot be told from the random policy's (the difference of
    the means is within 1.96 standard errors: the seeds' spread plus the random CR's own
    spread over a 100-episode window), else "above" or "below"."""
    if not crs or not math.isfinite(ref["mean"]):  # no reference measured: no verdict
        return "-"
    return indistinguishable(crs, ref["mean"], ref["cr_se"])


def load_runs(sweep_dir: Path) -> tuple[list[RunRecord], list[str]]:
    """Finished runs of a sweep, and the names of the trials that are not finished."""
    _, trials = load_manifest(sweep_dir)
    runs, missing = [], []
    for t in trials:
        d = trial_dir(sweep_dir, t)
        if not is_finished(d):
            missing.append(t.name)
            continue
        episodes = read_csv(d / "episodes.csv")
        summary = read_json_object(d / "summary.json")
        team_names = summary.get("teams", {})
        if not isinstance(team_names, dict):
            raise ValueError(
                f"{d / 'summary.json'}: 'teams' holds a JSON {_json_kind(team_names)} where "
                "an object of team name -> results is expected"
            )
        teams = {
            name: _column(episodes, f"return/{name}", d / "episodes.csv") for name in team_names
        }
        returns = (
            next(iter(teams.values())) if teams else _column(episodes, "return", d / "episodes.csv")
        )
        runs.append(
            RunRecord(
                t,
                d,
                summary,
                read_json_object(d / "config.json"),
                returns,
                read_csv(d / "metrics.csv") if (d / "metrics.csv").exists() else [],
                teams,
            )
        )
    return runs, missing


def _json_kind(value: Any) -> str:
    return {list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(value), "number" if isinstance(value, (int, float)) else type(value).__name__
    )


def read_json_object(path: Path) -> dict[str, Any]:
    """A JSON object of a sweep directory (a run's summary.json or config.json, a stored
    result) as a dict. Text that is not UTF-8 or not JSON, or JSON that is not an object
    (a list, say), is one line naming the file."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not UTF-8 text (byte {exc.start}); the file is damaged"
        ) from None
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: holds a JSON {_json_kind(data)} where an object is expected")
    return data


def _column(rows: list[dict[str, float]], key: str, path: Path) -> np.ndarray:
    """Column ``key`` of a table read by ``read_csv``; a table without it is one line."""
    if rows and key not in rows[0]:
        raise ValueError(f"{path}: no column {key!r} (columns: {', '.join(rows[0])})")
    return np.array([r[key] for r in rows], dtype=np.float64)


def _summary_number(run: RunRecord, key: str) -> float:
    """A number summary.json must hold (the report's per-run table reads it)."""
    value = run.summary.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{run.run_dir / 'summary.json'}: {key!r} must be a number, got {value!r}")
    return float(value)


def process_seconds(summary: Mapping[str, Any], seeds_in_process: int) -> float:
    """A run's cost in process seconds. A seed batch's wall time is its seeds' together, so
    each member's share is the process's time over its seeds (an ordinary run: all of it).
    summary.json counts that share stretch by stretch (``process_time_s``: a member resumed
    alone pays its own time from then on); a run without the count (written before it
    existed, or resumed from such a checkpoint) is charged its wall time over the seeds
    that its config.json names."""
    if summary.get("process_time_s") is not None:
        return float(summary["process_time_s"])
    return float(summary["wall_time_s"]) / max(seeds_in_process, 1)


def _group(runs: Sequence[RunRecord], key) -> dict[Any, list[RunRecord]]:
    out: dict[Any, list[RunRecord]] = defaultdict(list)
    for r in runs:
        out[key(r)].append(r)
    return dict(out)


def _fmt(x: float, digits: int = 1) -> str:
    return "nan" if x != x else f"{x:.{digits}f}"


def _boxplot(path: Path, data: dict[str, np.ndarray], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(data) + 2), 4), dpi=120)
    ax.boxplot(list(data.values()), tick_labels=list(data), showmeans=True)
    ax.set_ylabel(YLABEL)
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right")
    save_figure(fig, path)


def _lines(path: Path, series: dict[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    for label, (x, y) in series.items():
        ax.plot(x, y, linewidth=1.6, label=label)
    ax.set_xlabel("episode")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, path)


def horizon_intervals(run: RunRecord, intervals: int = 5) -> list[dict[str, Any]]:
    """A self-adjusted run's H trace in ``intervals`` equal spans of its episodes: per span
    ``[lo, hi)`` (the last also holds the final row), every agent's mean H over the span's
    metrics rows (``h_mean/<agent>``) and the smallest H logged there (``h_min/<agent>``),
    and the mean 1-step and longest-k open-loop errors (``model/k_step_error/k``, the mean
    over agents; ``error_1``, ``error_longest``, with ``longest_k``). Spans without rows
    are left out."""
    keys = sorted({k for row in run.metrics for k in row if k.startswith("model/horizon/")})
    err_keys = {k for row in run.metrics for k in row if k.startswith("model/k_step_error/")}
    longest = max((int(k.rsplit("/", 1)[-1]) for k in err_keys), default=0)
    total = int(run.summary.get("episodes") or max(r["episodes"] for r in run.metrics))
    bounds = [round(i * total / intervals) for i in range(intervals + 1)]

    def mean_min(rows: list[dict[str, float]], key: str) -> tuple[float, float]:
        v = [r[key] for r in rows if not math.isnan(r.get(key, math.nan))]
        return (float(np.mean(v)), float(min(v))) if v else (math.nan, math.nan)

    spans = []
    for i in range(intervals):
        lo, hi = bounds[i], bounds[i + 1]
        last = i == intervals - 1
        rows = [
            r for r in run.metrics if lo <= r["episodes"] < hi or (last and r["episodes"] == hi)
        ]
        hs = {k.rsplit("/", 1)[-1]: mean_min(rows, k) for k in keys}
        if all(math.isnan(m) for m, _ in hs.values()):
            continue
        span: dict[str, Any] = {"lo": lo, "hi": hi}
        span |= {f"h_mean/{a}": m for a, (m, _) in hs.items()}
        span |= {f"h_min/{a}": n for a, (_, n) in hs.items()}
        span["error_1"] = mean_min(rows, "model/k_step_error/1")[0]
        span["error_longest"] = mean_min(rows, f"model/k_step_error/{longest}")[0]
        span["longest_k"] = longest
        spans.append(span)
    return spans


def _h_cell(span: dict[str, Any], agents: list[str]) -> str:
    """``"10, 9.47, 8.71 (10, 8, 7)"``: the agents' mean H over a span, the smallest after."""
    means = ", ".join(f"{span['h_mean/' + a]:.3g}" for a in agents)
    mins = ", ".join(f"{span['h_min/' + a]:.0f}" for a in agents)
    return f"{means} ({mins})"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


@dataclass(frozen=True)
class ReportOptions:
    """How the report reads the runs (``mira report``'s flags)."""

    sigma: float = 0.0
    """Gaussian smoothing of the curves in episodes (0: the paper's per scenario)."""
    last: int = 100
    """Episodes at the end of training that CR and the box plots use."""
    bootstrap: int = 10_000
    margin: float = 15.0
    """The equivalence margin (CR units) of the pairwise comparisons' TOST."""

    def __post_init__(self) -> None:
        if self.sigma < 0:
            raise ValueError(f"sigma must be >= 0 (0: the paper's per scenario), got {self.sigma}")
        if self.last < 1:
            raise ValueError(f"last must be >= 1, got {self.last}")
        check_int_range("bootstrap", self.bootstrap, 1, MAX_BOOTSTRAP)
        if not (math.isfinite(self.margin) and self.margin > 0):
            raise ValueError(f"margin must be a finite number > 0 (CR units), got {self.margin}")

    def sigma_of(self, env: str) -> float:
        return self.sigma or paper_sigma(env)


@dataclass(frozen=True)
class SweepData:
    """Everything a report reads from a sweep directory, loaded once."""

    sweep_dir: Path
    runs: list[RunRecord]
    """The finished runs whose returns can be reported, in the sweep's order."""
    damaged: list[RunRecord]
    missing: list[str]
    """The unfinished trials' names."""
    references: StoredReferences
    crossplay: dict[str, Any] | None
    adaptation: dict[str, Any] | None


def load_sweep(sweep_dir: Path) -> SweepData:
    """A sweep directory's runs and stored results; a malformed file is one line naming
    it, before any work."""
    sweep_dir = Path(sweep_dir)
    runs, missing = load_runs(sweep_dir)
    for r in runs:
        for key in ("episodes", "env_steps", "wall_time_s"):
            _summary_number(r, key)
    damaged = [r for r in runs if r.damage]
    runs = [r for r in runs if not r.damage]
    if not runs:
        if damaged:
            raise ValueError(
                f"{sweep_dir} has no intact finished trial to report on; damaged: "
                + "; ".join(f"{r.trial.name}: {r.damage}" for r in damaged)
            )
        raise ValueError(f"{sweep_dir} has no finished trials to report on")
    tags = {r.trial.tag for r in runs}
    return SweepData(
        sweep_dir,
        runs,
        damaged,
        missing,
        StoredReferences.load(sweep_dir),
        read_stored(sweep_dir, CROSSPLAY_DIR) if CROSSPLAY_TAG in tags else None,
        read_stored(sweep_dir, ADAPTATION_DIR) if ADAPTATION_TAG in tags else None,
    )


@dataclass
class Report:
    """A report being written: the sweep's data and the options, each run's numbers
    (its row of ``tables/runs.csv``), and the rows the sections add to the other tables."""

    data: SweepData
    opts: ReportOptions
    out: Path
    numbers: dict[str, dict[str, Any]]
    """Trial name -> its CR, CD, cost (``run_rows``)."""
    tables: dict[str, list[dict[str, Any]]] = field(default_factory=lambda: defaultdict(list))

    def of(self, r: RunRecord) -> dict[str, Any]:
        return self.numbers[r.trial.name]

    def add_rows(self, table: str, rows: Sequence[dict[str, Any]]) -> None:
        """Rows of ``tables/<table>.csv`` (a table no section adds to is not written)."""
        if rows:
            self.tables[table] += rows

    def figure(self, name: str) -> Path:
        return self.out / "figures" / name


def build_report(
    sweep_dir: Path,
    *,
    out: Path | None = None,
    sigma: float = 0.0,
    last: int = 100,
    bootstrap: int = 10_000,
    margin: float = 15.0,
) -> Path:
    """Write the report of ``sweep_dir`` into ``out`` (default ``SWEEP_DIR/report``);
    returns the path of ``report.md``. It reads the sweep directory only: the random
    policy's reference and a non-stationarity sweep's crossplay and adaptation are the
    ones stored there, and a result that is not is one line naming the command that
    computes it. ``margin``: the equivalence margin (CR units) of the pairwise
    comparisons' TOST. Runs whose episodes.csv is empty or holds non-finite returns are
    left out of every statistic and listed as damaged; their variants get no verdict."""
    opts = ReportOptions(sigma, last, bootstrap, margin)
    data = load_sweep(Path(sweep_dir))
    out = Path(out) if out is not None else data.sweep_dir / "report"
    (out / "figures").mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    rows = run_rows(data.runs, opts)
    write_csv(out / "tables" / "runs.csv", rows)
    rep = Report(data, opts, out, {row["trial"]: row for row in rows})
    md = intro_section(rep) + damaged_section(data.damaged) + budget_section(rep)
    for env in dict.fromkeys(r.trial.env for r in data.runs):
        md += env_section(rep, env)
    md += ablation_section(rep) + cost_section(rep)
    md += nonstationary_section(rep) + baseline_gap_section(rep) + prey_type_probe_section(rep)
    md += crossplay_section(rep) + adaptation_section(rep)
    md += reference_note_section(rep) + unfinished_section(data.missing)
    md += provenance_lines(data.runs)
    for name, table in rep.tables.items():
        write_csv(out / "tables" / f"{name}.csv", table)
    path = out / "report.md"
    atomic_write_text(path, "\n".join(md))
    return path


def run_rows(runs: Sequence[RunRecord], opts: ReportOptions) -> list[dict[str, Any]]:
    """Each run's row of ``tables/runs.csv``: its CR and CD (recomputed from episodes.csv
    with ``opts``), final evaluation and cost."""
    rows = []
    for r in runs:
        s = r.summary
        rows.append(
            {
                "trial": r.trial.name,
                "env": r.trial.env,
                "variant": r.trial.label,
                "seed": r.trial.seed,
                "episodes": int(s["episodes"]),
                "env_steps": int(s["env_steps"]),
                "updates": int(s.get("updates", 0)),
                "wall_time_s": float(s["wall_time_s"]),
                "env_steps_per_s": float(s["env_steps"]) / max(float(s["wall_time_s"]), 1e-9),
                "seeds_in_process": r.seeds_in_process,
                "process_s": process_seconds(s, r.seeds_in_process),
                "cr": convergence_reward(r.returns, opts.last),
                "cd": convergence_duration(
                    r.returns, sigma=opts.sigma_of(r.trial.env), window=opts.last
                ),
                # In a competitive run, the predators' (first team's) return, as the CR.
                "final_eval_return": float(
                    next(iter(s["teams"].values())).get("final_eval_return", float("nan"))
                    if s.get("teams")
                    else s.get("final_eval_return", float("nan"))
                ),
            }
        )
    return rows


# --------------------------------------------------------------------------- sections
def intro_section(rep: Report) -> list[str]:
    """The title and what the numbers are."""
    data, sigma, last = rep.data, rep.opts.sigma, rep.opts.last
    episodes = sorted({int(r.summary["episodes"]) for r in data.runs})
    return [
        f"# Sweep report: {data.sweep_dir.name}",
        "",
        f"{len(data.runs)} finished runs ({len(data.missing)} unfinished"
        + (f", {len(data.damaged)} damaged" if data.damaged else "")
        + f" left out); training episodes per run: "
        f"{', '.join(map(str, episodes))}. CR: mean return of the last {last} training episodes; "
        f"CD: episodes until the Gaussian-smoothed curve stays within +-2.5% of CR "
        f"(sigma {f'{sigma:g}' if sigma else '35 predator_prey, 15 otherwise'}). "
        "Statistics are over seeds: mean +- std, a 95% percentile-bootstrap interval of the "
        "mean, and the interquartile mean (IQM). A run whose CD equals its length never "
        "settled; the CD column counts the seeds that did.",
        "",
    ]


def budget_section(rep: Report) -> list[str]:
    """A warning where the runs train for less than the paper's budget."""
    episodes = sorted({int(r.summary["episodes"]) for r in rep.data.runs})
    if min(episodes) >= 40_000:
        return []
    return [
        f"**Reduced budget**: the paper trains 4-5x10^4 episodes per run; these runs have "
        f"{', '.join(map(str, episodes))}. Compare trends, not values, with the paper's tables.",
        "",
    ]


def env_section(rep: Report, env: str) -> list[str]:
    """One scenario: its convergence table, teams and comparisons, the information in z and
    the H tables, then its figures."""
    runs = [r for r in rep.data.runs if r.trial.env == env]
    refs = setting_references(rep, runs)
    md = [f"## {env}", "", "### Convergence (Tables 2-3)", ""]
    md += convergence_section(rep, env, runs, refs)
    # Competitive runs: every team's CR, as the CR column holds only the first team's.
    team_lines, team_table = teams_section(runs, rep.opts.last, rep.opts.bootstrap)
    md += team_lines
    rep.add_rows("teams", [{"env": env, **row} for row in team_table])
    arms = {label: [rep.of(r)["cr"] for r in group] for label, group in _by_label(runs).items()}
    hurt = {x.trial.label for x in rep.data.damaged if x.trial.env == env}
    lines, table = comparison_section(arms, rep.opts.margin, left_out=hurt)
    md += lines
    rep.add_rows("comparisons", [{"env": env, **row} for row in table])
    # A reference not stored (or not measured: an untrusted factory env) draws no line.
    default_ref = {k: v["mean"] for k, v in refs.items() if math.isfinite(v["mean"])}
    figs = curve_figures(rep, env, runs, default_ref) + opponent_loss_figure(rep, env, runs)
    lines, more = z_probe_section(rep, env, runs)
    md, figs = md + lines, figs + more
    for algo in horizon_algorithms(runs):
        by_h = _group([r for r in runs if r.trial.algo == algo and not r.trial.tag], _horizon)
        lines, more = h_sweep_section(rep, env, algo, by_h, default_ref)
        md, figs = md + lines, figs + more
        lines, more = h_auto_section(rep, env, algo, by_h.get("auto", []))
        md, figs = md + lines, figs + more
    for title, p in figs:
        md += [f"### {title}", "", f"![{title}](figures/{p.name})", ""]
    return md


def setting_references(rep: Report, runs: Sequence[RunRecord]) -> dict[str, dict[str, float]]:
    """Setting name (``random policy``, ``random policy @<tag>``) -> the stored random
    reference there, as each variant's first run reads it."""
    refs: dict[str, dict[str, float]] = {}
    for group in _by_label(runs).values():
        tag = group[0].trial.tag
        refs[f"random policy @{tag}" if tag else "random policy"] = rep.data.references.of(group[0])
    return refs


#: The header of the convergence table.
CONVERGENCE_HEADER = (
    "variant",
    "seeds",
    "CR mean +- std",
    "CR 95% CI",
    "CR IQM",
    "CD mean +- std",
    "CD 95% CI",
    "final eval",
    "vs random",
)


def convergence_section(
    rep: Report, env: str, runs: Sequence[RunRecord], refs: Mapping[str, Mapping[str, float]]
) -> list[str]:
    """Tables 2-3 for one scenario: each variant's CR, CD and final evaluation over seeds
    with its verdict against the random policy, then a row per setting's random policy."""
    rows = []
    damaged = [x for x in rep.data.damaged if x.trial.env == env]
    for label, group in _by_label(runs).items():
        # A damaged seed of the variant leaves it without a verdict: the intact seeds
        # alone would be a selection.
        hurt = [x for x in damaged if x.trial.label == label]
        rows.append(_convergence_row(rep, env, label, group, len(hurt)))
    intact = {r.trial.label for r in runs}
    for label in dict.fromkeys(x.trial.label for x in damaged):
        if label not in intact:  # every seed of the variant damaged: a row that says so
            n = sum(x.trial.label == label for x in damaged)
            rows.append([label, f"0 (+{n} damaged)", *["-"] * 6, NO_VERDICT])
            rep.add_rows(
                "convergence", [{"env": env, "variant": label, "seeds": 0, "vs_random": NO_VERDICT}]
            )
    for name, ref in refs.items():
        cr = f"{_fmt(ref['mean'])} +- {_fmt(ref['cr_se'])}"
        rows.append(
            [name, "-", cr, "-", "-", "-", "-", f"{_fmt(ref['mean'])} +- {_fmt(ref['std'])}", "-"]
        )
    episodes = rep.data.references.episodes
    measured = (
        f"uniform random actions, {episodes} episodes"
        if episodes is not None
        else "uniform random actions, not measured for this sweep (below)"
    )
    return [
        *_md_table(CONVERGENCE_HEADER, rows),
        "",
        f"Random policy: {measured}; its CR "
        "row gives the mean and the standard error of a 100-episode mean, its eval "
        "column the per-episode std. **= random**: the variant's CR cannot be told from "
        "the random policy's (difference of means within 1.96 standard errors, seeds' "
        f"spread and the random CR's together). `{CI_FLAG.strip()}`: fewer than "
        f"{MIN_SEEDS_FOR_CI} seeds, the interval is not reliable.",
        "",
    ]


def _convergence_row(
    rep: Report, env: str, label: str, group: Sequence[RunRecord], hurt: int
) -> list[str]:
    """One variant's cells of the convergence table (its CSV row goes to the table)."""
    crs = [rep.of(r)["cr"] for r in group]
    cds = [rep.of(r)["cd"] for r in group]
    evals = [rep.of(r)["final_eval_return"] for r in group]
    boot = rep.opts.bootstrap
    c, d, e = summarize(crs, boot), summarize(cds, boot), summarize(evals, boot)
    ref = rep.data.references.of(group[0])
    verdict = NO_VERDICT if hurt else vs_random(crs, ref)
    rep.add_rows(
        "convergence",
        [
            {
                "env": env,
                "variant": label,
                "seeds": c["n"],
                **{f"cr_{k}": v for k, v in c.items() if k != "n"},
                **{f"cd_{k}": v for k, v in d.items() if k != "n"},
                "eval_mean": e["mean"],
                "eval_std": e["std"],
                "random_cr": ref["mean"],
                "vs_random": verdict,
            }
        ],
    )
    return [
        label,
        str(c["n"]) + (f" (+{hurt} damaged)" if hurt else ""),
        f"{_fmt(c['mean'])} +- {_fmt(c['std'])}",
        _ci_cell(c),
        _fmt(c["iqm"]),
        f"{_fmt(d['mean'], 0)} +- {_fmt(d['std'], 0)} ({_settled(group, cds)})",
        _ci_cell(d, 0),
        f"{_fmt(e['mean'])} +- {_fmt(e['std'])}",
        "**= random**" if verdict == "random" else verdict,
    ]


def curve_figures(
    rep: Report, env: str, runs: Sequence[RunRecord], reference: Mapping[str, float]
) -> list[tuple[str, Path]]:
    """Figures 4-5 (every ungridded variant but the ablations-only presets), 6a-b (the
    ablation presets) and 6c-d (box plots of the last training episodes)."""
    plain = [r for r in runs if not r.gridded]
    sigma, last = rep.opts.sigma_of(env), rep.opts.last
    rows = ablation_rows()
    only = {name for name, row in rows.items() if row.ablation_only}
    comparison = _by_label([r for r in plain if r.trial.algo not in only])
    ablation = _by_label([r for r in plain if r.trial.algo in rows])
    figs = []
    if comparison:
        p = rep.figure(f"curves_{env}.png")
        curves = {k: [r.returns for r in v] for k, v in comparison.items()}
        title = f"{env}: learning curves (band: min-max over seeds)"
        plot_curves(p, curves, sigma, title, reference=reference)
        figs.append(("Learning curves (Figures 4-5)", p))
    if len(ablation) > 1:
        p = rep.figure(f"ablation_curves_{env}.png")
        curves = {k: [r.returns for r in v] for k, v in ablation.items()}
        title = f"{env}: ablations (band: min-max over seeds)"
        plot_curves(p, curves, sigma, title, reference=reference)
        figs.append(("Ablations (Figure 6a-b)", p))
    if plain:
        p = rep.figure(f"box_{env}.png")
        data = {
            k: np.concatenate([r.returns[-last:] for r in v]) for k, v in _by_label(plain).items()
        }
        _boxplot(p, data, f"{env}: returns of the last {last} training episodes, all seeds")
        figs.append(("End-of-training returns (Figure 6c-d)", p))
    return figs


def opponent_loss_figure(
    rep: Report, env: str, runs: Sequence[RunRecord]
) -> list[tuple[str, Path]]:
    """Figures 7-8: the opponent models' loss per agent, mean over one variant's seeds:
    the first ungridded variant of an algorithm without a preset (the method itself, not
    one of its ablations) that logs the loss, else the first variant that does."""
    opp = [r for r in runs if any(k.startswith("losses/opponent/") for k in _keys(r))]
    if not opp:
        return []
    chosen = [r for r in opp if not r.gridded and not _is_preset(r.trial.algo)] or opp
    label = chosen[0].trial.label
    chosen = [r for r in chosen if r.trial.label == label]
    series = {}
    for key in sorted(k for k in _keys(chosen[0]) if k.startswith("losses/opponent/")):
        x, y = _mean_metric(chosen, key)
        if x.size:
            series[key.rsplit("/", 1)[-1]] = (x, y)
    if not series:
        return []
    p = rep.figure(f"opponent_loss_{env}.png")
    title = f"{env}: opponent models of {label}, mean over {len(chosen)} seeds"
    _lines(p, series, "opponent-model loss (NLL - rho * entropy)", title)
    return [("Opponent-model loss per agent (Figures 7-8)", p)]


def z_probe_section(
    rep: Report, env: str, runs: Sequence[RunRecord]
) -> tuple[list[str], list[tuple[str, Path]]]:
    """The information in z (MIRA's latent probe) per variant, and its figure."""
    probed = [r for r in runs if "z/probe_gain" in _keys(r)]
    if not probed:
        return [], []
    md = [
        "### Information in z",
        "",
        "Per run: mean of `z/probe_gain` (held-out R^2 of a regressor on (o_i, z) minus "
        "on o_i alone; docs/mira.md) over the probes of the second half of training; "
        "per variant: mean +- std over seeds and a 95% bootstrap CI of that mean.",
        "",
    ]
    rows, series = [], {}
    targets = sorted(k for k in _keys(probed[0]) if k.startswith("z/probe_gain/"))
    for label, group in _by_label(probed).items():
        cells = [label, str(len(group))]
        for key in ("z/probe_gain", *targets, "z/critic_sensitivity"):
            per_run = [late_metric_summary(r.metrics, key) for r in group]
            vals = [p["mean"] for p in per_run if p is not None]
            c = summarize(vals, rep.opts.bootstrap)
            cells.append(
                f"{c['mean']:.3f} +- {c['std']:.3f} [{c['ci_low']:.3f}, {c['ci_high']:.3f}]"
                if vals
                else "-"
            )
        rows.append(cells)
        x, y = _mean_metric(group, "z/probe_gain")
        if x.size:
            series[label] = (x, y)
    header = ["variant", "seeds", "z/probe_gain"]
    header += [k.removeprefix("z/probe_gain/") for k in targets] + ["critic sensitivity"]
    md += [*_md_table(header, rows), ""]
    if not series:
        return md, []
    p = rep.figure(f"z_probe_gain_{env}.png")
    _lines(p, series, "z/probe_gain (held-out R^2 gain)", f"{env}: information in z")
    return md, [("Information in z beyond o_i (probe gain)", p)]


def horizon_algorithms(runs: Sequence[RunRecord]) -> list[str]:
    """The algorithms whose rollout horizon H the scenario's tables group: each whose
    untagged runs differ in H (config.json's ``mira.rollout_horizon``; an algorithm that
    does not read it has the default in every run) or adjust it themselves (``auto``).
    Those whose H is the imagined rollout's (``mira.encoder_input=imagined``, Table 5's H)
    come first; under the history input H is the length of the past window."""
    by_algo = _group([r for r in runs if not r.trial.tag], lambda r: r.trial.algo)
    swept = [
        algo
        for algo, group in by_algo.items()
        if len({r.horizon for r in group}) > 1 or any(r.horizon == "auto" for r in group)
    ]
    return sorted(swept, key=lambda algo: _encoder_input(by_algo[algo][0]) != "imagined")


def h_sweep_section(
    rep: Report,
    env: str,
    algo: str,
    by_h: Mapping[int | str, Sequence[RunRecord]],
    reference: Mapping[str, float],
) -> tuple[list[str], list[tuple[str, Path]]]:
    """Table 5 and Figure 9 for one algorithm: its runs per H (``auto`` last) with CR, CD
    and cost, and their curves beside those of the algorithm it builds on."""
    if len(by_h) < 2:
        return [], []
    damaged = [x for x in rep.data.damaged if x.trial.env == env and x.trial.algo == algo]
    rows, curves = [], {}
    for h in sorted(by_h, key=lambda h: (isinstance(h, str), h if isinstance(h, int) else 0)):
        group = by_h[h]
        crs = [rep.of(r)["cr"] for r in group]
        cds = [rep.of(r)["cd"] for r in group]
        c, d = summarize(crs, rep.opts.bootstrap), summarize(cds, rep.opts.bootstrap)
        verdict = vs_random(crs, rep.data.references.of(group[0]))
        if any(not x.trial.tag and x.horizon == h for x in damaged):
            verdict = NO_VERDICT  # as in the convergence table
        rows.append(
            [
                str(h),
                str(c["n"]),
                f"{_fmt(c['mean'])} +- {_fmt(c['std'])}",
                f"[{_fmt(c['ci_low'])}, {_fmt(c['ci_high'])}]",
                f"{_fmt(d['mean'], 0)} +- {_fmt(d['std'], 0)} ({_settled(group, cds)})",
                f"{np.mean([rep.of(r)['process_s'] for r in group]):.0f}",
                "**= random**" if verdict == "random" else verdict,
            ]
        )
        row = {"env": env, "variant": f"{algo} H={h} (H sweep)", "seeds": c["n"]}
        row |= {f"cr_{k}": v for k, v in c.items() if k != "n"}
        row |= {f"cd_{k}": v for k, v in d.items() if k != "n"}
        rep.add_rows("convergence", [{**row, "eval_mean": math.nan, "eval_std": math.nan}])
        curves[f"{algo} H={h}"] = [r.returns for r in group]
    bases = _base_algorithms(algo)
    base = [
        r for r in rep.data.runs if r.trial.env == env and not r.gridded and r.trial.algo in bases
    ]
    if base:
        curves[base[0].trial.label] = [r.returns for r in base]
    header = ["H", "seeds", "CR mean +- std", "CR 95% CI", "CD mean +- std"]
    header += ["process s per run", "vs random"]
    md = [f"### Rollout horizon H of {algo} (Table 5)", "", *_md_table(header, rows), ""]
    p = rep.figure(f"h_sweep_{algo}_{env}.png")
    title = f"{env}: {algo} for several rollout horizons H"
    plot_curves(p, curves, rep.opts.sigma_of(env), title, reference=reference)
    return md, [(f"Rollout horizon of {algo} (Figure 9)", p)]


def h_auto_section(
    rep: Report, env: str, algo: str, auto: Sequence[RunRecord]
) -> tuple[list[str], list[tuple[str, Path]]]:
    """The self-adjusted H of every ``auto`` run of one algorithm: each agent's choice over
    training (the figure) and per fifth of its episodes (a table per run)."""
    if not auto:
        return [], []
    md = [f"### Self-adjusted rollout horizon of {algo}", ""]
    trace = {}
    for r in auto:
        for key in sorted(k for k in _keys(r) if k.startswith("model/horizon/")):
            x, y = _mean_metric([r], key)
            if x.size:
                trace[f"{r.trial.name} {key.rsplit('/', 1)[-1]}"] = (x, y)
        spans = horizon_intervals(r)
        if not spans:
            continue
        agents = [k.removeprefix("h_mean/") for k in spans[0] if k.startswith("h_mean/")]
        longest = spans[0]["longest_k"]
        md += [
            f"Self-adjusted H of `{r.trial.name}` per fifth of its episodes: each "
            f"agent's mean H over the span ({', '.join(agents)}), the smallest in "
            "brackets, and the mean open-loop error relative to the observations' "
            f"variance (mean over agents) at 1 and {longest} steps:",
            "",
        ]
        rows = [
            [f"{sp['lo']:,}-{sp['hi']:,}", _h_cell(sp, agents), f"{sp['error_1']:.4f}",
             f"{sp['error_longest']:.3f}"]
            for sp in spans
        ]  # fmt: skip
        header = ["episodes", "H per agent (min)", "1-step error", f"{longest}-step error"]
        md += [*_md_table(header, rows), ""]
        rep.add_rows("h_auto", [{"trial": r.trial.name, **sp} for sp in spans])
    if not trace:
        return md, []
    p = rep.figure(f"h_auto_{algo}_{env}.png")
    _lines(p, trace, "H chosen (rollout_horizon=auto)", f"{env}: self-adjusted H per agent")
    return md, [(f"Self-adjusted H per agent of {algo}", p)]


def _encoder_input(run: RunRecord) -> str:
    return str(run.config.get("mira", {}).get("encoder_input", "history"))


def _is_preset(algo: str) -> bool:
    """Whether ``algo`` is a preset of another algorithm's settings (or not registered)."""
    return algo not in ALGORITHMS or bool(ALGORITHMS[algo].preset)


def _base_algorithms(algo: str) -> set[str]:
    """The registered names (presets left out) of the algorithm that ``algo``'s class
    builds on: for MIRA and its presets, masac and mira-w (MASAC)."""
    if algo not in ALGORITHMS:
        return set()
    parent = algorithm_class(algo).__mro__[1]
    return {
        name
        for name, entry in ALGORITHMS.items()
        if not entry.preset and algorithm_class(name) is parent
    }


def ablation_rows() -> dict[str, Ablation]:
    """The algorithms registered with a row of the ablation table (Table 4), in the
    table's order (``Ablation.order``; equal orders in the order of registration)."""
    declared = [(e.name, e.ablation) for e in ALGORITHMS.values() if e.ablation is not None]
    return dict(sorted(declared, key=lambda row: row[1].order))


def ablation_section(rep: Report) -> list[str]:
    """Table 4: what each of the paper's ablation presets keeps, with its CR per scenario."""
    runs = rep.data.runs
    table = ablation_rows()
    present = [a for a in table if any(r.trial.label == a for r in runs)]
    if len(present) < 2:
        return []
    envs = sorted({r.trial.env for r in runs})
    rows = []
    for a in present:
        row = table[a]
        wm, latent, beta = "yes" if row.world_model else "no", row.latent, row.kl
        if beta == "beta":
            cfg = next(r for r in runs if r.trial.label == a).config
            beta = str(cfg.get(ALGORITHMS[a].config_field, {}).get("beta", "?"))
        cells = []
        for env in envs:
            crs = [rep.of(r)["cr"] for r in runs if r.trial.label == a and r.trial.env == env]
            c = summarize(crs, rep.opts.bootstrap) if crs else None
            cells.append(f"{_fmt(c['mean'])} +- {_fmt(c['std'])}" if c else "-")
        rows.append([a, wm, latent.replace("|", "\\|"), beta, *cells])
    header = ["preset", "world model", "latent z", "KL weight", *[f"CR {e}" for e in envs]]
    return ["## Ablations (Table 4)", "", *_md_table(header, rows), ""]


def cost_section(rep: Report) -> list[str]:
    """Wall time, env steps and process seconds per variant, and the total."""
    md = [
        "## Cost",
        "",
        "Mean over seeds of each variant's runs (all runs: `tables/runs.csv`). Seeds trained "
        "in one process (`--batch-seeds`) share its wall time: a run's process seconds are "
        "that time over the seeds in its process (an ordinary run's: its wall time; a batch "
        "member resumed alone pays its own time from then on), and env steps per process "
        "second are what the run cost.",
        "",
    ]
    rows = []
    for (env, label), group in _group(
        rep.data.runs, lambda r: (r.trial.env, r.trial.label)
    ).items():
        g = [rep.of(r) for r in group]
        rows.append(
            [
                env,
                label,
                str(len(g)),
                f"{np.mean([x['episodes'] for x in g]):.0f}",
                f"{np.mean([x['env_steps'] for x in g]):.0f}",
                f"{np.mean([x['wall_time_s'] for x in g]):.0f}",
                "/".join(str(n) for n in sorted({x["seeds_in_process"] for x in g})),
                f"{np.mean([x['process_s'] for x in g]):.0f}",
                f"{np.mean([x['env_steps'] / max(x['process_s'], 1e-9) for x in g]):.0f}",
            ]
        )
    header = ["scenario", "variant", "runs", "episodes", "env steps", "wall s"]
    header += ["seeds per process", "process s", "env steps per process s"]
    total = sum(x["process_s"] for x in rep.numbers.values())
    md += _md_table(header, rows)
    return [
        *md,
        "",
        f"Total process time of all runs: {total:.0f} s (a seed batch counted once).",
        "",
    ]


def reference_note_section(rep: Report) -> list[str]:
    """One line per reason a setting has no random-policy reference, naming the command
    that measures it (the report measures nothing); the same lines go to stderr."""
    refs, runs = rep.data.references, rep.data.runs
    absent = {
        str(r.config.get("env", "")) for r in runs if reference_key(r.config) not in refs.by_key
    }
    if not absent:
        return []
    # A resumed sweep builds a recorded MODULE:FACTORY env only where --trust-env names it.
    factories = sorted({r.trial.env for r in runs if is_factory_name(r.trial.env)})
    trust = [x for env in factories for x in ("--trust-env", env)]
    command = f"`{shlex.join(['mira', 'sweep', '--resume', str(rep.data.sweep_dir), *trust])}`"
    notes = []
    if refs.episodes is None:
        notes.append(
            f"No stored random-policy reference ({RANDOM_REFERENCE}, written when the sweep "
            f"finishes): {command} measures it; until then no row gets a verdict against it."
        )
    elif untrusted := sorted(absent & refs.not_measured):
        notes.append(
            f"No random-policy reference for env {', '.join(untrusted)}: a MODULE:FACTORY "
            f"read from the runs' config.json is built only when allowed ({command}), as "
            "building it imports and runs that code; its rows get no verdict."
        )
    if refs.episodes is not None and (others := sorted(absent - refs.not_measured)):
        notes.append(
            f"No stored random-policy reference for env {', '.join(others)} (those runs "
            f"finished after it was measured): {command} measures it; its rows get no verdict."
        )
    for note in notes:
        print(f"mira report: note: {note}", file=sys.stderr)
    return ["## Random reference not measured", "", *[x for note in notes for x in (note, "")]]


def unfinished_section(missing: Sequence[str]) -> list[str]:
    if not missing:
        return []
    return ["## Unfinished trials", "", *[f"- {m}" for m in missing], ""]


#: The verdict cell of a variant with a damaged run.
NO_VERDICT = "no verdict (damaged run)"


def damaged_section(damaged: Sequence[RunRecord]) -> list[str]:
    """The report's list of runs left out for damaged returns, with the reason of each."""
    if not damaged:
        return []
    return [
        "## Damaged runs (left out, no verdict)",
        "",
        "These finished runs cannot be reported: their CR would be NaN. They are left out of "
        "every table and figure, and their variants get no verdict against the random policy.",
        "",
        *[f"- `{r.trial.name}`: {r.damage}" for r in damaged],
        "",
    ]


def teams_section(
    runs: Sequence[RunRecord], last: int, bootstrap: int
) -> tuple[list[str], list[dict[str, Any]]]:
    """Competitive runs (learners on several teams: predator_prey's learning prey, or a
    PettingZoo env whose agents' names make teams, ``adversary_0`` against ``agent_0``):
    each team's CR over the last ``last`` training episodes and its final evaluation,
    per variant, as lines of the report and rows of tables/teams.csv. The convergence
    table's CR is the first team's (summing both sides of a game means little). Nothing
    where no run has teams."""
    rows, table = [], []
    competitive = [r for r in runs if r.team_returns]
    for label, group in _group(competitive, lambda r: r.trial.label).items():
        for team in dict.fromkeys(name for r in group for name in r.team_returns):
            members = [r for r in group if team in r.team_returns]
            crs = [convergence_reward(r.team_returns[team], last) for r in members]
            evals = [
                float(r.summary["teams"].get(team, {}).get("final_eval_return", math.nan))
                for r in members
            ]
            c = summarize(crs, bootstrap)
            finite = [v for v in evals if math.isfinite(v)]
            e_mean = float(np.mean(finite)) if finite else math.nan
            e_std = float(np.std(finite)) if finite else math.nan
            table.append(
                {
                    "variant": label,
                    "team": team,
                    "seeds": c["n"],
                    **{f"cr_{k}": v for k, v in c.items() if k != "n"},
                    "eval_mean": e_mean,
                    "eval_std": e_std,
                }
            )
            rows.append(
                [
                    label,
                    team,
                    str(c["n"]),
                    f"{_fmt(c['mean'])} +- {_fmt(c['std'])}",
                    _ci_cell(c),
                    f"{_fmt(e_mean)} +- {_fmt(e_std)}",
                ]
            )
    if not rows:
        return [], []
    lines = [
        "### Teams",
        "",
        "Competitive runs: each team's CR (its agents' summed return, mean of the last "
        f"{last} training episodes) and final evaluation, mean +- std over seeds; the "
        "convergence table above gives the first team's.",
        "",
        *_md_table(["variant", "team", "seeds", "CR mean +- std", "CR 95% CI", "final eval"], rows),
        "",
    ]
    return lines, table


def comparison_section(
    arms: Mapping[str, Sequence[float]], margin: float, left_out: Collection[str] = ()
) -> tuple[list[str], list[dict[str, Any]]]:
    """Every pair of variants compared on CR (``stats.compare_arms``): the Markdown
    lines and the rows of tables/comparisons.csv. Nothing for fewer than two variants.
    ``left_out``: variants with a damaged run, not compared (as they get no verdict)."""
    kept = {k: v for k, v in arms.items() if k not in left_out}
    skipped = sorted(set(left_out) & set(arms))
    pairs = compare_pairs(kept, margin)
    if not pairs:
        return [], []
    rows, table, notes = [], [], set()
    for c in pairs:
        rows.append([c["a"], c["b"], *comparison_cells(c)])
        table.append({k: v for k, v in c.items() if k != "note"})
        if c["note"]:
            notes.add(c["note"])
    lines = [
        "### Pairwise comparisons of CR",
        "",
        "For each pair of variants A, B: the difference of the mean CRs (A - B) with its "
        "Welch 95% confidence interval and p; the permutation p of the same difference "
        "(two-sided; every split of the seeds between the arms where there are at most "
        f"{MAX_EXACT_SPLITS:,}, else a Monte-Carlo from seed 0); and the TOST equivalence "
        f"test at +-{margin:g} CR (two one-sided Welch tests at 5%: equivalent when the "
        "90% interval lies inside the margin). `tables/comparisons.csv` has every number.",
        "",
        *_md_table(["A", "B", *COMPARISON_HEADER], rows),
        "",
    ]
    for note in sorted(notes):
        lines += [f"Note: {note}.", ""]
    if skipped:
        lines += [f"Not compared (a damaged run, no verdict): {', '.join(skipped)}.", ""]
    return lines, table


def provenance_lines(runs: Sequence[RunRecord]) -> list[str]:
    """The report's provenance section: the code that wrote it, the code and CPU each run
    was trained with, and a warning when the runs come from different commits or CPU
    types (runs recorded before the CPU was, count as unknown CPU)."""
    trained: dict[str, int] = {}
    commits: set[str | None] = set()
    cpus: dict[str, int] = {}
    unrecorded = 0
    for r in runs:
        p = r.summary.get("provenance")
        if not p:
            unrecorded += 1
            continue
        commits.add(commit_of(p))
        cpu = p.get("cpu") or "CPU not recorded"
        cpus[cpu] = cpus.get(cpu, 0) + 1
        key = (
            f"{p.get('version', '?')} at {str(commit_of(p) or 'no commit')[:12]}"
            + (" (dirty)" if p.get("dirty") else "")
            + (f", torch {p['torch']}" if p.get("torch") else "")
        )
        trained[key] = trained.get(key, 0) + 1
    me = provenance()
    lines = [
        "## Provenance",
        "",
        f"Report written by mira-marl {me['version']} at commit "
        f"{str(commit_of(me) or 'unknown')[:12]}"
        + (" (dirty)" if me.get("dirty") else "")
        + f", torch {me.get('torch')}.",
        "",
        "Runs trained by: "
        + "; ".join(f"{k} ({n} runs)" for k, n in sorted(trained.items()))
        + (f"; {unrecorded} runs without a record" if unrecorded else "")
        + ".",
        "",
    ]
    if len(commits) > 1 or (unrecorded and trained):
        lines += [
            f"**Warning: the runs come from {len(commits) + bool(unrecorded)} different "
            "code versions** (commits above); rows of different commits may not be "
            "comparable.",
            "",
        ]
    if cpus:
        lines += [
            "Trained on: " + "; ".join(f"{c} ({n} runs)" for c, n in sorted(cpus.items())) + ".",
            "",
        ]
    if len(cpus) > 1:
        lines += [
            f"**Warning: the runs were trained on {len(cpus)} CPU types** (above): a seed "
            "repeats bit for bit only on one, and their times are not comparable.",
            "",
        ]
    return lines


# ------------------------------------------------------------------ non-stationarity
def nonstationary_section(rep: Report) -> list[str]:
    """Tagged settings: the predators' CR per algorithm and setting (and the prey's where
    it learns), with the random policy's in each setting."""
    runs = [r for r in rep.data.runs if r.trial.tag]
    if not runs:
        return []
    boot = rep.opts.bootstrap
    tags = list(dict.fromkeys(r.trial.tag for r in runs))
    learning = {t for t in tags if any(r.team_returns for r in runs if r.trial.tag == t)}
    md = [
        "## Non-stationary opponents",
        "",
        "Settings (docs/environments.md): "
        + "; ".join(f"`{t}`: {_setting_text(t, runs)}" for t in tags)
        + ". CR of the predators (the learning team), mean +- std over seeds and a 95% "
        "bootstrap CI of the mean; where the prey learns, its own CR too.",
        "",
    ]
    header = ["algorithm"]
    for t in tags:
        header += (
            [f"CR {t}", f"prey CR {t}", f"random vs its prey {t}"] if t in learning else [f"CR {t}"]
        )
    rows, table = [], []
    missing = []  # learning runs without their stored random reference
    for algo in dict.fromkeys(r.trial.algo for r in runs):
        cells = [algo]
        for t in tags:
            group = [r for r in runs if r.trial.tag == t and r.trial.algo == algo]
            crs = [rep.of(r)["cr"] for r in group]
            cells.append(_cr_cell(crs, boot))
            table.append({"algo": algo, "setting": t, "team": "predators", **_stats(crs, boot)})
            if t in learning:
                prey = [
                    convergence_reward(r.team_returns["prey"])
                    for r in group
                    if "prey" in r.team_returns
                ]
                cells.append(_cr_cell(prey, boot))
                table.append({"algo": algo, "setting": t, "team": "prey", **_stats(prey, boot)})
                # Random predators against each seed's own trained prey: the reference
                # of what the arm's predators faced once their prey had learned.
                against = {r.trial.name: _random_against_prey(r) for r in group}
                missing += [name for name, v in against.items() if v is None]
                means = [v for v in against.values() if v is not None]
                cells.append(_cr_cell(means, boot))
                if means:
                    table.append({"algo": algo, "setting": t, "team": "random predators",
                                  "against": "its trained prey", **_stats(means, boot)})  # fmt: skip
        rows.append(cells)
    cells = ["random policy"]  # the random policy in each setting (both teams random)
    for t in tags:
        ref = rep.data.references.of(next(r for r in runs if r.trial.tag == t))
        measured = math.isfinite(ref["mean"])  # absent: the report's note says why
        cells.append(
            f"{_fmt(ref['mean'])} +- {_fmt(ref['cr_se'])} (standard error)"
            if measured
            else "not measured"
        )
        cells += ["-", "-"] if t in learning else []
    rows.append(cells)
    rep.add_rows("nonstationary", table)
    notes = []
    if learning:
        notes = [
            "",
            "`random vs its prey`: uniform random predators against each seed's trained "
            "prey (final checkpoint, deterministic), mean episode return per seed, then "
            f"over seeds (`{RUN_AGAINST_PREY}` in each run, stored when the sweep is "
            "evaluated); the `random policy` row has both teams random.",
        ]
        if missing:
            notes.append(
                f"No stored random reference against the trained prey in {len(missing)} "
                f"run(s) ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}): "
                "`mira sweep --resume SWEEP_DIR` or `scripts/keep_runs.py --evaluate` "
                "stores it while the runs' checkpoints exist."
            )
    return [*md, *_md_table(header, rows), *notes, ""]


#: The probe target that says whether z knows which prey it faces (docs/mira.md).
PREY_TYPE_PROBE = "z/probe_gain/prey_type"


def prey_type_probe_section(rep: Report) -> list[str]:
    """Per tagged MIRA run, what its z knows of the prey's hidden type: the late mean of
    ``PREY_TYPE_PROBE`` with its 95% t-interval (the paper's claim needs z to know it)."""
    runs = [r for r in rep.data.runs if r.trial.tag and PREY_TYPE_PROBE in _keys(r)]
    rows, table = [], []
    for r in runs:
        p = late_metric_summary(r.metrics, PREY_TYPE_PROBE)
        if p is None:
            continue
        ci = "" if math.isnan(p["ci_low"]) else f" [{p['ci_low']:+.4f}, {p['ci_high']:+.4f}]"
        rows.append([r.trial.tag, r.trial.algo, str(r.trial.seed), f"{p['mean']:+.4f}{ci}",
                     str(p["n"])])  # fmt: skip
        table.append({"setting": r.trial.tag, "algo": r.trial.algo, "seed": r.trial.seed, **p})
    if not rows:
        return []
    rep.add_rows("prey_type_probe", table)
    md = [
        "### What z knows of the prey's type, per run",
        "",
        f"`{PREY_TYPE_PROBE}`: held-out R^2 of a regressor on (o_i, z) minus on o_i alone, "
        "for the prey's hidden type, mean over the probes of the second half of training "
        "with a 95% t-interval over those probes (n); near 0: z holds nothing of the type "
        "beyond what the agent sees.",
        "",
    ]
    return [*md, *_md_table(["setting", "algorithm", "seed", "probe gain [95% CI]", "n"], rows), ""]


def _random_against_prey(run: RunRecord) -> float | None:
    """The run's stored random predators' mean return against its trained prey, or None
    where it has none (the report plays nothing itself)."""
    path = run.run_dir / RUN_AGAINST_PREY
    if not path.exists():
        return None
    try:
        returns = read_json_object(path).get("returns")
    except ValueError:
        return None
    return float(np.mean(returns)) if returns else None


#: The non-stationarity suite's reference arm (MIRA without z: MASAC) and its upper
#: bound (MASAC told the hidden prey type): what each arm's difference and gap are read
#: against.
BASELINE_ARM = "mira-w"
ORACLE_ARM = "masac-oracle"


def baseline_gap_section(rep: Report) -> list[str]:
    """Per tagged setting, every arm against ``BASELINE_ARM``: the difference of the mean
    CRs with its Welch 95% CI, and, where the setting has an ``ORACLE_ARM``, the gap
    closed, ``(arm - mira-w) / (oracle - mira-w)``, with a bootstrap 95% CI. The gap is
    undefined where the oracle's own gain over mira-w is not clear (its Welch CI reaches
    0): then knowing the type bought nothing measurable, and no share of it can be read."""
    runs = [r for r in rep.data.runs if r.trial.tag]
    if not any(r.trial.algo == BASELINE_ARM for r in runs):
        return []
    boot = max(rep.opts.bootstrap, 1)
    md = [
        f"### Against {BASELINE_ARM}, per setting",
        "",
        f"Difference of the mean CRs (arm - {BASELINE_ARM}) with its Welch 95% CI, "
        '"not distinguishable" where the CI spans 0; gap closed: (arm - '
        f"{BASELINE_ARM}) / ({ORACLE_ARM} - {BASELINE_ARM}), the share of the oracle's "
        "gain the arm recovers, with a 95% percentile-bootstrap CI (each arm's seeds "
        f'resampled on their own), "undefined" where the {ORACLE_ARM}\'s own gain over '
        f"{BASELINE_ARM} has a Welch CI that reaches 0.",
        "",
    ]
    rows, table = [], []
    for tag in dict.fromkeys(r.trial.tag for r in runs):
        crs = {
            algo: [rep.of(r)["cr"] for r in runs if r.trial.tag == tag and r.trial.algo == algo]
            for algo in dict.fromkeys(r.trial.algo for r in runs if r.trial.tag == tag)
        }
        base, oracle = crs.get(BASELINE_ARM, []), crs.get(ORACLE_ARM, [])
        for algo, values in crs.items():
            if algo == BASELINE_ARM or not values or not base:
                continue
            row: dict[str, Any] = {"setting": tag, "algo": algo, "n": len(values),
                                   "n_base": len(base), "diff": float(np.mean(values) - np.mean(base))}  # fmt: skip
            if len(values) >= 2 and len(base) >= 2:
                w = welch(values, base)
                row |= {"ci_low": w["ci_low"], "ci_high": w["ci_high"], "welch_p": w["p"]}
                spans = w["ci_low"] <= 0 <= w["ci_high"]
                word = "not distinguishable" if spans else ("above" if w["ci_low"] > 0 else "below")
                diff_cell = f"{interval_text(row['diff'], w['ci_low'], w['ci_high'])} {word}"
            else:
                diff_cell = f"{row['diff']:.1f} (needs 2 seeds per arm)"
            gap_cell = "-"
            if oracle and algo != ORACLE_ARM:
                g = gap_closed(values, base, oracle, resamples=boot)
                row |= {"gap_closed": g["ratio"], "gap_ci_low": g["ci_low"],
                        "gap_ci_high": g["ci_high"], "oracle_clear": g["oracle_clear"]}  # fmt: skip
                gap_cell = (
                    f"{g['ratio']:.2f} [{g['ci_low']:.2f}, {g['ci_high']:.2f}]"
                    if g["oracle_clear"]
                    else "undefined (oracle's gain not clear)"
                )
            rows.append([tag, algo, f"{len(values)} vs {len(base)}", diff_cell, gap_cell])
            table.append(row)
    if not rows:
        return []
    rep.add_rows("vs_baseline", table)
    header = ["setting", "arm", "n", f"difference from {BASELINE_ARM} [Welch 95% CI]",
              "gap closed [95% CI]"]  # fmt: skip
    return [*md, *_md_table(header, rows), ""]


def crossplay_section(rep: Report) -> list[str]:
    """The stored crossplay of the mixture-trained teams against every prey type."""
    teams = tag_teams(rep.data.runs, CROSSPLAY_TAG)
    if not teams:
        return []
    md = ["### Crossplay: mixture-trained predators against each prey type", ""]
    result = rep.data.crossplay
    if result is None:
        return [*md, _not_stored(rep, CROSSPLAY_DIR), ""]
    _copy_stored(rep, CROSSPLAY_DIR, (".md", ".csv", ".json", ".png"))
    types, rows = result["prey_types"], result["rows"]
    cell = {(r["team"], r["prey"]): r for r in rows}
    names = list(dict.fromkeys(r["team"] for r in rows))
    held = [k for k in types if not any(cell[(a, k)]["seen_in_training"] for a in names)]
    md += [
        f"Mean episode return, 95% CI over seeds; {rows[0]['episodes']} evaluation episodes "
        f"per run and type, deterministic actions; `*`: met in training"
        + (f"; never met: {', '.join(held)}" if held else "")
        + " (`crossplay/`).",
        "",
        *_stale(rep, result, teams, CROSSPLAY_DIR),
    ]
    md += _md_table(
        ["algorithm", *types],
        [
            [a] + [interval_text(cell[(a, k)]["mean"], cell[(a, k)]["ci_low"], cell[(a, k)]["ci_high"])
                   + ("*" if cell[(a, k)]["seen_in_training"] else "") for k in types]
            for a in names
        ],
    )  # fmt: skip
    return [*md, "", "![crossplay](crossplay/crossplay.png)", ""]


def adaptation_section(rep: Report) -> list[str]:
    """The stored adaptation of the switching-trained teams after a switch of prey type."""
    teams = tag_teams(rep.data.runs, ADAPTATION_TAG)
    if not teams:
        return []
    result = rep.data.adaptation
    if result is None:
        title = "### Adaptation after a switch (switching-trained predators)"
        return [title, "", _not_stored(rep, ADAPTATION_DIR), ""]
    _copy_stored(rep, ADAPTATION_DIR, (".md", ".json", ".png"))
    switch = result["switch"]
    md = [
        f"### Adaptation after a switch (switching-trained predators, every {switch} steps)",
        "",
        "Deficit: reward per step lost over the K steps after a switch of the prey's type, "
        "against the same steps with a prey that keeps its type (95% CI over seeds); "
        "recovery: steps until the 3-step moving average is back at that reference "
        "(`adaptation/`).",
        "",
        *_stale(rep, result, teams, ADAPTATION_DIR),
    ]
    md += _md_table(
        ["algorithm", "reward/step before", "deficit", "recovery steps"],
        [
            [
                t["team"],
                f"{t['pre']:.2f}",
                interval_text(t["deficit"], t["ci_low"], t["ci_high"]),
                str(t["recovery_steps"]) if t["recovery_steps"] < switch else f">= {switch}",
            ]
            for t in result["teams"]
        ],
    )
    return [*md, "", "![adaptation](adaptation/adaptation.png)", ""]


def _evaluation_command(rep: Report) -> str:
    return f"`{shlex.join(['mira', 'sweep', '--resume', str(rep.data.sweep_dir)])}`"


def _not_stored(rep: Report, name: str) -> str:
    """The line of a stored evaluation the sweep directory does not hold."""
    return (
        f"Not computed: the sweep directory holds no {name}/{name}.json; "
        f"{_evaluation_command(rep)} evaluates the finished runs and stores it."
    )


def _stale(
    rep: Report,
    result: Mapping[str, Any],
    teams: Sequence[tuple[str, Sequence[RunRecord]]],
    name: str,
) -> list[str]:
    """A line where a stored evaluation was made from other runs than the finished ones."""
    made_from = result.get("sources", {}).get("trials")
    if made_from is None or made_from == team_trials(teams):
        return []
    return [
        f"These numbers were computed from other runs than the sweep's finished ones "
        f"({name}/{name}.json): {_evaluation_command(rep)} computes them again.",
        "",
    ]


def _copy_stored(rep: Report, name: str, suffixes: Sequence[str]) -> None:
    """Copy a stored evaluation's files into the report (regular files only, as a shared
    sweep directory may hold links), so that its links resolve and it travels whole."""
    src, dst = rep.data.sweep_dir / name, rep.out / name
    if src.resolve() == dst.resolve():
        return
    dst.mkdir(parents=True, exist_ok=True)
    for suffix in suffixes:
        path = src / f"{name}{suffix}"
        if path.exists():
            with open(path, "rb", opener=regular_file_opener) as f:
                atomic_write_bytes(dst / path.name, f.read())


def _setting_text(tag: str, runs: Sequence[RunRecord]) -> str:
    cfg = next(r.config for r in runs if r.trial.tag == tag)
    parts = list(cfg.get("env_option", [])) + [f"team {t}" for t in cfg.get("team_algo", [])]
    return ", ".join(parts) or "defaults"


def _stats(values: Sequence[float], bootstrap: int) -> dict[str, float]:
    c = summarize(list(values), bootstrap)
    return {k: float(v) for k, v in c.items()}


def _cr_cell(values: Sequence[float], bootstrap: int) -> str:
    if not values:
        return "-"
    c = summarize(list(values), bootstrap)
    return f"{_fmt(c['mean'])} +- {_fmt(c['std'])} {_ci_cell(c)} (n={c['n']})"


def _settled(group: Sequence[RunRecord], cds: Sequence[int]) -> str:
    """How many seeds settled before their last episode (CD equal to the run length means
    the smoothed curve was still outside the +-2.5% band at the end)."""
    k = sum(int(cd < len(r.returns)) for r, cd in zip(group, cds, strict=True))
    return f"{k}/{len(cds)} settled"


def _keys(r: RunRecord) -> set[str]:
    return set(r.metrics[0]) if r.metrics else set()


def _mean_metric(runs: Sequence[RunRecord], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean over runs of a metrics.csv column against episodes (rows where all have it)."""
    per_run = [
        {
            int(row["episodes"]): row[key]
            for row in r.metrics
            if not math.isnan(row.get(key, math.nan))
        }
        for r in runs
    ]
    common = sorted(set.intersection(*(set(p) for p in per_run))) if per_run else []
    x = np.array(common, dtype=np.float64)
    y = np.array([np.mean([float(p[e]) for p in per_run]) for e in common], dtype=np.float64)
    return x, y


def _by_label(runs: Sequence[RunRecord]) -> dict[Any, list[RunRecord]]:
    """Runs per variant, in the order the variants first appear."""
    return _group(runs, lambda r: r.trial.label)


def _horizon(run: RunRecord) -> int | str:
    return run.horizon
