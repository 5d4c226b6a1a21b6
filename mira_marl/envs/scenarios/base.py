"""Scenario interface: reset / observation / reward over batched entity state."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import torch

from mira_marl.envs.core import EntitySpec
from mira_marl.envs.scripted import MixtureSpec


class Scenario(ABC):
    """A particle-world task over ``E`` envs.

    Subclasses fill ``entities`` (agents first, then landmarks, in mpe2's order) and
    implement ``reset_positions``, ``observations`` and ``rewards``. State is
    ``pos, vel`` of shape ``[E, K, 2]``.
    """

    #: Registry name, e.g. ``"predator_prey"``.
    name: ClassVar[str]
    #: The mpe2 module this scenario reproduces, e.g. ``"simple_tag_v3"``.
    mpe2_name: ClassVar[str]
    #: Options accepted by ``__init__`` with their defaults (used for validation and docs).
    option_defaults: ClassVar[Mapping[str, Any]]

    #: True when observations are a linear function of ``(pos, vel)`` with no offset;
    #: the env then evaluates them as one matmul derived from ``observations``.
    linear_observations: ClassVar[bool] = False

    entities: list[EntitySpec]
    #: Team id of every agent; the ``flee`` policy runs from the nearest agent of another team.
    teams: list[int]
    #: Name of each team id (per-team returns are logged under these names).
    team_names: ClassVar[tuple[str, ...]] = ("agents",)

    @property
    def agent_names(self) -> list[str]:
        return [e.name for e in self.entities if e.is_agent]

    @property
    def num_agents(self) -> int:
        return len(self.agent_names)

    @property
    def num_landmarks(self) -> int:
        return len(self.entities) - self.num_agents

    def default_scripted(self) -> dict[str, str]:
        """Agents driven by a scripted policy unless the user says otherwise."""
        return {}

    def mixture(self) -> MixtureSpec | None:
        """The hidden-type pool behind the ``"mixture"`` scripted policy, if the scenario has one."""
        return None

    @abstractmethod
    def reset_positions(
        self, num_envs: int, generator: torch.Generator, device: torch.device, dtype: torch.dtype
    ) -> torch.Tensor:
        """Initial positions ``[num_envs, K, 2]``; velocities start at zero."""

    @abstractmethod
    def observations(self, pos: torch.Tensor, vel: torch.Tensor) -> list[torch.Tensor]:
        """Observations of all agents as consecutive groups of equal width.

        Returns a list of ``[E, n_g, D_g]`` tensors whose agent counts sum to
        ``num_agents``, in agent order.
        """

    @abstractmethod
    def rewards(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """Reward of every agent after a step, ``[E, num_agents]``."""

    def mpe2_kwargs(self) -> dict[str, Any]:
        """Keyword arguments that build the equivalent mpe2 environment."""
        return {}


def others_index(n: int, device: torch.device) -> torch.Tensor:
    """``[n, n-1]`` indices of every agent other than ``i``, in increasing order."""
    idx = torch.arange(n, device=device)
    full = idx.expand(n, n)
    keep = full != idx[:, None]
    return full[keep].reshape(n, n - 1)


#: The most agents (or landmarks) one count option may ask for, and the most entities a
#: scenario may hold in all. Building an env derives its observation map from 4K unit
#: worlds, whose observations grow with K too: time and memory grow as K^3 (128
#: entities take 1-2 s and about 0.6 GB, 10^5 would never finish), and every step's
#: collision pass is K^2. The paper's scenarios have 6.
MAX_COUNT = 64
MAX_ENTITIES = 128


def check_count(name: str, value: Any, minimum: int = 1, maximum: int = MAX_COUNT) -> int:
    """Validate an integer count option: ``minimum <= value <= maximum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"option {name!r} must be an integer >= {minimum}, got {value!r}")
    if value > maximum:
        raise ValueError(
            f"option {name!r} must be an integer in [{minimum}, {maximum}], got {value!r} "
            "(building the env grows with the cube of the entity count)"
        )
    return value


def check_entities(counts: Mapping[str, int]) -> None:
    """The count options together (name -> value) make at most ``MAX_ENTITIES``."""
    total = sum(counts.values())
    if total > MAX_ENTITIES:
        given = ", ".join(f"{k}={v}" for k, v in counts.items())
        raise ValueError(
            f"options {given} make {total} entities; at most {MAX_ENTITIES} are allowed "
            "(building the env grows with the cube of the entity count)"
        )
