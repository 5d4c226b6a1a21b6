"""What the progress line costs per training step, against the step itself.

    python benchmarks/progress_overhead.py [--calls 200000] [--train-steps 40] [--threads 1]

``mira train`` calls ``Progress.update`` once per vector step. Timed here, in this
process: ``--calls`` updates in each mode (``bar``, redrawn at most every 0.5 s;
``lines``, a line every 10 s; ``off``), written to an in-memory stream, and the cost of
one redraw (``force=True`` on every call). Where tqdm is installed, its ``update`` with
the same redraw interval is timed alongside (``tqdm(total, mininterval=0.5)``, with the
return in its postfix as our line shows it). ``--train-steps`` vector steps of the default
MASAC run (predator_prey, 8 envs, after a short warm-up) give the step time that the
overhead is a share of (0: skip).
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

import torch
from devices import timing_config

from mira_marl.training.io import Progress


def per_call_us(mode: str, calls: int, force: bool = False) -> float:
    """Microseconds per ``Progress.update`` in ``mode`` (redrawing on every call with
    ``force``), over ``calls`` calls shaped like a run's (episodes and steps growing)."""
    p = Progress(calls, mode, stream=io.StringIO())
    t0 = time.perf_counter()
    for i in range(calls):
        p.update(i, 8 * 25 * i, -12.5, 600.0, float(i), force=force)
    return (time.perf_counter() - t0) / calls * 1e6


def tqdm_per_call_us(calls: int) -> float | None:
    """Microseconds per ``tqdm.update`` (plus its return postfix), or None without tqdm."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    bar = tqdm(total=calls, file=io.StringIO(), mininterval=0.5, unit="ep")
    t0 = time.perf_counter()
    for _ in range(calls):
        bar.update(1)
        bar.set_postfix(ret=-12.5, refresh=False)
    elapsed = time.perf_counter() - t0
    bar.close()
    return elapsed / calls * 1e6


def train_step_ms(steps: int, threads: int) -> float:
    """Milliseconds per training vector step (collect and learn) of the default MASAC run."""
    from mira_marl.training.runner import Runner

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as root:
        runner = Runner(timing_config("masac", Path(root) / "run", threads))
        while runner.env_steps < runner.cfg.schedule.warmup_steps + 4 * 8:
            runner.loop().step()
        t0 = time.perf_counter()
        for _ in range(steps):
            runner.loop().step()
        ms = (time.perf_counter() - t0) / steps * 1e3
        runner.tb.close()
        runner.lock.release()
    return ms


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--calls", type=int, default=200_000, help="updates timed per mode")
    p.add_argument("--train-steps", type=int, default=40, help="vector steps timed (0: skip)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the training step")
    args = p.parse_args(argv)
    if args.calls < 1 or args.train_steps < 0 or args.threads < 1:
        p.error("--calls and --threads must be >= 1, --train-steps >= 0")
    rows = [(f"Progress {m}", per_call_us(m, args.calls)) for m in ("bar", "lines", "off")]
    rows.append(("Progress redraw (force)", per_call_us("bar", min(args.calls, 20_000), True)))
    theirs = tqdm_per_call_us(args.calls)
    rows.append(("tqdm update + postfix", theirs))
    step = train_step_ms(args.train_steps, args.threads) if args.train_steps else None
    print(f"{'':<26} {'us/call':>9} {'share of a step':>16}")
    for name, us in rows:
        if us is None:
            print(f"{name:<26} {'(tqdm not installed)':>26}")
            continue
        share = f"{us / (step * 1e3):.4%}" if step else "-"
        print(f"{name:<26} {us:>9.2f} {share:>16}")
    if step:
        print(f"training vector step (masac, 8 envs, {args.threads} thread(s)): {step:.2f} ms")


if __name__ == "__main__":
    main()
