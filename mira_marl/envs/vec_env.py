"""The vectorized multi-agent interface every algorithm trains on.

A ``VecEnv`` holds ``E`` independent copies of a task and exposes only the *learning*
agents; scripted agents act inside it. Observations of agents with different widths
are zero-padded to the widest one so that agents can be a batch dimension of one
stacked network. Finished envs reset automatically and independently.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces


@dataclass
class VecStep:
    """What one ``VecEnv.step`` returns. ``N`` is the number of learning agents."""

    obs: torch.Tensor
    """``[E, N, D]`` observations to act on next (a new episode's first one where reset)."""
    state: torch.Tensor
    """``[E, S]`` global state matching ``obs``."""
    reward: torch.Tensor
    """``[E, N]`` reward of the step."""
    terminated: torch.Tensor
    """``[E]`` bool, the episode ended in a terminal state."""
    truncated: torch.Tensor
    """``[E]`` bool, the episode hit its step limit."""
    final_obs: torch.Tensor
    """``[E, N, D]`` observations the step reached, before any automatic reset."""
    final_state: torch.Tensor
    """``[E, S]`` global state the step reached, before any automatic reset."""
    info: dict[str, torch.Tensor] = field(default_factory=dict)
    """What the learners are not told but analysis may use, e.g. ``prey_type [E, k]``: the
    hidden type in force at this step (see ``VecEnv.info_spec``)."""

    @property
    def done(self) -> torch.Tensor:
        """``[E]`` bool, the episode ended for either reason."""
        return self.terminated | self.truncated


@dataclass
class Rollout:
    """What ``MPEVecEnv.rollout`` returns: ``K`` consecutive ``VecStep``s stacked along a
    leading step dimension (entry ``k`` is what the ``k``-th ``step`` would return)."""

    obs: torch.Tensor
    """``[K, E, N, D]`` observations to act on after each step (reset where truncated)."""
    state: torch.Tensor
    """``[K, E, S]`` global state matching ``obs``."""
    reward: torch.Tensor
    """``[K, E, N]`` reward of each step."""
    terminated: torch.Tensor
    """``[K, E]`` bool."""
    truncated: torch.Tensor
    """``[K, E]`` bool."""
    final_obs: torch.Tensor
    """``[K, E, N, D]`` observations each step reached, before any automatic reset."""
    final_state: torch.Tensor
    """``[K, E, S]`` global state each step reached, before any automatic reset."""
    info: dict[str, torch.Tensor] = field(default_factory=dict)
    """Each step's ``VecStep.info`` entries, stacked: e.g. ``prey_type [K, E, k]``."""
    fused: bool = False
    """True when the K steps ran as one compiled graph, False when step by step."""

    @property
    def done(self) -> torch.Tensor:
        """``[K, E]`` bool, the episode ended at that step for either reason."""
        return self.terminated | self.truncated

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def __getitem__(self, k: int) -> VecStep:
        """The ``k``-th step as a ``VecStep``."""
        info = {key: value[k] for key, value in self.info.items()}
        return VecStep(**{n: getattr(self, n)[k] for n in _STEP_TENSORS}, info=info)

    @classmethod
    def stack(cls, steps: list[VecStep], fused: bool = False) -> Rollout:
        """``K`` steps (K >= 1) as one ``Rollout``."""
        info = {key: torch.stack([s.info[key] for s in steps]) for key in steps[0].info}
        parts = {n: torch.stack([getattr(s, n) for s in steps]) for n in _STEP_TENSORS}
        return cls(**parts, info=info, fused=fused)


#: The tensor fields a ``VecStep`` and a ``Rollout`` share (a rollout's with a leading K).
_STEP_TENSORS = tuple(f.name for f in fields(VecStep) if f.name != "info")


class VecEnv(ABC):
    """Batched multi-agent env with a leading env dimension."""

    num_envs: int
    #: Learning agents, in the order of the agent dimension.
    agents: list[str]
    #: Every agent of the task, learning or scripted.
    possible_agents: list[str]
    #: Width of each learning agent's observation before padding.
    obs_dims: tuple[int, ...]
    state_dim: int
    #: ``True`` for Box actions, ``False`` for Discrete.
    continuous_actions: bool
    #: Action width: Box dimension, or the number of Discrete choices.
    action_dim: int
    observation_spaces: dict[str, spaces.Box]
    action_spaces: dict[str, spaces.Space]
    state_space: spaces.Box
    device: torch.device
    dtype: torch.dtype

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @property
    def obs_dim(self) -> int:
        """Padded observation width ``D``."""
        return max(self.obs_dims)

    def action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``[N, action_dim]`` lower and upper bounds of Box actions."""
        if not self.continuous_actions:
            raise TypeError("action_bounds() is only defined for continuous actions")
        boxes = [cast(spaces.Box, self.action_spaces[a]) for a in self.agents]
        low = np.stack([box.low for box in boxes])
        high = np.stack([box.high for box in boxes])
        kw: dict[str, Any] = {"device": self.device, "dtype": self.dtype}
        return torch.as_tensor(low, **kw), torch.as_tensor(high, **kw)

    @abstractmethod
    def reset(self, seed: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reset every env. Returns ``(obs [E, N, D], state [E, S])``."""

    @abstractmethod
    def step(self, actions: torch.Tensor | Mapping[str, Any]) -> VecStep:
        """Advance every env by one step.

        ``actions`` is ``[E, N, action_dim]`` (Box) or ``[E, N]`` integers (Discrete), or a
        mapping from every learning agent's name to its ``[E, ...]`` slice.
        """

    def learner_teams(self) -> list[str]:
        """Team name of every learning agent; the runner logs a return per team when the
        learners span more than one (a learning prey against learning predators)."""
        return ["agents"] * self.num_agents

    def info_spec(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Per-env shape and dtype of every ``VecStep.info`` entry (stored in the replay)."""
        return {}

    def hidden_pools(self) -> dict[str, tuple[str, ...]]:
        """For each hidden-type ``info`` entry, the names its integer values index."""
        return {}

    def current_info(self) -> dict[str, torch.Tensor]:
        """The hidden-type ``info`` entries in force for the coming step, ``[E, ...]``: what
        the next ``step`` will report in ``VecStep.info`` (a switch due at this step has
        happened already). Privileged: only an algorithm with ``Capabilities.hidden_input``
        is handed them (``algos.base.act_in``)."""
        return {}

    def render(self, index: int = 0) -> np.ndarray:
        """RGB frame ``[H, W, 3]`` uint8 of env ``index``."""
        raise NotImplementedError(f"{type(self).__name__} does not render")

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources."""

    def state_obs_index(self) -> torch.Tensor | None:
        """``[N, D]`` long: where each learner's (padded) observation entry sits in the
        global state, -1 for padding; None where the state is not the observations side
        by side. Model-based data reads the learners' observations off a predicted state."""
        return None

    def opponent_motion(self):
        """The motion of the agents that do not learn (scripted opponents, such as the
        prey): ``next_state [B, S] -> [B, K, 2]``, their velocities in the world a state
        describes; None where the env cannot read them off its state or has no such agent.
        Training-time information: no learner observes it through this (MIRA's opponent
        decoder targets it)."""
        return None

    def reward_rule(self):
        """The task's reward as a function of the reached state, ``next_state [B, S] ->
        reward [B, N]`` for the learners, or None where the env cannot offer one."""
        return None

    def state_from_obs(self):
        """The global state of the world the learners' observations describe, ``obs [B,
        N, D] -> state [B, S]``, or None where they do not determine it. Per-agent world
        models (MIRA's model data) assemble a predicted state with it."""
        return None

    def current(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(obs [E, N, D], state [E, S])`` the envs are at now (after ``set_state``)."""
        raise NotImplementedError(f"{type(self).__name__} does not report its observation")

    # Checkpointing: a crashed run resumes with the envs exactly where they were.
    def get_state(self) -> dict[str, Any]:
        raise NotImplementedError(f"{type(self).__name__} cannot save its state")

    def set_state(self, state: Mapping[str, Any]) -> None:
        raise NotImplementedError(f"{type(self).__name__} cannot restore its state")

    def _cached_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        bounds = getattr(self, "_bounds", None)
        if bounds is None:
            bounds = self._bounds = self.action_bounds()
        return bounds

    def _agent_actions(self, agent: str, value: Any) -> torch.Tensor:
        """One learning agent's ``[E]`` (Discrete) or ``[E, action_dim]`` (Box) slice of a
        mapping of actions, checked before stacking so that a scalar or a wrong shape
        names the agent and the shape instead of failing inside ``torch.stack``."""
        want: tuple[int, ...]
        if self.continuous_actions:
            dims, want = "[envs, action_dim]", (self.num_envs, self.action_dim)
            kind = "continuous"
        else:
            dims, want, kind = "[envs]", (self.num_envs,), "discrete"
        part = _as_tensor(value, f"actions of agent {agent!r} (shape {list(want)})")
        if tuple(part.shape) != want:
            raise ValueError(
                f"{kind} actions of agent {agent!r} must have shape {dims} = {list(want)}, "
                f"got {list(part.shape)}"
            )
        return part

    def stack_actions(self, actions: torch.Tensor | Mapping[str, Any]) -> torch.Tensor:
        """Validate ``actions`` and return them as one tensor (see ``step``)."""
        actions = self.action_tensor(actions)
        if self.continuous_actions:
            if bool(torch.isnan(actions).any()):
                self.raise_nan_actions()
            low, high = self._cached_bounds()
            if bool(((actions < low) | (actions > high)).any()):
                self.warn_clipped_actions()
                actions = torch.maximum(torch.minimum(actions, high), low)
            return actions
        lo, hi = int(actions.min()), int(actions.max())
        if lo < 0 or hi >= self.action_dim:
            self.raise_action_range(actions)
        return actions

    # The checks in two halves, so that a compiled step can take the value checks (one
    # reduction per step) into its graph and read one flag: ``action_tensor`` checks
    # what costs no kernel (mapping keys, shapes, dtypes), the rest reports what the
    # values' checks found.
    def action_tensor(self, actions: torch.Tensor | Mapping[str, Any]) -> torch.Tensor:
        """``actions`` as one ``[E, N, A]`` float (``[E, N]`` long) tensor on the env's
        device, with their format checked (keys, shape, dtype), not their values."""
        if isinstance(actions, Mapping):
            got, want = set(actions), set(self.agents)
            if got != want:
                missing, extra = sorted(want - got), sorted(got - want)
                raise ValueError(
                    f"actions must have exactly the learning agents {self.agents}; "
                    f"missing {missing}, unexpected {extra}"
                )
            actions = torch.stack([self._agent_actions(a, actions[a]) for a in self.agents], dim=1)
        e, n = self.num_envs, self.num_agents
        if not isinstance(actions, torch.Tensor):
            want = [e, n, self.action_dim] if self.continuous_actions else [e, n]
            actions = _as_tensor(actions, f"actions (shape {want})")
        if self.continuous_actions:
            want_shape = (e, n, self.action_dim)
            if tuple(actions.shape) != want_shape:
                raise ValueError(
                    f"continuous actions must have shape [envs, agents, action_dim] = "
                    f"{list(want_shape)}, got {list(actions.shape)}"
                )
            if not actions.is_floating_point():
                raise TypeError(
                    f"continuous actions must be a floating-point tensor, got {actions.dtype}"
                )
            return actions.to(device=self.device, dtype=self.dtype)
        if tuple(actions.shape) != (e, n):
            raise ValueError(
                f"discrete actions must have shape [envs, agents] = {[e, n]}, "
                f"got {list(actions.shape)}"
            )
        if actions.is_floating_point() or actions.dtype == torch.bool or actions.is_complex():
            raise TypeError(f"discrete actions must be an integer tensor, got {actions.dtype}")
        return actions.to(device=self.device, dtype=torch.long)

    def raise_nan_actions(self) -> None:
        raise ValueError("continuous actions contain NaN")

    def warn_clipped_actions(self) -> None:
        # mpe2 (PettingZoo's ClipOutOfBoundsWrapper) clips and warns; we warn once.
        if getattr(self, "_warned_clip", False):
            return
        low, high = self._cached_bounds()
        warnings.warn(
            f"continuous actions outside the action space [{low.min().item()}, "
            f"{high.max().item()}] are clipped (warned once per env)",
            stacklevel=4,
        )
        self._warned_clip = True

    def raise_action_range(self, actions: torch.Tensor) -> None:
        lo, hi = int(actions.min()), int(actions.max())
        raise ValueError(
            f"discrete actions must be in [0, {self.action_dim - 1}], got values in [{lo}, {hi}]"
        )


def _as_tensor(value: Any, what: str) -> torch.Tensor:
    """``torch.as_tensor`` with a one-line error naming what was expected (ragged lists and
    strings fail inside it with messages that do not say which input was wrong)."""
    try:
        return torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(
            f"{what} must be a tensor or an array of numbers, got {type(value).__name__}"
        ) from None
