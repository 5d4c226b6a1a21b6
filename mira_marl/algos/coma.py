"""COMA (Foerster et al. 2018): counterfactual multi-agent policy gradients.

On-policy actor-critic with decentralised softmax actors pi_i(a_i | o_i) (MLPs, stacked;
the original used GRUs) and a centralised critic per agent, Q_i(s, a_-i, .), that
outputs a value for every action of agent i given the state and the others' actions.
The actor's advantage is the counterfactual one,
A_i(s, a) = Q_i(s, (a_-i, a_i)) - sum_a' pi_i(a' | o_i) Q_i(s, (a_-i, a')),
computed on every new rollout of ``rollout_steps`` vector steps, which the actors then
use once. The critic evaluates Q^pi of the current policies in one of two ways
(``critic_data``): from minibatches of the run's replay buffer with one-step
expected-SARSA targets (the default), or, as in the original, by TD(lambda) regression
on each rollout alone. Discrete actions.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from mira_marl.algos.base import Algorithm, Capabilities, EnvSpec, linear_schedule
from mira_marl.algos.registry import config_group, register
from mira_marl.core.buffers import Batch
from mira_marl.core.nn import StackedMLP, polyak_update
from mira_marl.core.validation import (
    check_choice,
    check_interval,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)


@dataclass
class COMAConfig:
    """COMA hyperparameters (shared ones: the paper's Table 1; the rest: Foerster et al.)."""

    lr_actor: float = 1e-3
    """Actor learning rate."""
    lr_critic: float = 1e-3
    """Critic learning rate."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Target-critic Polyak rate, applied after every critic step (``replay``) or after each
    rollout's passes (``rollout``)."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of actors and critics."""
    rollout_steps: int = 2
    """Vector steps per on-policy rollout, i.e. per actor update. Short rollouts mean more
    actor updates from the same data: with the replay critic (entropy 0.01, seed 0), 2 reached
    CR 83 on predator_prey where 5 reached 41 and 1 reached 22."""
    critic_data: Literal["replay", "rollout"] = "replay"
    """What the critic learns from. ``replay``: ``critic_batches`` minibatches of
    ``batch_size`` transitions from the run's replay buffer (``--schedule.buffer_size``)
    per rollout, against one-step expected-SARSA targets ``r + gamma sum_a' pi(a'|o') Q'(s', a'_-i, a')``
    under the current policies, so the critic still evaluates Q^pi of the policy being
    improved. ``rollout``: the original's TD(``td_lambda``) regression on each rollout alone,
    ``critic_epochs`` passes. On predator_prey the rollout critic never resolved the effect of
    an agent's own action (docs/baselines.md), so COMA stayed at the random policy."""
    batch_size: int = 128
    """Critic minibatch size with ``critic_data=replay`` (Table 1's b)."""
    critic_batches: int = 4
    """Critic gradient steps per rollout with ``critic_data=replay`` (4 minibatches of 128
    per 16 new transitions: each transition is replayed about 32 times over a run)."""
    td_lambda: float = 0.8
    """lambda of the TD(lambda) targets with ``critic_data=rollout`` (the original's 0.8)."""
    critic_epochs: int = 10
    """Critic passes over each rollout with ``critic_data=rollout`` (the original setting
    that worked best at this budget was ``--coma.rollout-steps 5 --coma.critic-epochs 10``)."""
    entropy_coef: float = 0.05
    """Weight of the policy-entropy bonus (predator_prey, with the actor warm-up, CR at
    0.01 / 0.05 / 0.1: seed 1 77 / 138 / 119, seed 3 62 / 112 / 141)."""
    epsilon_start: float = 0.5
    """Exploration floor: the policy mixes in this much uniform probability at first ..."""
    epsilon_end: float = 0.02
    """... annealed linearly to this (the original's 0.5 -> 0.02) ..."""
    epsilon_steps: int = 18_750
    """... over this many env steps (750 episodes of 25 steps, as in the original)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip (0 disables)."""
    actor_warmup_steps: int = 25_000
    """Env steps (summed over envs) before the first actor update. Until then only the critic
    learns, from the replay, and the actors keep their initial near-uniform policies, so the
    first policy-gradient steps follow a critic that already tells actions apart. Without
    it the policies turned near-deterministic within ~800 episodes on predator_prey, before
    the critic knew anything (CR without / with 25,000: seed 1 39 / 138; 12,500 and 50,000
    did about as well as 25,000)."""

    def validate(self, where: str = "coma.") -> None:
        check_positive(self, where, "lr_actor", "lr_critic")
        check_interval(self, where, ["gamma", "td_lambda"], 0, 1)
        check_interval(self, where, ["tau"], 0, 1, low_open=True)
        check_widths(self, where)
        check_ints(
            self,
            where,
            {
                "rollout_steps": 1,
                "critic_epochs": 1,
                "critic_batches": 1,
                "actor_warmup_steps": 0,
                "batch_size": 1,
                "epsilon_steps": 1,
            },
        )
        check_choice(self, where, "critic_data", ("replay", "rollout"))
        check_interval(self, where, ["epsilon_start", "epsilon_end"], 0, 1)
        check_nonnegative(self, where, "entropy_coef", "max_grad_norm")


config_group("coma", COMAConfig, "COMA hyperparameters.")


def counterfactual_advantage(
    q_all: torch.Tensor, pi: torch.Tensor, action: torch.Tensor
) -> torch.Tensor:
    """COMA's advantage: ``Q(s, a) - sum_a' pi(a') Q(s, (a_-i, a'))``.

    ``q_all [..., A]`` are agent i's critic values for each of its actions (others fixed),
    ``pi [..., A]`` its policy, ``action [...]`` the action it took.
    """
    q_taken = q_all.gather(-1, action[..., None]).squeeze(-1)
    return q_taken - (pi * q_all).sum(-1)


def lambda_returns(
    reward: torch.Tensor,
    next_value: torch.Tensor,
    boundary_value: torch.Tensor,
    boundary: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """TD(lambda) returns over a time-major rollout, ``[T, ...]`` tensors.

    ``next_value[t]``: the target value of the step taken at t+1 (used where t+1 continues
    the episode inside the rollout); ``boundary_value[t]``: the value of the state after t
    where the rollout or the episode stops there (0 for a terminal state);
    ``boundary[t]``: 1 where it stops. G_t = r_t + gamma ((1 - lam) next_value_t + lam G_{t+1}),
    and G_t = r_t + gamma boundary_value_t at a boundary.
    """
    out = torch.empty_like(reward)
    g = boundary_value[-1]
    for t in range(reward.shape[0] - 1, -1, -1):
        cont = reward[t] + gamma * ((1 - lam) * next_value[t] + lam * g)
        g = torch.where(boundary[t] > 0, reward[t] + gamma * boundary_value[t], cont)
        out[t] = g
    return out


def expected_sarsa_target(
    team_reward: torch.Tensor,
    terminated: torch.Tensor,
    pi_next: torch.Tensor,
    q_next: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """One-step target of Q^pi per agent, ``r + gamma sum_a' pi_i(a'|o'_i) Q'_i(s', a'_-i, a')``.

    ``team_reward, terminated [B]``; ``pi_next, q_next [N, B, A]`` (the others' next actions
    inside ``q_next`` drawn from their current policies). Expected over the agent's own next
    action, so transitions from older policies still evaluate the current one. ``[N, B]``.
    """
    v_next = (pi_next * q_next).sum(-1)
    # [..., 1, B] against [..., N, B]: a leading seed dimension broadcasts with the agents'.
    return team_reward.unsqueeze(-2) + gamma * (1.0 - terminated).unsqueeze(-2) * v_next


class COMA(Algorithm):
    name: ClassVar[str] = "coma"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=False, discrete_actions=True, off_policy=False, seed_batch=True
    )
    config_cls: ClassVar[type] = COMAConfig

    other_index: torch.Tensor
    explore_steps: torch.Tensor

    def __init__(
        self,
        spec: EnvSpec,
        cfg: COMAConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        super().__init__(spec, cfg)
        n, a = spec.num_agents, spec.action_dim
        # seeds > 0: seed-batched (``Algorithm.seeds``), inputs and outputs with a leading [S].
        self.seeds = seeds
        stack = max(seeds, 1)
        self.actor = StackedMLP(stack * n, spec.obs_dim, cfg.hidden, a)
        # Critic i: state and the other agents' one-hot actions -> a value per own action.
        self.critic = StackedMLP(stack * n, spec.state_dim + (n - 1) * a, cfg.hidden, a)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.register_buffer(
            "other_index",
            torch.tensor(
                [[j for j in range(n) if j != i] for i in range(n)], dtype=torch.long
            ).reshape(n, n - 1),
        )
        self.register_buffer("explore_steps", torch.zeros((), dtype=torch.long))
        self.to(device)
        self.actor_opt = self.adam(self.actor.parameters(), cfg.lr_actor)
        self.critic_opt = self.adam(self.critic.parameters(), cfg.lr_critic)
        # The losses are pure tensor code (sampling and epsilon stay outside, epsilon as a
        # tensor so its schedule does not recompile), so compile=True hands them to
        # torch.compile(fullgraph=True); the rollout critic's TD(lambda) stays eager.
        self._replay_loss_fn, self._actor_loss_fn = self._replay_critic_loss, self._actor_loss
        if compile:
            self._replay_loss_fn = torch.compile(self._replay_critic_loss, fullgraph=True)
            self._actor_loss_fn = torch.compile(self._actor_loss, fullgraph=True)

    @property
    def rollout_length(self) -> int:
        return self.cfg.rollout_steps

    @property
    def replay_batches(self) -> int:
        return self.cfg.critic_batches if self.cfg.critic_data == "replay" else 0

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt}

    def epsilon(self) -> float:
        c = self.cfg
        return linear_schedule(
            float(self.explore_steps), c.epsilon_start, c.epsilon_end, c.epsilon_steps
        )

    def policy(self, obs: torch.Tensor, epsilon: float | torch.Tensor) -> torch.Tensor:
        """``obs [..., N, D]`` -> action probabilities ``[N, ..., A]`` with the epsilon floor
        (seed-batched: ``[S, ..., N, D]`` -> ``[S, N, ..., A]``)."""
        lead = 1 if self.seeds else 0
        o = obs.movedim(-2, lead)  # [(S,) N, ..., D]
        flat = o.reshape(*o.shape[: lead + 1], -1, o.shape[-1])  # [(S,) N, M, D]
        logits = self.actor(flat).view(*o.shape[:-1], -1)
        return (1 - epsilon) * F.softmax(logits, dim=-1) + epsilon / self.spec.action_dim

    def _sample(self, probs: torch.Tensor) -> torch.Tensor:
        """A draw of each row of ``probs [..., A]``: the global generator for an ordinary
        run; seed-batched, inverse-CDF draws from each seed's own generator."""
        if not self.seeds:
            return torch.distributions.Categorical(probs=probs).sample()
        return self.seed_categorical(probs)

    def critic_input(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``state [..., S]``, ``action [..., N]`` -> ``[N, prod(...), S + (N-1) A]``
        (seed-batched: a leading ``[S]`` in and out)."""
        n, a = self.spec.num_agents, self.spec.action_dim
        onehot = F.one_hot(action, a).float()  # [..., N, A]
        others = onehot[..., self.other_index, :].flatten(-2)  # [..., N, (N-1) A]
        x = torch.cat((state.unsqueeze(-2).expand(*state.shape[:-1], n, -1), others), dim=-1)
        if self.seeds:
            return x.movedim(-2, 1).reshape(x.shape[0], n, -1, x.shape[-1])
        return x.movedim(-2, 0).reshape(n, -1, x.shape[-1])

    def _values(self, net: nn.Module, x: torch.Tensor, *rows: int) -> torch.Tensor:
        """``net(x)`` as ``[(S,) N, *rows, A]``."""
        lead = x.shape[:-2]  # (N,) or (S, N)
        return net(x).view(*lead, *rows, self.spec.action_dim)

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        pi = self.policy(obs, 0.0 if deterministic else self.epsilon())  # [(S,) N, E, A]
        if deterministic:
            return pi.argmax(-1).transpose(-2, -1)
        self.explore_steps += obs.shape[-3]  # env steps (each seed's, in lockstep)
        return self._sample(pi).transpose(-2, -1)

    def update(
        self, batch: Batch, windows: Batch | None = None, replay: list[Batch] | None = None
    ) -> dict[str, torch.Tensor]:
        """Critic steps, then one actor step on ``batch``, the rollout ``[T, E]``.

        ``replay``: with ``critic_data=replay`` the runner's ``replay_batches`` minibatches
        of ``[B]`` transitions drawn uniformly from the whole replay buffer.
        """
        cfg = self.cfg
        n = self.spec.num_agents
        action_n = batch.action.movedim(-1, 1 if self.seeds else 0)  # [(S,) N, T, E]
        x = self.critic_input(batch.state, batch.action)
        if cfg.critic_data == "replay":
            if not replay:
                raise ValueError("coma.critic_data='replay' needs replay minibatches; got none")
            for minibatch in replay:
                critic_loss = self.replay_critic_step(minibatch)
        else:
            critic_loss = self.rollout_critic_passes(batch, x)

        # Actors: counterfactual advantage from the updated critic.
        eps = torch.tensor(self.epsilon(), device=x.device)
        actor_loss, adv, entropy = self._actor_loss_fn(batch.obs, x, action_n, eps)
        # Before actor_warmup_steps only the critic learns (the loss is still logged).
        if int(self.explore_steps) >= cfg.actor_warmup_steps:
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.sum().backward()  # seed-batched: [S] losses, each seed's own gradient
            self._clip(self.actor.parameters())
            self.actor_opt.step()
        if self.seeds:  # each seed's own statistics, [S]
            s = self.seeds
            adv_std, ent, eps = (
                adv.reshape(s, -1).std(-1),
                entropy.reshape(s, -1).mean(-1),
                eps.expand(s),
            )
        else:
            adv_std, ent = adv.std(), entropy.mean()
        return {
            "losses/critic": critic_loss.detach() / n,
            "losses/actor": actor_loss.detach() / n,
            "charts/advantage_std": adv_std,
            "charts/entropy": ent,
            "charts/epsilon": eps,
        }

    def _actor_loss(
        self, obs: torch.Tensor, x: torch.Tensor, action_n: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Counterfactual policy gradient with an entropy bonus on a rollout: ``obs
        [T, E, N, D]``, critic inputs ``x``, actions ``action_n [N, T, E]``. Returns the loss,
        the advantages and the entropies (``[N, T, E]``, detached)."""
        t_len, e = action_n.shape[-2:]
        with torch.no_grad():
            q_all = self._values(self.critic, x, t_len, e)  # [(S,) N, T, E, A]
        pi = self.policy(obs, eps)  # [(S,) N, T, E, A]
        adv = counterfactual_advantage(q_all, pi.detach(), action_n)  # [(S,) N, T, E]
        log_pi = torch.log(pi.gather(-1, action_n[..., None]).squeeze(-1) + 1e-10)
        entropy = -(pi * torch.log(pi + 1e-10)).sum(-1)
        per_agent = -(log_pi * adv).mean((-2, -1)) - self.cfg.entropy_coef * entropy.mean((-2, -1))
        return per_agent.sum(-1), adv, entropy.detach()  # loss: [S] seed-batched

    def replay_critic_step(self, b: Batch) -> torch.Tensor:
        """One gradient step of every critic on ``[B]`` replayed transitions."""
        with torch.no_grad():
            pi_next = self.policy(b.next_obs, self.epsilon())  # [(S,) N, B, A]
            a_next = self._sample(pi_next).transpose(-2, -1)  # [(S,) B, N]
        loss = self._replay_loss_fn(
            b.state, b.action, b.reward, b.next_state, b.terminated, pi_next, a_next
        )
        self.critic_opt.zero_grad(set_to_none=True)
        loss.sum().backward()  # seed-batched: [S] losses
        self._clip(self.critic.parameters())
        self.critic_opt.step()
        polyak_update(self.critic_target, self.critic, self.cfg.tau)
        return loss.detach()

    def _replay_critic_loss(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_state: torch.Tensor,
        terminated: torch.Tensor,
        pi_next: torch.Tensor,
        a_next: torch.Tensor,
    ) -> torch.Tensor:
        """Squared error of the taken actions' values against the expected-SARSA targets,
        summed over agents. ``[B]`` transitions; ``pi_next [N, B, A]``, ``a_next [B, N]``:
        the current policies at the next observations and a draw from them."""
        size = reward.shape[-2]
        with torch.no_grad():
            q_next = self._values(self.critic_target, self.critic_input(next_state, a_next), size)
            y = expected_sarsa_target(
                reward.sum(-1), terminated, pi_next, q_next, self.cfg.gamma
            )  # [(S,) N, B]
        q = self._values(self.critic, self.critic_input(state, action), size)
        q_taken = q.gather(-1, action.transpose(-2, -1)[..., None]).squeeze(-1)  # [(S,) N, B]
        return ((q_taken - y) ** 2).mean(-1).sum(-1)

    def rollout_critic_passes(self, batch: Batch, x: torch.Tensor | None = None) -> torch.Tensor:
        """The original's critic: ``critic_epochs`` passes of TD(lambda) regression on the
        rollout ``[T, E]`` (``x``: its critic inputs, when already built). Seed-batched:
        ``[S, T, E]`` and a loss per seed, ``[S]``."""
        cfg = self.cfg
        if x is None:
            x = self.critic_input(batch.state, batch.action)
        lead = (self.seeds,) if self.seeds else ()
        t_len, e = batch.action.shape[-3:-1]
        n = self.spec.num_agents
        team_r = batch.reward.sum(-1)  # [(S,) T, E]
        action_n = batch.action.movedim(-1, len(lead))  # [(S,) N, T, E]
        time = len(lead) + 1  # the time dim of [(S,) N, T, E]
        # Inside the rollout, the value of the next step is Q'(s_{t+1}, a_{t+1}); where the
        # episode or the rollout stops it is the policy's expectation at the reached state,
        # with the others' next actions sampled from their policies (0 after a terminal state).
        with torch.no_grad():
            q_t_all = self._values(self.critic_target, x, t_len, e)  # [(S,) N, T, E, A]
            q_t_taken = q_t_all.gather(-1, action_n[..., None]).squeeze(-1)  # [(S,) N, T, E]
            next_value = torch.cat(
                (q_t_taken[..., 1:, :], torch.zeros_like(q_t_taken[..., :1, :])), dim=-2
            )
            pi_next = self.policy(batch.next_obs, self.epsilon())  # [(S,) N, T, E, A]
            a_next = self._sample(pi_next).movedim(len(lead), -1)  # [(S,) T, E, N]
            q_next_all = self._values(
                self.critic_target, self.critic_input(batch.next_state, a_next), t_len, e
            )
            v_boundary = (pi_next * q_next_all).sum(-1) * (1.0 - batch.terminated).unsqueeze(
                len(lead)
            )  # [(S,) N, T, E]
            stop = ((batch.terminated + batch.truncated) > 0).float()  # [(S,) T, E]
            stop[..., -1, :] = 1.0  # the rollout ends here

            def time_major(v: torch.Tensor) -> torch.Tensor:  # [(S,) N, T, E] -> [T, ...]
                return v.movedim(time, 0)

            per_agent = (*lead, n, t_len, e)
            targets = lambda_returns(
                time_major(team_r.unsqueeze(len(lead)).expand(per_agent)),
                time_major(next_value),
                time_major(v_boundary),
                time_major(stop.unsqueeze(len(lead)).expand(per_agent)),
                cfg.gamma,
                cfg.td_lambda,
            ).movedim(0, time)  # [(S,) N, T, E]
        for _ in range(cfg.critic_epochs):
            q_all = self._values(self.critic, x, t_len, e)
            q_taken = q_all.gather(-1, action_n[..., None]).squeeze(-1)
            loss = ((q_taken - targets) ** 2).mean((-2, -1)).sum(-1)  # scalar ([S])
            self.critic_opt.zero_grad(set_to_none=True)
            loss.sum().backward()  # seed-batched: each seed's own gradient
            self._clip(self.critic.parameters())
            self.critic_opt.step()
        polyak_update(self.critic_target, self.critic, cfg.tau)
        return loss.detach()


register(
    "coma",
    COMA,
    group="coma",
    summary="counterfactual multi-agent policy gradients (Foerster et al. 2018)",
)
