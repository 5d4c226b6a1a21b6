"""Two controls for the non-stationarity question: what knowing the prey's
type is worth, and whether memory alone explains a gain.

* ``masac-oracle`` (``MASACOracle``): MASAC whose actors and critics also get the prey's
  hidden type as a one-hot, the one in force at each step (after a switch, the new one).
  It is the upper bound of what inferring the type can buy. At act time the runner hands
  it the env's current type (``algos.base.act_in``, ``Capabilities.hidden_input``); in the
  update it reads each transition's type, and its next step's, from the replay, which
  stores the env's ``info`` entries with every step (warm-up steps included). No other
  algorithm is ever handed the type, and it never enters observations or state.
* ``masac-rnn`` (``MASACRNN``): MASAC whose actors also read an LSTM summary of the
  agent's *own* past: its observations and actions over the last H steps before t
  (``rnn.history``, MIRA's default H = 5), masked before the episode start, then o^t. No
  latent, KL, decoder or world model; the critics are MASAC's centralised ones. The
  summary is trained through the actor loss only.

Both stack every network over agents (and seeds, for seed-batched training); each
update reads top to bottom in its class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import torch
import torch.nn.functional as F

from mira_marl.algos.base import Capabilities, EnvSpec
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.algos.registry import config_group, register
from mira_marl.core.buffers import Batch
from mira_marl.core.config_options import parse_options
from mira_marl.core.models import StackedLSTMCell, lstm_final_state
from mira_marl.core.nn import polyak_update
from mira_marl.core.validation import check_ints, check_positive
from mira_marl.envs import is_factory_name, make_vec_env

#: What an env needs for the oracle, as its refusal says it.
ORACLE_NEEDS = (
    "predator_prey with prey_policy=mixture (a pool of prey types, prey_pool=..., "
    "optionally switching every K steps, prey_switch=K)"
)


# ------------------------------------------------------------------ masac-oracle
class MASACOracle(MASAC):
    """MASAC with the hidden prey type, one-hot, in every actor's and critic's input
    (MASAC's losses with z = the one-hot; see the module docstring)."""

    name: ClassVar[str] = "masac-oracle"
    # Windows (t, t+1): the update reads each transition's type and its next step's.
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True,
        discrete_actions=False,
        window_length=2,
        seed_batch=True,
        hidden_input=True,
    )
    config_cls: ClassVar[type] = MASACConfig

    @classmethod
    def env_refusal(cls, cfg: Any) -> str | None:
        pools: dict[str, tuple[str, ...]] = {}
        if not is_factory_name(cfg.env):  # a PettingZoo factory reports no hidden type
            env = make_vec_env(
                cfg.env,
                1,
                seed=0,
                max_cycles=cfg.schedule.max_cycles,
                **parse_options(cfg.env_option),
            )
            pools = env.hidden_pools()
        if pools:
            return None
        return (
            f"algo {cls.name} gives its actors and critics the prey's hidden type, but env "
            f"{cfg.env!r} with env_option {cfg.env_option} has none; it needs {ORACLE_NEEDS}"
        )

    def __init__(
        self,
        spec: EnvSpec,
        cfg: MASACConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        if not spec.hidden_pools:
            raise ValueError(
                f"{self.name} gives its actors and critics the prey's hidden type, but this "
                f"env reports none (EnvSpec.hidden_pools is empty); it needs {ORACLE_NEEDS}"
            )
        pools = dict(sorted(spec.hidden_pools.items()))
        counts = {k: math.prod(spec.hidden_shapes.get(k, (1,))) for k in pools}
        width = sum(counts[k] * len(pool) for k, pool in pools.items())  # Z
        super().__init__(spec, cfg, device=device, compile=compile, latent_dim=width, seeds=seeds)
        #: The pools it trains against (type names by index), and the types per env of
        #: each: one per mixture-driven prey.
        self.pools, self.counts = pools, counts

    # ----------------------------------------------------------------- the input
    def type_input(self, types: dict[str, torch.Tensor]) -> torch.Tensor:
        """Hidden types as indices into the training pools, ``{key: [..., B, k]}`` ->
        every agent's one-hot input ``[..., N, B, k * P]`` (the keys side by side)."""
        parts = [
            F.one_hot(types[key].long(), len(pool)).flatten(-2) for key, pool in self.pools.items()
        ]
        onehot = torch.cat(parts, dim=-1).float()  # [..., B, Z]
        n = self.spec.num_agents
        return onehot.unsqueeze(-3).expand(*onehot.shape[:-2], n, *onehot.shape[-2:])

    def acting_types(
        self, hidden: dict[str, torch.Tensor] | None, pools: dict[str, tuple[str, ...]] | None
    ) -> dict[str, torch.Tensor]:
        """The env's hidden types at act time (``VecEnv.current_info``, ``[..., E, k]``),
        re-indexed from the env's pools into the training pools by name (an evaluation
        env may name the types in another order, or a subset of them)."""
        if hidden is None or any(k not in hidden for k in self.pools):
            raise ValueError(
                f"{self.name} acts on the prey's hidden type {sorted(self.pools)}, but none was "
                f"given: act through algos.base.act_in, on an env with {ORACLE_NEEDS} (one "
                "type alone: prey_policy=mixture with prey_pool=TYPE)"
            )
        out = {}
        for key, pool in self.pools.items():
            idx = hidden[key].long()
            if idx.shape[-1] != self.counts[key]:
                raise ValueError(
                    f"{self.name}: hidden {key!r} holds {idx.shape[-1]} types per env, "
                    f"trained with {self.counts[key]}"
                )
            theirs = tuple((pools or {}).get(key, pool))
            if theirs != pool:
                unknown = [t for t in theirs if t not in pool]
                if unknown:
                    raise ValueError(
                        f"{self.name} trained against prey types {list(pool)} and has no input "
                        f"for {unknown} (the env's {key} pool {list(theirs)}); evaluate it "
                        "against types of its own pool only"
                    )
                lookup = torch.tensor([pool.index(t) for t in theirs], device=idx.device)
                idx = lookup[idx]
            out[key] = idx
        return out

    def replay_types(self, windows: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The one-hot inputs ``[..., N, B, Z]`` of each window's transition (step 0) and of
        its next step (step 1). A transition that ended its episode, or the newest one,
        has no next step in the replay: it keeps its own type (what the type is after an
        episode's last step decides nothing the episode scores)."""
        missing = [k for k in self.pools if k not in windows.extra]
        if missing or windows.valid is None:
            raise ValueError(
                f"{self.name} needs padded replay windows with the env's hidden type {missing} "
                "(ReplayBuffer.for_env stores it with every step; the runner provides them)"
            )
        going = windows.valid[..., 1, None]  # [..., B, 1]: step t+1 is in t's episode
        now = {k: windows.extra[k][..., 0, :] for k in self.pools}  # [..., B, k]
        nxt = {k: torch.where(going, windows.extra[k][..., 1, :], now[k]) for k in self.pools}
        return self.type_input(now), self.type_input(nxt)

    # -------------------------------------------------------------------- acting
    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        deterministic: bool = False,
        hidden: dict[str, torch.Tensor] | None = None,
        pools: dict[str, tuple[str, ...]] | None = None,
    ) -> torch.Tensor:
        """MASAC's act on ``[o_i, one_hot(type)]``; ``hidden``: the env's types in force for
        this step, ``[..., E, k]`` (``act_in`` passes them)."""
        z = self.type_input(self.acting_types(hidden, pools))  # [..., N, E, Z]
        x = torch.cat((obs.transpose(-3, -2), z), dim=-1)  # [..., N, E, D + Z]
        eps = None if deterministic else self.seed_noise((*x.shape[:-1], self.spec.action_dim))
        action, _ = self.actor.sample(x, deterministic, eps)  # [..., N, E, A]
        return action.transpose(-3, -2)

    # -------------------------------------------------------------------- update
    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        # MASAC's update with z = the type: the critic Q_i(s, a, type) regresses on
        # r + gamma (min Q'(s', a', type') - alpha log pi(a' | o', type')), type' the next
        # step's (after a switch, the new one); then actor and temperature with the
        # transition's own type. Seed-batched, every tensor has a leading [S].
        if windows is None:
            raise ValueError(f"{self.name} needs replay windows (the runner provides them)")
        z, z_next = self.replay_types(windows)  # [..., N, B, Z] each
        return self._sac_update(batch, z, z_next)


register(
    "masac-oracle",
    MASACOracle,
    group="masac",
    summary="MASAC whose actors and critics also get the prey's hidden type, one-hot "
    "(the upper bound of inferring it; needs prey_policy=mixture)",
)


# --------------------------------------------------------------------- masac-rnn
@dataclass
class RNNConfig:
    """masac-rnn's memory (its soft actor-critic settings are the masac group's)."""

    history: int = 5
    """H: steps before t the memory reads, (o^{t-H}, a^{t-H}) .. (o^{t-1}, a^{t-1}), then
    (o^t, 0); masked before the episode start. 5 is MIRA's default history window
    (mira.rollout_horizon), so that the two read the same past."""
    hidden: int = 128
    """LSTM hidden size, MIRA's encoder's (mira.encoder_hidden); the actors read the final
    hidden state whole."""
    lr: float = 1e-3
    """Learning rate of the LSTM, trained through the actor loss (MIRA's lr_encoder)."""

    def validate(self, where: str = "rnn.") -> None:
        check_ints(self, where, {"history": 1, "hidden": 1})
        check_positive(self, where, "lr")


config_group(
    "rnn",
    RNNConfig,
    "masac-rnn's memory of the agent's own past (its soft actor-critic settings are masac's).",
)


class MASACRNN(MASAC):
    """MASAC whose actors read ``[o_i^t, h_i^t]``, ``h_i^t`` an LSTM's final state over the
    agent's own past (see the module docstring)."""

    name: ClassVar[str] = "masac-rnn"
    # One step from the transition on, after ``window_back`` = H steps of history.
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=False, window_length=1, seed_batch=True
    )
    config_cls: ClassVar[type] = RNNConfig

    def __init__(
        self,
        spec: EnvSpec,
        sac: MASACConfig,
        cfg: RNNConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        cfg.validate()
        # The actors take [o_i, h_i]; the critics stay MASAC's Q_i(s, a_i, a_-i).
        super().__init__(
            spec, sac, device=device, compile=False, actor_extra_dim=cfg.hidden, seeds=seeds
        )
        self.rcfg = cfg
        n, d, a = spec.num_agents, spec.obs_dim, spec.action_dim
        # One LSTM per agent (and seed, outermost) over [o_i, a_i]: MIRA's encoder cell,
        # stacked, with its hand-written masked backward (models.lstm_final_state).
        self.memory = StackedLSTMCell(max(seeds, 1) * n, d + a, cfg.hidden)
        self.to(device)
        self.memory_opt = self.adam(self.memory.parameters(), cfg.lr)
        self._critic_loss_fn = self._memory_critic_loss
        self._actor_loss_fn = self._memory_actor_loss
        if compile:  # the losses only; the LSTM runs eager and hands them h
            self._critic_loss_fn = torch.compile(self._memory_critic_loss, fullgraph=True)
            self._actor_loss_fn = torch.compile(self._memory_actor_loss, fullgraph=True)
        # Per-env acting state, keyed by env-batch size E: the last H + 1 observations and
        # actions and which of them belong to the running episode ([S, E, ...] seed-batched).
        self._act: dict[int, dict[str, torch.Tensor]] = {}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {**super().optimizers(), "memory": self.memory_opt}

    @property
    def window_back(self) -> int:
        return self.rcfg.history

    # ------------------------------------------------------------------ memory
    def summarise(
        self, obs: torch.Tensor, action: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """Each agent's own past ``obs [..., R, L, N, D]``, ``action [..., R, L, N, A]``
        (``valid [..., R, L]``: steps of the running episode) -> the LSTM's final state
        ``h [..., N, R, hidden]``. Agent i reads only its own slice: every other agent's
        observations and actions are outside its input (no agent loop: one stacked LSTM)."""
        tau = torch.cat((obs, action), dim=-1).movedim(-2, -4)  # [..., N, R, L, D + A]
        lead, (n, r, length, f) = tau.shape[:-4], tau.shape[-4:]
        mask = valid.unsqueeze(-3).expand(*lead, n, r, length)  # [..., N, R, L]
        h = lstm_final_state(
            self.memory, tau.reshape(-1, r, length, f), mask.reshape(-1, r, length)
        )  # [G, R, hidden], G = (S *) N
        return h.view(*lead, n, r, h.shape[-1])

    def _policy_input(self, obs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """``obs [..., B, N, D]`` and ``h [..., N, B, hidden]`` -> ``[..., N, B, D + hidden]``."""
        return torch.cat((obs.transpose(-3, -2), h), dim=-1)

    # -------------------------------------------------------------------- acting
    def _env_state(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """The acting state of ``obs [..., E, N, D]``'s envs, fresh (nothing valid) the
        first time an env batch of this size acts."""
        e = obs.shape[-3]
        if e not in self._act:
            lead, (n, d) = obs.shape[:-3], obs.shape[-2:]
            h1, a = self.rcfg.history + 1, self.spec.action_dim
            self._act[e] = {
                "obs": obs.new_zeros(*lead, e, h1, n, d),
                "action": obs.new_zeros(*lead, e, h1, n, a),
                "valid": torch.zeros(*lead, e, h1, dtype=torch.bool, device=obs.device),
            }
        return self._act[e]

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        st = self._env_state(obs)
        # Shift in o^t; its action is not taken yet (0 until the actor picks it).
        st["obs"] = torch.cat((st["obs"][..., 1:, :, :], obs.unsqueeze(-3)), dim=-3)
        st["action"] = torch.cat(
            (st["action"][..., 1:, :, :], torch.zeros_like(st["action"][..., :1, :, :])), dim=-3
        )
        st["valid"] = torch.cat((st["valid"][..., 1:], torch.ones_like(st["valid"][..., :1])), -1)
        h = self.summarise(st["obs"], st["action"], st["valid"])  # [..., N, E, hidden]
        x = self._policy_input(obs, h)  # [..., N, E, D + hidden]
        eps = None if deterministic else self.seed_noise((*x.shape[:-1], self.spec.action_dim))
        action, _ = self.actor.sample(x, deterministic, eps)  # [..., N, E, A]
        action = action.transpose(-3, -2)  # [..., E, N, A]
        st["action"][..., -1, :, :] = action
        return action

    def reset_episodes(self, done: torch.Tensor) -> None:
        """``done [..., E]``: the finished envs' pasts no longer count."""
        st = self._act.get(done.shape[-1])
        if st is not None and bool(done.any()):
            st["valid"] = st["valid"] & ~done.unsqueeze(-1)

    def act_state(self) -> dict[int, dict[str, torch.Tensor]]:
        return {e: {k: v.clone() for k, v in st.items()} for e, st in self._act.items()}

    def load_act_state(self, state: dict[int, dict[str, torch.Tensor]] | None) -> None:
        self._act = {
            int(e): {k: v.clone() for k, v in st.items()} for e, st in (state or {}).items()
        }

    def train_state(self) -> dict[str, Any]:
        # The acting state too: a run resumed mid-episode acts on the same past.
        return {**super().train_state(), "act": self.act_state()}

    def load_train_state(self, state: dict[str, Any]) -> None:
        super().load_train_state(state)
        self.load_act_state(state.get("act"))

    # Seed-batched, the acting state holds the seeds in front ([S, E, ...]).
    def seed_train_state(self, index: int, like: Self) -> dict[str, Any]:
        out = super().seed_train_state(index, like)
        out["act"] = {
            e: {k: v[index].clone() for k, v in st.items()} for e, st in self._act.items()
        }
        return out

    def load_seed_train_states(self, states: list[dict[str, Any]]) -> None:
        super().load_seed_train_states(states)
        acts = [st.get("act") or {} for st in states]
        self._act = {
            int(e): {k: torch.stack([a[e][k] for a in acts]) for k in acts[0][e]} for e in acts[0]
        }

    # -------------------------------------------------------------------- update
    def window_summaries(
        self, windows: Batch, next_obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """From replay windows of H + 1 steps (the transition last), what the actor acted
        on and what it will act on next: ``h^t`` over (o^{t-H}, a^{t-H}) .. (o^t, 0), and
        ``h^{t+1}`` (no gradient) over (o^{t-H+1}, a^{t-H+1}) .. (o^t, a^t), (o^{t+1}, 0)
        with ``next_obs`` = o^{t+1} (the step's reached observation, so that an episode's
        last step has its next summary too). Each ``[..., N, B, hidden]``."""
        h1 = self.rcfg.history + 1
        if windows.valid is None or windows.obs.shape[-3] != h1:
            raise ValueError(
                f"{self.name} needs padded replay windows of history + 1 = {h1} steps with "
                "the transition last (the runner provides them)"
            )
        obs, action, valid = windows.obs, windows.action, windows.valid  # [..., B, H+1, ...]
        not_yet = torch.zeros_like(action[..., :1, :, :])  # [..., B, 1, N, A]
        now = self.summarise(obs, torch.cat((action[..., :-1, :, :], not_yet), dim=-3), valid)
        with torch.no_grad():  # the target's next action: the memory trains on the actor loss
            nxt = self.summarise(
                torch.cat((obs[..., 1:, :, :], next_obs.unsqueeze(-3)), dim=-3),
                torch.cat((action[..., 1:, :, :], not_yet), dim=-3),
                torch.cat((valid[..., 1:], torch.ones_like(valid[..., :1])), dim=-1),
            )
        return now, nxt

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        # 1. The summaries each transition's actor acted on (h^t, with gradient) and the
        #    next step's (h^{t+1}, for the target's next action), from its replay window.
        # 2. Critic: MASAC's centralised Q_i(s, a) against r + gamma (min Q'(s', a') -
        #    alpha log pi(a' | o', h')); the critics never see h.
        # 3. Actor, temperature and memory: one backward of the actor loss trains the
        #    actor and, through h^t, the LSTM (the critic's loss holds no h to train it
        #    with); alpha as in MASAC. Seed-batched, every tensor has a leading [S].
        if windows is None:
            raise ValueError(f"{self.name} needs replay windows (the runner provides them)")
        h, h_next = self.window_summaries(windows, batch.next_obs)  # [..., N, B, hidden]

        eps_next = self.seed_noise(self._noise_shape(batch.next_obs))  # None: an ordinary run
        critic_loss, q_mean = self._critic_loss_fn(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            h_next,
            **({} if eps_next is None else {"eps": eps_next}),
        )
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self._clip(self.critic.parameters())
        self.critic_opt.step()

        eps = self.seed_noise(self._noise_shape(batch.obs))
        actor_loss, alpha_loss, entropy = self._actor_loss_fn(
            batch.obs, batch.state, batch.action, h, **({} if eps is None else {"eps": eps})
        )
        for opt in (self.actor_opt, self.memory_opt, self.alpha_opt):
            opt.zero_grad(set_to_none=True)
        # Only actor, memory and temperature gradients (the critic's would be discarded).
        trained = [*self.actor.parameters(), *self.memory.parameters(), self.log_alpha]
        (actor_loss + alpha_loss).sum().backward(inputs=trained)
        self._clip(self.actor.parameters())
        self._clip(self.memory.parameters())
        for opt in (self.actor_opt, self.memory_opt, self.alpha_opt):
            opt.step()
        polyak_update(self.critic_target, self.critic, self.cfg.tau)
        n = self.spec.num_agents
        return {
            "losses/critic": critic_loss.detach() / n,
            "charts/q": q_mean,
            "losses/actor": actor_loss.detach() / n,
            "losses/alpha": alpha_loss.detach() / n,
            "charts/alpha": self._alpha().detach().mean(-1),
            "charts/entropy": entropy,
        }

    def _memory_critic_loss(
        self, state, action, reward, next_obs, next_state, terminated, h_next, eps=None
    ):
        """Eq. 11-12 with the memory actor: y_i = r_i + gamma (min_k Q'_k(s', a') - alpha_i
        log pi_i(a'_i | o'_i, h'_i)), a' from the current policies (noise ``eps`` if given).
        Returns (loss, mean Q), scalars or ``[S]``."""
        alpha = self._alpha().detach()[..., None]  # [..., N, 1]
        with torch.no_grad():
            a2, logp2 = self.actor.sample(self._policy_input(next_obs, h_next), eps=eps)
            q_next = self.critic_target(next_state, self.joint(a2.transpose(-3, -2)))
            q_next = q_next.min(-3).values  # [..., N, B]
            y = reward.transpose(-2, -1) + self.cfg.gamma * (1.0 - terminated).unsqueeze(-2) * (
                q_next - alpha * logp2
            )
        q = self.critic(state, self.joint(action))  # [..., 2, N, B]
        loss = 0.5 * ((q - y.unsqueeze(-3)) ** 2).mean(-1).sum((-2, -1))  # over twins, agents
        return loss, q.detach().mean((-3, -2, -1))

    def _memory_actor_loss(self, obs, state, action, h, eps=None):
        """Eq. 13-14 and the temperature loss with pi_i(a_i | o_i, h_i), a_i reparameterised
        (its gradient reaches the LSTM through h). Returns (actor loss, alpha loss,
        entropy), scalars or ``[S]``."""
        alpha = self._alpha().detach()[..., None]  # [..., N, 1]
        a_new, logp = self.actor.sample(self._policy_input(obs, h), eps=eps)  # [..., N, B, A]
        others = a_new.detach().transpose(-3, -2) if self.cfg.actor_others == "policy" else action
        q_pi = self.critic(state, self.joint_own(a_new, others)).min(-3).values  # [..., N, B]
        actor_loss = (alpha * logp - q_pi).mean(-1).sum(-1)
        alpha_loss = (
            -(self.log_alpha[..., None] * (logp.detach() + self.cfg.target_entropy))
            .mean(-1)
            .sum(-1)
        )
        return actor_loss, alpha_loss, -logp.detach().mean((-2, -1))


register(
    "masac-rnn",
    MASACRNN,
    group="rnn",
    reads=("masac",),
    summary="MASAC whose actors also read an LSTM summary of their own past H steps "
    "(memory alone: no z, KL, decoder or world model)",
)
