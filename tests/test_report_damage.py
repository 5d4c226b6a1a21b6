"""The report on damaged data: each file's fault is one line naming it; an empty or NaN
run is flagged and gets no verdict instead of a CR of nan read as "below random"."""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from mira_marl.analysis.report import NO_VERDICT, build_report, load_runs
from mira_marl.cli import main
from mira_marl.experiments import sweep as sw
from mira_marl.training.io import read_csv, write_csv

EPISODES = 120
#: The random policy's reference in these tests: what the report compares CRs with.
REFERENCE = {"mean": 10.0, "std": 30.0, "cr_se": 3.0, "episodes": 16}


def store_reference(out: Path, config: dict) -> None:
    """``REFERENCE`` as the stored random reference of ``config``'s setting (what a sweep
    writes when it finishes): these tests are about the runs' files, and the random
    policy's measurement has tests of its own."""
    data = {"episodes": REFERENCE["episodes"], "settings": [
        {"setting": sw.reference_setting(config), **REFERENCE}]}  # fmt: skip
    (out / sw.RANDOM_REFERENCE).write_text(json.dumps(data))


def fake_sweep(
    out: Path,
    returns: Callable[[float, int], Sequence[float]],
    seeds: Sequence[int] = (0, 1, 2),
    reference: bool = True,
) -> list[sw.Trial]:
    """A finished sweep of VDN at two learning rates, written by hand (no training):
    ``returns(lr, seed)`` gives each run's episode returns; ``reference``: with the
    random reference stored (``REFERENCE``), as a sweep that finished since it is."""
    groups = [
        sw.SweepGroup(
            algos=["vdn"],
            envs=["predator_prey"],
            seeds=list(seeds),
            set={"schedule.episodes": EPISODES},
            grid={"vdn.lr": [0.001, 0.01]},
        )
    ]
    trials = sw.expand(groups)
    sw.write_manifest(out, trials, groups)
    for t in trials:
        run = sw.trial_dir(out, t)
        run.mkdir(parents=True)
        lr = dict(t.overrides)["vdn.lr"]
        config = {"algo": "vdn", "env": "predator_prey", "env_option": [], "seed": t.seed,
                  "schedule": {"episodes": EPISODES, "max_cycles": 25}, "vdn": {"lr": lr}}  # fmt: skip
        (run / "config.json").write_text(json.dumps(config))
        rets = list(returns(lr, t.seed))
        write_csv(
            run / "episodes.csv",
            [
                {"episode": i + 1, "env_steps": 25 * (i + 1), "return": r}
                for i, r in enumerate(rets)
            ],
            ("episode", "env_steps", "return"),
        )
        write_csv(run / "metrics.csv", [{"episodes": 8, "train_return": 1.0}])
        summary = {"episodes": EPISODES, "env_steps": 25 * EPISODES, "wall_time_s": 10.0}
        (run / "summary.json").write_text(json.dumps(summary))
    if reference:
        store_reference(out, config)
    return trials


def steady(lr: float, seed: int) -> list[float]:
    """Returns far above the random policy's (about 10), a little different per seed."""
    base = 300.0 if lr == 0.001 else 200.0
    rng = np.random.default_rng(seed)
    return list(base + seed + rng.normal(0, 1, EPISODES))


def _trial(trials: list[sw.Trial], lr: float, seed: int) -> sw.Trial:
    return next(t for t in trials if dict(t.overrides)["vdn.lr"] == lr and t.seed == seed)


def _rows(path: Path) -> dict[str, dict[str, str]]:
    """The convergence table's rows of a report, by variant."""
    out: dict[str, dict[str, str]] = {}
    text = path.read_text()
    table = text.split("### Convergence (Tables 2-3)", 1)[1].split("\n###", 1)[0]
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| vdn "):
            out[cells[0]] = dict(zip(("seeds", "cr", "ci", "iqm", "cd", "cdci", "eval", "verdict"),
                                     cells[1:], strict=False))  # fmt: skip
    return out


# --------------------------------------------------------------------- empty and NaN runs
def test_the_report_flags_an_empty_or_nan_run_and_gives_it_no_verdict(tmp_path) -> None:
    out = tmp_path / "sweep"

    def returns(lr: float, seed: int) -> list[float]:
        rets = steady(lr, seed)
        if lr == 0.01 and seed == 0:
            return []  # an empty episodes.csv (the header alone)
        if lr == 0.01 and seed == 1:
            rets[57] = math.nan  # one NaN return
        return rets

    trials = fake_sweep(out, returns)
    assert (sw.trial_dir(out, _trial(trials, 0.01, 0)) / "episodes.csv").read_text().strip() == (
        "episode,env_steps,return"
    )
    text = build_report(out, bootstrap=200).read_text()
    empty, nan = _trial(trials, 0.01, 0).name, _trial(trials, 0.01, 1).name
    assert "## Damaged runs (left out, no verdict)" in text
    assert f"- `{empty}`: episodes.csv holds no episodes" in text
    assert f"- `{nan}`: episodes.csv has 1 non-finite return value(s) of 120" in text
    assert "(first at episode row 58)" in text
    assert "4 finished runs (0 unfinished, 2 damaged left out)" in text
    rows = _rows(out / "report" / "report.md")
    hurt = rows["vdn vdn.lr=0.01"]
    # Its one intact seed is not reported as the variant: no verdict, the damage counted.
    assert hurt["seeds"] == "1 (+2 damaged)" and hurt["verdict"] == NO_VERDICT
    assert "nan" not in hurt["cr"]
    intact = rows["vdn vdn.lr=0.001"]
    assert intact["seeds"] == "3" and intact["verdict"] == "above"
    conv = {r["variant"]: r for r in _csv_text(out / "report" / "tables" / "convergence.csv")}
    assert conv["vdn vdn.lr=0.01"]["vs_random"] == NO_VERDICT
    runs = {r["trial"] for r in _csv_text(out / "report" / "tables" / "runs.csv")}
    assert empty not in runs and nan not in runs  # no NaN CR in the tables either
    assert "| vdn vdn.lr=0.001 | vdn vdn.lr=0.01 |" not in text  # not compared either


def test_a_variant_whose_every_run_is_damaged_has_a_row_without_verdict(tmp_path) -> None:
    out = tmp_path / "sweep"
    fake_sweep(out, lambda lr, s: [] if lr == 0.01 else steady(lr, s), seeds=(0, 1))
    rows = _rows(build_report(out, bootstrap=200))
    assert rows["vdn vdn.lr=0.01"]["seeds"] == "0 (+2 damaged)"
    assert rows["vdn vdn.lr=0.01"]["verdict"] == NO_VERDICT


def test_a_sweep_of_damaged_runs_only_is_one_line_naming_them(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    fake_sweep(out, lambda lr, s: [math.nan] * 5, seeds=(0,))
    with pytest.raises(SystemExit) as info:
        main(["report", str(out)])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no intact finished trial to report on; damaged: " in err[0]
    assert "predator_prey__vdn__vdn.lr=0.001__s0: episodes.csv has 5 non-finite" in err[0]


# ------------------------------------------------------------ the stored random reference
def test_a_sweep_without_a_stored_reference_names_the_command_that_stores_it(
    tmp_path, capsys
) -> None:
    """A sweep directory from before the reference was stored still gets its report, with
    one line naming the command that measures it; that command (the sweep run again, its
    trials all finished) stores it, and the report then reads it."""
    out = tmp_path / "sweep"
    fake_sweep(out, steady, seeds=(0, 1), reference=False)
    text = build_report(out, bootstrap=200).read_text()
    line = text.split("## Random reference not measured\n\n", 1)[1].split("\n\n")[0]
    assert "\n" not in line and f"`mira sweep --resume {out}` measures it" in line
    assert line in capsys.readouterr().err
    assert {r["verdict"] for r in _rows(out / "report" / "report.md").values()} == {"-"}
    assert "| random policy | - | nan +- nan |" in text  # no number made up

    groups, trials = sw.load_manifest(out)
    result = sw.run_sweep(out, groups, echo=lambda s: None)
    assert sorted(result.skipped) == sorted(t.name for t in trials)  # nothing trained
    stored = json.loads((out / sw.RANDOM_REFERENCE).read_text())
    assert stored["episodes"] == sw.RANDOM_EPISODES and stored["seed"] == sw.RANDOM_SEED
    assert set(stored["provenance"]) >= {"version", "git_commit"}
    (entry,) = stored["settings"]  # one setting: every trial's
    assert entry["setting"]["env"] == "predator_prey" and entry["episodes"] == sw.RANDOM_EPISODES
    text = build_report(out, bootstrap=200).read_text()
    assert "Random reference not measured" not in text
    assert f"| random policy | - | {entry['mean']:.1f} +- {entry['cr_se']:.1f} |" in text
    assert {r["verdict"] for r in _rows(out / "report" / "report.md").values()} == {"above"}


def test_a_damaged_stored_reference_is_one_line_naming_it(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    fake_sweep(out, steady, seeds=(0,))
    (out / sw.RANDOM_REFERENCE).write_text('{"episodes": 16, "settings": [{"mean": 1}]}')
    with pytest.raises(SystemExit) as info:
        main(["report", str(out)])
    assert info.value.code == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.startswith(f"mira: error: {out / sw.RANDOM_REFERENCE}: not a stored random")


def _csv_text(path: Path) -> list[dict[str, str]]:
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- files that do not parse
@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("metrics.csv", b"episodes,train_return\n8,1.0\n16,garbage\n",
         r"metrics.csv, line 3: column 'train_return' holds 'garbage', not a number"),
        ("metrics.csv", b"episodes,train_return\n8,1.0\n16\n",
         r"metrics.csv, line 3: 1 cell where the header has 2 \(a truncated or damaged row\)"),
        ("episodes.csv", b"episode,env_steps,return\n1,25,3.0\n2,50,4.0,9\n",
         r"episodes.csv, line 3: 4 cells where the header has 3"),
        ("episodes.csv", b"episode,env_steps,return\n1,25,3.0\n2,50,\xff\xfe\n",
         r"episodes.csv, line 3: not UTF-8 text \(byte 39\)"),
        ("summary.json", b"[1, 2, 3]", r"summary.json: holds a JSON list where an object is expected"),
        ("summary.json", b'{"episodes": 120,', r"summary.json: not valid JSON \(line 1, column 18"),
        ("summary.json", b'{"episodes": "many", "env_steps": 1, "wall_time_s": 1}',
         r"summary.json: 'episodes' must be a number, got 'many'"),
        ("summary.json", b'{"episodes": 1, "env_steps": 1, "wall_time_s": 1, "teams": [1]}',
         r"summary.json: 'teams' holds a JSON list where an object"),
        ("config.json", b"\xff{}", r"config.json: not UTF-8 text \(byte 0\)"),
    ],
)  # fmt: skip
def test_a_damaged_file_is_one_line_naming_it(tmp_path, capsys, name, content, message) -> None:
    out = tmp_path / "sweep"
    trials = fake_sweep(out, steady, seeds=(0,))
    bad = sw.trial_dir(out, trials[1]) / name
    bad.write_bytes(content)
    with pytest.raises(SystemExit) as info:
        main(["report", str(out)])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"mira: error: {bad}")
    assert re.search(message, err[0]), err[0]


def test_read_csv_names_the_file_and_line_and_reads_intact_tables(tmp_path) -> None:
    path = tmp_path / "t.csv"
    write_csv(path, [{"a": 1.5, "b": math.nan}, {"a": math.inf}])
    rows = read_csv(path)
    assert rows[0]["a"] == 1.5 and math.isnan(rows[0]["b"]) and math.isnan(rows[1]["b"])
    assert rows[1]["a"] == math.inf
    path.write_bytes(b"")  # an empty file is an empty table
    assert read_csv(path) == []
    path.write_text("a,b\n1,2\n3,4\n5,six\n")
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}, line 4: column 'b' holds"):
        read_csv(path)


def test_intact_runs_still_load_as_before(tmp_path) -> None:
    out = tmp_path / "sweep"
    trials = fake_sweep(out, steady, seeds=(0,))
    runs, missing = load_runs(out)
    assert not missing and [r.trial.name for r in runs] == [t.name for t in trials]
    assert all(r.damage is None and r.returns.size == EPISODES for r in runs)


# ----------------------------------------------------------- arms against mira-w, gap closed
def test_the_report_reads_each_arm_against_mira_w_and_the_gap_it_closes(tmp_path) -> None:
    """Per setting: arm - mira-w with its Welch CI, and (arm - mira-w) / (oracle - mira-w);
    a setting where the oracle gains nothing clear gets no gap (it would be noise over
    noise)."""
    out = tmp_path / "ns"
    # mixture: mira-w ~ 40, mira ~ 70, oracle ~ 100 -> mira closes half the gap.
    # learning: the oracle no better than mira-w -> the gap is undefined.
    level = {("mixture", "mira-w"): 40.0, ("mixture", "mira"): 70.0,
             ("mixture", "masac-oracle"): 100.0, ("learning", "mira-w"): 50.0,
             ("learning", "mira"): 51.0, ("learning", "masac-oracle"): 50.5}  # fmt: skip
    groups = [
        sw.SweepGroup(
            ["mira-w", "mira", "masac-oracle"],
            ["predator_prey"],
            [0, 1, 2, 3],
            {"schedule.episodes": EPISODES},
            tag=tag,
        )
        for tag in ("mixture", "learning")
    ]
    trials = sw.expand(groups)
    sw.write_manifest(out, trials, groups)
    for t in trials:
        run = sw.trial_dir(out, t)
        run.mkdir(parents=True)
        config = {"algo": t.algo, "env": "predator_prey", "env_option": [f"tag={t.tag}"],
                  "seed": t.seed, "schedule": {"episodes": EPISODES, "max_cycles": 25}}  # fmt: skip
        (run / "config.json").write_text(json.dumps(config))
        rng = np.random.default_rng(t.seed)
        rets = level[(t.tag, t.algo)] + (t.seed - 1.5) * 2.0 + rng.normal(0, 0.5, EPISODES)
        write_csv(run / "episodes.csv",
                  [{"episode": i + 1, "env_steps": 25 * (i + 1), "return": float(r)}
                   for i, r in enumerate(rets)], ("episode", "env_steps", "return"))  # fmt: skip
        write_csv(run / "metrics.csv", [{"episodes": 8, "train_return": 1.0}])
        summary = {"episodes": EPISODES, "env_steps": 25 * EPISODES, "wall_time_s": 10.0}
        (run / "summary.json").write_text(json.dumps(summary))
    path = build_report(out, bootstrap=500)
    text = path.read_text()
    assert "### Against mira-w, per setting" in text
    rows = {
        (r["setting"], r["algo"]): r
        for r in csv.DictReader((path.parent / "tables" / "vs_baseline.csv").open())
    }
    assert ("mixture", "mira-w") not in rows  # the baseline is not compared with itself
    mix = rows[("mixture", "mira")]
    assert float(mix["diff"]) == pytest.approx(30.0, abs=0.5)
    assert float(mix["ci_low"]) > 0  # four tight seeds: a clear gain
    assert float(mix["gap_closed"]) == pytest.approx(0.5, abs=0.02)
    assert float(mix["gap_ci_low"]) < 0.5 < float(mix["gap_ci_high"])
    assert not rows[("mixture", "masac-oracle")][
        "gap_closed"
    ]  # the oracle's own is 1 by definition
    learn = re.search(r"\| learning \| mira \|[^\n]*", text)
    assert learn is not None and "undefined (oracle's gain not clear)" in learn.group(0)
    assert "not distinguishable" in learn.group(0)  # 51 against 50 with seed spread 2.6
