"""MAMBPO: MASAC trained mostly on a learned world model's transitions (Willemsen,
Coppola and de Croon 2021, "MAMBPO: Sample-efficient multi-robot reinforcement
learning using learned world models").

MASAC's actors and critics (``mira_marl.algos.masac``, unchanged), plus:

* a centralised dynamics ensemble over the global state, ``p(s' - s | s, a)``: M
  Gaussian networks, each member trained on its own bootstrap resample (the state here
  is every agent's observation side by side, so the learners' observations are read
  off a predicted state with ``EnvSpec.state_obs_index``);
* a reward model per agent, ``r_i(s, a, s')`` (squared error), or, with
  ``reward="rule"``, the scenario's own reward rule applied to the predicted state;
* branched rollouts: from real replay states, ``rollout_length`` steps under the current
  actors (every action a sample of the policy), each next state drawn from one member
  picked at random per row (PETS' TS1), cut at the episode's step limit. The runner
  stores them in a model buffer and builds every update batch from ``real_ratio`` real
  transitions and the rest model transitions (``ModelDataSpec``).

The runner owns the schedule: it trains the model every ``model_train_every`` vector
steps, rolls out every ``rollout_every``, and mixes the batches; this class only says
how (``model_data_spec``) and does each step (``model_update``, ``model_transitions``).
Defaults follow MAMBPO's published MPE configuration where it gives one; where ours
differs, the field says why (docs/baselines.md, "MAMBPO").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Self

import torch

from mira_marl.algos.base import (
    Capabilities,
    EnvSpec,
    ModelDataSpec,
    check_model_data_spec,
)
from mira_marl.algos.branched import branched_rollout
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.algos.probes import select_horizon
from mira_marl.algos.registry import config_group, register
from mira_marl.core.buffers import Batch, split_rows
from mira_marl.core.models import DynamicsEnsemble
from mira_marl.core.nn import StackedMLP
from mira_marl.core.validation import (
    check_choice,
    check_int_or_auto,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)


@dataclass
class MAMBPOConfig:
    """MAMBPO's world-model and model-data settings (the soft actor-critic ones are the
    masac group's)."""

    ensemble_size: int = 10
    """Dynamics networks in the ensemble (MAMBPO: 10)."""
    model_hidden: tuple[int, ...] = (200, 200, 200, 200)
    """Hidden widths of every dynamics network (MAMBPO: 4 x 200)."""
    reward_hidden: tuple[int, ...] = (200, 200)
    """Hidden widths of each agent's reward network."""
    lr_model: float = 1e-2
    """Adam learning rate of the dynamics and reward models (MAMBPO: 0.01)."""
    weight_decay: float = 1e-3
    """L2 penalty of the model optimiser (MAMBPO's l2_norm: 0.001)."""
    model_train_every: int = 32
    """Vector steps between model training rounds (MAMBPO retrains every 250 env steps;
    32 vector steps of 8 envs are 256)."""
    model_train_steps: int = 64
    """Gradient steps per training round, each on ``model_batch`` real transitions: 2 per
    vector step on average, MIRA's model rate (MAMBPO trains up to 15 epochs over the
    whole replay with early stopping, thousands of steps per round; a fixed budget keeps
    the cost bounded on a CPU)."""
    model_batch: int = 256
    """Real transitions per model gradient step (MAMBPO: 256)."""
    rollout_every: int = 1
    """Vector steps between branched rollouts (MAMBPO: before every update step)."""
    rollout_batch: int = 256
    """Start states per branched rollout, drawn uniformly from the real replay."""
    rollout_length: int | Literal["auto"] = 1
    """Model steps per branched rollout (MAMBPO's MPE configuration: 1); ``auto``: the
    largest k whose open-loop k-step error of the state model stays at most
    ``horizon_threshold`` of the state's variance, at most ``max_rollout_length``,
    re-chosen every ``horizon_every`` updates on real replay windows (1 until then)."""
    max_rollout_length: int = 10
    """With ``rollout_length=auto``: the longest rollout."""
    horizon_threshold: float = 0.1
    """With ``rollout_length=auto``: the k-step error allowed, as a fraction of the
    state's variance (``diagnostics.select_horizon``)."""
    horizon_every: int = 500
    """With ``rollout_length=auto``: updates between two choices of the length."""
    model_buffer_size: int = 20_000
    """Model transitions kept, newest first (MAMBPO keeps only its latest rollouts,
    2,000 per update step)."""
    real_ratio: float = 0.1
    """Fraction of real transitions in every update batch (MAMBPO on MPE: 0.1)."""
    reward: Literal["model", "rule"] = "model"
    """Rewards of model transitions: ``model``, the learned ``r_i(s, a, s')`` (MAMBPO
    learns its reward, and it needs nothing from the env); ``rule``, the scenario's
    reward rule applied to the predicted state (exact, so that only dynamics error
    remains; needs ``VecEnv.reward_rule``)."""
    first_action: Literal["policy", "replay"] = "policy"
    """The first action of a branched rollout: a sample of the current policy (MAMBPO's
    ``diverse=True``) or the replayed one (later steps always use the policy)."""
    bootstrap: bool = True
    """Give each ensemble member its own bootstrap resample of every model batch."""
    nll_beta: float = 0.0
    """beta-NLL (Seitzer et al. 2022): weight each state entry's Gaussian NLL by its
    predicted variance to the power ``nll_beta`` (detached); 0 is the plain NLL (MAMBPO,
    PETS). Under the plain NLL the ensemble explains away the predators' own velocity
    change as variance (docs/baselines.md, "MAMBPO")."""
    model_step: Literal["sample", "mean"] = "sample"
    """How a model step draws the next state from its row's ensemble member (TS1 picks the
    member either way): ``sample``, a draw of the member's Gaussian (MBPO, MAMBPO);
    ``mean``, the member's predicted mean, without the Gaussian's noise, so that a model
    step adds no aleatoric noise to the rollout (the members still disagree)."""
    model_activation: Literal["relu", "silu", "leaky_relu"] = "relu"
    """Hidden-layer activation of the dynamics networks. MAMBPO's reference code has
    LeakyReLU after BatchNorm, MBPO Swish (``silu``); with ReLU and the plain NLL the
    4 x 200 ensemble does not fit the velocity change (docs/baselines.md, "MAMBPO")."""

    def validate(self, where: str = "mambpo.") -> None:
        check_ints(
            self,
            where,
            {
                "ensemble_size": 1,
                "model_train_every": 1,
                "model_train_steps": 1,
                "model_batch": 1,
                "rollout_every": 1,
                "rollout_batch": 1,
                "model_buffer_size": 1,
                "max_rollout_length": 1,
                "horizon_every": 1,
            },
        )
        check_int_or_auto(self, where, "rollout_length")
        check_positive(self, where, "horizon_threshold")
        check_widths(self, where, "model_hidden")
        check_widths(self, where, "reward_hidden")
        check_positive(self, where, "lr_model")
        check_nonnegative(self, where, "weight_decay", "nll_beta")
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"{where}real_ratio must be in [0, 1], got {self.real_ratio}")
        check_choice(self, where, "reward", ("model", "rule"))
        check_choice(self, where, "first_action", ("policy", "replay"))
        check_choice(self, where, "model_activation", ("relu", "silu", "leaky_relu"))
        check_choice(self, where, "model_step", ("sample", "mean"))


config_group(
    "mambpo",
    MAMBPOConfig,
    "MAMBPO's world model and model data (its soft actor-critic settings are masac's).",
)


class MAMBPO(MASAC):
    name: ClassVar[str] = "mambpo"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=False, model_data=True, seed_batch=True
    )
    config_cls: ClassVar[type] = MAMBPOConfig

    obs_index: torch.Tensor
    obs_mask: torch.Tensor
    model_rounds: torch.Tensor
    rollout_steps: torch.Tensor

    def __init__(
        self,
        spec: EnvSpec,
        sac: MASACConfig,
        cfg: MAMBPOConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        cfg.validate()
        check_model_data_spec(spec, "mambpo.", "reward", cfg.reward, assemble=False)
        super().__init__(spec, sac, device=device, compile=False, seeds=seeds)
        self.mcfg = cfg
        n, a, s = spec.num_agents, spec.action_dim, spec.state_dim
        # Seed-batched (seeds S > 0): S dynamics ensembles and S sets of reward models in
        # stacked networks, seed outermost; every input has a leading [S].
        stack = max(seeds, 1)
        # One "agent" group: the model is centralised over the global state.
        self.dynamics = DynamicsEnsemble(
            cfg.ensemble_size,
            1,
            s,
            n * a,
            cfg.model_hidden,
            torch.ones(1, s),
            cfg.nll_beta,
            cfg.model_activation,
            seeds=seeds,
        )
        # r_i(s, a, s'), [S * N] groups seed-batched
        self.reward_model = StackedMLP(stack * n, 2 * s + n * a, cfg.reward_hidden, 1)
        index = spec.state_obs_index
        assert index is not None  # check_model_data_spec refused an env without one
        self.register_buffer("obs_index", index.clamp(min=0))  # [N, D]
        self.register_buffer("obs_mask", (index >= 0).float())  # [N, D]
        self.reward_rule = spec.reward_rule if cfg.reward == "rule" else None
        self.register_buffer("model_rounds", torch.zeros((), dtype=torch.long))
        # The rollout length in use: fixed, or (auto) chosen from the model's k-step error.
        self.auto_length = cfg.rollout_length == "auto"
        length = 1 if self.auto_length else int(cfg.rollout_length)
        # [] ([S] seed-batched: each seed's own length)
        self.register_buffer("rollout_steps", torch.full((seeds,) if seeds else (), length))
        self._updates = 0
        self.to(device)
        params = list(self.dynamics.parameters()) + list(self.reward_model.parameters())
        # Seed-batched: the foreach kernel, exact per element wherever it sits (``Algorithm.adam``).
        kernel: dict[str, Any] = {"foreach": True} if seeds else {"fused": True}
        self.model_opt = torch.optim.Adam(
            params, lr=cfg.lr_model, weight_decay=cfg.weight_decay, **kernel
        )
        if compile:
            self._critic_loss_fn = torch.compile(self._critic_loss, fullgraph=True)
            self._actor_loss_fn = torch.compile(self._actor_loss, fullgraph=True)
        self._model_steps = 0

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {**super().optimizers(), "model": self.model_opt}

    def model_data_spec(self) -> ModelDataSpec:
        c = self.mcfg
        return ModelDataSpec(
            train_every=c.model_train_every,
            train_steps=c.model_train_steps,
            train_batch=c.model_batch,
            rollout_every=c.rollout_every,
            rollout_batch=c.rollout_batch,
            buffer_size=c.model_buffer_size,
            real_ratio=c.real_ratio,
        )

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        self._updates += 1
        metrics = super().update(batch, windows)
        if self.auto_length:
            metrics["model/horizon"] = self.rollout_steps.float()
        return metrics

    # The update and model-step counters schedule the length's choice and the model's
    # rounds: checkpointed, and handed to each seed's instance (which diagnoses on them).
    def train_state(self) -> dict[str, Any]:
        return {**super().train_state(), "updates": self._updates, "model_steps": self._model_steps}

    def load_train_state(self, state: dict[str, Any]) -> None:
        super().load_train_state(state)
        self._updates = int(state.get("updates", 0))
        self._model_steps = int(state.get("model_steps", 0))

    def seed_train_state(self, index: int, like: Self) -> dict[str, Any]:
        out = super().seed_train_state(index, like)
        out["updates"], out["model_steps"] = self._updates, self._model_steps
        return out

    def load_seed_train_states(self, states: list[dict[str, Any]]) -> None:
        super().load_seed_train_states(states)
        self._updates = int(states[0].get("updates", 0))
        self._model_steps = int(states[0].get("model_steps", 0))

    def take_diagnoses(self, likes: list[Self]) -> None:
        """Seed-batched ``rollout_length=auto``: each seed's length, chosen by its own
        instance's diagnosis."""
        if self.auto_length:
            self.rollout_steps.copy_(torch.stack([like.rollout_steps for like in likes]))

    def diagnostics_request(self) -> tuple[int, int, int] | None:
        if not self.auto_length or self._updates % self.mcfg.horizon_every:
            return None
        return 1024, 0, self.mcfg.max_rollout_length + 1

    @torch.no_grad()
    def diagnose(self, windows: Batch) -> dict[str, torch.Tensor]:
        """``rollout_length=auto``: the open-loop k-step error of the state model under the
        real joint actions, judged against the state's variance, picks the length."""
        state, valid = windows.state, windows.valid_steps()  # [B, L, S], [B, L]
        s_hat, errors = state[:, 0], []
        for k in range(1, state.shape[1]):
            s_hat = self._mean_step(s_hat, windows.action[:, k - 1])
            sq = (s_hat - state[:, k]).pow(2).mean(-1)  # [B]
            ok = valid[:, k]
            errors.append(sq[ok].mean() if bool(ok.any()) else sq.new_tensor(float("nan")))
        err = torch.stack(errors)[:, None]  # [K, 1]
        scale = state[:, 0].var(0, unbiased=False).mean()[None]  # [1]
        self.rollout_steps.copy_(select_horizon(err, scale, self.mcfg.horizon_threshold)[0])
        return {f"model/k_step_error/{k}": e for k, e in enumerate(err[:, 0], start=1)}

    def _mean_step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mu, _ = self.dynamics.predict_delta(self._model_input(state, action))  # [M, 1, B, S]
        return state + mu.mean(0)[0]

    # ------------------------------------------------------------------ the model
    # Every method takes a leading seed dim when seed-batched ([S, B, ...]).
    def observations_of(self, state: torch.Tensor) -> torch.Tensor:
        """The learners' (padded) observations ``[B, N, D]`` in a global state ``[B, S]``."""
        return state[..., self.obs_index] * self.obs_mask  # [B, N, D]

    def _model_input(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``[1, B, S + N*A]`` (seed-batched ``[S, 1, B, .]``): one "agent", the world."""
        return torch.cat((state, action.flatten(-2)), dim=-1).unsqueeze(-3)

    def predict(
        self, state: torch.Tensor, action: torch.Tensor, active: list[bool] | None = None
    ) -> torch.Tensor:
        """A next state ``[B, S]`` for ``state [B, S]`` and joint ``action [B, N, A]``: a sample
        of one ensemble member per row (TS1), or its mean with ``model_step="mean"``. Rows
        are dealt to the members by a random permutation, so each member computes only its
        own share of the batch. Seed-batched, ``active``: the seeds that draw
        (``Algorithm.seed_noise``)."""
        x = self._model_input(state, action)
        sample = self.mcfg.model_step == "sample"
        if not self.seeds:
            return state + self.dynamics.sample_one_member(x, sample=sample)[0]
        s, b, m = self.seeds, state.shape[1], self.mcfg.ensemble_size
        perm = self.seed_randperm(b, active)  # a seed that does not draw: a valid deal still
        noise = self.seed_noise((s, m, 1, -(-b // m), state.shape[-1]), active) if sample else None
        return state + self.dynamics.sample_one_member(x, perm, noise, sample=sample)[:, 0]

    def _reward_models(self, x: torch.Tensor) -> torch.Tensor:
        """Every agent's reward model on ``x [B, in]`` (``[S, B, in]``) -> ``[N, B]``
        (``[S, N, B]``)."""
        n, b = self.spec.num_agents, x.shape[-2]
        lead = x.shape[:-2]
        rows = x.unsqueeze(-3).expand(*lead, n, b, x.shape[-1]).reshape(-1, b, x.shape[-1])
        return self.reward_model(rows)[..., 0].view(*lead, n, b)

    def rewards(self, state, action, next_state) -> torch.Tensor:
        """``[B, N]`` rewards of model transitions (reward model or the scenario's rule)."""
        if self.reward_rule is not None:
            flat = next_state.reshape(-1, next_state.shape[-1])
            return self.reward_rule(flat).view(*next_state.shape[:-1], -1)
        x = torch.cat((state, action.flatten(-2), next_state), dim=-1)  # [B, 2S + N*A]
        return self._reward_models(x).transpose(-1, -2)  # [B, N]

    def model_update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One step of the dynamics NLL (Eq. 7's form, summed over members, each on its own
        bootstrap resample) and the reward models' squared error, on real transitions
        (seed-batched: every seed's own batch, metrics ``[S]``)."""
        x = self._model_input(batch.state, batch.action)  # [1, B, in]
        delta = (batch.next_state - batch.state).unsqueeze(-3)  # [1, B, S]
        self.dynamics.in_norm.update(x.reshape(-1, *x.shape[-2:]))
        self.dynamics.out_norm.update(delta.reshape(-1, *delta.shape[-2:]))
        b, m = x.shape[-2], self.mcfg.ensemble_size
        index = None  # [M, B] ([S, M, B]): each member's bootstrap resample
        if self.mcfg.bootstrap and self.seeds:
            index = self.seed_randint(b, (self.seeds, m, b))
        elif self.mcfg.bootstrap:
            index = torch.randint(0, b, (m, b), device=x.device)
        dyn_loss, nll = self.dynamics.loss(x, delta, index)  # nll [1] ([S, 1])
        n = self.spec.num_agents
        rx = torch.cat((batch.state, batch.action.flatten(-2), batch.next_state), dim=-1)
        r_pred = self._reward_models(rx)  # [N, B] ([S, N, B])
        reward_loss = ((r_pred - batch.reward.transpose(-1, -2)) ** 2).mean(-1).sum(-1)
        self.model_opt.zero_grad(set_to_none=True)
        (dyn_loss + reward_loss.sum()).backward()
        self.model_opt.step()
        self._model_steps += 1
        if self._model_steps % self.mcfg.model_train_steps == 0:
            self.model_rounds += 1
        with torch.no_grad():
            mu, _ = self.dynamics.predict_delta(x)  # [M, 1, B, S] ([S, M, 1, B, S])
            err = (mu.mean(-4)[..., 0, :, :] - delta[..., 0, :, :]).pow(2)  # [B, S] ([S, B, S])
            state_err = err.flatten(-2).mean(-1).sqrt()
        return {
            "losses/dynamics_nll": nll.mean(-1),
            "losses/reward_model": reward_loss.detach() / n,
            "model/state_rmse": state_err,
        }

    @torch.no_grad()
    def model_transitions(self, start: Batch) -> Batch | list[Batch] | None:
        """``rollout_length`` model steps from each real start state under the current
        actors; rows past the episode's step limit are dropped, the last step of an
        episode is marked truncated. None before the first full training round.
        Seed-batched (``start`` ``[S, B]``): one batch per seed, from its own models, each
        seed's rollout as long as its own ``rollout_steps`` (a seed past its length draws
        nothing more)."""
        if int(self.model_rounds) == 0:
            return None
        cfg, limit = self.mcfg, self.spec.max_episode_steps
        state = start.state  # [B, S]
        t = start.extra.get("episode_step")
        t = torch.zeros_like(state[..., 0], dtype=torch.long) if t is None else t  # [B]
        lengths = self.rollout_steps.reshape(-1).tolist()  # [1] ([S])

        def going(j: int) -> list[bool] | None:  # seed-batched: the seeds still rolling out
            return [j < length for length in lengths] if self.seeds else None

        def policy(j: int, obs: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
            if not self.seeds:
                return self.act(obs, state)  # a sample of every current policy
            # as act, drawn only by the seeds still rolling out
            x = obs.transpose(-3, -2)  # [S, N, B, D]
            eps = self.seed_noise((*x.shape[:-1], self.spec.action_dim), going(j))
            return self.actor.sample(x, eps=eps)[0].transpose(-3, -2)

        def model_step(j, obs, state, action) -> tuple[torch.Tensor, torch.Tensor]:
            # (an ordinary run calls predict as it always has: the oracle test replaces it)
            next_state = (
                self.predict(state, action, going(j)) if self.seeds else self.predict(state, action)
            )
            return self.observations_of(next_state), next_state

        def reward(obs, state, action, next_obs, next_state) -> torch.Tensor:
            return self.rewards(state, action, next_state)

        def collect(j: int, step: list[torch.Tensor]) -> tuple[list[torch.Tensor], dict]:
            # t + j: the env step this transition would be in its episode (seed-batched:
            # on the seeds' rows, each row tagged with its seed, the idle seeds' dropped)
            active = going(j)
            if active is None:
                return step, {}
            b = t.shape[1]
            keep = torch.tensor(active, device=t.device).repeat_interleave(b)
            seed = torch.arange(self.seeds, device=t.device).repeat_interleave(b)
            return [v.flatten(0, 1)[keep] for v in step], {"seed": seed[keep]}

        made = branched_rollout(
            start.obs,
            state,
            t,
            max(lengths),
            limit,
            policy,
            model_step,
            reward,
            collect,
            first_action=start.action if cfg.first_action == "replay" else None,
        )
        return split_rows(made, "seed", self.seeds) if self.seeds else made


register(
    "mambpo",
    MAMBPO,
    group="mambpo",
    reads=("masac",),
    summary="MASAC on a learned world model's transitions (Willemsen et al. 2021)",
)
