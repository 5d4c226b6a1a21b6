"""``MPEVecEnv.rollout``: K env steps in one call, as chained compiled graphs.

Kept apart from ``mpe.py`` so that the step reads on its own: these functions hold what
``MPEVecEnv.rollout`` (which calls ``rollout`` here) adds on top of the step: the draws
made ahead of the graph in ``step``'s order, the unrolled graph of several steps, its
cache, and the fall-back to a loop of ``step``. Each takes the env and uses its step's
own pieces (``_advance``, ``_checked_actions``, ``_scripted_control``, ``_type_draws``,
...); the env holds the state (``_rollout_graphs``, ``_runs_ok``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch

from mira_marl.envs.core import tracing_step
from mira_marl.envs.scripted import (
    DRAWS,
    ScriptContext,
    ScriptedPolicy,
    random_policy,
    random_policy_steps,
    rollout_kind,
)
from mira_marl.envs.vec_env import Rollout

if TYPE_CHECKING:
    from mira_marl.envs.mpe import MPEVecEnv


def rollout(
    env: MPEVecEnv,
    actions: torch.Tensor | None = None,
    *,
    policy: Callable[[torch.Tensor], torch.Tensor] | None = None,
    steps: int | None = None,
    unroll: int = 10,
) -> Rollout:
    """``K`` env steps in one call, stacked (``Rollout``, entries ``[K, E, ...]``);
    the env ends where ``K`` calls of ``step`` leave it, its random stream included.

    Args:
        actions: the learners' actions of every step, drawn beforehand: ``[K, E, N,
            action_dim]`` floats (continuous) or ``[K, E, N]`` integers (discrete).
        policy: instead of ``actions``, a pure tensor function ``obs [E, N, D] ->
            actions [E, N, ...]`` (e.g. a deterministic actor) that acts on each
            step's observations; needs ``steps``.
        steps: ``K``; with ``actions``, optional (it must then match their length).
        unroll: with ``compile=True``, the steps per compiled graph: the K steps run
            as ``ceil(K / unroll)`` calls of graphs of ``unroll`` steps (and one of the
            rest), chained without a sync. A graph is the step unrolled, so its compile
            time grows with ``unroll`` (a few seconds a step on a CPU: the default 10
            compiles in under a minute, all of a 100-step call in one graph would
            take many), while each call's fixed cost is shared by ``unroll`` steps.

    With ``compile=True`` the K steps, resets included, run as compiled graphs
    (TorchInductor; one graph where ``K <= unroll``), cached per (steps, ``policy``):
    the first call with a new length or policy traces and compiles one. What the steps
    draw from the env's generator (the ``random`` policy's actions, resets, hidden
    types) is drawn before the graph in eager's order and fed to it; the scripted
    policies that draw nothing (``still``, ``flee``, ``circle``, ``landmark``,
    ``follow``, ``shy_<k>``) run inside it. An env with any other scripted policy (a
    registered or custom callable, see ``scripted.rollout_kind``), or a policy that
    does not trace, runs ``rollout`` as a loop of ``step`` instead, which is correct,
    not fused. An ``nn.Module`` policy's parameters are the graph's inputs (they may
    change between calls); other tensors a policy closes over are read in place.

    Without ``compile`` it is a loop of ``step``: the reference semantics. Actions
    are checked as by ``step``: NaN or out-of-range discrete actions at any of the K
    steps raise ``step``'s error, and a world that turns non-finite is stepped again
    by ``step``'s eager code (the whole call redone as K ``step`` calls). A call that
    raises leaves the env as it was before the call.
    """
    k, actions = _rollout_inputs(env, actions, policy, steps)
    if isinstance(unroll, bool) or not isinstance(unroll, int) or unroll < 1:
        raise ValueError(f"unroll must be an integer >= 1, got {unroll!r}")
    with torch.no_grad():  # env outputs carry no gradient
        if env._compile and _rollout_fusable(env):
            done = _rollout_fused(env, k, actions, policy, unroll)
            if done is not None:
                return done
        return _rollout_loop(env, k, actions, policy)


def _rollout_inputs(
    env: MPEVecEnv,
    actions: torch.Tensor | None,
    policy: Callable[[torch.Tensor], torch.Tensor] | None,
    steps: int | None,
) -> tuple[int, torch.Tensor | None]:
    """``(K, actions on the env's device, or None with a policy)``, their format checked."""
    if (actions is None) == (policy is None):
        raise ValueError("rollout takes either actions [K, E, N, ...] or policy= (and steps=)")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if policy is not None:
        if not callable(policy):
            raise TypeError(f"policy must be callable, got {type(policy).__name__}")
        if steps is None:
            raise ValueError("rollout with a policy needs steps=K")
        return steps, None
    if not isinstance(actions, torch.Tensor):
        actions = torch.as_tensor(actions)
    dims = "[K, envs, agents, action_dim]" if env.continuous_actions else "[K, envs, agents]"
    if actions.dim() != (4 if env.continuous_actions else 3) or actions.shape[0] < 1:
        raise ValueError(f"rollout actions must have shape {dims}, got {list(actions.shape)}")
    if steps is not None and steps != actions.shape[0]:
        raise ValueError(f"steps={steps} but the actions hold {actions.shape[0]} steps")
    env.action_tensor(actions[0])  # each step's format, with step's messages
    dtype = env.dtype if env.continuous_actions else torch.long
    return int(actions.shape[0]), actions.to(device=env.device, dtype=dtype)


def _snapshot(env: MPEVecEnv) -> tuple[Any, ...]:
    # References suffice: a step replaces these tensors, it never writes into them.
    return (
        env.pos, env.vel, env.t, env.cam_range0, env.hidden_type, env._obs,
        env._state, env._final_pos, env._final_cam, env.generator.get_state(),
    )  # fmt: skip


def _restore(env: MPEVecEnv, saved: tuple[Any, ...]) -> None:
    (
        env.pos, env.vel, env.t, env.cam_range0, env.hidden_type, env._obs,
        env._state, env._final_pos, env._final_cam, generator,
    ) = saved  # fmt: skip
    env.generator.set_state(generator)


def _rollout_loop(
    env: MPEVecEnv,
    k: int,
    actions: torch.Tensor | None,
    policy: Callable[[torch.Tensor], torch.Tensor] | None,
) -> Rollout:
    """``rollout`` as ``k`` calls of ``step`` (the reference; any scripted policy)."""
    saved = _snapshot(env)
    out = []
    try:
        for i in range(k):
            a = actions[i] if actions is not None else policy(env._obs)  # type: ignore[misc]
            out.append(env.step(a))
    except BaseException:
        _restore(env, saved)  # a refused call changes nothing
        raise
    return Rollout.stack(out)


def _rollout_fusable(env: MPEVecEnv) -> bool:
    """Every scripted policy's draws and actions can be split as ``rollout`` needs."""
    policies = [p for p, _ in env._script_groups] + list(env._mix_policies)
    return all(rollout_kind(p) is not None for p in policies)


def _draw_policies(env: MPEVecEnv) -> list[tuple[ScriptedPolicy, torch.Tensor]]:
    """The scripted policies that draw, with their agents, in the order eager calls
    them (``_scripted_actions``: the groups, then the mixture's pool)."""
    drawing = [(p, idx) for p, idx in env._script_groups if rollout_kind(p) == DRAWS]
    drawing += [(p, env._mix_index) for p in env._mix_policies if rollout_kind(p) == DRAWS]
    return drawing


def _step_counts(env: MPEVecEnv, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(t [k, E], truncated [k, E])``: each env's step counter after each of the next
    ``k`` steps (0 after a reset) and whether the step truncates its episode."""
    # The counter rises by one a step and restarts at 0 on truncation, so step s
    # (1-based) truncates env e first at s = max(max_cycles - t_e, 1), then every
    # max_cycles steps.
    first = (env.max_cycles - env.t).clamp_min(1)  # [E]
    s = torch.arange(1, k + 1, device=env.device)[:, None]  # [k, 1]
    since = s - first  # [k, E]: steps since the first truncation
    truncated = (since >= 0) & (since % env.max_cycles == 0)
    t = torch.where(since >= 0, since % env.max_cycles, env.t + s)
    return t, truncated


def _rollout_draws(env: MPEVecEnv, resets: list[bool]) -> list[torch.Tensor]:
    """What ``len(resets)`` eager steps draw from the generator, drawn in their order
    (each step: the drawing scripted policies, fresh positions if an env truncates,
    the hidden types' draws): ``[fresh [K, E, M, 2], (types [K, E, k], shifts [K, E,
    k]), *each drawing policy's actions [K, E, k, ...]]``. Rows of ``fresh`` at steps
    without a reset stay zero and unused."""
    k = len(resets)
    drawing = _draw_policies(env)
    drawn: list[list[torch.Tensor]] = [[] for _ in drawing]
    fresh = env.pos.new_zeros((k, *env.pos.shape))  # [K, E, M, 2]
    if _draws_in_runs(env):
        # The random prey's draws of the steps up to each reset in one call (the
        # same numbers, checked): one call per episode instead of one per step.
        (_, idx), start = drawing[0], 0
        ctx = ScriptContext(idx, env.pos, env.vel, env.teams, env.continuous_actions, env.generator)
        for i, reset in enumerate(resets):
            if reset or i == k - 1:
                drawn[0].append(random_policy_steps(ctx, i + 1 - start))
                start = i + 1
            if reset:
                fresh[i] = env._fresh_positions()
        return [fresh, torch.cat(drawn[0])]
    types: list[torch.Tensor] = []
    shifts: list[torch.Tensor] = []
    for i, reset in enumerate(resets):
        for j, (policy, idx) in enumerate(drawing):
            ctx = ScriptContext(
                idx, env.pos, env.vel, env.teams, env.continuous_actions, env.generator
            )
            drawn[j].append(policy(ctx))  # a DRAWS policy ignores the state
        if reset:
            fresh[i] = env._fresh_positions()
        if env.mixture is not None:
            kind, shift = env._type_draws(switch=True)
            types.append(kind)
            if shift is not None:
                shifts.append(shift)
    out = [fresh]
    out += [torch.stack(x) for x in (types, shifts) if x]
    return out + [torch.stack(d) for d in drawn]


def _draws_in_runs(env: MPEVecEnv) -> bool:
    """The only draws of a step are one ``random`` group's (no mixture), and this
    env's generator gives ``random_policy_steps(ctx, n)`` the numbers of ``n``
    consecutive ``random_policy`` calls (checked once on a scratch generator)."""
    ok = env._runs_ok
    if ok is None:
        drawing = _draw_policies(env)
        ok = (
            env.mixture is None
            and len(drawing) == 1
            and drawing[0][0] is random_policy
            and env.device.type == "cpu"
        )
        if ok:
            gens = [torch.Generator(device=env.device).manual_seed(0) for _ in range(2)]
            ctx = [
                ScriptContext(drawing[0][1], env.pos, env.vel, env.teams, env.continuous_actions, g)
                for g in gens
            ]
            runs = random_policy_steps(ctx[0], 3)
            calls = torch.stack([random_policy(ctx[1]) for _ in range(3)])
            ok = torch.equal(runs, calls) and torch.equal(gens[0].get_state(), gens[1].get_state())
        env._runs_ok = ok
    return bool(ok)


def _policy_inputs(
    env: MPEVecEnv, policy: Callable[[torch.Tensor], torch.Tensor] | None
) -> tuple[list[torch.Tensor], Callable[..., torch.Tensor] | None]:
    """A policy's tensors that enter the graph as inputs (an ``nn.Module``'s parameters
    and buffers), and the policy as a function of ``(obs, *those)``."""
    if policy is None:
        return [], None
    if not isinstance(policy, torch.nn.Module):
        return [], lambda obs: policy(obs)
    named = dict(policy.named_parameters()) | dict(policy.named_buffers())
    names = list(named)
    module = policy

    def act(obs: torch.Tensor, *tensors: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(module, dict(zip(names, tensors, strict=True)), (obs,))

    return [t.detach() for t in named.values()], act


def _rollout_fused(
    env: MPEVecEnv,
    k: int,
    actions: torch.Tensor | None,
    policy: Callable[[torch.Tensor], torch.Tensor] | None,
    unroll: int,
) -> Rollout | None:
    """``rollout`` through compiled graphs of ``unroll`` steps (the last one of what is
    left); None where the loop must do it (the policy does not trace, or a step's
    flags need eager's answer: then nothing has changed)."""
    saved = _snapshot(env)
    try:
        counts, truncates = _step_counts(env, k)  # [K, E] each
        draws = _rollout_draws(env, truncates.any(dim=1).tolist())  # each [K, ...]
        params, act = _policy_inputs(env, policy)
        world = (env.pos, env.vel, env.t, env.cam_range0, env.hidden_type)
        obs = env._obs  # [E, N, D]: what a policy acts on first
        pieces, flags = [], []
        for begin in range(0, k, unroll):
            part = slice(begin, min(begin + unroll, k))
            first = obs if actions is None else actions[part]
            given = (*world, counts[part], *(d[part] for d in draws), first, *params)
            # The graph is specialised to contiguous inputs (a no-op when they are).
            inputs = [x.contiguous() for x in given]
            graph = _rollout_graph(env, part.stop - begin, policy, act, inputs)
            if graph is None:
                _restore(env, saved)
                return None
            *out, flag = graph(*inputs)
            pieces.append(out[:7])
            flags.append(flag)
            world, obs = tuple(out[7:12]), out[0][-1]
        # One read of every piece's flags: the only sync of the call.
        nan, out_of_range, non_finite, mismatch = torch.stack(flags).any(dim=0).tolist()
    except BaseException:
        _restore(env, saved)
        raise
    if mismatch:  # the drawn-for truncations are the steps': a bug otherwise
        _restore(env, saved)
        raise RuntimeError("rollout: the compiled steps' counters differ from the schedule")
    if nan or non_finite or (out_of_range and not env.continuous_actions):
        # The loop of ``step`` raises its error, or redoes a non-finite world eagerly.
        _restore(env, saved)
        return None
    if out_of_range:
        env.warn_clipped_actions()
    stacked = pieces[0] if len(pieces) == 1 else [torch.cat(x) for x in zip(*pieces, strict=True)]
    obs, state, reward, truncated, final_obs, final_state, types = stacked
    env.pos, env.vel, env.t, env.cam_range0, env.hidden_type = world
    env._final_pos, env._final_cam = out[12], out[13]
    env._obs, env._state = obs[-1], state[-1]
    info = {} if env.mixture is None else {env.mixture.info_key: types}
    terminated = torch.zeros_like(truncated)
    return Rollout(
        obs, state, reward, terminated, truncated, final_obs, final_state, info, fused=True
    )


def _rollout_graph(
    env: MPEVecEnv,
    k: int,
    policy: Callable[[torch.Tensor], torch.Tensor] | None,
    act: Callable[..., torch.Tensor] | None,
    example: list[torch.Tensor],
) -> Any:
    """The compiled ``_fused_rollout`` of ``k`` steps for ``policy`` (None: actions as
    an input), traced (``make_fx``) on ``example`` and compiled by TorchInductor at
    the first call, as ``_compile_step``; None if ``policy`` does not trace."""
    from torch.fx.experimental.proxy_tensor import make_fx

    # By the policy itself where it hashes (a bound method, made anew at each
    # attribute access, equals the last one), else by identity.
    try:
        key: tuple[int, Any] = (k, policy)
        hit = env._rollout_graphs.get(key)
    except TypeError:
        key = (k, id(policy))
        hit = env._rollout_graphs.get(key)
        if hit is not None and hit[0] is not policy:  # another object with a reused id
            hit = None
    if hit is not None:
        return hit[1]
    has_shift = env.mixture is not None and bool(env.mixture.switch)
    n_types = 0 if env.mixture is None else 1 + has_shift
    n_draws = len(_draw_policies(env))

    def flat(pos, vel, t, cam, kind, counts, fresh, *rest):
        types, rest = rest[:n_types], rest[n_types:]
        drawn, (first, *params) = rest[:n_draws], rest[n_draws:]
        return _fused_rollout(
            env, k, (pos, vel, t, cam, kind), counts, fresh, types, drawn, first, act, params
        )

    try:
        with tracing_step():
            graph = make_fx(flat)(*example)
        compiled = torch._inductor.compile(graph, list(example))
    except Exception as err:
        if policy is None:
            raise
        warnings.warn(
            f"rollout: the policy does not trace into one graph ({type(err).__name__}: "
            f"{err}); its rollouts run step by step",
            stacklevel=4,
        )
        compiled = None
    if len(env._rollout_graphs) >= 8:  # a few graphs at most (K, policy)
        env._rollout_graphs.pop(next(iter(env._rollout_graphs)))
    env._rollout_graphs[key] = (policy, compiled)
    return compiled


def _fused_rollout(
    env: MPEVecEnv,
    k: int,
    world: tuple[torch.Tensor, ...],
    counts: torch.Tensor,
    fresh: torch.Tensor,
    types: tuple[torch.Tensor, ...],
    drawn: tuple[torch.Tensor, ...],
    first: torch.Tensor,
    act: Callable[..., torch.Tensor] | None,
    params: list[torch.Tensor],
) -> tuple[torch.Tensor, ...]:
    """What the compiled rollout runs as one graph: ``k`` steps as ``step`` takes them
    (``_fused_step``'s checks and ``_advance``, then the resets and type redraws),
    unrolled, from ``world = (pos, vel, t, cam_range0, hidden_type)``, with the
    draws made before it (``_rollout_draws``) and ``first``: the actions ``[K, E, N,
    ...]``, or the observations ``[E, N, D]`` ``act`` acts on. Returns the stacked
    outputs, the world after, ``_final_pos``/``_final_cam`` of the last step, and
    ``flags [4]``: NaN actions, actions out of range, a non-finite world, a step
    counter other than ``counts``.

    The step counters ``counts [K, E]`` (``_step_counts``) come in rather than being
    carried from step to step: a carried counter enters each step's truncation twice
    (``where(t + 1 >= max_cycles, 0, t + 1)``), and TorchInductor, which inlines such
    chains, would generate code that doubles with every unrolled step."""
    pos, vel, t, cam, kind = world
    shift = types[1] if len(types) > 1 else None
    fresh_seen = _fresh_observations(env, fresh)
    keys = ("obs", "state", "reward", "truncated", "final_obs", "final_state", "types")
    out: dict[str, list[torch.Tensor]] = {name: [] for name in keys}
    checks: list[torch.Tensor] = []  # per step: [4] bool
    obs = first
    final_pos, final_cam = pos, cam
    for i in range(k):  # unrolled: one graph of k steps
        out["types"].append(kind)  # ``info``: the type a step starts from
        # [E, N, ...]: the given step's actions, or the policy's on the observations
        a = first[i] if act is None else env.action_tensor(act(obs, *params))
        a, nan, out_of_range = env._checked_actions(a)
        scripted = _graph_scripted(env, pos, vel, kind, [d[i] for d in drawn])
        control = env._scripted_control(scripted, like=pos)
        before = t if i == 0 else counts[i - 1]  # [E]
        pos, vel, reward, t, truncated, final_obs, final_state = env._advance(
            pos,
            vel,
            before,
            a,
            control,
            exact=False,
            observe=lambda p, v: _observe_joint(env, p, v),
        )
        finite = (
            torch.isfinite(pos).all()
            & torch.isfinite(vel).all()
            & torch.isfinite(final_state).all()
        )
        # As ``step``: the counter restarts at a truncation (only checked, see above).
        wrong = (torch.where(truncated, torch.zeros_like(t), t) != counts[i]).any()
        checks.append(torch.stack((nan, out_of_range, ~finite, wrong)))
        final_pos, final_cam = pos, cam
        # The automatic reset of the truncated envs (``step``), from drawn positions.
        done = truncated[:, None, None]  # [E, 1, 1]
        pos = torch.where(done, fresh[i], pos)
        vel = torch.where(done, torch.zeros_like(vel), vel)
        t = counts[i]
        cam = torch.where(truncated, pos.abs().amax(dim=(1, 2)), cam)
        if fresh_seen is None:
            reset_obs, reset_state = env._observe_of(pos, vel)
        else:
            reset_obs, reset_state = fresh_seen[0][i], fresh_seen[1][i]
        obs = torch.where(done, reset_obs, final_obs)  # [E, N, D]
        state = torch.where(truncated[:, None], reset_state, final_state)  # [E, S]
        if env.mixture is not None:
            kind = env._next_types(
                kind, t, truncated, types[0][i], None if shift is None else shift[i]
            )
        for name, value in zip(
            keys[:6], (obs, state, reward, truncated, final_obs, final_state), strict=True
        ):
            out[name].append(value)
    stacked = [torch.stack(out[name]) for name in keys]  # each [K, E, ...]
    flags = torch.stack(checks).any(dim=0)  # [4]
    return (*stacked, pos, vel, t, cam, kind, final_pos, final_cam, flags)


def _observe_joint(
    env: MPEVecEnv, pos: torch.Tensor, vel: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``_observe_of`` in one matmul, ``[pos, vel] @ [[W_op, W_sp], [W_ov, W_sv]]``,
    where the observations are linear (the same sums in another order: equal to float
    rounding). In a graph of many steps at small ``E`` each matmul is an external call
    of its own: one instead of four a step."""
    if env._obs_maps is None:
        return env._observe_direct(pos, vel)
    w_op, w_ov, w_sp, w_sv = env._obs_maps
    w = torch.cat((torch.cat((w_op, w_sp), 1), torch.cat((w_ov, w_sv), 1)))  # [4M, ND + S]
    e, width = pos.shape[0], w_op.shape[1]
    both = torch.cat((pos.reshape(e, -1), vel.reshape(e, -1)), 1) @ w  # [E, ND + S]
    obs = both[:, :width].reshape(e, env.num_agents, env.obs_dim)
    return obs, both[:, width:]


def _fresh_observations(
    env: MPEVecEnv, fresh: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(obs [K, E, N, D], state [K, E, S])`` of the fresh worlds ``fresh [K, E, M,
    2]`` (velocities 0) in two matmuls, where the observations are linear; else None.
    A reset step takes the truncated envs' observations from here rather than
    observing its whole batch again (as ``step`` does): same values, and a graph of
    K steps then has a quarter fewer matmuls."""
    if env._obs_maps is None:
        return None
    w_op, _, w_sp, _ = env._obs_maps
    k, e = fresh.shape[:2]
    p = fresh.reshape(k * e, -1)  # [K E, 2M]
    obs = (p @ w_op).reshape(k, e, env.num_agents, env.obs_dim)
    return obs, (p @ w_sp).reshape(k, e, -1)


def _graph_scripted(
    env: MPEVecEnv,
    pos: torch.Tensor,
    vel: torch.Tensor,
    kind: torch.Tensor,
    drawn: list[torch.Tensor],
) -> tuple[torch.Tensor, ...]:
    """``_scripted_actions`` inside the rollout graph: a drawing policy's actions come
    from ``drawn`` (its draws for this step, in ``_draw_policies``' order), the pure
    ones run on the step's world ``pos, vel [E, M, 2]``; the mixture picks by ``kind``."""
    if env._all_learn:
        return ()
    given = iter(drawn)

    def run(policy: ScriptedPolicy, idx: torch.Tensor) -> torch.Tensor:
        if rollout_kind(policy) == DRAWS:
            return next(given)
        ctx = ScriptContext(idx, pos, vel, env.teams, env.continuous_actions, env.generator)
        return policy(ctx)

    out = [run(policy, idx) for policy, idx in env._script_groups]
    if env.mixture is not None:
        acts = torch.stack([run(p, env._mix_index) for p in env._mix_policies])  # [P, E, k, ...]
        out.append(env._pick_types(acts, kind))
    return tuple(out)
