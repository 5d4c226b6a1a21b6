"""What every algorithm provides to the runner, and what the runner tells it."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import nn

from mira_marl.buffers import Batch
from mira_marl.envs.vec_env import VecEnv


@dataclass(frozen=True)
class Capabilities:
    """What an algorithm can do and needs; the runner and the tests read these."""

    continuous_actions: bool
    discrete_actions: bool
    off_policy: bool = True
    #: Length of the H-step replay windows the update needs (0: none).
    window_length: int = 0
    #: The algorithm trains a world model and hands the runner model-generated
    #: transitions (``model_data_spec``, ``model_update``, ``model_transitions``).
    model_data: bool = False


@dataclass(frozen=True)
class ModelDataSpec:
    """How the runner interleaves world-model training, branched rollouts and mixed
    batches for an algorithm with ``Capabilities.model_data`` (MAMBPO-style)."""

    #: Vector steps between world-model training rounds.
    train_every: int
    #: Gradient steps per training round, each on ``train_batch`` real transitions.
    train_steps: int
    train_batch: int
    #: Vector steps between branched rollouts, and start states per rollout.
    rollout_every: int
    rollout_batch: int
    #: Model transitions kept (oldest dropped first).
    buffer_size: int
    #: Fraction of every update batch drawn from the real replay; the rest is model data.
    real_ratio: float
    #: Per-row values stored with each model transition (name -> (shape, dtype)), which
    #: ``model_transitions`` puts in its batch's extras (e.g. MIRA's z of the rollout).
    extra: dict[str, tuple[tuple[int, ...], torch.dtype]] = field(default_factory=dict)


@dataclass(frozen=True)
class EnvSpec:
    """The shapes an algorithm builds its networks for."""

    agents: tuple[str, ...]
    obs_dim: int
    obs_dims: tuple[int, ...]
    state_dim: int
    action_dim: int
    continuous_actions: bool
    action_low: torch.Tensor | None  # [N, A] Box bounds, None for Discrete
    action_high: torch.Tensor | None
    max_episode_steps: int = 0  # episode step limit (0: unknown)
    #: Hidden-type info entries (stored in the replay's extras) -> the type names their
    #: values index, e.g. ``{"prey_type": ("random", "flee", ...)}``. Never an input of the
    #: learners; diagnostics use them as probe targets.
    hidden_pools: dict[str, tuple[str, ...]] = field(default_factory=dict)
    #: Team of every learning agent (``VecEnv.learner_teams``), e.g. predators and prey.
    teams: tuple[str, ...] = ()
    #: ``[N, D]`` index of each learner's observation entry in the global state (-1:
    #: padding), where the state is the agents' observations side by side
    #: (``VecEnv.state_obs_index``); None where it is not. Model-based data needs it to
    #: read the observations of a predicted state.
    state_obs_index: torch.Tensor | None = None
    #: The scenario's reward rule on a reached state, ``next_state [B, S] -> [B, N]``
    #: (``VecEnv.reward_rule``), or None where the env has none to offer.
    reward_rule: Any = None
    #: The global state of the world the learners' observations describe, ``obs [B, N,
    #: D] -> [B, S]`` (``VecEnv.state_from_obs``), or None.
    state_from_obs: Any = None

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @classmethod
    def from_env(cls, env: VecEnv) -> EnvSpec:
        low, high = env.action_bounds() if env.continuous_actions else (None, None)
        return cls(
            agents=tuple(env.agents),
            obs_dim=env.obs_dim,
            obs_dims=tuple(env.obs_dims),
            state_dim=env.state_dim,
            action_dim=env.action_dim,
            continuous_actions=env.continuous_actions,
            action_low=None if low is None else low.float().cpu(),
            action_high=None if high is None else high.float().cpu(),
            max_episode_steps=int(getattr(env, "max_cycles", 0) or 0),
            hidden_pools=dict(env.hidden_pools()),
            teams=tuple(env.learner_teams()),
            state_obs_index=env.state_obs_index(),
            reward_rule=env.reward_rule(),
            state_from_obs=env.state_from_obs(),
        )


def linear_schedule(step: float, start: float, end: float, steps: int) -> float:
    """``start`` moving linearly to ``end`` over ``steps``, then ``end`` (exploration schedules)."""
    frac = min(step / steps, 1.0)
    return start + frac * (end - start)


class Algorithm(nn.Module, ABC):
    """An algorithm acts and updates; the runner owns the loop.

    Subclasses set ``name``, ``capabilities`` and ``config_cls`` and keep all their
    optimisers and learnable state reachable from ``train_state``.
    """

    name: ClassVar[str]
    capabilities: ClassVar[Capabilities]
    config_cls: ClassVar[type]

    #: Transitions per gradient update (the runner samples this many).
    batch_size: int

    def __init__(self, spec: EnvSpec, cfg: Any) -> None:
        """Check that the env's action kind is covered and ``cfg`` is valid, before any
        network is built; keep both, and ``cfg.batch_size`` where the config has one."""
        super().__init__()
        self.check_spec(spec)
        cfg.validate()
        self.cfg, self.spec = cfg, spec
        self.batch_size = getattr(cfg, "batch_size", 0)

    @classmethod
    def build(cls, spec: EnvSpec, cfg: Any) -> Algorithm:
        """Construct from a ``TrainConfig`` (reads the algorithm's own config group)."""
        return cls(spec, cfg.algo_config(), device=cfg.system.device, compile=cfg.system.compile)

    @property
    def rollout_length(self) -> int:
        """On-policy algorithms: vector steps per rollout handed to ``update`` as ``[T, E]``."""
        return 0

    @property
    def replay_batches(self) -> int:
        """On-policy algorithms that also learn from the replay of every transition so far
        (COMA's critic): minibatches of ``batch_size`` the runner draws for each update and
        hands over as ``update(..., replay=[Batch, ...])``. 0: the rollout only."""
        return 0

    @property
    def window_length(self) -> int:
        """Steps per replay window the update needs (0: plain transitions only)."""
        return self.capabilities.window_length

    @property
    def window_back(self) -> int:
        """Steps of history before each sampled transition in its replay window (0: none);
        the transition then sits at window step ``window_back``."""
        return 0

    def replay_extras(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Per-transition values to store with every step, name -> (shape after ``[E]``, dtype);
        the update gets them back in ``Batch.extra`` (zeros for warm-up steps)."""
        return {}

    def act_extras(self) -> dict[str, torch.Tensor]:
        """``[E, ...]`` values of ``replay_extras`` from the last ``act`` call."""
        return {}

    def act_state(self) -> Any:
        """A copy of any per-env state ``act`` keeps (held latents, histories); evaluation
        saves it and puts it back, so evaluating mid-run does not disturb training."""
        return None

    def load_act_state(self, state: Any) -> None:
        """Put back what ``act_state`` returned."""

    def diagnostics_request(self) -> tuple[int, int, int] | None:
        """After an update: ``None``, or ``(windows, back, length)`` that the runner samples
        from the replay (with a generator of its own) and hands to ``diagnose``."""
        return None

    def diagnose(self, windows: Batch) -> dict[str, torch.Tensor]:
        """Diagnostics on the windows asked for by ``diagnostics_request``."""
        return {}

    def model_data_spec(self) -> ModelDataSpec | None:
        """For ``Capabilities.model_data``: how the runner schedules model training,
        rollouts and batch mixing."""
        return None

    def model_update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One world-model gradient step on ``[B]`` real transitions."""
        raise NotImplementedError(f"{self.name} has no world model to train")

    def model_transitions(self, start: Batch) -> Batch | None:
        """Branched rollouts from ``[B]`` real replay transitions (for an algorithm with
        replay windows: ``[B, L]`` padded windows whose step ``window_back`` is the start)
        under the current policies -> a flat batch of model transitions (None until the
        model is ready). ``start.extra["episode_step"]`` holds each step's index in its
        episode."""
        raise NotImplementedError(f"{self.name} generates no model data")

    def interval_metrics(self) -> dict[str, float]:
        """Metrics accumulated outside ``update`` (e.g. acting time) since the last call."""
        return {}

    @abstractmethod
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        """Actions ``[E, N, A]`` (Box) or ``[E, N]`` (Discrete) for ``obs [E, N, D]``."""

    @abstractmethod
    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        """One update; returns scalar metrics keyed like ``losses/critic``.

        Off-policy: ``batch`` holds ``[B]`` sampled transitions (and ``windows`` ``[B, H]``
        replay windows when ``window_length > 0``). On-policy: ``batch`` is the whole last
        rollout, ``[T, E]`` in time order, collected with the current policy, and an
        algorithm whose ``replay_batches > 0`` takes a third argument, ``replay``, that many
        ``[batch_size]`` batches sampled uniformly from everything stored.
        """

    def check_spec(self, spec: EnvSpec) -> None:
        """Reject an env whose action kind the algorithm's capabilities do not cover."""
        caps = self.capabilities
        if spec.continuous_actions and not caps.continuous_actions:
            raise ValueError(
                f"{self.name} needs discrete actions; build the env with continuous_actions=False"
            )
        if not spec.continuous_actions and not caps.discrete_actions:
            raise ValueError(
                f"{self.name} needs continuous (Box) actions; build the env with continuous_actions=True"
            )

    def _clip(self, params) -> None:
        """Clip the gradient norm of ``params`` to ``cfg.max_grad_norm`` (0: no clipping)."""
        if self.cfg.max_grad_norm > 0:
            nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)

    def reset_episodes(self, done: torch.Tensor) -> None:
        """Called with the ``[E]`` done mask after every env step (for stateful actors)."""

    def train_state(self) -> dict[str, Any]:
        """Everything needed to resume: parameters, buffers and optimiser states."""
        return {
            "module": self.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
        }

    def load_train_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state["module"])
        for k, opt in self.optimizers().items():
            opt.load_state_dict(state["optimizers"][k])

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {}


def check_model_data_spec(
    spec: EnvSpec, where: str, reward_field: str, reward: str, assemble: bool
) -> None:
    """Model data reads the learners' observations off a predicted global state, so the
    state must be the observations side by side; per-agent models (``assemble``, MIRA's)
    also build the state from the predicted observations (``state_from_obs``); a
    ``reward_field`` of ``rule`` needs the scenario's reward rule."""
    index = spec.state_obs_index
    if index is None:
        raise ValueError(
            f"{where}model data needs an env whose global state holds the agents' "
            "observations side by side (VecEnv.state_obs_index), to read observations off "
            "a predicted state"
        )
    if reward == "rule" and spec.reward_rule is None:
        raise ValueError(
            f"{where}{reward_field}='rule' needs an env with a reward rule (VecEnv.reward_rule); "
            "allowed here: model"
        )
    if assemble and spec.state_from_obs is None:
        raise ValueError(
            f"{where}model data from per-agent models needs an env whose learners' "
            "observations determine the global state (VecEnv.state_from_obs)"
        )
