"""MASAC training speed: stacked eager vs stacked compiled vs one network per agent.

    python benchmarks/train_throughput.py [--threads 1|2] [--rounds 3] [--updates 300] [--episodes 400]
        [--devices cpu cuda]

Every variant runs the same MASAC math in this process:

- ``naive``: how most MARL code is written, one agent object per agent: its own
  ``nn.Linear`` actor, twin critics, targets, temperature and Adam optimisers, and an
  update that loops over agents (critic step of agent 1, 2, ...; then actor steps).
  This is the baseline every ratio is taken against.
- ``per-agent-nets``: the stacked update's batched losses and single optimiser steps, but
  a Python list of per-agent MLPs in place of each ``[agents, in, out]`` network, to
  separate what the layout alone buys.
- ``stacked``: ``mira_marl.algos.masac.MASAC`` as it trains (eager).
- ``compiled``: the same with ``--compile`` (torch.compile(fullgraph=True) losses).

Printed: updates/s on replayed batches, env-steps/s of the full training loop (collect +
store + update), and each ratio to the naive baseline, as medians over interleaved rounds. ``--full-run`` also times a
default 5,000-episode predator_prey run (``system.compile`` auto, compile time included)
against the same run eager, one after the other, and prints ``default/eager``. ``--devices`` (default: the CPU, and the GPU too
where torch sees one) gives each device its own table, in this process; ratios are
taken within one device.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import shutil
import statistics
import tempfile
import time

import torch
from devices import add_devices_argument, chosen_devices, describe, sync
from torch import nn

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.core.nn import LOG_STD_MAX, LOG_STD_MIN, SquashedGaussianActor, polyak_update
from mira_marl.envs import make_vec_env
from mira_marl.training.config import LoggingConfig, ScheduleConfig, SystemConfig, TrainConfig
from mira_marl.training.loop import OneRun, TrainingLoop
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


class _AgentActor(SquashedGaussianActor):
    """One agent's squashed-Gaussian policy as a plain ``nn.Sequential``: ``[B, obs]``."""

    def __init__(self, in_features, action_dim, hidden, low, high) -> None:
        super().__init__(1, in_features, action_dim, hidden, low[None], high[None])
        self.net = mlp(in_features, hidden, 2 * action_dim)
        self.scale, self.center = self.scale[0, 0], self.center[0, 0]  # [A]


class _Agent(nn.Module):
    """Everything one agent owns in a per-agent MASAC implementation."""

    def __init__(self, spec: EnvSpec, i: int, cfg: MASACConfig) -> None:
        super().__init__()
        n, a = spec.num_agents, spec.action_dim
        low, high = spec.action_low[i], spec.action_high[i]
        self.actor = _AgentActor(spec.obs_dim, a, cfg.hidden, low, high)
        self.q1 = mlp(spec.state_dim + n * a, cfg.hidden, 1)
        self.q2 = mlp(spec.state_dim + n * a, cfg.hidden, 1)
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(float(cfg.init_alpha)).log())
        critic_params = [*self.q1.parameters(), *self.q2.parameters()]
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor, fused=True)
        self.critic_opt = torch.optim.Adam(critic_params, lr=cfg.lr_critic, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha, fused=True)


class PerAgentMASAC(MASAC):
    """MASAC written agent by agent (the ``naive`` baseline): same losses as
    ``MASAC._critic_loss`` / ``_actor_loss``, one agent at a time."""

    def __init__(self, spec: EnvSpec, cfg: MASACConfig) -> None:
        super().__init__(spec, cfg)
        self.agents = nn.ModuleList(_Agent(spec, i, cfg) for i in range(spec.num_agents))

    @staticmethod
    def _joint(own: torch.Tensor, actions: list[torch.Tensor], i: int) -> torch.Tensor:
        return torch.cat([own] + [a for j, a in enumerate(actions) if j != i], -1)

    @torch.no_grad()
    def act(self, obs, state, deterministic=False):
        acts = [ag.actor.sample(obs[:, i], deterministic)[0] for i, ag in enumerate(self.agents)]
        return torch.stack(acts, 1)

    def update(self, batch, windows=None):
        cfg = self.cfg
        with torch.no_grad():
            nxt = [ag.actor.sample(batch.next_obs[:, i]) for i, ag in enumerate(self.agents)]
            a2 = [a for a, _ in nxt]
        replayed = list(batch.action.unbind(1))
        for i, ag in enumerate(self.agents):
            alpha = ag.log_alpha.exp().detach()
            with torch.no_grad():
                x2 = torch.cat((batch.next_state, self._joint(a2[i], a2, i)), -1)
                q_next = torch.min(ag.q1_target(x2), ag.q2_target(x2)).squeeze(-1)
                y = batch.reward[:, i] + cfg.gamma * (1.0 - batch.terminated) * (
                    q_next - alpha * nxt[i][1]
                )
            x = torch.cat((batch.state, self._joint(replayed[i], replayed, i)), -1)
            loss = 0.5 * ((ag.q1(x).squeeze(-1) - y) ** 2).mean()
            loss = loss + 0.5 * ((ag.q2(x).squeeze(-1) - y) ** 2).mean()
            ag.critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            ag.critic_opt.step()
        new = [ag.actor.sample(batch.obs[:, i]) for i, ag in enumerate(self.agents)]
        detached = [a.detach() for a, _ in new]
        for i, ag in enumerate(self.agents):
            a_i, logp = new[i]
            x = torch.cat((batch.state, self._joint(a_i, detached, i)), -1)
            q_pi = torch.min(ag.q1(x), ag.q2(x)).squeeze(-1)
            actor_loss = (ag.log_alpha.exp().detach() * logp - q_pi).mean()
            alpha_loss = -(ag.log_alpha * (logp.detach() + cfg.target_entropy)).mean()
            ag.actor_opt.zero_grad(set_to_none=True)
            ag.alpha_opt.zero_grad(set_to_none=True)
            (actor_loss + alpha_loss).backward(inputs=[*ag.actor.parameters(), ag.log_alpha])
            ag.actor_opt.step()
            ag.alpha_opt.step()
            polyak_update(ag.q1_target, ag.q1, cfg.tau)
            polyak_update(ag.q2_target, ag.q2, cfg.tau)
        return {"losses/critic": loss.detach()}


def make_variant(name: str, spec: EnvSpec, cfg: MASACConfig, device: str = "cpu") -> MASAC:
    torch.manual_seed(0)
    if name not in ("naive", "per-agent-nets"):
        return MASAC(spec, cfg, device=device, compile=name == "compiled")
    # The per-agent variants swap plain modules into a MASAC; moving the whole algorithm
    # afterwards puts every parameter and buffer (the action bounds included) on the
    # device. Module.to keeps the Parameter objects, so the optimisers, whose state is
    # made at the first step, still hold them.
    algo = PerAgentMASAC(spec, cfg) if name == "naive" else naive_masac(spec, cfg)
    return algo.to(device)


def replay(env, steps: int = 200) -> ReplayBuffer:
    buf = ReplayBuffer.for_env(env, env.num_envs * steps)
    fill_random(env, buf, steps)
    return buf


def updates_per_s(algo: MASAC, buf: ReplayBuffer, n: int, device: str = "cpu") -> float:
    for _ in range(5):  # warm-up (and compilation)
        algo.update(buf.sample(algo.batch_size))
    sync(device)
    start = time.perf_counter()
    for _ in range(n):
        algo.update(buf.sample(algo.batch_size))
    sync(device)
    return n / (time.perf_counter() - start)


def training_env_steps_per_s(
    variant: str, episodes: int, threads: int, device: str = "cpu"
) -> float:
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
            system=SystemConfig(threads=threads, device=device, compile=variant == "compiled"),
        )
        runner = Runner(cfg)
        if variant in ("naive", "per-agent-nets"):
            runner.algo = make_variant(variant, runner.spec, cfg.masac, device)
        # Exclude compilation from the timing: trigger it on one update first.
        if variant == "compiled":
            runner.algo.update(replay(runner.env, 40).sample(runner.algo.batch_size))
        sync(device)
        start = time.perf_counter()
        # The variant's own instance, stepped unstacked: this compares implementations of
        # the algorithm, not loops.
        loop = TrainingLoop([runner], OneRun(runner.algo), runner.run_dir, batch=False)
        while runner.episodes < episodes:
            loop.step()
        sync(device)
        return runner.env_steps / (time.perf_counter() - start)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--updates", type=int, default=300, help="updates timed per variant")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of all variants")
    parser.add_argument(
        "--episodes", type=int, default=400, help="training episodes timed per variant"
    )
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled variant")
    parser.add_argument(
        "--full-run",
        action="store_true",
        help="also time a default 5,000-episode run against the same run eager",
    )
    add_devices_argument(parser)
    args = parser.parse_args()
    devices = chosen_devices(parser, args)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the runner does by default (SystemConfig.flush_denormal)
    for device in devices:
        report(args, device)
    if args.full_run:
        for device in devices:
            # The default run (system.compile auto: compiled on CPU where a C++ compiler is
            # found, its compile time included) against the same run eager, one after the
            # other: the end-to-end ratio the default was chosen by.
            walls = {}
            for mode in ("eager", "default"):
                tmp = tempfile.mkdtemp()
                try:
                    cfg = TrainConfig(
                        run_dir=f"{tmp}/run",
                        logging=LoggingConfig(progress="off"),
                        system=SystemConfig(threads=args.threads, device=device),
                    )
                    if mode == "eager":
                        cfg.system.compile = False
                    start = time.perf_counter()
                    runner = Runner(cfg)
                    runner.run()
                    walls[mode] = time.perf_counter() - start
                    print(
                        f"{mode} 5,000-episode predator_prey MASAC run "
                        f"(system.compile={runner.cfg.system.compile}), {describe(device)}: "
                        f"{walls[mode]:.0f} s wall"
                    )
                finally:
                    shutil.rmtree(tmp, ignore_errors=True)
            print(
                f"default/eager end to end, {describe(device)}: {walls['eager'] / walls['default']:.2f}"
            )


def report(args: argparse.Namespace, device: str) -> None:
    """The interleaved rounds and the table of one device."""
    env = make_vec_env("predator_prey", 8, seed=0, device=device)
    spec = EnvSpec.from_env(env)
    buf = replay(env)
    variants = ["naive", "per-agent-nets", "stacked"] + ([] if args.no_compile else ["compiled"])
    print(
        f"MASAC on predator_prey (3 learning agents, hidden 128x2, batch 128), torch {torch.__version__}, "
        f"{describe(device)}"
    )
    # Rounds interleave the variants, and each ratio is taken within its round, so a burst
    # of load from elsewhere on a shared machine hits one round rather than one variant.
    rounds: list[dict[str, tuple[float, float]]] = []
    for r in range(args.rounds):
        rounds.append(
            {
                v: (
                    updates_per_s(
                        make_variant(v, spec, MASACConfig(), device), buf, args.updates, device
                    ),
                    training_env_steps_per_s(v, args.episodes, args.threads, device),
                )
                for v in variants
            }
        )
        print(
            f"  round {r + 1}/{args.rounds}: "
            + ", ".join(f"{v} {u:.0f} upd/s {s:.0f} steps/s" for v, (u, s) in rounds[-1].items())
        )
    print(f"medians over {args.rounds} rounds (ratio range over rounds in brackets)")
    print(
        f"{'variant':<16}{'updates/s':>11}{'x naive':>20}{'train env-steps/s':>19}{'x naive':>20}"
    )
    for v in variants:
        cols = []
        for k in (0, 1):
            values = [rd[v][k] for rd in rounds]
            ratios = [rd[v][k] / rd["naive"][k] for rd in rounds]
            cols.append(
                (
                    statistics.median(values),
                    statistics.median(ratios),
                    min(ratios),
                    max(ratios),
                )
            )
        (u, ru, ru0, ru1), (s_, rs, rs0, rs1) = cols
        print(
            f"{v:<16}{u:>11.1f}{ru:>9.2f} [{ru0:.2f}-{ru1:.2f}]{s_:>19.0f}{rs:>9.2f} [{rs0:.2f}-{rs1:.2f}]"
        )


if __name__ == "__main__":
    main()
