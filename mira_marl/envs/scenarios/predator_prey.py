"""Predator-prey: mpe2's ``simple_tag_v3`` with full observability.

Predators (mpe2's ``adversary_*``, size 0.075, accel 3, max speed 1) share +10 for
every predator-prey contact; each prey (``agent_*``, size 0.05, accel 4, max speed 1.3)
gets -10 per predator touching it and a boundary penalty. Obstacles (size 0.2) are
immovable colliders.

Prey behaviour (``prey_policy``): ``random`` (the paper's, a fresh uniform action every
step), any other scripted policy (``flee``, ``still``, ``circle``, ``landmark``, ``shy_k``; see
``mira_marl.envs.scripted``), ``None`` (the prey learns), or ``mixture``: a hidden type
drawn per env and per prey from ``prey_pool`` at each episode start, and switched every
``prey_switch`` steps if that is positive (see ``MixtureSpec``). The type in force is in
``VecStep.info["prey_type"]``, never in observations or state.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch

from mira_marl.envs.core import EntitySpec
from mira_marl.envs.scenarios.base import Scenario, check_count, check_entities, others_index
from mira_marl.envs.scripted import MixtureSpec, mixture_option

#: Prey types a mixture draws from unless ``prey_pool`` says otherwise.
DEFAULT_PREY_POOL = ("random", "flee", "still", "circle", "landmark")

PREDATOR_COLOR = (0.85, 0.35, 0.35)
PREY_COLOR = (0.35, 0.85, 0.35)
OBSTACLE_COLOR = (0.25, 0.25, 0.25)


def boundary_penalty(x: torch.Tensor) -> torch.Tensor:
    """mpe2's ``bound`` on ``|coordinate|``: 0 below 0.9, linear to 1, then exp capped at 10."""
    linear = (x - 0.9) * 10
    expo = torch.clamp(torch.exp(2 * x - 2), max=10.0)
    return torch.where(x < 0.9, torch.zeros_like(x), torch.where(x < 1.0, linear, expo))


class PredatorPrey(Scenario):
    name: ClassVar[str] = "predator_prey"
    mpe2_name: ClassVar[str] = "simple_tag_v3"
    linear_observations: ClassVar[bool] = True
    team_names: ClassVar[tuple[str, ...]] = ("predators", "prey")
    option_defaults: ClassVar[dict[str, Any]] = {
        "num_predators": 3,
        "num_prey": 1,
        "num_obstacles": 2,
        "prey_policy": "random",
        "prey_pool": None,
        "prey_switch": 0,
    }

    def __init__(
        self,
        num_predators: int = 3,
        num_prey: int = 1,
        num_obstacles: int = 2,
        prey_policy: str | None = "random",
        prey_pool: tuple[str, ...] | list[str] | str | None = None,
        prey_switch: int = 0,
    ) -> None:
        self.num_predators = check_count("num_predators", num_predators)
        self.num_prey = check_count("num_prey", num_prey)
        self.num_obstacles = check_count("num_obstacles", num_obstacles, minimum=0)
        check_entities(
            {"num_predators": num_predators, "num_prey": num_prey, "num_obstacles": num_obstacles}
        )
        self.prey_policy = prey_policy
        self._mixture = mixture_option(
            "prey", prey_policy, prey_pool, prey_switch, DEFAULT_PREY_POOL
        )
        preds = [
            EntitySpec(f"adversary_{i}", 0.075, True, True, PREDATOR_COLOR, 3.0, 1.0)
            for i in range(num_predators)
        ]
        prey = [
            EntitySpec(f"agent_{i}", 0.05, True, True, PREY_COLOR, 4.0, 1.3)
            for i in range(num_prey)
        ]
        obstacles = [
            EntitySpec(f"landmark {i}", 0.2, False, True, OBSTACLE_COLOR, is_agent=False)
            for i in range(num_obstacles)
        ]
        self.entities = preds + prey + obstacles
        self.teams = [0] * num_predators + [1] * num_prey
        self.predator_names = [e.name for e in preds]
        self.prey_names = [e.name for e in prey]

    def default_scripted(self) -> dict[str, str]:
        # The paper's setting: predators learn, the prey acts at random.
        if self.prey_policy is None:
            return {}
        return {name: self.prey_policy for name in self.prey_names}

    def mixture(self) -> MixtureSpec | None:
        return self._mixture

    def mpe2_kwargs(self) -> dict[str, Any]:
        return {
            "num_adversaries": self.num_predators,
            "num_good": self.num_prey,
            "num_obstacles": self.num_obstacles,
        }

    def reset_positions(
        self, num_envs: int, generator: torch.Generator, device: torch.device, dtype: torch.dtype
    ) -> torch.Tensor:
        n, m = self.num_agents, self.num_obstacles
        u = torch.rand((num_envs, n + m, 2), generator=generator, device=device, dtype=dtype)
        # Agents uniform in [-1, 1]^2, obstacles in [-0.9, 0.9]^2 (mpe2 reset_world).
        scale = torch.tensor([1.0] * n + [0.9] * m, device=device, dtype=dtype)[:, None]
        return (2 * u - 1) * scale

    def observations(self, pos: torch.Tensor, vel: torch.Tensor) -> list[torch.Tensor]:
        n, a = self.num_agents, self.num_predators
        e = pos.shape[0]
        p, v = pos[:, :n], vel[:, :n]  # [E, n, 2]
        landmark_rel = (pos[:, None, n:] - p[:, :, None]).reshape(e, n, -1)  # [E, n, 2L]
        others = others_index(n, pos.device)
        other_rel = (p[:, others] - p[:, :, None]).reshape(e, n, -1)  # [E, n, 2(n-1)]
        base = torch.cat((v, p, landmark_rel, other_rel), dim=-1)
        # Every predator sees the velocity of every prey; a prey sees the other prey's.
        prey_vel = v[:, a:]  # [E, G, 2]
        pred_obs = torch.cat(
            (base[:, :a], prey_vel.reshape(e, 1, -1).expand(e, a, -1)), dim=-1
        )  # [E, A, 4 + 2L + 2(n-1) + 2G]
        if self.num_prey > 1:
            prey_others = others_index(self.num_prey, pos.device)
            prey_obs = torch.cat(
                (base[:, a:], prey_vel[:, prey_others].reshape(e, self.num_prey, -1)), dim=-1
            )
        else:
            prey_obs = base[:, a:]
        return [pred_obs, prey_obs]

    def capture_matrix(self, pos: torch.Tensor) -> torch.Tensor:
        """``[E, A, G]`` whether predator a touches prey g (strict ``dist < r_a + r_g``)."""
        a, n = self.num_predators, self.num_agents
        delta = pos[:, :a, None] - pos[:, None, a:n]  # [E, A, G, 2]
        dist = torch.sqrt((delta * delta).sum(-1))
        return dist < (0.075 + 0.05)

    def rewards(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        a, n = self.num_predators, self.num_agents
        caught = self.capture_matrix(pos).to(pos.dtype)  # [E, A, G]
        pred_reward = 10.0 * caught.sum((1, 2))  # [E], shared by every predator
        prey_reward = -10.0 * caught.sum(1)  # [E, G]
        prey_reward = prey_reward - boundary_penalty(pos[:, a:n].abs()).sum(-1)
        return torch.cat((pred_reward[:, None].expand(-1, a), prey_reward), dim=1)
