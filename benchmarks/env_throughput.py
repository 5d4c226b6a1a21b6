"""Env-steps per second of our batched MPE against mpe2, measured in one process.

    python benchmarks/env_throughput.py [--threads 1] [--seconds 2] [--discrete] [--compiled
        [--rollout]] [--devices cpu cuda]

For each scenario it times mpe2's parallel env (one env, the usual Python loop) and
ours at E = 1, 32, 1024, 4096, then prints env-steps/s, the ratio to mpe2 and the
bytes of simulator state per env. Actions are drawn before timing so only the env
step is measured; our env validates every action batch as in normal use.

``--compiled``: instead, our eager env against the compiled step (``compile=True``,
``--system.compile_env``) at the training sizes E = 1, 8, 32, in interleaved rounds
(``--rounds``), with the compiled / eager ratio of each round's pair; the compile
itself (the first step) is timed apart. ``--rollout`` adds the compiled env's
``rollout`` of 100 pre-drawn action steps per call (compiled graphs of ``--unroll``
steps, default 10, chained inside the call), its ratio to eager and its compile time.

``--devices`` (default: the CPU, and the GPU too where torch sees one): our env on each
device in turn, in this process; on a GPU the sizes go on to E = 65,536, where its
parallelism starts to pay. mpe2 runs on the CPU only, so every "x mpe2" is against the
same CPU baseline row.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from devices import add_devices_argument, chosen_devices, describe, sync

from mira_marl.envs import make_vec_env

SCENARIOS = {"predator_prey": "simple_tag_v3", "cooperative_navigation": "simple_spread_v3"}
SIZES = (1, 32, 1024, 4096)
GPU_SIZES = (*SIZES, 16384, 65536)


def time_mpe2(module: str, continuous: bool, seconds: float) -> float:
    import importlib

    env = importlib.import_module(f"mpe2.{module}").parallel_env(continuous_actions=continuous)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n = len(env.possible_agents)
    acts = rng.random((256, n, 5), dtype=np.float32) if continuous else rng.integers(0, 5, (256, n))
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for t in range(25):
            a = acts[(steps + t) % 256]
            env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
        env.reset()
        steps += 25
    return steps / (time.perf_counter() - start)


def time_ours(
    scenario: str,
    num_envs: int,
    continuous: bool,
    seconds: float,
    env=None,
    device: str = "cpu",
) -> tuple[float, int]:
    env = env or make_vec_env(
        scenario, num_envs, seed=0, continuous_actions=continuous, device=device
    )
    env.reset()
    shape = (16, num_envs, env.num_agents) + ((env.action_dim,) if continuous else ())
    acts = (
        torch.rand(shape, device=env.device)
        if continuous
        else torch.randint(0, 5, shape, device=env.device)
    )
    for i in range(30):  # warm-up, includes auto-resets
        env.step(acts[i % 16])
    sync(env.device)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for i in range(16):
            env.step(acts[i])
        sync(env.device)  # a GPU queues steps; the clock must see them run
        steps += 16
    rate = steps * num_envs / (time.perf_counter() - start)
    state = env.get_state()
    nbytes = sum(v.numel() * v.element_size() for k, v in state.items() if k != "generator")
    return rate, nbytes // num_envs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument(
        "--discrete", action="store_true", help="Discrete(5) instead of Box actions"
    )
    parser.add_argument(
        "--compiled", action="store_true", help="eager against compiled at E = 1, 8, 32"
    )
    parser.add_argument("--rounds", type=int, default=3, help="rounds of --compiled")
    parser.add_argument(
        "--rollout", action="store_true", help="with --compiled: also rollout(100 steps)"
    )
    parser.add_argument("--unroll", type=int, default=10, help="steps per rollout graph")
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=None, help="E values (default: per device)"
    )
    add_devices_argument(parser)
    args = parser.parse_args()
    devices = chosen_devices(parser, args)
    torch.set_num_threads(args.threads)
    continuous = not args.discrete
    if args.compiled:
        for device in devices:
            compiled_vs_eager(
                continuous,
                args.seconds,
                args.rounds,
                device,
                args.sizes,
                args.unroll if args.rollout else None,
            )
        return
    print(
        f"torch {torch.__version__}, threads={args.threads}, actions={'continuous' if continuous else 'discrete'}"
    )
    print(
        f"{'scenario':<24}{'impl':<10}{'device':<8}{'E':>6}{'env-steps/s':>14}{'x mpe2':>10}"
        f"{'state B/env':>13}"
    )
    for scenario, module in SCENARIOS.items():
        base = time_mpe2(module, continuous, args.seconds)
        print(f"{scenario:<24}{'mpe2':<10}{'cpu':<8}{1:>6}{base:>14,.0f}{1.0:>10.1f}{'-':>13}")
        for device in devices:
            sizes = args.sizes or (GPU_SIZES if device.startswith("cuda") else SIZES)
            for e in sizes:
                rate, nbytes = time_ours(scenario, e, continuous, args.seconds, device=device)
                print(
                    f"{scenario:<24}{'mira':<10}{device:<8}{e:>6}{rate:>14,.0f}"
                    f"{rate / base:>10.1f}{nbytes:>13}"
                )


ROLLOUT_STEPS = 100  # steps per ``rollout`` call (JaxMARL's benchmark scans 100)


def time_rollout(env, continuous: bool, seconds: float, unroll: int) -> float:
    """Env-steps/s of ``env.rollout`` of ``ROLLOUT_STEPS`` pre-drawn action steps a call."""
    shape = (ROLLOUT_STEPS, env.num_envs, env.num_agents)
    acts = (
        torch.rand(*shape, env.action_dim, device=env.device)
        if continuous
        else torch.randint(0, 5, shape, device=env.device)
    )
    env.rollout(acts, unroll=unroll)  # warm-up
    sync(env.device)
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.rollout(acts, unroll=unroll)
        sync(env.device)
        calls += 1
    return calls * ROLLOUT_STEPS * env.num_envs / (time.perf_counter() - start)


def compiled_vs_eager(
    continuous: bool,
    seconds: float,
    rounds: int,
    device: str,
    sizes: list[int] | None,
    unroll: int | None = None,
) -> None:
    import statistics

    print(f"eager against compiled env step, {describe(device)}")
    extra = "" if unroll is None else f"{'rollout':>10}{'x eager':>9}{'compile s':>11}"
    print(
        f"{'scenario':<24}{'E':>4}{'eager steps/s':>15}{'compiled':>10}{'x eager':>9}{'compile s':>11}"
        + extra
    )
    for scenario in SCENARIOS:
        for e in sizes or (1, 8, 32):
            envs = {}
            for compiled in (False, True):
                env = make_vec_env(
                    scenario,
                    e,
                    seed=0,
                    continuous_actions=continuous,
                    compile=compiled,
                    device=device,
                )
                shape = (e, env.num_agents)
                first = (
                    torch.rand(*shape, env.action_dim, device=env.device)
                    if continuous
                    else torch.randint(0, 5, shape, device=env.device)
                )
                t0 = time.perf_counter()
                env.step(first)
                sync(env.device)
                envs[compiled] = (env, time.perf_counter() - t0)
            rolled, rollout_s = None, 0.0
            if unroll is not None:  # a compiled env of its own, so each times its own calls
                rolled = make_vec_env(
                    scenario, e, seed=0, continuous_actions=continuous, compile=True, device=device
                )
                t0 = time.perf_counter()
                time_rollout(rolled, continuous, 0.0, unroll)  # compiles its graph
                rollout_s = time.perf_counter() - t0
            eager, comp, ratios, roll, roll_ratios = [], [], [], [], []
            for _ in range(rounds):
                a = time_ours(scenario, e, continuous, seconds, envs[False][0])[0]
                b = time_ours(scenario, e, continuous, seconds, envs[True][0])[0]
                eager.append(a)
                comp.append(b)
                ratios.append(b / a)
                if rolled is not None:
                    c = time_rollout(rolled, continuous, seconds, unroll or 1)
                    roll.append(c)
                    roll_ratios.append(c / a)
            cells = ""
            if rolled is not None:
                cells = (
                    f"{statistics.median(roll):>10,.0f}{statistics.median(roll_ratios):>8.2f}x"
                    f"{rollout_s:>11.1f}"
                )
            print(
                f"{scenario:<24}{e:>4}{statistics.median(eager):>15,.0f}"
                f"{statistics.median(comp):>10,.0f}{statistics.median(ratios):>8.2f}x"
                f"{envs[True][1]:>11.1f}" + cells
            )


if __name__ == "__main__":
    main()
