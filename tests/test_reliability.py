"""A run never fails silently: NaN and inf stop it with one line and keep its checkpoint."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from mira_marl.cli import main
from mira_marl.config import ALGORITHMS, LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training import io
from mira_marl.training.runner import NonFiniteError, Runner

ALGOS = ["masac", "mira", "maddpg", "coma", "maac", "vdn"]


def small(run_dir: Path, algo: str) -> TrainConfig:
    cfg = TrainConfig(
        algo=algo,
        run_dir=run_dir,
        schedule=ScheduleConfig(episodes=64, warmup_steps=200),
        logging=LoggingConfig(
            log_every=8, eval_every=0, eval_episodes=4, checkpoint_every=8, progress="off"
        ),
    )
    sub = getattr(cfg, ALGORITHMS[algo].config_field)
    for name, value in (("hidden", 16), ("batch_size", 32), ("model_hidden", 16)):
        if hasattr(sub, name):
            # Widths are tuples in most configs, one int in MAAC's.
            setattr(sub, name, (value,) if isinstance(getattr(sub, name), tuple) else value)
    if algo == "coma":
        sub.actor_warmup_steps = 0
    return cfg


def poison_after(runner: Runner, updates: int, where: str) -> None:
    """From the ``updates``-th update on, corrupt a parameter or report a NaN loss."""
    real = runner.algo.update
    calls = {"n": 0}

    def update(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] >= updates:
            if where == "parameter":
                with torch.no_grad():
                    next(runner.algo.parameters()).fill_(math.nan)
            else:
                out = {**out, "losses/injected": torch.tensor(math.inf)}
        return out

    runner.algo.update = update


@pytest.mark.parametrize("algo", ALGOS)
def test_nan_parameters_stop_every_algorithm_with_one_line(tmp_path, algo: str) -> None:
    runner = Runner(small(tmp_path / "r", algo))
    poison_after(runner, 40, "parameter")
    with pytest.raises(NonFiniteError) as info:
        runner.run()
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{algo}: non-finite parameter ")
    assert "at update 40, episode" in message and "Last good checkpoint" in message
    run = tmp_path / "r"
    assert not (run / "summary.json").exists()  # not marked finished
    # The checkpoints written before the NaN are intact and finite.
    for path in io.checkpoint_paths(run):
        _, ck = io.load_checkpoint(run, path.name)
        algo_state = ck["algo"]
        tensors = [t for t in _tensors(algo_state) if t.is_floating_point() and t.numel()]
        assert all(bool(torch.isfinite(t).all()) for t in tensors)


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _tensors(v)


def test_an_infinite_loss_is_named(tmp_path) -> None:
    runner = Runner(small(tmp_path / "r", "masac"))
    poison_after(runner, 3, "loss")
    with pytest.raises(NonFiniteError, match=r"non-finite losses/injected = inf at update 3"):
        runner.run()


def test_cli_exits_nonzero_with_the_message(tmp_path, capsys) -> None:
    # A huge learning rate makes VDN's Q-values overflow (the run once exited 0 with a CR).
    with pytest.raises(SystemExit) as info:
        args = ["train", "--algo", "vdn", "--run-dir", str(tmp_path / "v"), "--episodes", "200"]
        main([*args, "--warmup-steps", "200", "--vdn.lr", "1e12", "--progress", "off"])
    assert info.value.code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mira: error: vdn: non-finite ")


def test_metrics_write_nan_and_inf_literally(tmp_path) -> None:
    path = tmp_path / "m.csv"
    io.write_csv(path, [{"a": math.nan, "b": math.inf, "c": 1.5}, {"c": 2.0}])
    lines = path.read_text().splitlines()
    assert lines[1] == "nan,inf,1.5" and lines[2] == ",,2"  # blank: not logged
    rows = io.read_csv(path)
    assert math.isnan(rows[0]["a"]) and rows[0]["b"] == math.inf and math.isnan(rows[1]["a"])


# ------------------------------------------------------------------------ one writer per run


def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path) -> None:
    import os

    first = Runner(small(tmp_path / "r", "masac"))  # holds the lock until it runs or dies
    with pytest.raises(io.RunDirBusy, match=rf"in use by another process \(PID {os.getpid()}\)"):
        Runner(small(tmp_path / "r", "masac"), resume=True)
    first.run()
    # Released after the run: resuming (with nothing left to do) is allowed again.
    Runner(small(tmp_path / "r", "masac"), resume=True).lock.release()


def test_a_live_run_in_another_process_blocks_resume(tmp_path) -> None:
    import subprocess
    import sys
    import time

    run = tmp_path / "r"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mira_marl.training.io import RunLock;"
         f" lock = RunLock({str(run)!r}).acquire(); print('locked', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(io.RunDirBusy, match=rf"PID {holder.pid}"):
            io.RunLock(run).acquire()
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    io.RunLock(run).acquire().release()  # the kernel dropped the dead holder's lock


def test_train_into_a_non_empty_dir_without_checkpoint_is_refused(tmp_path) -> None:
    run = tmp_path / "r"
    run.mkdir()
    (run / "episodes.csv").write_text("episode,env_steps,return\n1,25,3.0\n")
    with pytest.raises(ValueError, match=r"is not empty \(episodes.csv\) and has no checkpoint"):
        Runner(small(run, "masac"))
    assert (run / "episodes.csv").read_text().endswith("3.0\n")  # untouched
    io.RunLock(run).acquire().release()  # the refused runner let go of the lock
