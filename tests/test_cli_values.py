"""One value syntax on every entry point, errors that tell a bug from a user's mistake,
current help, and the outputs of a run: its TensorBoard scalars when extended, its mean
rate on the last progress line, pasteable dry-run commands and optional W&B logging."""

from __future__ import annotations

import contextlib
import io
import json
import shlex
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from mira_marl import cli
from mira_marl.cli import main
from mira_marl.core.config_options import parse_options
from mira_marl.experiments import sweep as sw
from mira_marl.experiments.profiles import PROFILES
from mira_marl.training.config import ALGORITHMS, _algo_class, did_you_mean, load_config_file
from mira_marl.training.train_args import parse_train_args, train_help

TINY = [
    "--schedule.episodes", "16", "--schedule.warmup_steps", "100", "--masac.hidden", "16",
    "--masac.batch_size", "32", "--logging.eval_episodes", "4", "--logging.log_every", "8",
    "--logging.checkpoint_every", "8", "--logging.eval_every", "8",
]  # fmt: skip


def _err_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch):
    """Each test starts without MIRA_DEBUG (and leaves none behind: --debug sets it)."""
    monkeypatch.setenv("MIRA_DEBUG", "0")


# ------------------------------------------------------------------------------ values
def test_a_list_flag_takes_the_bracket_syntax_of_set_and_config_files():
    assert parse_train_args(["--masac.hidden", "[64,64]"]).masac.hidden == (64, 64)
    assert parse_train_args(["--masac.hidden=[64, 32]"]).masac.hidden == (64, 32)
    # The shell splits "[64, 32]" typed without quotes at its space.
    cfg = parse_train_args(["--masac.hidden", "[64,", "32]", "--seeds", "[1,2]"])
    assert (cfg.masac.hidden, cfg.seeds) == ((64, 32), [1, 2])
    assert parse_train_args(["--masac.hidden", "64", "64"]).masac.hidden == (64, 64)


def test_one_value_syntax_for_set_grid_team_set_and_env_option(capsys):
    grid = sw.parse_assignments(["masac.hidden=[64,64],[32,32]", "seed=1,2"], "grid", True)
    assert grid == {"masac.hidden": [[64, 64], [32, 32]], "seed": [1, 2]}
    fixed = sw.parse_assignments(["system.compile=true", "masac.hidden=[16,16]"], "set", False)
    assert fixed == {"system.compile": True, "masac.hidden": [16, 16]}
    assert parse_options(["prey_pool=[random,flee]", "n=3"]) == {
        "prey_pool": ["random", "flee"],
        "n": 3,
    }
    from mira_marl.core.config_options import parse_value

    assert [parse_value(v) for v in ("None", "null", "flee", "(1, 2)")] == [
        None,
        None,
        "flee",
        (1, 2),
    ]
    cfg = parse_train_args(
        ["--algo", "masac", "--team_algo", "prey=masac", "--team_set", "prey:system.compile=true"]
    )
    assert cfg.team_config("prey").system.compile is True
    # The sweep command's own list flags too.
    main(
        ["sweep", "--algos", "[masac]", "--envs", "predator_prey", "--seeds", "[0,1]", "--dry-run"]
    )
    assert capsys.readouterr().out.strip().endswith("2 trials (valid)")


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_a_config_file_takes_dotted_keys(tmp_path, suffix):
    f = tmp_path / f"c{suffix}"
    if suffix == ".json":
        f.write_text(json.dumps({"schedule.episodes": 16, "masac.hidden": [64, 64], "seed": 3}))
    else:
        f.write_text('seed = 3\n"schedule.episodes" = 16\n"masac.hidden" = [64, 64]\n')
    cfg = load_config_file(f)
    assert (cfg.schedule.episodes, cfg.masac.hidden, cfg.seed) == (16, (64, 64), 3)
    # Dotted keys and the group's table mix; one setting given both ways is named.
    if suffix == ".json":
        twice = {"masac": {"lr_actor": 0.01}, "masac.lr_critic": 0.02, "masac.lr_actor": 1}
        f.write_text(json.dumps(twice))
    else:
        f.write_text('"masac.lr_critic" = 0.02\n"masac.lr_actor" = 1.0\n[masac]\nlr_actor = 0.01\n')
    with pytest.raises(ValueError, match=r"'masac\.lr_actor' is given twice") as exc:
        load_config_file(f)
    assert "\n" not in str(exc.value)


def test_did_you_mean_never_suggests_the_key_itself(tmp_path):
    assert "'schedule.episodes'" not in did_you_mean("schedule.episodes")
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"schedule": {"schedule.episodes": 16}}))
    with pytest.raises(ValueError) as exc:
        load_config_file(f)
    msg = str(exc.value)
    assert "unknown config key 'schedule.schedule.episodes'" in msg
    assert msg.count("'schedule.episodes'") == 1  # the suggestion, not itself again


def test_settings_no_run_algorithm_reads_are_warned_about_in_one_line(tmp_path, capsys):
    cfg = parse_train_args(["--algo", "masac", "--mira.rollout_horizon", "3"])
    assert cfg.algo == "masac"
    (line,) = _err_lines(capsys)
    assert line.startswith("mira: warning: the command line sets --mira.rollout_horizon")
    assert "--algo masac does not read it" in line and "mira.* is read by mira," in line
    # A team's own algorithm reads its group: no warning.
    parse_train_args(["--algo", "maddpg", "--team_algo", "prey=mira", "--mira.beta", "0.1"])
    assert _err_lines(capsys) == []
    f = tmp_path / "c.toml"
    f.write_text("[maddpg]\nlr_actor = 0.1\n")
    parse_train_args(["--algo", "vdn", "--config", str(f)])
    (line,) = _err_lines(capsys)
    assert "config file" in line and "maddpg.lr_actor" in line and "--algo vdn" in line
    # A team_set names one team's algorithm: another's group is refused.
    with pytest.raises(ValueError, match="team 'prey' learns with maddpg, which does not read"):
        parse_train_args(["--team_algo", "prey=maddpg", "--team_set", "prey:masac.lr_actor=0.1"])
    # A sweep's fixed key that applies to none of its group's algorithms says so.
    notes: list[str] = []
    sw.expand([sw.SweepGroup(["masac"], ["predator_prey"], [0], {"mira.beta": 0.1})], notes)
    assert any("apply to none of the group's algorithms" in n for n in notes)


def test_tyro_error_boxes_keep_their_lines(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--algos", "masac", "--envs", "predator_prey", "--set",
              "masac.hidden=abc", "--dry-run"])  # fmt: skip
    lines = _err_lines(capsys)
    assert exc.value.code == 2 and lines[0].startswith("mira: error: trial predator_prey__")
    assert "mira train rejects --algo masac" in lines[0] and lines[0].endswith(":")
    # The box's lines (drawn with or without box characters, as the stream allows).
    assert "Error parsing" not in lines[0] and len(lines) > 4
    assert any(x.strip(" │").startswith("Error parsing --masac.hidden") for x in lines[1:])
    assert any(x.strip(" │").startswith("Argument helptext") for x in lines[1:])


def test_a_switch_given_a_value_names_the_flag_pair(capsys):
    for argv in (
        ["train", "--system.compile_env", "false"],
        ["train", "--system.compile_env=false"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        (line,) = _err_lines(capsys)
        assert exc.value.code == 2 and "--system.compile_env takes no value (got 'false')" in line
        assert "--system.no_compile_env" in line
    with pytest.raises(SystemExit):
        main(["sweep", "--dry-run", "no", "--algos", "masac", "--envs", "predator_prey"])
    assert "--no-dry-run" in _err_lines(capsys)[0]


# ---------------------------------------------------------------------- errors and help
def test_mira_debug_and_debug_show_the_traceback(monkeypatch, capsys):
    argv = ["train", "--schedule.episodes", "0"]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and "schedule.episodes must be" in _err_lines(capsys)[0]
    monkeypatch.setenv("MIRA_DEBUG", "1")
    with pytest.raises(ValueError, match=r"schedule\.episodes must be"):
        main(argv)
    monkeypatch.setenv("MIRA_DEBUG", "0")
    with pytest.raises(ValueError, match=r"schedule\.episodes must be"):
        main(["--debug", *argv])
    monkeypatch.setenv("MIRA_DEBUG", "0")
    with pytest.raises(ValueError, match=r"schedule\.episodes must be"):
        main([*argv, "--debug"])


def test_an_internal_error_says_so_with_the_traceback_in_a_file(monkeypatch, capsys):
    def broken(argv):  # a bug: numpy raises, no check of ours
        np.zeros(2).reshape(3)

    monkeypatch.setattr(cli, "train", broken)
    with pytest.raises(SystemExit) as exc:
        main(["train"])
    (line,) = _err_lines(capsys)
    assert exc.value.code == 1
    assert line.startswith("mira: internal error, please report it with the traceback in ")
    path = Path(line.split("traceback in ")[1].split(": ")[0])
    text = path.read_text()
    path.unlink()
    assert "Traceback" in text and "reshape" in text and "$ mira train" in text

    # A sweep's trial also prints it, into its log (the internal error line comes last).
    def broken_envs() -> None:
        """A subcommand with a bug."""
        {}["missing"]

    monkeypatch.setitem(cli.COMMANDS, "envs", broken_envs)
    monkeypatch.setenv("MIRA_SWEEP_PARENT_PID", "1")
    with pytest.raises(SystemExit) as exc:
        main(["envs"])
    lines = _err_lines(capsys)
    assert exc.value.code == 1 and lines[0].startswith("Traceback") and "KeyError" in lines[-2]
    assert lines[-1].startswith("mira: internal error, please report it")
    Path(lines[-1].split("traceback in ")[1].split(": ")[0]).unlink()
    # A check of ours (a raise statement in the package) stays a one-line user error.
    assert cli.is_user_error(_raised(lambda: parse_options(["no-equals"])))
    assert not cli.is_user_error(_raised(lambda: np.zeros(2).reshape(3)))
    assert not cli.is_user_error(_raised(lambda: parse_options(["a=1"], 3)))  # a bad call


def _raised(fn) -> BaseException:
    try:
        fn()
    except Exception as exc:
        return exc
    raise AssertionError("nothing raised")


def test_every_command_runs_with_the_parameters_it_parses():
    """A command's signature (``cli``, which tyro reads) and its work (``commands``) name
    the same parameters in the same order: ``cli`` hands them over by name."""
    import inspect

    from mira_marl.cli import commands

    for fn in [cli.train, *cli.COMMANDS.values()]:
        work = getattr(commands, fn.__name__)
        assert list(inspect.signature(work).parameters) == list(inspect.signature(fn).parameters), (
            fn.__name__
        )


def test_eval_checks_the_render_extension_before_evaluating(tmp_path, monkeypatch, capsys):
    from mira_marl.training import evaluation

    def evaluated(*args, **kwargs):
        raise AssertionError("evaluated before the extension was checked")

    monkeypatch.setattr(evaluation, "evaluate_run", evaluated)
    with pytest.raises(SystemExit) as exc:
        main(["eval", str(tmp_path), "--render", "out.png"])
    (line,) = _err_lines(capsys)
    assert exc.value.code == 2 and "render must end in .gif or .mp4, got 'out.png'" in line


def test_help_texts_name_todays_flags_and_algorithms(capsys):
    full = train_help(full=True)
    seeds = full[full.index("  --seeds ") : full.index("  --actions ")]
    able = [n for n, e in ALGORITHMS.items() if _algo_class(e).capabilities.seed_batch]
    assert len(able) > 4 and all(f" {n}" in " ".join(seeds.split()) for n in able)
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "schedule.episodes=2000" in out and "mira.rollout_horizon=1,3,5,10" in out
    assert "(episodes=2000)" not in out and "rollout-horizon" not in out
    assert "--buffer-size" not in full and "--schedule.buffer_size" in full


def test_train_help_is_short_and_help_all_lists_everything(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    short = capsys.readouterr().out
    assert exc.value.code == 0 and len(short.splitlines()) < 120
    assert "--schedule.episodes INT" in short and "--help-all" in short
    assert all(f"  {g}.* (" in short for g in ("schedule", "masac", "mira", "coma", "rnn"))
    assert "--mira.encoder_input" not in short
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help-all"])
    full = capsys.readouterr().out
    assert exc.value.code == 0 and "--mira.encoder_input" in full
    assert len(full.splitlines()) > 4 * len(short.splitlines())


# ------------------------------------------------------------------------------ outputs
class FakeWandbRun:
    def __init__(self, **kwargs) -> None:
        self.kwargs, self.logged, self.finished = kwargs, [], False

    def log(self, data: dict, step: int | None = None) -> None:
        self.logged.append((dict(data), step))

    def finish(self) -> None:
        self.finished = True


def _train_and_extend(run: Path, *flags: str) -> tuple[list[FakeWandbRun], list[str]]:
    """Train a tiny run to 16 episodes, then extend it to 32 (progress lines, a fake
    wandb module); the W&B runs made and each session's stderr."""
    runs: list[FakeWandbRun] = []
    fake = types.ModuleType("wandb")
    fake.init = lambda **kw: runs.append(FakeWandbRun(**kw)) or runs[-1]
    errs = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "wandb", fake)
        mp.setenv("MIRA_DEBUG", "0")
        for argv in (
            ["train", *TINY, "--logging.progress", "lines", *flags, "--run_dir", str(run)],
            ["train", "--resume", str(run), "--schedule.episodes", "32"],
        ):
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                main(argv)
            errs.append(err.getvalue())
    return runs, errs


@pytest.fixture(scope="module")
def extended_run(tmp_path_factory) -> tuple[Path, list[str]]:
    run = tmp_path_factory.mktemp("ext") / "r"
    _, errs = _train_and_extend(run)
    return run, errs


def test_extending_a_finished_run_keeps_its_tensorboard_scalars(extended_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, _ = extended_run
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("charts/train_return")]
    assert steps == [200, 400, 600, 800]  # the first session's last row (400) kept
    evals = [e.step for e in acc.Scalars("charts/eval_return")]
    assert evals == [200, 400, 600, 800]


def test_the_last_progress_line_shows_the_runs_mean_rate(extended_run):
    run, errs = extended_run
    summary = json.loads((run / "summary.json").read_text())
    for err, episodes in zip(errs, (16, 32), strict=True):
        last = [x for x in err.splitlines() if x.startswith("episodes ")][-1]
        assert last.startswith(f"episodes {episodes}/{episodes} ")
        rate = float(last.split("env-steps/s")[0].split()[-1])
        assert rate > 0
    assert rate == pytest.approx(summary["env_steps"] / summary["wall_time_s"], rel=0.05, abs=2)


def test_wandb_gets_the_metrics_rows_and_resume_continues_its_run(tmp_path):
    runs, _ = _train_and_extend(
        tmp_path / "r", "--logging.wandb", "--logging.wandb_project", "proj"
    )
    first, second = runs
    assert first.kwargs["project"] == "proj" and first.kwargs["reinit"] == "create_new"
    assert second.kwargs["id"] == first.kwargs["id"] and second.kwargs["resume"] == "allow"
    assert first.finished and second.finished
    steps = [step for _, step in first.logged + second.logged]
    assert steps == [200, 400, 600, 800]
    row, _ = first.logged[-1]
    assert {"charts/train_return", "charts/eval_return", "losses/critic"} <= set(row)
    assert not any(k.startswith("charts/episode_return") for k, _ in row.items())


def test_wandb_missing_is_one_line_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    with pytest.raises(SystemExit) as exc:
        main(["train", *TINY, "--logging.wandb", "--run_dir", str(tmp_path / "r")])
    (line,) = _err_lines(capsys)
    assert exc.value.code == 2 and "logging.wandb needs the wandb package" in line
    assert "pip install 'mira-marl[wandb]'" in line and not (tmp_path / "r").exists()


def test_dry_run_commands_are_shell_quoted(capsys):
    main(["reproduce", "--profile", "nonstationary", "--dry-run"])
    out = capsys.readouterr().out.splitlines()
    trials = {t.name: t for t in sw.expand(PROFILES["nonstationary"]())}
    quoted = [x for x in out if "prey_pool=" in x]
    assert quoted
    for line in out[:-1]:
        name, command = line.split(": ", 1)
        assert shlex.split(command) == ["mira", "train", *trials[name].args()]
