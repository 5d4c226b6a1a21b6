"""``MPEVecEnv.rollout``: K env steps in one call (one compiled graph with ``compile=True``)
give what K calls of ``step`` give, from the same seed: the same outputs (to float
rounding), the same random stream, the same env afterwards.

Each fused case compiles a small graph (``UNROLL`` = 2 steps of 3 envs, called three
times for K = 6; seconds on a CPU) and the one-step graph of ``step``."""

from __future__ import annotations

import pytest
import torch

from mira_marl.envs import make_vec_env
from mira_marl.envs.scripted import SCRIPTED_POLICIES, register_scripted_policy, rollout_kind
from mira_marl.envs.vec_env import Rollout

E, K, UNROLL = 3, 6, 2
#: Episodes of 3 steps: a rollout of 6 crosses resets (inside a graph, and between two);
#: a mixture switches type at t = 2.
CYCLES = 3
MIXTURE = {"prey_policy": "mixture", "prey_switch": 2}
FIELDS = ("obs", "state", "reward", "terminated", "truncated", "final_obs", "final_state")


def pair(scenario: str, continuous: bool, **options):
    """An eager env and a compiled one, same seed."""
    kw = dict(seed=3, continuous_actions=continuous, max_cycles=CYCLES, **options)
    return make_vec_env(scenario, E, **kw), make_vec_env(scenario, E, compile=True, **kw)


def draw_actions(env, steps: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    shape = (steps, env.num_envs, env.num_agents)
    if env.continuous_actions:
        return torch.rand((*shape, env.action_dim), generator=g)  # [K, E, N, 5]
    return torch.randint(0, env.action_dim, shape, generator=g)  # [K, E, N]


def assert_same(got: Rollout, want: Rollout) -> None:
    for name in FIELDS:
        a, b = getattr(got, name), getattr(want, name)
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=name)
    assert got.info.keys() == want.info.keys()
    for key in want.info:
        assert torch.equal(got.info[key], want.info[key]), key


def assert_same_env(a, b) -> None:
    """The same world, counters, types and random stream (what the next step depends on)."""
    assert torch.equal(a.generator.get_state(), b.generator.get_state())
    assert torch.equal(a.t, b.t) and torch.equal(a.hidden_type, b.hidden_type)
    for name in ("pos", "vel", "cam_range0", "_final_pos", "_final_cam", "_obs", "_state"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-5)


def step_loop(env, actions: torch.Tensor) -> Rollout:
    return Rollout.stack([env.step(a) for a in actions])


@pytest.mark.parametrize(
    "scenario, continuous, options",
    [
        ("predator_prey", True, {}),  # the random prey: drawn before the graph
        ("predator_prey", False, {}),
        ("cooperative_navigation", True, {}),  # every agent learns
        ("predator_prey", True, MIXTURE),  # random, flee, still, circle, landmark types
        ("predator_prey", False, MIXTURE),
    ],
    ids=["prey-cont", "prey-disc", "spread-cont", "mixture-cont", "mixture-disc"],
)
def test_compiled_rollout_matches_steps(scenario, continuous, options):
    eager, comp = pair(scenario, continuous, **options)
    acts = draw_actions(eager, K)
    got = comp.rollout(acts, unroll=UNROLL)
    want = step_loop(eager, acts)
    assert got.fused and len(comp._rollout_graphs) == 1  # the graph of 2 steps ran
    assert len(got) == K and bool(want.truncated.any())  # it crossed an episode boundary
    if options:
        assert want.info["prey_type"].unique().numel() > 1
    assert_same(got, want)
    assert_same_env(comp, eager)
    # The env goes on from there as eager does, by step and by a second rollout.
    nxt = draw_actions(eager, K + 1, seed=2)
    a, b = comp.step(nxt[0]), eager.step(nxt[0])
    torch.testing.assert_close(a.obs, b.obs, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a.reward, b.reward, rtol=1e-5, atol=1e-5)
    again = comp.rollout(nxt[1:], unroll=UNROLL)
    assert again.fused and len(comp._rollout_graphs) == 1  # cached: no second graph
    assert_same(again, step_loop(eager, nxt[1:]))
    assert_same_env(comp, eager)


def test_eager_rollout_is_the_step_loop():
    eager = make_vec_env("predator_prey", E, seed=3, max_cycles=CYCLES, **MIXTURE)
    other = make_vec_env("predator_prey", E, seed=3, max_cycles=CYCLES, **MIXTURE)
    acts = draw_actions(eager, K)
    got = eager.rollout(acts, steps=K)
    assert not got.fused
    assert_same(got, step_loop(other, acts))
    assert_same_env(eager, other)
    step = got[K - 1]
    assert torch.equal(step.obs, got.obs[-1]) and torch.equal(
        step.info["prey_type"], got.info["prey_type"][-1]
    )


class Actor(torch.nn.Module):
    """A deterministic actor: obs [E, N, D] -> continuous actions [E, N, 5] in [0, 1]."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Linear(obs_dim, 5)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(obs))


def test_compiled_rollout_with_a_policy_matches_acting_each_step():
    eager, comp = pair("predator_prey", True)
    actor = Actor(eager.obs_dim)

    def loop(env, steps):
        return Rollout.stack([env.step(actor(env.current()[0])) for _ in range(steps)])

    with torch.no_grad():
        got = comp.rollout(policy=actor, steps=K, unroll=UNROLL)
        assert got.fused
        assert_same(got, loop(eager, K))
        assert_same_env(comp, eager)
        # The actor's weights are the graph's inputs: a changed actor acts as changed.
        actor.net.weight.mul_(-2.0)
        actor.net.bias = torch.nn.Parameter(torch.full((5,), 0.3))
        got = comp.rollout(policy=actor, steps=K, unroll=UNROLL)
        assert got.fused and len(comp._rollout_graphs) == 1
        assert_same(got, loop(eager, K))
        assert_same_env(comp, eager)


@pytest.mark.parametrize("continuous", [True, False])
def test_compiled_rollout_refuses_bad_actions_as_step_does(continuous, monkeypatch):
    """A NaN (continuous) or out-of-range (discrete) action at step 3 of 6: ``step``'s
    error, and the env is left as before the call; a world that turns non-finite is
    redone by the loop of ``step``."""
    eager, comp = pair("predator_prey", continuous)
    acts = draw_actions(eager, K)
    assert comp.rollout(acts, unroll=UNROLL).fused  # compiles the graph
    step_loop(eager, acts)
    bad = acts.clone()
    if continuous:
        bad[2, 1, 0, 3] = float("nan")
        error = "contain NaN"
    else:
        bad[2, 1, 0] = 7
        error = r"must be in \[0, 4\], got values in \[0, 7\]"
    with pytest.raises(ValueError, match=error):
        eager.step(bad[0]), eager.step(bad[1]), eager.step(bad[2])
    before = comp.get_state()
    obs_before = comp.current()[0]
    with pytest.raises(ValueError, match=error):
        comp.rollout(bad, unroll=UNROLL)
    after = comp.get_state()
    for key in before:
        assert torch.equal(before[key], after[key]), key
    assert comp.current()[0] is obs_before
    # Eager went two steps further before its error; the refused rollout changed nothing.
    eager_from = make_vec_env(
        "predator_prey", E, seed=3, continuous_actions=continuous, max_cycles=CYCLES
    )
    step_loop(eager_from, acts)
    good = draw_actions(eager, K, seed=4)
    assert_same(comp.rollout(good, unroll=UNROLL), step_loop(eager_from, good))

    # A graph that reports a non-finite world: the call is redone step by step.
    ((key, (policy, graph)),) = comp._rollout_graphs.items()

    def non_finite(*inputs):
        *out, flags = graph(*inputs)
        flags = flags.clone()
        flags[2] = True
        return (*out, flags)

    monkeypatch.setitem(comp._rollout_graphs, key, (policy, non_finite))
    got = comp.rollout(good, unroll=UNROLL)
    assert not got.fused
    assert_same(got, step_loop(eager_from, good))
    assert_same_env(comp, eager_from)


def test_a_custom_scripted_policy_falls_back_to_the_step_loop(monkeypatch):
    """A registered policy has no rollout kind (its draws and state use are unknown):
    the compiled env's rollout is the loop of ``step``, and still matches eager."""
    monkeypatch.setitem(SCRIPTED_POLICIES, "jitter", None)  # removed again after the test

    def jitter(ctx):
        e, k = ctx.pos.shape[0], ctx.agent_index.numel()
        noise = torch.rand((e, k, 5), generator=ctx.generator, dtype=ctx.pos.dtype)
        return (noise * ctx.pos[:, ctx.agent_index, :1].abs()).clamp(0, 1)  # uses the state

    register_scripted_policy("jitter", jitter)
    assert rollout_kind(jitter) is None and rollout_kind(SCRIPTED_POLICIES["random"]) == "draws"
    eager, comp = pair("predator_prey", True, scripted={"agent_0": "jitter"})
    acts = draw_actions(eager, K)
    got = comp.rollout(acts)
    assert not got.fused and not comp._rollout_graphs
    assert_same(got, step_loop(eager, acts))
    assert_same_env(comp, eager)


def test_rollout_checks_its_arguments():
    env = make_vec_env("predator_prey", E, seed=0)
    acts = draw_actions(env, K)
    with pytest.raises(ValueError, match="either actions"):
        env.rollout()
    with pytest.raises(ValueError, match="either actions"):
        env.rollout(acts, policy=lambda obs: obs)
    with pytest.raises(ValueError, match="needs steps"):
        env.rollout(policy=lambda obs: obs)
    with pytest.raises(ValueError, match="steps=4 but"):
        env.rollout(acts, steps=4)
    with pytest.raises(ValueError, match=r"shape \[K, envs, agents, action_dim\]"):
        env.rollout(acts[0])
    with pytest.raises(ValueError, match="continuous actions must have shape"):
        env.rollout(acts[:, :, :1])
