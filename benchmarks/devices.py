"""What the benchmarks share: the ``--devices`` option (which devices to time, side by
side) and the training benchmarks' run settings (``timing_config``).

By default a benchmark times the CPU, and the GPU too where torch sees one, in one
process, printing one table per device; ratios are always taken within one device, so a
GPU row is never divided by a CPU row of another machine's making.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

#: The replay a default 5,000-episode run holds (5,000 x 25 steps), not the budget's cap:
#: the long timing budget would otherwise preallocate 1M transitions per runner (and per
#: seed), gigabytes that change nothing timed.
REPLAY = 125_000


def timing_config(algo: str, run_dir: str | Path, threads: int, device: str = "cpu", **fields: Any):
    """A ``TrainConfig`` for timing steady training steps: a short warm-up, a budget no
    benchmark reaches, no evaluation, logging or checkpoint inside it, and ``REPLAY``;
    ``fields`` sets further top-level fields (``env``, ``seeds``)."""
    from mira_marl.training.config import LoggingConfig, ScheduleConfig, SystemConfig, TrainConfig

    return TrainConfig(
        algo=algo,
        run_dir=run_dir,
        schedule=ScheduleConfig(episodes=10**6, buffer_size=REPLAY, warmup_steps=1000),
        logging=LoggingConfig(
            eval_every=0, log_every=10**6, checkpoint_every=10**6, progress="off"
        ),
        # Eager unless a benchmark sets it: system.compile's auto would compile a budget
        # this long, and the benchmarks built on this time eager against their variants.
        system=SystemConfig(threads=threads, device=device, compile=False),
        **fields,
    )


def add_devices_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--devices",
        nargs="+",
        default=None,
        help="devices to time, one table each (default: cpu, and cuda where torch sees one)",
    )


def chosen_devices(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """The devices ``--devices`` names, checked before any work starts."""
    devices = args.devices or ["cpu", *(["cuda"] if torch.cuda.is_available() else [])]
    for device in devices:
        kind = device.split(":")[0]
        if kind not in ("cpu", "cuda"):
            parser.error(f"--devices: {device!r} is not a device; allowed: cpu, cuda, cuda:N")
        if kind == "cuda" and not torch.cuda.is_available():
            parser.error(f"--devices: {device!r} is not available here (torch sees no CUDA device)")
    return devices


def sync(device: str | torch.device) -> None:
    """Wait for the device's queued kernels, so a timer sees the work, not its launch."""
    if str(device).startswith("cuda"):
        torch.cuda.synchronize(device)


def seconds(fn: Callable[[], object], device: str | torch.device) -> float:
    """Wall seconds of one ``fn()`` call, synchronised on ``device`` at both ends."""
    sync(device)
    start = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - start


def describe(device: str) -> str:
    """The device as a table heading names it (the GPU's model where there is one)."""
    if device.startswith("cuda"):
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return f"cpu, {torch.get_num_threads()} thread(s)"
