"""Cooperative navigation: mpe2's ``simple_spread_v3`` with full observability.

N agents (size 0.15, accel 5, no speed limit) and N non-colliding landmarks. Each
agent's reward is ``(1 - local_ratio) * global + local_ratio * local`` where the global
term is minus the sum over landmarks of the nearest agent's distance and the local
term is -1 per other agent in contact.

``teammate_policy`` (default ``None``: every agent learns) hands the last agent to a
scripted policy: one type (``landmark``, ``still``, ``follow``, ``random``, ...; see
``mira_marl.envs.scripted``), or ``mixture``: a hidden type drawn per env from
``teammate_pool`` at each episode start (and switched every ``teammate_switch`` steps
if positive), reported in ``VecStep.info["teammate_type"]`` and never observed.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch

from mira_marl.envs.core import EntitySpec, in_compiled_step
from mira_marl.envs.scenarios.base import Scenario, check_count, others_index
from mira_marl.envs.scripted import MixtureSpec, mixture_option

AGENT_COLOR = (0.35, 0.35, 0.85)
LANDMARK_COLOR = (0.25, 0.25, 0.25)
AGENT_SIZE = 0.15
DIM_C = 2
#: Teammate behaviours a mixture draws from unless ``teammate_pool`` says otherwise.
DEFAULT_TEAMMATE_POOL = ("landmark", "still", "follow", "random")


class CooperativeNavigation(Scenario):
    name: ClassVar[str] = "cooperative_navigation"
    mpe2_name: ClassVar[str] = "simple_spread_v3"
    linear_observations: ClassVar[bool] = True
    option_defaults: ClassVar[dict[str, Any]] = {
        "num_agents": 3,
        "local_ratio": 0.5,
        "teammate_policy": None,
        "teammate_pool": None,
        "teammate_switch": 0,
    }

    def __init__(
        self,
        num_agents: int = 3,
        local_ratio: float = 0.5,
        teammate_policy: str | None = None,
        teammate_pool: tuple[str, ...] | list[str] | str | None = None,
        teammate_switch: int = 0,
    ) -> None:
        self.n = check_count("num_agents", num_agents)
        if teammate_policy is not None and self.n < 2:
            raise ValueError(
                f"option 'teammate_policy' needs num_agents >= 2 (one must learn), got {self.n}"
            )
        self.teammate_policy = teammate_policy
        self._mixture = mixture_option(
            "teammate", teammate_policy, teammate_pool, teammate_switch, DEFAULT_TEAMMATE_POOL
        )
        if isinstance(local_ratio, bool) or not isinstance(local_ratio, (int, float)):
            raise ValueError(
                f"option 'local_ratio' must be a number in [0, 1], got {local_ratio!r}"
            )
        if not 0.0 <= float(local_ratio) <= 1.0:
            raise ValueError(f"option 'local_ratio' must be in [0, 1], got {local_ratio!r}")
        self.local_ratio = float(local_ratio)
        agents = [
            EntitySpec(f"agent_{i}", AGENT_SIZE, True, True, AGENT_COLOR) for i in range(self.n)
        ]
        # mpe2 keeps the default Entity size (0.05) for landmarks; they do not collide.
        landmarks = [
            EntitySpec(f"landmark {i}", 0.05, False, False, LANDMARK_COLOR, is_agent=False)
            for i in range(self.n)
        ]
        self.entities = agents + landmarks
        self.teams = [0] * self.n

    def default_scripted(self) -> dict[str, str]:
        if self.teammate_policy is None:
            return {}
        return {f"agent_{self.n - 1}": self.teammate_policy}

    def mixture(self) -> MixtureSpec | None:
        return self._mixture

    def mpe2_kwargs(self) -> dict[str, Any]:
        return {"N": self.n, "local_ratio": self.local_ratio}

    def reset_positions(
        self, num_envs: int, generator: torch.Generator, device: torch.device, dtype: torch.dtype
    ) -> torch.Tensor:
        u = torch.rand((num_envs, 2 * self.n, 2), generator=generator, device=device, dtype=dtype)
        return 2 * u - 1  # agents and landmarks uniform in [-1, 1]^2

    def observations(self, pos: torch.Tensor, vel: torch.Tensor) -> list[torch.Tensor]:
        n = self.n
        e = pos.shape[0]
        p, v = pos[:, :n], vel[:, :n]
        landmark_rel = (pos[:, None, n:] - p[:, :, None]).reshape(e, n, -1)  # [E, n, 2n]
        other_rel = (p[:, others_index(n, pos.device)] - p[:, :, None]).reshape(e, n, -1)
        # Agents are silent: mpe2 still appends the others' (all-zero) comm state.
        comm = pos.new_zeros((e, n, DIM_C * (n - 1)))
        return [torch.cat((v, p, landmark_rel, other_rel, comm), dim=-1)]

    def rewards(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        n = self.n
        p = pos[:, :n]
        to_landmark = p[:, :, None] - pos[:, None, n:]  # [E, agents, landmarks, 2]
        dist_landmark = torch.sqrt((to_landmark * to_landmark).sum(-1))
        global_reward = -dist_landmark.min(dim=1).values.sum(-1)  # [E]
        # (A compiled env step skips the check: it redoes a non-finite world eagerly.)
        if not in_compiled_step() and not math.isfinite(global_reward.sum()):
            # mpe2 takes Python's ``min`` over the agents in order, which is NaN only if
            # the first agent's distance is NaN and otherwise skips NaN distances (a NaN
            # world comes e.g. from coincident agents); ``torch.min`` is NaN if any is.
            skip_nan = torch.nan_to_num(
                dist_landmark, nan=math.inf, posinf=math.inf, neginf=-math.inf
            )
            first = dist_landmark[:, 0]  # [E, landmarks]
            nearest = torch.where(first.isnan(), first, skip_nan.min(dim=1).values)
            global_reward = -nearest.sum(-1)  # [E]
        delta = p[:, :, None] - p[:, None, :]  # [E, n, n, 2]
        dist = torch.sqrt((delta * delta).sum(-1))
        eye = torch.eye(n, dtype=torch.bool, device=pos.device)
        contacts = ((dist < 2 * AGENT_SIZE) & ~eye).to(pos.dtype).sum(-1)  # [E, n]
        local_reward = -contacts
        return global_reward[:, None] * (1 - self.local_ratio) + local_reward * self.local_ratio
