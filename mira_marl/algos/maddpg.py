"""MADDPG (Lowe et al. 2017): deterministic decentralised actors, centralised critics.

Each agent i has an actor mu_i(o_i) and a critic Q_i(s, a_1..a_N) over the global state
and every agent's action, both with Polyak-averaged targets. Critics regress on
y_i = r_i + gamma Q'_i(s', mu'_1(o'_1), ..., mu'_N(o'_N)); actors ascend
Q_i(s, mu_i(o_i), a_-i) with the other agents' actions taken from the replay buffer, as
in the original. Box actions: tanh actors with Gaussian exploration noise. Discrete
actions: Gumbel-softmax relaxation of the actor's logits, as in the original release
(the critic sees the relaxed one-hot; the env gets its argmax). Agents are stacked.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mira_marl.algos.base import Algorithm, Capabilities, EnvSpec
from mira_marl.algos.compiled import (
    AdamSlots,
    Bound,
    CompiledUpdate,
    Descent,
    descend_,
    polyak_,
)
from mira_marl.algos.masac import CentralCritic, joint_actions, joint_with_own, own_first_index
from mira_marl.algos.registry import config_group, register
from mira_marl.core.buffers import Batch
from mira_marl.core.nn import PARAMS_MARKER, StackedMLP, params_marker, polyak_update
from mira_marl.core.validation import (
    check_discount_and_polyak,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)


@dataclass
class MADDPGConfig:
    """MADDPG hyperparameters (shared ones: the paper's Table 1; the rest: Lowe et al.'s release)."""

    lr_actor: float = 1e-3
    """Actor learning rate."""
    lr_critic: float = 1e-3
    """Critic learning rate."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Target-network Polyak rate."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of actors and critics."""
    batch_size: int = 128
    """Transitions per gradient update."""
    exploration_noise: float = 0.1
    """Box actions: std of the Gaussian noise added to the actor's tanh output (in [-1, 1] units)."""
    gumbel_temperature: float = 1.0
    """Discrete actions: temperature of the Gumbel-softmax relaxation."""
    action_reg: float = 1e-3
    """Weight of the squared pre-activation penalty on actor outputs (the original's 1e-3)."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip of actors and critics (the original's 0.5; 0 disables)."""

    def validate(self, where: str = "maddpg.") -> None:
        check_positive(self, where, "lr_actor", "lr_critic", "gumbel_temperature")
        check_discount_and_polyak(self, where)
        check_widths(self, where)
        check_ints(self, where, {"batch_size": 1})
        check_nonnegative(self, where, "exploration_noise", "action_reg", "max_grad_norm")


config_group("maddpg", MADDPGConfig, "MADDPG hyperparameters.")


class MADDPG(Algorithm):
    name: ClassVar[str] = "maddpg"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=True, seed_batch=True
    )
    config_cls: ClassVar[type] = MADDPGConfig

    perm: torch.Tensor
    scale: torch.Tensor  # Box actions only
    center: torch.Tensor

    def __init__(
        self,
        spec: EnvSpec,
        cfg: MADDPGConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        super().__init__(spec, cfg)
        self.discrete = not spec.continuous_actions
        n, a = spec.num_agents, spec.action_dim  # Discrete: a = number of choices (one-hot width)
        # seeds > 0: seed-batched (``Algorithm.seeds``), inputs and outputs with a leading [S].
        self.seeds = seeds
        stack = max(seeds, 1)
        self.actor = StackedMLP(stack * n, spec.obs_dim, cfg.hidden, a)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic = CentralCritic(n, spec.state_dim, a, cfg.hidden, twins=1, seeds=stack)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.register_buffer("perm", own_first_index(n))
        if not self.discrete:
            low, high = spec.action_box()
            self.register_buffer("scale", ((high - low) / 2)[:, None, :].clone())
            self.register_buffer("center", ((high + low) / 2)[:, None, :].clone())
        self.to(device)
        self.actor_opt = self.adam(self.actor.parameters(), cfg.lr_actor)
        self.critic_opt = self.adam(self.critic.parameters(), cfg.lr_critic)
        # compile: the whole update as one graph (``algos.compiled``); None: eager.
        self._whole: CompiledUpdate | None = None
        if compile:
            names = {id(p): n for n, p in self.named_parameters()}
            self._names = {
                k: [names[id(p)] for p in o.param_groups[0]["params"]]
                for k, o in self.optimizers().items()
            }
            self._slots = {k: AdamSlots(o) for k, o in self.optimizers().items()}
            # A plain dict: the bound losses hold this module, and must not join its tree.
            self._bound = {
                "critic": Bound(self, self._critic_loss),
                "actor": Bound(self, self._actor_loss),
            }
            self._whole = CompiledUpdate(self._whole_update)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt}

    # ----------------------------------------------------------------- policy
    def policy(
        self,
        net: nn.Module,
        obs_nb: torch.Tensor,
        explore: bool,
        gumbels: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs [..., N, B, D]`` -> (critic-space action ``[..., N, B, A]``, pre-activation).

        Box: ``center + scale * tanh(out)`` (plus clipped noise when exploring). Discrete:
        a Gumbel-softmax sample of the logits when exploring, else their softmax. Seed-
        batched, the noise comes from each seed's own generator. ``gumbels``: the
        Gumbel(0, 1) draws of an exploring Discrete policy, drawn beforehand (the compiled
        update's, ``_gumbels``); None: drawn here.
        """
        out = net(obs_nb)
        if self.discrete:
            if not explore:
                return F.softmax(out, dim=-1), out
            if gumbels is not None:  # F.gumbel_softmax's own formula
                return ((out + gumbels) / self.cfg.gumbel_temperature).softmax(-1), out
            if not self.seeds:
                return F.gumbel_softmax(out, tau=self.cfg.gumbel_temperature, hard=False), out
            # F.gumbel_softmax's own formula, with each seed's Gumbel(0, 1) draws.
            gumbels = self.seed_draw(
                out.shape,
                lambda size, g, dev: -torch.empty(size, device=dev).exponential_(generator=g).log(),
            )
            assert gumbels is not None  # seed-batched: never None
            return ((out + gumbels) / self.cfg.gumbel_temperature).softmax(-1), out
        y = torch.tanh(out)
        if explore and self.cfg.exploration_noise > 0:
            noise = self.seed_noise(y.shape) if self.seeds else torch.randn_like(y)
            y = (y + self.cfg.exploration_noise * noise).clamp(-1.0, 1.0)
        return self.center + self.scale * y, out

    def to_critic_space(self, actions: torch.Tensor) -> torch.Tensor:
        """Replayed actions ``[..., B, N(, A)]`` as the critic reads them (one-hot for Discrete)."""
        if self.discrete:
            return F.one_hot(actions.long(), self.spec.action_dim).to(torch.float32)
        return actions

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        a, out = self.policy(self.actor, obs.transpose(-3, -2), explore=not deterministic)
        if self.discrete:
            choice = out.argmax(-1) if deterministic else a.argmax(-1)  # [..., N, E]
            return choice.transpose(-2, -1)
        return a.transpose(-3, -2)

    # ------------------------------------------------------------------ update
    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        action = self.to_critic_space(batch.action)  # [B, N, A]
        if self._whole is not None:
            # The same steps as one compiled call; Discrete policies' Gumbel draws made
            # here, eagerly, in the eager update's order (target policy, then actor).
            g_next, g = self._gumbels(batch.next_obs), self._gumbels(batch.obs)
            p = next(self.parameters())
            return self._whole(
                batch.state,
                action,
                batch.reward,
                batch.next_obs,
                batch.next_state,
                batch.terminated,
                batch.obs,
                g_next,
                g,
                slots={k: s.tensors() for k, s in self._slots.items()},
                static=(*(tuple(s.hyper().values()) for s in self._slots.values()), p.device),
            )
        critic_loss, q_mean = self._critic_loss(
            batch.state, action, batch.reward, batch.next_obs, batch.next_state, batch.terminated
        )
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()  # seed-batched: [S] losses, each seed's own gradient
        self._clip(self.critic.parameters())
        self.critic_opt.step()

        actor_loss, reg = self._actor_loss(batch.obs, batch.state, action)
        self.actor_opt.zero_grad(set_to_none=True)
        # The critic's weight gradients from this loss would be discarded: skip them.
        actor_loss.sum().backward(inputs=list(self.actor.parameters()))
        self._clip(self.actor.parameters())
        self.actor_opt.step()

        polyak_update(self.critic_target, self.critic, self.cfg.tau)
        polyak_update(self.actor_target, self.actor, self.cfg.tau)
        n = self.spec.num_agents
        return {
            "losses/critic": critic_loss.detach() / n,
            "losses/actor": actor_loss.detach() / n,
            "charts/q": q_mean,
            "charts/action_reg": reg,
        }

    def _gumbels(self, obs: torch.Tensor) -> torch.Tensor | None:
        """Discrete: Gumbel(0, 1) draws for an exploring policy on ``obs [..., B, N, D]``,
        ``[..., N, B, A]``, as the eager policy draws them (F.gumbel_softmax's from the
        global generator; seed-batched each seed's own); None for Box actions."""
        if not self.discrete:
            return None
        *lead, b, n, _ = obs.shape
        shape = (*lead, n, b, self.spec.action_dim)
        if self.seeds:
            return self.seed_draw(
                shape,
                lambda size, g, dev: -torch.empty(size, device=dev).exponential_(generator=g).log(),
            )
        return -torch.empty(shape, device=obs.device).exponential_().log()

    def _whole_update(
        self, state, action, reward, next_obs, next_state, terminated, obs, g_next, g, slots
    ) -> dict[str, torch.Tensor]:
        """The compiled update's graph: ``update``'s steps, in its order, on tensors in hand
        (``algos.compiled``); the optimisers' state ``slots`` stepped in place."""
        cfg = self.cfg
        critic_loss, q_mean = descend_(
            self._bound["critic"],
            [self._descent("critic", slots)],
            cfg.max_grad_norm,
            self.seeds,
            state,
            action,
            reward,
            next_obs,
            next_state,
            terminated,
            gumbels=g_next,
        )
        actor_loss, reg = descend_(
            self._bound["actor"],
            [self._descent("actor", slots)],
            cfg.max_grad_norm,
            self.seeds,
            obs,
            state,
            action,
            gumbels=g,
        )
        polyak_(self.critic_target, self.critic, cfg.tau)
        polyak_(self.actor_target, self.actor, cfg.tau)
        n = self.spec.num_agents
        return {
            "losses/critic": critic_loss / n,
            "losses/actor": actor_loss / n,
            "charts/q": q_mean,
            "charts/action_reg": reg,
            # The loop's parameter check, made here in the graph (``params_marker``).
            PARAMS_MARKER: params_marker(list(self.parameters())),
        }

    def _descent(self, opt: str, slots) -> Descent:
        """Optimiser ``opt``'s share of a step inside the compiled update (``descend_``)."""
        return Descent(self._names[opt], slots[opt], self._slots[opt].hyper())

    def _critic_loss(self, state, action, reward, next_obs, next_state, terminated, gumbels=None):
        """y_i = r_i + gamma (1 - d) Q'_i(s', mu'_1(o'_1), ..., mu'_N(o'_N)); loss: squared
        error. Shapes as in ``Batch``, with a leading [S] when seed-batched. ``gumbels``:
        the target policy's draws (Discrete; ``policy``)."""
        with torch.no_grad():
            a2, _ = self.policy(
                self.actor_target, next_obs.transpose(-3, -2), self.discrete, gumbels
            )  # [..., N, B, A]
            joint2 = joint_actions(a2.transpose(-3, -2), self.perm)
            q_next = self.critic_target(next_state, joint2).select(-3, 0)  # [..., N, B]
            y = (
                reward.transpose(-2, -1)
                + self.cfg.gamma * (1.0 - terminated).unsqueeze(-2) * q_next
            )
        q = self.critic(state, joint_actions(action, self.perm)).select(-3, 0)  # [..., N, B]
        return ((q - y) ** 2).mean(-1).sum(-1), q.detach().mean((-2, -1))

    def _actor_loss(self, obs, state, action, gumbels=None):
        """-Q_i(s, mu_i(o_i), a_-i from the buffer) plus the pre-activation penalty;
        ``gumbels``: the policy's draws (Discrete; ``policy``)."""
        a_new, out = self.policy(
            self.actor, obs.transpose(-3, -2), self.discrete, gumbels
        )  # [..., N, B, A]
        q = self.critic(state, joint_with_own(a_new, action, self.perm)).select(-3, 0)
        reg = (out**2).mean(-1).mean(-1)  # [..., N]
        return (-q.mean(-1) + self.cfg.action_reg * reg).sum(-1), reg.detach().mean(-1)


register(
    "maddpg",
    MADDPG,
    group="maddpg",
    summary="deterministic actors, centralised critics (Lowe et al. 2017)",
    compile_checked=True,
)
