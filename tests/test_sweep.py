"""Sweeps: expansion and validation, local runs with resume and retry, the Ray backend,
the report built from a tiny real sweep, and the statistics on data with known answers."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mira_marl import cli
from mira_marl.analysis.report import build_report
from mira_marl.analysis.stats import bootstrap_ci, iqm, summarize
from mira_marl.cli import main
from mira_marl.experiments import sweep as sw
from mira_marl.experiments.profiles import PROFILES
from tests.script_loader import load_script

ROOT = Path(__file__).resolve().parent.parent

# A trial small enough for tests: a few seconds of VDN (or MIRA) training.
TINY = {
    "schedule.episodes": 40,
    "schedule.warmup_steps": 200,
    "logging.eval_every": 0,
    "logging.eval_episodes": 4,
    "logging.log_every": 8,
    "logging.checkpoint_every": 8,
    "logging.progress": "off",
    # Test-sized networks: the trials are processes that train for real, and at the default
    # sizes the report fixture alone took minutes.
    "vdn.hidden": [32, 32],
    "vdn.batch_size": 32,
    "masac.hidden": [32, 32],
    "masac.batch_size": 32,
    "mira.encoder_hidden": 16,
    "mira.model_hidden": [32, 32],
}


def group(**kw) -> sw.SweepGroup:
    base = {"algos": ["vdn"], "envs": ["predator_prey"], "seeds": [0], "set": dict(TINY)}
    return sw.SweepGroup(**{**base, **kw})


# ------------------------------------------------------------------ expansion / validation
def test_expand_products_labels_and_arguments():
    g = group(
        algos=["mira", "vdn"],
        envs=["predator_prey", "cooperative_navigation"],
        seeds=[0, 1, 2],
        grid={"mira.rollout_horizon": [1, 3], "masac.lr_actor": [1e-3, 3e-4]},
    )
    notes: list[str] = []
    trials = sw.expand([g], notes)
    # MIRA reads both grid keys (masac's group too); VDN neither: one trial per seed and env.
    assert len(trials) == 2 * 3 * (2 * 2 + 1)
    assert notes == [
        "group[0]: grid key(s) ['mira.rollout_horizon', 'masac.lr_actor'] do not apply to "
        "vdn: it runs once per seed and env for them"
    ]
    names = [t.name for t in trials]
    assert len(set(names)) == len(names)
    assert sorted(t.label for t in trials if t.algo == "vdn") == ["vdn"] * 6
    t = next(t for t in trials if t.algo == "mira" and t.seed == 2 and "=3_" in t.name + "_")
    assert t.label.startswith("mira mira.rollout_horizon=3 masac.lr_actor=")
    args = t.args()
    assert args[:6] == ["--algo", "mira", "--env", t.env, "--seed", "2"]
    assert args[args.index("--mira.rollout_horizon") + 1] == "3"
    assert args[args.index("--schedule.episodes") + 1] == "40"
    # The same trial listed by two groups runs once.
    assert len(sw.expand([group(), group()])) == 1


def test_undotted_override_keys_are_unknown():
    old = group(algos=["mira"], set={"episodes": 40})
    with pytest.raises(ValueError, match=r"override \(.*\) 'episodes'; did you mean 'schedule"):
        sw.expand([old])


def test_the_help_examples_of_set_and_grid_parse():
    """``mira sweep --help``'s own examples of --set and --grid are valid overrides."""
    doc = cli.sweep.__doc__ or ""
    examples = {
        what: re.search(rf"^\s*{what}: .*?\((.*?)\)", doc, re.M) for what in ("set", "grid")
    }
    assert all(examples.values()), doc
    fixed = sw.parse_assignments(examples["set"][1].split(", "), "set", as_list=False)
    swept = sw.parse_assignments(examples["grid"][1].split(", "), "grid", as_list=True)
    assert fixed and swept
    (g,) = sw.command_line_groups(None, ["mira"], ["predator_prey"], [0], fixed, swept)
    trials = sw.expand([g])
    assert len(trials) == math.prod(len(v) for v in swept.values())
    sw.validate_trials(trials)
    # A preset fixes encoder_input for masac-noise: the key does not apply to it.
    g = group(algos=["mira", "masac-noise"], grid={"mira.encoder_input": ["history", "imagined"]})
    assert sorted(t.label for t in sw.expand([g])) == [
        "masac-noise",
        "mira mira.encoder_input=history",
        "mira mira.encoder_input=imagined",
    ]


def test_flag_args_booleans_and_lists():
    assert sw.flag_args("mira.bootstrap", True) == ["--mira.bootstrap"]
    assert sw.flag_args("mira.bootstrap", False) == ["--mira.no_bootstrap"]
    assert sw.flag_args("masac.hidden", [64, 64]) == ["--masac.hidden", "64", "64"]
    assert sw.flag_args("env_option", ["a=1", "b=2"]) == [
        "--env_option",
        "a=1",
        "--env_option",
        "b=2",
    ]


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"algos": ["mira-x"]}, "algo must be one of"),
        ({"envs": ["simple_spreadd"]}, "simple_spreadd"),
        ({"grid": {"rollout-horizn": [1, 2]}}, "unknown override.*'rollout-horizn'"),
        ({"set": {**TINY, "schedule.episodes": -5}}, "schedule.episodes"),
        (
            {"algos": ["mira"], "set": {**TINY, "mira.rollout_horizon": "five"}},
            "rollout_horizon",
        ),
        ({"set": {**TINY, "seed": 3}}, "set by the sweep itself"),
        ({"set": {**TINY, "--episodes": 3}}, "without dashes"),
    ],
)
def test_bad_sweeps_are_rejected_before_anything_runs(tmp_path, kw, message):
    with pytest.raises(ValueError, match=message):
        sw.run_sweep(tmp_path / "s", [group(**kw)])
    assert not (tmp_path / "s").exists()


def test_unknown_override_suggests_the_flag():
    with pytest.raises(ValueError, match="did you mean"):
        sw.validate_trials(sw.expand([group(grid={"rollout-horizn": [1]})]))


def test_sweep_file_and_group_errors(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        textwrap.dedent(
            """
            [[group]]
            algos = ["mira", "mira-w"]
            envs = ["predator_prey"]
            seeds = [0, 1]
            set = { "schedule.episodes" = 100 }
            grid = { "mira.rollout_horizon" = [1, 5] }

            [[group]]
            algos = "vdn"
            envs = ["cooperative_navigation"]
            seeds = [0]
            """
        )
    )
    groups = sw.load_sweep_file(f)
    # mira: 2 seeds x 2 horizons; mira-w has no rollout horizon: 2; vdn: 1.
    assert len(sw.expand(groups)) == 2 * 2 + 2 + 1
    f.write_text('algos = ["vdn"]\nenvs = ["predator_prey"]\nseeds = [0]\nseed = 1\n')
    with pytest.raises(ValueError, match="unknown key"):
        sw.load_sweep_file(f)
    f.write_text('algos = ["vdn"]\nenvs = ["predator_prey"]\n')
    with pytest.raises(ValueError, match="missing 'seeds'"):
        sw.load_sweep_file(f)
    with pytest.raises(ValueError, match=r"grid\.rollout-horizon must be a non-empty list"):
        sw.SweepGroup.from_dict(
            {
                "algos": ["mira"],
                "envs": ["predator_prey"],
                "seeds": [0],
                "grid": {"rollout-horizon": 3},
            }
        )


def test_reproduce_profiles_cover_the_paper():
    for make in (PROFILES["quick"], PROFILES["paper"]):
        trials = sw.expand(make())
        sw.validate_trials(trials)
        algos = {t.algo for t in trials}
        assert {"mira", "maddpg", "coma", "maac", "vdn", "mira-w", "mira-q", "mira-i"} <= algos
        assert {t.env for t in trials} == {"predator_prey", "cooperative_navigation"}
        # Table 5's H is an imagination horizon: the sweep runs the preset that imagines, on
        # predator-prey only, with every H of the paper's grid and the self-adjusted one.
        sweep = [t for t in trials if t.algo == "mira-literal"]
        assert {dict(t.overrides)["mira.rollout_horizon"] for t in sweep} == {1, 3, 5, 10, "auto"}
        assert {t.env for t in sweep} == {"predator_prey"}
        assert not any(
            "mira.rollout_horizon" in dict(t.overrides) for t in trials if t.algo == "mira"
        )
    paper = sw.expand(PROFILES["paper"]())
    assert {t.seed for t in paper} == set(range(5))
    eps = {t.env: dict(t.overrides)["schedule.episodes"] for t in paper}
    assert eps == {"predator_prey": 50_000, "cooperative_navigation": 40_000}


def test_nonstationary_profiles_tag_their_settings():
    from mira_marl.experiments.profiles import HELD_OUT, TRAIN_POOL

    for name, seeds, episodes in (("nonstationary", 2, 1000), ("nonstationary-full", 5, 5000)):
        trials = sw.expand(PROFILES[name]())
        sw.validate_trials(trials)
        # Seven arms in the mixture settings; the oracle needs a hidden type, so six
        # against the learning prey.
        assert len(trials) == (7 + 7 + 6) * seeds
        assert {t.tag for t in trials} == {"mixture", "switching", "learning"}
        arms = {"mira", "mira-literal", "mira-w", "maddpg", "masac-noise", "masac-rnn"}
        for tag in ("mixture", "switching"):
            assert {t.algo for t in trials if t.tag == tag} == arms | {"masac-oracle"}
        assert {t.algo for t in trials if t.tag == "learning"} == arms
        assert {dict(t.overrides)["schedule.episodes"] for t in trials} == {episodes}
        assert len({t.name for t in trials}) == len(trials)  # settings never share a directory
    mix = next(t for t in trials if t.tag == "mixture" and t.algo == "mira")
    assert mix.label == "mira @mixture" and mix.name == "predator_prey__mixture__mira__s0"
    args = mix.args()
    # Repeatable flags are given once per value, as mira train takes them.
    assert args.count("--env_option") == 2 and "prey_policy=mixture" in args
    assert HELD_OUT not in str(dict(mix.overrides)) and all(t in str(args) for t in TRAIN_POOL)
    learning = next(t for t in trials if t.tag == "learning")
    assert learning.args()[-4:] == ["--env_option", "prey_policy=None", "--team_algo", "prey=masac"]


def test_nonstationary_suite_chunks_are_the_full_profile_exactly():
    """results/nonstationary/sweeps/ splits the suite into chunks that fit a session; their
    trials together must be the profile's, each once, with the same name and the same
    mira train arguments (so a kept run is the profile's trial whichever chunk ran it)."""
    chunks = sorted((ROOT / "results/nonstationary/sweeps").glob("*.toml"))
    assert chunks
    from_chunks = [t for path in chunks for t in sw.expand(sw.load_sweep_file(path))]
    profile = sw.expand(PROFILES["nonstationary-full"]())
    assert len(from_chunks) == len({t.name for t in from_chunks})  # no trial in two chunks
    assert {t.name: t.args() for t in from_chunks} == {t.name: t.args() for t in profile}
    assert {t.name: t.label for t in from_chunks} == {t.name: t.label for t in profile}


def test_cli_sweep_errors_exit_2(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "sweep",
                "--algos",
                "vdn",
                "--envs",
                "predator_prey",
                "--grid",
                "episodes",
                "--out",
                str(tmp_path / "x"),
            ]
        )
    assert exc.value.code == 2
    assert "key=value" in capsys.readouterr().err


# ------------------------------------------------------------------------------ statistics
def test_iqm_known_answers():
    assert iqm([1, 2, 3, 4, 100, 200, 300, 400]) == pytest.approx((3 + 4 + 100 + 200) / 4)
    assert iqm([5.0]) == 5.0
    assert iqm([1, 2, 3]) == 2.0  # floor(3/4) = 0 cut: the mean
    assert iqm([0, 10, 10, 1000]) == 10.0


def test_bootstrap_ci_known_answers():
    assert bootstrap_ci([3.0, 3.0, 3.0]) == (3.0, 3.0)
    assert bootstrap_ci([7.0]) == (7.0, 7.0)
    rng = np.random.default_rng(1)
    x = rng.normal(10.0, 2.0, size=400)
    lo, hi = bootstrap_ci(x, resamples=4000)
    half = 1.96 * x.std() / np.sqrt(x.size)  # the normal-theory interval it should match
    assert lo == pytest.approx(x.mean() - half, abs=0.05)
    assert hi == pytest.approx(x.mean() + half, abs=0.05)
    lo_i, hi_i = bootstrap_ci(x, statistic="iqm", resamples=2000)
    assert lo_i < iqm(x) < hi_i
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(x, confidence=1.5)
    s = summarize([1.0, 2.0, 3.0])
    assert s["n"] == 3 and s["mean"] == 2.0 and s["std"] == pytest.approx(np.std([1, 2, 3]))
    assert 1.0 <= s["ci_low"] <= 2.0 <= s["ci_high"] <= 3.0


# ---------------------------------------------------------------------------- local runs
def _rows(run: Path) -> list[int]:
    with open(run / "metrics.csv") as f:
        return [int(r["episodes"]) for r in csv.DictReader(f)]


def _kill_sweep_mid_run(out: Path, g: sw.SweepGroup, batch_seeds: bool) -> Path:
    """Run the sweep in a process of its own and SIGKILL it (and its trials' sweep)
    soon after seed 0's first checkpoint; returns seed 0's trial directory."""
    code = (
        "from mira_marl.experiments import sweep as sw; import json, sys; "
        "g = sw.SweepGroup(**json.loads(sys.argv[1])); "
        f"sw.run_sweep({str(out)!r}, [g], jobs=1, batch_seeds={batch_seeds})"
    )
    payload = json.dumps({"algos": g.algos, "envs": g.envs, "seeds": g.seeds, "set": g.set})
    proc = subprocess.Popen([sys.executable, "-c", code, payload], start_new_session=True)
    first = out / "trials" / "predator_prey__vdn__s0"
    deadline = time.time() + 120
    while time.time() < deadline and not list((first / "checkpoints").glob("ckpt_*.pt")):
        time.sleep(0.2)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep, mid-run
    proc.wait()
    return first


def test_a_seed_batch_resumed_without_batch_seeds_stays_batched(tmp_path, capsys):
    """A sweep resumed without --batch-seeds continues its unfinished seed batches as
    batches (one process, from the newest checkpoint all its seeds have)."""
    out = tmp_path / "sweep"
    g = group(seeds=[0, 1], set={**TINY, "schedule.episodes": 160})
    member = _kill_sweep_mid_run(out, g, batch_seeds=True)
    assert member.is_symlink() and not (member / "summary.json").exists()

    lines: list[str] = []
    result = sw.run_sweep(out, [g], jobs=2, echo=lines.append)  # no batch_seeds
    assert result.ok
    assert "resume seed-batched" in capsys.readouterr().err
    assert any("1 seed batch(es), 1 processes" in line for line in lines)
    assert (
        not (out / "logs" / "predator_prey__vdn__s1.log").is_file()
        or (out / "logs" / "predator_prey__vdn__s1.log").is_symlink()
    )  # no attempt of its own: it ran in the batch


def test_sweep_runs_skips_and_resumes_an_interrupted_trial(tmp_path):
    out = tmp_path / "sweep"
    g = group(seeds=[0, 1], set={**TINY, "schedule.episodes": 160})
    first = _kill_sweep_mid_run(out, g, batch_seeds=False)
    assert not (first / "summary.json").exists()

    result = sw.run_sweep(out, [g], jobs=2, echo=lambda s: None)
    assert result.ok and sorted(result.done) == ["predator_prey__vdn__s0", "predator_prey__vdn__s1"]
    log = (out / "logs" / "predator_prey__vdn__s0.log").read_text()
    assert "--resume" in log  # continued from its checkpoint, not restarted
    rows = _rows(first)
    assert rows == sorted(set(rows)) and rows[-1] == 160  # no metric row lost or repeated
    status = json.loads((out / "status.json").read_text())
    assert all(s["state"] == "done" for s in status.values())

    again = sw.run_sweep(out, [g], echo=lambda s: None)
    assert sorted(again.skipped) == sorted(again.done)
    # A directory holding another sweep is refused.
    with pytest.raises(ValueError, match="holds another sweep"):
        sw.run_sweep(out, [group(algos=["coma"], seeds=[5])])


FAIL_ONCE = """
import os, sys
_target, _marker = os.environ.get("MIRA_TEST_FAIL_ONCE", ":").split(":", 1)
if _target and any(_target in a for a in sys.argv) and "train" in sys.argv and not os.path.exists(_marker):
    open(_marker, "w").close()
    sys.stderr.write("injected failure\\n")
    os._exit(3)
"""


def _fail_once_env(tmp_path: Path, target: str, monkeypatch) -> None:
    """Every Python process started from here on fails once when its arguments name
    ``target`` (via sitecustomize on PYTHONPATH), as a crashed trial would."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(FAIL_ONCE)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("MIRA_TEST_FAIL_ONCE", f"{target}:{tmp_path / 'failed-once'}")


def test_a_finished_trials_time_counts_attempts_the_sweep_did_not_see(tmp_path):
    """status.json's wall_s of a finished trial: the run's own training time over all its
    attempts (summary.json) where that is more than the attempts this sweep timed, as
    after one that died with its sweep; else the sweep's count."""
    trial = sw.Trial("t", "vdn", "predator_prey", 0, "vdn", ())
    for own, expect in ((3600.0, 3600.0), (1.0, 2.5)):
        out = tmp_path / f"sweep-{own}"
        state = sw.SweepState(out, [trial])

        def launch(cmd, log, own=own, out=out):  # the attempt: 2.5 s by this sweep's clock
            run = sw.trial_dir(out, trial)
            run.mkdir(parents=True, exist_ok=True)
            (run / "summary.json").write_text(json.dumps({"wall_time_s": own}))
            return 0, 2.5, ""

        assert sw._attempt_loop(out, trial, state, 1, 0, lambda s: None, launch) is None
        status = json.loads((out / "status.json").read_text())["t"]
        assert status["state"] == "done" and status["wall_s"] == expect


def test_failed_trial_is_retried_then_reported(tmp_path, monkeypatch):
    _fail_once_env(tmp_path, "vdn__s1", monkeypatch)
    out = tmp_path / "sweep"
    g = group(seeds=[0, 1])
    result = sw.run_sweep(out, [g], jobs=2, max_retries=1, echo=lambda s: None)
    assert result.ok
    status = json.loads((out / "status.json").read_text())
    assert status["predator_prey__vdn__s1"]["attempts"] == 2
    assert status["predator_prey__vdn__s0"]["attempts"] == 1
    assert "injected failure" in (out / "logs" / "predator_prey__vdn__s1.log").read_text()
    # Without retries the failure is reported and the trial after it still runs (one
    # worker, the failing seed first).
    (tmp_path / "failed-once").unlink()
    out2 = tmp_path / "sweep2"
    result = sw.run_sweep(out2, [group(seeds=[1, 0])], jobs=1, max_retries=0, echo=lambda s: None)
    assert list(result.failed) == ["predator_prey__vdn__s1"]
    assert result.done == ["predator_prey__vdn__s0"]
    logs = out2 / "logs"
    assert (logs / "predator_prey__vdn__s1.log").stat().st_mtime <= (
        logs / "predator_prey__vdn__s0.log"
    ).stat().st_mtime  # s0 ran after the failure


# ------------------------------------------------------------------------------ Ray backend
# One worker runs every Ray test: two private clusters at once would each see the
# other's sockets and processes.
@pytest.mark.xdist_group("ray")
def test_ray_backend_local_cluster_with_retry(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    _fail_once_env(tmp_path, "vdn__s1", monkeypatch)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    out = tmp_path / "sweep"
    msgs: list[str] = []
    result = sw.run_sweep(
        out, [group(seeds=[0, 1])], backend="ray", max_retries=1, echo=msgs.append
    )
    assert result.ok, msgs
    assert any(m.startswith("ray cluster:") for m in msgs)
    status = json.loads((out / "status.json").read_text())
    assert status["predator_prey__vdn__s1"]["attempts"] == 2
    for name in ("predator_prey__vdn__s0", "predator_prey__vdn__s1"):
        assert (out / "trials" / name / "summary.json").exists()


# ------------------------------------------------------------------------------- report
def tiny_sweep_groups() -> list[sw.SweepGroup]:
    mira_set = {
        **TINY,
        "schedule.episodes": 32,
        "logging.log_every": 4,
        "mira.diagnostics_every": 0,
        "mira.probe_every": 20,
        "mira.probe_samples": 256,
        "mira.world_model": "always",  # as the reproduce profiles: the opponent-loss figure
    }
    groups = [
        group(algos=["vdn"], seeds=[0, 1]),
        group(algos=["mira", "mira-w"], seeds=[0, 1], set=mira_set),
        group(algos=["mira"], seeds=[0, 1], set=mira_set, grid={"mira.rollout_horizon": [2]}),
        # The profiles' Table 5 sweep: the imagining preset, a fixed H and the self-adjusted one.
        group(
            algos=["mira-literal"],
            seeds=[0],
            set={**mira_set, "mira.horizon_every": 4, "mira.max_rollout_horizon": 3},
            grid={"mira.rollout_horizon": [2, "auto"]},
        ),
    ]
    return groups


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "sweep"
    # Seed-batched, as a user's sweep of this shape would run (6 processes instead of 10);
    # the report of unbatched trials is the nonstationary sweep's test below.
    lines: list[str] = []
    assert sw.run_sweep(out, tiny_sweep_groups(), echo=lines.append, batch_seeds=True).ok
    (out.parent / "echo.txt").write_text("\n".join(lines))
    return out


def test_report_from_a_tiny_real_sweep(tiny_sweep):
    path = build_report(tiny_sweep, bootstrap=500)
    text = path.read_text()
    rep = path.parent
    for heading in (
        "Convergence (Tables 2-3)",
        "Rollout horizon H of mira (Table 5)",
        "Rollout horizon H of mira-literal (Table 5)",
        "Self-adjusted rollout horizon of mira-literal",
        "Ablations (Table 4)",
        "Information in z",
        "## Cost",
        "## Provenance",
    ):
        assert heading in text
    assert "Runs trained by: 0.1.0 at " in text
    for fig in (
        "curves",
        "ablation_curves",
        "box",
        "opponent_loss",
        "h_sweep_mira",
        "z_probe_gain",
    ):
        assert (rep / "figures" / f"{fig}_predator_prey.png").stat().st_size > 1000
    for fig in ("h_sweep_mira-literal", "h_auto_mira-literal"):
        assert (rep / "figures" / f"{fig}_predator_prey.png").stat().st_size > 1000
    # The auto run's H per fifth of its episodes: a table in the report and tables/h_auto.csv.
    auto = "predator_prey__mira-literal__mira.rollout_horizon=auto__s0"
    assert f"Self-adjusted H of `{auto}` per fifth of its episodes" in text
    with open(rep / "tables" / "h_auto.csv") as f:
        spans = list(csv.DictReader(f))
    assert {s["trial"] for s in spans} == {auto} and 1 <= len(spans) <= 5
    for s in spans:  # capped at --mira.max_rollout_horizon 3, at least 1
        for a in ("adversary_0", "adversary_1", "adversary_2"):
            assert 1 <= float(s[f"h_min/{a}"]) <= float(s[f"h_mean/{a}"]) <= 3
    # The literal sweep's table lists the fixed H first and auto last.
    section = text.split("Rollout horizon H of mira-literal (Table 5)")[1]
    assert "| process s per run | vs random |" in section.split("\n\n")[1]
    rows = [line.split("|")[1].strip() for line in section.split("\n\n")[1].splitlines()[2:]]
    assert rows == ["2", "auto"]
    with open(rep / "tables" / "runs.csv") as f:
        runs = list(csv.DictReader(f))
    assert len(runs) == 10
    # A seed batch's members share its wall time: each run's cost is its share, and the
    # total counts each process once (the literal sweep's two trials ran alone).
    for r in runs:
        alone = r["variant"].startswith("mira-literal")
        assert int(r["seeds_in_process"]) == (1 if alone else 2), r["trial"]
        share = float(r["wall_time_s"]) / int(r["seeds_in_process"])  # summaries round to 0.01
        assert float(r["process_s"]) == pytest.approx(share, abs=0.01), r["trial"]
    total = sum(float(r["process_s"]) for r in runs)
    assert f"Total process time of all runs: {total:.0f} s" in text
    assert total < sum(float(r["wall_time_s"]) for r in runs)
    with open(rep / "tables" / "convergence.csv") as f:
        conv = {r["variant"]: r for r in csv.DictReader(f)}
    assert {
        "vdn",
        "mira",
        "mira-w",
        "mira mira.rollout_horizon=2",
        "mira H=2 (H sweep)",
        "mira H=5 (H sweep)",
        "mira-literal H=2 (H sweep)",
        "mira-literal H=auto (H sweep)",
    } <= set(conv)
    # The table's CR is the mean over seeds of each run's last-100-episode mean.
    crs = []
    for s in (0, 1):
        with open(tiny_sweep / "trials" / f"predator_prey__vdn__s{s}" / "episodes.csv") as f:
            crs.append(np.mean([float(r["return"]) for r in csv.DictReader(f)][-100:]))
    assert float(conv["vdn"]["cr_mean"]) == pytest.approx(np.mean(crs), abs=1e-3)
    assert (
        float(conv["vdn"]["cr_ci_low"])
        <= float(conv["vdn"]["cr_mean"])
        <= float(conv["vdn"]["cr_ci_high"])
    )
    # The random reference: measured by the sweep when it finished, read by the report.
    stored = json.loads((tiny_sweep / sw.RANDOM_REFERENCE).read_text())
    (entry,) = stored["settings"]  # every trial trains in one setting
    assert stored["episodes"] == entry["episodes"] == sw.RANDOM_EPISODES
    assert stored["provenance"]["version"] and stored["not_measured"] == []
    assert f"| random policy | - | {entry['mean']:.1f} +- {entry['cr_se']:.1f} |" in text
    assert float(conv["vdn"]["random_cr"]) == pytest.approx(entry["mean"], rel=1e-5)
    from mira_marl.training.config import TrainConfig, from_dict
    from mira_marl.training.evaluation import random_reference

    direct = random_reference(from_dict(TrainConfig, entry["setting"]), sw.RANDOM_EPISODES)
    assert {k: entry[k] for k in direct} == direct  # the measurement, stored as made


def forbid_simulation(monkeypatch) -> None:
    """Building an env, or evaluating a policy or the random one, raises: what a report
    must never do."""
    from mira_marl.analysis import crossplay
    from mira_marl.envs.mpe import MPEVecEnv
    from mira_marl.envs.pettingzoo_adapters import PettingZooVecEnv
    from mira_marl.training import evaluation

    def refuse(*args, **kwargs):
        raise AssertionError("the report built an env or ran a policy")

    for cls in (MPEVecEnv, PettingZooVecEnv):
        monkeypatch.setattr(cls, "__init__", refuse)
    for owner, name in (
        (evaluation, "random_reference"),
        (evaluation, "random_returns"),
        (evaluation, "rollout_steps"),
        (crossplay, "crossplay"),
        (crossplay, "adaptation"),
    ):
        monkeypatch.setattr(owner, name, refuse)


def test_the_report_of_a_sweep_directory_builds_no_env(tiny_sweep, tmp_path, monkeypatch):
    """A report is a function of the sweep directory: with every env refusing to be built
    (and every evaluation to run) it is written, and it is the same report."""
    before = build_report(tiny_sweep, out=tmp_path / "a", bootstrap=100).read_text()
    forbid_simulation(monkeypatch)
    after = build_report(tiny_sweep, out=tmp_path / "b", bootstrap=100).read_text()
    assert after == before and "| random policy | - | " in after
    assert "Random reference not measured" not in after


def test_horizon_intervals_on_a_known_trace():
    """The self-adjusted H per fifth of a run: span means and minima per agent, the error
    columns, the last span holding the final row, and spans without rows left out."""
    from mira_marl.analysis.report import RunRecord, horizon_intervals

    metrics = [
        {"episodes": 100.0, "model/horizon/a": 1.0, "model/horizon/b": 1.0,
         "model/k_step_error/1": 0.1, "model/k_step_error/3": 0.3},
        {"episodes": 150.0, "model/horizon/a": 3.0, "model/horizon/b": 2.0,
         "model/k_step_error/1": 0.3, "model/k_step_error/3": 0.5},
        # 200-400: no rows; 400-600 and 800-1000 below
        {"episodes": 400.0, "model/horizon/a": 3.0, "model/horizon/b": 3.0,
         "model/k_step_error/1": 0.2, "model/k_step_error/3": 0.4},
        {"episodes": 900.0, "model/horizon/a": 2.0, "model/horizon/b": 3.0},
        {"episodes": 1000.0, "model/horizon/a": 3.0, "model/horizon/b": 3.0},
    ]  # fmt: skip
    trial = sw.Trial("t", "mira-literal", "predator_prey", 0, "mira-literal", ())
    run = RunRecord(trial, Path("."), {"episodes": 1000}, {}, np.zeros(1), metrics, {})
    spans = horizon_intervals(run)
    assert [(s["lo"], s["hi"]) for s in spans] == [(0, 200), (400, 600), (800, 1000)]
    first, _, last = spans
    assert first["h_mean/a"] == 2.0 and first["h_min/a"] == 1.0
    assert first["h_mean/b"] == 1.5 and first["h_min/b"] == 1.0
    assert first["error_1"] == pytest.approx(0.2) and first["error_longest"] == pytest.approx(0.4)
    assert first["longest_k"] == 3
    assert last["h_mean/a"] == 2.5 and last["h_min/a"] == 2.0  # episode 1000 is in it
    assert np.isnan(last["error_1"])  # no error logged in that span


def test_report_cli_and_unfinished_trials(tiny_sweep, tmp_path, capsys):
    main(["report", str(tiny_sweep), "--out", str(tmp_path / "r"), "--sigma", "5", "--last", "10"])
    assert "report:" in capsys.readouterr().out
    assert "sigma 5" in (tmp_path / "r" / "report.md").read_text()
    with pytest.raises(SystemExit) as exc:
        main(["report", str(tmp_path)])
    assert exc.value.code == 2
    assert "not a sweep directory" in capsys.readouterr().err


def test_cli_dry_runs_list_valid_trials(capsys, tmp_path):
    main(
        [
            "sweep",
            "--algos",
            "mira",
            "--envs",
            "predator_prey",
            "--seeds",
            "0",
            "1",
            "--grid",
            "mira.rollout_horizon=1,3",
            "--set",
            "schedule.episodes=100",
            "--dry-run",
        ]
    )
    out = capsys.readouterr().out
    assert "4 trials (valid)" in out and "--mira.rollout_horizon 3" in out
    assert "--schedule.episodes 100" in out
    main(["reproduce", "--profile", "quick", "--dry-run"])
    assert f"{len(sw.expand(PROFILES['quick']()))} trials (valid)" in capsys.readouterr().out
    assert not (tmp_path / "sweeps").exists()


# ------------------------------------------------------------------------------ signals
def _alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper counts as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _trial_pids(out: Path, names: list[str], timeout: float = 120) -> list[int]:
    """The PIDs holding the trials' run-dir locks, once every trial has logged a row."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        dirs = [out / "trials" / n for n in names]
        if all((d / "metrics.csv").exists() for d in dirs):
            return [int((d / ".lock").read_text().split()[0]) for d in dirs]
        time.sleep(0.1)
    raise AssertionError(f"trials did not start: {list((out / 'trials').glob('*'))}")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_to_a_sweep_checkpoints_its_trials_and_leaves_no_orphans(tmp_path):
    out = tmp_path / "sweep"
    long = ["--set", "schedule.episodes=100000", "--set", "schedule.warmup_steps=100000",
            "--set", "logging.eval_every=0"]  # fmt: skip
    cmd = [sys.executable, "-m", "mira_marl.cli", "sweep", "--algos", "masac", "--envs",
           "predator_prey", "--seeds", "0", "1", *long, "--set", "logging.log_every=8",
           "--set", "masac.hidden=[16]", "--jobs", "2", "--out", str(out), "--no-report"]  # fmt: skip
    names = ["predator_prey__masac__s0", "predator_prey__masac__s1"]
    sweep = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids = _trial_pids(out, names)
    assert all(_alive(p) for p in pids)
    sweep.send_signal(signal.SIGTERM)
    _, err = sweep.communicate(timeout=180)
    assert sweep.returncode == 143, err
    assert f"continue with: mira sweep --resume {out}" in err.strip().splitlines()[-1]
    assert not any(_alive(p) for p in pids)  # the trials ended with the sweep
    status = json.loads((out / "status.json").read_text())
    assert [status[n]["state"] for n in names] == ["interrupted", "interrupted"]
    for n in names:  # each checkpointed the step it was stopped at
        assert list((out / "trials" / n / "checkpoints").glob("ckpt_*.pt"))
        assert "SIGTERM: stopped at episode" in (out / "logs" / f"{n}.log").read_text()

    # SIGKILL cannot be caught: the trials still end, because they asked the kernel for
    # SIGTERM when their sweep dies, and they checkpoint then too.
    again = subprocess.Popen(
        [sys.executable, "-m", "mira_marl.cli", "sweep", "--resume", str(out), "--no-report"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline:
        logs = [(out / "logs" / f"{n}.log").read_text() for n in names]
        if all(log.count("resumed") >= 1 for log in logs):
            break
        time.sleep(0.1)
    pids = [int((out / "trials" / n / ".lock").read_text().split()[0]) for n in names]
    again.kill()
    again.wait()
    deadline = time.time() + 60
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)


def _kept_runs_give_the_same_evaluations(out: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    """Each mixture and switching run stored its own part of the evaluations; kept with
    its tables (keep_runs.py) and restored without checkpoints (restore_sweep.py), the
    runs give the sweep's crossplay and adaptation again, number for number, and the
    restored sweep measures the same random reference as the sweep stored."""
    from mira_marl.analysis import crossplay as cp
    from mira_marl.analysis import team_crossplay as tc

    # Simulation is allowed again (the random reference is measured), at the sizes the
    # sweep's evaluations were stored with.
    monkeypatch.undo()
    monkeypatch.setattr(cp, "SWEEP_EPISODES", 4)
    monkeypatch.setattr(tc, "RANDOM_EPISODES", 16)
    from mira_marl.experiments.keep import (
        EVALUATIONS,
        RUN_ADAPTATION,
        RUN_AGAINST_PREY,
        RUN_CROSSPLAY,
    )

    trials = sw.load_manifest(out)[1]
    for t in trials:
        run = sw.trial_dir(out, t)
        want = {
            "mixture": {RUN_CROSSPLAY},
            "switching": {RUN_ADAPTATION},
            "learning": {RUN_AGAINST_PREY},  # random predators against its trained prey
        }[t.tag]
        assert {n for n in EVALUATIONS if (run / n).exists()} == want, t.name
    keep_runs, restore_sweep = load_script("keep_runs"), load_script("restore_sweep")
    kept, back = tmp_path / "kept", tmp_path / "restored"
    keep_runs.main([str(out), str(kept), "--name", "{tag}-{algo}-s{seed}", "--evaluate"])
    assert (kept / "mixture-maddpg-s0" / RUN_CROSSPLAY).exists()
    assert not list(kept.rglob("*.pt"))  # tables and evaluations, no checkpoints
    groups, _ = sw.load_manifest(out)
    file = tmp_path / "ns.json"
    file.write_text(json.dumps({"group": [g.__dict__ for g in groups]}))
    capsys.readouterr()
    restore_sweep.main(
        [str(kept), str(back), "--name", "{tag}-{algo}-s{seed}", "--file", str(file)]
    )
    printed = capsys.readouterr().out
    assert f"stored: {back / 'crossplay' / 'crossplay.md'}" in printed
    reference = [json.loads((d / sw.RANDOM_REFERENCE).read_text()) for d in (out, back)]
    assert reference[0]["settings"] == reference[1]["settings"] and reference[1]["settings"]
    # The learning prey's random reference, read from the kept runs as from the live ones
    # (stored there when the sweep ended; nothing is played again).
    live = [sw.trial_dir(out, t) for t in trials if t.tag == "learning"]
    refs = [
        tc.random_against_second_team(runs, episodes=tc.RANDOM_EPISODES, stored=True)
        for runs in (live, sorted(kept.glob("learning-*")))
    ]
    assert len(refs[1]["runs"]) == len(live) == 2
    assert [r["returns"] for r in refs[0]["runs"]] == [r["returns"] for r in refs[1]["runs"]]
    assert refs[0]["mean"] == refs[1]["mean"]
    for name in ("crossplay", "adaptation"):
        a = json.loads((out / name / f"{name}.json").read_text())
        b = json.loads((back / name / f"{name}.json").read_text())
        key = "rows" if name == "crossplay" else "teams"
        assert a[key] == b[key] and a["sources"] == b["sources"]
    # A kept run without its evaluation, and without a checkpoint to make it: an error
    # naming the run, not a gap in the heatmap.
    (kept / "mixture-maddpg-s0" / RUN_CROSSPLAY).unlink()
    again = tmp_path / "restored-again"
    with pytest.raises(SystemExit) as exc:
        restore_sweep.main(
            [str(kept), str(again), "--name", "{tag}-{algo}-s{seed}", "--file", str(file)]
        )
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "has no checkpoint and no eval_crossplay.json" in err and "mixture__maddpg__s0" in err


def test_report_of_a_tiny_nonstationary_sweep(tmp_path, monkeypatch, capsys):
    from mira_marl.analysis import crossplay as cp
    from mira_marl.analysis import team_crossplay as tc
    from mira_marl.experiments.profiles import nonstationary_settings

    out = tmp_path / "ns"
    tiny = {**TINY, "schedule.episodes": 24, "masac.hidden": [16], "masac.batch_size": 32}
    groups = [
        sw.SweepGroup(["mira-w", "maddpg"], ["predator_prey"], [0], {**tiny, **flags}, tag=tag)
        for tag, flags in nonstationary_settings().items()
    ]
    assert sw.run_sweep(out, groups, jobs=2, echo=lambda s: None).ok
    # The library's run_sweep stores the random reference; crossplay and adaptation are
    # mira sweep's (crossplay.evaluate_sweep): until they are stored the report says so.
    text = build_report(out, bootstrap=200).read_text()
    for name in ("crossplay", "adaptation"):
        assert f"holds no {name}/{name}.json; `mira sweep --resume {out}` evaluates" in text
    assert "No stored random reference against the trained prey in 2 run(s)" in text
    monkeypatch.setattr(cp, "SWEEP_EPISODES", 4)
    monkeypatch.setattr(tc, "RANDOM_EPISODES", 16)
    main(["sweep", "--resume", str(out), "--no-report"])
    printed = capsys.readouterr().out
    assert f"stored: {out / 'crossplay' / 'crossplay.md'}" in printed
    assert f"stored: {out / 'adaptation' / 'adaptation.md'}" in printed
    assert cp.evaluate_sweep(out) == []  # stored from the same runs and settings: kept
    forbid_simulation(monkeypatch)  # the report only reads what is stored
    path = build_report(out, bootstrap=200)
    text = path.read_text()
    rep = path.parent
    assert "4 evaluation episodes per run and type" in text and "computed from other" not in text
    assert "## Non-stationary opponents" in text
    assert (
        "| algorithm | CR mixture | CR switching | CR learning | prey CR learning "
        "| random vs its prey learning |" in text
    )
    assert "No stored random reference against the trained prey" not in text
    # Crossplay plays the default pool's types (none met in training: the suite trains
    # on the shy pool) and the trained ones; adaptation has its table and figure.
    from mira_marl.experiments.profiles import HELD_OUT, TRAIN_POOL

    assert "never met: random, flee, still, circle, landmark" in text and HELD_OUT in text
    assert all(f"| {t} " in text or f" {t} |" in text for t in TRAIN_POOL)
    assert (rep / "crossplay" / "crossplay.png").exists()
    assert "Adaptation after a switch" in text and (rep / "adaptation" / "adaptation.png").exists()
    table = list(csv.DictReader((rep / "tables" / "nonstationary.csv").read_text().splitlines()))
    assert {(r["setting"], r["team"]) for r in table} >= {
        ("learning", "prey"),
        ("learning", "random predators"),
        ("mixture", "predators"),
    }
    # Its value is each run's stored reference, averaged over the seeds.
    stored = [
        np.mean(
            json.loads((sw.trial_dir(out, t) / "eval_random_against_prey.json").read_text())[
                "returns"
            ]
        )
        for t in sw.load_manifest(out)[1]
        if t.tag == "learning" and t.algo == "maddpg"
    ]
    row = next(r for r in table if r["team"] == "random predators" and r["algo"] == "maddpg")
    assert float(row["mean"]) == pytest.approx(float(np.mean(stored)), abs=1e-6)
    # A learning-prey run's CR is the predators' (the sum of both sides means little).
    learn = json.loads(
        (out / "trials" / "predator_prey__learning__mira-w__s0" / "summary.json").read_text()
    )
    runs_csv = {
        r["trial"]: r
        for r in csv.DictReader((rep / "tables" / "runs.csv").read_text().splitlines())
    }
    assert float(runs_csv["predator_prey__learning__mira-w__s0"]["cr"]) == pytest.approx(
        learn["teams"]["predators"]["convergence_reward"], abs=1e-4
    )
    _kept_runs_give_the_same_evaluations(out, tmp_path, capsys, monkeypatch)
    # A stored evaluation made from other runs than the finished ones is flagged.
    stored = out / "crossplay" / "crossplay.json"
    data = json.loads(stored.read_text())
    data["sources"]["trials"]["maddpg"] = []
    stored.write_text(json.dumps(data))
    text = build_report(out, bootstrap=200).read_text()
    line = "computed from other runs than the sweep's finished ones (crossplay/crossplay.json)"
    assert f"{line}: `mira sweep --resume {out}` computes them again" in text
    # A run that probes z for the prey's type (MIRA's) is listed with its late mean:
    # here the probe values are written into a run's metrics by hand.
    assert "What z knows of the prey's type" not in text  # no run here probes z
    run = out / "trials" / "predator_prey__mixture__maddpg__s0"
    rows = list(csv.DictReader((run / "metrics.csv").read_text().splitlines()))
    for i, r in enumerate(rows):  # 0.01, 0.02, ... over the rows; the report takes the late half
        r["z/probe_gain/prey_type"] = f"{0.01 * (i + 1):.2f}"
    with (run / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    late = [0.01 * (i + 1) for i, r in enumerate(rows) if float(r["episodes"]) >= 12]
    text = build_report(out, bootstrap=200).read_text()
    assert "### What z knows of the prey's type, per run" in text
    # Without its stored random reference the random row says so, not "nan".
    (out / sw.RANDOM_REFERENCE).unlink()
    text = build_report(out, bootstrap=200).read_text()
    assert "| random policy | not measured | not measured | not measured | - | - |" in text
    assert f"| mixture | maddpg | 0 | {np.mean(late):+.4f} [" in text


# ------------------------------------------------------------------------- seed batches
def test_batch_seeds_batches_mira_only_where_its_settings_allow():
    """MIRA's seeds batch with the world model trained (the paper profile's
    ``world_model=always``), read (mira-literal) or making data (``model_data``), and
    against a prey that learns with another algorithm (``team_algo``)."""
    groups = [
        group(algos=["mira"], seeds=[0, 1], grid={"mira.world_model": ["auto", "always"]}),
        group(algos=["mira-literal"], seeds=[0, 1]),
        group(algos=["mira"], seeds=[0, 1], grid={"mira.model_data": [True]}),
        group(
            algos=["mira"],
            seeds=[0, 1],
            set={**TINY, "team_algo": ["prey=masac"], "env_option": ["prey_policy=None"]},
        ),
    ]
    units = sw.seed_batches(None, sw.expand(groups))
    batches = [u for u in units if isinstance(u, sw.SeedBatch)]
    assert len(units) == 5 and len(batches) == 5
    assert all([t.seed for t in b.trials] == [0, 1] for b in batches)
    assert [b.trials[0].algo for b in batches] == ["mira", "mira", "mira-literal", "mira", "mira"]
    assert ("mira.world_model", "always") in batches[1].trials[0].overrides
    assert ("mira.model_data", True) in batches[3].trials[0].overrides
    assert all(("team_algo", ["prey=masac"]) in t.overrides for t in batches[4].trials)


def test_batch_seeds_runs_each_variants_seeds_in_one_process(tiny_sweep):
    """--batch-seeds (the report's tiny sweep): each variant's two seeds are one `mira train
    --seeds` process, a variant with one seed stays its own trial; the members' trial
    directories (and logs) lead to the batch's seed runs, and a rerun has nothing to do."""
    groups = tiny_sweep_groups()
    units = sw.seed_batches(None, sw.expand(groups))
    batches = [u for u in units if isinstance(u, sw.SeedBatch)]
    assert len(units) == 6 and len(batches) == 4  # vdn, mira, mira-w, mira H=2; two alone
    assert batches[0].args()[-3:] == ["--seeds", "0", "1"] and "--seed" not in batches[0].args()
    first = (tiny_sweep.parent / "echo.txt").read_text().splitlines()[0]
    assert "4 seed batch(es), 6 processes" in first
    batched = {t.name for b in batches for t in b.trials}
    for t in sw.expand(groups):
        run = sw.trial_dir(tiny_sweep, t)
        assert sw.is_finished(run)
        if t.name in batched:
            assert run.is_symlink() and run.resolve().parent.parent.name == "batches"
            assert json.loads((run / "config.json").read_text())["seed"] == t.seed
            assert (tiny_sweep / "logs" / f"{t.name}.log").is_symlink()
        else:
            assert not run.is_symlink()
    status = json.loads((tiny_sweep / "status.json").read_text())
    assert {v["state"] for v in status.values()} == {"done"}
    again: list[str] = []
    assert sw.run_sweep(tiny_sweep, groups, echo=again.append, batch_seeds=True).skipped
    assert "10 finished, 0 to run" in again[0]


def test_keep_runs_copies_finished_runs_tables_without_paths(tmp_path):
    """scripts/keep_runs.py: a finished trial's tables and path-free config under the
    template's name, nothing else; unfinished trials skipped; a second call keeps what is
    there; a differing kept run is refused without --force; bad templates are one line."""
    keep_runs = load_script("keep_runs")
    sweep = tmp_path / "sweep"
    groups = [group(seeds=[0, 1], grid={"vdn.lr": [0.001]})]
    trials = sw.expand(groups)
    sw.write_manifest(sweep, trials, groups)
    done = sw.trial_dir(sweep, trials[0])
    (done / "checkpoints").mkdir(parents=True)
    (done / "checkpoints" / "ckpt_00000008.pt").write_bytes(b"weights")
    (done / "episodes.csv").write_text("episode,env_steps,return\n1,25,3.5\n")
    (done / "metrics.csv").write_text("episodes,train_return\n1,3.5\n")
    (done / "summary.json").write_text('{"convergence_reward": 3.5}\n')
    config = {"algo": "vdn", "run_dir": str(done), "resume": str(done), "seed": 0}
    (done / "config.json").write_text(json.dumps(config))
    sw.trial_dir(sweep, trials[1]).mkdir(parents=True)  # started, not finished

    out = tmp_path / "kept"
    res = keep_runs.main([str(sweep), str(out), "--name", "{vdn.lr}-{env}-s{seed}"])
    assert res["kept"] == ["0.001-predator_prey-s0"] and res["unfinished"] == [trials[1].name]
    kept = out / "0.001-predator_prey-s0"
    assert sorted(p.name for p in kept.iterdir()) == [
        "config.json", "episodes.csv", "metrics.csv", "summary.json"
    ]  # fmt: skip
    for name in ("episodes.csv", "metrics.csv", "summary.json"):
        assert (kept / name).read_bytes() == (done / name).read_bytes()
    assert json.loads((kept / "config.json").read_text()) == {"algo": "vdn", "seed": 0}
    again = keep_runs.main([str(sweep), str(out), "--name", "{vdn.lr}-{env}-s{seed}"])
    assert again["kept"] == [] and again["same"] == ["0.001-predator_prey-s0"]
    # Its evaluation, made after it was kept, is added to the kept run (nothing else
    # changed); a different evaluation later is a different run.
    (done / "eval_crossplay.json").write_text('{"kind": "crossplay_run"}\n')
    added = keep_runs.keep(sweep, out, "{vdn.lr}-{env}-s{seed}")
    assert added["kept"] == ["0.001-predator_prey-s0"]
    assert (kept / "eval_crossplay.json").read_bytes() == (
        done / "eval_crossplay.json"
    ).read_bytes()
    (done / "eval_crossplay.json").write_text('{"kind": "other"}\n')
    with pytest.raises(ValueError, match="already holds a different run"):
        keep_runs.keep(sweep, out, "{vdn.lr}-{env}-s{seed}")
    (done / "eval_crossplay.json").unlink()
    (kept / "summary.json").write_text("{}")  # a different run under that name
    with pytest.raises(ValueError, match="already holds a different run"):
        keep_runs.keep(sweep, out, "{vdn.lr}-{env}-s{seed}")
    assert (kept / "summary.json").read_text() == "{}"  # refused before writing anything
    (kept / "notes.txt").write_text("stale")
    keep_runs.keep(sweep, out, "{vdn.lr}-{env}-s{seed}", force=True)
    assert (kept / "summary.json").read_bytes() == (done / "summary.json").read_bytes()
    assert not (kept / "notes.txt").exists()  # --force replaces the whole kept run
    (kept / "checkpoints").mkdir()  # a folder: not a kept run, never replaced
    with pytest.raises(ValueError, match="is not a kept run's directory"):
        keep_runs.keep(sweep, out, "{vdn.lr}-{env}-s{seed}", force=True)
    with pytest.raises(ValueError, match="several trials one name"):
        keep_runs.keep(sweep, out, "{env}")
    with pytest.raises(ValueError, match=r"\{lr\} is not one of"):
        keep_runs.keep(sweep, out, "{lr}-s{seed}")
    with pytest.raises(SystemExit):  # the command line: one line, exit 2
        keep_runs.main([str(sweep), str(out), "--name", "{lr}"])


def test_sweep_keep_copies_each_trial_as_it_finishes(tmp_path):
    """mira sweep --keep: each finished trial's tables go to the keep directory before the
    next trial starts (a sweep whose directory is lost keeps what finished); a different
    run already kept under a trial's name is left alone, named, and makes the sweep not
    ok, while the other trials are still kept; a second run keeps nothing twice."""
    from mira_marl.experiments.keep import Keeper

    groups = [group(seeds=[0, 1])]
    trials = sw.expand(groups)
    sweep, kept = tmp_path / "sweep", tmp_path / "kept"
    blocker = kept / "vdn-s1"
    blocker.mkdir(parents=True)
    (blocker / "summary.json").write_text("{}")  # someone else's run under seed 1's name
    lines: list[str] = []
    keeper = Keeper(sweep, trials, kept, "{algo}-s{seed}")
    res = sw.run_sweep(sweep, groups, jobs=1, echo=lines.append, keeper=keeper)
    assert res.failed == {} and len(res.done) == 2
    assert not res.ok and list(res.not_kept) == [trials[1].name]
    assert "already holds a different run" in res.not_kept[trials[1].name]
    # Seed 0 was kept as it finished: before seed 1 was done.
    done_0 = next(i for i, x in enumerate(lines) if x.startswith(f"done   {trials[0].name}"))
    kept_0 = lines.index("kept   vdn-s0")
    done_1 = next(i for i, x in enumerate(lines) if x.startswith(f"done   {trials[1].name}"))
    assert done_0 < kept_0 < done_1
    run0 = sw.trial_dir(sweep, trials[0])
    assert sorted(p.name for p in (kept / "vdn-s0").iterdir()) == [
        "config.json", "episodes.csv", "metrics.csv", "summary.json"
    ]  # fmt: skip
    for name in ("episodes.csv", "metrics.csv", "summary.json"):
        assert (kept / "vdn-s0" / name).read_bytes() == (run0 / name).read_bytes()
    assert (blocker / "summary.json").read_text() == "{}"  # never overwritten
    assert any(x.startswith(f"not kept: {trials[1].name}") for x in lines)
    # Cleared, a resume keeps seed 1 (finished already) and leaves seed 0 as it is.
    (blocker / "summary.json").unlink()
    blocker.rmdir()
    again: list[str] = []
    keeper = Keeper(sweep, trials, kept, "{algo}-s{seed}")
    res = sw.run_sweep(sweep, groups, jobs=1, echo=again.append, keeper=keeper)
    assert res.ok and "kept   vdn-s1" in again and keeper.kept == ["vdn-s1"]


def test_sweep_keep_stores_each_runs_evaluations_as_it_finishes(tmp_path, monkeypatch):
    """mira sweep --keep on a non-stationarity sweep: each finished run's own evaluations
    (its crossplay, adaptation or random reference) are made while its checkpoint exists
    and kept with its tables as it finishes, not only when the whole sweep ends, so a
    sweep whose directory is lost midway keeps them; the sweep's own evaluation then
    reuses them instead of playing again; a run whose evaluation cannot be made is kept
    without it, named, and makes the sweep not ok."""
    from mira_marl.analysis import crossplay as cp
    from mira_marl.analysis import team_crossplay as tc
    from mira_marl.cli.commands import make_keeper
    from mira_marl.experiments.keep import RUN_ADAPTATION, RUN_AGAINST_PREY, RUN_CROSSPLAY
    from mira_marl.experiments.profiles import nonstationary_settings

    monkeypatch.setattr(cp, "SWEEP_EPISODES", 4)
    monkeypatch.setattr(tc, "RANDOM_EPISODES", 8)
    tiny = {**TINY, "schedule.episodes": 16, "masac.hidden": [16], "masac.batch_size": 32}
    groups = [
        sw.SweepGroup(["mira-w"], ["predator_prey"], [0], {**tiny, **flags}, tag=tag)
        for tag, flags in nonstationary_settings().items()
    ]
    sweep, kept = tmp_path / "sweep", tmp_path / "kept"
    lines: list[str] = []
    keeper = make_keeper(sweep, groups, kept, "{tag}")
    # The library's run_sweep: no evaluation at its end, only the keeper's per trial.
    assert sw.run_sweep(sweep, groups, jobs=1, echo=lines.append, keeper=keeper).ok
    want = {"mixture": RUN_CROSSPLAY, "switching": RUN_ADAPTATION, "learning": RUN_AGAINST_PREY}
    for tag, name in want.items():
        assert sorted(p.name for p in (kept / tag).iterdir()) == sorted(
            ["config.json", "episodes.csv", "metrics.csv", "summary.json", name]
        ), tag
    stored = {tag: (kept / tag / name).read_bytes() for tag, name in want.items()}
    forbid_simulation(monkeypatch)  # the sweep's evaluation reuses the runs' own
    monkeypatch.setattr(cp, "crossplay_run", None)
    monkeypatch.setattr(cp, "adaptation_run", None)
    assert len(cp.evaluate_sweep(sweep)) == 2  # crossplay.md and adaptation.md
    for tag, name in want.items():
        assert (
            sw.trial_dir(sweep, next(t for t in sw.expand(groups) if t.tag == tag)) / name
        ).read_bytes() == stored[tag]

    # A run whose evaluation cannot be made (here: it fails) is kept with its tables,
    # and the keeper names it.
    def broken(trial, run_dir):
        raise ValueError("no checkpoint to play")

    from mira_marl.experiments.keep import Keeper

    other = tmp_path / "kept2"
    keeper = Keeper(sweep, sw.expand(groups), other, "{tag}", broken)
    assert sorted(keeper.keep()) == ["learning", "mixture", "switching"]
    assert (other / "mixture" / "episodes.csv").exists()
    assert set(keeper.errors) == {t.name for t in sw.expand(groups)}
    assert "kept without its evaluations" in keeper.errors[sw.expand(groups)[0].name]


def test_cli_sweep_keep_errors_before_anything_runs(tmp_path, capsys):
    """Bad --keep / --keep-name: one line, exit 2, no trial started."""
    base = ["sweep", "--algos", "vdn", "--envs", "predator_prey", "--seeds", "0", "1"]
    for args, message in (
        (["--keep-name", "{seed}"], "--keep-name '{seed}' needs --keep DIR"),
        (["--keep", str(tmp_path / "s" / "kept")], "is inside the sweep directory"),
        (["--keep", str(tmp_path / "k"), "--keep-name", "{lr}"], "{lr} is not one of"),
        (["--keep", str(tmp_path / "k"), "--keep-name", "{algo}"], "several trials one name"),
    ):
        for dry in ([], ["--dry-run"]):  # a dry run checks them too, not "valid"
            with pytest.raises(SystemExit) as exc:
                main([*base, "--out", str(tmp_path / "s"), *args, *dry])
            captured = capsys.readouterr()
            err = captured.err
            assert exc.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
            assert "(valid)" not in captured.out
            assert not (tmp_path / "s").exists() and not (tmp_path / "k").exists()
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--profile", "quick", "--dry-run", "--keep-name", "{lr}",
              "--keep", str(tmp_path / "k"), "--out", str(tmp_path / "s")])  # fmt: skip
    assert exc.value.code == 2 and "{lr} is not one of" in capsys.readouterr().err


def test_restore_sweep_rebuilds_a_sweep_from_kept_runs(tmp_path):
    """scripts/restore_sweep.py: kept runs back into a sweep directory the report reads,
    byte for byte; trials without a kept run stay unfinished; a kept run that is not its
    trial's, or an output directory with files in it, is refused before anything is
    written."""
    from mira_marl.analysis.report import load_runs

    restore_sweep = load_script("restore_sweep")
    groups = [group(seeds=[0, 1], grid={"vdn.lr": [0.001, 0.01]})]
    trials = sw.expand(groups)
    kept = tmp_path / "kept"

    def keep(lr, s, **change):
        run = kept / f"{lr}-s{s}"
        run.mkdir(parents=True)
        config = {
            "algo": "vdn", "env": "predator_prey", "seed": s,
            "schedule": {"episodes": 40, "warmup_steps": 200},
            "logging": {"eval_every": 0, "eval_episodes": 4, "log_every": 8,
                        "checkpoint_every": 8, "progress": "off"},
            "vdn": {"hidden": [32, 32], "batch_size": 32, "lr": lr},
            "masac": {"hidden": [32, 32], "batch_size": 32},
            "mira": {"encoder_hidden": 16, "model_hidden": [32, 32]},
        }  # fmt: skip
        for key, value in change.items():
            config[key] = value
        (run / "config.json").write_text(json.dumps(config))
        (run / "episodes.csv").write_text(f"episode,env_steps,return\n1,25,{s + lr}\n")
        (run / "metrics.csv").write_text("episodes,train_return\n1,3.5\n")
        (run / "summary.json").write_text(json.dumps({"convergence_reward": s + lr}))
        return run

    runs = {(lr, s): keep(lr, s) for lr, s in [(0.001, 0), (0.001, 1), (0.01, 0)]}
    out = tmp_path / "sweep"
    res = restore_sweep.main(
        [str(kept), str(out), "--name", "{vdn.lr}-s{seed}", "--algos", "vdn",
         "--envs", "predator_prey", "--seeds", "0", "1",
         *[x for k, v in TINY.items() if k.split(".")[0] in ("schedule", "logging")
           for x in ("--set", f"{k}={v}")],
         "--set", "vdn.hidden=[32,32]", "vdn.batch_size=32", "masac.hidden=[32,32]",
         "masac.batch_size=32", "mira.encoder_hidden=16", "mira.model_hidden=[32,32]",
         "--grid", "vdn.lr=0.001,0.01"]
    )  # fmt: skip
    assert [t.name for t in sw.load_manifest(out)[1]] == [t.name for t in trials]
    (missing,) = [t for t in trials if dict(t.overrides)["vdn.lr"] == 0.01 and t.seed == 1]
    assert res["missing"] == [missing.name] and len(res["restored"]) == 3
    loaded, unfinished = load_runs(out)
    assert unfinished == [missing.name]
    for r in loaded:  # each trial holds its own kept run, every file as kept
        src = runs[(dict(r.trial.overrides)["vdn.lr"], r.trial.seed)]
        for p in src.iterdir():
            assert (r.run_dir / p.name).read_bytes() == p.read_bytes()
        assert r.returns.tolist() == [r.trial.seed + dict(r.trial.overrides)["vdn.lr"]]

    args = dict(template="{vdn.lr}-s{seed}", groups=groups)
    with pytest.raises(ValueError, match="already holds files"):
        restore_sweep.restore(kept, out, **args)
    bad = tmp_path / "bad"
    keep(0.01, 1, seed=0)  # kept under seed 1's name, but seed 0's run
    with pytest.raises(ValueError, match=r"not trial .*__s1's run: seed is 0"):
        restore_sweep.restore(kept, bad, **args)
    assert not bad.exists()  # refused before writing
    (kept / "0.01-s1" / "config.json").write_text(
        json.dumps({**json.loads((kept / "0.001-s0" / "config.json").read_text()), "seed": 1})
    )  # seed 1, but vdn.lr 0.001
    with pytest.raises(ValueError, match=r"vdn.lr is 0.001, the trial sets 0.01"):
        restore_sweep.restore(kept, bad, **args)
    with pytest.raises(ValueError, match="no run of this sweep is kept"):
        restore_sweep.restore(kept, bad, template="{vdn.lr}-{seed}", groups=groups)
    with pytest.raises(SystemExit):  # the command line: one line, exit 2
        restore_sweep.main([str(kept), str(bad), "--name", "{lr}", "--algos", "vdn",
                            "--envs", "predator_prey"])  # fmt: skip


def test_restore_sweep_profile_is_the_whole_suite(tmp_path, monkeypatch, capsys):
    """restore_sweep.py --profile: the sweep is the profile's trials (a kept run of the
    non-stationarity suite, whichever chunk ran it, goes back under its trial), and it
    takes no other sweep options."""
    restore_sweep = load_script("restore_sweep")
    monkeypatch.setattr(sw, "store_random_reference", lambda *a: "(not measured here)")
    monkeypatch.setattr(restore_sweep, "evaluate_sweep", lambda out: [])
    kept = tmp_path / "kept"
    src = ROOT / "results/nonstationary/runs/mixture-maddpg-s0"
    (kept / src.name).mkdir(parents=True)
    for p in src.iterdir():
        (kept / src.name / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "sweep"
    argv = [str(kept), str(out), "--name", "{tag}-{algo}-s{seed}", "--profile"]
    res = restore_sweep.main([*argv, "nonstationary-full"])
    profile = sw.expand(PROFILES["nonstationary-full"]())
    assert [t.name for t in sw.load_manifest(out)[1]] == [t.name for t in profile]
    assert res["restored"] == ["predator_prey__mixture__maddpg__s0"]
    assert len(res["missing"]) == len(profile) - 1
    with pytest.raises(SystemExit) as exc:
        restore_sweep.main([*argv, "nonstationary-full", "--algos", "masac"])
    assert exc.value.code == 2 and "--profile is the whole sweep" in capsys.readouterr().err


def test_sweep_left_cuts_a_sweep_file_to_its_trials_not_kept(tmp_path, capsys):
    """scripts/sweep_left.py: the written file holds exactly the trials whose kept run is
    missing (or, with --evaluated, lacks its setting's evaluation), each with its
    original name and arguments; a grid group is cut one value at a time."""
    sweep_left = load_script("sweep_left")
    spec = tmp_path / "chunk.toml"
    spec.write_text(
        '[[group]]\ntag = "mixture"\nalgos = ["masac", "mira-w"]\nenvs = ["predator_prey"]\n'
        'seeds = [0, 1, 2]\nset = { "schedule.episodes" = 20 }\n\n'
        '[[group]]\nalgos = ["mira"]\nenvs = ["predator_prey"]\nseeds = [0, 1]\n'
        'grid = { "mira.rollout_horizon" = [1, 3] }\n'
    )
    original = {t.name: t for t in sw.expand(sw.load_sweep_file(spec))}
    kept, out = tmp_path / "kept", tmp_path / "left.json"

    def fake_kept(name: str, *extra: str) -> None:
        (kept / name).mkdir(parents=True, exist_ok=True)
        for f in ("episodes.csv", "metrics.csv", "summary.json", "config.json", *extra):
            (kept / name / f).write_text("x")

    def left(*flags: str, sweep_file: Path = spec) -> list[str]:
        argv = [str(sweep_file), str(kept), *flags, "--out", str(out)]
        names = [t.name for t in sweep_left.main(argv)]
        cut = sw.expand(sw.load_sweep_file(out))
        assert [t.name for t in cut] == names
        assert all(original[t.name] == t for t in cut)  # same names, labels, arguments
        return names

    fake_kept("predator_prey__mixture__masac__s0", "eval_crossplay.json")
    fake_kept("predator_prey__mixture__masac__s1")  # tables, no crossplay
    fake_kept("predator_prey__mixture__mira-w__s2", "eval_crossplay.json")
    fake_kept("predator_prey__mira__mira.rollout_horizon=3__s1")
    (kept / "predator_prey__mixture__masac__s2").mkdir()  # no tables: not kept
    names = left()
    assert sorted(set(original) - set(names)) == [
        "predator_prey__mira__mira.rollout_horizon=3__s1",
        "predator_prey__mixture__masac__s0",
        "predator_prey__mixture__masac__s1",
        "predator_prey__mixture__mira-w__s2",
    ]
    groups = json.loads(out.read_text())["group"]
    mira_groups = [(g["seeds"], g["grid"]) for g in groups if g["algos"] == ["mira"]]
    assert mira_groups == [
        ([0, 1], {"mira.rollout_horizon": [1]}),
        ([0], {"mira.rollout_horizon": [3]}),
    ]
    # --evaluated: a mixture run without its crossplay is not done; an untagged one is.
    names = left("--evaluated")
    assert "predator_prey__mixture__masac__s1" in names
    assert "predator_prey__mixture__masac__s0" not in names
    assert "predator_prey__mira__mira.rollout_horizon=3__s1" not in names
    # A template: the kept names it makes, and a field some trial lacks is one line.
    tagged = tmp_path / "tagged.toml"
    tagged.write_text(spec.read_text().split("\n\n")[0] + "\n")
    fake_kept("mixture-mira-w-s0", "eval_crossplay.json")
    names = left("--name", "{tag}-{algo}-s{seed}", sweep_file=tagged)
    assert len(names) == 5 and "predator_prey__mixture__mira-w__s0" not in names
    with pytest.raises(SystemExit) as exc:
        left("--name", "{tag}-{algo}-s{seed}-{mira.rollout_horizon}", sweep_file=tagged)
    assert exc.value.code == 2
    assert "mira.rollout_horizon" in capsys.readouterr().err
    # Nothing left: nothing written.
    out.unlink()
    for name in original:
        if not (kept / name / "summary.json").exists():
            fake_kept(name, "eval_crossplay.json")
    assert sweep_left.main([str(spec), str(kept), "--out", str(out)]) == []
    assert not out.exists()
