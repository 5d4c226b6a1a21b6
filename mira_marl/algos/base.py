"""What every algorithm provides to the runner, and what the runner tells it."""

from __future__ import annotations

import copy
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, Self, cast

import torch
from torch import nn

from mira_marl.core.buffers import Batch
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
    #: Seed-batched training (``mira train --seeds``): built with ``seeds=S``, the
    #: algorithm runs S independent runs stacked in front of every network's groups, takes
    #: ``[S, ...]`` inputs and returns ``[S]`` metrics (``Algorithm.seeds``).
    seed_batch: bool = False
    #: Privileged: the algorithm acts on the env's hidden types (``EnvSpec.hidden_pools``;
    #: the ``masac-oracle`` control). Only such an algorithm is handed them, by ``act_in``
    #: as ``act(..., hidden=..., pools=...)``; every other algorithm never sees them.
    hidden_input: bool = False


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
    #: learners (except the privileged oracle control's, ``Capabilities.hidden_input``);
    #: diagnostics use them as probe targets.
    hidden_pools: dict[str, tuple[str, ...]] = field(default_factory=dict)
    #: Per-env shape of each ``hidden_pools`` entry (``VecEnv.info_spec``), e.g.
    #: ``{"prey_type": (1,)}``: one type per mixture-driven agent.
    hidden_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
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
    #: The non-learning agents' velocities in a state, ``next_state [B, S] -> [B, K, 2]``
    #: (``VecEnv.opponent_motion``), or None: a training-time target (MIRA's opponent
    #: decoder), never an input of an actor.
    opponent_motion: Any = None

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def action_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The Box bounds ``(action_low, action_high)``, each ``[N, A]`` (continuous actions)."""
        if self.action_low is None or self.action_high is None:
            raise ValueError("discrete actions have no Box bounds")
        return self.action_low, self.action_high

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
            hidden_shapes={
                k: tuple(shape)
                for k, (shape, _) in env.info_spec().items()
                if k in env.hidden_pools()
            },
            teams=tuple(env.learner_teams()),
            state_obs_index=env.state_obs_index(),
            reward_rule=env.reward_rule(),
            state_from_obs=env.state_from_obs(),
            opponent_motion=env.opponent_motion(),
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
    #: Seed-batched (``Capabilities.seed_batch``): the number S of independent runs stacked
    #: in this one module; 0 for an ordinary run. Every per-seed parameter, buffer and
    #: optimiser-state tensor then holds the seeds in its leading dimension, as ``[S * G,
    #: ...]`` (folded into a stacked network's groups) or ``[S, ...]``; a tensor shaped as in
    #: the ordinary algorithm is shared by the seeds (index buffers). ``seed_train_state``
    #: and ``load_seed_train_states`` convert to and from the ordinary runs' states.
    seeds: int = 0

    def __init__(self, spec: EnvSpec, cfg: Any) -> None:
        """Check that the env's action kind is covered and ``cfg`` is valid, before any
        network is built; keep both, and ``cfg.batch_size`` where the config has one."""
        super().__init__()
        self.check_spec(spec)
        cfg.validate()
        self.cfg, self.spec = cfg, spec
        self.batch_size = getattr(cfg, "batch_size", 0)
        self._seed_generators: list[torch.Generator] | None = None

    @classmethod
    def build(cls, spec: EnvSpec, cfg: Any, seeds: int = 0) -> Algorithm:
        """Construct from a ``TrainConfig`` (reads the algorithm's own config group);
        ``seeds`` > 0: seed-batched (``Capabilities.seed_batch``)."""
        # Every algorithm's constructor takes the device and compile keywords (the base's
        # does not: it builds no network).
        ctor: Callable[..., Algorithm] = cls
        return ctor(
            spec,
            cfg.algo_config(),
            device=cfg.system.device,
            # auto is the runner's to resolve (it knows the run's length, Runner's
            # _resolve_compile); built from an unresolved config, an algorithm trains eager.
            compile=cfg.system.compile is True,
            **seeds_kwarg(seeds),
        )

    @classmethod
    def seed_batch_refusal(cls, algo_cfg: Any) -> str | None:
        """Why seeds of this algorithm with its settings ``algo_cfg`` (the algorithm's own
        config, preset applied) cannot train seed-batched, or None where they can."""
        if not cls.capabilities.seed_batch:
            return f"seed-batched training is not built for {cls.name}"
        return None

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

    @classmethod
    def env_refusal(cls, cfg: Any) -> str | None:
        """Why this algorithm cannot train on the env that ``cfg`` (a ``TrainConfig``)
        describes, in one line, or None where it can; ``TrainConfig.validate`` asks
        before any work starts (``masac-oracle`` needs a hidden prey type)."""
        return None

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

    def model_transitions(self, start: Batch) -> Batch | list[Batch] | None:
        """Branched rollouts from ``[B]`` real replay transitions (for an algorithm with
        replay windows: ``[B, L]`` padded windows whose step ``window_back`` is the start)
        under the current policies -> a flat batch of model transitions (None until the
        model is ready; seed-batched, a list of one batch per seed).
        ``start.extra["episode_step"]`` holds each step's index in its episode."""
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
        """Clip the gradient norm of ``params`` to ``cfg.max_grad_norm`` (0: no clipping);
        seed-batched, each seed's own norm over its slices."""
        if self.cfg.max_grad_norm <= 0:
            return
        if not self.seeds:
            nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        s = self.seeds
        sq = cast(torch.Tensor, sum(g.reshape(s, -1).pow(2).sum(-1) for g in grads))  # [S]
        coef = (self.cfg.max_grad_norm / (sq.sqrt() + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.view(s, -1).mul_(coef[:, None])

    # ------------------------------------------------------------- seed batching
    def adam(self, params, lr: float) -> torch.optim.Optimizer:
        """Adam for this algorithm's parameters: fused for an ordinary run; seed-batched,
        the foreach kernel, which is exact per element wherever it sits in the tensor (the
        fused CPU kernel rounds a tensor's last few elements differently, so a seed's
        update would depend on how many seeds share the weights)."""
        if self.seeds:
            return torch.optim.Adam(params, lr=lr, foreach=True)
        return torch.optim.Adam(params, lr=lr, fused=True)

    def set_seed_generators(self, generators: list[torch.Generator]) -> None:
        """Seed-batched: one generator per seed for every random draw of the algorithm, so
        that a seed's run does not depend on which seeds share its process."""
        if len(generators) != self.seeds:
            raise ValueError(f"{self.name}: {len(generators)} generators for {self.seeds} seeds")
        self._seed_generators = list(generators)

    def seed_generators(self) -> list[torch.Generator]:
        if self._seed_generators is None:
            raise RuntimeError(f"{self.name}: seed-batched without set_seed_generators")
        return self._seed_generators

    def seed_noise(
        self, shape: tuple[int, ...], active: list[bool] | None = None
    ) -> torch.Tensor | None:
        """Standard-normal noise ``[S, *shape[1:]]`` with seed s's rows from seed s's own
        generator (seed-batched); None for an ordinary run, whose draws stay where they
        were (the global generator). ``active``: the seeds that draw (the others get zeros
        and their generators do not move), for draws an ordinary run makes only sometimes."""
        return self.seed_draw(
            shape, lambda size, g, dev: torch.randn(size, generator=g, device=dev), active
        )

    def seed_randint(
        self, high: int, shape: tuple[int, ...], active: list[bool] | None = None
    ) -> torch.Tensor | None:
        """Integers in ``[0, high)``, ``[S, *shape[1:]]``, each seed's from its own generator
        (seed-batched; ``active`` as in ``seed_noise``), or None for an ordinary run."""

        def draw(size, g, dev):
            return torch.randint(0, high, size, generator=g, device=dev)

        return self.seed_draw(shape, draw, active)

    def seed_randperm(self, n: int, active: list[bool] | None = None) -> torch.Tensor | None:
        """A permutation of ``range(n)`` per seed, ``[S, n]``, from each seed's generator; a
        seed that ``active`` leaves out gets the identity (a valid order that draws
        nothing). None for an ordinary run."""
        perm = self.seed_draw(
            (self.seeds, n),
            lambda size, g, dev: torch.randperm(size[0], generator=g, device=dev),
            active,
        )
        if perm is None or active is None:
            return perm
        idle = torch.arange(n, device=perm.device)
        return torch.stack([p if on else idle for p, on in zip(perm, active, strict=True)])

    def seed_categorical(self, probs: torch.Tensor) -> torch.Tensor:
        """Seed-batched: a draw of each row of ``probs [S, ..., K]``, the inverse CDF of a
        uniform from each seed's own generator; ``[S, ...]`` indices."""
        u = self.seed_draw(
            (*probs.shape[:-1], 1),
            lambda size, g, dev: torch.rand(size, generator=g, device=dev),
        )  # [S, ..., 1]
        if u is None:
            raise RuntimeError("seed_categorical draws for a seed-batched run only")
        return (probs.cumsum(-1) < u).sum(-1).clamp(max=probs.shape[-1] - 1)

    def seed_draw(
        self, shape: tuple[int, ...], draw, active: list[bool] | None = None
    ) -> torch.Tensor | None:
        """``[S, *shape[1:]]`` with seed s's part ``draw(shape[1:], generator_s, device)``
        (seed-batched; zeros of the draws' dtype for a seed that ``active`` leaves out), or
        None for an ordinary run."""
        if not self.seeds:
            return None
        device = next(self.parameters()).device
        gens = self.seed_generators()
        active = [True] * len(gens) if active is None else active
        parts = [
            draw(shape[1:], g, device) if on else None for g, on in zip(gens, active, strict=True)
        ]
        dtype = next((p.dtype for p in parts if p is not None), torch.float32)
        return torch.stack(
            [torch.zeros(shape[1:], device=device, dtype=dtype) if p is None else p for p in parts]
        )

    def take_diagnoses(self, likes: list[Self]) -> None:
        """Seed-batched: after each seed's ordinary instance ``likes[s]`` ran ``diagnose``,
        take into this instance what the diagnosis changed (e.g. a chosen rollout length);
        by default a diagnosis only reports."""

    def hand_over_interval(self, likes: list[Self]) -> None:
        """Seed-batched: move what ``interval_metrics`` reports (accumulated outside
        ``update``, e.g. acting time) into each seed's ordinary instance ``likes[s]``, whose
        runner logs it; called after every ``seed_train_state`` copy."""

    def seed_train_state(self, index: int, like: Self) -> dict[str, Any]:
        """Seed ``index``'s ``train_state`` in the layout of ``like``, an ordinary instance
        of the same algorithm and settings (its own run directory resumes and evaluates
        from it as from any run's)."""
        own = self.train_state()
        ref = like.train_state()
        return {
            "module": {
                k: _seed_slice(v, ref["module"][k], self.seeds, index)
                for k, v in own["module"].items()
            },
            "optimizers": {
                name: _map_optimizer_state(
                    own["optimizers"][name],
                    _param_shapes(like.optimizers()[name]),
                    lambda x, shape: _seed_slice(x, shape, self.seeds, index),
                    ref["optimizers"][name]["param_groups"],
                )
                for name in own["optimizers"]
            },
        }

    def load_seed_train_states(self, states: list[dict[str, Any]]) -> None:
        """Stack the ordinary runs' ``train_state`` s, one per seed in order, into this
        seed-batched instance (its shared tensors from the first)."""
        if len(states) != self.seeds:
            raise ValueError(f"{self.name}: {len(states)} states for {self.seeds} seeds")
        mine = self.train_state()
        module = {
            k: _seed_stack([st["module"][k] for st in states], v) for k, v in mine["module"].items()
        }
        self.load_state_dict(module)
        for name, opt in self.optimizers().items():
            shapes = _param_shapes(opt)
            per_seed = [st["optimizers"][name] for st in states]
            steps = {
                tuple(float(e["step"]) for e in st["state"].values() if "step" in e)
                for st in per_seed
            }
            if len(steps) > 1:
                raise ValueError(
                    f"{self.name}: the seeds' {name} optimisers took different numbers of "
                    "steps; seed-batched runs must be in lockstep"
                )
            stacked = _map_optimizer_states(
                per_seed, shapes, _seed_stack, mine["optimizers"][name]["param_groups"]
            )
            opt.load_state_dict(stacked)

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


class Acting(Protocol):
    """What acting in an env needs: an ``Algorithm``, or another policy with these methods
    (evaluation's random policy)."""

    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = ...
    ) -> torch.Tensor: ...

    def act_state(self) -> Any: ...

    def load_act_state(self, state: Any, /) -> None: ...

    def reset_episodes(self, done: torch.Tensor, /) -> None: ...


def act_in(
    algo: Acting,
    env: VecEnv,
    obs: torch.Tensor,
    state: torch.Tensor,
    deterministic: bool = False,
) -> torch.Tensor:
    """``algo.act(obs, state, deterministic)`` on ``env``'s current step. An algorithm with
    ``Capabilities.hidden_input`` (the ``masac-oracle`` control) also gets the hidden types
    in force for that step (``VecEnv.current_info``, with the pools that name them); no
    other algorithm is ever handed them (nor a policy that is not an ``Algorithm``, such
    as evaluation's random policy, which declares no capabilities)."""
    caps = getattr(algo, "capabilities", None)
    if caps is None or not caps.hidden_input:
        return algo.act(obs, state, deterministic=deterministic)
    return algo.act(  # type: ignore[call-arg]
        obs, state, deterministic=deterministic, hidden=env.current_info(), pools=env.hidden_pools()
    )


def seeds_kwarg(seeds: int) -> dict[str, int]:
    """``{"seeds": S}`` for a seed-batched build, nothing for an ordinary one (so that an
    algorithm without seed batching takes the same call)."""
    return {"seeds": seeds} if seeds else {}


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


# ----------------------------------------------------------------- seed batching
def _seed_slice(x: Any, like: Any, seeds: int, index: int) -> Any:
    """Seed ``index``'s part of a seed-batched tensor ``x``, shaped as ``like`` (a tensor or
    a shape): the whole of ``x`` when it has that shape already (shared by the seeds)."""
    if not isinstance(x, torch.Tensor):
        return x
    shape = tuple(like.shape) if isinstance(like, torch.Tensor) else tuple(like)
    if tuple(x.shape) == shape:
        return x.clone()
    if x.numel() != seeds * math.prod(shape):
        raise ValueError(
            f"seed-batched tensor {tuple(x.shape)} holds no {seeds} seeds of shape {shape}"
        )
    return x.reshape(seeds, *shape)[index].clone()


def _seed_stack(parts: list[Any], like: Any) -> Any:
    """The seeds' tensors ``parts`` stacked into the seed-batched layout of ``like``."""
    if not isinstance(parts[0], torch.Tensor):
        return parts[0]
    shape = tuple(like.shape) if isinstance(like, torch.Tensor) else tuple(like)
    if tuple(parts[0].shape) == shape:  # shared by the seeds
        return parts[0].clone()
    return torch.stack(parts).reshape(shape).clone()


def _param_shapes(opt: torch.optim.Optimizer) -> list[tuple[int, ...]]:
    """The shapes of an optimiser's parameters, in its state_dict's numbering."""
    return [tuple(p.shape) for group in opt.param_groups for p in group["params"]]


def _map_optimizer_state(state: dict[str, Any], shapes, fn, groups) -> dict[str, Any]:
    """``state`` with every per-parameter tensor ``x`` of parameter i replaced by
    ``fn(x, shapes[i])`` (Adam's moments; its step count is the same for every seed), under
    the target optimiser's own ``groups`` (its hyperparameters and kernel choice)."""
    return {
        "state": {
            i: {k: fn(v, shapes[i]) if v.dim() > 0 else v.clone() for k, v in st.items()}
            for i, st in state["state"].items()
        },
        "param_groups": copy.deepcopy(groups),
    }


def _map_optimizer_states(states: list[dict[str, Any]], shapes, fn, groups) -> dict[str, Any]:
    """One optimiser state from the seeds' ``states``: ``fn([x_s ...], shape)`` per tensor."""
    first = states[0]
    return {
        "state": {
            i: {
                k: fn([st["state"][i][k] for st in states], shapes[i]) if v.dim() > 0 else v.clone()
                for k, v in entry.items()
            }
            for i, entry in first["state"].items()
        },
        "param_groups": copy.deepcopy(groups),
    }
