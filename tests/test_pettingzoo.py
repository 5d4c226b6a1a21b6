"""PettingZoo both ways: our env as a ParallelEnv, and any ParallelEnv as a VecEnv."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

with warnings.catch_warnings():
    # pettingzoo.test's own imports go through pettingzoo.classic's deprecated module path
    # (its warning, not ours: our code never imports an environment that way).
    warnings.filterwarnings("ignore", "The old environment creation API", DeprecationWarning)
    from pettingzoo.test import parallel_api_test

from mira_marl.envs import PettingZooVecEnv, make_parallel_env, make_vec_env

mpe2 = pytest.importorskip("mpe2")
from mpe2 import simple_spread_v3, simple_tag_v3  # noqa: E402


@pytest.mark.parametrize(
    ("scenario", "options"),
    [
        ("predator_prey", {}),
        ("predator_prey", {"continuous_actions": False, "scripted": {}}),
        ("cooperative_navigation", {}),
        ("cooperative_navigation", {"continuous_actions": False, "num_agents": 4}),
    ],
)
def test_parallel_api(scenario, options) -> None:
    env = make_parallel_env(scenario, seed=0, **options)
    parallel_api_test(env, num_cycles=60)


def test_parallel_env_matches_mpe2_spaces_and_state() -> None:
    ours = make_parallel_env("predator_prey", seed=0, scripted={})
    ref = simple_tag_v3.parallel_env(continuous_actions=True)
    assert ours.possible_agents == ref.possible_agents
    for a in ours.possible_agents:
        assert ours.observation_space(a) == ref.observation_space(a)
        assert ours.action_space(a) == ref.action_space(a)
    assert ours.state_space.shape == ref.state_space.shape
    obs, _ = ours.reset(seed=1)
    assert ours.state().shape == ref.state_space.shape
    assert all(obs[a].dtype == np.float32 for a in obs)


def test_parallel_env_episode_ends_after_max_cycles() -> None:
    env = make_parallel_env("cooperative_navigation", seed=0, max_cycles=7)
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, term, trunc, _ = env.step({a: env.action_space(a).sample() for a in env.agents})
        steps += 1
    assert steps == 7 and all(trunc.values()) and not any(term.values())
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def _copy_world(vec_pz: PettingZooVecEnv) -> tuple[torch.Tensor, torch.Tensor]:
    pos = [[e.state.p_pos.copy() for e in env.unwrapped.world.entities] for env in vec_pz.envs]
    vel = [[e.state.p_vel.copy() for e in env.unwrapped.world.entities] for env in vec_pz.envs]
    return torch.tensor(np.array(pos)), torch.tensor(np.array(vel))


@pytest.mark.parametrize("continuous", [True, False])
def test_wrapped_mpe2_matches_our_env(continuous: bool) -> None:
    """mpe2 behind PettingZooVecEnv and our env, started from the same worlds, agree."""
    e = 6
    wrapped = PettingZooVecEnv(
        lambda: simple_spread_v3.parallel_env(continuous_actions=continuous, max_cycles=10),
        e,
        seed=3,
        dtype=torch.float64,
    )
    ours = make_vec_env(
        "cooperative_navigation",
        e,
        seed=0,
        dtype=torch.float64,
        continuous_actions=continuous,
        max_cycles=10,
    )
    obs_w, state_w = wrapped.reset()
    obs_o, state_o = ours.set_world(*_copy_world(wrapped))
    torch.testing.assert_close(obs_o, obs_w, atol=1e-6, rtol=0)
    torch.testing.assert_close(state_o, state_w, atol=1e-6, rtol=0)
    gen = torch.Generator().manual_seed(0)
    for _t in range(10):
        if continuous:
            act = torch.rand((e, 3, 5), generator=gen, dtype=torch.float64).float().double()
        else:
            act = torch.randint(0, 5, (e, 3), generator=gen)
        out_w, out_o = wrapped.step(act), ours.step(act)
        torch.testing.assert_close(out_o.final_obs, out_w.final_obs, atol=1e-5, rtol=0)
        torch.testing.assert_close(out_o.reward, out_w.reward, atol=1e-5, rtol=0)
        assert torch.equal(out_o.truncated, out_w.truncated)
    # Both auto-reset after the last step; the wrapper's copies start new episodes.
    assert bool(out_w.truncated.all())
    assert not torch.allclose(out_w.obs, out_w.final_obs)


def test_wrapped_mpe2_with_scripted_prey_shapes() -> None:
    vec = PettingZooVecEnv(
        lambda: simple_tag_v3.parallel_env(continuous_actions=True),
        3,
        seed=0,
        scripted={"agent_0": "random"},
    )
    assert vec.agents == ["adversary_0", "adversary_1", "adversary_2"]
    obs, state = vec.reset()
    assert obs.shape == (3, 3, 16) and state.shape == (3, 62)
    assert vec.continuous_actions and vec.action_dim == 5
    total = 0
    for _ in range(25):
        out = vec.step(torch.rand(3, 3, 5))
        total += int(out.done.sum())
    assert total == 3 and out.truncated.all()


def test_wrapper_rejects_bad_setup() -> None:
    fn = lambda: simple_tag_v3.parallel_env()  # noqa: E731
    with pytest.raises(ValueError, match="unknown agents"):
        PettingZooVecEnv(fn, 2, scripted={"wolf": "random"})
    with pytest.raises(ValueError, match="unknown scripted policy"):
        PettingZooVecEnv(fn, 2, scripted={"agent_0": "dance"})
    with pytest.raises(ValueError, match="num_envs"):
        PettingZooVecEnv(fn, 0)
