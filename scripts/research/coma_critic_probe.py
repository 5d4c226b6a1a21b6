"""Does COMA's critic learn what an agent's own action is worth? A diagnostic.

Both critic modes (``--coma.critic-data rollout | replay``) are trained on the same stream
of uniform-random-policy transitions, in the order a run would see them, and compared with
Monte-Carlo ground truth: from a set of probe states, agent 0 takes each of its actions
once and then everyone plays the random policy; the discounted team returns, averaged over
many rollouts, give Q^pi(s, a_0) for the random policy pi. A critic that resolves the
effect of the own action has counterfactual advantages Q(s, a) - mean_a' Q(s, a')
correlated with the true ones. The random policy is the policy COMA starts from, so this is
the signal its first actor updates get.

    python scripts/research/coma_critic_probe.py            # predator_prey, 5,000 episodes
    python scripts/research/coma_critic_probe.py --env cooperative_navigation --episodes 1000

Prints, per critic mode and every ``--report-every`` episodes of data: the correlation of
critic and true advantages over all probe states and over the quarter of them where the
own action matters most, how often the critic's best action is the truly best one there,
and the spread of the critic's advantages against the true spread.
"""

from __future__ import annotations

import argparse
import time

import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.coma import COMA, COMAConfig
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.core.nn import StackedLinear
from mira_marl.envs import make_vec_env


def true_action_values(
    env_name: str, states: int, rollouts: int, horizon: int, gamma: float, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Probe states ``[B, S]`` from random play and Monte-Carlo ``Q^pi(s, a_0) [B, A]``."""
    g = torch.Generator().manual_seed(seed)
    base = make_vec_env(env_name, states, seed=seed, continuous_actions=False)
    base.reset(seed=seed)
    n, a = base.num_agents, base.action_dim
    # Each probe state is the world after a uniformly drawn number of random steps.
    stop_at = torch.randint(0, base.max_cycles - 1, (states,), generator=g)
    pos, vel = base.pos.clone(), base.vel.clone()
    for t in range(base.max_cycles - 1):
        here = stop_at == t
        pos[here], vel[here] = base.pos[here], base.vel[here]
        base.step(torch.randint(0, a, (states, n), generator=g))
    _, probe_state = base.set_world(pos, vel)

    # No time limit while rolling out: the critic bootstraps through truncation, so it
    # estimates the infinite-horizon value; ``horizon`` steps cover all but gamma^horizon.
    copies = a * rollouts
    env = make_vec_env(
        env_name, states * copies, seed=seed + 1, continuous_actions=False, max_cycles=10**9
    )
    env.set_world(pos.repeat_interleave(copies, 0), vel.repeat_interleave(copies, 0))
    first = torch.arange(a).repeat_interleave(rollouts).repeat(states)
    ret = torch.zeros(states * copies)
    for k in range(horizon):
        act = torch.randint(0, a, (states * copies, n), generator=g)
        if k == 0:
            act[:, 0] = first
        ret += gamma**k * env.step(act).reward.sum(-1)
    return probe_state, ret.view(states, a, rollouts).mean(-1)


@torch.no_grad()
def critic_advantages(
    algo: COMA, state: torch.Tensor, draws: int, g: torch.Generator
) -> torch.Tensor:
    """Agent 0's critic values ``[B, A]``, averaged over random draws of the others' actions."""
    n, a, b = algo.spec.num_agents, algo.spec.action_dim, state.shape[0]
    q = torch.zeros(b, a)
    for _ in range(draws):
        others = torch.randint(0, a, (b, n), generator=g)
        q += algo.critic(algo.critic_input(state, others)).view(n, b, a)[0]
    return q / draws


def compare(q_critic: torch.Tensor, q_true: torch.Tensor) -> dict[str, float]:
    adv_c = q_critic - q_critic.mean(1, keepdim=True)
    adv_t = q_true - q_true.mean(1, keepdim=True)
    spread = adv_t.amax(1) - adv_t.amin(1)
    top = spread >= spread.quantile(0.75)  # where the own action matters most

    def corr(x: torch.Tensor, y: torch.Tensor) -> float:
        return float(torch.corrcoef(torch.stack((x.flatten(), y.flatten())))[0, 1])

    return {
        "corr": corr(adv_c, adv_t),
        "corr_top": corr(adv_c[top], adv_t[top]),
        "best_top": float((q_critic.argmax(1) == q_true.argmax(1))[top].float().mean()),
        "adv_std": float(adv_c.std()),
        "true_std": float(adv_t.std()),
    }


def main(argv: list[str] | None = None) -> dict[str, list[dict[str, float]]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="predator_prey")
    p.add_argument("--episodes", type=int, default=5000, help="random-policy data, in episodes")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--states", type=int, default=512, help="probe states")
    p.add_argument("--rollouts", type=int, default=128, help="MC rollouts per state and action")
    p.add_argument("--horizon", type=int, default=60, help="MC rollout length")
    p.add_argument("--report-every", type=int, default=1000, help="episodes")
    p.add_argument("--modes", nargs="+", default=["rollout", "replay"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    cfg0 = COMAConfig()
    t0 = time.monotonic()
    state, q_true = true_action_values(
        args.env, args.states, args.rollouts, args.horizon, cfg0.gamma, args.seed + 100
    )
    print(
        f"ground truth: {args.states} states x {q_true.shape[1]} actions x {args.rollouts} "
        f"rollouts in {time.monotonic() - t0:.0f} s; true advantage std "
        f"{float((q_true - q_true.mean(1, keepdim=True)).std()):.3f}"
    )

    env = make_vec_env(args.env, args.num_envs, seed=args.seed, continuous_actions=False)
    spec = EnvSpec.from_env(env)
    results: dict[str, list[dict[str, float]]] = {}
    for mode in args.modes:
        # The mode's own defaults (rollout length, critic steps), as `mira train` would use.
        cfg = (
            COMAConfig(critic_data="rollout", rollout_steps=5)
            if mode == "rollout"
            else COMAConfig(critic_data="replay")
        )
        torch.manual_seed(args.seed)
        algo = COMA(spec, cfg)
        # A uniform actor: the critic's targets then evaluate the policy the data came from.
        last = algo.actor.layers[-1]
        assert isinstance(last, StackedLinear)
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)
        steps = args.episodes * env.max_cycles // args.num_envs
        buf = ReplayBuffer.for_env(env, steps * args.num_envs, seed=args.seed)
        obs, st = env.reset(seed=args.seed)
        g = torch.Generator().manual_seed(args.seed + 1)
        rows, t0 = [], time.monotonic()
        for t in range(1, steps + 1):
            act = torch.randint(0, env.action_dim, (args.num_envs, env.num_agents), generator=g)
            out = env.step(act)
            buf.add_step(obs, st, act, out)
            obs, st = out.obs, out.state
            if t % cfg.rollout_steps == 0:
                if mode == "rollout":
                    algo.rollout_critic_passes(buf.latest(cfg.rollout_steps))
                else:
                    for b in buf.sample(cfg.critic_batches * cfg.batch_size).chunks(
                        cfg.critic_batches
                    ):
                        algo.replay_critic_step(b)
            episodes = t * args.num_envs // env.max_cycles
            if (t * args.num_envs) % (args.report_every * env.max_cycles) < args.num_envs:
                row = compare(critic_advantages(algo, state, 32, g), q_true)
                row["episodes"] = episodes
                rows.append(row)
                print(
                    f"{mode:8s} {episodes:6d} episodes: adv corr {row['corr']:+.3f}, "
                    f"top-quarter corr {row['corr_top']:+.3f}, best action there "
                    f"{row['best_top']:.2f}, adv std {row['adv_std']:.3f} "
                    f"(true {row['true_std']:.3f})  [{time.monotonic() - t0:.0f} s]",
                    flush=True,
                )
        results[mode] = rows
    return results


if __name__ == "__main__":
    main()
