"""What ``--system.compile`` buys: the training loop eager against compiled, in one process.

    python benchmarks/compile_speedup.py [--algo masac] [--quick] [--steps 60] [--repeats 3]
        [--threads 1] [--env predator_prey]

Two ordinary runs of the default configuration (Table 1 sizes, 8 envs, 2 updates per
vector step), one eager and one with ``system.compile`` and ``system.compile_env`` (the
whole step compiled: the update and the env step), are driven step by step through the
training loop ``mira train`` runs (``Runner.loop``: the seed-batched loop's one-seed
case, whose eager optimiser is foreach Adam; act, env step, store, sample, update).
After the random warm-up and 16 learning steps each (the compiled run compiles on its
first update; that time is printed), they take turns in blocks of ``--steps`` vector
steps, ``--repeats`` times, so a burst of load from elsewhere hits both alike; every
figure is a median over the blocks. Printed per variant: the learn phase (sampling and
updates) in ms per vector step, the collect phase (act, env step, store), and env steps
per second of the whole step. The matmul floor is the time of the learn phase's batched
matmuls alone (``bmm``, ``baddbmm``, ``mm``, ``addmm``, with the shapes and strides one
eager learn step calls them with, replayed on random data): what no compiler removes.
The last line is ``compiled/eager <ratio>``: compiled env steps per second over eager's
(above 1: compiled is faster). The line before it, ``ceiling``, is the ratio a compiled
learn phase that cost no more than its matmul floor would give (eager's whole step over
the floor plus the compiled collect phase): what no compiler of this update could beat
without cheaper matmuls.

``--quick``: 20-step blocks (a couple of minutes, most of it compiling).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from devices import timing_config
from torch.utils._python_dispatch import TorchDispatchMode

from mira_marl.envs import is_factory_name
from mira_marl.training.runner import Runner

MATMULS = {
    torch.ops.aten.bmm.default,
    torch.ops.aten.baddbmm.default,
    torch.ops.aten.mm.default,
    torch.ops.aten.addmm.default,
}


class Variant:
    """One run and its training loop, stepped by hand, phase by phase."""

    def __init__(self, algo: str, env: str, compile: bool, threads: int, root: Path) -> None:
        cfg = timing_config(algo, tempfile.mkdtemp(dir=root), threads, env=env)
        cfg.system.compile = compile
        # A PettingZoo factory's step is its own code: only our MPE step compiles.
        cfg.system.compile_env = compile and not is_factory_name(env)
        self.runner = Runner(cfg)
        # The loop ``mira train`` runs: the seed-batched loop's one-seed case.
        self.loop = self.runner.loop()
        self.num_envs = cfg.schedule.num_envs
        self.compile_s = 0.0
        while self.runner.updates == 0:  # the random warm-up, up to the first update
            t0 = time.perf_counter()
            self.loop.step()
        # The step of the first update: compiled, the compile (less one step's work).
        self.compile_s = time.perf_counter() - t0
        for _ in range(16):
            self.loop.step()

    def block(self, steps: int) -> tuple[float, float]:
        """``steps`` vector steps -> (collect, learn) seconds per step."""
        collect = learn = 0.0
        for _ in range(steps):
            t0 = time.perf_counter()
            self.loop._collect()
            t1 = time.perf_counter()
            self.loop._learn()
            t2 = time.perf_counter()
            collect, learn = collect + t1 - t0, learn + t2 - t1
        return collect / steps, learn / steps


class Matmuls(TorchDispatchMode):
    """Records every matmul call: its op and its arguments' shapes and strides."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in MATMULS:
            self.calls.append(
                (func, [(tuple(a.shape), a.stride()) for a in args if isinstance(a, torch.Tensor)])
            )
        return func(*args, **(kwargs or {}))


def matmul_floor(variant: Variant, repeats: int = 20) -> tuple[float, int]:
    """(seconds, calls) of one learn step's matmuls replayed alone (median over repeats)."""
    rec = Matmuls()
    with rec:
        variant.loop._learn()
    replay = [
        (
            func,
            [
                torch.randn(shape).as_strided(shape, stride)
                if _fits(shape, stride)
                else torch.randn(shape)
                for shape, stride in shapes
            ],
        )
        for func, shapes in rec.calls
    ]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for func, tensors in replay:
            func(*tensors)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), len(rec.calls)


def _fits(shape: tuple[int, ...], stride: tuple[int, ...]) -> bool:
    """Whether ``stride`` addresses no more than a dense tensor of ``shape`` holds (a
    transposed or sliced view's strides; broadcast ones, stride 0, are replayed dense)."""
    if any(s == 0 for s in stride):
        return False
    span = 1 + sum((n - 1) * s for n, s in zip(shape, stride, strict=True))
    numel = 1
    for n in shape:
        numel *= n
    return span <= numel


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algo", default="masac")
    p.add_argument("--env", default="predator_prey")
    p.add_argument("--steps", type=int, default=60, help="vector steps per timed block")
    p.add_argument("--repeats", type=int, default=3, help="blocks per variant, interleaved")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="20-step blocks")
    args = p.parse_args(argv)
    if args.quick:
        args.steps = min(args.steps, 20)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        names = ("eager", "compiled")
        variants = {
            n: Variant(args.algo, args.env, n == "compiled", args.threads, Path(tmp)) for n in names
        }
        phases: dict[str, list[tuple[float, float]]] = {n: [] for n in names}
        for _ in range(args.repeats):
            for n in names:
                phases[n].append(variants[n].block(args.steps))
        floor, calls = matmul_floor(variants["eager"])
    print(
        f"{args.algo} on {args.env}, cpu, {torch.get_num_threads()} thread(s), torch "
        f"{torch.__version__}: {args.repeats} interleaved blocks of {args.steps} vector "
        f"steps of {variants['eager'].num_envs} envs, medians"
    )
    print(f"{'variant':<10} {'learn ms/step':>14} {'collect ms/step':>16} {'env steps/s':>12}")
    # Medians over the blocks, seconds per vector step: each phase, and the whole step.
    collect = {n: statistics.median(c for c, _ in phases[n]) for n in names}
    learn = {n: statistics.median(x for _, x in phases[n]) for n in names}
    per_step = {n: statistics.median(c + x for c, x in phases[n]) for n in names}
    rate = {n: variants[n].num_envs / per_step[n] for n in names}
    for n in names:
        print(f"{n:<10} {learn[n] * 1e3:>14.2f} {collect[n] * 1e3:>16.2f} {rate[n]:>12.0f}")
    first = {n: variants[n].compile_s for n in names}
    print(
        f"compile time: {first['compiled']:.1f} s (the compiled run's first learning step; "
        f"eager's took {first['eager']:.2f} s)"
    )
    print(
        f"learn-phase matmul floor: {floor * 1e3:.2f} ms/step ({calls} matmuls); eager learn "
        f"{learn['eager'] / floor:.2f}x it, compiled {learn['compiled'] / floor:.2f}x"
    )
    print(f"learn phase eager/compiled {learn['eager'] / learn['compiled']:.2f}")
    print(
        f"ceiling {per_step['eager'] / (floor + collect['compiled']):.2f} (compiled/eager "
        "with the compiled learn phase at its matmul floor)"
    )
    print(f"compiled/eager {rate['compiled'] / rate['eager']:.2f}")


if __name__ == "__main__":
    main()
