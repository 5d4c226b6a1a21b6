"""Sizes are checked before work starts: what cannot fit, hang or finish is one line."""

from __future__ import annotations

import io as std_io
import os
import time
from pathlib import Path

import pytest
import torch

import mira_marl.training.runner as runner_mod
from mira_marl.cli import main
from mira_marl.core.buffers import ReplayBuffer, storage_nbytes
from mira_marl.envs import make_vec_env
from mira_marl.training import limits
from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import Runner, build_algorithm, build_envs

#: What the checks compare against in these tests, whatever the machine has.
MACHINE = (21 * 10**9, "available")
QUIET = ["--logging.progress", "off"]


class Allocated(AssertionError):
    """A test's run built what the size check should have refused."""


def _refuse_allocation(*args, **kwargs):
    raise Allocated("the replay buffer was allocated")


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def small(run_dir: Path, **schedule) -> TrainConfig:
    cfg = TrainConfig(
        algo="masac",
        run_dir=run_dir,
        schedule=ScheduleConfig(episodes=16, warmup_steps=100, **schedule),
        logging=LoggingConfig(
            log_every=8, eval_every=0, eval_episodes=4, checkpoint_every=8, progress="off"
        ),
    )
    cfg.masac.hidden, cfg.masac.batch_size = (16,), 32
    return cfg


# ------------------------------------------------------------------------ memory checks
def test_a_10_12_buffer_is_refused_in_one_line_before_any_allocation(
    tmp_path, monkeypatch, capsys
) -> None:
    built: list[int] = []
    real_build = runner_mod.build_envs

    def recording_build(cfg, num_envs, *args, **kwargs):
        built.append(num_envs)
        return real_build(cfg, num_envs, *args, **kwargs)

    monkeypatch.setattr(runner_mod, "build_envs", recording_build)
    monkeypatch.setattr(limits, "build_envs", recording_build)  # the memory check's probe
    monkeypatch.setattr(runner_mod, "ReplayBuffer", _refuse_allocation)
    monkeypatch.setattr(limits, "available_memory", lambda device="cpu": MACHINE)
    # 10^9 episodes (the most allowed) give the 10^12 buffer 2.5 x 10^10 env steps to hold.
    args = ["--schedule.buffer_size", str(10**12), "--schedule.episodes", str(10**9)]
    with pytest.raises(SystemExit) as info:
        main(["train", "--run-dir", str(tmp_path / "r"), *args, *QUIET])
    assert info.value.code == 2
    line = _err_line(capsys)
    assert line.startswith("mira: error: schedule.buffer_size=1000000000000 needs about ")
    assert " TB for the replay buffer (25,000,000,200 transitions of " in line
    assert "this machine has 21 GB available" in line
    assert built == [1]  # only the one-env probe that reads the shapes


def test_wide_networks_and_a_huge_eval_batch_are_refused_with_the_setting(
    tmp_path, monkeypatch, capsys
) -> None:
    monkeypatch.setattr(runner_mod, "ReplayBuffer", _refuse_allocation)
    monkeypatch.setattr(limits, "available_memory", lambda device="cpu": MACHINE)
    run = ["train", "--run-dir", str(tmp_path / "a"), *QUIET]
    start = time.monotonic()
    with pytest.raises(SystemExit):
        main([*run, "--masac.hidden", "100000", "100000"])
    line = _err_line(capsys)
    # 1.5 x 10^11 parameters, counted without allocating them (that would take 600 GB).
    assert line.startswith("mira: error: masac.hidden=(100000, 100000) needs about 1.7 TB")
    assert "150,104,400,045 parameters" in line and time.monotonic() - start < 60
    with pytest.raises(SystemExit):
        main([*run[:2], str(tmp_path / "b"), *QUIET, "--logging.eval_episodes", str(10**9)])
    line = _err_line(capsys)
    assert line.startswith("mira: error: logging.eval_episodes=1000000000 needs about ")
    # The largest value that fits is named, and it does fit.
    allowed = int(line.rsplit("up to about ", 1)[1].replace(",", ""))
    cfg = TrainConfig()  # what the command line ran
    cfg.logging.eval_episodes = allowed
    parts, _ = limits.run_memory_parts(cfg)
    assert sum(p.nbytes for p in parts) <= MACHINE[0]
    cfg.logging.eval_episodes = allowed + 1000
    with pytest.raises(ValueError, match=r"logging\.eval_episodes"):
        limits.check_memory(limits.run_memory_parts(cfg)[0], MACHINE)


def test_a_seed_batch_is_checked_for_all_its_seeds(tmp_path, monkeypatch) -> None:
    cfg = small(tmp_path / "one", buffer_size=4000)
    cfg.schedule.episodes = 200
    alone = sum(p.nbytes for p in limits.run_memory_parts(cfg)[0])
    replay = limits.run_memory_parts(cfg)[0][0].nbytes
    # Room for one seed's run, not for three: the batch is refused, the seed is not.
    room = (alone + 3 * alone) // 2
    monkeypatch.setattr(limits, "available_memory", lambda device="cpu": (room, "available"))
    Runner(cfg).lock.release()
    batch = small(tmp_path / "batch", buffer_size=4000)
    batch.schedule.episodes, batch.seeds = 200, [0, 1, 2]
    from mira_marl.training.seed_batch import SeedBatchRunner

    with pytest.raises(ValueError, match=r"for the replay buffer") as info:
        SeedBatchRunner(batch)
    assert f"needs about {limits.human_bytes(3 * replay)}" in str(info.value)
    assert not (tmp_path / "batch" / "s0").exists()  # refused before any seed was set up


def test_the_estimate_is_the_buffers_own_size_and_the_real_parameter_count() -> None:
    env = make_vec_env("predator_prey", 4, seed=0, prey_policy="mixture")
    extra = {"z": ((4, 3), torch.float32), "step": ((), torch.long)}
    buf = ReplayBuffer.for_env(env, 1001, extra=extra)  # rounded up to whole vector steps
    held = sum(t.numel() * t.element_size() for t in [*buf.data.values(), *buf.extra.values()])
    assert ReplayBuffer.nbytes_for_env(env, 1001, 4, extra=extra) == held
    assert ReplayBuffer.nbytes_for_env(make_vec_env("predator_prey", 1), 1001, 4) < held
    n, d = env.num_agents, env.obs_dim
    assert storage_nbytes((10,), n, d, env.state_dim, 5, False) == 10 * (
        4 * (2 * n * d + 2 * env.state_dim + n + 2) + 8 * n
    )  # Discrete actions are longs
    for algo in ("masac", "mira", "coma", "mambpo"):
        cfg = TrainConfig(algo=algo)
        cfg.validate()
        spec = runner_mod.EnvSpec.from_env(build_envs(cfg, 1, 0))
        real = sum(p.numel() for p in build_algorithm(cfg, spec).parameters())
        deferred = limits._deferred_build(
            lambda cfg=cfg, spec=spec: build_algorithm(cfg, spec), limit=1 << 10
        )
        assert any(p.is_meta for p in deferred.parameters())  # large tensors were deferred
        assert sum(p.numel() for p in deferred.parameters()) == real


def test_the_check_leaves_the_runs_initialisation_as_it_was(tmp_path) -> None:
    checked = Runner(small(tmp_path / "a"))
    unchecked = Runner(small(tmp_path / "b"), check_sizes=False)
    for r in (checked, unchecked):
        r.lock.release()
    a, b = checked.algo.state_dict(), unchecked.algo.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert checked.spec.obs_dim == unchecked.spec.obs_dim


def test_available_memory_reads_meminfo_and_falls_back(monkeypatch) -> None:
    got = limits.available_memory("cpu")
    if Path("/proc/meminfo").exists():
        assert got is not None and got[1] == "available" and got[0] > 0
    real_open = open

    def no_proc(path, *args, **kwargs):
        if str(path) == "/proc/meminfo":
            raise FileNotFoundError(path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", no_proc)
    fallback = limits.available_memory("cpu")
    assert fallback is None or (fallback[1] == "in all" and fallback[0] > 0)
    assert limits.available_memory("mps") is None  # unknown: nothing is refused
    limits.check_memory([limits.MemoryPart("x", 10**30, "a=1")], None)


# ------------------------------------------------------------------------ agent counts
@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"num_predators": 100000}, r"option 'num_predators' must be an integer in \[1, 64\], got 100000"),
        ({"num_obstacles": 65}, r"option 'num_obstacles' must be an integer in \[0, 64\], got 65"),
        ({"num_predators": 64, "num_prey": 64}, r"num_predators=64, num_prey=64, num_obstacles=2 make 130 entities; at most 128"),
    ],
)  # fmt: skip
def test_agent_counts_are_capped_where_the_env_would_hang(options, message) -> None:
    start = time.monotonic()
    with pytest.raises(ValueError, match=message):
        make_vec_env("predator_prey", 1, **options)
    with pytest.raises(ValueError, match=r"'num_agents' must be an integer in \[1, 64\]"):
        make_vec_env("cooperative_navigation", 1, num_agents=100000)
    assert time.monotonic() - start < 5


def test_the_largest_world_allowed_builds_in_seconds() -> None:
    start = time.monotonic()
    env = make_vec_env("predator_prey", 1, num_predators=64, num_prey=62, num_obstacles=2)
    assert env.num_agents == 64 and time.monotonic() - start < 60


def test_a_huge_agent_count_is_one_line_at_the_cli(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["train", "--run-dir", str(tmp_path / "r"), "--env-option", "num_predators=100000"])
    assert info.value.code == 2
    assert "option 'num_predators' must be an integer in [1, 64], got 100000" in _err_line(capsys)


# ------------------------------------------------------------------------------ warnings
def test_a_batch_the_run_can_never_draw_is_warned_of_at_start(tmp_path, capsys) -> None:
    runner = Runner(small(tmp_path / "a", buffer_size=20))  # rounded up to 24 (8 envs)
    runner.lock.release()
    line = _err_line(capsys)
    assert line.startswith("mira: warning: masac.batch_size=32 is more than the 24 transitions")
    assert "(schedule.buffer_size=20): it will make no update" in line
    cfg = small(tmp_path / "b")
    cfg.masac.batch_size = 10**6  # more than the run's 400 env steps
    Runner(cfg).lock.release()
    assert "(schedule.episodes=16)" in _err_line(capsys)
    Runner(small(tmp_path / "c")).lock.release()  # a drawable batch: no warning
    assert capsys.readouterr().err == ""


def test_an_eta_past_a_week_is_warned_of_once() -> None:
    now = [0.0]
    out = std_io.StringIO()
    watch = limits.EtaWatch(10**9, stream=out, clock=lambda: now[0])
    watch.update(0, warmup=True)  # the warm-up's rate says nothing
    now[0] = 5.0
    watch.update(0, warmup=False)  # learning starts: the rate is measured from here
    now[0] = 35.0
    watch.update(80, warmup=False)  # 80 episodes in 30 s: 10^9 take 12 years
    now[0] = 70.0
    watch.update(160, warmup=False)
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mira: warning: at the rate measured")
    assert "about 11.9 years, more than 7.0 days" in lines[0]
    quick = std_io.StringIO()
    fine = limits.EtaWatch(1000, stream=quick, clock=lambda: now[0])
    fine.update(0, warmup=False)
    now[0] += 40.0
    fine.update(100, warmup=False)
    assert fine.done and quick.getvalue() == ""


def test_a_run_with_an_endless_budget_warns_while_it_trains(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(limits.EtaWatch, "after_s", 0.0)
    cfg = small(tmp_path / "r", buffer_size=1000)
    cfg.schedule.episodes, cfg.schedule.warmup_steps = limits.MAX_EPISODES, 40
    runner = Runner(cfg)
    real, steps = runner._collect_step, {"n": 0}

    class Enough(Exception):
        pass

    def collect(*args, **kwargs):
        steps["n"] += 1
        if steps["n"] > 60:  # two batches of episodes after the warm-up
            raise Enough
        return real(*args, **kwargs)

    runner._collect_step = collect
    with pytest.raises(Enough):
        runner.run()
    err = [x for x in capsys.readouterr().err.splitlines() if "warning" in x]
    assert len(err) == 1 and "of schedule.episodes=1000000000 take about" in err[0]


# --------------------------------------------------------------------- allocation errors
@pytest.mark.parametrize(
    "exc",
    [
        RuntimeError(
            "[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: can't allocate "
            "memory: you tried to allocate 4000000000000 bytes. Error code 12 (Cannot allocate memory)"
        ),
        MemoryError(),
    ],
)
def test_an_allocation_failure_anywhere_is_one_line(tmp_path, monkeypatch, capsys, exc) -> None:
    def fail(*args, **kwargs):
        raise exc

    monkeypatch.setattr(runner_mod.ReplayBuffer, "for_env", fail)
    with pytest.raises(SystemExit) as info:
        main(["train", "--run-dir", str(tmp_path / "r"), *QUIET])
    assert info.value.code == 2
    line = _err_line(capsys)
    assert line.startswith("mira: error: out of memory: an allocation")
    assert ("of 4.0 TB failed" in line) == isinstance(exc, RuntimeError)


def test_other_runtime_errors_keep_their_traceback(tmp_path, monkeypatch, capsys) -> None:
    def bug(*args, **kwargs):
        raise RuntimeError("a bug, not a size")

    monkeypatch.setattr(runner_mod.ReplayBuffer, "for_env", bug)
    monkeypatch.setenv("MIRA_DEBUG", "0")
    # A bug is reported as one, with its traceback in a file (MIRA_DEBUG=1 raises it).
    with pytest.raises(SystemExit) as info:
        main(["train", "--run-dir", str(tmp_path / "r"), *QUIET])
    line = _err_line(capsys)
    assert info.value.code == 1 and "internal error, please report" in line
    path = line.split("traceback in ")[1].split(": ")[0]
    with open(path) as f:
        assert "a bug, not a size" in f.read()
    os.remove(path)
    monkeypatch.setenv("MIRA_DEBUG", "1")
    with pytest.raises(RuntimeError, match="a bug"):
        main(["train", "--run-dir", str(tmp_path / "r2"), *QUIET])


# ---------------------------------------------------------------------- command-line bounds
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--schedule.episodes", "1000000000000"],
         "schedule.episodes must be an integer in [1, 1000000000], got 1000000000000"),
        (["render", "--steps", "0"], "steps must be an integer in [1, 1000], got 0"),
        (["render", "--steps", "100000"], "steps must be an integer in [1, 1000], got 100000"),
        (["report", "SWEEP", "--bootstrap", "1000000000000"],
         "bootstrap must be an integer in [1, 1000000], got 1000000000000"),
        (["report", "SWEEP", "--bootstrap", "0"], "bootstrap must be an integer in [1, 1000000], got 0"),
        (["report", "SWEEP", "--margin", "0"], "margin must be a finite number > 0"),
    ],
)  # fmt: skip
def test_counts_outside_their_range_are_one_line_before_work(tmp_path, capsys, argv, message):
    argv = [str(tmp_path / "sweep") if a == "SWEEP" else a for a in argv]
    out = tmp_path / "out.gif"
    extra = ["--out", str(out)] if argv[0] == "render" else []
    extra += ["--run-dir", str(tmp_path / "run")] if argv[0] == "train" else []
    with pytest.raises(SystemExit) as info:
        main([*argv, *extra])
    assert info.value.code == 2
    assert _err_line(capsys).startswith(f"mira: error: {message}")
    assert not out.exists() and not (tmp_path / "run").exists()
