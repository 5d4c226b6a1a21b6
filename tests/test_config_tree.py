"""One configuration language (dotted names everywhere, old spellings with a note, every
bad key at once), honest short runs, provenance, the CLI's own faults, the sweep's live
status, and the random-policy reference of reports."""

from __future__ import annotations

import io
import json
import math
import re
import subprocess
import sys
import time

import pytest

from mira_marl.analysis.stats import indistinguishable
from mira_marl.cli import main
from mira_marl.core import provenance as provenance_mod
from mira_marl.experiments import sweep as sw
from mira_marl.training.config import ALGORITHMS, TrainConfig, load_config_file
from mira_marl.training.io import Progress
from mira_marl.training.train_args import parse_train_args, train_help


# ------------------------------------------------------------------ one name per setting
def test_a_setting_has_one_dotted_name_on_the_cli_in_files_and_in_sweeps(tmp_path, capsys):
    # --algo mira: it reads both groups (for masac a --mira.* flag is warned about).
    flags = [
        "--schedule.episodes",
        "300",
        "--mira.rollout-horizon",
        "3",
        "--masac.lr_actor",
        "3e-4",
    ]
    cfg = parse_train_args(["--algo", "mira", *flags])
    assert (cfg.schedule.episodes, cfg.mira.rollout_horizon, cfg.masac.lr_actor) == (300, 3, 3e-4)
    assert capsys.readouterr().err == ""
    f = tmp_path / "c.toml"
    f.write_text("[schedule]\nepisodes = 300\n[mira]\nrollout_horizon = 3\n")
    assert load_config_file(f).mira.rollout_horizon == 3
    (trial,) = sw.expand(
        [sw.SweepGroup(["mira"], ["predator_prey"], [0], {"mira.rollout_horizon": 3})]
    )
    assert trial.args()[-2:] == ["--mira.rollout_horizon", "3"]
    cfg = TrainConfig.from_settings({"schedule.episodes": 300, "mira.rollout_horizon": 3})
    assert (cfg.schedule.episodes, cfg.mira.rollout_horizon) == (300, 3)


@pytest.mark.parametrize(
    "argv", [["--episodes", "40"], ["--no-bootstrap"], ["--threads=2"], ["--rollout-horizon", "7"]]
)
def test_undotted_flags_are_unknown(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_train_args(argv)
    assert exc.value.code == 2
    assert argv[0].partition("=")[0] in capsys.readouterr().err


def test_undotted_keys_are_unknown_in_files_and_the_api(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("episodes = 40\n")
    with pytest.raises(ValueError, match=r"'episodes'.*did you mean 'schedule\.episodes'"):
        load_config_file(f)
    with pytest.raises(ValueError, match="unknown setting 'warmup_steps'; did you mean"):
        TrainConfig.from_settings({"warmup_steps": 200})


def test_a_config_file_reports_every_bad_key_at_once_with_suggestions(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        'episodes = 5\n[schedule]\nepisods = 3\nnum_envs = "x"\n[mira]\nencoder_input = "foo"\n'
    )
    with pytest.raises(ValueError) as exc:
        load_config_file(f)
    msg = str(exc.value)
    assert "\n" not in msg and str(f) in msg
    for part in (
        "unknown config key 'episodes'; did you mean 'schedule.episodes'",
        "unknown config key 'schedule.episods'; did you mean 'schedule.episodes'",
        "schedule.num_envs must be an integer, got 'x'",
        "mira.encoder_input must be one of",
    ):
        assert part in msg


@pytest.mark.parametrize(
    ("name", "text", "where"),
    [
        ("c.toml", "seed = 1\n[schedule\nepisodes = 3\n", "line 2"),
        ("c.json", '{"seed": 1,\n "schedule": {"episodes": 3,}}\n', "line 2"),
    ],
)
def test_a_syntax_error_names_the_file_and_the_line(tmp_path, name, text, where):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(ValueError, match=rf"{name}.*{where}"):
        load_config_file(f)


def test_a_bad_json_value_is_one_line_without_tyro_internals(tmp_path, capsys):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"schedule": {"episodes": "many"}, "masac": {"hidden": [64, "x"]}}))
    with pytest.raises(SystemExit) as exc:
        main(["train", "--config", str(f)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "site-packages" not in err
    assert "schedule.episodes must be an integer" in err and "masac.hidden[1]" in err


@pytest.mark.parametrize(
    "module",
    [
        "mira_marl.training.config",
        "mira_marl.training.runner",
        "mira_marl.experiments.sweep",
        "mira_marl.analysis.report",
    ],
)
def test_the_layers_below_the_cli_never_import_it(module):
    code = f"import sys, {module}; print('mira_marl.cli' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------------- CLI faults
def test_train_help_is_plain_text_with_every_choice(capsys):
    text = train_help()
    assert "``" not in text and "(repeatable). (repeatable)" not in text
    for line in text.splitlines():
        assert line.count("(default:") <= 1 and len(line) <= 90
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  --algo "))
    end = next(i for i in range(at + 1, len(lines)) if lines[i].startswith("  --"))
    algo_entry = " ".join(lines[at:end])
    assert all(f" {name}," in algo_entry or f" {name}." in algo_entry for name in ALGORITHMS)
    assert "predator_prey,cooperative_navigation" in text
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0 and "--schedule.episodes INT" in capsys.readouterr().out


def test_other_commands_help_has_no_rst_markup(capsys):
    for cmd in ("eval", "sweep", "report", "reproduce", "render", "crossplay"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        out = capsys.readouterr().out
        assert "``" not in out and "(repeatable). (repeatable)" not in out, cmd


def test_version_bare_mira_and_an_unavailable_device(capsys):
    main(["--version"])
    out = capsys.readouterr().out
    assert out.startswith("mira-marl ") and "torch " in out
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2 and "usage: mira" in capsys.readouterr().err
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(SystemExit) as exc:
        main(["train", "--system.device", "cuda"])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and err.count("\n") == 0
    assert "system.device='cuda' is not available" in err and "allowed on this machine: cpu" in err


def test_a_sweep_set_without_equals_names_the_form(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--algos", "masac", "--envs", "predator_prey", "--set", "episodes", "100"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "expects key=value" in err and "sweep file" not in err


# ------------------------------------------------------------------- honest short runs
def test_a_short_run_shrinks_its_warmup_rounds_once_and_says_if_it_did_not_train(tmp_path, capfd):
    run = tmp_path / "r"
    main(
        [
            "train",
            "--schedule.episodes",
            "20",
            "--masac.hidden",
            "16",
            "--logging.progress",
            "lines",
            "--run_dir",
            str(run),
        ]
    )
    cap = capfd.readouterr()
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    # 20 episodes -> 24 (3 batches of 8), stated once; warm-up a fifth of 600 env steps.
    assert cap.err.count("training 24 episodes") == 1
    assert config["schedule"]["episodes"] == 24 and config["schedule"]["warmup_steps"] == 120
    assert summary["episodes"] == 24 and summary["trained"] is False
    assert "NOT TRAINED: only" in cap.out.strip().splitlines()[-1]
    for line in cap.err.splitlines():
        if line.startswith("episodes "):
            done, total = line.split()[1].split("/")
            assert int(done) <= int(total) and not re.search(r"eta -\d", line)


def test_progress_has_no_eta_in_warmup_and_restarts_its_rate_after_it():
    out = io.StringIO()
    p = Progress(100, "lines", every_s=0.0, stream=out)
    p.update(10, 250, 1.0, 100.0, 1.0, warmup=True)
    p.update(20, 500, 1.0, 100.0, 2.0, warmup=True)
    time.sleep(0.02)
    p.update(21, 525, 1.0, 10.0, 3.0)
    time.sleep(0.02)
    p.update(104, 2600, 1.0, 10.0, 4.0)
    lines = out.getvalue().splitlines()
    assert "eta --:--" in lines[0] and "warm-up" in lines[0] and "warm-up" not in lines[2]
    assert lines[-1].startswith("episodes 100/100 (100.0%)") and "eta 00:00" in lines[-1]


# ------------------------------------------------------------------------- provenance
def test_provenance_is_in_config_sweep_and_report(tmp_path):
    tiny = {
        "schedule.episodes": 8,
        "schedule.warmup_steps": 50,
        "masac.hidden": [8],
        "logging.progress": "off",
        "logging.eval_episodes": 2,
    }
    out = tmp_path / "s"
    assert sw.run_sweep(
        out, [sw.SweepGroup(["masac"], ["predator_prey"], [0, 1], tiny)], echo=lambda s: None
    ).ok
    for path in (out / "sweep.json", *sorted((out / "trials").glob("*/config.json"))):
        p = json.loads(path.read_text())["provenance"]
        assert set(p) == {"version", "git_commit", "dirty", "torch", "cpu"} and p["torch"]
        assert p["cpu"] == provenance_mod.cpu_description()
    from mira_marl.analysis.report import build_report

    text = build_report(out, bootstrap=50).read_text()  # the sweep stored its reference
    cpu = provenance_mod.cpu_description()
    assert f"Trained on: {cpu} (2 runs)." in text and "CPU types" not in text
    # A report over runs of different commits, or of different CPU types, says so.
    summary = next((out / "trials").glob("*s1/summary.json"))
    data = json.loads(summary.read_text())
    data["provenance"]["git_commit"] = "0" * 40
    data["provenance"]["cpu"] = "Other CPU (family 6, model 143; avx512 amx)"
    summary.write_text(json.dumps(data))
    text = build_report(out, bootstrap=50).read_text()
    assert "## Provenance" in text and "different code versions" in text
    assert "trained on 2 CPU types" in text and "Other CPU" in text
    assert "| random policy |" in text and "(n<3)" in text


_XEON = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx avx2 avx512f avx512bw amx_bf16 amx_tile

processor\t: 1
model name\t: a second block, never read
"""


def test_cpu_description_names_family_model_and_vector_width():
    """Two CPUs sold under one name differ in family, model and SIMD width: all are kept."""
    assert provenance_mod.describe_cpuinfo(_XEON) == (
        "Intel(R) Xeon(R) Platinum 8480+ (family 6, model 143; avx512 amx)"
    )
    epyc = "cpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: sse2 avx avx2\n"
    assert provenance_mod.describe_cpuinfo(epyc) == "AMD EPYC (family 25, model 1; avx2)"
    # No /proc/cpuinfo (macOS, Windows): what platform knows, never an empty string.
    assert provenance_mod.describe_cpuinfo("")


# ---------------------------------------------------------------------- sweep status
def test_sweep_status_counts_progress_and_eta(tmp_path):
    trials = [sw.Trial(f"t{i}", "masac", "predator_prey", i, "masac", ()) for i in range(4)]
    state = sw.SweepState(tmp_path, trials)
    (tmp_path / "logs").mkdir()
    state.update("t0", state="done", wall_s=100.0)
    state.update("t1", state="running")
    (tmp_path / "logs" / "t1.log").write_text(
        "episodes 100/400 (25.0%) ...\nepisodes 200/400 (50.0%)\n"
    )
    started = {"t1": (1000.0, 0.0)}
    st = sw.sweep_status(tmp_path, trials, state, workers=2, started=started, now=1050.0)
    assert st.counts["done"] == 1 and st.counts["running"] == 1 and st.counts["pending"] == 2
    assert st.running == [("t1", 0.5, 50.0)]
    # t1: 50 s left (100 s projected); 2 pending at the mean of 100 and 100 s; over 2 workers.
    assert st.eta_s == pytest.approx((50 + 2 * 100) / 2)
    line = sw.format_status(st, table=False)
    assert line.startswith("sweep: 1 running, 1 done, 0 failed, 2 to run; eta 0:02:05")
    assert "t1" in sw.format_status(st, table=True)

    # A trial resumed at 60% (first seen here, so its rate is not measured yet) counts the
    # typical trial's remaining 40%, not the 40% of the time it has run since.
    state.update("t2", state="running")
    (tmp_path / "logs" / "t2.log").write_text("episodes 240/400 (60.0%)\n")
    st = sw.sweep_status(tmp_path, trials, state, workers=2, started=started, now=1050.0)
    assert started["t2"] == (1050.0, 0.6)
    assert st.eta_s == pytest.approx((50 + 0.4 * 100 + 1 * 100) / 2)
    # 100 s later it has done another 20% (500 s a trial at that rate): 100 s left for it.
    (tmp_path / "logs" / "t2.log").write_text("episodes 320/400 (80.0%)\n")
    (tmp_path / "logs" / "t1.log").write_text("episodes 400/400 (100.0%)\n")
    st = sw.sweep_status(tmp_path, trials, state, workers=2, started=started, now=1150.0)
    assert ("t2", 0.8, 100.0) in st.running
    typical = (100 + 150 + 500) / 3  # t0 done in 100 s, t1 at 150 s, t2 at 0.2 per 100 s
    assert st.eta_s == pytest.approx((0 + 0.2 * 500 + 1 * typical) / 2)


def test_sweep_status_counts_a_seed_batch_as_one_process(tmp_path):
    """Three seeds in one process: three trials in the counts, one process in the ETA
    (its log, its rate, its time), as is a pending batch."""
    trials = [
        sw.Trial(f"h{h}__s{i}", "mira", "predator_prey", i, "mira", ())
        for h in (1, 3, 5)
        for i in range(3)
    ]
    done, running, pending = (sw.SeedBatch(tuple(trials[i : i + 3])) for i in (0, 3, 6))
    units = [done, running, pending]
    state = sw.SweepState(tmp_path, trials)
    (tmp_path / "logs").mkdir()
    for t in done.trials:
        state.update(t.name, state="done", wall_s=300.0)  # the process's time, each member
    for t in running.trials:
        state.update(t.name, state="running")
    log = tmp_path / "logs" / f"{running.name}.log"
    log.write_text("episodes 100/400 (25.0%)\n")
    started: dict = {}
    st = sw.sweep_status(tmp_path, units, state, workers=1, started=started, now=1000.0)
    assert st.counts["done"] == 3 and st.counts["running"] == 3 and st.counts["pending"] == 3
    assert st.running == [(running.name, 0.25, 0.0)]
    # Not measured yet: the typical process (300 s) less what it has run, plus one pending.
    assert st.eta_s == pytest.approx(0.75 * 300 + 300)
    log.write_text("episodes 200/400 (50.0%)\n")  # 25% in 100 s: 200 s left at that rate
    st = sw.sweep_status(tmp_path, units, state, workers=1, started=started, now=1100.0)
    assert st.eta_s == pytest.approx(200 + (300 + 400) / 2)


# ---------------------------------------------------------------------- random reference
def test_indistinguishable_from_random_on_known_answers():
    assert indistinguishable([14.0, 15.0], 14.0, 3.0) == "random"
    assert indistinguishable([184.0, 170.0, 197.0], 14.0, 3.0) == "above"
    assert indistinguishable([-80.0], -37.0, 2.0) == "below"
    assert indistinguishable([24.3 - 8.4, 24.3 + 8.4], 14.0, 3.1) == "random"


def test_the_random_reference_matches_a_direct_measurement():
    from mira_marl.training.evaluation import random_reference

    ref = random_reference(TrainConfig(), episodes=400)
    # predator-prey's random level, measured many times: about 12-14 +- 31-34 per episode.
    assert 5 < ref["mean"] < 25 and 20 < ref["std"] < 45
    assert ref["cr_se"] == pytest.approx(ref["std"] / 10)
    nav = random_reference(TrainConfig(env="cooperative_navigation"), episodes=200)
    assert nav["mean"] < -50 and math.isfinite(nav["std"])


# ---------------------------------------------------------- any PettingZoo ParallelEnv
PZ_TINY = [
    "--masac.hidden", "16", "--masac.batch_size", "32", "--logging.progress", "off",
    "--logging.eval_episodes", "4", "--logging.log_every", "8", "--logging.checkpoint_every", "8",
]  # fmt: skip


def test_train_on_mpe2_simple_spread_through_pettingzoo(tmp_path, capsys):
    run = tmp_path / "spread"
    main(
        ["train", "--env", "mpe2.simple_spread_v3:parallel_env", "--env_option", "N=3",
         "--env_option", "continuous_actions=True", "--schedule.episodes", "16",
         "--run_dir", str(run), *PZ_TINY]
    )  # fmt: skip
    summary = json.loads((run / "summary.json").read_text())
    assert summary["episodes"] == 16 and math.isfinite(summary["convergence_reward"])
    capsys.readouterr()
    # A factory read back from the run's config.json runs only when allowed by name.
    main(["eval", str(run), "--episodes", "4", "--trust-env", "mpe2.simple_spread_v3:parallel_env"])
    assert "return" in capsys.readouterr().out


def test_train_on_a_non_mpe_parallel_env_resumes_exactly(tmp_path):
    from mira_marl.training.runner import Runner, train

    from .pz_toy import parallel_env

    def cfg(run):
        # With the envs' pickled state in the checkpoints (the opt-in), for an exact resume.
        return TrainConfig.from_settings(
            {"algo": "masac", "env_option": ["discrete=False"], "schedule.episodes": 48,
             "schedule.warmup_steps": 100, "masac.hidden": [16], "masac.batch_size": 32,
             "logging.progress": "off", "logging.eval_episodes": 4, "logging.log_every": 8,
             "logging.checkpoint_every": 24, "run_dir": str(run),
             "system.pickle_env_state": True}
        )  # fmt: skip

    full = train(cfg(tmp_path / "a"), env_fn=parallel_env)
    assert full["env"] == "tests.pz_toy:parallel_env" and full["episodes"] == 48
    # Stopped after its first checkpoint (episode 24), then resumed: the same run.
    c = cfg(tmp_path / "b")
    c.env = "tests.pz_toy:parallel_env"
    runner = Runner(c)
    while runner.episodes < 24:
        runner.loop().step()
        if runner.episodes >= 24:
            runner.loop().sync()  # the run's own instance, which the checkpoint reads
            runner._log_row(None)
            runner._write_tables()
            runner._save_checkpoint()
    runner.lock.release()
    from mira_marl.training.evaluation import load_run_config

    again = load_run_config(tmp_path / "b", ["tests.pz_toy:parallel_env"])
    # A run directory cannot opt itself in to unpickling: the resuming side says so again.
    assert not again.system.pickle_env_state
    again.system.pickle_env_state = True
    resumed = train(again, resume=True)
    a = (tmp_path / "a" / "episodes.csv").read_text()
    b = (tmp_path / "b" / "episodes.csv").read_text()
    assert a == b and resumed["convergence_reward"] == full["convergence_reward"]


def test_a_discrete_only_algorithm_needs_a_discrete_env(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--algo", "vdn", "--env", "tests.pz_toy:parallel_env",
              "--schedule.episodes", "8", "--run_dir", str(tmp_path / "r"), *PZ_TINY])  # fmt: skip
    assert (
        exc.value.code == 2 and "Box actions, which vdn does not support" in capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        main(["train", "--env", "nosuchmodule:make", "--run_dir", str(tmp_path / "q")])
    assert "cannot import module 'nosuchmodule'" in capsys.readouterr().err


# ------------------------------------------------------------------------ cost estimate
def test_the_estimate_calibrates_each_shape_once_and_extrapolates(capsys):
    from mira_marl.experiments.estimate import estimate, format_estimate
    from mira_marl.experiments.profiles import PROFILES

    calls = []

    def fake(trial, episodes, threads):
        calls.append(trial.algo)
        return 0.5 if trial.algo.startswith("mira") else 0.1

    groups = PROFILES["paper"]()
    costs = estimate(groups, calibration_episodes=8, threads=2, echo=lambda s: None, measure=fake)
    trials = sw.expand(groups)
    assert sum(c.trials for c in costs) == len(trials) and len(calls) == len(costs)
    assert len(costs) < len(trials)  # seeds share a calibration
    mira = next(c for c in costs if c.key == "mira predator_prey mira.world_model=always")
    assert mira.trials == 5 and mira.episodes == 5 * 50_000
    assert mira.core_hours == pytest.approx(5 * 50_000 * 0.5 * 2 / 3600)
    text = format_estimate(costs, threads=2, cores=16)
    total = sum(c.core_hours for c in costs)
    assert f"total: {total:.1f} core-hours" in text and "8 trials at a time" in text


def test_a_real_calibration_measures_a_positive_rate():
    from mira_marl.experiments.estimate import calibrate

    (trial,) = sw.expand(
        [
            sw.SweepGroup(
                ["masac"], ["predator_prey"], [0], {"masac.hidden": [16], "schedule.episodes": 5000}
            )
        ]
    )
    rate = calibrate(trial, episodes=16, threads=1)
    assert 0 < rate < 5


def test_the_estimate_with_batched_seeds_counts_processes(capsys):
    """--batch-seeds: each paper variant's 5 seeds (MIRA-w, MADDPG, VDN, MAAC, COMA, MIRA and
    its ablations with the world model trained, the H sweep) are one shape calibrated as
    one seed-batched process; its episodes are the process's (each seed's budget once)."""
    from mira_marl.experiments.estimate import estimate, format_estimate
    from mira_marl.experiments.profiles import PROFILES

    seen = []

    def fake(trial, episodes, threads, seeds=()):
        seen.append((trial.algo, tuple(seeds)))
        return 0.3 if seeds else 0.1

    groups = PROFILES["paper"]()
    costs = estimate(
        groups, calibration_episodes=8, threads=1, echo=lambda s: None, measure=fake,
        batch_seeds=True,
    )  # fmt: skip
    assert sum(c.trials for c in costs) == len(sw.expand(groups))
    batched = [c for c in costs if c.seeds > 1]
    assert batched and all("5 seeds in one process" in c.key for c in batched)
    # Every paper trial batches: MIRA-w (MASAC), MADDPG, VDN, MAAC, COMA, and MIRA's
    # variants with the world model (mira.world_model=always; mira-literal's H sweep).
    algos = {"mira-w", "maddpg", "vdn", "maac", "coma", "mira", "mira-i", "mira-q", "mira-literal"}
    assert {a for a, s in seen if s} == algos
    assert not [a for a, s in seen if not s]  # nothing calibrated one seed per process
    assert all(len(s) == 5 for a, s in seen if s)
    pp = next(c for c in batched if c.key.startswith("mira-w predator_prey"))
    assert (pp.trials, pp.processes, pp.episodes) == (5, 1, 50_000)
    assert pp.core_hours == pytest.approx(50_000 * 0.3 / 3600)
    assert "total:" in format_estimate(costs, threads=1, cores=2)


def test_a_real_seed_batched_calibration_measures_a_positive_rate():
    from mira_marl.experiments.estimate import calibrate

    (trial,) = sw.expand([sw.SweepGroup(["masac"], ["predator_prey"], [0], {"masac.hidden": [16]})])
    assert 0 < calibrate(trial, episodes=16, threads=1, seeds=[0, 1]) < 10
