"""Scripted policies for agents that do not learn (the paper's random prey, among others).

A scripted policy is a callable ``policy(ctx) -> actions`` where ``ctx`` is a
``ScriptContext``; it returns ``[E, k, 5]`` floats in ``[0, 1]`` for continuous
actions or ``[E, k]`` integers in ``[0, 4]`` for discrete ones, for the ``k`` agents it
drives. Register your own with ``register_scripted_policy``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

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


def _uniform_actions(ctx: ScriptContext, lead: tuple[int, ...]) -> torch.Tensor:
    """Uniform actions ``[*lead, E, k(, 5)]``, drawn from ``ctx.generator`` in one call."""
    e, k = ctx.pos.shape[0], ctx.agent_index.numel()
    if ctx.continuous:
        return torch.rand(
            (*lead, e, k, NUM_MOVE_ACTIONS),
            generator=ctx.generator,
            device=ctx.pos.device,
            dtype=ctx.pos.dtype,
        )
    return torch.randint(
        0, NUM_MOVE_ACTIONS, (*lead, e, k), generator=ctx.generator, device=ctx.pos.device
    )


def random_policy(ctx: ScriptContext) -> torch.Tensor:
    """Uniform over the action space (what ``action_space.sample()`` does in mpe2)."""
    return _uniform_actions(ctx, ())


def random_policy_steps(ctx: ScriptContext, steps: int) -> torch.Tensor:
    """``steps`` calls of ``random_policy`` at once, stacked ``[steps, E, k, ...]``: the
    same numbers where the generator hands them out one element after another whatever
    the shape of a draw (a CPU generator; ``MPEVecEnv.rollout`` checks before using it)."""
    return _uniform_actions(ctx, (steps,))


def still_policy(ctx: ScriptContext) -> torch.Tensor:
    """The no-op action: no control force (the agent still drifts and can be pushed)."""
    e, k = ctx.pos.shape[0], ctx.agent_index.numel()
    if ctx.continuous:
        return ctx.pos.new_zeros((e, k, NUM_MOVE_ACTIONS))
    return torch.zeros((e, k), dtype=torch.long, device=ctx.pos.device)


def flee_policy(ctx: ScriptContext) -> torch.Tensor:
    """Full thrust straight away from the nearest agent of another team (see
    ``direction_to_action``). With no other team (cooperative tasks) the agent flees the
    nearest other agent."""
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
    return direction_to_action(direction, ctx.continuous)


def direction_to_action(direction: torch.Tensor, continuous: bool) -> torch.Tensor:
    """The action that pushes along ``direction [E, k, 2]`` as hard as the action space allows.

    Continuous: the push along each axis is proportional to the direction, scaled so the
    larger component is 1. Discrete: the axis with the larger component.
    """
    if continuous:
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


def _nearest_landmark_offset(ctx: ScriptContext) -> torch.Tensor:
    """``[E, k, 2]`` from each driven agent to its nearest landmark (to the origin if none)."""
    n = ctx.teams.numel()
    me = ctx.pos[:, ctx.agent_index]  # [E, k, 2]
    landmarks = ctx.pos[:, n:]  # [E, L, 2]
    if landmarks.shape[1] == 0:
        return -me
    offset = landmarks[:, None] - me[:, :, None]  # [E, k, L, 2]
    nearest = (offset * offset).sum(-1).argmin(-1)  # [E, k]
    return torch.gather(offset, 2, nearest[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)


def follow_policy(ctx: ScriptContext) -> torch.Tensor:
    """Full thrust towards the nearest other agent, of any team (a teammate that tags
    along, or a prey that runs into the predators)."""
    n = ctx.teams.numel()
    if n == 1:
        return still_policy(ctx)
    me = ctx.agent_index  # [k]
    agents_pos = ctx.pos[:, :n]  # [E, n, 2]
    toward = agents_pos[:, None, :] - agents_pos[:, me, None]  # [E, k, n, 2]
    dist = torch.sqrt((toward * toward).sum(-1))  # [E, k, n]
    self_mask = torch.arange(n, device=me.device)[None, :] == me[:, None]  # [k, n]
    dist = torch.where(self_mask[None], torch.full_like(dist, float("inf")), dist)
    nearest = dist.argmin(-1)  # [E, k]
    direction = torch.gather(toward, 2, nearest[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    return direction_to_action(direction, ctx.continuous)


#: Orbit radius of ``circle`` around the centre of its landmark (obstacles have size 0.2).
CIRCLE_RADIUS = 0.4
#: Orbit speed of ``circle``, below the prey's top speed (1.3) so it can hold the turn.
CIRCLE_SPEED = 0.6


def circle_policy(ctx: ScriptContext) -> torch.Tensor:
    """Orbit the nearest landmark counter-clockwise at ``CIRCLE_RADIUS``.

    The agent pushes towards a desired velocity: ``CIRCLE_SPEED`` along the tangent plus
    ``2 (r - R)`` towards the orbit, so an agent off the orbit spirals onto it. Without
    landmarks it orbits the origin. Its position and velocity at one step look like any
    other type's; the turning shows only over several steps.
    """
    to_centre = _nearest_landmark_offset(ctx)  # [E, k, 2]
    r = torch.sqrt((to_centre * to_centre).sum(-1, keepdim=True)).clamp_min(1e-6)  # [E, k, 1]
    inward = to_centre / r
    # Counter-clockwise around the centre: the inward unit vector turned by -90 degrees.
    tangent = torch.stack((inward[..., 1], -inward[..., 0]), dim=-1)
    wanted = CIRCLE_SPEED * tangent + 2.0 * (r - CIRCLE_RADIUS) * inward  # [E, k, 2]
    return direction_to_action(wanted - ctx.vel[:, ctx.agent_index], ctx.continuous)


def landmark_policy(ctx: ScriptContext) -> torch.Tensor:
    """Full thrust towards the nearest landmark: the agent ends up pressed against an
    obstacle (predator_prey) or parked on a landmark (cooperative_navigation)."""
    return direction_to_action(_nearest_landmark_offset(ctx), ctx.continuous)


#: How close its feared rival may come before a ``shy_<k>`` agent flees it.
SHY_RADIUS = 0.5
#: ``shy_0`` .. ``shy_<SHY_TYPES - 1>`` are registered.
SHY_TYPES = 4


def shy_policy(k: int) -> ScriptedPolicy:
    """``shy_<k>``: still until the ``k``-th agent of another team (in agent order: the
    ``k``-th predator for a prey) comes within ``SHY_RADIUS``, then full thrust away from
    that agent, and from no other. With fewer than ``k + 1`` rivals it stays still.

    Why it exists: a pool of ``shy_0``, ``shy_1``, ... is one where a team's best play
    depends on the hidden type and nothing observed gives it away early. Far from every
    predator each type is a still prey; the team that knows which predator the prey fears
    holds that one back and sends the others in, so the prey stays put while they touch
    it, whereas a team that sends everyone in triggers the flight (the prey is faster).
    Which rival a prey fears shows only once it flees."""

    def policy(ctx: ScriptContext) -> torch.Tensor:
        n = ctx.teams.numel()
        me = ctx.agent_index  # [d] the driven agents
        rival = ctx.teams[None, :] != ctx.teams[me][:, None]  # [d, n]
        # The k-th rival of each driven agent, as a one-hot over the agents.
        feared = rival & (rival.long().cumsum(1) == k + 1)  # [d, n]
        has = feared.any(1)  # [d]
        target = feared.long().argmax(1)  # [d] (0 where there is none; masked by ``has``)
        away = ctx.pos[:, me] - ctx.pos[:, :n][:, target]  # [E, d, 2]
        dist = torch.sqrt((away * away).sum(-1))  # [E, d]
        flee = has[None] & (dist < SHY_RADIUS)  # [E, d]
        flight, still = direction_to_action(away, ctx.continuous), still_policy(ctx)
        if ctx.continuous:
            return torch.where(flee[..., None], flight, still)
        return torch.where(flee, flight, still)

    policy.__name__ = f"shy_{k}_policy"
    return policy


SCRIPTED_POLICIES: dict[str, ScriptedPolicy] = {
    "random": random_policy,
    "still": still_policy,
    "flee": flee_policy,
    "circle": circle_policy,
    "landmark": landmark_policy,
    "follow": follow_policy,
    **{f"shy_{k}": shy_policy(k) for k in range(SHY_TYPES)},
}


#: ``rollout_kind``: the policy draws from the env's generator, in a shape that does not
#: depend on the state (only on ``E``, ``k``, the action format), and reads nothing else.
DRAWS = "draws"
#: ``rollout_kind``: the policy is a pure tensor function of the state; it draws nothing.
PURE = "pure"

# The built-in policies' kinds, keyed by the function itself: a name registered again
# (``register_scripted_policy``) maps to another function, which has no kind.
_ROLLOUT_KINDS: dict[ScriptedPolicy, str] = {
    random_policy: DRAWS,  # one torch.rand / torch.randint of shape (E, k[, 5])
    # Functions of (pos, vel, teams, agent_index) without a draw; a new built-in is
    # listed here only once it is checked to be one.
    still_policy: PURE,
    flee_policy: PURE,
    circle_policy: PURE,
    landmark_policy: PURE,
    follow_policy: PURE,
    **{SCRIPTED_POLICIES[f"shy_{k}"]: PURE for k in range(SHY_TYPES)},
}


def rollout_kind(policy: ScriptedPolicy) -> str | None:
    """How ``MPEVecEnv.rollout`` can run ``policy`` inside its compiled graph of K steps:
    ``DRAWS`` (its draws are made before the graph, in eager's order, and fed to it),
    ``PURE`` (it runs inside the graph), or None for any other callable (a registered or a
    custom one), whose env ``rollout`` steps one ``step`` at a time instead."""
    try:
        return _ROLLOUT_KINDS.get(policy)
    except TypeError:  # an unhashable callable: not a built-in
        return None


#: The scripted-policy name that stands for "a hidden type drawn from the scenario's pool".
MIXTURE = "mixture"


@dataclass(frozen=True)
class MixtureSpec:
    """A scripted group whose policy is a hidden type drawn per env from ``pool``.

    Each env draws its type (per driven agent) uniformly from ``pool`` at every episode
    start; with ``switch = K > 0`` it also switches every K steps within the episode, to a
    type drawn uniformly from the *other* types, so every switch is a change. The type in
    force at a step is reported in ``VecStep.info[info_key]`` as ``[E, k]`` indices into
    ``pool``; it never enters observations or state.
    """

    pool: tuple[str, ...]
    switch: int = 0
    info_key: str = "prey_type"


def mixture_option(
    role: str, policy: str | None, pool: Any, switch: Any, default_pool: tuple[str, ...]
) -> MixtureSpec | None:
    """Validate a scenario's ``<role>_policy`` / ``<role>_pool`` / ``<role>_switch`` options;
    the mixture they describe, or ``None`` unless ``<role>_policy="mixture"``. ``pool`` may
    be a sequence of names or one comma-separated string (as ``--env-option`` gives it)."""
    if isinstance(switch, bool) or not isinstance(switch, int) or switch < 0:
        raise ValueError(
            f"option '{role}_switch' must be an integer >= 0 (0: one type per episode), "
            f"got {switch!r}"
        )
    if policy != MIXTURE:
        if pool is not None or switch:
            raise ValueError(
                f"options '{role}_pool' and '{role}_switch' need {role}_policy='mixture', "
                f"got {role}_policy={policy!r}"
            )
        return None
    if pool is None:
        pool = default_pool
    if isinstance(pool, str):
        pool = [p.strip() for p in pool.split(",") if p.strip()]
    pool = tuple(pool)
    allowed = sorted(SCRIPTED_POLICIES)
    bad = [p for p in pool if not isinstance(p, str) or p not in SCRIPTED_POLICIES]
    if not pool or bad:
        raise ValueError(
            f"option '{role}_pool' must name one or more scripted policies from {allowed}, "
            f"got {pool!r}"
        )
    if len(set(pool)) != len(pool):
        raise ValueError(f"option '{role}_pool' names a type twice: {pool!r}")
    if switch and len(pool) < 2:
        raise ValueError(
            f"option '{role}_switch'={switch} needs at least two types in '{role}_pool'"
        )
    return MixtureSpec(pool, switch, f"{role}_type")


def register_scripted_policy(name: str, policy: ScriptedPolicy) -> None:
    """Make ``policy`` available by ``name`` in the ``scripted`` env option."""
    if not callable(policy):
        raise TypeError(f"scripted policy {name!r} must be callable, got {type(policy).__name__}")
    SCRIPTED_POLICIES[name] = policy


def check_scripted_option(scripted: Any) -> dict[str, str | ScriptedPolicy]:
    """Validate the ``scripted`` env option: a mapping from agent name to a scripted policy
    name or callable. Returns it as a dict; agent names are checked by the env."""
    allowed = f"a name from {sorted(SCRIPTED_POLICIES)} or a callable"
    if not isinstance(scripted, Mapping):
        raise ValueError(
            f"option 'scripted' must map agent names to scripted policies ({allowed}), "
            f"e.g. {{'agent_0': 'random'}}; got {scripted!r}"
        )
    for agent, spec in scripted.items():
        known = isinstance(spec, str) and (spec in SCRIPTED_POLICIES or spec == MIXTURE)
        if not (known or callable(spec)):
            raise ValueError(
                f"option 'scripted': unknown scripted policy for agent {agent!r}; "
                f"allowed: {allowed}; got {spec!r}"
            )
    return dict(scripted)


def resolve_scripted_policy(agent: str, spec: str | ScriptedPolicy) -> ScriptedPolicy:
    if callable(spec):
        return spec
    if spec == MIXTURE:
        raise ValueError(
            f"scripted policy {MIXTURE!r} for agent {agent!r} needs a scenario that defines the "
            f"pool (predator_prey: prey_policy='mixture', prey_pool=...)"
        )
    if not isinstance(spec, str) or spec not in SCRIPTED_POLICIES:
        raise ValueError(
            f"unknown scripted policy {spec!r} for agent {agent!r}; "
            f"allowed: {sorted(SCRIPTED_POLICIES)} or a callable"
        )
    return SCRIPTED_POLICIES[spec]
