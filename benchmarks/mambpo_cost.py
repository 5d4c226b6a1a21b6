"""What model data costs (MAMBPO's, and MIRA's with ``mira.model_data``), against MASAC,
measured in one process.

    python benchmarks/mambpo_cost.py [--threads 1] [--env predator_prey] [--episodes 80]
        [--ensemble-size 10] [--rollout-length 1] [--rollout-batch 256] [--mira]
        [--devices cpu cuda]

On the default schedule (8 envs, 2 updates per vector step), after warm-up: one model
gradient step (the centralised ensemble and the reward models, on 256 real
transitions), one branched rollout, one SAC update on a mixed batch, the model work
amortised per vector step (``model_train_steps / model_train_every`` model steps, one
rollout every ``rollout_every``), and wall time per training episode of the full loop.
Prints each cost and the MAMBPO / MASAC ratio per episode; with ``--mira``, also MIRA's
model-data rollout and its episode cost with and without model data. ``--devices``
(default: the CPU, and the GPU too where torch sees one) repeats it on each device in
this process; ratios are taken within one device.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time

import torch
from devices import add_devices_argument, chosen_devices, describe, sync, timing_config

from mira_marl.training.runner import Runner


def runner(
    algo: str,
    env: str,
    tmp: str,
    threads: int,
    group: str = "mambpo",
    device: str = "cpu",
    **settings,
) -> Runner:
    cfg = timing_config(algo, f"{tmp}/{algo}-{len(settings)}-{device}", threads, device, env=env)
    for k, v in settings.items():
        setattr(getattr(cfg, group), k, v)
    r = Runner(cfg)
    while r.env_steps < 2000 or (r.model_buffer is not None and len(r.model_buffer) == 0):
        r.loop().step()
    return r


def per_call(fn, repeats: int, device: str = "cpu") -> float:
    fn()
    sync(device)
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync(device)
    return (time.perf_counter() - t) / repeats


def episode_time(r: Runner, episodes: int) -> float:
    """Wall seconds per training episode of the full loop (collect + learn)."""
    sync(r.env.device)
    start, t = r.episodes, time.perf_counter()
    while r.episodes < start + episodes:
        r.loop().step()
    sync(r.env.device)
    return (time.perf_counter() - t) / (r.episodes - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--env", default="predator_prey")
    p.add_argument("--episodes", type=int, default=80)
    p.add_argument("--ensemble-size", type=int, default=10)
    p.add_argument("--rollout-length", type=int, default=1)
    p.add_argument("--rollout-batch", type=int, default=256)
    p.add_argument(
        "--mira",
        action="store_true",
        help="also MIRA (default reading) with and without model data",
    )
    add_devices_argument(p)
    args = p.parse_args()
    devices = chosen_devices(p, args)
    torch.set_num_threads(args.threads)
    tmp = tempfile.mkdtemp()
    try:
        for device in devices:
            report(args, device, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def report(args: argparse.Namespace, device: str, tmp: str) -> None:
    """The benchmark's figures on one device."""
    base = runner("masac", args.env, tmp, args.threads, device=device)
    mb = runner(
        "mambpo",
        args.env,
        tmp,
        args.threads,
        device=device,
        ensemble_size=args.ensemble_size,
        rollout_length=args.rollout_length,
        rollout_batch=args.rollout_batch,
    )
    algo, spec = mb.algo, mb.model_spec
    real = mb.buffer.sample(spec.train_batch)
    start = mb.buffer.sample(spec.rollout_batch)
    model_step = per_call(lambda: algo.model_update(real), 20, device)
    rollout = per_call(lambda: algo.model_transitions(start), 20, device)
    sac_mixed = per_call(lambda: algo.update(*mb.sample_update_batch()), 50, device)
    sac_real = per_call(lambda: base.algo.update(*base.sample_update_batch()), 50, device)
    amortised = model_step * spec.train_steps / spec.train_every + rollout / spec.rollout_every
    print(
        f"{args.env}, {describe(device)}, ensemble {args.ensemble_size}, "
        f"rollout length {args.rollout_length} x {args.rollout_batch} starts"
    )
    print(f"  model gradient step     {model_step * 1e3:8.2f} ms")
    print(f"  branched rollout        {rollout * 1e3:8.2f} ms")
    print(f"  SAC update, mixed batch {sac_mixed * 1e3:8.2f} ms (MASAC: {sac_real * 1e3:.2f} ms)")
    print(
        f"  model work per vector step {amortised * 1e3:8.2f} ms "
        f"({spec.train_steps}/{spec.train_every} model steps + 1/{spec.rollout_every} rollouts)"
    )
    t_base = episode_time(base, args.episodes)
    t_mb = episode_time(mb, args.episodes)
    print(
        f"  per training episode: MASAC {t_base * 1e3:.1f} ms, MAMBPO {t_mb * 1e3:.1f} ms, "
        f"ratio {t_mb / t_base:.2f}x"
    )
    base.lock.release()
    mb.lock.release()
    if args.mira:
        # MIRA's own world model as data (mira.model_data): its per-agent ensembles
        # train inside its update, so the extra work is the rollout and the mixed batch.
        plain = runner("mira", args.env, tmp, args.threads, group="mira", device=device)
        md = runner(
            "mira", args.env, tmp, args.threads, group="mira", device=device, model_data=True
        )
        md.algo._model_steps = max(md.algo._model_steps, md.algo.mcfg.model_data_warmup)
        start = md.buffer.sample_windows(
            md.model_spec.rollout_batch, md.back + md.window, pad=True, back=md.back
        )
        rollout = per_call(lambda: md.algo.model_transitions(start), 20, device)
        t_plain = episode_time(plain, args.episodes)
        t_md = episode_time(md, args.episodes)
        print(f"  MIRA model-data rollout {rollout * 1e3:8.2f} ms")
        print(
            f"  per training episode: MIRA {t_plain * 1e3:.1f} ms, MIRA with model data "
            f"{t_md * 1e3:.1f} ms: {t_md / t_plain:.2f}x MIRA, {t_md / t_base:.2f}x MASAC"
        )
        plain.lock.release()
        md.lock.release()


if __name__ == "__main__":
    main()
