"""MASAC: multi-agent soft actor-critic (the paper's MIRA-w, section 4.4 without z).

Decentralised squashed-Gaussian actors pi_i(a_i | o_i), centralised twin critics
Q_i(s, a_i, a_-i) with Polyak-averaged targets, and a learned temperature alpha_i per
agent tuned to a target entropy. Agents are the leading batch dimension of every
network, so one update trains all of them with batched matmuls. The whole loss and
update reads top to bottom in ``update``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
from torch import nn

from mira_marl.algos.base import Algorithm, Capabilities, EnvSpec, seeds_kwarg
from mira_marl.algos.compiled import (
    AdamSlots,
    Bound,
    CompiledUpdate,
    Descent,
    descend_,
    polyak_,
)
from mira_marl.algos.registry import Ablation, config_group, register
from mira_marl.core.buffers import Batch
from mira_marl.core.nn import (
    PARAMS_MARKER,
    SquashedGaussianActor,
    StackedMLP,
    params_marker,
    polyak_update,
    seedwise,
)
from mira_marl.core.validation import (
    check_choice,
    check_discount_and_polyak,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)


@dataclass
class MASACConfig:
    """MASAC hyperparameters (defaults: the paper's Table 1)."""

    lr_actor: float = 1e-3
    """Actor learning rate."""
    lr_critic: float = 1e-3
    """Critic learning rate."""
    lr_alpha: float = 1e-3
    """Temperature learning rate."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Target-network Polyak rate (Table 1's lambda)."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of actors and critics."""
    batch_size: int = 128
    """Transitions per gradient update."""
    target_entropy: float = -0.05
    """Target policy entropy per agent for the temperature tuning (Table 1)."""
    init_alpha: float = 0.2
    """Initial temperature."""
    actor_others: Literal["policy", "buffer"] = "policy"
    """Other agents' actions in the actor loss: fresh samples of their current policies
    (as in MAAC's soft actor-critic) or the replayed ones (as in MADDPG)."""
    max_grad_norm: float = 0.0
    """Clip gradient norms of each network to this value (0: no clipping)."""

    def validate(self, where: str = "masac.") -> None:
        check_positive(self, where, "lr_actor", "lr_critic", "lr_alpha", "init_alpha")
        check_discount_and_polyak(self, where)
        check_widths(self, where)
        check_ints(self, where, {"batch_size": 1})
        check_choice(self, where, "actor_others", ("policy", "buffer"))
        check_nonnegative(self, where, "max_grad_norm")


config_group(
    "masac",
    MASACConfig,
    "Soft actor-critic hyperparameters, shared by masac and every MIRA variant.",
    shared=True,
)


def own_first_index(n: int) -> torch.Tensor:
    """``[n, n]``: row i lists agent i, then every other agent in increasing order."""
    idx = torch.arange(n)
    rows = [torch.cat((idx[i : i + 1], idx[idx != i])) for i in range(n)]
    return torch.stack(rows)


def joint_actions(actions: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Joint actions ``[..., B, N, A]`` -> per-critic inputs ``[..., N, B, N*A]``, own action
    first (``perm = own_first_index(N)``); ``...`` is empty, or the seeds of a seed-batched
    run."""
    n, b = perm.shape[0], actions.shape[-3]
    picked = actions[..., perm, :]  # [..., B, N (critic), N (agent), A]
    return picked.transpose(-4, -3).reshape(*actions.shape[:-3], n, b, -1)


def joint_with_own(own: torch.Tensor, others: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Critic i sees agent i's ``own [..., N, B, A]`` and every other agent's ``others [...,
    B, N, A]``, as ``[..., N, B, N*A]`` with the own action first."""
    n = perm.shape[0]
    eye = torch.eye(n, dtype=torch.bool, device=own.device)
    mixed = torch.where(
        eye[:, None, :, None], own.transpose(-3, -2).unsqueeze(-4), others.unsqueeze(-4)
    )  # [..., N, B, N, A]
    index = perm[:, None, :, None].expand(mixed.shape)
    return torch.gather(mixed, -2, index).reshape(*mixed.shape[:-2], -1)


class CentralCritic(nn.Module):
    """``twins`` critics per agent, ``Q_i(s, a_i, a_-i [, extra])``, as one stacked MLP of
    ``seeds * twins * N`` groups (MASAC: twin critics; MADDPG: one; ``seeds`` > 1: the
    independent runs of seed-batched training, outermost)."""

    def __init__(
        self,
        num_agents: int,
        state_dim: int,
        action_dim: int,
        hidden,
        extra_dim: int = 0,
        twins: int = 2,
        seeds: int = 1,
    ) -> None:
        super().__init__()
        self.n, self.twins = num_agents, twins
        in_dim = state_dim + num_agents * action_dim + extra_dim
        self.net = StackedMLP(seeds * twins * num_agents, in_dim, hidden, 1)

    def forward(
        self, state: torch.Tensor, joint: torch.Tensor, extra: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``state [..., B, S]``, ``joint [..., N, B, N*A]`` (own action first) -> ``Q [...,
        twins, N, B]``; ``...`` is empty or the seeds."""
        lead, (n, b) = joint.shape[:-3], joint.shape[-3:-1]
        parts = [state.unsqueeze(-3).expand(*lead, n, b, state.shape[-1]), joint]
        if extra is not None:
            parts.append(extra)  # [..., N, B, extra]
        x = torch.cat(parts, dim=-1)  # [..., N, B, in]
        if self.twins > 1:  # [..., twins, N, B, in]: every twin sees the same input
            x = x.unsqueeze(-4).expand(*lead, self.twins, n, b, x.shape[-1])
        q = self.net(x)  # [..., (twins,) N, B, 1]
        return q.view(*lead, self.twins, n, b)


class MASAC(Algorithm):
    name: ClassVar[str] = "masac"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=False, seed_batch=True
    )
    config_cls: ClassVar[type] = MASACConfig

    perm: torch.Tensor

    def __init__(
        self,
        spec: EnvSpec,
        cfg: MASACConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        latent_dim: int = 0,
        actor_extra_dim: int | None = None,
        seeds: int = 0,
    ) -> None:
        super().__init__(spec, cfg)
        n, a = spec.num_agents, spec.action_dim
        # seeds > 0: seed-batched, S independent runs stacked in front of every network's
        # agents (``Algorithm.seeds``); every input and output then has a leading [S].
        self.seeds = seeds
        stack = max(seeds, 1)
        # latent_dim > 0 (MIRA): actors take [o_i, z_i] and critics [s, a_i, a_-i, z_i].
        # actor_extra_dim: the actors' extra width where only they take one (masac-rnn's
        # memory; the critics then take latent_dim).
        actor_extra = latent_dim if actor_extra_dim is None else actor_extra_dim
        self.actor = SquashedGaussianActor(
            n, spec.obs_dim + actor_extra, a, cfg.hidden, *spec.action_box(), seeds=stack
        )
        self.critic = CentralCritic(
            n, spec.state_dim, a, cfg.hidden, extra_dim=latent_dim, seeds=stack
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        alpha_shape = (seeds, n) if seeds else (n,)  # [S, N] seed-batched, else [N]
        self.log_alpha = nn.Parameter(torch.full(alpha_shape, float(cfg.init_alpha)).log())
        self.register_buffer("perm", own_first_index(n))  # [N, N]
        self.to(device)
        self.actor_opt = self.adam(self.actor.parameters(), cfg.lr_actor)
        self.critic_opt = self.adam(self.critic.parameters(), cfg.lr_critic)
        self.alpha_opt = self.adam([self.log_alpha], cfg.lr_alpha)
        # The losses as the eager update calls them; subclasses put their own in.
        self._critic_loss_fn: Callable[..., Any] = self._critic_loss
        self._actor_loss_fn: Callable[..., Any] = self._actor_loss
        # compile: the whole update (both losses, their gradients, clipping, the Adam steps
        # and the Polyak average) as one graph (``algos.compiled``); None: eager.
        self._whole: CompiledUpdate | None = None
        if compile:
            self._compile_whole_update()

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt, "alpha": self.alpha_opt}

    def _compile_whole_update(self) -> None:
        """Build ``_whole``: ``_whole_sac_update`` compiled, with what it reads (the
        losses bound for ``descend_``, the parameters' names in their optimisers' order,
        the optimisers' state lists)."""
        names = {id(p): n for n, p in self.named_parameters()}
        opts = MASAC.optimizers(self)  # the soft actor-critic's (a subclass may have more)
        self._names = {
            k: [names[id(p)] for p in o.param_groups[0]["params"]] for k, o in opts.items()
        }
        self._slots = {k: AdamSlots(o) for k, o in opts.items()}
        # A plain dict: the bound losses hold this module, and must not join its tree.
        self._bound = {
            "critic": Bound(self, self._critic_loss),
            "actor": Bound(self, self._actor_objective),
        }
        self._whole = CompiledUpdate(self._whole_sac_update)
        self._whole_actor: CompiledUpdate | None = None  # made where it is first needed

    # ----------------------------------------------------------------- helpers
    def joint(self, actions: torch.Tensor) -> torch.Tensor:
        """Joint actions ``[..., B, N, A]`` -> per-critic inputs ``[..., N, B, N*A]``, own
        action first."""
        return joint_actions(actions, self.perm)

    def joint_own(self, own: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
        """Critic i sees its agent's ``own [..., N, B, A]`` and everyone else's ``others
        [..., B, N, A]``."""
        return joint_with_own(own, others, self.perm)

    def _alpha(self) -> torch.Tensor:
        """The temperatures ``exp(log_alpha)``, ``[N]`` (``[S, N]``; a seed at a time, ``nn.per_seed``)."""
        return seedwise(self.seeds)(torch.exp, self.log_alpha)

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        x = obs.transpose(-3, -2)  # [..., N, E, D]
        eps = None if deterministic else self.seed_noise((*x.shape[:-1], self.spec.action_dim))
        action, _ = self.actor.sample(x, deterministic, eps)  # [..., N, E, A]
        return action.transpose(-3, -2)

    # ------------------------------------------------------------------ update
    @classmethod
    def build(cls, spec: EnvSpec, cfg: Any, seeds: int = 0) -> Algorithm:
        """As ``Algorithm.build``; a subclass with a config group of its own beside
        ``masac`` (its ``config_cls`` is not ``MASACConfig``: MIRA, MAMBPO, masac-rnn) takes
        both, the soft actor-critic's first."""
        if cls.config_cls is MASACConfig:
            return super().build(spec, cfg, seeds)
        ctor: Callable[..., Algorithm] = cls
        return ctor(
            spec,
            cfg.masac,
            cfg.algo_config(),
            device=cfg.system.device,
            # auto is the runner's to resolve (it knows the run's length, Runner's
            # _resolve_compile); built from an unresolved config, an algorithm trains eager.
            compile=cfg.system.compile is True,
            **seeds_kwarg(seeds),
        )

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        return self._sac_update(batch)

    def _sac_update(
        self, batch: Batch, z: torch.Tensor | None = None, z_next: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """The soft actor-critic update, with an extra input ``z`` to every actor and critic
        (``z_next`` in the target) for the subclasses that have one (None: plain MASAC)."""
        if self._whole is not None:
            critic_loss, q_mean, metrics = self._compiled_sac_update(batch, z, z_next, z, z)
            return {
                "losses/critic": critic_loss / self.spec.num_agents,
                "charts/q": q_mean,
                **metrics,
            }
        # Critic step, then actor and temperature against the updated critic; optimiser
        # steps are Adam (``Algorithm.adam``). ``compile=True`` runs the same steps as one
        # compiled graph (``_compiled_sac_update``, above). Seed-batched, every field has a
        # leading [S] and the losses are per seed ([S]): their sum has each seed's own
        # gradient in that seed's slice of the weights.
        eps_next = self.seed_noise(self._noise_shape(batch.next_obs))
        critic_loss, q_mean = self._critic_loss_fn(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            z,
            z_next,
            **({} if eps_next is None else {"eps": eps_next}),
        )
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self._clip(self.critic.parameters())
        self.critic_opt.step()

        metrics = self._actor_step(batch.obs, batch.state, batch.action, z, z)
        polyak_update(self.critic_target, self.critic, self.cfg.tau)
        return {
            "losses/critic": critic_loss.detach() / self.spec.num_agents,
            "charts/q": q_mean,
            **metrics,
        }

    def _compiled_sac_update(
        self,
        batch: Batch,
        z: torch.Tensor | None,
        z_next: torch.Tensor | None,
        z_pi: torch.Tensor | None,
        z_q: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """``_sac_update``'s critic step, actor and temperature step and Polyak average as
        one compiled call (``compile``); the actors take ``z_pi`` and the critics ``z_q``
        in the actor step (MIRA routes them apart). The noise is drawn here, eagerly, in
        the eager update's order. Returns (critic loss, mean Q, the actor step's metrics)."""
        eps_next = self._update_noise(batch.next_obs)
        eps = self._update_noise(batch.obs)
        assert self._whole is not None
        return self._whole(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            batch.obs,
            (z, z_next, z_pi, z_q),
            eps_next,
            eps,
            slots={k: s.tensors() for k, s in self._slots.items()},
            static=self._static(),
        )

    def _static(self) -> tuple:
        """What the compiled update reads besides its inputs that could change between
        calls: the optimisers' settings, and where the parameters live."""
        p = self.log_alpha
        return (*(tuple(s.hyper().values()) for s in self._slots.values()), p.device, p.dtype)

    def _update_noise(self, obs: torch.Tensor) -> torch.Tensor:
        """The actors' standard-normal noise on ``obs``, as the eager losses draw it: from
        each seed's generator (seed-batched), else from the global one."""
        shape = self._noise_shape(obs)
        eps = self.seed_noise(shape)
        return torch.randn(shape, device=obs.device) if eps is None else eps

    def _whole_sac_update(
        self, state, action, reward, next_obs, next_state, terminated, obs, zs, eps_next, eps, slots
    ):
        """The compiled update's graph: ``_sac_update``'s steps, in its order, on tensors
        in hand (``algos.compiled``); the optimisers' state ``slots`` stepped in place."""
        z, z_next, z_pi, z_q = zs
        critic_loss, q_mean = descend_(
            self._bound["critic"],
            [self._descent("critic", slots)],
            self.cfg.max_grad_norm,
            self.seeds,
            state,
            action,
            reward,
            next_obs,
            next_state,
            terminated,
            z,
            z_next,
            eps=eps_next,
        )
        return (
            critic_loss,
            q_mean,
            self._whole_actor_update(obs, state, action, z_pi, z_q, eps, slots),
        )

    def _whole_actor_update(self, obs, state, action, z_pi, z_q, eps, slots):
        """Actor and temperature against the (updated) critic, one gradient of their sum,
        then the Polyak average: the compiled update's second half, and a graph of its own
        where the critic step is not compiled (``_compiled_actor_update``)."""
        cfg = self.cfg
        # One gradient of the sum; the temperature's is not clipped (as ``_actor_step``).
        _, actor_loss, alpha_loss, entropy = descend_(
            self._bound["actor"],
            [self._descent("actor", slots), self._descent("alpha", slots, clip=False)],
            cfg.max_grad_norm,
            self.seeds,
            obs,
            state,
            action,
            z_pi,
            z_q,
            eps=eps,
        )
        polyak_(self.critic_target, self.critic, cfg.tau)
        n = self.spec.num_agents
        return {
            "losses/actor": actor_loss / n,
            "losses/alpha": alpha_loss / n,
            "charts/alpha": self._alpha().mean(-1),
            "charts/entropy": entropy,
            # The last step of every update that runs it: the loop's parameter check,
            # made here in the graph (``params_marker``).
            PARAMS_MARKER: params_marker(list(self.parameters())),
        }

    def _compiled_actor_update(
        self, batch: Batch, z_pi: torch.Tensor | None, z_q: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        """``_actor_step`` and the Polyak average as one compiled call (``compile``), for
        an update whose critic step runs on its own (MIRA's, where the encoder trains)."""
        eps = self._update_noise(batch.obs)
        if self._whole_actor is None:
            self._whole_actor = CompiledUpdate(self._whole_actor_update)
        return self._whole_actor(
            batch.obs,
            batch.state,
            batch.action,
            z_pi,
            z_q,
            eps,
            slots={k: s.tensors() for k, s in self._slots.items() if k != "critic"},
            static=self._static(),
        )

    def _descent(self, opt: str, slots, clip: bool = True) -> Descent:
        """Optimiser ``opt``'s share of a step inside the compiled update (``descend_``)."""
        return Descent(self._names[opt], slots[opt], self._slots[opt].hyper(), clip)

    def _actor_objective(self, obs, state, action, z=None, z_q=None, eps=None):
        """``_actor_loss`` with the sum the actor and temperature train on in front."""
        actor_loss, alpha_loss, entropy = self._actor_loss(obs, state, action, z, z_q, eps=eps)
        return actor_loss + alpha_loss, actor_loss, alpha_loss, entropy

    def _noise_shape(self, obs: torch.Tensor) -> tuple[int, ...]:
        """``obs [..., B, N, D]`` -> the shape of the actors' noise on it, ``[..., N, B, A]``."""
        *lead, b, n, _ = obs.shape
        return (*lead, n, b, self.spec.action_dim)

    def _actor_step(self, obs, state, action, z=None, z_q=None) -> dict[str, torch.Tensor]:
        """Actor and temperature step against the (just updated) critic."""
        eps = self.seed_noise(self._noise_shape(obs))
        # (An ordinary run passes no noise: the loss draws it from the global generator.)
        noise = {} if eps is None else {"eps": eps}
        actor_loss, alpha_loss, entropy = self._actor_loss_fn(obs, state, action, z, z_q, **noise)
        self.actor_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        # One backward: alpha is detached in the actor loss and log pi in the alpha loss.
        # Only actor and temperature gradients: the critic's weight gradients from this
        # loss would be discarded anyway, so autograd skips computing them.
        (actor_loss + alpha_loss).sum().backward(inputs=[*self.actor.parameters(), self.log_alpha])
        self._clip(self.actor.parameters())
        self.actor_opt.step()
        self.alpha_opt.step()
        n = self.spec.num_agents
        return {
            "losses/actor": actor_loss.detach() / n,
            "losses/alpha": alpha_loss.detach() / n,
            "charts/alpha": self._alpha().detach().mean(-1),
            "charts/entropy": entropy,
        }

    @staticmethod
    def _with_z(x: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """Policy input ``[N, B, D]``, with the latent ``z [N, B, Z]`` appended when given."""
        return x if z is None else torch.cat((x, z), dim=-1)

    def _critic_loss(
        self, state, action, reward, next_obs, next_state, terminated, z=None, z_next=None, eps=None
    ):
        """Eq. 11-12: y_i = r_i + gamma * (min_k Q'_k(s', a') - alpha_i log pi_i(a'_i | o'_i)),
        every agent's next action a' drawn from its current policy (with noise ``eps``, if
        given). MIRA passes its latent ``z`` (and ``z_next`` for the target), which both
        networks then also take. Shapes as in ``Batch`` (``state [..., B, S]``, ...), with a
        leading ``[S]`` when seed-batched. Returns (loss, mean Q), scalars or ``[S]``."""
        alpha = self._alpha().detach()[..., None]  # [..., N, 1]
        with torch.no_grad():
            a2, logp2 = self.actor.sample(
                self._with_z(next_obs.transpose(-3, -2), z_next), eps=eps
            )  # [..., N, B, A], [..., N, B]
            q_next = (
                self.critic_target(next_state, self.joint(a2.transpose(-3, -2)), z_next)
                .min(-3)
                .values
            )  # [..., N, B]
            y = reward.transpose(-2, -1) + self.cfg.gamma * (1.0 - terminated).unsqueeze(-2) * (
                q_next - alpha * logp2
            )
        q = self.critic(state, self.joint(action), z)  # [..., 2, N, B]
        loss = 0.5 * ((q - y.unsqueeze(-3)) ** 2).mean(-1).sum((-2, -1))  # over twins, agents
        return loss, q.detach().mean((-3, -2, -1))

    def _actor_loss(self, obs, state, action, z=None, z_q=None, eps=None):
        """Eq. 13-14 and the temperature loss. Returns (actor loss, alpha loss, entropy),
        scalars or ``[S]``.

        The actor maximises min_k Q_k(s, a_i, a_-i) - alpha_i log pi_i(a_i | o_i) with a_i
        reparameterised; the other agents' actions carry no gradient into agent i's critic.
        MIRA: the policy takes ``z``, the critic ``z_q`` (Eq. 14's z-bar; default ``z``).
        """
        z_q = z if z_q is None else z_q
        alpha = self._alpha().detach()[..., None]  # [..., N, 1]
        a_new, logp = self.actor.sample(
            self._with_z(obs.transpose(-3, -2), z), eps=eps
        )  # [..., N, B, A], [..., N, B]
        others = a_new.detach().transpose(-3, -2) if self.cfg.actor_others == "policy" else action
        q_pi = self.critic(state, self.joint_own(a_new, others), z_q).min(-3).values  # [..., N, B]
        actor_loss = (alpha * logp - q_pi).mean(-1).sum(-1)
        # Temperature: drive each policy's entropy -E[log pi] towards the target.
        alpha_loss = (
            -(self.log_alpha[..., None] * (logp.detach() + self.cfg.target_entropy))
            .mean(-1)
            .sum(-1)
        )
        return actor_loss, alpha_loss, -logp.detach().mean((-2, -1))


register(
    "masac",
    MASAC,
    group="masac",
    summary="multi-agent soft actor-critic",
    ablation=Ablation(order=2, world_model=False),
    compile_checked=True,
)
register(
    "mira-w",
    MASAC,
    group="masac",
    summary="MIRA without world model or z (= masac)",
    ablation=Ablation(order=1, world_model=False, ablation_only=True),
    compile_checked=True,
)
