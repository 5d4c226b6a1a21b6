"""How well a trained MAMBPO run's world model predicts fresh real transitions of its own
policy: the R^2 of the ensemble-mean one-step state change, per agent's block of the
state, and of the rewards (``diagnostics.state_model_errors``).

    python scripts/model_error.py RUN_DIR [RUN_DIR ...] [--transitions 4096] [--checkpoint NAME]
        [--per-entry K]

Plays ``--transitions`` env steps with the run's stochastic policy (as in training) in
fresh envs of the run's scenario, then scores the checkpoint's model on them. Prints one
line per run and writes nothing. ``--per-entry K`` adds the R^2 of each of the first K
entries of every learner's observation block (in MPE entries 0-1 are the agent's own
velocity, 2-3 its own position), as ``state_change_r2/<agent>/<entry>``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from mira_marl.buffers import Batch
from mira_marl.diagnostics import state_model_errors
from mira_marl.training.evaluation import load_policy
from mira_marl.training.runner import build_envs


def play(cfg, algo, transitions: int, seed: int) -> Batch:
    envs = 256
    env = build_envs(cfg, envs, seed)
    obs, state = env.reset(seed=seed)
    rows = []
    with torch.no_grad():
        for _ in range(-(-transitions // envs)):
            action = algo.act(obs, state)
            out = env.step(action)
            rows.append(
                Batch(
                    obs,
                    state,
                    action,
                    out.reward,
                    out.final_obs,
                    out.final_state,
                    out.terminated.float(),
                    out.truncated.float(),
                )
            )
            obs, state = out.obs, out.state
    return Batch(
        **{
            k: torch.cat([getattr(r, k) for r in rows])
            for k in (
                "obs",
                "state",
                "action",
                "reward",
                "next_obs",
                "next_state",
                "terminated",
                "truncated",
            )
        }
    )


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--transitions", type=int, default=4096)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--per-entry", type=int, default=0, metavar="K")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = []
    for run in args.runs:
        cfg, algo, path = load_policy(run, args.checkpoint)
        if not hasattr(algo, "rewards") or not hasattr(algo, "dynamics"):
            p.error(f"{run}: not a run of a centralised model-data algorithm (mambpo)")
        torch.manual_seed(args.seed)  # the policy's samples: the same transitions every time
        batch = play(cfg, algo, args.transitions, args.seed)
        index = algo.spec.state_obs_index
        blocks = {name: index[i][index[i] >= 0] for i, name in enumerate(algo.spec.agents)}
        covered = torch.zeros(algo.spec.state_dim, dtype=torch.bool)
        for idx in blocks.values():
            covered[idx] = True
        if not bool(covered.all()):  # e.g. the scripted prey's observation
            blocks["not a learner's"] = torch.nonzero(~covered)[:, 0]
        for i, name in enumerate(algo.spec.agents):
            for k in range(min(args.per_entry, int((index[i] >= 0).sum()))):
                blocks[f"{name}/{k}"] = index[i][k : k + 1]
        res = {"run": str(run), "checkpoint": path.name, **state_model_errors(algo, batch, blocks)}
        print(json.dumps(res))
        out.append(res)
    return out


if __name__ == "__main__":
    main()
