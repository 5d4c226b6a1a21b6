"""MAAC (Iqbal and Sha 2019): actor-attention-critic, soft actor-critic for discrete actions.

Each agent's critic Q_i(o, a) = f_i(s_i, x_i) combines an embedding s_i = g_i(o_i) of its
own observation with x_i, an attention-weighted sum over the *other* agents'
(observation, action) embeddings e_j = h_j(o_j, a_j): x_i = sum_{j != i} alpha_ij v_j with
alpha_ij = softmax_j((W_k e_j)^T (W_q s_i) / sqrt(d)) and v_j = LeakyReLU(V e_j), for each
of 4 heads (Table 1); the attention maps W_q, W_k, V are shared by all agents. f_i outputs
a value for every action of agent i. Policies are softmax actors trained with MAAC's
multi-agent advantage Q_i(o, a) - sum_a' pi_i(a' | o_i) Q_i(o, (a', a_-i)) and a fixed
temperature; critics regress on soft targets. Agents are stacked, and seed-batched runs
(``seeds`` > 0) stack seeds outside them.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mira_marl.algos.base import Algorithm, Capabilities, EnvSpec
from mira_marl.algos.registry import config_group, register
from mira_marl.core.buffers import Batch
from mira_marl.core.nn import StackedLinear, StackedMLP, polyak_update
from mira_marl.core.validation import (
    check_discount_and_polyak,
    check_ints,
    check_nonnegative,
    check_positive,
)


@dataclass
class MAACConfig:
    """MAAC hyperparameters (shared ones: the paper's Table 1; the rest: Iqbal and Sha)."""

    lr_actor: float = 1e-3
    """Actor learning rate."""
    lr_critic: float = 1e-3
    """Critic learning rate."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Target-network Polyak rate."""
    hidden: int = 128
    """Width of the embeddings, the attention and the hidden layers."""
    heads: int = 4
    """Attention heads (Table 1)."""
    batch_size: int = 128
    """Transitions per gradient update."""
    alpha: float = 0.01
    """Fixed entropy temperature (the original's reward scale of 100)."""
    attention_reg: float = 1e-3
    """Penalty on squared attention logits (the original's 1e-3)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip (0 disables)."""

    def validate(self, where: str = "maac.") -> None:
        check_positive(self, where, "lr_actor", "lr_critic")
        check_discount_and_polyak(self, where)
        check_ints(self, where, {"hidden": 1, "heads": 1, "batch_size": 1})
        if self.hidden % self.heads:
            raise ValueError(
                f"{where}hidden must be a multiple of {where}heads, got {self.hidden} and {self.heads}"
            )
        check_nonnegative(self, where, "alpha", "attention_reg", "max_grad_norm")


config_group("maac", MAACConfig, "MAAC hyperparameters.")


class SeedLinear(nn.Module):
    """``S`` independent ``nn.Linear`` maps, one per seed: ``[S, ..., in] -> [S, ..., out]``.
    Weights keep ``nn.Linear``'s layout per seed (``weight [S, out, in]``, ``bias [S,
    out]``), so a seed's slice is an ordinary run's parameter."""

    def __init__(self, seeds: int, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__()
        layers = [nn.Linear(in_features, out_features, bias=bias) for _ in range(seeds)]
        self.weight = nn.Parameter(torch.stack([m.weight.detach() for m in layers]))
        self.bias = nn.Parameter(torch.stack([m.bias.detach() for m in layers])) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s, rows = x.shape[0], x.shape[1:-1]
        flat = x.reshape(s, -1, x.shape[-1])  # [S, M, in]
        y = torch.bmm(flat, self.weight.transpose(1, 2))  # [S, M, out]
        if self.bias is not None:
            y = y + self.bias[:, None]
        return y.view(s, *rows, -1)


class AttentionCritic(nn.Module):
    """``Q_i(o, a)`` for all agents at once: ``obs [..., B, N, D]``, one-hot ``act [..., B,
    N, A]`` -> ``[..., N, B, A]``. ``seeds`` > 0: one critic per seed, inputs and outputs
    with a leading ``[S]`` (the shared attention maps become one per seed)."""

    query: SeedLinear | nn.Linear
    key: SeedLinear | nn.Linear
    value: SeedLinear | nn.Linear
    not_self: torch.Tensor

    def __init__(
        self,
        num_agents: int,
        obs_dim: int,
        action_dim: int,
        hidden: int,
        heads: int,
        seeds: int = 0,
    ) -> None:
        super().__init__()
        self.n, self.heads, self.d = num_agents, heads, hidden // heads
        self.seeds, stack = seeds, max(seeds, 1)
        self.state_enc = StackedLinear(stack * num_agents, obs_dim, hidden)  # s_i = g_i(o_i)
        self.sa_enc = StackedLinear(
            stack * num_agents, obs_dim + action_dim, hidden
        )  # e_j = h_j(o_j, a_j)
        # Shared across agents, one block of d columns per head.
        if seeds:
            self.query = SeedLinear(seeds, hidden, hidden, bias=False)
            self.key = SeedLinear(seeds, hidden, hidden, bias=False)
            self.value = SeedLinear(seeds, hidden, hidden)
        else:
            self.query = nn.Linear(hidden, hidden, bias=False)
            self.key = nn.Linear(hidden, hidden, bias=False)
            self.value = nn.Linear(hidden, hidden)
        self.head = StackedMLP(stack * num_agents, 2 * hidden, (hidden,), action_dim)
        self.register_buffer("not_self", ~torch.eye(num_agents, dtype=torch.bool))

    def _per_agent(self, layer: StackedLinear, x: torch.Tensor) -> torch.Tensor:
        """A stacked per-agent layer on ``x [..., N, B, in]`` (seeds folded into its groups)."""
        lead = x.shape[:-2]
        return layer(x.reshape(-1, *x.shape[-2:])).view(*lead, x.shape[-2], -1)

    def attention(
        self, obs: torch.Tensor, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (s [..., N, B, hidden], x [..., N, B, hidden], attention logits [..., B,
        heads, N, N])."""
        o = obs.transpose(-3, -2)  # [..., N, B, D]
        s = F.leaky_relu(self._per_agent(self.state_enc, o))
        e = F.leaky_relu(
            self._per_agent(self.sa_enc, torch.cat((o, act.transpose(-3, -2)), dim=-1))
        )  # [..., N, B, hidden]
        n, b = e.shape[-3], e.shape[-2]
        lead = e.shape[:-3]
        q = self.query(s).view(*lead, n, b, self.heads, self.d)
        k = self.key(e).view(*lead, n, b, self.heads, self.d)
        v = F.leaky_relu(self.value(e)).view(*lead, n, b, self.heads, self.d)
        # [..., B, heads, N_i, N_j]
        logits = torch.einsum("...ibhd,...jbhd->...bhij", q, k) / math.sqrt(self.d)
        # An agent attends only to the others: its own encoding gets no weight.
        weights = torch.softmax(logits.masked_fill(~self.not_self, float("-inf")), dim=-1)
        x = torch.einsum("...bhij,...jbhd->...ibhd", weights, v).reshape(*lead, n, b, -1)
        return s, x, logits.masked_fill(~self.not_self, 0.0)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All-action values ``[..., N, B, A]`` and the attention logits (for the regulariser)."""
        s, x, logits = self.attention(obs, act)
        return self.head(torch.cat((s, x), dim=-1)), logits


class MAAC(Algorithm):
    name: ClassVar[str] = "maac"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=False, discrete_actions=True, seed_batch=True
    )
    config_cls: ClassVar[type] = MAACConfig

    def __init__(
        self,
        spec: EnvSpec,
        cfg: MAACConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        if spec.num_agents < 2:
            raise ValueError("maac's attention critic needs at least two learning agents")
        super().__init__(spec, cfg)
        n, a = spec.num_agents, spec.action_dim
        # seeds > 0: seed-batched (``Algorithm.seeds``), inputs and outputs with a leading [S].
        self.seeds = seeds
        stack = max(seeds, 1)
        self.actor = StackedMLP(stack * n, spec.obs_dim, (cfg.hidden, cfg.hidden), a)
        self.critic = AttentionCritic(n, spec.obs_dim, a, cfg.hidden, cfg.heads, seeds=seeds)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.to(device)
        self.actor_opt = self.adam(self.actor.parameters(), cfg.lr_actor)
        self.critic_opt = self.adam(self.critic.parameters(), cfg.lr_critic)
        # Sampling stays eager (outside the losses), so compile=True can hand both losses to
        # torch.compile(fullgraph=True); the actor's log-probs enter the compiled actor loss
        # as an input that carries its gradient back to the (eager) actor.
        self._critic_loss_fn, self._actor_loss_fn = self._critic_loss, self._actor_loss
        if compile:
            self._critic_loss_fn = torch.compile(self._critic_loss, fullgraph=True)
            self._actor_loss_fn = torch.compile(self._actor_loss, fullgraph=True)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt}

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs.transpose(-3, -2))  # [..., N, B, A]

    def _categorical(self, logits: torch.Tensor) -> torch.Tensor:
        """A sample of each row's softmax(``logits [..., A]``): the global generator for an
        ordinary run; seed-batched, inverse-CDF draws from each seed's own generator."""
        if not self.seeds:
            return torch.distributions.Categorical(logits=logits).sample()
        return self.seed_categorical(logits.softmax(-1))

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        logits = self.logits(obs)
        if deterministic:
            return logits.argmax(-1).transpose(-2, -1)
        return self._categorical(logits).transpose(-2, -1)

    def _sample(
        self, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sampled actions ``[..., N, B]``, their one-hot ``[..., B, N, A]``, log-probs
        ``[..., N, B, A]``, probs."""
        logp = F.log_softmax(self.logits(obs), dim=-1)
        a = self._categorical(logp)
        return a, F.one_hot(a, self.spec.action_dim).float().transpose(-3, -2), logp, logp.exp()

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        n = self.spec.num_agents
        with torch.no_grad():
            a2, a2_hot, logp2, _ = self._sample(batch.next_obs)
        critic_loss, q_mean = self._critic_loss_fn(
            batch.obs,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.terminated,
            a2,
            a2_hot,
            logp2,
        )
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()  # seed-batched: [S] losses, each seed's own gradient
        self._clip(self.critic.parameters())
        self.critic_opt.step()

        # Actors: every agent samples from its current policy; agent i's advantage marginalises
        # its own action under pi_i with the others' sampled actions fixed.
        a_new, a_hot, logp, probs = self._sample(batch.obs)
        actor_loss, entropy = self._actor_loss_fn(batch.obs, a_new, a_hot, logp, probs)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.sum().backward()
        self._clip(self.actor.parameters())
        self.actor_opt.step()
        polyak_update(self.critic_target, self.critic, self.cfg.tau)
        return {
            "losses/critic": critic_loss.detach() / n,
            "losses/actor": actor_loss.detach() / n,
            "charts/q": q_mean,
            "charts/entropy": entropy,
        }

    def _mean(self, x: torch.Tensor, dims: int) -> torch.Tensor:
        """The mean over the last ``dims`` dimensions: ``[S]`` seed-batched, else a scalar
        (the ordinary run's own reduction, so that its numbers stay bit for bit)."""
        return x.flatten(-dims).mean(-1) if self.seeds else x.mean()

    def _critic_loss(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        a2: torch.Tensor,
        a2_hot: torch.Tensor,
        logp2: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Soft TD loss ``y_i = r_i + gamma (Q'_i(o', a') - alpha log pi_i(a'_i | o'_i))`` with
        ``a' ~ pi`` drawn outside (``a2 [..., N, B]``, one-hot ``[..., B, N, A]``, ``logp2
        [..., N, B, A]``), plus the attention-logit penalty. Returns it and the mean
        taken-action value (``[S]`` each when seed-batched)."""
        cfg = self.cfg
        with torch.no_grad():
            q_next, _ = self.critic_target(next_obs, a2_hot)
            q_next = q_next.gather(-1, a2[..., None]).squeeze(-1)  # [..., N, B]
            lp2 = logp2.gather(-1, a2[..., None]).squeeze(-1)
            y = reward.transpose(-2, -1) + cfg.gamma * (1.0 - terminated).unsqueeze(-2) * (
                q_next - cfg.alpha * lp2
            )
        act_hot = F.one_hot(action, self.spec.action_dim).float()  # [..., B, N, A]
        q_all, att_logits = self.critic(obs, act_hot)
        q = q_all.gather(-1, action.transpose(-2, -1)[..., None]).squeeze(-1)  # [..., N, B]
        loss = ((q - y) ** 2).mean(-1).sum(-1) + cfg.attention_reg * self._mean(att_logits**2, 4)
        return loss, self._mean(q.detach(), 2)

    def _actor_loss(
        self,
        obs: torch.Tensor,
        a_new: torch.Tensor,
        a_hot: torch.Tensor,
        logp: torch.Tensor,
        probs: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Soft policy gradient with the multi-agent advantage, for actions ``a_new [..., N,
        B]`` sampled from the current policies (log-probs ``logp [..., N, B, A]`` with their
        gradient). Returns it and the mean policy entropy (``[S]`` each when seed-batched)."""
        with torch.no_grad():
            q_all, _ = self.critic(obs, a_hot)  # [..., N, B, A]
            q_taken = q_all.gather(-1, a_new[..., None]).squeeze(-1)
            baseline = (probs.detach() * q_all).sum(-1)
        lp = logp.gather(-1, a_new[..., None]).squeeze(-1)  # [..., N, B]
        adv = q_taken - baseline
        loss = (lp * (self.cfg.alpha * lp.detach() - adv)).mean(-1).sum(-1)
        entropy = self._mean(-(probs * logp).sum(-1), 2)
        return loss, entropy.detach()


register("maac", MAAC, group="maac", summary="actor-attention-critic (Iqbal and Sha 2019)")
