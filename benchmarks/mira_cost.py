"""What MIRA's world model costs: act step, update and training episode against MASAC.

    python benchmarks/mira_cost.py [--threads 1] [--horizon 5] [--episodes 160]
        [--encoder-input imagined|real|history|history+imagined|noise] [--target-z current|next]
        [--world-model auto|always] [--compile-act] [--devices cpu cuda] [--seeds 5]

Measured in one process on predator_prey with the default schedule (8 envs, 2 updates
per vector step): one act call (MIRA encodes what ``--encoder-input`` names, e.g. H
imagined steps per agent and env, and samples z), one update (MIRA adds the dynamics
ensemble, opponent models and the LSTM encoder on the same kind of trajectory, from
replay windows sampled exactly as the runner samples them), and wall time per training
episode of the full loop after warm-up. Prints each cost and the MIRA / MASAC ratio, and
a per-part profile of the MIRA update. ``--devices`` (default: the CPU, and the GPU too
where torch sees one) repeats it all on each device, in this process; ratios are taken
within one device.

``--seeds S``: instead, the episode cost of MIRA over MASAC when each trains S seeds in
one process (``mira train --seeds 0 .. S-1``, ``SeedBatchRunner``), in interleaved
rounds, beside the same ratio for ordinary runs: wall time of the full loop per episode
of all S seeds.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time

import torch
from devices import add_devices_argument, chosen_devices, describe, sync, timing_config
from torch.utils.flop_counter import FlopCounterMode

from mira_marl.algos.mira import ENCODER_INPUTS, MIRAConfig
from mira_marl.training.runner import Runner
from mira_marl.training.seed_batch import SeedBatchRunner


def runner(
    algo: str,
    horizon: int,
    tmp: str,
    threads: int,
    encoder_input: str,
    target_z: str,
    world_model: str = "auto",
    device: str = "cpu",
    seeds: int = 0,
) -> Runner | SeedBatchRunner:
    run_dir = tempfile.mkdtemp(prefix=f"{algo}-{device}-", dir=tmp)
    cfg = timing_config(algo, run_dir, threads, device, seeds=list(range(seeds)))
    cfg.mira.rollout_horizon = horizon
    cfg.mira.diagnostics_every = 0
    cfg.mira.encoder_input = encoder_input
    cfg.mira.target_z = target_z
    cfg.mira.world_model = world_model
    cfg.mira.probe_every = 0
    if seeds:
        batch = SeedBatchRunner(cfg)
        while batch.runners[0].env_steps < 2000:  # past warm-up, with data for windows
            batch.loop.step()
        return batch
    r = Runner(cfg)
    while r.env_steps < 2000:  # past warm-up, with data for windows
        r.loop().step()
    return r


def time_it(fn, n: int, device: str = "cpu") -> float:
    for _ in range(3):
        fn()
    sync(device)
    start = time.perf_counter()
    for _ in range(n):
        fn()
    sync(device)
    return (time.perf_counter() - start) / n


def episode_time(r: Runner | SeedBatchRunner, episodes: int) -> float:
    """Wall seconds per episode of the full loop; for a seed batch, per episode of all its
    seeds together (each seed's ``episodes``)."""
    batched = isinstance(r, SeedBatchRunner)
    lead = r.runners[0] if batched else r
    loop = r.loop if batched else r.loop()  # the loop training runs (the runner owns it)
    collect, learn = loop._collect, loop._learn
    sync(lead.env.device)
    start, ep0 = time.perf_counter(), lead.episodes
    while lead.episodes - ep0 < episodes:
        collect()
        learn()
    sync(lead.env.device)
    return (time.perf_counter() - start) / (lead.episodes - ep0)


def seeds_report(args: argparse.Namespace, device: str, tmp: str) -> None:
    """MIRA / MASAC per episode, ordinary runs and S seeds in one process, in rounds."""
    import statistics

    build = {  # [algo, seeds] -> a runner past its warm-up
        (a, s): runner(
            a, args.horizon, tmp, args.threads, args.encoder_input, args.target_z,
            args.world_model, device, s,
        )
        for a in ("masac", "mira")
        for s in (0, args.seeds)
    }  # fmt: skip
    per_ep: dict[tuple[str, int], list[float]] = {k: [] for k in build}
    for _ in range(args.rounds):
        for (a, s), r in build.items():
            per_ep[a, s].append(episode_time(r, args.episodes) / max(s, 1))
    print(
        f"predator_prey, 8 envs per seed, H={args.horizon}, {describe(device)}, MIRA encoder "
        f"input {args.encoder_input}; medians of {args.rounds} rounds of {args.episodes} "
        "episodes per seed"
    )
    print(f"{'':<22}{'MASAC ms/ep':>12}{'MIRA ms/ep':>12}{'MIRA / MASAC':>14}")
    for s, label in ((0, "ordinary (one seed)"), (args.seeds, f"S={args.seeds}, per seed")):
        m0 = statistics.median(per_ep["masac", s])
        m1 = statistics.median(per_ep["mira", s])
        ratio = statistics.median(
            b / a for a, b in zip(per_ep["masac", s], per_ep["mira", s], strict=True)
        )
        print(f"{label:<22}{1e3 * m0:>12.1f}{1e3 * m1:>12.1f}{ratio:>13.2f}x")
    for r in build.values():
        if isinstance(r, SeedBatchRunner):
            r._release()
        else:
            r.lock.release()


def flops(fn) -> float:
    """Floating-point operations of one call (matmuls and convolutions, as torch counts them)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def profile_mira_update(r: Runner, n: int) -> dict[str, float]:
    """Wall time of each part of one MIRA update (same work as ``MIRA.update``)."""
    algo = r.algo
    b, w = r.sample_update_batch()
    device = b.state.device

    def latent_fwd_bwd():
        z, _mean, logvar = algo.latent_at(w, r.back)
        if z.requires_grad:
            (z.sum() + logvar.sum()).backward()

    def critic():
        z = torch.zeros(algo.spec.num_agents, algo.batch_size, algo.mcfg.latent_dim, device=device)
        loss, _ = algo._critic_loss(
            b.state, b.action, b.reward, b.next_obs, b.next_state, b.terminated, z, z
        )
        loss.backward()

    def actor():
        z = torch.zeros(algo.spec.num_agents, algo.batch_size, algo.mcfg.latent_dim, device=device)
        a, al, _ = algo._actor_loss(b.obs, b.state, b.action, z, z)
        (a + al).backward()

    parts = {
        "world model step": lambda: algo._model_step(b),
        f"z from {algo.mcfg.encoder_input} fwd+bwd": latent_fwd_bwd,
        "critic loss fwd+bwd": critic,
        "actor loss fwd+bwd": actor,
        "whole update": lambda: algo.update(b, w),
    }
    return {k: time_it(f, n, device) for k, f in parts.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--horizon", type=int, default=5, help="MIRA rollout horizon H")
    p.add_argument(
        "--episodes", type=int, default=160, help="training episodes timed per algorithm"
    )
    p.add_argument("--repeats", type=int, default=100, help="calls per act / update timing")
    p.add_argument(
        "--encoder-input",
        choices=list(ENCODER_INPUTS),
        default=MIRAConfig.encoder_input,
        help="what MIRA's z is inferred from (default: the config's default)",
    )
    p.add_argument("--target-z", choices=["current", "next"], default=MIRAConfig.target_z)
    p.add_argument(
        "--world-model",
        choices=["auto", "always"],
        default=MIRAConfig.world_model,
        help="train the world model only where z reads it (auto), or always",
    )
    p.add_argument(
        "--compile-act",
        action="store_true",
        help="also time MIRA's act with its latent compiled (what --system.compile does)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=0,
        help="S > 0: MIRA / MASAC per episode with S seeds in one process (and ordinary)",
    )
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of --seeds")
    add_devices_argument(p)
    args = p.parse_args()
    if args.seeds < 0:
        p.error(f"--seeds: {args.seeds} is negative; 0 (ordinary runs only) or S >= 1")
    devices = chosen_devices(p, args)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the runner does by default (SystemConfig.flush_denormal)
    tmp = tempfile.mkdtemp()
    try:
        for device in devices:
            (seeds_report if args.seeds else report)(args, device, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def report(args: argparse.Namespace, device: str, tmp: str) -> None:
    """All of the benchmark's tables for one device."""
    runs = {
        a: runner(
            a,
            args.horizon,
            tmp,
            args.threads,
            args.encoder_input,
            args.target_z,
            args.world_model,
            device,
        )
        for a in ("masac", "mira")
    }
    rows, work = {}, {}
    for name, r in runs.items():
        obs, state = r.obs, r.state
        act = time_it(lambda r=r, o=obs, s=state: r.algo.act(o, s), args.repeats, device)

        def upd(r=r):
            r.algo.update(*r.sample_update_batch())

        rows[name] = (act, time_it(upd, args.repeats, device), episode_time(r, args.episodes))
        work[name] = (flops(lambda r=r, o=obs, s=state: r.algo.act(o, s)), flops(upd))
    print(
        f"predator_prey, 8 envs, 2 updates per vector step, H={args.horizon}, "
        f"{describe(device)}, MIRA encoder input {args.encoder_input}, "
        f"target z {args.target_z}"
    )
    print(f"{'':<8}{'act ms':>10}{'update ms':>12}{'episode ms':>13}")
    for name, (a, u, e) in rows.items():
        print(f"{name:<8}{1e3 * a:>10.2f}{1e3 * u:>12.2f}{1e3 * e:>13.1f}")
    (a0, u0, e0), (a1, u1, e1) = rows["masac"], rows["mira"]
    print(f"{'ratio':<8}{a1 / a0:>10.1f}{u1 / u0:>12.2f}{e1 / e0:>13.2f}   (MIRA / MASAC)")
    (fa0, fu0), (fa1, fu1) = work["masac"], work["mira"]
    ups = runs["mira"].cfg.schedule.updates_per_step  # per vector step, after one act
    per_step0, per_step1 = fa0 + ups * fu0, fa1 + ups * fu1
    print(
        f"\narithmetic: MASAC update {fu0 / 1e9:.3f} GFLOP, act {fa0 / 1e6:.2f} MFLOP; "
        f"MIRA update {fu1 / 1e9:.3f} GFLOP, act {fa1 / 1e6:.2f} MFLOP"
    )
    print(
        f"arithmetic per vector step, MIRA / MASAC: {per_step1 / per_step0:.2f}x "
        "(the wall-time ratio where both are compute-bound)"
    )
    if args.compile_act:  # eager, compiled, eager again: the same process and state
        r = runs["mira"]
        algo, obs, state = r.algo, r.obs, r.state
        eager = time_it(lambda: algo.act(obs, state), args.repeats, device)
        algo._act_encode_fn = torch.compile(algo._act_encode, fullgraph=True)
        t0 = time.perf_counter()
        algo.act(obs, state)
        sync(device)
        first = time.perf_counter() - t0
        compiled = time_it(lambda: algo.act(obs, state), args.repeats, device)
        algo._act_encode_fn = algo._act_encode
        again = time_it(lambda: algo.act(obs, state), args.repeats, device)
        print(
            f"\nMIRA act, ms: eager {1e3 * eager:.2f}, compiled {1e3 * compiled:.2f}, "
            f"eager again {1e3 * again:.2f}; {min(eager, again) / compiled:.2f}x "
            f"(compiling took {first:.0f} s)"
        )
    print("\nMIRA update by part (ms):")
    for k, v in profile_mira_update(runs["mira"], max(args.repeats // 2, 10)).items():
        print(f"  {k:<22}{1e3 * v:8.2f}")
    for r in runs.values():
        r.lock.release()


if __name__ == "__main__":
    main()
