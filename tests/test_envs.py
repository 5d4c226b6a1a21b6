"""Behaviour of the batched env: spaces, resets, scripted agents, determinism, errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces

from mira_marl.envs import (
    ScriptContext,
    make_vec_env,
    register_scripted_policy,
    scenario_options,
)
from mira_marl.envs.scripted import flee_policy


def test_default_predator_prey_layout() -> None:
    env = make_vec_env("predator_prey", 8, seed=0)
    assert env.agents == ["adversary_0", "adversary_1", "adversary_2"]
    assert env.possible_agents == [*env.agents, "agent_0"]
    assert env.scripted == {"agent_0": "random"}
    obs, state = env.reset()
    assert obs.shape == (8, 3, 16) and obs.dtype == torch.float32
    assert state.shape == (8, 62) == (8, env.state_space.shape[0])
    assert env.obs_dims == (16, 16, 16)
    assert all(isinstance(s, spaces.Box) and s.shape == (5,) for s in env.action_spaces.values())
    # The state is every agent's observation, concatenated (mpe2's state()).
    torch.testing.assert_close(state[:, :48].reshape(8, 3, 16), obs)


def test_counts_change_shapes() -> None:
    env = make_vec_env(
        "predator_prey", 2, num_predators=4, num_prey=2, num_obstacles=3, scripted={}
    )
    obs, state = env.reset(seed=0)
    # predator: 4 + 2*3 + 2*5 + 2*2 = 24; prey: 4 + 6 + 10 + 2 = 22 (zero padded to 24)
    assert env.obs_dims == (24, 24, 24, 24, 22, 22)
    assert obs.shape == (2, 6, 24) and state.shape == (2, 4 * 24 + 2 * 22)
    assert torch.all(obs[:, 4:, 22:] == 0)
    nav = make_vec_env("cooperative_navigation", 2, num_agents=5, continuous_actions=False)
    obs, _ = nav.reset(seed=0)
    assert obs.shape == (2, 5, 4 + 10 + 8 + 8)
    assert all(isinstance(s, spaces.Discrete) and s.n == 5 for s in nav.action_spaces.values())


def test_float64_and_device_argument() -> None:
    env = make_vec_env("cooperative_navigation", 3, seed=0, dtype="float64", device="cpu")
    obs, state = env.reset()
    assert obs.dtype == state.dtype == torch.float64 and obs.device.type == "cpu"
    out = env.step(torch.rand(3, 3, 5, dtype=torch.float64))
    assert out.reward.dtype == torch.float64


def test_autoreset_is_per_env_and_returns_final_obs() -> None:
    env = make_vec_env("cooperative_navigation", 4, seed=0, max_cycles=5)
    env.reset()
    # Desynchronise: env 0 restarts two steps later than the others.
    state = env.get_state()
    state["t"] = torch.tensor([0, 2, 2, 2])
    env.set_state(state)
    dones = []
    for _ in range(5):
        out = env.step(torch.rand(4, 3, 5))
        dones.append(out.truncated.clone())
    dones = torch.stack(dones)  # [T, E]
    assert dones[:, 1:].sum(0).tolist() == [1, 1, 1] and dones[2, 1:].all()
    assert dones[:, 0].sum() == 1 and dones[4, 0]
    assert not torch.equal(out.obs[0], out.final_obs[0])  # env 0 reset on the last step
    assert bool((env.t == torch.tensor([0, 2, 2, 2])).all())
    # A fresh episode starts at rest.
    assert torch.all(out.obs[0, :, :2] == 0)


def test_same_seed_same_trajectory_different_seed_differs() -> None:
    def run(seed: int) -> torch.Tensor:
        env = make_vec_env("predator_prey", 5, seed=seed)
        env.reset()
        gen = torch.Generator().manual_seed(1)
        rewards = []
        for _ in range(60):
            rewards.append(env.step(torch.rand((5, 3, 5), generator=gen)).final_obs)
        return torch.stack(rewards)

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


def test_state_round_trip_continues_identically() -> None:
    env = make_vec_env("predator_prey", 3, seed=0)
    env.reset()
    for _ in range(7):
        env.step(torch.rand(3, 3, 5))
    saved = env.get_state()
    acts = torch.rand(30, 3, 3, 5)
    first = [env.step(a).obs for a in acts]
    other = make_vec_env("predator_prey", 3, seed=99)
    other.set_state(saved)
    second = [other.step(a).obs for a in acts]
    for x, y in zip(first, second, strict=True):
        assert torch.equal(x, y)


def test_scripted_random_prey_moves_and_still_prey_does_not() -> None:
    moving = make_vec_env("predator_prey", 16, seed=0, num_obstacles=0)
    still = make_vec_env("predator_prey", 16, seed=0, num_obstacles=0, prey_policy="still")
    for env in (moving, still):
        env.reset()
        for _ in range(3):
            env.step(torch.full((16, 3, 5), 0.0))  # predators idle
    prey = 3
    assert moving.vel[:, prey].abs().sum() > 0
    # Idle predators far from the prey never push it: velocity stays zero unless touched.
    far = (still.pos[:, :3] - still.pos[:, prey : prey + 1]).norm(dim=-1).min(-1).values > 0.5
    assert far.any() and torch.all(still.vel[far, prey] == 0)


def test_flee_runs_away_from_nearest_predator() -> None:
    pos = torch.tensor([[[0.0, 0.0], [0.5, 0.5], [-0.5, 0.5], [0.1, 0.0]]])
    ctx = ScriptContext(
        agent_index=torch.tensor([3]),
        pos=pos,
        vel=torch.zeros_like(pos),
        teams=torch.tensor([0, 0, 0, 1]),
        continuous=True,
        generator=torch.Generator(),
    )
    act = flee_policy(ctx)
    assert act.shape == (1, 1, 5)
    torch.testing.assert_close(act[0, 0], torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))  # +x
    ctx.continuous = False
    assert flee_policy(ctx).tolist() == [[2]]
    env = make_vec_env("predator_prey", 64, seed=0, prey_policy="flee", num_obstacles=0)
    env.reset()
    start = (env.pos[:, :3] - env.pos[:, 3:4]).norm(dim=-1).min(-1).values
    for _ in range(5):
        env.step(torch.zeros(64, 3, 5))
    end = (env.pos[:, :3] - env.pos[:, 3:4]).norm(dim=-1).min(-1).values
    assert (end > start).float().mean() > 0.9


def test_custom_scripted_policy_and_cooperative_scripted_agent() -> None:
    calls = []

    def push_right(ctx: ScriptContext) -> torch.Tensor:
        calls.append(ctx.agent_index.tolist())
        a = torch.zeros(ctx.pos.shape[0], ctx.agent_index.numel(), 5)
        a[..., 2] = 1.0
        return a

    register_scripted_policy("push_right", push_right)
    env = make_vec_env("cooperative_navigation", 2, seed=0, scripted={"agent_1": "push_right"})
    assert env.agents == ["agent_0", "agent_2"]
    obs, _ = env.reset()
    assert obs.shape == (2, 2, 18)
    env.step(torch.zeros(2, 2, 5))
    assert calls == [[1]] and torch.all(env.vel[:, 1, 0] > 0)


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def env():
    return make_vec_env("predator_prey", 4, seed=0)


def test_wrong_action_shape(env) -> None:
    with pytest.raises(
        ValueError, match=r"shape \[envs, agents, action_dim\] = \[4, 3, 5\].*\[4, 4, 5\]"
    ):
        env.step(torch.rand(4, 4, 5))


def test_wrong_action_dtype(env) -> None:
    with pytest.raises(TypeError, match="floating-point"):
        env.step(torch.ones(4, 3, 5, dtype=torch.long))
    disc = make_vec_env("predator_prey", 4, continuous_actions=False)
    with pytest.raises(TypeError, match="integer"):
        disc.step(torch.zeros(4, 3))


def test_wrong_agent_set(env) -> None:
    acts = {a: torch.rand(4, 5) for a in ["adversary_0", "adversary_1", "agent_0"]}
    with pytest.raises(ValueError, match=r"missing \['adversary_2'\], unexpected \['agent_0'\]"):
        env.step(acts)
    ok = {a: torch.rand(4, 5) for a in env.agents}
    env.step(ok)


def test_out_of_range_actions(env) -> None:
    disc = make_vec_env("predator_prey", 4, continuous_actions=False)
    with pytest.raises(ValueError, match=r"in \[0, 4\], got values in \[0, 5\]"):
        disc.step(torch.tensor([[0, 1, 5]] * 4))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((4, 3, 5), float("nan")))
    # Continuous actions are clipped like mpe2's ClipOutOfBoundsWrapper, warning once.
    clipped = make_vec_env("predator_prey", 4, seed=0, prey_policy="still")
    ref = make_vec_env("predator_prey", 4, seed=0, prey_policy="still")
    with pytest.warns(UserWarning, match="clipped"):
        a = clipped.step(torch.full((4, 3, 5), 2.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        clipped.step(torch.full((4, 3, 5), -1.0))
    b = ref.step(torch.full((4, 3, 5), 1.0))
    torch.testing.assert_close(a.obs, b.obs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"scenario": "simple_adversary"},
            r"unknown scenario 'simple_adversary'; allowed: \['cooperative_navigation', 'predator_prey'\]",
        ),
        ({"num_preds": 3}, r"unknown option\(s\) \['num_preds'\].*allowed: \[.*'num_predators'"),
        ({"num_predators": 0}, "'num_predators' must be an integer >= 1, got 0"),
        ({"num_prey": 1.5}, "'num_prey' must be an integer >= 1"),
        ({"max_cycles": 0}, "'max_cycles' must be an integer >= 1"),
        ({"num_envs": 0}, "num_envs must be an integer >= 1, got 0"),
        (
            {"prey_policy": "dance"},
            r"unknown scripted policy 'dance'.*allowed: \[.*'flee'.*'random'.*'still'",
        ),
        ({"scripted": {"wolf": "random"}}, r"unknown agents \['wolf'\]"),
        ({"dtype": "float16"}, "dtype must be one of"),
    ],
)
def test_bad_options(kwargs, message) -> None:
    args = {"scenario": "predator_prey", "num_envs": 2}
    args.update(kwargs)
    scenario, num_envs = args.pop("scenario"), args.pop("num_envs")
    with pytest.raises(ValueError, match=message):
        make_vec_env(scenario, num_envs, **args)


def test_bad_navigation_options() -> None:
    with pytest.raises(ValueError, match="'num_agents' must be an integer >= 1, got 0"):
        make_vec_env("cooperative_navigation", 1, num_agents=0)
    with pytest.raises(ValueError, match=r"'local_ratio' must be in \[0, 1\], got 1.5"):
        make_vec_env("cooperative_navigation", 1, local_ratio=1.5)
    with pytest.raises(ValueError, match="no learning agent"):
        make_vec_env("cooperative_navigation", 1, num_agents=1, scripted={"agent_0": "still"})


def test_scenario_options_lists_defaults() -> None:
    opts = scenario_options("cooperative_navigation")
    assert opts["num_agents"] == 3 and opts["local_ratio"] == 0.5 and opts["max_cycles"] == 25
    assert scenario_options("simple_tag")["prey_policy"] == "random"


def test_observation_fast_path_matches_definition() -> None:
    env = make_vec_env("predator_prey", 16, seed=0, dtype="float64", num_prey=2, num_obstacles=3)
    env.reset()
    for _ in range(10):
        env.step(torch.rand(16, 3, 5, dtype=torch.float64))
    fast = env._observe()
    direct = env._observe_direct(env.pos, env.vel)
    for f, d in zip(fast, direct, strict=True):
        np.testing.assert_allclose(f.numpy(), d.numpy(), atol=1e-12)


@pytest.mark.parametrize("prey", ["random", "flee", "mixture"])
def test_opponent_motion_reads_the_scripted_prey_velocity_off_the_state(prey) -> None:
    env = make_vec_env("predator_prey", 8, seed=3, prey_policy=prey)
    motion = env.opponent_motion()
    assert motion is not None
    env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        out = env.step(torch.rand(8, 3, 5, generator=gen))
        assert not bool(out.truncated.any())
        prey_vel = env.vel[:, 3:4]  # [E, 1, 2]: the prey is the fourth agent
        assert torch.allclose(motion(out.state), prey_vel, atol=1e-5)
    assert float(prey_vel.abs().max()) > 0.05  # it moved: the check is not of zeros
    # Every agent learns: no opponent to read.
    assert make_vec_env("cooperative_navigation", 2, seed=0).opponent_motion() is None
    assert make_vec_env("predator_prey", 2, seed=0, prey_policy=None).opponent_motion() is None
