"""Atomic files, the metrics table, checkpoints and the progress line."""

from __future__ import annotations

import collections
import csv
import io
import json
import math
import os
import re
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temporary file and rename, so a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


# ----------------------------------------------------------------------------- run lock
LOCK_FILE = ".lock"


class RunDirBusy(ValueError):
    """Another live process holds the run directory."""


class RunLock:
    """An exclusive OS lock (``flock``) on ``run_dir/.lock``, held until ``release`` or
    until the process dies (the kernel drops it then, so a killed run never leaves a
    stale lock). The holder's PID is written into the file for the refusal message."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        try:
            import fcntl
        except ImportError:  # not POSIX: no OS lock available, run unguarded
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirBusy(
                f"run_dir {str(self.path.parent)!r} is in use by another process (PID "
                f"{holder}); wait for it to finish, or pick another directory"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __del__(self) -> None:
        self.release()


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(
        path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    )


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, tuple):
        return list(obj)
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def write_csv(
    path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None
) -> None:
    """Rewrite the whole table atomically (rows are few: one per logging interval)."""
    cols = list(columns) if columns else []
    for row in rows:
        cols.extend(k for k in row if k not in cols)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, restval="", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(v) for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def _fmt(v: Any) -> Any:
    """Floats with 6 significant digits; NaN and inf literally (``nan``, ``inf``, ``-inf``),
    so a diverged value is never mistaken for one that was not logged (a blank cell)."""
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if not math.isfinite(v) else f"{v:.6g}"
    return v


def read_csv(path: Path) -> list[dict[str, float]]:
    """Read a table written by ``write_csv`` back as floats (empty cells, not logged: NaN)."""
    with open(path, newline="") as f:
        return [
            {k: (float(v) if v != "" else math.nan) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


# --------------------------------------------------------------------------- checkpoints
_CKPT = re.compile(r"^ckpt_(\d+)\.pt$")


def checkpoint_paths(run_dir: Path) -> list[Path]:
    """Checkpoints of a run, oldest first."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT.match(p.name))]
    return [p for _, p in sorted(found)]


def save_checkpoint(run_dir: Path, episode: int, state: Mapping[str, Any], keep: int) -> Path:
    """Write ``checkpoints/ckpt_<episode>.pt`` atomically; keep the newest ``keep``."""
    buf = io.BytesIO()
    torch.save(dict(state), buf)
    path = Path(run_dir) / "checkpoints" / f"ckpt_{episode:08d}.pt"
    atomic_write_bytes(path, buf.getvalue())
    for old in checkpoint_paths(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(run_dir: Path, name: str | None = None) -> tuple[Path, dict[str, Any]]:
    """Load the newest checkpoint, or the one called ``name`` (file name or path)."""
    if name is not None:
        path = Path(name)
        if not path.exists():
            path = Path(run_dir) / "checkpoints" / name
        if not path.exists():
            have = [p.name for p in checkpoint_paths(run_dir)]
            raise FileNotFoundError(
                f"checkpoint {name!r} not found in {run_dir}; available: {have}"
            )
    else:
        paths = checkpoint_paths(run_dir)
        if not paths:
            raise FileNotFoundError(f"no checkpoints in {Path(run_dir) / 'checkpoints'}")
        path = paths[-1]
    return path, torch.load(path, map_location="cpu", weights_only=False)


# ------------------------------------------------------------------------------ progress
class Progress:
    """A live line on a terminal, plain periodic lines otherwise (or nothing)."""

    rate_window_s: float = 120.0
    """The ETA extrapolates the episode rate of about this many recent seconds."""

    def __init__(
        self, total_episodes: int, mode: str = "auto", every_s: float = 10.0, stream=None
    ) -> None:
        self.stream = stream or sys.stderr
        if mode == "auto":
            mode = "bar" if getattr(self.stream, "isatty", lambda: False)() else "lines"
        self.mode, self.total, self.every_s = mode, total_episodes, every_s
        self._last = 0.0
        # (time, episodes) of recent updates: the ETA uses the recent episode rate, as the
        # average since the start is inflated by the fast random warm-up (and by a resume).
        self._recent: collections.deque[tuple[float, int]] = collections.deque()

    def update(
        self,
        episodes: int,
        env_steps: int,
        ret: float,
        steps_per_s: float,
        elapsed: float,
        force: bool = False,
    ) -> None:
        if self.mode == "off":
            return
        now = time.monotonic()
        self._recent.append((now, episodes))
        while len(self._recent) > 2 and now - self._recent[1][0] >= self.rate_window_s:
            self._recent.popleft()
        if not force and now - self._last < (0.5 if self.mode == "bar" else self.every_s):
            return
        self._last = now
        frac = episodes / max(self.total, 1)
        t0, ep0 = self._recent[0]
        rate = (episodes - ep0) / (now - t0) if now > t0 else 0.0  # episodes per second
        eta = (self.total - episodes) / rate if rate > 0 else math.nan
        line = (
            f"episodes {episodes}/{self.total} ({100 * frac:4.1f}%)  return "
            f"{'--' if math.isnan(ret) else f'{ret:.2f}':>8}  "
            f"{steps_per_s:8.0f} env-steps/s  elapsed {_hms(elapsed)}  eta {_hms(eta)}"
        )
        if self.mode == "bar":
            self.stream.write("\r" + line + "\x1b[K")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.mode == "bar":
            self.stream.write("\n")
            self.stream.flush()


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(seconds)
    return (
        f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"
        if s >= 3600
        else f"{s // 60:02d}:{s % 60:02d}"
    )
