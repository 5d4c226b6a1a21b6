"""Seed-batched training speed: S seeds in one process against one unstacked run.

    python benchmarks/seed_batch.py [--algo masac] [--seeds 1 5] [--steps 200] [--rounds 3] [--threads 1]
        [--devices cpu cuda]

Every variant runs the full training loop (act, env step, store, sample, update, per-seed
bookkeeping) of the default configuration (Table 1 sizes, 8 envs per seed, predator_prey)
in this process, after its warm-up, for ``--steps`` vector steps:

- ``ordinary``: one seed with its own unstacked instance (fused Adam) in the training
  loop (``training.loop.OneRun``): how every ordinary run trained before ``--seed s``
  became the loop's one-seed case, and how a ``team_algo`` run still does. The baseline.
- ``batched S=k``: ``mira train --seeds 0 .. k-1``'s ``SeedBatchRunner``; S=1 is also what
  ``mira train --seed 0`` runs now.

Printed: env steps per second summed over the seeds, and each variant's ratio to the
ordinary run and (where timed) to the seed-batched S=1, as medians over interleaved rounds
(the machine's load moves them all alike). The targets at S=5: MASAC >= 2x one
seed's env-steps/s (5 seeds in <= 2.5x the time of one), MIRA (``--algo mira``, its
default reading) >= 1.3x. ``--devices`` (default: the CPU, and the GPU too where torch
sees one) prints one table per device, side by side in one process; ratios are always
within one device.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from devices import add_devices_argument, chosen_devices, describe, sync, timing_config

from mira_marl.training.config import TrainConfig
from mira_marl.training.loop import OneRun, TrainingLoop
from mira_marl.training.runner import Runner
from mira_marl.training.seed_batch import SeedBatchRunner


def config(
    algo: str, env: str, run_dir: Path, threads: int, seeds: list[int], device: str = "cpu"
) -> TrainConfig:
    return timing_config(algo, run_dir, threads, device, env=env, seeds=seeds)


def steps_per_s(variant: str, args, root: Path, device: str = "cpu") -> float:
    """Env steps per second (all seeds) of ``--steps`` vector steps after the warm-up."""
    run_dir = Path(tempfile.mkdtemp(dir=root))
    if variant == "ordinary":
        cfg = config(args.algo, args.env, run_dir, args.threads, [], device)
        runner = Runner(cfg)
        step = TrainingLoop([runner], OneRun(runner.algo), runner.run_dir, batch=False).step
        lead, seeds = runner, 1
    else:
        seeds = int(variant.split("=")[1])
        cfg = config(args.algo, args.env, run_dir, args.threads, list(range(seeds)), device)
        batch = SeedBatchRunner(cfg)
        step = batch.loop.step
        lead = batch.runners[0]
    while lead.env_steps < cfg.schedule.warmup_steps + 16 * cfg.schedule.num_envs:
        step()  # the warm-up, then a few training steps before the clock starts
    sync(device)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    sync(device)
    dt = time.perf_counter() - t0
    return seeds * args.steps * cfg.schedule.num_envs / dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algo", default="masac")
    p.add_argument("--env", default="predator_prey")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 5], help="S values to time")
    p.add_argument("--steps", type=int, default=200, help="timed vector steps per variant")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    add_devices_argument(p)
    args = p.parse_args()
    devices = chosen_devices(p, args)
    torch.set_num_threads(args.threads)
    for device in devices:
        report(args, device)


def report(args, device: str) -> None:
    variants = ["ordinary", *[f"batched S={s}" for s in args.seeds]]
    rates: dict[str, list[float]] = {v: [] for v in variants}
    ratios: dict[str, list[float]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            got = {v: steps_per_s(v, args, Path(tmp), device) for v in variants}
            for v in variants:
                rates[v].append(got[v])
                ratios[v].append(got[v] / got["ordinary"])
    print(
        f"{args.algo} on {args.env}, {describe(device)}, {args.steps} vector "
        f"steps of 8 envs per seed, median of {args.rounds} rounds"
    )
    one = "batched S=1" if "batched S=1" in rates else None
    head = f"{'variant':<16} {'env steps/s':>12} {'x ordinary':>11} {'time of S seeds':>16}"
    print(head + (f" {'x S=1':>7}" if one else ""))
    for v in variants:
        s = 1 if v == "ordinary" else int(v.split("=")[1])
        ratio = statistics.median(ratios[v])
        line = f"{v:<16} {statistics.median(rates[v]):>12.0f} {ratio:>10.2f}x {s / ratio:>15.2f}x"
        if one:  # per round, against that round's S=1
            per = [a / b for a, b in zip(rates[v], rates[one], strict=True)]
            line += f" {statistics.median(per):>6.2f}x"
        print(line)


if __name__ == "__main__":
    main()
