"""Batched Multi-agent Particle Environment physics, identical to ``mpe2`` 1.1.1.

Every quantity carries a leading env dimension ``E``. Entities are ordered as in
mpe2's ``World.entities``: agents first, then landmarks, so index ``k`` here is
index ``k`` there. The integration follows ``mpe2._mpe_utils.core.World`` step by
step (see ``MPEPhysics.step``); constants are mpe2's defaults.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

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

# Set while an env traces its compiled step (``MPEVecEnv(compile=True)``).
_tracing_step = False


def in_compiled_step() -> bool:
    """True while a step is being compiled (``torch.compile``, or the env tracing its own
    compiled step). A scenario skips its data-dependent repairs of non-finite worlds
    then: the compiled step redoes a non-finite world eagerly."""
    return _tracing_step or torch.compiler.is_compiling()


@contextlib.contextmanager
def tracing_step() -> Iterator[None]:
    """Mark the code inside as the tracing of a compiled step (``in_compiled_step``)."""
    global _tracing_step
    before, _tracing_step = _tracing_step, True
    try:
        yield
    finally:
        _tracing_step = before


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

    Contacts are evaluated only on the pairs ``a < b`` that can exert a force (both
    collide, at least one movable). Gathering pair offsets and scattering pair forces
    back onto entities are both written as matmuls with fixed 0/+-1 matrices on the
    flat ``[E, 2K]`` state: exact for finite values (every output is a single signed
    term plus zeros) and far faster on CPU than broadcasting over a trailing dimension
    of 2. A non-finite value would leak through them (``0 * NaN = NaN``) to every entity
    of its env, so the envs whose contact forces are not all finite are recomputed pair
    by pair (see ``contact_forces``).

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
        kw: dict[str, Any] = {"device": device, "dtype": dtype}
        pairs = [
            (a, b)
            for a in range(k)
            for b in range(a + 1, k)
            if self.entities[a].collide
            and self.entities[b].collide
            and (self.entities[a].movable or self.entities[b].movable)
        ]
        p = len(pairs)
        self.num_pairs = p
        # gather [2K, 2P]: columns 0..P-1 give x_a - x_b, columns P..2P-1 give y_a - y_b.
        gather = torch.zeros((2 * k, 2 * p), **kw)
        # scatter [2P, 2K]: pair force (+f on a, -f on b) onto movable entities only;
        # mpe2 gives immovable entities no force.
        scatter = torch.zeros((2 * p, 2 * k), **kw)
        for j, (a, b) in enumerate(pairs):
            for c in range(2):
                gather[2 * a + c, c * p + j] = 1.0
                gather[2 * b + c, c * p + j] = -1.0
                if self.entities[a].movable:
                    scatter[c * p + j, 2 * a + c] = 1.0
                if self.entities[b].movable:
                    scatter[c * p + j, 2 * b + c] = -1.0
        self.pair_gather, self.pair_scatter = gather, scatter
        # The same pairs as indices, for the pair-by-pair path: pair j pushes +f onto
        # entity a and -f onto entity b, each only if that entity is movable.
        idx: dict[str, Any] = {"device": device, "dtype": torch.long}
        self.pair_a = torch.tensor([a for a, _ in pairs], **idx)  # [P]
        self.pair_b = torch.tensor([b for _, b in pairs], **idx)  # [P]
        push_a = [(j, a) for j, (a, _) in enumerate(pairs) if self.entities[a].movable]
        push_b = [(j, b) for j, (_, b) in enumerate(pairs) if self.entities[b].movable]
        pushes = push_a + push_b
        self.push_pair = torch.tensor([j for j, _ in pushes], **idx)  # [M]
        self.push_entity = torch.tensor([i for _, i in pushes], **idx)  # [M]
        signs = [1.0] * len(push_a) + [-1.0] * len(push_b)
        self.push_sign = torch.tensor(signs, **kw)[:, None]  # [M, 1]
        self.pair_dist_min = torch.tensor(
            [self.entities[a].size + self.entities[b].size for a, b in pairs], **kw
        )  # [P]
        max_speed = [e.max_speed if e.max_speed is not None else math.inf for e in self.entities]
        self.max_speed = torch.tensor(max_speed, **kw)  # [K]
        self.max_speed_xy = self.max_speed.repeat_interleave(2)  # [2K]
        self.has_max_speed = bool(torch.isfinite(self.max_speed).any())

    def _pair_scale(self, dist: torch.Tensor) -> torch.Tensor:
        """``penetration / dist`` of each pair, ``[E, P]``.

        mpe2: ``np.logaddexp(0, -(dist - dist_min) / k) * k``, no distance cutoff, then
        ``force = contact_force * delta / dist * penetration``. Coincident entities give
        ``0 / 0 = NaN`` there, and so here.
        """
        k_m = self.contact_margin
        penetration = F.softplus(-(dist - self.pair_dist_min) / k_m) * k_m
        return penetration / dist

    def _contact_forces_dense(self, pos: torch.Tensor) -> torch.Tensor:
        """The matmul path; exact while every value is finite. ``[E, K, 2]``."""
        e, k, _ = pos.shape
        p = self.num_pairs
        delta = pos.reshape(e, 2 * k) @ self.pair_gather  # [E, 2P] = (dx..., dy...)
        dx, dy = delta[:, :p], delta[:, p:]
        dist = torch.sqrt(dx * dx + dy * dy)  # [E, P]
        force = self.contact_force * delta * self._pair_scale(dist).repeat(1, 2)  # [E, 2P]
        return (force @ self.pair_scatter).reshape(e, k, 2)

    def _contact_forces_pairwise(self, pos: torch.Tensor) -> torch.Tensor:
        """Gathers and scatters by index, so a NaN pair reaches only its own movable
        entities, as mpe2's pair loop does. ``[E, K, 2]``."""
        delta = pos[:, self.pair_a] - pos[:, self.pair_b]  # [E, P, 2]
        dx, dy = delta[..., 0], delta[..., 1]
        dist = torch.sqrt(dx * dx + dy * dy)  # [E, P]
        force = self.contact_force * delta * self._pair_scale(dist)[..., None]  # [E, P, 2]
        push = force[:, self.push_pair] * self.push_sign  # [E, M, 2]
        return torch.zeros_like(pos).index_add_(1, self.push_entity, push)

    def contact_forces(self, pos: torch.Tensor, exact_nonfinite: bool = True) -> torch.Tensor:
        """Softplus contact force on every entity. ``pos [E, K, 2]`` -> ``[E, K, 2]``.
        ``exact_nonfinite=False``: the matmul path only (a compiled step's, which redoes
        a step with any non-finite value eagerly)."""
        force = self._contact_forces_dense(pos)
        if not exact_nonfinite:
            return force
        # A non-finite pair force (coincident entities, or a world already NaN) turns the
        # whole env NaN through the matmuls, obstacles included; mpe2 confines it to the
        # pair. One sum tells whether any env is affected; only those are then recomputed
        # pair by pair.
        if not math.isfinite(force.sum()):
            bad = (~torch.isfinite(force).flatten(1).all(dim=1)).nonzero().squeeze(1)  # [B]
            force[bad] = self._contact_forces_pairwise(pos[bad])
        return force

    def step(
        self,
        pos: torch.Tensor,
        vel: torch.Tensor,
        action_force: torch.Tensor,
        exact_nonfinite: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One mpe2 ``World.step``.

        Args:
            pos, vel: ``[E, K, 2]`` entity positions and velocities.
            action_force: ``[E, K, 2]`` the agents' control forces (already scaled by
                accel; zero for landmarks).
            exact_nonfinite: see ``contact_forces``.

        Returns:
            the new ``(pos, vel)``.
        """
        force = action_force
        if self.num_pairs:
            force = force + self.contact_forces(pos, exact_nonfinite)
        # Position moves with the *old* velocity, then velocity is damped and forced
        # (mass is 1 for every entity in mpe2). Immovable entities have zero velocity
        # and receive no force, so the same update leaves them in place exactly.
        pos = pos + vel * self.dt
        vel = vel * (1 - self.damping)
        vel = vel + force * self.dt
        if self.has_max_speed:
            e, k, _ = vel.shape
            flat = vel.reshape(e, 2 * k)
            # Elementwise, not a matmul: one entity's NaN velocity must not reach the
            # others' speeds. A NaN speed compares False and stays unclipped, as in mpe2.
            sq = vel * vel  # [E, K, 2]
            speed = torch.sqrt(sq[..., 0] + sq[..., 1])  # [E, K]
            speed_xy = speed.repeat_interleave(2, dim=1)  # [E, 2K]
            clipped = flat / speed_xy * self.max_speed_xy
            vel = torch.where(speed_xy > self.max_speed_xy, clipped, flat).reshape(e, k, 2)
        return pos, vel


def discrete_directions(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[5, 2]`` unit force of each discrete action."""
    return torch.tensor(_DISCRETE_DIRECTIONS, device=device, dtype=dtype)


def continuous_to_direction(action: torch.Tensor) -> torch.Tensor:
    """mpe2's continuous mapping ``[..., 5] -> [..., 2]``: (a2 - a1, a4 - a3)."""
    return torch.stack((action[..., 2] - action[..., 1], action[..., 4] - action[..., 3]), dim=-1)
