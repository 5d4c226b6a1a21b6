"""A run or sweep directory from someone else runs no code unless asked (``--trust-env``),
and ``--resume`` honours the config the run's checkpoints were trained with."""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path

import pytest

from mira_marl.cli import main
from mira_marl.experiments import sweep as sw
from mira_marl.training import io

#: A module whose import and whose factory each leave a marker file: a stand-in for a
#: config.json that names ``subprocess:run``. Its env is the toy PettingZoo env.
FACTORY_MODULE = "mira_marker_env"
FACTORY = f"{FACTORY_MODULE}:make"
MODULE_TEXT = """
import pathlib

MARKER = pathlib.Path(__file__).with_name("ran.marker")
MARKER.touch()  # importing the module already runs its code


def make(**options):
    MARKER.touch()
    from tests.pz_toy import parallel_env

    return parallel_env(**options)
"""

TINY = [
    "--schedule.episodes", "16", "--schedule.warmup_steps", "100", "--masac.hidden", "16",
    "--masac.batch_size", "32", "--logging.progress", "off", "--logging.eval_episodes", "4",
    "--logging.log_every", "8", "--logging.checkpoint_every", "8",
]  # fmt: skip


@pytest.fixture(scope="module")
def factory_dir(tmp_path_factory) -> Path:
    """The marker module's directory, on sys.path for the module's tests."""
    where = tmp_path_factory.mktemp("factory")
    (where / f"{FACTORY_MODULE}.py").write_text(MODULE_TEXT)
    sys.path.insert(0, str(where))
    yield where
    sys.path.remove(str(where))
    sys.modules.pop(FACTORY_MODULE, None)


@pytest.fixture(scope="module")
def factory_run(factory_dir, tmp_path_factory) -> Path:
    """A finished run on the marker factory (named on the command line: the user's own
    choice, so it trains without --trust-env)."""
    run = tmp_path_factory.mktemp("factory_run") / "run"
    main(
        ["train", "--env", FACTORY, "--env_option", "discrete=False", "--run_dir", str(run), *TINY]
    )
    return run


@pytest.fixture(scope="module")
def mpe_run(tmp_path_factory) -> Path:
    """A finished 16-episode predator-prey run."""
    run = tmp_path_factory.mktemp("mpe_run") / "run"
    main(["train", "--run_dir", str(run), *TINY])
    return run


@pytest.fixture
def marker(factory_dir, monkeypatch) -> Path:
    """The marker, removed, with the module forgotten: importing it again or calling its
    factory makes the marker."""
    path = factory_dir / "ran.marker"
    path.unlink(missing_ok=True)
    monkeypatch.delitem(sys.modules, FACTORY_MODULE, raising=False)
    return path


def copy_run(run: Path, to: Path) -> Path:
    shutil.copytree(run, to)
    return to


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err  # one line
    return err


def refuse(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return error_line(capsys)


def assert_names_the_flag(err: str) -> None:
    assert f"env {FACTORY!r}" in err and f"--trust-env {FACTORY}" in err, err


def edit_config(run: Path, **changes) -> None:
    """Set dotted settings in a run's config.json, as someone editing it by hand would."""
    path = run / "config.json"
    data = json.loads(path.read_text())
    for key, value in changes.items():
        *groups, leaf = key.split(".")
        node = data
        for g in groups:
            node = node[g]
        node[leaf] = value
    path.write_text(json.dumps(data))


# --------------------------------------------------------------- factories in saved files
def test_eval_builds_a_saved_factory_only_with_trust_env(factory_run, marker, tmp_path, capsys):
    run = copy_run(factory_run, tmp_path / "run")
    err = refuse(["eval", str(run), "--episodes", "2"], capsys)
    assert_names_the_flag(err)
    assert not marker.exists()
    main(["eval", str(run), "--episodes", "2", "--trust-env", FACTORY])
    assert "return" in capsys.readouterr().out and marker.exists()


def test_a_crafted_config_json_runs_nothing_under_eval(mpe_run, marker, tmp_path, capsys):
    """A predator-prey run whose config.json someone pointed at the factory."""
    run = copy_run(mpe_run, tmp_path / "run")
    edit_config(run, env=FACTORY)
    assert_names_the_flag(refuse(["eval", str(run)], capsys))
    assert not marker.exists()


def test_resume_builds_a_saved_factory_only_with_trust_env(factory_run, marker, tmp_path, capsys):
    run = copy_run(factory_run, tmp_path / "run")
    err = refuse(["train", "--resume", str(run), "--schedule.episodes", "24"], capsys)
    assert_names_the_flag(err)
    assert not marker.exists()
    main(["train", "--resume", str(run), "--schedule.episodes", "24", "--trust-env", FACTORY])
    assert marker.exists()
    assert json.loads((run / "summary.json").read_text())["episodes"] == 24


def test_crossplay_builds_a_saved_factory_only_with_trust_env(
    factory_run, marker, tmp_path, capsys
):
    run = copy_run(factory_run, tmp_path / "run")
    argv = ["crossplay", str(run), "--episodes", "2", "--out", str(tmp_path / "cp")]
    assert_names_the_flag(refuse(argv, capsys))
    assert not marker.exists()
    # Allowed, the env is built; crossplay then says what it needs (predator-prey runs).
    err = refuse([*argv, "--trust-env", FACTORY], capsys)
    assert marker.exists() and "has no prey" in err and "--trust-env" not in err


def _sweep_of(run: Path, sweep: Path, env: str) -> Path:
    """A sweep directory holding ``run`` as its one finished trial of ``env``."""
    groups = [sw.SweepGroup(algos=["masac"], envs=[env], seeds=[0])]
    trials = sw.expand(groups)
    sw.write_manifest(sweep, trials, groups)
    copy_run(run, sw.trial_dir(sweep, trials[0]))
    return sweep


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_the_report_builds_no_env_and_a_trusted_resume_stores_the_reference(
    factory_run, marker, tmp_path, capsys
):
    """The report of a sweep on a saved factory imports nothing of it: without a stored
    reference it names the command that measures one, with the --trust-env it needs; that
    resume stores it (building the factory, as allowed), and the report then reads it."""
    sweep = _sweep_of(factory_run, tmp_path / "sweep", FACTORY)
    argv = ["report", str(sweep), "--bootstrap", "100"]
    main(argv)
    err = capsys.readouterr().err
    assert not marker.exists()
    assert f"`mira sweep --resume {sweep} --trust-env {FACTORY}` measures it" in err
    assert "Random reference not measured" in (sweep / "report" / "report.md").read_text()
    (row,) = _csv_rows(sweep / "report" / "tables" / "convergence.csv")
    assert row["vs_random"] == "-"  # no reference, no verdict
    main(["sweep", "--resume", str(sweep), "--no-report", "--trust-env", FACTORY])
    assert marker.exists()  # the sweep measured the random policy in the factory's env
    (entry,) = json.loads((sweep / sw.RANDOM_REFERENCE).read_text())["settings"]
    assert entry["setting"]["env"] == FACTORY
    marker.unlink()
    sys.modules.pop(FACTORY_MODULE, None)  # an import would make the marker again
    main(argv)
    assert not marker.exists()
    assert "Random reference not measured" not in (sweep / "report" / "report.md").read_text()
    (row,) = _csv_rows(sweep / "report" / "tables" / "convergence.csv")
    assert row["vs_random"] in ("above", "below", "random")


def test_sweep_resume_builds_a_recorded_factory_only_with_trust_env(
    factory_run, marker, tmp_path, capsys
):
    sweep = _sweep_of(factory_run, tmp_path / "sweep", FACTORY)
    err = refuse(["sweep", "--resume", str(sweep), "--no-report"], capsys)
    assert_names_the_flag(err)
    assert not marker.exists()
    # Allowed: validated (which imports the factory's module), and the finished trial skipped.
    main(["sweep", "--resume", str(sweep), "--no-report", "--trust-env", FACTORY])
    assert marker.exists() and "1 finished, 0 to run" in capsys.readouterr().out


def test_a_resumed_sweep_trial_trusts_its_own_factory_only(tmp_path) -> None:
    (trial,) = sw.expand([sw.SweepGroup(algos=["masac"], envs=[FACTORY], seeds=[0])])
    run = sw.trial_dir(tmp_path, trial)
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "ckpt_00000008.pt").write_bytes(b"")
    (run / "config.json").write_text("{}")
    cmd = sw.trial_command(tmp_path, trial, 1)
    assert cmd[cmd.index("--resume") :][:4] == ["--resume", str(run), "--trust-env", FACTORY]
    (plain,) = sw.expand([sw.SweepGroup(algos=["masac"], envs=["predator_prey"], seeds=[0])])
    assert "--trust-env" not in sw.trial_command(tmp_path / "other", plain, 1)


# -------------------------------------------------------------------- resume and config
def test_each_checkpoint_records_the_config_and_its_hash(mpe_run) -> None:
    from mira_marl.training.resume import config_hash

    ck = io.read_checkpoint(io.checkpoint_paths(mpe_run)[-1])
    assert ck["config_hash"] == config_hash(ck["config"])
    saved = json.loads((mpe_run / "config.json").read_text())
    assert ck["config"]["masac"] == saved["masac"] and "run_dir" not in ck["config"]


def test_a_config_json_edited_before_resume_is_refused_with_the_keys(mpe_run, tmp_path, capsys):
    run = copy_run(mpe_run, tmp_path / "run")
    edit_config(run, **{"masac.lr_actor": 0.5, "masac.hidden": [32]})
    before = sorted(p.name for p in io.checkpoint_paths(run))
    err = refuse(["train", "--resume", str(run), "--schedule.episodes", "24"], capsys)
    assert "masac.lr_actor 0.001 -> 0.5" in err and "masac.hidden [16] -> [32]" in err
    assert "schedule.episodes 16 ->" not in err  # the longer budget is no change
    assert sorted(p.name for p in io.checkpoint_paths(run)) == before
    # The same change as a flag.
    edit_config(run, **{"masac.lr_actor": 0.001, "masac.hidden": [16]})
    argv = ["train", "--resume", str(run), "--schedule.episodes", "24", "--masac.gamma", "0.9"]
    err = refuse(argv, capsys)
    assert "masac.gamma 0.95 -> 0.9" in err


@pytest.mark.parametrize(
    ("flags", "named"),
    [(["--algo", "maddpg"], "--algo maddpg"), (["--seed", "3"], "--seed 3"),
     (["--seeds", "0", "1"], "--seeds 0 1")],
)  # fmt: skip
def test_resume_with_another_algo_or_seed_is_one_line(mpe_run, tmp_path, capsys, flags, named):
    run = copy_run(mpe_run, tmp_path / "run")
    err = refuse(["train", "--resume", str(run), "--schedule.episodes", "24", *flags], capsys)
    assert named in err and "differs from the run's" in err


def test_a_checkpoint_that_does_not_fit_is_one_line(mpe_run, tmp_path, capsys) -> None:
    run = copy_run(mpe_run, tmp_path / "run")
    edit_config(run, **{"masac.hidden": [32]})
    err = refuse(["eval", str(run)], capsys)
    assert str(run) in err and "parameter 'actor." in err and "[3, 16, 32] in this run" in err


def test_extending_a_finished_run_and_resuming_a_finished_one(mpe_run, tmp_path, capsys):
    run = copy_run(mpe_run, tmp_path / "run")
    err = refuse(["train", "--resume", str(run)], capsys)
    assert "is finished: 16 episodes trained of schedule.episodes=16" in err
    # A larger budget extends it; threads and the progress display may change too.
    main(["train", "--resume", str(run), "--schedule.episodes", "24", "--system.threads", "2"])
    assert json.loads((run / "summary.json").read_text())["episodes"] == 24
    saved = json.loads((run / "config.json").read_text())
    assert saved["schedule"]["episodes"] == 24 and saved["system"]["threads"] == 2
    assert "provenance" in saved
    assert (run / "summary.json.superseded").exists()  # the 16-episode summary, kept
    capsys.readouterr()
    # The record now says 24: resuming it again is "finished", and no budget may shrink.
    assert "is finished: 24 episodes" in refuse(["train", "--resume", str(run)], capsys)
    (run / "summary.json").unlink()  # killed before its summary: resumable, not longer
    err = refuse(["train", "--resume", str(run), "--schedule.episodes", "16"], capsys)
    assert "schedule.episodes 24 -> 16" in err
