"""Atomic files, the metrics table, checkpoints and the progress line."""

from __future__ import annotations

import collections
import contextlib
import csv
import errno
import hashlib
import io
import json
import math
import os
import re
import stat
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import torch


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temporary file and rename, so a crash never leaves half a file.

    The file is fsynced before the rename and the directory after it, so that once this
    returns the new content survives a power cut. A failed write (disk full, for
    instance) removes its temporary file and raises ``RunDirError`` naming the path."""
    with atomic_writer(path) as f:
        f.write(data)


@contextlib.contextmanager
def atomic_writer(path: Path) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new content into: a temporary file, fsynced and
    renamed over ``path`` when the block ends (and its directory fsynced), removed if the
    block raises. ``OSError`` (disk full, read-only, permission) is ``RunDirError`` naming
    the path, in one line.

    The temporary name is fixed (``.<name>.tmp``, which ``remove_stale_tmp`` finds), so a
    stranger with write access to the directory could plant a link there: whatever is at
    that name is unlinked (which never touches a link's target) and the file is created
    anew, exclusively and without following links."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{TMP_SUFFIX}")
    try:
        tmp.unlink(missing_ok=True)
        with open(tmp, "wb", opener=new_file_opener) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise RunDirError(f"cannot write {str(path)!r}: {_os_reason(exc, path)}") from exc
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _os_reason(exc: OSError, path: Path) -> str:
    """``exc``'s reason, with the file it concerns where that is not ``path`` itself."""
    reason = exc.strerror or str(exc)
    other = exc.filename
    if other is not None and Path(other) != Path(path):
        reason += f" ({str(other)!r})"
    return reason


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


# Files that mira opens for writing in a run or sweep directory (the lock, the sweep's
# trial logs, temporary files) are opened without following a symbolic link, and only if
# what is there is a plain file: run directories are shared, and a link planted at such a
# name (``.lock`` -> a user's file) would otherwise have the writer truncate its target.
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)  # POSIX; 0 elsewhere (no such links to follow)


def open_regular(path: Path, flags: int, mode: int = 0o644) -> int:
    """``os.open(path, flags, mode)``, refusing, in one line naming the path, anything
    but a regular file with one name: a symbolic link (never followed), a directory, a
    FIFO or device (``O_NONBLOCK``, so that opening a FIFO cannot hang), or a hard link
    to a file elsewhere. Returns the descriptor; raises ``RunDirError``."""
    path = Path(path)
    try:
        fd = os.open(path, flags | _NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # O_NOFOLLOW met a link
            raise RunDirError(_not_regular(path, "a symbolic link")) from None
        if exc.errno == errno.EISDIR:
            raise RunDirError(_not_regular(path, "a directory")) from None
        if exc.errno == errno.ENXIO:  # a FIFO without a reader, or a device
            raise RunDirError(_not_regular(path, "a FIFO or device")) from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise RunDirError(_not_regular(path, _file_kind(st.st_mode)))
        if st.st_nlink > 1:  # another name for the same file: writing here writes there
            raise RunDirError(_not_regular(path, f"a file with {st.st_nlink} hard links"))
        # Back to blocking I/O (O_NONBLOCK only guarded the open; a regular file ignores it).
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def regular_file_opener(path: str | os.PathLike[str], flags: int) -> int:
    """``open(path, mode, opener=regular_file_opener)``: ``open_regular`` for ``open``."""
    return open_regular(Path(path), flags)


def new_file_opener(path: str | os.PathLike[str], flags: int) -> int:
    """``open(path, "wb", opener=new_file_opener)``: create the file, exclusively
    (``O_EXCL``: whatever is at the name, a link included, makes it fail; nothing is
    followed or truncated)."""
    return open_regular(Path(path), flags | os.O_CREAT | os.O_EXCL)


def _not_regular(path: Path, kind: str) -> str:
    return (
        f"refusing to open {str(path)!r}: it is {kind}, and mira writes only regular files "
        "in a run or sweep directory; remove it"
    )


def _file_kind(st_mode: int) -> str:
    for test, kind in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(st_mode):
            return kind
    return "not a regular file"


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
        probe.unlink(missing_ok=True)  # a link planted at the name is removed, not followed
        with open(probe, "wb", opener=new_file_opener) as f:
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
            # Not through a link, and only a regular file: the lock is truncated below.
            fd = open_regular(self.path, os.O_RDWR | os.O_CREAT, 0o644)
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
    """Read a table written by ``write_csv`` back as floats (empty cells, not logged: NaN).

    A damaged table (a truncated or garbage row, a cell that is not a number, bytes that
    are not UTF-8) raises ``ValueError`` in one line naming the file and the line, so a
    report over many runs says which one to look at."""
    rows: list[dict[str, float]] = []
    line = 1
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            for row in reader:
                line = reader.line_num
                # DictReader keys surplus cells under None and fills missing ones with None.
                surplus = row.pop(None, None) or []
                if surplus or None in row.values():
                    cells = sum(v is not None for v in row.values()) + len(surplus)
                    raise ValueError(
                        f"{path}, line {line}: {cells} cell{'s' * (cells != 1)} where the header has "
                        f"{len(reader.fieldnames or [])} (a truncated or damaged row)"
                    )
                parsed = {}
                for k, v in row.items():
                    try:
                        parsed[k] = float(v) if v != "" else math.nan
                    except ValueError:
                        raise ValueError(
                            f"{path}, line {line}: column {k!r} holds {v[:40]!r}, not a number"
                        ) from None
                rows.append(parsed)
    except UnicodeDecodeError:
        # The decoder reads ahead in chunks: find the first bad byte in the whole file.
        data = Path(path).read_bytes()
        try:
            data.decode("utf-8")
            at = len(data)  # the file changed while it was read
        except UnicodeDecodeError as exc:
            at = exc.start
        bad_line = data.count(b"\n", 0, at) + 1
        raise ValueError(
            f"{path}, line {bad_line}: not UTF-8 text (byte {at}); the file is damaged"
        ) from None
    except csv.Error as exc:
        raise ValueError(f"{path}, line {line}: {exc}") from None
    return rows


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
# damaged file is never loaded as if it were good. The hash sits in the file it checks, so
# it is for integrity only: anyone who can write a checkpoint can write a matching hash.
# Safety comes from the load itself: ``torch.load(weights_only=True)``, which builds only
# tensors and plain data and calls no function a file names (``read_checkpoint``, the one
# way any code here opens a checkpoint).
#
# The writer streams: ``torch.save`` writes into the temporary file through a hashing
# writer, so no second copy of the payload is ever in memory. The header's hash field is
# written as a placeholder of the same length first and overwritten once the payload is
# done; the file is renamed into place only after that, so a finished checkpoint always
# carries its real hash, and the layout is the same as that of a hash computed up front.
CKPT_MAGIC = b"MIRA-CHECKPOINT 1\n"
_HASH_LEN = 64  # hex digits of SHA-256
_HEADER_LEN = len(CKPT_MAGIC) + _HASH_LEN + 1  # magic, hash, newline
_PLACEHOLDER = b"0" * _HASH_LEN
_READ_CHUNK = 1 << 20  # bytes hashed per read when checking a file

#: What a checkpoint may hold (``check_plain``): what the safe loader rebuilds.
ALLOWED = "tensors, dict/list/tuple, str, int, float, bool and None"
_SCALARS = (str, int, float, bool, type(None))


class CheckpointError(ValueError):
    """A checkpoint is damaged (truncated, garbage, failed hash), or none is intact."""


class UnsafeCheckpointError(CheckpointError):
    """A checkpoint holds something other than plain data (``ALLOWED``): a crafted file,
    or one an older mira-marl wrote; or this torch's safe loader is too old to rely on.
    Never loaded, never skipped over in favour of an older checkpoint either (it is not
    damaged)."""


#: The first torch whose ``weights_only`` loader is considered sound (earlier ones could
#: be made to run code); pyproject.toml requires it, and the loader checks it as well, in
#: case torch was installed around that requirement.
SAFE_TORCH = (2, 6)


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise ``TypeError`` naming the first field of ``obj`` that is not plain data
    (``ALLOWED``; exact types, so a NumPy float, a ``Path`` or a dataclass is refused),
    so that what is saved is what ``read_checkpoint`` can load back."""
    kind = type(obj)
    if isinstance(obj, torch.Tensor) or kind in _SCALARS:
        return
    if kind in (dict, collections.OrderedDict):
        for key, value in obj.items():
            if type(key) not in (str, int):
                raise TypeError(
                    f"{where} has a key {key!r} of type {type(key).__name__}; keys must be "
                    "str or int"
                )
            check_plain(value, f"{where}.{key}")
        return
    if kind in (list, tuple):
        for i, value in enumerate(obj):
            check_plain(value, f"{where}[{i}]")
        return
    raise TypeError(
        f"{where} is a {kind.__module__}.{kind.__qualname__}; a checkpoint may hold only "
        f"{ALLOWED} (convert it to those)"
    )


class _HashingWriter:
    """A binary file that hashes every byte written to it (``torch.save`` writes its
    records through ``write``, tensor storages as memoryviews of their own memory)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.sha = hashlib.sha256()

    def write(self, data: bytes | memoryview) -> int:
        self.sha.update(data)
        return self._f.write(data)

    def flush(self) -> None:
        self._f.flush()


class _Window(io.RawIOBase):
    """Bytes ``[start, start + size)`` of an open binary file as a seekable file of their
    own, so that ``torch.load`` reads the payload in place after the header (no copy of
    the file in memory)."""

    def __init__(self, f: io.BufferedIOBase, start: int, size: int) -> None:
        super().__init__()
        self._f, self._start, self._size, self._pos = f, start, size, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = max(base + offset, 0)
        return self._pos

    def readinto(self, buffer: Any) -> int:
        n = min(len(buffer), self._size - self._pos)
        if n <= 0:
            return 0
        self._f.seek(self._start + self._pos)
        got = self._f.readinto(memoryview(buffer)[:n]) or 0
        self._pos += got
        return got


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
    """Write ``checkpoints/ckpt_<episode>.pt`` atomically with its hash; keep the newest ``keep``.

    ``state`` must be plain data (``check_plain``: a ``TypeError`` names the first field
    that is not). The payload is streamed into the temporary file and hashed as it goes:
    the save needs no memory beyond ``state`` itself."""
    state = dict(state)
    check_plain(state)
    path = Path(run_dir) / "checkpoints" / f"ckpt_{episode:08d}.pt"
    with atomic_writer(path) as f:
        f.write(CKPT_MAGIC + _PLACEHOLDER + b"\n")
        writer = _HashingWriter(f)
        # torch.save writes through any object with write and flush; its annotation says
        # IO[bytes].
        torch.save(state, writer)  # type: ignore[arg-type]
        f.flush()
        f.seek(len(CKPT_MAGIC))
        f.write(writer.sha.hexdigest().encode())  # over the placeholder, same length
    for old in checkpoint_paths(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Load one checkpoint safely after checking its hash; ``CheckpointError`` names the
    file and what is wrong (``UnsafeCheckpointError`` where it holds more than plain data).

    The load is always ``torch.load(weights_only=True)``: it rebuilds tensors and plain
    data and calls nothing a file names, whoever wrote the file. A file without the
    header (``CKPT_MAGIC`` and the hash) is not opened as a checkpoint at all."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(_HEADER_LEN)
            if not head.startswith(CKPT_MAGIC):
                raise CheckpointError(
                    f"checkpoint {str(path)!r} has no {CKPT_MAGIC.decode().strip()!r} header: "
                    "not a checkpoint mira-marl 0.1 wrote (damaged, or another program's file)"
                )
            digest = head[len(CKPT_MAGIC) : len(CKPT_MAGIC) + _HASH_LEN]
            if len(head) < _HEADER_LEN or head[-1:] != b"\n":
                raise CheckpointError(f"checkpoint {str(path)!r} is truncated (no hash)")
            sha = hashlib.sha256()
            while chunk := f.read(_READ_CHUNK):
                sha.update(chunk)
            if sha.hexdigest().encode() != digest:
                raise CheckpointError(
                    f"checkpoint {str(path)!r} fails its SHA-256 check (truncated or corrupted)"
                )
            # The same open file that was hashed: a rename in between cannot swap it.
            state = _safe_load(_Window(f, _HEADER_LEN, size - _HEADER_LEN), path)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read: {exc.strerror}") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {str(path)!r} does not hold a training state")
    return state


#: How torch's safe unpickler names a callable or class it refused to import.
_REFUSED_GLOBAL = re.compile(r"GLOBAL (\S+)")


def _safe_load(f: io.RawIOBase, path: Path) -> Any:
    """``torch.load(f, weights_only=True)`` with torch's errors as one ``CheckpointError``
    line: a refused import (``UnsafeCheckpointError``) names what the file asked for and
    what is allowed; anything else the loader rejects is damage."""
    import pickle

    from torch.torch_version import TorchVersion

    # TorchVersion compares with tuples through methods it sets at import (setattr), which
    # the checker does not see.
    if TorchVersion(torch.__version__) < SAFE_TORCH:  # type: ignore[operator]
        raise UnsafeCheckpointError(
            f"checkpoint {str(path)!r} not loaded: torch {torch.__version__} is older than "
            f"{'.'.join(map(str, SAFE_TORCH))}, the first whose safe loader can be relied on; "
            "install a newer torch (pyproject.toml)"
        )
    try:
        # torch.load reads any seekable binary file object; its annotation says IO[bytes].
        return torch.load(f, map_location="cpu", weights_only=True)  # type: ignore[arg-type]
    except pickle.UnpicklingError as exc:
        text = str(exc)
        found = _REFUSED_GLOBAL.search(text)
        if found is not None:  # the file names code to import: never done
            raise UnsafeCheckpointError(
                f"checkpoint {str(path)!r} holds a {found.group(1)} object, which is never "
                f"loaded: a checkpoint may hold only {ALLOWED} (a crafted file, or one "
                "written by an older mira-marl)"
            ) from None
        # Garbage that does not even parse as a pickle: the line saying why, without
        # torch's advice to load it unsafely.
        line = next((s for s in text.splitlines() if "WeightsUnpickler error" in s), text)
        reason = " ".join(line.split(":", 1)[-1].split()) or type(exc).__name__
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be loaded: {reason}") from None
    except Exception as exc:  # torch raises many kinds on a damaged archive
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())  # one line
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be loaded: {reason}") from None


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
        except UnsafeCheckpointError:
            raise  # not damaged, but refused: an older checkpoint is no answer to that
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
