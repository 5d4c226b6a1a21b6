"""``mira report SWEEP_DIR``: the paper's tables and figures from a sweep's run directories.

Writes ``report.md`` with PNGs under ``figures/`` and CSVs under ``tables/``:

- convergence tables (Tables 2-3): CR and CD per variant and scenario, mean +- std over
  seeds, a 95% bootstrap confidence interval of the mean and the IQM;
- learning curves (Figures 4-5, 6a-b): Gaussian-smoothed, mean and min-max band over seeds;
- box plots of the end-of-training episode returns (Figure 6c-d);
- opponent-model loss per agent (Figures 7-8);
- the H sweep (Table 5, Figure 9): every ``mira-literal`` (and ``mira``) run grouped by its
  rollout horizon;
- the ablation table (Table 4) and the wall-clock and env-step cost of every run.

CR and CD are recomputed from each run's ``episodes.csv`` (so ``sigma`` and ``last``
apply to every run alike); unfinished trials are listed and left out.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mira_marl.limits import MAX_BOOTSTRAP, check_int_range
from mira_marl.provenance import commit_of, provenance
from mira_marl.stats import (
    COMPARISON_HEADER,
    MAX_EXACT_SPLITS,
    Floats,
    compare_arms,
    comparison_cells,
    indistinguishable,
    summarize,
)
from mira_marl.sweep import Trial, is_finished, load_manifest, trial_dir
from mira_marl.training.io import atomic_write_text, read_csv, write_csv
from mira_marl.training.metrics import (
    convergence_duration,
    convergence_reward,
    late_metric_summary,
    paper_sigma,
)
from mira_marl.training.plots import YLABEL, plot_curves, save_figure

ABLATION_ALGOS = ("mira", "mira-w", "masac", "mira-q", "mira-i")
#: Table 4: what each preset keeps of MIRA.
ABLATION_ROWS = {
    "mira-w": ("no", "none", "-"),
    "masac": ("no", "none", "-"),
    "mira-q": ("yes", "real-valued LSTM embedding", "-"),
    "mira-i": ("yes", "Gaussian q(z \\| tau)", "0 (no bottleneck)"),
    "mira": ("yes", "Gaussian q(z \\| tau)", "beta"),
}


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


class RandomReferences:
    """The uniform random policy's return in each setting the runs trained in (measured
    once per setting: scenario, options, episode length, action kind).

    A setting whose env is a ``MODULE:FACTORY`` (read from a run's config.json) is
    measured only where ``trust_env`` names the factory, since building it imports and
    runs that code; otherwise its reference is NaN (no verdict) and ``skipped`` names it."""

    def __init__(self, episodes: int = 2000, trust_env: Collection[str] = ()) -> None:
        self.episodes = episodes
        self.trust_env = set(trust_env)
        self.skipped: set[str] = set()
        self._cache: dict[str, dict[str, float]] = {}

    @staticmethod
    def _setting(config: dict[str, Any]) -> dict[str, Any]:
        keep = ("algo", "env", "env_option", "team_algo", "actions")
        return {
            **{k: config[k] for k in keep if k in config},
            "schedule": {"max_cycles": config.get("schedule", {}).get("max_cycles", 25)},
        }

    def of(self, run: RunRecord) -> dict[str, float]:
        from mira_marl.config import TrainConfig, from_dict
        from mira_marl.envs import is_factory_name
        from mira_marl.training.evaluation import random_reference

        setting = self._setting(run.config)
        env = str(setting.get("env", ""))
        if is_factory_name(env) and env not in self.trust_env:
            self.skipped.add(env)
            nan = float("nan")
            return {"mean": nan, "std": nan, "cr_se": nan, "episodes": 0}
        key = json.dumps({k: v for k, v in setting.items() if k != "algo"}, sort_keys=True)
        if key not in self._cache:
            self._cache[key] = random_reference(
                from_dict(TrainConfig, setting), episodes=self.episodes
            )
        return self._cache[key]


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
    """A run's summary.json or config.json as a dict. Text that is not UTF-8 or not JSON,
    or JSON that is not an object (a list, say), is one line naming the file."""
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


def build_report(
    sweep_dir: Path,
    *,
    out: Path | None = None,
    sigma: float = 0.0,
    last: int = 100,
    bootstrap: int = 10_000,
    crossplay_episodes: int = 64,
    random_episodes: int = 2000,
    trust_env: Collection[str] = (),
    margin: float = 15.0,
) -> Path:
    """Write the report of ``sweep_dir`` into ``out`` (default ``SWEEP_DIR/report``);
    returns the path of ``report.md``. Sweeps with tagged settings (``mira reproduce
    --profile nonstationary``) also get crossplay and adaptation, evaluated here with
    ``crossplay_episodes`` episodes per run and prey type. ``trust_env``: the
    ``MODULE:FACTORY`` envs of the runs' config.json that the report may build (the
    random reference and crossplay); any other is not built, and the report says so.
    ``margin``: the equivalence margin (CR units) of the pairwise comparisons' TOST.
    Runs whose episodes.csv is empty or holds non-finite returns are left out of every
    statistic and listed as damaged; their variants get no verdict."""
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0 (0: the paper's per scenario), got {sigma}")
    if last < 1:
        raise ValueError(f"last must be >= 1, got {last}")
    check_int_range("bootstrap", bootstrap, 1, MAX_BOOTSTRAP)
    if not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"margin must be a finite number > 0 (CR units), got {margin}")
    sweep_dir = Path(sweep_dir)
    runs, missing = load_runs(sweep_dir)
    for r in runs:  # a malformed summary.json is one line naming it, before any work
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
    random_refs = RandomReferences(random_episodes, trust_env)
    out = Path(out) if out is not None else sweep_dir / "report"
    (out / "figures").mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(parents=True, exist_ok=True)

    def sig(env: str) -> float:
        return sigma or paper_sigma(env)

    def cr_cd(r: RunRecord) -> tuple[float, int]:
        env = r.trial.env
        return convergence_reward(r.returns, last), convergence_duration(
            r.returns, sigma=sig(env), window=last
        )

    episodes = sorted({int(r.summary["episodes"]) for r in runs})
    md = [
        f"# Sweep report: {sweep_dir.name}",
        "",
        f"{len(runs)} finished runs ({len(missing)} unfinished"
        + (f", {len(damaged)} damaged" if damaged else "")
        + f" left out); training episodes per run: "
        f"{', '.join(map(str, episodes))}. CR: mean return of the last {last} training episodes; "
        f"CD: episodes until the Gaussian-smoothed curve stays within +-2.5% of CR "
        f"(sigma {f'{sigma:g}' if sigma else '35 predator_prey, 15 otherwise'}). "
        "Statistics are over seeds: mean +- std, a 95% percentile-bootstrap interval of the "
        "mean, and the interquartile mean (IQM). A run whose CD equals its length never "
        "settled; the CD column counts the seeds that did.",
        "",
    ]
    if damaged:
        md += damaged_section(damaged)
    if min(episodes) < 40_000:
        md += [
            f"**Reduced budget**: the paper trains 4-5x10^4 episodes per run; these runs have "
            f"{', '.join(map(str, episodes))}. Compare trends, not values, with the paper's tables.",
            "",
        ]

    # ---- per-run table (cost included) -------------------------------------------
    run_rows: list[dict[str, Any]] = []
    for r in runs:
        cr, cd = cr_cd(r)
        s = r.summary
        run_rows.append(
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
                "cr": cr,
                "cd": cd,
                # In a competitive run, the predators' (first team's) return, as the CR.
                "final_eval_return": float(
                    next(iter(s["teams"].values())).get("final_eval_return", float("nan"))
                    if s.get("teams")
                    else s.get("final_eval_return", float("nan"))
                ),
            }
        )
    write_csv(out / "tables" / "runs.csv", run_rows)
    by_name = {row["trial"]: row for row in run_rows}

    # ---- convergence tables ----------------------------------------------------------
    conv_rows = []
    comparison_rows: list[dict[str, Any]] = []  # tables/comparisons.csv
    team_rows: list[dict[str, Any]] = []  # tables/teams.csv (competitive runs)
    h_auto_rows: list[dict[str, Any]] = []  # the self-adjusted runs' H per span (tables/h_auto.csv)
    for env, env_runs in _group(runs, lambda r: r.trial.env).items():
        md += [f"## {env}", "", "### Convergence (Tables 2-3)", ""]
        rows = []
        refs: dict[str, dict[str, float]] = {}  # setting name -> random policy there
        arms: dict[str, list[float]] = {}  # variant -> its seeds' CRs, for the comparisons
        for label, group in _group(env_runs, lambda r: r.trial.label).items():
            crs = [by_name[r.trial.name]["cr"] for r in group]
            arms[label] = crs
            cds = [by_name[r.trial.name]["cd"] for r in group]
            evals = [by_name[r.trial.name]["final_eval_return"] for r in group]
            c, d = summarize(crs, bootstrap), summarize(cds, bootstrap)
            e = summarize(evals, bootstrap)
            ref = random_refs.of(group[0])
            refs[
                f"random policy @{group[0].trial.tag}" if group[0].trial.tag else "random policy"
            ] = ref
            # A damaged seed of the variant leaves it without a verdict: the intact seeds
            # alone would be a selection.
            hurt = [x for x in damaged if x.trial.env == env and x.trial.label == label]
            verdict = NO_VERDICT if hurt else vs_random(crs, ref)
            conv_rows.append(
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
            )
            rows.append(
                [
                    label,
                    str(c["n"]) + (f" (+{len(hurt)} damaged)" if hurt else ""),
                    f"{_fmt(c['mean'])} +- {_fmt(c['std'])}",
                    _ci_cell(c),
                    _fmt(c["iqm"]),
                    f"{_fmt(d['mean'], 0)} +- {_fmt(d['std'], 0)} ({_settled(group, cds)})",
                    _ci_cell(d, 0),
                    f"{_fmt(e['mean'])} +- {_fmt(e['std'])}",
                    "**= random**" if verdict == "random" else verdict,
                ]
            )
        for label in dict.fromkeys(x.trial.label for x in damaged if x.trial.env == env):
            if label not in arms:  # every seed of the variant damaged: a row that says so
                n = sum(x.trial.env == env and x.trial.label == label for x in damaged)
                rows.append([label, f"0 (+{n} damaged)", *["-"] * 6, NO_VERDICT])
                conv_rows.append(
                    {"env": env, "variant": label, "seeds": 0, "vs_random": NO_VERDICT}
                )
        for name, ref in refs.items():
            rows.append(
                [
                    name,
                    "-",
                    f"{_fmt(ref['mean'])} +- {_fmt(ref['cr_se'])}",
                    "-",
                    "-",
                    "-",
                    "-",
                    f"{_fmt(ref['mean'])} +- {_fmt(ref['std'])}",
                    "-",
                ]
            )
        md += _md_table(
            [
                "variant",
                "seeds",
                "CR mean +- std",
                "CR 95% CI",
                "CR IQM",
                "CD mean +- std",
                "CD 95% CI",
                "final eval",
                "vs random",
            ],
            rows,
        )
        md += [
            "",
            f"Random policy: uniform random actions, {random_refs.episodes} episodes; its CR "
            "row gives the mean and the standard error of a 100-episode mean, its eval "
            "column the per-episode std. **= random**: the variant's CR cannot be told from "
            "the random policy's (difference of means within 1.96 standard errors, seeds' "
            f"spread and the random CR's together). `{CI_FLAG.strip()}`: fewer than "
            f"{MIN_SEEDS_FOR_CI} seeds, the interval is not reliable.",
            "",
        ]
        # Competitive runs: every team's CR, as the CR column holds only the first team's.
        team_lines, team_table = teams_section(env_runs, last, bootstrap)
        md += team_lines
        team_rows += [{"env": env, **row} for row in team_table]
        hurt_labels = {x.trial.label for x in damaged if x.trial.env == env}
        lines, table = comparison_section(arms, margin, left_out=hurt_labels)
        md += lines
        comparison_rows += [{"env": env, **row} for row in table]
        # A reference not measured (an untrusted factory env) draws no line.
        default_ref = {k: v["mean"] for k, v in refs.items() if math.isfinite(v["mean"])}

        # ---- curves ------------------------------------------------------------------
        plain = [r for r in env_runs if not r.gridded]
        comparison = _group(
            [r for r in plain if r.trial.algo not in ("mira-w", "mira-q", "mira-i")],
            lambda r: r.trial.label,
        )
        ablation = _group(
            [r for r in plain if r.trial.algo in ABLATION_ALGOS], lambda r: r.trial.label
        )
        figs = []
        if comparison:
            p = out / "figures" / f"curves_{env}.png"
            plot_curves(
                p,
                {k: [r.returns for r in v] for k, v in comparison.items()},
                sig(env),
                f"{env}: learning curves (band: min-max over seeds)",
                reference=default_ref,
            )
            figs.append(("Learning curves (Figures 4-5)", p))
        if len(ablation) > 1:
            p = out / "figures" / f"ablation_curves_{env}.png"
            plot_curves(
                p,
                {k: [r.returns for r in v] for k, v in ablation.items()},
                sig(env),
                f"{env}: ablations (band: min-max over seeds)",
                reference=default_ref,
            )
            figs.append(("Ablations (Figure 6a-b)", p))
        if plain:
            p = out / "figures" / f"box_{env}.png"
            _boxplot(
                p,
                {
                    k: np.concatenate([r.returns[-last:] for r in v])
                    for k, v in _group(plain, lambda r: r.trial.label).items()
                },
                f"{env}: returns of the last {last} training episodes, all seeds",
            )
            figs.append(("End-of-training returns (Figure 6c-d)", p))

        # ---- opponent-model losses (Figures 7-8) ---------------------------------------
        opp = [r for r in env_runs if any(k.startswith("losses/opponent/") for k in _keys(r))]
        if opp:
            chosen = [r for r in opp if r.trial.label == "mira"] or opp
            label = chosen[0].trial.label
            chosen = [r for r in chosen if r.trial.label == label]
            agents = sorted(k for k in _keys(chosen[0]) if k.startswith("losses/opponent/"))
            series = {}
            for key in agents:
                x, y = _mean_metric(chosen, key)
                if x.size:
                    series[key.rsplit("/", 1)[-1]] = (x, y)
            if series:
                p = out / "figures" / f"opponent_loss_{env}.png"
                _lines(
                    p,
                    series,
                    "opponent-model loss (NLL - rho * entropy)",
                    f"{env}: opponent models of {label}, mean over {len(chosen)} seeds",
                )
                figs.append(("Opponent-model loss per agent (Figures 7-8)", p))

        # ---- information in z (MIRA's latent probe) ------------------------------------
        probed = [r for r in env_runs if "z/probe_gain" in _keys(r)]
        if probed:
            md += [
                "### Information in z",
                "",
                "Per run: mean of `z/probe_gain` (held-out R^2 of a regressor on (o_i, z) minus "
                "on o_i alone; docs/mira.md) over the probes of the second half of training; "
                "per variant: mean +- std over seeds and a 95% bootstrap CI of that mean.",
                "",
            ]
            rows, series = [], {}
            targets = sorted(k for k in _keys(probed[0]) if k.startswith("z/probe_gain/"))
            for label, group in _group(probed, lambda r: r.trial.label).items():
                cells = [label, str(len(group))]
                for key in ("z/probe_gain", *targets, "z/critic_sensitivity"):
                    per_run = [late_metric_summary(r.metrics, key) for r in group]
                    vals = [p["mean"] for p in per_run if p is not None]
                    c = summarize(vals, bootstrap)
                    cells.append(
                        f"{c['mean']:.3f} +- {c['std']:.3f} [{c['ci_low']:.3f}, {c['ci_high']:.3f}]"
                        if vals
                        else "-"
                    )
                rows.append(cells)
                x, y = _mean_metric(group, "z/probe_gain")
                if x.size:
                    series[label] = (x, y)
            md += _md_table(
                [
                    "variant",
                    "seeds",
                    "z/probe_gain",
                    *[k.removeprefix("z/probe_gain/") for k in targets],
                    "critic sensitivity",
                ],
                rows,
            )
            md += [""]
            if series:
                p = out / "figures" / f"z_probe_gain_{env}.png"
                _lines(p, series, "z/probe_gain (held-out R^2 gain)", f"{env}: information in z")
                figs.append(("Information in z beyond o_i (probe gain)", p))

        # ---- H sweep (Table 5, Figure 9) ------------------------------------------------
        # Grouped per MIRA preset: under the default (history) input H is the past window's
        # length, under mira-literal's the imagined rollout's (Table 5's H).
        for algo in ("mira-literal", "mira"):
            mira_runs = [r for r in env_runs if r.trial.algo == algo and not r.trial.tag]
            by_h = _group(mira_runs, lambda r: r.horizon)
            if len(by_h) > 1:
                md += [f"### Rollout horizon H of {algo} (Table 5)", ""]
                h_rows, curves = [], {}
                for h in sorted(
                    by_h, key=lambda h: (isinstance(h, str), h if isinstance(h, int) else 0)
                ):
                    group = by_h[h]
                    crs = [by_name[r.trial.name]["cr"] for r in group]
                    c = summarize(crs, bootstrap)
                    verdict = vs_random(crs, random_refs.of(group[0]))
                    if any(
                        x.trial.env == env and x.trial.algo == algo and not x.trial.tag
                        and x.horizon == h for x in damaged
                    ):  # fmt: skip
                        verdict = NO_VERDICT  # as in the convergence table
                    d = summarize([by_name[r.trial.name]["cd"] for r in group], bootstrap)
                    w = np.mean([by_name[r.trial.name]["process_s"] for r in group])
                    h_rows.append(
                        [
                            str(h),
                            str(c["n"]),
                            f"{_fmt(c['mean'])} +- {_fmt(c['std'])}",
                            f"[{_fmt(c['ci_low'])}, {_fmt(c['ci_high'])}]",
                            f"{_fmt(d['mean'], 0)} +- {_fmt(d['std'], 0)} ({_settled(group, [by_name[r.trial.name]['cd'] for r in group])})",
                            f"{w:.0f}",
                            "**= random**" if verdict == "random" else verdict,
                        ]
                    )
                    conv_rows.append(
                        {
                            "env": env,
                            "variant": f"{algo} H={h} (H sweep)",
                            "seeds": c["n"],
                            **{f"cr_{k}": v for k, v in c.items() if k != "n"},
                            **{f"cd_{k}": v for k, v in d.items() if k != "n"},
                            "eval_mean": float("nan"),
                            "eval_std": float("nan"),
                        }
                    )
                    curves[f"{algo} H={h}"] = [r.returns for r in group]
                base = [r for r in plain if r.trial.algo in ("mira-w", "masac")]
                if base:
                    curves[base[0].trial.label] = [r.returns for r in base]
                md += _md_table(
                    [
                        "H",
                        "seeds",
                        "CR mean +- std",
                        "CR 95% CI",
                        "CD mean +- std",
                        "process s per run",
                        "vs random",
                    ],
                    h_rows,
                )
                md.append("")
                p = out / "figures" / f"h_sweep_{algo}_{env}.png"
                plot_curves(
                    p,
                    curves,
                    sig(env),
                    f"{env}: {algo} for several rollout horizons H",
                    reference=default_ref,
                )
                figs.append((f"Rollout horizon of {algo} (Figure 9)", p))

            # The self-adjusted H of every auto run: each agent's choice over training (the
            # figure) and per fifth of its episodes (a table per run).
            trace = {}
            if by_h.get("auto"):
                md += [f"### Self-adjusted rollout horizon of {algo}", ""]
            for r in by_h.get("auto", []):
                for key in sorted(k for k in _keys(r) if k.startswith("model/horizon/")):
                    x, y = _mean_metric([r], key)
                    if x.size:
                        trace[f"{r.trial.name} {key.rsplit('/', 1)[-1]}"] = (x, y)
                spans = horizon_intervals(r)
                if not spans:
                    continue
                agents = [k.removeprefix("h_mean/") for k in spans[0] if k.startswith("h_mean/")]
                md += [
                    f"Self-adjusted H of `{r.trial.name}` per fifth of its episodes: each "
                    f"agent's mean H over the span ({', '.join(agents)}), the smallest in "
                    "brackets, and the mean open-loop error relative to the observations' "
                    f"variance (mean over agents) at 1 and {spans[0]['longest_k']} steps:",
                    "",
                ]
                rows = [
                    [f"{sp['lo']:,}-{sp['hi']:,}", _h_cell(sp, agents), f"{sp['error_1']:.4f}",
                     f"{sp['error_longest']:.3f}"]
                    for sp in spans
                ]  # fmt: skip
                md += _md_table(
                    ["episodes", "H per agent (min)", "1-step error",
                     f"{spans[0]['longest_k']}-step error"], rows,
                )  # fmt: skip
                md.append("")
                h_auto_rows += [{"trial": r.trial.name, **sp} for sp in spans]
            if trace:
                p = out / "figures" / f"h_auto_{algo}_{env}.png"
                _lines(
                    p,
                    trace,
                    "H chosen (rollout_horizon=auto)",
                    f"{env}: self-adjusted H per agent",
                )
                figs.append((f"Self-adjusted H per agent of {algo}", p))

        for title, p in figs:
            md += [f"### {title}", "", f"![{title}](figures/{p.name})", ""]

    write_csv(out / "tables" / "convergence.csv", conv_rows)
    if comparison_rows:
        write_csv(out / "tables" / "comparisons.csv", comparison_rows)
    if team_rows:
        write_csv(out / "tables" / "teams.csv", team_rows)
    if h_auto_rows:
        write_csv(out / "tables" / "h_auto.csv", h_auto_rows)

    # ---- ablation table (Table 4) -------------------------------------------------------
    present = [a for a in ABLATION_ROWS if any(r.trial.label == a for r in runs)]
    if len(present) > 1:
        envs = sorted({r.trial.env for r in runs})
        rows = []
        for a in present:
            wm, latent, beta = ABLATION_ROWS[a]
            if beta == "beta":
                cfg = next(r for r in runs if r.trial.label == a).config
                beta = str(cfg.get("mira", {}).get("beta", "?"))
            cells = []
            for env in envs:
                crs = [
                    by_name[r.trial.name]["cr"]
                    for r in runs
                    if r.trial.label == a and r.trial.env == env
                ]
                cr_stats = summarize(crs, bootstrap) if crs else None
                cells.append(
                    f"{_fmt(cr_stats['mean'])} +- {_fmt(cr_stats['std'])}" if cr_stats else "-"
                )
            rows.append([a, wm, latent, beta, *cells])
        md += ["## Ablations (Table 4)", ""]
        md += _md_table(
            ["preset", "world model", "latent z", "KL weight", *[f"CR {e}" for e in envs]], rows
        )
        md.append("")

    # ---- cost ----------------------------------------------------------------------------
    md += [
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
    for (env, label), group in _group(runs, lambda r: (r.trial.env, r.trial.label)).items():
        g = [by_name[r.trial.name] for r in group]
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
    md += _md_table(
        [
            "scenario",
            "variant",
            "runs",
            "episodes",
            "env steps",
            "wall s",
            "seeds per process",
            "process s",
            "env steps per process s",
        ],
        rows,
    )
    total = sum(x["process_s"] for x in run_rows)
    md += ["", f"Total process time of all runs: {total:.0f} s (a seed batch counted once).", ""]
    tagged = [r for r in runs if r.trial.tag]
    if tagged:
        md += nonstationary_section(
            tagged, by_name, out, bootstrap, crossplay_episodes, random_refs, trust_env
        )
    if random_refs.skipped:
        import sys

        names = ", ".join(sorted(random_refs.skipped))
        flags = " ".join(f"--trust-env {e}" for e in sorted(random_refs.skipped))
        note = (
            f"No random-policy reference for env {names}: a MODULE:FACTORY read from the "
            f"runs' config.json is built only when allowed (mira report {flags}), as "
            "building it imports and runs that code; its rows get no verdict."
        )
        print(f"mira report: note: {note}", file=sys.stderr)
        md += ["## Random reference not measured", "", note, ""]
    if missing:
        md += ["## Unfinished trials", "", *[f"- {m}" for m in missing], ""]
    md += provenance_lines(runs)
    path = out / "report.md"
    atomic_write_text(path, "\n".join(md))
    return path


#: The verdict cell of a variant with a damaged run.
NO_VERDICT = "no verdict (damaged run)"


def damaged_section(damaged: Sequence[RunRecord]) -> list[str]:
    """The report's list of runs left out for damaged returns, with the reason of each."""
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
    labels = [k for k, v in arms.items() if len(v) and k not in left_out]
    skipped = sorted(set(left_out) & set(arms))
    if len(labels) < 2:
        return [], []
    rows, table, notes = [], [], set()
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            c = compare_arms(arms[a], arms[b], margin=margin)
            rows.append([a, b, *comparison_cells(c)])
            table.append({"a": a, "b": b, **{k: v for k, v in c.items() if k != "note"}})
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
    """The report's provenance section: the code that wrote it, the code each run was
    trained with, and a warning when the runs come from different commits."""
    trained: dict[str, int] = {}
    commits: set[str | None] = set()
    unrecorded = 0
    for r in runs:
        p = r.summary.get("provenance")
        if not p:
            unrecorded += 1
            continue
        commits.add(commit_of(p))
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
    return lines


# ------------------------------------------------------------------ non-stationarity
def nonstationary_section(
    runs: Sequence[RunRecord],
    by_name: dict[str, dict[str, Any]],
    out: Path,
    bootstrap: int,
    episodes: int,
    random_refs: RandomReferences | None = None,
    trust_env: Collection[str] = (),
) -> list[str]:
    """Tables per setting (the predators' CR, and the prey's where it learns), the
    crossplay of the mixture-trained teams against every prey type, and adaptation of
    the switching-trained teams after a switch (``trust_env``: as for ``build_report``)."""
    from mira_marl import crossplay as cp
    from mira_marl.config_options import parse_options
    from mira_marl.envs.scenarios.predator_prey import DEFAULT_PREY_POOL

    tags = list(dict.fromkeys(r.trial.tag for r in runs))
    algos = list(dict.fromkeys(r.trial.algo for r in runs))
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
        header.append(f"CR {t}")
        if any(r.team_returns for r in runs if r.trial.tag == t):
            header.append(f"prey CR {t}")
    rows, table = [], []
    for algo in algos:
        cells = [algo]
        for t in tags:
            group = [r for r in runs if r.trial.tag == t and r.trial.algo == algo]
            crs = [by_name[r.trial.name]["cr"] for r in group]
            cells.append(_cr_cell(crs, bootstrap))
            table.append(
                {"algo": algo, "setting": t, "team": "predators", **_stats(crs, bootstrap)}
            )
            if any(r.team_returns for r in runs if r.trial.tag == t):
                prey = [
                    convergence_reward(r.team_returns["prey"])
                    for r in group
                    if "prey" in r.team_returns
                ]
                cells.append(_cr_cell(prey, bootstrap))
                table.append(
                    {"algo": algo, "setting": t, "team": "prey", **_stats(prey, bootstrap)}
                )
        rows.append(cells)
    if random_refs is not None:  # the random policy in each setting (both teams random)
        cells = ["random policy"]
        for t in tags:
            ref = random_refs.of(next(r for r in runs if r.trial.tag == t))
            cells.append(f"{_fmt(ref['mean'])} +- {_fmt(ref['cr_se'])} (standard error)")
            if any(r.team_returns for r in runs if r.trial.tag == t):
                cells.append("-")
        rows.append(cells)
    md += _md_table(header, rows)
    md.append("")
    write_csv(out / "tables" / "nonstationary.csv", table)

    def teams_of(tag: str) -> list[tuple[str, list[Path]]]:
        group = [r for r in runs if r.trial.tag == tag]
        return [
            (algo, [r.run_dir for r in group if r.trial.algo == algo])
            for algo in algos
            if any(r.trial.algo == algo for r in group)
        ]

    if "mixture" in tags:
        result = cp.crossplay(
            teams_of("mixture"), list(DEFAULT_PREY_POOL), episodes=episodes, trust_env=trust_env
        )
        cp.write_crossplay(result, out / "crossplay")
        types = result["prey_types"]
        cell = {(r["team"], r["prey"]): r for r in result["rows"]}
        held = [
            k
            for k in types
            if not any(cell[(a, k)]["seen_in_training"] for a, _ in teams_of("mixture"))
        ]
        md += [
            "### Crossplay: mixture-trained predators against each prey type",
            "",
            f"Mean episode return, 95% CI over seeds; {episodes} evaluation episodes per run and "
            f"type, deterministic actions; `*`: met in training"
            + (f"; never met: {', '.join(held)}" if held else "")
            + " (`crossplay/`).",
            "",
        ]
        md += _md_table(
            ["algorithm", *types],
            [
                [a] + [cp._fmt(cell[(a, k)]["mean"], cell[(a, k)]["ci_low"], cell[(a, k)]["ci_high"])
                       + ("*" if cell[(a, k)]["seen_in_training"] else "") for k in types]
                for a, _ in teams_of("mixture")
            ],
        )  # fmt: skip
        md += ["", "![crossplay](crossplay/crossplay.png)", ""]
    if "switching" in tags:
        sample = next(r for r in runs if r.trial.tag == "switching")
        opts = parse_options(sample.config.get("env_option", []))
        pool = list(opts.get("prey_pool") or DEFAULT_PREY_POOL)
        switch = int(opts.get("prey_switch", 0)) or 10
        result = cp.adaptation(
            teams_of("switching"), pool, switch, episodes=max(episodes, 64), trust_env=trust_env
        )
        cp.write_adaptation(result, out / "adaptation")
        md += [
            f"### Adaptation after a switch (switching-trained predators, every {switch} steps)",
            "",
            "Deficit: reward per step lost over the K steps after a switch of the prey's type, "
            "against the same steps with a prey that keeps its type (95% CI over seeds); "
            "recovery: steps until the 3-step moving average is back at that reference "
            "(`adaptation/`).",
            "",
        ]
        md += _md_table(
            ["algorithm", "reward/step before", "deficit", "recovery steps"],
            [
                [
                    t["team"],
                    f"{t['pre']:.2f}",
                    cp._fmt(t["deficit"], t["ci_low"], t["ci_high"]),
                    str(t["recovery_steps"]) if t["recovery_steps"] < switch else f">= {switch}",
                ]
                for t in result["teams"]
            ],
        )
        md += ["", "![adaptation](adaptation/adaptation.png)", ""]
    return md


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
