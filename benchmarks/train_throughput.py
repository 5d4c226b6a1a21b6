"""MASAC training speed: stacked eager vs stacked compiled vs one network per agent.

    python benchmarks/train_throughput.py [--threads 1] [--updates 300] [--episodes 400]

All three variants run the same MASAC math (``mira_marl.algos.masac``) in this process;
the naive one swaps the stacked ``[agents, in, out]`` networks for a Python list of
``nn.Linear`` MLPs per agent (and per twin critic), which is how most MARL code is
written. Printed: updates/s on replayed batches, env-steps/s of the full training loop
(collect + store + update), and each ratio to the naive baseline. ``--full-run`` also
times a default 5,000-episode predator_prey run.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import shutil
import tempfile
import time

import torch
from torch import nn

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.buffers import ReplayBuffer
from mira_marl.config import LoggingConfig, ScheduleConfig, SystemConfig, TrainConfig
from mira_marl.envs import make_vec_env
from mira_marl.nn import LOG_STD_MAX, LOG_STD_MIN, SquashedGaussianActor
from mira_marl.training.runner import Runner, fill_random


def mlp(i: int, hidden, o: int) -> nn.Sequential:
    sizes = [i, *hidden, o]
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class NaiveActor(SquashedGaussianActor):
    """Same distribution as the stacked actor, one ``nn.Sequential`` per agent."""

    def __init__(self, n, in_features, action_dim, hidden, low, high) -> None:
        super().__init__(n, in_features, action_dim, hidden, low, high)
        del self.net
        self.nets = nn.ModuleList(mlp(in_features, hidden, 2 * action_dim) for _ in range(n))

    def forward(self, x):
        out = torch.stack([net(x[i]) for i, net in enumerate(self.nets)])
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class NaiveCritic(nn.Module):
    def __init__(self, n, state_dim, action_dim, hidden) -> None:
        super().__init__()
        self.n = n
        self.nets = nn.ModuleList(mlp(state_dim + n * action_dim, hidden, 1) for _ in range(2 * n))

    def forward(self, state, joint, extra=None):
        qs = [
            self.nets[k](torch.cat((state, joint[k % self.n]), -1)).squeeze(-1)
            for k in range(2 * self.n)
        ]
        return torch.stack(qs).view(2, self.n, -1)


def naive_masac(spec: EnvSpec, cfg: MASACConfig) -> MASAC:
    algo = MASAC(spec, cfg)
    n, a = spec.num_agents, spec.action_dim
    algo.actor = NaiveActor(n, spec.obs_dim, a, cfg.hidden, spec.action_low, spec.action_high)
    algo.critic = NaiveCritic(n, spec.state_dim, a, cfg.hidden)
    algo.critic_target = copy.deepcopy(algo.critic).requires_grad_(False)
    algo.actor_opt = torch.optim.Adam(algo.actor.parameters(), lr=cfg.lr_actor, fused=True)
    algo.critic_opt = torch.optim.Adam(algo.critic.parameters(), lr=cfg.lr_critic, fused=True)
    return algo


def make_variant(name: str, spec: EnvSpec, cfg: MASACConfig) -> MASAC:
    torch.manual_seed(0)
    if name == "naive":
        return naive_masac(spec, cfg)
    return MASAC(spec, cfg, compile=name == "compiled")


def replay(env, steps: int = 200) -> ReplayBuffer:
    buf = ReplayBuffer.for_env(env, env.num_envs * steps)
    fill_random(env, buf, steps)
    return buf


def updates_per_s(algo: MASAC, buf: ReplayBuffer, n: int) -> float:
    for _ in range(5):  # warm-up (and compilation)
        algo.update(buf.sample(algo.batch_size))
    start = time.perf_counter()
    for _ in range(n):
        algo.update(buf.sample(algo.batch_size))
    return n / (time.perf_counter() - start)


def training_env_steps_per_s(variant: str, episodes: int, threads: int) -> float:
    tmp = tempfile.mkdtemp()
    try:
        cfg = TrainConfig(
            run_dir=f"{tmp}/run",
            schedule=ScheduleConfig(episodes=episodes, warmup_steps=200),
            logging=LoggingConfig(
                eval_every=0,
                eval_episodes=8,
                log_every=episodes,
                checkpoint_every=episodes,
                progress="off",
            ),
            system=SystemConfig(threads=threads, compile=variant == "compiled"),
        )
        runner = Runner(cfg)
        if variant == "naive":
            runner.algo = naive_masac(runner.spec, cfg.masac)
        # Exclude compilation from the timing: trigger it on one update first.
        if variant == "compiled":
            runner.algo.update(replay(runner.env, 40).sample(runner.algo.batch_size))
        start = time.perf_counter()
        while runner.episodes < episodes:
            runner._collect_step()
            runner._learn()
        return runner.env_steps / (time.perf_counter() - start)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--updates", type=int, default=300, help="updates timed per variant")
    parser.add_argument(
        "--episodes", type=int, default=400, help="training episodes timed per variant"
    )
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled variant")
    parser.add_argument(
        "--full-run", action="store_true", help="also time a default 5,000-episode run"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = make_vec_env("predator_prey", 8, seed=0)
    spec = EnvSpec.from_env(env)
    buf = replay(env)
    variants = ["naive", "stacked"] + ([] if args.no_compile else ["compiled"])
    print(
        f"MASAC on predator_prey (3 learning agents, hidden 128x2, batch 128), torch {torch.__version__}, threads={args.threads}"
    )
    print(f"{'variant':<10}{'updates/s':>12}{'x naive':>9}{'train env-steps/s':>20}{'x naive':>9}")
    base_u = base_s = None
    for v in variants:
        u = updates_per_s(make_variant(v, spec, MASACConfig()), buf, args.updates)
        s = training_env_steps_per_s(v, args.episodes, args.threads)
        base_u, base_s = base_u or u, base_s or s
        print(f"{v:<10}{u:>12.1f}{u / base_u:>9.2f}{s:>20.0f}{s / base_s:>9.2f}")
    if args.full_run:
        tmp = tempfile.mkdtemp()
        try:
            start = time.perf_counter()
            cfg = TrainConfig(
                run_dir=f"{tmp}/run",
                logging=LoggingConfig(progress="off"),
                system=SystemConfig(threads=args.threads),
            )
            Runner(cfg).run()
            print(
                f"default 5,000-episode predator_prey MASAC run: {time.perf_counter() - start:.0f} s wall"
            )
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
