"""Opening a run directory from someone else runs no code: checkpoints load as plain data
only (``torch.load(weights_only=True)``), a PettingZoo env's pickled state is unpickled
only on the resuming user's say-so, and no file mira writes in a run or sweep directory is
opened through a planted link. Checkpoints are streamed to disk, hashed as they go."""

from __future__ import annotations

import hashlib
import io as _io
import json
import math
import os
import pickle
import shutil
import sys
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from mira_marl.cli import main
from mira_marl.experiments import sweep as sw
from mira_marl.training import io
from mira_marl.training.config import TrainConfig
from mira_marl.training.evaluation import load_run_config
from mira_marl.training.runner import Runner, numpy_rng_state, set_numpy_rng_state

TINY = [
    "--schedule.episodes", "16", "--schedule.warmup_steps", "100", "--masac.hidden", "16",
    "--masac.batch_size", "32", "--logging.progress", "off", "--logging.eval_every", "0",
    "--logging.eval_episodes", "4", "--logging.log_every", "8", "--logging.checkpoint_every", "8",
]  # fmt: skip
HEADER = len(io.CKPT_MAGIC) + 64 + 1  # magic line, SHA-256 in hex, newline
PZ_ENV = "tests.pz_toy:parallel_env"


class Planted:
    """Unpickled, it creates ``marker``: a harmless stand-in for the ``os.system`` call a
    crafted checkpoint could make."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def write_with_header(path: Path, state: dict) -> None:
    """``state`` (anything pickle takes) as a checkpoint with a valid header: the hash is
    in the file it checks, so whoever writes the file can write a matching one."""
    buf = _io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    path.write_bytes(io.CKPT_MAGIC + digest + b"\n" + payload)


def plant(run: Path, marker: Path) -> None:
    """Every checkpoint of ``run`` rewritten to hold a ``Planted`` object."""
    paths = io.checkpoint_paths(run)
    assert paths
    for path in paths:
        state = io.read_checkpoint(path)
        state["counters"]["planted"] = Planted(marker)
        write_with_header(path, state)


def one_error_line(capsys) -> str:
    lines = [s for s in capsys.readouterr().err.strip().splitlines() if s.startswith("mira:")]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished 16-episode predator-prey MASAC run with checkpoints at 8 and 16."""
    run = tmp_path_factory.mktemp("trained") / "run"
    main(["train", "--run_dir", str(run), *TINY])
    return run


@pytest.fixture
def run(trained, tmp_path) -> Path:
    """A copy of ``trained`` to plant things in."""
    return Path(shutil.copytree(trained, tmp_path / "run"))


@pytest.fixture
def marker(tmp_path) -> Path:
    return tmp_path / "ran.marker"


# ------------------------------------------------------------------- crafted checkpoints
def test_a_crafted_checkpoint_runs_nothing_under_eval(run, marker, capsys) -> None:
    plant(run, marker)
    with pytest.raises(SystemExit) as exc:
        main(["eval", str(run), "--episodes", "2"])
    assert exc.value.code == 2 and not marker.exists()
    err = one_error_line(capsys)
    assert "ckpt_00000016.pt" in err and "which is never loaded" in err
    assert "may hold only tensors, dict/list/tuple" in err


def test_a_crafted_checkpoint_runs_nothing_under_resume(run, marker, capsys) -> None:
    plant(run, marker)
    (run / "summary.json").unlink()  # as if it had stopped after its last checkpoint
    with pytest.raises(SystemExit) as exc:
        main(["train", "--resume", str(run)])
    assert exc.value.code == 2 and not marker.exists()
    err = one_error_line(capsys)
    # Refused, and not skipped in favour of the older checkpoint (which is crafted too).
    assert "ckpt_00000016.pt" in err and "never loaded" in err
    assert (run / "checkpoints" / "ckpt_00000016.pt").exists()  # not renamed *.corrupt


def test_a_crafted_checkpoint_runs_nothing_under_crossplay(run, marker, tmp_path, capsys) -> None:
    plant(run, marker)
    argv = ["crossplay", str(run), "--episodes", "2", "--prey-types", "random"]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "cp")])
    assert exc.value.code == 2 and not marker.exists()
    assert "never loaded" in one_error_line(capsys)


def test_a_crafted_checkpoint_runs_nothing_under_sweep_resume(run, marker, tmp_path) -> None:
    """A sweep whose one trial stopped after its last checkpoint: ``--resume`` resumes the
    trial in a process of its own, which refuses the checkpoint in one line of its log."""
    sweep = tmp_path / "sweep"
    groups = [sw.SweepGroup(algos=["masac"], envs=["predator_prey"], seeds=[0])]
    (trial,) = sw.expand(groups)
    sw.write_manifest(sweep, [trial], groups)
    trial_run = sw.trial_dir(sweep, trial)
    shutil.copytree(run, trial_run)
    (trial_run / "summary.json").unlink()
    plant(trial_run, marker)
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--resume", str(sweep), "--no-report", "--max-retries", "0"])
    assert exc.value.code == 1 and not marker.exists()
    log = (sweep / "logs" / f"{trial.name}.log").read_text()
    errors = [s for s in log.splitlines() if s.startswith("mira: error:")]
    assert len(errors) == 1 and "never loaded" in errors[0], log[-2000:]
    assert "Traceback" not in log


def test_a_headerless_file_is_not_opened_as_a_checkpoint(tmp_path, marker) -> None:
    path = tmp_path / "checkpoints" / "ckpt_00000001.pt"
    path.parent.mkdir()
    torch.save({"counters": {"planted": Planted(marker)}}, path)
    with pytest.raises(io.CheckpointError, match="has no 'MIRA-CHECKPOINT 1' header"):
        io.read_checkpoint(path)
    assert not marker.exists()
    torch.save({"counters": {"episodes": 1}}, path)  # plain data, but no header either
    with pytest.raises(io.CheckpointError, match=r"not a checkpoint mira-marl 0\.1 wrote"):
        io.read_checkpoint(path)


def test_a_torch_whose_safe_loader_is_unsound_loads_nothing(trained, monkeypatch) -> None:
    """torch before 2.6 (installed around pyproject.toml's floor) is refused by name."""
    monkeypatch.setattr(torch, "__version__", "2.5.1")
    with pytest.raises(io.UnsafeCheckpointError, match=r"torch 2\.5\.1 is older than 2\.6"):
        io.read_checkpoint(io.checkpoint_paths(trained)[-1])


def test_every_checkpoint_the_runner_writes_is_plain_data(trained) -> None:
    """torch's safe loader itself (not ours) takes them: NumPy's random state is stored as
    a tensor, the PettingZoo env's pickled state only on request."""
    for path in io.checkpoint_paths(trained):
        payload = path.read_bytes()[HEADER:]
        state = torch.load(_io.BytesIO(payload), weights_only=True)
        assert isinstance(state["rng"]["numpy"]["key"], torch.Tensor)
        assert state["rng"]["numpy"]["key"].shape == (624,)


def test_numpys_random_state_round_trips_through_a_checkpoint(tmp_path) -> None:
    np.random.seed(7)
    np.random.normal()  # leaves a cached Gaussian (has_gauss) in the state
    path = io.save_checkpoint(tmp_path, 1, {"numpy": numpy_rng_state()}, keep=1)
    want = (np.random.random(5), np.random.normal())
    np.random.seed(0)
    set_numpy_rng_state(io.read_checkpoint(path)["numpy"], path)
    got = (np.random.random(5), np.random.normal())
    np.testing.assert_array_equal(got[0], want[0])
    assert got[1] == want[1]


def test_a_save_of_anything_but_plain_data_is_refused_naming_the_field(tmp_path) -> None:
    state = {"rng": {"numpy": np.random.get_state()}, "algo": {}}
    with pytest.raises(TypeError, match=r"checkpoint\.rng\.numpy\[1\] is a numpy\.ndarray"):
        io.save_checkpoint(tmp_path, 1, state, keep=1)
    with pytest.raises(TypeError, match=r"checkpoint\.where is a pathlib[\w.]*Path"):
        io.save_checkpoint(tmp_path, 1, {"where": tmp_path}, keep=1)
    assert not io.checkpoint_paths(tmp_path)  # nothing written


# ------------------------------------------------------------------- PettingZoo env state
def pz_config(run: Path, **system) -> TrainConfig:
    settings = {
        "algo": "masac", "env": PZ_ENV, "env_option": ["discrete=False"],
        "schedule.episodes": 16, "schedule.warmup_steps": 100, "masac.hidden": [16],
        "masac.batch_size": 32, "logging.progress": "off", "logging.eval_episodes": 4,
        "logging.log_every": 8, "logging.checkpoint_every": 8, "run_dir": str(run),
    }  # fmt: skip
    settings.update({f"system.{k}": v for k, v in system.items()})
    return TrainConfig.from_settings(settings)


def resume_pz(run: Path, episodes: int = 24, **system) -> Runner:
    cfg = pz_config(run, **system)
    cfg.schedule.episodes, cfg.resume = episodes, run
    runner = Runner(cfg, resume=True)
    runner.lock.release()
    return runner


@pytest.fixture(scope="module")
def pz_run(tmp_path_factory) -> Path:
    """A finished 16-episode run on the toy PettingZoo env, without pickled env state."""
    run = tmp_path_factory.mktemp("pz") / "run"
    Runner(pz_config(run)).run()
    return run


def test_a_pettingzoo_run_resumes_without_pickling_by_default(pz_run, tmp_path, capsys) -> None:
    """The checkpoint holds plain data only (each copy's episode number and actions since
    its reset, replayed on resume: tests/test_pettingzoo_e2e.py), and resumes silently."""
    run = Path(shutil.copytree(pz_run, tmp_path / "run"))
    ck = io.read_checkpoint(io.checkpoint_paths(run)[-1])
    assert ck["env"]["pickle"] is None and ck["eval_env"]["pickle"] is None
    assert ck["env"]["version"] == 2 and len(ck["env"]["actions"]) == 8
    capsys.readouterr()
    runner = resume_pz(run)
    assert not [s for s in capsys.readouterr().err.splitlines() if s.startswith("mira: note:")]
    assert runner.episodes == 16
    runner.lock.acquire()
    runner.run()
    assert json.loads((run / "summary.json").read_text())["episodes"] == 24


def test_a_pickled_env_state_is_unpickled_only_when_the_resume_asks(
    pz_run, tmp_path, marker, capsys
) -> None:
    """The checkpoint holds a pickle that would run code: a resume without the flag does
    not unpickle it, and the run's config.json claiming the flag does not switch it on."""
    run = Path(shutil.copytree(pz_run, tmp_path / "run"))
    for path in io.checkpoint_paths(run):
        state = io.read_checkpoint(path)
        state["env"]["pickle"] = pickle.dumps(Planted(marker))
        write_with_header(path, state)
    config = json.loads((run / "config.json").read_text())
    config["system"]["pickle_env_state"] = True
    (run / "config.json").write_text(json.dumps(config))
    capsys.readouterr()
    resume_pz(run)
    assert not marker.exists()
    (note,) = [s for s in capsys.readouterr().err.splitlines() if s.startswith("mira: note:")]
    assert "unpickled only with --system.pickle_env_state" in note
    assert not load_run_config(run, [PZ_ENV]).system.pickle_env_state  # what --resume reads
    # Asked for by the resuming user, it is unpickled: for runs they trust.
    with pytest.raises(ValueError, match="not one this adapter wrote"):  # but it ran
        resume_pz(run, pickle_env_state=True)
    assert marker.exists()


def test_with_the_opt_in_the_env_state_is_a_byte_tensor(tmp_path) -> None:
    run = tmp_path / "run"
    Runner(pz_config(run, pickle_env_state=True)).run()
    ck = io.read_checkpoint(io.checkpoint_paths(run)[-1])
    blob = ck["env"]["pickle"]
    assert isinstance(blob, torch.Tensor) and blob.dtype == torch.uint8 and blob.dim() == 1


# ------------------------------------------------------------------ files in run dirs
@pytest.fixture
def victim(tmp_path) -> Path:
    """A user's file that a link in a shared directory points at."""
    path = tmp_path / "notes.txt"
    path.write_text("precious\n")
    return path


def test_a_symlinked_lock_leaves_its_target_intact(tmp_path, victim, capsys) -> None:
    run = tmp_path / "r"
    run.mkdir()
    (run / ".lock").symlink_to(victim)
    with pytest.raises(SystemExit) as exc:
        main(["train", "--run_dir", str(run), *TINY])
    assert exc.value.code == 2
    assert victim.read_text() == "precious\n"
    err = one_error_line(capsys)
    assert f"{str(run / '.lock')!r}: it is a symbolic link" in err and "remove it" in err


def test_a_symlinked_lock_in_a_run_to_resume_leaves_its_target_intact(run, victim, capsys) -> None:
    (run / ".lock").unlink()
    (run / ".lock").symlink_to(victim)
    with pytest.raises(SystemExit) as exc:
        main(["train", "--resume", str(run), "--schedule.episodes", "24"])
    assert exc.value.code == 2 and victim.read_text() == "precious\n"
    assert "symbolic link" in one_error_line(capsys)


@pytest.mark.parametrize("kind", ["hard link", "FIFO", "directory"])
def test_a_lock_that_is_not_a_plain_file_is_refused(tmp_path, victim, kind) -> None:
    run = tmp_path / "r"
    run.mkdir()
    lock = run / ".lock"
    if kind == "hard link":
        os.link(victim, lock)
    elif kind == "FIFO":
        os.mkfifo(lock)
    else:
        lock.mkdir()
    with pytest.raises(io.RunDirError, match=r"\.lock'?: it is a") as exc:
        io.RunLock(run).acquire()
    assert "\n" not in str(exc.value)
    assert victim.read_text() == "precious\n"


def test_planted_temporary_files_are_replaced_not_followed(tmp_path, victim) -> None:
    """An atomic write's temporary name and the writability probe's, linked to a user's
    file: the write goes to a new file, the link is gone, the target is untouched."""
    run = tmp_path / "r"
    (run / "checkpoints").mkdir(parents=True)
    for name in (".config.json.tmp", ".write-probe.tmp", "checkpoints/.ckpt_00000001.pt.tmp"):
        (run / name).symlink_to(victim)
    io.write_json(run / "config.json", {"a": 1})
    io.probe_writable(run)
    path = io.save_checkpoint(run, 1, {"w": torch.ones(3)}, keep=1)
    assert victim.read_text() == "precious\n"
    assert json.loads((run / "config.json").read_text()) == {"a": 1}
    assert not (run / "config.json").is_symlink() and not path.is_symlink()
    assert torch.equal(io.read_checkpoint(path)["w"], torch.ones(3))
    assert not [p for p in (run, run / "checkpoints") for q in p.iterdir() if q.is_symlink()]


def test_a_symlinked_trial_log_is_refused_in_one_line(tmp_path, victim) -> None:
    log = tmp_path / "logs" / "predator_prey__masac__s0.log"
    log.parent.mkdir()
    log.symlink_to(victim)
    rc, _, tail = sw.run_trial_process([sys.executable, "-c", "print('hi')"], str(log))
    assert rc == 2 and "\n" not in tail
    assert tail.startswith("mira sweep: error: refusing to open") and "symbolic link" in tail
    assert victim.read_text() == "precious\n"


def test_a_lone_trial_replaces_the_link_a_seed_batch_left(tmp_path, victim) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "pp__masac__seeds-0-1.log").write_text("the batch's log\n")
    own = logs / "pp__masac__s0.log"
    own.symlink_to("pp__masac__seeds-0-1.log")  # as batch_command links it
    sw._own_log(own)
    assert not own.exists() and (logs / "pp__masac__seeds-0-1.log").read_text()
    planted = logs / "pp__masac__s1.log"
    planted.symlink_to(victim)
    sw._own_log(planted)
    assert planted.is_symlink()  # not ours: left for the attempt to refuse


def test_the_status_display_does_not_block_on_a_fifo_log(tmp_path) -> None:
    log = tmp_path / "t.log"
    os.mkfifo(log)
    got: list = []
    reader = threading.Thread(target=lambda: got.append(sw.trial_progress(log)), daemon=True)
    reader.start()
    reader.join(timeout=10)
    assert not reader.is_alive() and got == [None]


# --------------------------------------------------------------------- streaming saves
def test_the_streaming_save_round_trips_without_a_copy_in_memory(tmp_path) -> None:
    state = {
        "big": torch.randn(2_500_000),  # 10 MB
        "ints": torch.arange(5),
        "half": torch.ones(3, dtype=torch.float16),
        "nested": {"list": [1, 2.5, "x", None, True, (3, 4)], 7: math.inf},
    }
    tracemalloc.start()
    try:
        path = io.save_checkpoint(tmp_path, 3, state, keep=2)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    data = path.read_bytes()
    payload = data[HEADER:]
    # Saved in memory first, the payload would be held at least twice over as bytes.
    assert peak < len(payload) / 4, (peak, len(payload))
    # The layout of a hash computed up front: magic line, SHA-256 of the payload, payload.
    assert data.startswith(io.CKPT_MAGIC) and data[HEADER - 1 : HEADER] == b"\n"
    assert data[len(io.CKPT_MAGIC) : HEADER - 1] == hashlib.sha256(payload).hexdigest().encode()
    back = io.read_checkpoint(path)
    assert back.keys() == state.keys()
    for key in ("big", "ints", "half"):
        assert torch.equal(back[key], state[key]) and back[key].dtype == state[key].dtype
    assert back["nested"] == state["nested"]


def test_a_checkpoint_hashed_up_front_still_loads(tmp_path) -> None:
    path = tmp_path / "checkpoints" / "ckpt_00000002.pt"
    path.parent.mkdir()
    write_with_header(path, {"w": torch.arange(4), "rows": [{"episodes": 8}]})
    assert io.read_checkpoint(path)["rows"] == [{"episodes": 8}]


@pytest.mark.parametrize("damage", ["flip", "truncate", "no hash written"])
def test_a_damaged_streamed_checkpoint_is_detected(tmp_path, damage) -> None:
    path = io.save_checkpoint(tmp_path, 1, {"w": torch.randn(10_000)}, keep=1)
    data = bytearray(path.read_bytes())
    if damage == "flip":  # deep in the payload, where torch itself would not notice
        data[len(data) * 3 // 4] ^= 0x10
    elif damage == "truncate":
        del data[len(data) // 2 :]
    else:  # the placeholder a save writes before its hash is known
        data[len(io.CKPT_MAGIC) : HEADER - 1] = b"0" * 64
    path.write_bytes(bytes(data))
    with pytest.raises(io.CheckpointError, match="fails its SHA-256 check") as exc:
        io.read_checkpoint(path)
    assert path.name in str(exc.value) and "\n" not in str(exc.value)
