"""The world model of every learning agent (Algorithm 1, lines 13 and 17): a probabilistic
dynamics ensemble over its own observation (Eq. 7), opponent models predicting the other
agents' actions from o_i (Eq. 9), with model data a reward model (``WorldModel``); how
they are fitted, how they imagine a rollout from a real observation, and the trajectory
features they feed to the encoder (``WorldModelPart``, mixed into ``MIRA``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import torch
from torch import nn

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.mira.config import MIRAConfig
from mira_marl.algos.mira.layout import SeedLayout, SeedRows
from mira_marl.algos.probes import k_step_errors, observation_scale, select_horizon
from mira_marl.core.buffers import Batch
from mira_marl.core.models import DynamicsEnsemble, OpponentModel
from mira_marl.core.nn import StackedMLP

#: The acting policy inside an imagined rollout: ``(x [N, E, D + Z] ([S, N, E_s, .]),
#: eps or None) -> a sample of the own action [N, E, A] ([S, N, E_s, A])``.
PolicyFn = Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]


class SeedDraws(Protocol):
    """Where a seed-batched run's draws come from (``Algorithm.seed_noise`` and kin): each
    returns None for an ordinary run, whose draws come from the global generator."""

    def seed_noise(
        self, shape: tuple[int, ...], active: list[bool] | None = None
    ) -> torch.Tensor | None: ...

    def seed_randint(
        self, high: int, shape: tuple[int, ...], active: list[bool] | None = None
    ) -> torch.Tensor | None: ...

    def seed_randperm(self, n: int, active: list[bool] | None = None) -> torch.Tensor | None: ...


class WorldModel(nn.Module):
    """Every learning agent's world model W_i: the dynamics ensemble over o_i (None where
    nothing reads it), the opponent models of a_-i from o_i (None with one learning
    agent) and, for model data with ``model_reward=model``, the reward models r_i(o_i, a,
    o_i'); their optimiser (``opt``) and how they fit, imagine and predict.

    Inputs are per agent on rows, ``[N, B, ...]`` (seed-batched: the seeds' rows, ``[N, S *
    B, ...]``, each seed's models on its own rows, ``SeedLayout``)."""

    obs_mask: torch.Tensor  # [N, D] each agent's real observation entries

    def __init__(
        self,
        spec: EnvSpec,
        cfg: MIRAConfig,
        layout: SeedLayout,
        draws: SeedDraws,
        dynamics: DynamicsEnsemble | None,
        opponent: OpponentModel | None,
        reward_model: StackedMLP | None,
        obs_mask: torch.Tensor,
    ) -> None:
        super().__init__()
        self.spec, self.cfg, self.layout = spec, cfg, layout
        self.seeds = layout.seeds
        # The algorithm's per-seed draws (bound methods: the algorithm is not a submodule).
        self.seed_noise = draws.seed_noise
        self.seed_randint = draws.seed_randint
        self.seed_randperm = draws.seed_randperm
        self.dynamics = dynamics
        self.opponent = opponent
        self.reward_model = reward_model
        self.register_buffer("obs_mask", obs_mask, persistent=False)
        # [N, N-1]: row i, the other learning agents in increasing order (None with one
        # agent): which actions are a_-i, whether or not the opponent models are kept.
        n = spec.num_agents
        others = [[j for j in range(n) if j != i] for i in range(n)]
        self.other_index: torch.Tensor | None
        self.register_buffer(
            "other_index", torch.tensor(others) if n > 1 else None, persistent=False
        )
        self.opt: torch.optim.Optimizer | None = None  # set by the algorithm (its Adam)

    def trained_parameters(self) -> list[nn.Parameter]:
        """The parameters ``opt`` steps: the dynamics', the opponent models', the reward
        models', in that order."""
        parts = (self.dynamics, self.opponent, self.reward_model)
        return [p for part in parts if part is not None for p in part.parameters()]

    # ------------------------------------------------------------------ inputs
    def joint_of(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        """``own [N, B, A]`` and ``others [N, B, N-1, A]`` -> ``[N, B, N*A]``, own first."""
        if others is None:
            return own
        return torch.cat((own.unsqueeze(2), others), dim=2).flatten(2)

    def joint_of_steps(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        """``own [..., A]`` and ``others [..., N-1, A]`` -> ``[..., N*A]``, own first."""
        if others is None:
            return own
        return torch.cat((own.unsqueeze(-2), others), dim=-2).flatten(-2)

    def other_actions(self, actions: torch.Tensor) -> torch.Tensor | None:
        """Real joint actions ``[..., N, A]`` -> each agent's others ``[N, ..., N-1, A]``."""
        if self.other_index is None:
            return None
        others = actions[..., self.other_index, :]  # [..., N, N-1, A]
        return others.movedim(-3, 0)

    def model_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The world model's input ``[o_i, a_i, a_-i]`` of every agent, ``[N, B, D + N*A]``,
        from ``obs [B, N, D]`` and the joint ``action [B, N, A]`` (own action first)."""
        own, others = action.transpose(0, 1), self.other_actions(action)
        return torch.cat((obs.transpose(0, 1), self.joint_of(own, others)), dim=-1)

    @torch.no_grad()
    def predicted_others(self, o: torch.Tensor) -> torch.Tensor:
        """The opponent model's mean actions of the others from each agent's own
        observation: ``o [N, R, D]`` (seed-batched, the seeds' rows) -> ``[N, R, N-1, A]``.
        No gradient: the encoder does not train the opponent model."""
        assert self.opponent is not None
        lay = self.layout
        mean, _ = self.opponent(lay.grouped(o))  # [N, R, N-1, A] ([S, N, R_s, N-1, A])
        return lay.ungrouped(mean)

    # ----------------------------------------------------------------- imagine
    @torch.no_grad()
    def imagine(
        self,
        obs: torch.Tensor,
        z_roll: torch.Tensor,
        policy: PolicyFn,
        horizon: int,
        active: list[bool] | None = None,
    ) -> torch.Tensor:
        """Imagined trajectory from real ``obs [N, E, D]`` -> ``tau_hat [N, E, H+1, F]``.

        Step 0 is the real observation; steps 1..H (``horizon``) are predicted by the
        dynamics model under the agent's own action (``policy`` on ``[o, z_roll]``) and the
        opponent models' actions. Seed-batched: ``obs`` and ``z_roll`` on the seeds' rows
        (``[N, S * E, ...]``), each seed's models on its own rows and its draws from its own
        generator (``active``: the seeds that draw, as in ``Algorithm.seed_noise``);
        ``tau_hat`` on the rows.
        """
        cfg, lay, dyn = self.cfg, self.layout, self.dynamics
        assert dyn is not None  # built wherever a reading imagines
        n, e, _ = obs.shape
        s, a = self.seeds, self.spec.action_dim
        rows = lay.per_seed(e)  # each seed's rows
        o = obs
        steps = []
        for k in range(horizon + 1):
            x = lay.grouped(torch.cat((o, z_roll), dim=-1))  # [N, E, .] ([S, N, E_s, .])
            eps = self.seed_noise((s, n, rows, a), active)  # None: an ordinary run
            own = lay.ungrouped(policy(x, eps))  # [N, E, A]
            others = None
            if self.opponent is not None:
                mean_only = cfg.opponent_actions == "mean"
                eps = None if mean_only else self.seed_noise((s, n, rows, n - 1, a), active)
                others = lay.ungrouped(
                    self.opponent.sample(lay.grouped(o), deterministic=mean_only, eps=eps)
                )  # [N, E, N-1, A]
            joint = self.joint_of(own, others)  # [N, E, N*A]
            steps.append(torch.cat((o, joint), dim=-1))
            if k == horizon:
                break
            # [M, N, E, D] ([S, M, N, E_s, D] seed-batched): the members' predictions
            mu, std = dyn.predict_delta(lay.grouped(torch.cat((o, joint), dim=-1)))
            if cfg.propagation == "ensemble_mean":
                delta = mu.mean(-4)
            else:
                delta, std = self._one_member(mu, std, active)
                if cfg.propagation == "random_member":
                    noise = self.seed_noise(tuple(delta.shape), active)
                    delta = delta + std * (torch.randn_like(delta) if noise is None else noise)
            o = o + lay.ungrouped(delta)
        return torch.stack(steps, dim=2)

    def _one_member(
        self, mu: torch.Tensor, std: torch.Tensor, active: list[bool] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A random member's prediction for every agent and row (TS-inf propagation):
        ``mu, std [M, N, E, D]`` -> ``[N, E, D]`` each (seed-batched ``[S, M, N, E_s, D]`` ->
        ``[S, N, E_s, D]``, each seed's choice from its own generator)."""
        m = mu.shape[-4]
        shape = (*mu.shape[:-4], 1, *mu.shape[-3:-1], 1)  # [(S,) 1, N, E, 1]
        drawn = self.seed_randint(m, shape, active)  # None: an ordinary run
        if drawn is None:
            drawn = torch.randint(0, m, shape, device=mu.device)
        member = drawn.expand(*shape[:-1], mu.shape[-1])
        return mu.gather(-4, member).select(-4, 0), std.gather(-4, member).select(-4, 0)

    # --------------------------------------------------------------------- fit
    def fit(self, batch: Batch, dynamics: bool = True) -> dict[str, torch.Tensor]:
        """One gradient step (``opt``) on the real transitions ``batch``: the dynamics NLL
        (Eq. 7), the opponent loss (Eq. 9) and the reward models' squared error, and their
        metrics (seed-batched: on the seeds' rows, each seed's models on its own, metrics
        ``[S]``). ``dynamics=False``: the opponent models only (Adam skips the parameters
        that get no gradient)."""
        cfg, lay, opt = self.cfg, self.layout, self.opt
        assert opt is not None
        o = batch.obs.transpose(0, 1)  # [N, B, D]
        others = self.other_actions(batch.action)  # [N, B, N-1, A]
        if not dynamics:
            assert others is not None
            opp_loss, out = self._opponent_loss(o, others)
            opt.zero_grad(set_to_none=True)
            opp_loss.backward()
            opt.step()
            return out
        dyn = self.dynamics
        assert dyn is not None  # built wherever the dynamics trains
        x = self.model_input(batch.obs, batch.action)  # [N, B, D + N*A]
        x_rows, delta = x, batch.next_obs.transpose(0, 1) - o
        # Seed-batched, the models take [S, N, B, ...] (``SeedLayout.model_groups``).
        x, delta = lay.model_groups(x), lay.model_groups(delta)
        dyn.in_norm.update(x.reshape(-1, *x.shape[-2:]))
        dyn.out_norm.update(delta.reshape(-1, *delta.shape[-2:]))
        b, m = x.shape[-2], cfg.ensemble_size
        member_index = None  # [M, B] ([S, M, B]: each seed's resample from its generator)
        if cfg.bootstrap:
            member_index = self.seed_randint(b, (self.seeds, m, b))  # None: an ordinary run
            if member_index is None:
                member_index = torch.randint(0, b, (m, b), device=x.device)
        dyn_loss, nll = dyn.loss(x, delta, member_index)  # nll [N] ([S, N])
        loss = dyn_loss
        out = {"losses/dynamics_nll": nll.mean(-1)}
        if self.opponent is not None and others is not None:  # (others: None without one)
            opp_loss, opp_metrics = self._opponent_loss(o, others)
            loss = loss + opp_loss
            out.update(opp_metrics)
        if self.reward_model is not None:  # r_i(o_i, a, o_i'), squared error
            xr = torch.cat((x_rows, batch.next_obs.transpose(0, 1)), dim=-1)  # [N, B, in]
            r_pred = lay.stacked_call(self.reward_model, xr)[..., 0]  # [N, B] ([S, N, B])
            r = lay.grouped(batch.reward.transpose(0, 1))
            reward_loss = ((r_pred - r) ** 2).mean(-1).sum(-1)  # scalar ([S])
            loss = loss + reward_loss.sum()
            out["losses/reward_model"] = reward_loss.detach() / self.spec.num_agents
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return out

    def _opponent_loss(
        self, o: torch.Tensor, others: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The opponent models' loss (Eq. 9) on ``o [N, B, D]`` and the others' real actions
        ``others [N, B, N-1, A]``, and its metrics (per agent ``[N]``, ``[S, N]``)."""
        assert self.opponent is not None
        lay = self.layout
        opp_loss, per_agent = self.opponent.loss(
            lay.grouped(o), lay.grouped(others), self.cfg.opponent_rho
        )
        out = {"losses/opponent": per_agent.mean(-1)}
        for i, name in enumerate(self.spec.agents):
            out[f"losses/opponent/{name}"] = per_agent[..., i]
        return opp_loss, out

    # ------------------------------------------------------------- model steps
    def predict_next_obs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every agent's next observation ``[B, N, D]`` from its own dynamics ensemble, under
        the joint ``action [B, N, A]``: a sample of one member per row (its mean with
        ``model_step="mean"``), the same member for every agent of a row
        (``DynamicsEnsemble.sample_one_member``). Seed-batched: on the
        seeds' rows, each seed's rows dealt to its members from its own generator."""
        dyn, lay = self.dynamics, self.layout
        assert dyn is not None  # built wherever model data is made
        x = self.model_input(obs, action)  # [N, B, D + N*A]
        sample = self.cfg.model_step == "sample"
        s, n, rows = self.seeds, self.spec.num_agents, lay.per_seed(x.shape[1])
        m = self.cfg.ensemble_size
        # Seed-batched, each seed's deal and noise from its generator; None: an ordinary
        # run, whose ensemble draws them from the global generator.
        perm = self.seed_randperm(rows)
        noise = self.seed_noise((s, m, n, -(-rows // m), self.spec.obs_dim)) if sample else None
        x = lay.model_groups(x)  # [N, B, in] ([S, N, B_s, in])
        delta = dyn.sample_one_member(x, perm, noise, sample=sample)
        return obs + lay.ungrouped(delta).transpose(0, 1)

    def model_rewards(self, obs, action, next_obs, next_state) -> torch.Tensor:
        """``[B, N]`` rewards of model transitions (``model_reward``): the reward models'
        r_i(o_i, a, o_i'), or the scenario's rule on ``next_state``; seed-batched on the
        seeds' rows, each seed's reward models on its own."""
        if self.reward_model is None:
            return self.spec.reward_rule(next_state)
        x = torch.cat((self.model_input(obs, action), next_obs.transpose(0, 1)), dim=-1)
        r = self.layout.stacked_call(self.reward_model, x)[..., 0]  # [N, B] ([S, N, B])
        return self.layout.ungrouped(r).transpose(0, 1)


class WorldModelPart(SeedRows):
    """MIRA's world model (``self.world_model``): building it, when it fits, and the
    trajectory features it feeds to the encoder (mixed into ``MIRA``)."""

    def _build_world_model(
        self, spec: EnvSpec, cfg: MIRAConfig, seeds: int
    ) -> tuple[DynamicsEnsemble | None, OpponentModel | None, torch.Tensor]:
        """The rollout length H, the dynamics ensemble and the opponent models, and each
        agent's observation mask ``[N, D]``. Both networks are constructed in every reading
        (their initial draws are part of every run's random stream); each is kept only
        where something reads it: the dynamics ensemble where the world model trains
        (``trains_world_model``), the opponent models also where the history input shows
        their predictions (``history_others="predicted"``)."""
        stack = max(seeds, 1)
        n, a, d = spec.num_agents, spec.action_dim, spec.obs_dim
        # Each agent's imagined rollout length: H, or with rollout_horizon=auto its own
        # choice from its model's error (1 until the first choice); checkpointed.
        self.auto_horizon = cfg.rollout_horizon == "auto"
        self.horizon = cfg.max_rollout_horizon if self.auto_horizon else int(cfg.rollout_horizon)
        start = 1 if self.auto_horizon else self.horizon
        shape = (seeds, n) if seeds else (n,)  # [N] ([S, N] seed-batched)
        self.register_buffer("agent_horizon", torch.full(shape, start, dtype=torch.long))
        obs_mask = torch.zeros(n, d)
        for i, width in enumerate(spec.obs_dims):
            obs_mask[i, :width] = 1.0
        dynamics: DynamicsEnsemble | None = DynamicsEnsemble(
            cfg.ensemble_size, n, d, n * a, cfg.model_hidden, obs_mask, seeds=seeds
        )
        if not self.source.trains_world_model(cfg.world_model, cfg.model_data):
            dynamics = None  # its draws are made; nothing reads it
        # With a single learning agent there are no opponents to model (a_-i is empty).
        opponent = (
            OpponentModel(n, d, a, cfg.model_hidden, *spec.action_box(), seeds=stack)
            if n > 1
            else None
        )
        reads_opponent = self.source.trains_world_model(cfg.world_model, cfg.model_data) or (
            self.source.reads_history and cfg.history_others == "predicted"
        )
        if not reads_opponent:
            opponent = None  # its draws are made; nothing reads it
        return dynamics, opponent, obs_mask

    # The world model's parts and functions, under the names the probes and targets read.
    @property
    def dynamics(self) -> DynamicsEnsemble | None:
        """The dynamics ensemble (None where nothing reads it)."""
        return self.world_model.dynamics

    @property
    def opponent(self) -> OpponentModel | None:
        """The opponent models (None with one learning agent, or where nothing reads them)."""
        return self.world_model.opponent

    @property
    def reward_model(self) -> StackedMLP | None:
        """The reward models (model data with ``model_reward=model`` only)."""
        return self.world_model.reward_model

    @property
    def model_opt(self) -> torch.optim.Optimizer | None:
        """The world model's optimiser (None where it has nothing to train)."""
        return self.world_model.opt

    def joint_of(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        """``WorldModel.joint_of``."""
        return self.world_model.joint_of(own, others)

    def joint_of_steps(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        """``WorldModel.joint_of_steps``."""
        return self.world_model.joint_of_steps(own, others)

    def other_actions(self, actions: torch.Tensor) -> torch.Tensor | None:
        """``WorldModel.other_actions``."""
        return self.world_model.other_actions(actions)

    def model_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``WorldModel.model_input``."""
        return self.world_model.model_input(obs, action)

    def predicted_others(self, o: torch.Tensor) -> torch.Tensor:
        """``WorldModel.predicted_others``."""
        return self.world_model.predicted_others(o)

    def imagine(
        self, obs: torch.Tensor, z_roll: torch.Tensor, active: list[bool] | None = None
    ) -> torch.Tensor:
        """``WorldModel.imagine`` from real ``obs [N, E, D]`` over H steps, the actors
        acting with ``z_roll`` -> ``tau_hat [N, E, H+1, F]``."""
        return self.world_model.imagine(obs, z_roll, self._actor_sample, self.horizon, active)

    def _actor_sample(self, x: torch.Tensor, eps: torch.Tensor | None) -> torch.Tensor:
        """A sample of every current actor on ``x [N, E, D + Z]`` (``[S, N, E_s, .]``)."""
        return self.actor.sample(x, eps=eps)[0]

    def predict_next_obs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``WorldModel.predict_next_obs``: ``obs [B, N, D]``, ``action [B, N, A]`` ->
        ``[B, N, D]``."""
        return self.world_model.predict_next_obs(obs, action)

    def model_rewards(self, obs, action, next_obs, next_state) -> torch.Tensor:
        """``WorldModel.model_rewards``: ``[B, N]``."""
        return self.world_model.model_rewards(obs, action, next_obs, next_state)

    @property
    def trains_world_model(self) -> bool:
        """The world model trains (``world_model``): never for the noise control; with
        ``auto`` only when z is read from imagined rollouts or it makes model data."""
        return self.source.trains_world_model(self.mcfg.world_model, self.mcfg.model_data)

    @property
    def trains_opponent_model(self) -> bool:
        """The opponent models train: with the world model, or alone where only they are
        read (``history_others="predicted"`` on the ``history`` input)."""
        if self.trains_world_model:
            return self.opponent is not None
        return (
            self.opponent is not None
            and self.source.reads_history
            and self.mcfg.history_others == "predicted"
        )

    def fit_world_model(self, real: Batch, updates: int) -> dict[str, torch.Tensor]:
        """Algorithm 1, lines 13 and 17, every ``model_every`` updates: the dynamics NLL
        (Eq. 7) and opponent loss (Eq. 9) on the real transitions ``real``, where anything
        reads them (``trains_world_model``); the opponent models alone where only they are
        read (``history_others=predicted`` on the history input)."""
        if updates % self.mcfg.model_every != 0:
            return {}
        if self.trains_world_model:
            return self._model_step(real)
        if self.trains_opponent_model:
            return self._model_step(real, dynamics=False)
        return {}

    def _model_step(self, batch: Batch, dynamics: bool = True) -> dict[str, torch.Tensor]:
        """One world-model gradient step on the real transitions ``batch``
        (``WorldModel.fit``; the dynamics only where it is built), counted."""
        out = self.world_model.fit(batch, dynamics and self.world_model.dynamics is not None)
        self._model_steps += 1
        return out

    # ------------------------------------------------------------ trajectories
    def trajectory_features(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Real windows ``obs [B, L, N, D]``, ``actions [B, L, N, A]`` -> ``tau [N, B, L, F]``
        with the others' real actions (the ``real`` input's future window, and
        ``history_others="true"``)."""
        o = obs.movedim(2, 0)  # [N, B, L, D]
        own = actions.movedim(2, 0)  # [N, B, L, A]
        return torch.cat((o, self.joint_of_steps(own, self.other_actions(actions))), dim=-1)

    def history_features(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """What a history input shows of real windows ``obs [B, L, N, D]``, ``actions [B, L,
        N, A]`` -> ``tau [N, B, L, D + N*A]``: agent i's own o_i and a_i, and in the others'
        slots what ``history_others`` allows (0, the opponent model's prediction from o_i,
        or the real actions). The width stays D + N*A whatever it says, so that the
        imagined part of ``history+imagined`` (whose others come from the opponent model)
        lines up with the past."""
        mode = self.mcfg.history_others
        if mode == "true" or self.world_model.other_index is None:
            return self.trajectory_features(obs, actions)
        o = obs.movedim(2, 0)  # [N, B, L, D]
        own = actions.movedim(2, 0)  # [N, B, L, A]
        n, b, length, _ = o.shape
        if mode == "none":
            others = own.new_zeros(n, b, length, n - 1, own.shape[-1])
        else:  # predicted: a_-i from o_i only, so the input stays decentralised
            others = self.predicted_others(o.flatten(1, 2)).unflatten(1, (b, length))
        return torch.cat((o, self.joint_of_steps(own, others)), dim=-1)

    @torch.no_grad()
    def _choose_horizons(self, ahead: Batch) -> None:
        """``rollout_horizon=auto``: each agent's H from its k-step error on the real
        windows ``ahead`` (starting at the sampled transitions), judged against its
        observations' variance (``diagnostics.select_horizon``)."""
        errors = k_step_errors(self, ahead, self.horizon, per_agent=True)  # [H, N] ([S, H, N])
        first = self._seeded(ahead.obs[:, 0])  # [B, N, D] ([S, B, N, D])
        scale = observation_scale(first, self.world_model.obs_mask)  # [N] ([S, N])
        self.agent_horizon.copy_(select_horizon(errors, scale, self.mcfg.horizon_threshold))

    # -------------------------------------------------------------- model data
    def state_of(self, obs: torch.Tensor) -> torch.Tensor:
        """The global state ``[B, S]`` of the world the agents' observations ``obs [B, N, D]``
        describe (``EnvSpec.state_from_obs``: least squares where they disagree)."""
        return self.spec.state_from_obs(obs)

    def observations_of(self, state: torch.Tensor) -> torch.Tensor:
        """The learners' (padded) observations ``[B, N, D]`` in a global state ``[B, S]``."""
        return state[:, self.obs_index] * self.obs_mask
