"""A run never fails silently: NaN and inf stop it with one line and keep its checkpoint."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from mira_marl.cli import main
from mira_marl.training import io
from mira_marl.training.config import ALGORITHMS, LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import NonFiniteError, Runner
from tests.signals import interrupt_at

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
    sections = [ALGORITHMS[algo].config_field]
    if sections[0] in ("mira", "mambpo"):  # MASAC underneath: its actor-critic sizes too
        sections.append("masac")
    for section in sections:
        sub = getattr(cfg, section)
        for name, value in (
            ("hidden", 16), ("batch_size", 32), ("model_hidden", 16), ("encoder_hidden", 16)
        ):  # fmt: skip
            if hasattr(sub, name):
                # Widths are tuples in most configs, one int in MAAC's.
                setattr(sub, name, (value,) if isinstance(getattr(sub, name), tuple) else value)
    if algo == "coma":
        cfg.coma.actor_warmup_steps = 0
    return cfg


def poison_after(runner: Runner, updates: int, where: str) -> None:
    """From the ``updates``-th update on, corrupt a parameter or report a NaN loss (in the
    algorithm the run's loop updates: its one-seed stack, metrics ``[1]``)."""
    algo = runner.loop().algo
    real = algo.update
    calls = {"n": 0}

    def update(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] >= updates:
            if where == "parameter":
                with torch.no_grad():
                    next(iter(algo.parameters())).fill_(math.nan)
            else:
                out = {**out, "losses/injected": torch.full((1,), math.inf)}
        return out

    algo.update = update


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
        args = [
            "train",
            "--algo",
            "vdn",
            "--run-dir",
            str(tmp_path / "v"),
            "--schedule.episodes",
            "200",
        ]
        main(
            [
                *args,
                "--schedule.warmup_steps",
                "200",
                "--vdn.lr",
                "1e12",
                "--logging.progress",
                "off",
            ]
        )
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


# --------------------------------------------------------------------------- checkpoints
def _finished(run_dir: Path, algo: str = "masac", episodes: int = 32) -> TrainConfig:
    cfg = small(run_dir, algo)
    cfg.schedule.episodes = episodes
    Runner(cfg).run()
    return cfg


def _resume(cfg: TrainConfig, episodes: int, checkpoint: str | None = None) -> Runner:
    again = small(cfg.run_dir, cfg.algo)
    again.schedule.episodes = episodes
    again.resume, again.checkpoint = cfg.run_dir, checkpoint
    return Runner(again, resume=True)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip"])
def test_a_damaged_newest_checkpoint_falls_back_with_a_warning(tmp_path, capsys, damage) -> None:
    cfg = _finished(tmp_path / "r")
    older, newest = io.checkpoint_paths(cfg.run_dir)
    data = newest.read_bytes()
    if damage == "truncate":
        newest.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        newest.write_bytes(b"not a checkpoint at all" * 10)
    else:  # one flipped bit deep in the payload, where torch itself would not notice
        i = len(data) * 3 // 4
        newest.write_bytes(data[:i] + bytes([data[i] ^ 0x10]) + data[i + 1 :])
    with pytest.raises(io.CheckpointError, match=newest.name):
        io.read_checkpoint(newest)
    runner = _resume(cfg, 40)
    err = capsys.readouterr().err
    assert f"mira: warning: checkpoint {str(newest)!r}" in err and f"using {older.name}" in err
    assert runner.episodes == io.checkpoint_episode(older)
    # Kept for inspection, out of the rotation.
    assert (newest.parent / f"{newest.name}.corrupt").exists() and not newest.exists()
    runner.run()
    assert runner.episodes == 40


def test_no_intact_checkpoint_names_every_file(tmp_path) -> None:
    cfg = _finished(tmp_path / "r")
    paths = io.checkpoint_paths(cfg.run_dir)
    for p in paths:
        p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(io.CheckpointError, match="no intact checkpoint") as info:
        _resume(cfg, 40)
    assert all(p.name in str(info.value) for p in paths)
    io.RunLock(cfg.run_dir).acquire().release()


def test_resume_from_a_chosen_checkpoint_sets_the_newer_aside(tmp_path) -> None:
    cfg = _finished(tmp_path / "r")
    older, newest = io.checkpoint_paths(cfg.run_dir)
    runner = _resume(cfg, 32, checkpoint=older.name)
    assert runner.episodes == io.checkpoint_episode(older)
    assert (newest.parent / f"{newest.name}.superseded").exists()
    runner.run()  # re-runs to 32 and writes its own newest checkpoint again
    assert [p.name for p in io.checkpoint_paths(cfg.run_dir)][-1] == newest.name
    with pytest.raises(ValueError, match="needs --resume"):
        TrainConfig(checkpoint="ckpt_00000008.pt").validate()


def test_checkpoints_verify_themselves_and_stale_tmp_files_go(tmp_path) -> None:
    cfg = _finished(tmp_path / "r")
    newest = io.checkpoint_paths(cfg.run_dir)[-1]
    assert newest.read_bytes().startswith(io.CKPT_MAGIC)
    assert io.read_checkpoint(newest)["counters"]["episodes"] == 32
    stale = cfg.run_dir / "checkpoints" / ".ckpt_00000040.pt.tmp"
    stale.write_bytes(b"half")
    _resume(cfg, 32).run()
    assert not stale.exists()


# ------------------------------------------------------------------------------ signals


def _tables(run_dir: Path) -> tuple[list[dict], list[dict]]:
    rows = [
        {k: v for k, v in r.items() if not k.startswith("time/") and k not in ("wall_time", "env_steps_per_s")}
        for r in io.read_csv(run_dir / "metrics.csv")
    ]  # fmt: skip
    return rows, io.read_csv(run_dir / "episodes.csv")


@pytest.mark.parametrize(
    ("algo", "sig"), [("masac", "SIGINT"), ("mira", "SIGTERM"), ("mambpo", "SIGTERM")]
)
def test_a_signal_checkpoints_the_step_and_resume_is_the_uninterrupted_run(
    tmp_path, capsys, algo, sig
) -> None:
    import signal

    from mira_marl.training.errors import RunInterrupted

    signum = getattr(signal, sig)
    cfg = small(tmp_path / "cut", algo)
    cfg.schedule.episodes = 40
    runner = Runner(cfg)
    interrupt_at(runner, 3 * 25 + 7, signum)  # inside episode batch 4, mid-interval
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(RunInterrupted, match=rf"{sig}: stopped at episode 24") as info:
        runner.run()
    assert info.value.exit_code == 128 + signum
    assert f"mira train --resume {cfg.run_dir}" in str(info.value)
    assert "finishing the current step" in capsys.readouterr().err
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers
    resumed = _resume(cfg, 40)
    assert resumed.env_steps == (3 * 25 + 7) * 8
    resumed.run()

    ref = small(tmp_path / "straight", algo)
    ref.schedule.episodes = 40
    Runner(ref).run()
    (rows, eps), (ref_rows, ref_eps) = _tables(cfg.run_dir), _tables(ref.run_dir)
    assert eps == ref_eps
    assert len(rows) == len(ref_rows) == 5
    for got, want in zip(rows, ref_rows, strict=True):
        assert got.keys() == want.keys()
        torch.testing.assert_close(
            torch.tensor(list(got.values())), torch.tensor(list(want.values())), equal_nan=True
        )


def test_sigint_to_mira_train_exits_130_with_the_resume_command(tmp_path) -> None:
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "r"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mira_marl.cli", "train", "--run-dir", str(run),
         "--schedule.episodes", "100000", "--schedule.warmup_steps", "100000", "--logging.eval_every", "0",
         "--logging.log_every", "8", "--logging.progress", "off", "--masac.hidden", "16"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.time() + 120
    while not (run / "metrics.csv").exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert f"continue with: mira train --resume {run}" in err.strip().splitlines()[-1]
    assert io.checkpoint_paths(run)


# ----------------------------------------------------------------------------- I/O errors
def test_an_unwritable_run_dir_is_one_line_before_any_setup(tmp_path, monkeypatch, capsys) -> None:
    import errno

    import mira_marl.training.runner as runner_mod

    built = []
    monkeypatch.setattr(runner_mod, "build_envs", lambda *a, **k: built.append(1))
    real_open = open

    def full_disk(path, mode="r", *args, **kwargs):
        if "w" in mode and str(tmp_path) in str(path):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_open(path, mode, *args, **kwargs)

    monkeypatch.setattr("builtins.open", full_disk)
    with pytest.raises(SystemExit) as info:
        main(["train", "--run-dir", str(tmp_path / "r"), "--logging.progress", "off"])
    assert info.value.code == 2 and not built  # refused before the env was built
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mira: error: run_dir")
    assert "No space left on device" in err[0]


def test_disk_full_during_a_write_is_one_line_and_leaves_no_tmp(
    tmp_path, monkeypatch, capsys
) -> None:
    import errno
    import os

    cfg = small(tmp_path / "r", "masac")
    runner = Runner(cfg)
    real_fsync = os.fsync

    def failing_fsync(fd: int) -> None:
        target = os.readlink(f"/proc/self/fd/{fd}")  # what this descriptor writes
        if "ckpt_" in target and target.endswith(".tmp"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(io.RunDirError, match=r"cannot write .*ckpt_00000008.pt.*No space left"):
        runner.run()
    left = [p.name for p in (cfg.run_dir / "checkpoints").iterdir()]
    assert not [n for n in left if n.endswith(".tmp")]
    assert (cfg.run_dir / "metrics.csv").exists()  # the rows written before are kept
