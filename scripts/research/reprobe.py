"""Probe the latent z of finished (or checkpointed) MIRA runs again, with today's probe.

    python scripts/research/reprobe.py RUN_DIR... [--draws 6] [--samples 4096] [--out FILE.json]

For each run: the newest checkpoint's networks and replay buffer, ``--draws``
independent draws of ``--samples`` replay windows (their own generator; the run
directory is only read), and ``latent_information`` on each: the probe gain of z per
target against z shuffled across rows, the probe's capacity effect, and the critic's
sensitivity to z. Prints the mean over draws with a 95% t-interval; ``--out`` writes
them as JSON with the code's provenance. It measures z at the checkpoint (the end of
training for a finished run), not over the run's second half as ``summary.json`` does.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mira_marl.algos.mira.algorithm import MIRA
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.core.provenance import provenance
from mira_marl.training import io
from mira_marl.training.build import build_envs
from mira_marl.training.evaluation import load_policy
from mira_marl.training.metrics import t_interval


def reprobe(run_dir: Path, draws: int, samples: int, seed: int = 0) -> dict:
    cfg, algo, path = load_policy(run_dir)
    if not isinstance(algo, MIRA):
        raise ValueError(f"run {str(run_dir)!r} is not a MIRA run ({cfg.algo})")
    _, ck = io.load_checkpoint(run_dir, path.name)
    env = build_envs(cfg, cfg.schedule.num_envs, cfg.seed)
    filled = int(ck["buffer"]["filled"])
    buffer = ReplayBuffer.for_env(env, filled * env.num_envs, extra=algo.replay_extras())
    buffer.load_state_dict(ck["buffer"])
    back = algo.window_back
    length = back + max(algo.window_length, algo.horizon + 1)  # as diagnostics_request
    gen = torch.Generator().manual_seed(seed)
    per_key: dict[str, list[float]] = {}
    for d in range(draws):
        windows = buffer.sample_windows(samples, length, pad=True, back=back, generator=gen)
        algo._updates = d  # diagnose seeds its own stream with the update count
        for k, v in algo.diagnose(windows).items():
            per_key.setdefault(k, []).append(float(v))
    out = {"run": Path(run_dir).name, "checkpoint": path.name, "draws": draws, "samples": samples}
    for k, vals in sorted(per_key.items()):
        mean, lo, hi = t_interval(vals)
        out[k] = {"mean": mean, "ci_low": lo, "ci_high": hi}
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--draws", type=int, default=6)
    p.add_argument("--samples", type=int, default=4096)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if args.draws < 2 or args.samples < 64:
        p.error("--draws must be >= 2 and --samples >= 64")
    torch.set_num_threads(args.threads)
    results = []
    for run in args.runs:
        res = reprobe(run, args.draws, args.samples)
        results.append(res)
        print(f"{run} ({res['checkpoint']}):")
        for k, v in res.items():
            if isinstance(v, dict):
                print(f"  {k:<34} {v['mean']:+.4f} [{v['ci_low']:+.4f}, {v['ci_high']:+.4f}]")
    if args.out:
        io.write_json(args.out, {"provenance": provenance(), "runs": results})
    return results


if __name__ == "__main__":
    main()
