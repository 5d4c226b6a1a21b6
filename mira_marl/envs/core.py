"""Batched Multi-agent Particle Environment physics, identical to ``mpe2`` 1.1.1.

Every quantity carries a leading env dimension ``E``. Entities are ordered as in
mpe2's ``World.entities``: agents first, then landmarks, so index ``k`` here is
index ``k`` there. The integration follows ``mpe2._mpe_utils.core.World`` step by
step (see ``MPEPhysics.step``); constants are mpe2's defaults.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: mpe2 ``World`` defaults.
DT = 0.1
DAMPING = 0.25
CONTACT_FORCE = 1e2
CONTACT_MARGIN = 1e-3
#: mpe2 ``SimpleEnv._set_action``: agents with ``accel=None`` use sensitivity 5.
DEFAULT_ACCEL = 5.0
#: Number of movement actions: no-op, -x, +x, -y, +y.
NUM_MOVE_ACTIONS = 5

# Discrete action k -> unit force direction, as in mpe2 ``_set_action``.
_DISCRETE_DIRECTIONS = ((0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0))


@dataclass(frozen=True)
class EntitySpec:
    """Static properties of one entity (an agent or a landmark)."""

    name: str
    size: float
    movable: bool
    collide: bool
    color: tuple[float, float, float]
    accel: float | None = None
    max_speed: float | None = None
    is_agent: bool = True


class MPEPhysics:
    """Integrates positions and velocities of ``K`` entities in ``E`` envs at once.

    Args:
        entities: the entities in mpe2 order (agents first, then landmarks).
        device, dtype: where and in which precision state lives.
    """

    def __init__(
        self,
        entities: Sequence[EntitySpec],
        *,
        device: torch.device,
        dtype: torch.dtype,
        dt: float = DT,
        damping: float = DAMPING,
        contact_force: float = CONTACT_FORCE,
        contact_margin: float = CONTACT_MARGIN,
    ) -> None:
        self.entities = tuple(entities)
        self.dt, self.damping = dt, damping
        self.contact_force, self.contact_margin = contact_force, contact_margin
        k = len(self.entities)
        kw = {"device": device, "dtype": dtype}
        self.size = torch.tensor([e.size for e in self.entities], **kw)  # [K]
        self.movable = torch.tensor([e.movable for e in self.entities], device=device)
        collide = torch.tensor([e.collide for e in self.entities], device=device)
        # Sum of radii for every pair: mpe2's dist_min.
        self.dist_min = self.size[:, None] + self.size[None, :]  # [K, K]
        # Force on receiver a from source b exists iff both collide, a != b and a can move
        # (mpe2 returns None for immovable entities and skips non-colliders).
        eye = torch.eye(k, dtype=torch.bool, device=device)
        pair = collide[:, None] & collide[None, :] & ~eye & self.movable[:, None]
        self.pair_mask = pair.to(dtype)  # [K, K]
        # Keeps the self-pair distance away from zero so delta / dist stays finite.
        self.self_pad = eye.to(dtype)
        self.any_contact = bool(pair.any())
        inf = math.inf
        self.max_speed = torch.tensor(
            [e.max_speed if e.max_speed is not None else inf for e in self.entities], **kw
        )  # [K]
        self.has_max_speed = bool(torch.isfinite(self.max_speed).any())

    def contact_forces(self, pos: torch.Tensor) -> torch.Tensor:
        """Softplus contact force on every entity. ``pos [E, K, 2]`` -> ``[E, K, 2]``."""
        delta = pos[:, :, None, :] - pos[:, None, :, :]  # [E, K, K, 2], p_a - p_b
        dist = torch.sqrt((delta * delta).sum(-1)) + self.self_pad  # [E, K, K]
        k = self.contact_margin
        # mpe2: np.logaddexp(0, -(dist - dist_min) / k) * k; no distance cutoff.
        penetration = F.softplus(-(dist - self.dist_min) / k) * k
        scale = (penetration / dist) * self.pair_mask  # [E, K, K]
        force = self.contact_force * delta * scale[..., None]
        return force.sum(2)

    def step(
        self, pos: torch.Tensor, vel: torch.Tensor, action_force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One mpe2 ``World.step``.

        Args:
            pos, vel: ``[E, K, 2]`` entity positions and velocities.
            action_force: ``[E, K, 2]`` the agents' control forces (already scaled by
                accel; zero for landmarks).

        Returns:
            the new ``(pos, vel)``.
        """
        force = action_force
        if self.any_contact:
            force = force + self.contact_forces(pos)
        # Position moves with the *old* velocity, then velocity is damped and forced
        # (mass is 1 for every entity in mpe2). Immovable entities have zero velocity
        # and receive no force, so the same update leaves them in place exactly.
        pos = pos + vel * self.dt
        vel = vel * (1 - self.damping)
        vel = vel + force * self.dt
        if self.has_max_speed:
            speed = torch.sqrt(vel[..., 0] * vel[..., 0] + vel[..., 1] * vel[..., 1])  # [E, K]
            too_fast = speed > self.max_speed
            clipped = vel / speed[..., None] * self.max_speed[:, None]
            vel = torch.where(too_fast[..., None], clipped, vel)
        return pos, vel


def discrete_directions(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[5, 2]`` unit force of each discrete action."""
    return torch.tensor(_DISCRETE_DIRECTIONS, device=device, dtype=dtype)


def continuous_to_direction(action: torch.Tensor) -> torch.Tensor:
    """mpe2's continuous mapping ``[..., 5] -> [..., 2]``: (a2 - a1, a4 - a3)."""
    return torch.stack(
        (action[..., 2] - action[..., 1], action[..., 4] - action[..., 3]), dim=-1
    )
