"""Atomic files, the metrics table, checkpoints and the progress line."""

from __future__ import annotations

import collections
import contextlib
import csv
import hashlib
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
    """Write via a temporary file and rename, so a crash never leaves half a file.

    The file is fsynced before the rename and the directory after it, so that once this
    returns the new content survives a power cut. A failed write (disk full, for
    instance) removes its temporary file and raises ``RunDirError`` naming the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{TMP_SUFFIX}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RunDirError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from exc
    _fsync_dir(path.parent)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on a directory; the rename itself is atomic
    finally:
        os.close(fd)


TMP_SUFFIX = ".tmp"


class RunDirError(ValueError):
    """The run directory cannot be written (disk full, read-only, no permission)."""


def remove_stale_tmp(run_dir: Path) -> list[Path]:
    """Delete temporary files a killed writer left behind (call with the run's lock held)."""
    run_dir = Path(run_dir)
    found = [
        p
        for d in (run_dir, run_dir / "checkpoints")
        if d.is_dir()
        for p in d.iterdir()
        if p.name.startswith(".") and p.name.endswith(TMP_SUFFIX)
    ]
    for p in found:
        p.unlink(missing_ok=True)
    return found


def probe_writable(run_dir: Path, size: int = 1 << 16) -> None:
    """Fail early, before an env or a network is built, if ``run_dir`` cannot take a file:
    write, fsync and delete ``size`` bytes there. Raises ``RunDirError`` in one line."""
    run_dir = Path(run_dir)
    probe = run_dir / f".write-probe{TMP_SUFFIX}"
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as f:
            f.write(b"\0" * size)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise RunDirError(
            f"run_dir {str(run_dir)!r} is not writable: {exc.strerror or exc}; "
            "free space, fix its permissions or pick another directory"
        ) from exc
    finally:
        with contextlib.suppress(OSError):
            probe.unlink(missing_ok=True)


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
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RunDirError(
                f"run_dir {str(self.path.parent)!r} is not writable: {exc.strerror or exc}; "
                "fix its permissions or pick another directory"
            ) from exc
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


def wait_unlocked(run_dir: Path, timeout: float) -> bool:
    """Wait until no process holds ``run_dir``'s lock; False if one still does at
    ``timeout`` seconds. A directory that does not exist is free."""
    if not (Path(run_dir) / LOCK_FILE).exists():
        return True
    deadline = time.monotonic() + timeout
    while True:
        try:
            RunLock(run_dir).acquire().release()
            return True
        except RunDirBusy:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.2)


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


# A checkpoint verifies itself: a header line, the SHA-256 of the payload, then the payload
# (a ``torch.save`` archive). Truncation, garbage and flipped bytes all fail the hash, so a
# damaged file is never loaded as if it were good. ``read_checkpoint`` is the way to open
# one outside the runner.
CKPT_MAGIC = b"MIRA-CHECKPOINT 1\n"
_HASH_LEN = 64  # hex digits of SHA-256


class CheckpointError(ValueError):
    """A checkpoint is damaged (truncated, garbage, failed hash), or none is intact."""


def checkpoint_episode(path: Path) -> int:
    """The episode count a checkpoint was written at (from its file name)."""
    m = _CKPT.match(Path(path).name)
    if m is None:
        raise ValueError(f"{Path(path).name!r} is not a checkpoint name (ckpt_<episode>.pt)")
    return int(m.group(1))


def set_aside(path: Path, tag: str) -> Path:
    """Rename ``path`` to ``<name>.<tag>`` (``.<tag>.1``, ... if taken): out of the
    checkpoint rotation, but never deleted."""
    path = Path(path)
    target = path.with_name(f"{path.name}.{tag}")
    n = 0
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.{tag}.{n}")
    path.replace(target)
    return target


def save_checkpoint(run_dir: Path, episode: int, state: Mapping[str, Any], keep: int) -> Path:
    """Write ``checkpoints/ckpt_<episode>.pt`` atomically with its hash; keep the newest ``keep``."""
    buf = io.BytesIO()
    torch.save(dict(state), buf)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    path = Path(run_dir) / "checkpoints" / f"ckpt_{episode:08d}.pt"
    atomic_write_bytes(path, CKPT_MAGIC + digest + b"\n" + payload)
    for old in checkpoint_paths(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Load one checkpoint after checking its hash; ``CheckpointError`` names the file and
    what is wrong. Files written before checkpoints carried a hash load unverified."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read: {exc.strerror}") from exc
    if data.startswith(CKPT_MAGIC):
        head = len(CKPT_MAGIC)
        digest, payload = data[head : head + _HASH_LEN], data[head + _HASH_LEN + 1 :]
        if (
            len(data) < head + _HASH_LEN + 1
            or data[head + _HASH_LEN : head + _HASH_LEN + 1] != b"\n"
        ):
            raise CheckpointError(f"checkpoint {str(path)!r} is truncated (no hash)")
        if hashlib.sha256(payload).hexdigest().encode() != digest:
            raise CheckpointError(
                f"checkpoint {str(path)!r} fails its SHA-256 check (truncated or corrupted)"
            )
    else:
        payload = data  # an older checkpoint without a hash: torch's own checks only
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many kinds on a damaged archive
        raise CheckpointError(
            f"checkpoint {str(path)!r} cannot be loaded: {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {str(path)!r} does not hold a training state")
    return state


def load_checkpoint(
    run_dir: Path, name: str | None = None, *, warn: bool = True
) -> tuple[Path, dict[str, Any]]:
    """Load the checkpoint called ``name`` (file name or path), or else the newest intact one.

    Damaged newer checkpoints are skipped, each named in a warning on stderr (see
    ``load_newest_intact`` for the list); an explicitly named one is never replaced by
    another."""
    if name is not None:
        path = Path(name)
        if not path.exists():
            path = Path(run_dir) / "checkpoints" / name
        if not path.exists():
            have = [p.name for p in checkpoint_paths(run_dir)]
            raise FileNotFoundError(
                f"checkpoint {name!r} not found in {run_dir}; available: {have}"
            )
        return path, read_checkpoint(path)
    path, state, skipped = load_newest_intact(run_dir)
    if warn:
        warn_skipped(skipped, path)
    return path, state


def load_newest_intact(run_dir: Path) -> tuple[Path, dict[str, Any], list[tuple[Path, str]]]:
    """The newest checkpoint that passes its check, and ``(path, reason)`` for each newer
    one that did not. Raises ``CheckpointError`` naming every file when none is intact."""
    paths = checkpoint_paths(run_dir)
    if not paths:
        raise FileNotFoundError(f"no checkpoints in {Path(run_dir) / 'checkpoints'}")
    skipped: list[tuple[Path, str]] = []
    for path in reversed(paths):
        try:
            return path, read_checkpoint(path), skipped
        except CheckpointError as exc:
            skipped.append((path, str(exc)))
    raise CheckpointError(
        f"no intact checkpoint in {Path(run_dir) / 'checkpoints'}: "
        + "; ".join(reason for _, reason in skipped)
    )


def warn_skipped(skipped: Sequence[tuple[Path, str]], used: Path) -> None:
    for _path, reason in skipped:
        print(f"mira: warning: {reason}; skipped it, using {used.name}", file=sys.stderr)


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
        self._warmup = False

    def update(
        self,
        episodes: int,
        env_steps: int,
        ret: float,
        steps_per_s: float,
        elapsed: float,
        force: bool = False,
        warmup: bool = False,
    ) -> None:
        """``warmup``: the run still takes random actions. Its episodes are far faster
        than training ones, so no ETA is extrapolated from them, and the rate window
        restarts when learning starts."""
        if self.mode == "off":
            return
        now = time.monotonic()
        if self._warmup and not warmup:
            self._recent.clear()
        self._warmup = warmup
        self._recent.append((now, episodes))
        while len(self._recent) > 2 and now - self._recent[1][0] >= self.rate_window_s:
            self._recent.popleft()
        if not force and now - self._last < (0.5 if self.mode == "bar" else self.every_s):
            return
        self._last = now
        shown = min(episodes, self.total)  # a display never passes the budget
        frac = shown / max(self.total, 1)
        t0, ep0 = self._recent[0]
        rate = (episodes - ep0) / (now - t0) if now > t0 else 0.0  # episodes per second
        eta = max(self.total - episodes, 0) / rate if rate > 0 and not warmup else math.nan
        line = (
            f"episodes {shown}/{self.total} ({100 * frac:4.1f}%)  return "
            f"{'--' if math.isnan(ret) else f'{ret:.2f}':>8}  "
            f"{steps_per_s:8.0f} env-steps/s  elapsed {_hms(elapsed)}  eta {_hms(eta)}"
            + ("  (warm-up: random actions)" if warmup else "")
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
