"""Does a prey pool reward knowing the prey's type? Scripted predator plays, per type.

    python scripts/research/prey_pool_check.py [--pool shy_0,shy_1,shy_2] [--envs 4000]
        [--seed 0] [--out FILE.json]

Before spending core-hours on ``masac-oracle`` against ``masac`` (the learning check of
docs/research/nonstationary.md), this asks the same question of a fixed family of
scripted predator plays: is the best play against one type a poor play against another,
while nothing the predators see tells the types apart early? For each type of ``--pool``
it plays ``--envs`` predator-prey episodes (the default 3 predators, 1 prey, 2 obstacles,
25 steps) with the prey fixed to that type, for each play:

- ``rush``: every predator at full thrust towards the prey;
- ``hold_<j>`` (one per predator ``j``): predator ``j`` keeps out of ``SHY_RADIUS`` (it
  backs away when inside it, else stays still) while the others rush;
- ``still``: no predator moves (what a prey that comes to the predators pays).

and prints the mean team return (summed over the predators, as a run's CR is) in a
play x type table. From it: the best play that does not know the type (the best row
mean, ``blind``), the best that does (each type's best play, ``informed``), and their
gap, ``informed - blind``: what knowing the type is worth to this family of plays, an
indication (not a bound: learned predators can do better or worse) of the oracle's gain.
Writes the table and the summary to ``--out`` as JSON when asked.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from mira_marl.core.provenance import provenance
from mira_marl.envs.make import make_vec_env
from mira_marl.envs.mpe import MPEVecEnv
from mira_marl.envs.scripted import SHY_RADIUS, direction_to_action
from mira_marl.training import io

Play = Callable[[MPEVecEnv], torch.Tensor]


def _to_prey(env: MPEVecEnv) -> torch.Tensor:
    """``[E, P, 2]`` from every predator to the (first) prey."""
    learners = env.learn_index  # [P] the predators
    prey = int((env.teams != env.teams[learners[0]]).nonzero()[0])
    return env.pos[:, prey, None] - env.pos[:, learners]


def rush(env: MPEVecEnv) -> torch.Tensor:
    return direction_to_action(_to_prey(env), continuous=True)  # [E, P, 5]


def hold(j: int) -> Play:
    def play(env: MPEVecEnv) -> torch.Tensor:
        to_prey = _to_prey(env)  # [E, P, 2]
        act = direction_to_action(to_prey, continuous=True)
        # Predator j: away from the prey while inside the radius (with a margin), else no
        # force.
        near = (to_prey[:, j] * to_prey[:, j]).sum(-1).sqrt() < SHY_RADIUS + 0.1  # [E]
        back = direction_to_action(-to_prey[:, j : j + 1], continuous=True)[:, 0]  # [E, 5]
        act[:, j] = torch.where(near[:, None], back, torch.zeros_like(back))
        return act

    return play


def still(env: MPEVecEnv) -> torch.Tensor:
    return env.pos.new_zeros((env.num_envs, env.learn_index.numel(), 5))


def episode_returns(env: MPEVecEnv, play: Play, seed: int) -> torch.Tensor:
    """``[E]`` one episode per env under ``play``, return summed over the predators."""
    env.reset(seed=seed)
    total = torch.zeros(env.num_envs, dtype=torch.float64)
    for _ in range(env.max_cycles):
        step = env.step(play(env))
        total += step.reward.sum(-1).double()
    return total


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pool", default="shy_0,shy_1,shy_2", help="comma-separated prey types")
    p.add_argument("--envs", type=int, default=4000, help="episodes per (play, type)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON file for the table and summary")
    args = p.parse_args(argv)
    pool = [t.strip() for t in args.pool.split(",") if t.strip()]
    torch.set_num_threads(1)
    probe = make_vec_env("predator_prey", 1, seed=0)
    plays: dict[str, Play] = {"rush": rush, "still": still}
    plays.update({f"hold_{j}": hold(j) for j in range(probe.learn_index.numel())})
    table: dict[str, dict[str, float]] = {}
    for name, play in plays.items():
        table[name] = {}
        for kind in pool:
            env = make_vec_env("predator_prey", args.envs, seed=args.seed, prey_policy=kind)
            table[name][kind] = float(episode_returns(env, play, args.seed).mean())
    row_mean = {name: sum(row.values()) / len(pool) for name, row in table.items()}
    blind = max(row_mean, key=row_mean.__getitem__)
    informed = {kind: max(table, key=lambda n: table[n][kind]) for kind in pool}
    informed_value = sum(table[informed[k]][k] for k in pool) / len(pool)
    width = max(len(k) for k in pool) + 2
    print(f"mean predator return per episode, {args.envs} episodes per cell, seed {args.seed}")
    print(f"{'play':<10}" + "".join(f"{k:>{width}}" for k in pool) + f"{'mean':>10}")
    for name, row in table.items():
        cells = "".join(f"{row[k]:>{width}.1f}" for k in pool)
        print(f"{name:<10}{cells}{row_mean[name]:>10.1f}")
    gap = informed_value - row_mean[blind]
    print(f"blind best: {blind} {row_mean[blind]:.1f}")
    print(
        "informed best: "
        + ", ".join(f"{k}: {informed[k]}" for k in pool)
        + f" -> {informed_value:.1f}"
    )
    print(f"informed - blind: {gap:+.1f}")
    summary = {
        "pool": pool,
        "episodes_per_cell": args.envs,
        "seed": args.seed,
        "table": table,
        "blind": {"play": blind, "return": row_mean[blind]},
        "informed": {"plays": informed, "return": informed_value},
        "gap": gap,
        "command": " ".join(["python", "scripts/research/prey_pool_check.py", *sys.argv[1:]]),
        "provenance": provenance(),
    }
    if args.out:
        io.write_json(Path(args.out), summary)  # atomic: never a half-written file
    return summary


if __name__ == "__main__":
    main()
