"""Our batched MPE reproduces mpe2 1.1.1 step for step.

For each configuration, 200 seeded mpe2 episodes are recorded open loop (random
actions for every agent); our env starts all 200 in one batch from the copied initial
states, replays the same actions and must match positions, observations, global state
and rewards at every step.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mira_marl.envs import make_vec_env
from tests.mpe2_reference import Recording, record

pytest.importorskip("mpe2")

EPISODES = 200
CONFIGS = {
    "tag": ("predator_prey", {}),
    "tag_4v2_3obs": ("predator_prey", {"num_predators": 4, "num_prey": 2, "num_obstacles": 3}),
    "spread": ("cooperative_navigation", {}),
    "spread_n5": ("cooperative_navigation", {"num_agents": 5}),
}
TOLERANCE = {torch.float64: 1e-6, torch.float32: 1e-3}

_cache: dict[tuple[str, bool], Recording] = {}


def _same_worker(config: str) -> pytest.MarkDecorator:
    """The tests of one scenario share an xdist worker, so each recording (most of these
    tests' time) is made once, not once per worker that happens to run one of them."""
    return pytest.mark.xdist_group(f"mpe2_parity.{config}")


def recording(config: str, continuous: bool) -> Recording:
    key = (config, continuous)
    if key not in _cache:
        scenario, options = CONFIGS[config]
        _cache[key] = record(scenario, continuous, EPISODES, **options)
    return _cache[key]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize("config", [pytest.param(c, marks=_same_worker(c)) for c in CONFIGS])
def test_open_loop_parity(config: str, continuous: bool, dtype: torch.dtype) -> None:
    rec = recording(config, continuous)
    scenario, options = CONFIGS[config]
    env = make_vec_env(
        scenario,
        EPISODES,
        seed=0,
        dtype=dtype,
        continuous_actions=continuous,
        scripted={},
        **options,
    )
    assert list(env.obs_dims) == rec.obs_dims
    tol = TOLERANCE[dtype]
    obs, state = env.set_world(torch.from_numpy(rec.pos0), torch.from_numpy(rec.vel0))
    np.testing.assert_allclose(obs.double().numpy(), rec.obs[0], atol=tol, rtol=0)
    np.testing.assert_allclose(state.double().numpy(), rec.state[0], atol=tol, rtol=0)
    steps = rec.actions.shape[0]
    for t in range(steps):
        out = env.step(torch.from_numpy(rec.actions[t]))
        where = f"step {t + 1}"
        np.testing.assert_allclose(
            env._final_pos.double().numpy(), rec.pos[t], atol=tol, rtol=0, err_msg=where
        )
        np.testing.assert_allclose(
            out.final_obs.double().numpy(), rec.obs[t + 1], atol=tol, rtol=0, err_msg=where
        )
        np.testing.assert_allclose(
            out.final_state.double().numpy(), rec.state[t + 1], atol=tol, rtol=0, err_msg=where
        )
        np.testing.assert_allclose(
            out.reward.double().numpy(), rec.rewards[t], atol=tol, rtol=0, err_msg=where
        )
        assert bool(out.truncated.all()) == (t == steps - 1)
        assert not bool(out.terminated.any())


@_same_worker("tag")
def test_tag_recording_exercises_contacts() -> None:
    """The parity episodes must contain captures and prey-boundary penalties, else they
    would not test the reward branches."""
    tag = recording("tag", True)
    assert (tag.rewards[:, :, 0] > 0).sum() > 10  # predators scored
    assert (tag.rewards[:, :, 3] < -10).sum() > 0  # prey caught or far out of bounds


@_same_worker("spread")
def test_spread_recording_exercises_contacts() -> None:
    spread = recording("spread", False)
    # Contacts make the reward differ from the shared global term between agents.
    assert (np.abs(spread.rewards[:, :, 0] - spread.rewards[:, :, 1]) > 0.25).any()
