"""Scripted policies for agents that do not learn (the paper's random prey, among others).

A scripted policy is a callable ``policy(ctx) -> actions`` where ``ctx`` is a
``ScriptContext``; it returns ``[E, k, 5]`` floats in ``[0, 1]`` for continuous
actions or ``[E, k]`` integers in ``[0, 4]`` for discrete ones, for the ``k`` agents it
drives. Register your own with ``register_scripted_policy``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from mira_marl.envs.core import NUM_MOVE_ACTIONS


@dataclass
class ScriptContext:
    """What a scripted policy may look at."""

    agent_index: torch.Tensor
    """``[k]`` indices (into all agents) of the agents this policy drives."""
    pos: torch.Tensor
    """``[E, K, 2]`` positions of every entity (agents first)."""
    vel: torch.Tensor
    """``[E, K, 2]`` velocities of every entity."""
    teams: torch.Tensor
    """``[num_agents]`` team id of every agent."""
    continuous: bool
    generator: torch.Generator


ScriptedPolicy = Callable[[ScriptContext], torch.Tensor]


def random_policy(ctx: ScriptContext) -> torch.Tensor:
    """Uniform over the action space (what ``action_space.sample()`` does in mpe2)."""
    e, k = ctx.pos.shape[0], ctx.agent_index.numel()
    if ctx.continuous:
        return torch.rand(
            (e, k, NUM_MOVE_ACTIONS),
            generator=ctx.generator,
            device=ctx.pos.device,
            dtype=ctx.pos.dtype,
        )
    return torch.randint(
        0, NUM_MOVE_ACTIONS, (e, k), generator=ctx.generator, device=ctx.pos.device
    )


def still_policy(ctx: ScriptContext) -> torch.Tensor:
    """The no-op action: no control force (the agent still drifts and can be pushed)."""
    e, k = ctx.pos.shape[0], ctx.agent_index.numel()
    if ctx.continuous:
        return ctx.pos.new_zeros((e, k, NUM_MOVE_ACTIONS))
    return torch.zeros((e, k), dtype=torch.long, device=ctx.pos.device)


def flee_policy(ctx: ScriptContext) -> torch.Tensor:
    """Full thrust straight away from the nearest agent of another team.

    Continuous: the push along each axis is proportional to the escape direction, scaled
    so the larger component is 1. Discrete: the axis with the larger component. With no
    other team (cooperative tasks) the agent flees the nearest other agent.
    """
    n = ctx.teams.numel()
    if n == 1:
        return still_policy(ctx)
    me = ctx.agent_index  # [k]
    agents_pos = ctx.pos[:, :n]  # [E, n, 2]
    away = agents_pos[:, me, None] - agents_pos[:, None, :]  # [E, k, n, 2]
    dist = torch.sqrt((away * away).sum(-1))  # [E, k, n]
    rival = ctx.teams[None, :] != ctx.teams[me][:, None]  # [k, n]
    other = torch.arange(n, device=me.device)[None, :] != me[:, None]  # [k, n]
    rival = torch.where(rival.any(dim=1, keepdim=True), rival, other)
    dist = torch.where(rival[None], dist, torch.full_like(dist, float("inf")))
    nearest = dist.argmin(-1)  # [E, k]
    direction = torch.gather(away, 2, nearest[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    if ctx.continuous:
        scale = direction.abs().amax(-1, keepdim=True).clamp_min(1e-12)
        d = direction / scale  # [E, k, 2], larger component +-1
        zero = torch.zeros_like(d[..., 0])
        return torch.stack(
            (
                zero,
                (-d[..., 0]).clamp_min(0),
                d[..., 0].clamp_min(0),
                (-d[..., 1]).clamp_min(0),
                d[..., 1].clamp_min(0),
            ),
            dim=-1,
        )
    x_major = direction[..., 0].abs() >= direction[..., 1].abs()
    x_action = torch.where(direction[..., 0] >= 0, 2, 1)
    y_action = torch.where(direction[..., 1] >= 0, 4, 3)
    return torch.where(x_major, x_action, y_action).long()


SCRIPTED_POLICIES: dict[str, ScriptedPolicy] = {
    "random": random_policy,
    "still": still_policy,
    "flee": flee_policy,
}


def register_scripted_policy(name: str, policy: ScriptedPolicy) -> None:
    """Make ``policy`` available by ``name`` in the ``scripted`` env option."""
    if not callable(policy):
        raise TypeError(f"scripted policy {name!r} must be callable, got {type(policy).__name__}")
    SCRIPTED_POLICIES[name] = policy


def resolve_scripted_policy(agent: str, spec: str | ScriptedPolicy) -> ScriptedPolicy:
    if callable(spec):
        return spec
    if spec not in SCRIPTED_POLICIES:
        raise ValueError(
            f"unknown scripted policy {spec!r} for agent {agent!r}; "
            f"allowed: {sorted(SCRIPTED_POLICIES)} or a callable"
        )
    return SCRIPTED_POLICIES[spec]
