"""``system.compile=auto``, the default: which runs it compiles, that the run records the
choice, and the switch pair and words of the command line. Nothing here compiles a graph
(``torch.compile`` is lazy: a built compiled update waits for its first call)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mira_marl.training import config as config_module
from mira_marl.training.config import AUTO_COMPILE_MIN_UPDATES, TrainConfig
from mira_marl.training.runner import Runner
from mira_marl.training.seed_batch import SeedBatchRunner
from mira_marl.training.train_args import parse_train_args


@pytest.fixture
def with_compiler(monkeypatch):
    monkeypatch.setattr(config_module, "cxx_compiler", lambda: "/usr/bin/g++")
    monkeypatch.setattr(config_module, "inductor_cpu_problem", lambda: None)


def test_auto_compiles_a_default_length_run_of_a_checked_algorithm(with_compiler):
    for algo in ("masac", "mira-w", "masac-noise", "mira", "maddpg"):
        on, why = TrainConfig(algo=algo).compile_choice()
        assert on, why
        assert "30,000 gradient updates" in why  # 5,000 episodes of 8 envs, 2 per step


def test_auto_trains_eager_where_a_condition_fails(with_compiler, monkeypatch):
    on, why = TrainConfig(algo="coma").compile_choice()  # no learning check of its own
    assert not on and "eager for coma" in why
    on, why = TrainConfig(algo="masac", team_algo=["prey=vdn"]).compile_choice()
    assert not on and "eager for vdn" in why  # every algorithm the run trains must be checked
    short = TrainConfig(algo="masac")
    short.schedule.episodes = 1000  # (25,000 - 5,000 warm-up) / 8 x 2 = 5,000 updates
    on, why = short.compile_choice()
    assert short.schedule.gradient_updates() == 5000 < AUTO_COMPILE_MIN_UPDATES
    assert not on and "5,000 gradient updates" in why
    gpu = TrainConfig(algo="masac")
    gpu.system.device = "cuda"
    assert gpu.compile_choice()[0] is False
    monkeypatch.setattr(config_module, "cxx_compiler", lambda: None)
    on, why = TrainConfig(algo="masac").compile_choice()
    assert not on and "no C++ compiler" in why
    monkeypatch.setattr(config_module, "cxx_compiler", lambda: "/usr/bin/g++")
    monkeypatch.setattr(config_module, "inductor_cpu_problem", lambda: "InductorError: no omp.h")
    on, why = TrainConfig(algo="masac").compile_choice()
    assert not on and "TorchInductor cannot build here (InductorError: no omp.h)" in why
    # A toolchain that fails is said on stderr, as a missing compiler is.
    assert Runner._resolve_compile(TrainConfig(algo="masac")) == f"mira: note: system.compile {why}"


def test_the_inductor_probe_passes_where_the_compiled_tests_run():
    # The compiled updates' own tests (tests/test_compile.py) compile on this machine.
    assert config_module.inductor_cpu_problem() is None


def test_an_explicit_value_is_kept_whatever_the_run(monkeypatch):
    monkeypatch.setattr(config_module, "cxx_compiler", lambda: None)
    forced = TrainConfig(algo="coma")
    forced.system.compile = True
    assert forced.compile_choice()[0] is True
    off = TrainConfig(algo="masac")
    off.system.compile = False
    assert off.compile_choice()[0] is False


def _tiny(run_dir: Path, episodes: int = 16) -> TrainConfig:
    cfg = TrainConfig(algo="masac", env="predator_prey", run_dir=run_dir)
    cfg.schedule.episodes, cfg.schedule.num_envs = episodes, 8
    cfg.logging.eval_every, cfg.logging.progress = 0, "off"
    cfg.masac.hidden, cfg.masac.batch_size = (16, 16), 16
    return cfg


def _recorded(run_dir: Path) -> object:
    return json.loads((run_dir / "config.json").read_text())["system"]["compile"]


def test_the_runner_records_what_auto_chose_and_builds_that(
    tmp_path, with_compiler, monkeypatch, capsys
):
    runner = Runner(_tiny(tmp_path / "short"), own_loop=False)
    try:  # a short run: eager, and config.json says so, with nothing on stderr
        assert runner.cfg.system.compile is False and _recorded(tmp_path / "short") is False
        assert runner.algo._whole is None  # type: ignore[attr-defined]
        assert "system.compile" not in capsys.readouterr().err
    finally:
        runner.lock.release()
    monkeypatch.setattr(config_module, "AUTO_COMPILE_MIN_UPDATES", 1)
    runner = Runner(_tiny(tmp_path / "long"), own_loop=False)
    try:
        assert runner.cfg.system.compile is True and _recorded(tmp_path / "long") is True
        assert runner.algo._whole is not None  # type: ignore[attr-defined]
        (note,) = capsys.readouterr().err.splitlines()  # the first update will wait for it
        assert note.startswith("mira: note: system.compile auto: compiled (masac, about")
    finally:
        runner.lock.release()


def test_a_seed_batch_records_the_choice_for_every_seed(tmp_path, with_compiler, monkeypatch):
    monkeypatch.setattr(config_module, "AUTO_COMPILE_MIN_UPDATES", 1)
    cfg = _tiny(tmp_path / "batch")
    cfg.seeds = [0, 1]
    batch = SeedBatchRunner(cfg)
    try:
        manifest = json.loads((tmp_path / "batch" / "seed_batch.json").read_text())
        assert manifest["config"]["system"]["compile"] is True
        assert all(r.cfg.system.compile is True for r in batch.runners)
    finally:
        batch._release()


def test_an_algorithm_built_from_an_undecided_config_is_eager(with_compiler):
    from mira_marl.algos.base import EnvSpec
    from mira_marl.envs import make_vec_env
    from mira_marl.training.build import build_algorithm

    cfg = TrainConfig(algo="masac")  # auto, and a default-length run
    spec = EnvSpec.from_env(make_vec_env("predator_prey", 2, seed=0))
    assert build_algorithm(cfg, spec)._whole is None  # type: ignore[attr-defined]


def test_a_team_of_its_own_decides_auto_for_its_algorithm(with_compiler):
    cfg = TrainConfig(algo="masac", team_algo=["prey=coma"], team_set=["prey:system.compile=auto"])
    cfg.system.compile = True
    assert cfg.team_config("prey").system.compile is False  # coma: not checked
    assert cfg.team_config("adversary").system.compile is True


@pytest.mark.parametrize(
    ("flags", "value"),
    [
        ([], "auto"),
        (["--system.compile"], True),
        (["--system.no_compile"], False),
        (["--system.no-compile"], False),
        (["--system.compile", "false"], False),
        (["--system.compile=true"], True),
        (["--system.compile", "auto"], "auto"),
    ],
)
def test_the_switch_pair_and_its_words(flags, value):
    assert parse_train_args(["--algo", "masac", *flags]).system.compile == value


def test_a_bad_word_is_refused_before_any_work(capsys):
    with pytest.raises(SystemExit) as exc:
        parse_train_args(["--algo", "masac", "--system.compile", "maybe"])
    assert exc.value.code == 2 and "maybe" in capsys.readouterr().err
    cfg = TrainConfig()
    cfg.system.compile = 1  # type: ignore[assignment]  # from Python: not a bool
    with pytest.raises(ValueError, match=r"system\.compile must be true, false or auto, got 1"):
        cfg.validate()


@pytest.mark.parametrize("batched", [False, True])
def test_a_resume_with_auto_keeps_the_choice_the_run_recorded(tmp_path, with_compiler, batched):
    # A run recorded eager; resumed from Python with a fresh config (auto) whose rule would
    # now compile (the budget raised past the threshold), it stays eager as recorded.
    cfg = _tiny(tmp_path / "run", episodes=16)
    cfg.logging.checkpoint_every = 8
    if batched:
        cfg.seeds = [0, 1]
        SeedBatchRunner(cfg).run()
    else:
        Runner(cfg).run()
    again = _tiny(tmp_path / "run", episodes=200_000)
    again.logging.checkpoint_every = 8
    again.schedule.warmup_steps = 80  # as the run recorded it (a fifth of its 400 steps)
    again.resume = tmp_path / "run"
    assert again.compile_choice()[0] is True  # what a new run of this budget would do
    if batched:
        again.seeds = [0, 1]
        batch = SeedBatchRunner(again, resume=True)
        try:
            assert [r.cfg.system.compile for r in batch.runners] == [False, False]
        finally:
            batch._release()
    else:
        runner = Runner(again, resume=True, own_loop=False)
        try:
            assert runner.cfg.system.compile is False and runner.algo._whole is None  # type: ignore[attr-defined]
        finally:
            runner.lock.release()
