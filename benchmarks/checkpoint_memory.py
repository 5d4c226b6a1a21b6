"""Peak memory of writing one checkpoint: an in-memory save against the streaming one.

    python benchmarks/checkpoint_memory.py [--transitions 1000000] [--env predator_prey]
        [--rounds 2]

A replay buffer of ``--transitions`` transitions laid out for the scenario (its default
agents, observations, state and continuous actions; the contents are random numbers, as
only their size matters) is checkpointed the way the runner does it: the checkpoint state
is built (``ReplayBuffer.state_dict``, a copy of the written rows), then saved. Two ways
of saving, each ``--rounds`` times, alternating, in this process:

- ``in memory``: ``torch.save`` into a ``BytesIO``, the bytes taken out, hashed, joined
  to the header and written (``atomic_write_bytes``): the same file, made in memory.
- ``streaming``: ``training.io.save_checkpoint``: ``torch.save`` straight into the
  temporary file through a writer that hashes the bytes as they pass.

Printed: the payload (the ``torch.save`` archive) and, per way, the peak of the process's
resident memory above what it held before the checkpoint state was built, and the save's
own part of it (the peak above the built state), each the largest over the rounds and
also as a multiple of the payload; then the ratio of the two ways' peaks. The peak is
the kernel's high-water mark (``VmHWM`` in ``/proc/self/status``), reset before
each save through ``/proc/self/clear_refs``; where that cannot be reset (not Linux),
``tracemalloc``'s peak is used instead, which counts Python's own allocations only (the
in-memory save's copies of the payload are Python bytes; the state's tensors are not).
The state is built on the CPU: a checkpoint is host memory whatever the training device.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import io
import re
import sys
import tempfile
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from mira_marl.core.buffers import ReplayBuffer
from mira_marl.envs import SCENARIOS, make_vec_env
from mira_marl.training import io as run_io

MB = 1e6


def full_buffer(env_name: str, transitions: int, num_envs: int = 8) -> ReplayBuffer:
    """A replay of ``transitions`` (rounded up to whole vector steps of ``num_envs``)
    filled with random numbers, as the buffer of a run that has stored that many."""
    env = make_vec_env(env_name, num_envs, seed=0)
    buf = ReplayBuffer.for_env(env, transitions)
    gen = torch.Generator().manual_seed(0)
    for t in (*buf.data.values(), *buf.extra.values()):
        if t.is_floating_point():
            t.uniform_(-1.0, 1.0, generator=gen)
        else:
            t.random_(0, 5, generator=gen)
    buf.ptr, buf.filled = 0, buf.steps
    return buf


def save_in_memory(run_dir: Path, episode: int, state: dict[str, Any]) -> Path:
    """The same checkpoint file as ``save_checkpoint`` writes, made in memory: the whole
    payload as bytes, hashed, joined to the header, then written."""
    buf = io.BytesIO()
    torch.save(dict(state), buf)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    path = Path(run_dir) / "checkpoints" / f"ckpt_{episode:08d}.pt"
    run_io.atomic_write_bytes(path, run_io.CKPT_MAGIC + digest + b"\n" + payload)
    return path


def save_streaming(run_dir: Path, episode: int, state: dict[str, Any]) -> Path:
    return run_io.save_checkpoint(run_dir, episode, state, keep=1)


SAVES: dict[str, Callable[[Path, int, dict[str, Any]], Path]] = {
    "in memory": save_in_memory,
    "streaming": save_streaming,
}


def _status_kb(field: str) -> int:
    text = Path("/proc/self/status").read_text()
    found = re.search(rf"^{field}:\s+(\d+) kB", text, re.M)
    if found is None:
        raise OSError(f"no {field} in /proc/self/status")
    return int(found.group(1))


def rss_peak_resettable() -> bool:
    """Whether this kernel lets the process reset its resident-memory high-water mark."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        _status_kb("VmHWM")
    except OSError:
        return False
    return True


class Meter:
    """Memory now and the peak since the last ``reset``, in bytes: resident memory
    (``use_rss``), else Python's traced allocations."""

    def __init__(self, use_rss: bool) -> None:
        self.use_rss = use_rss
        if not use_rss:
            tracemalloc.start()

    def reset(self) -> float:
        """Start a new peak here; returns the memory now."""
        gc.collect()
        if self.use_rss:
            Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS now
            return _status_kb("VmRSS") * 1024.0
        tracemalloc.reset_peak()
        return float(tracemalloc.get_traced_memory()[0])

    def peak(self) -> float:
        if self.use_rss:
            return _status_kb("VmHWM") * 1024.0
        return float(tracemalloc.get_traced_memory()[1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--transitions", type=int, default=1_000_000, help="replay size")
    p.add_argument("--env", default="predator_prey", choices=sorted(SCENARIOS))
    p.add_argument("--rounds", type=int, default=2, help="saves per way, alternating")
    args = p.parse_args(argv)
    if args.transitions < 8:
        p.error(f"--transitions must be >= 8 (one vector step of 8 envs), got {args.transitions}")
    if args.rounds < 1:
        p.error(f"--rounds must be >= 1, got {args.rounds}")
    torch.set_num_threads(1)
    use_rss = rss_peak_resettable()
    meter = Meter(use_rss)
    buf = full_buffer(args.env, args.transitions)
    # Per way, the largest over the rounds: the peak above the start of building the
    # state and saving it, and the save's own part (the peak above the built state).
    total: dict[str, float] = dict.fromkeys(SAVES, 0.0)
    own: dict[str, float] = dict.fromkeys(SAVES, 0.0)
    payload = 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            # Alternating, the streaming save first in the first round: a heap the
            # in-memory save grew cannot then lend the streaming one its pages.
            for name, save in sorted(SAVES.items(), reverse=r % 2 == 0):
                run = Path(tmp) / name.replace(" ", "_")
                start = meter.reset()
                state = {"buffer": buf.state_dict()}  # the copy a checkpoint holds
                built = meter.peak()
                held = meter.reset()  # the state built: the save's own peak is above this
                path = save(run, r + 1, state)
                saved = meter.peak()
                del state
                total[name] = max(total[name], max(built, saved) - start)
                own[name] = max(own[name], saved - held)
                header = len(run_io.CKPT_MAGIC) + 64 + 1  # magic, SHA-256 in hex, newline
                payload = path.stat().st_size - header
                run_io.read_checkpoint(path)  # the file is a valid checkpoint
                path.unlink()
    how = "resident memory (VmHWM)" if use_rss else "tracemalloc (Python allocations only)"
    print(
        f"checkpoint of a {args.env} replay of {buf.capacity:,} transitions: payload "
        f"{payload / MB:,.1f} MB; peak {how} above the start (max of {args.rounds} round(s))"
    )
    print(f"  {'':<10} {'state + save':>22} {'the save alone':>22}")
    for name in SAVES:
        cells = [
            f"{m[name] / MB:>10,.1f} MB {m[name] / max(payload, 1):>5.2f}x" for m in (total, own)
        ]
        print(f"  {name:<10} {cells[0]:>22} {cells[1]:>22}")
    print("  (x: multiples of the payload)")
    ratio = total["in memory"] / max(total["streaming"], 1.0)
    print(f"  in memory / streaming, state + save: {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
