"""Record open-loop mpe2 episodes for parity tests."""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from mira_marl.envs import make_scenario


@dataclass
class Recording:
    pos0: np.ndarray  # [E, K, 2]
    vel0: np.ndarray  # [E, K, 2]
    actions: np.ndarray  # [T, E, n, 5] float32 or [T, E, n] int
    pos: np.ndarray  # [T, E, K, 2] after each step
    obs: list[np.ndarray]  # T+1 entries of [E, n, D_max] (zero padded), index 0 = reset
    rewards: np.ndarray  # [T, E, n]
    state: np.ndarray  # [T+1, E, S]
    obs_dims: list[int]


def mpe2_env(scenario: str, continuous: bool, max_cycles: int = 25, **options):
    sc = make_scenario(scenario, **options)
    module = importlib.import_module(f"mpe2.{sc.mpe2_name}")
    return sc, module.parallel_env(
        continuous_actions=continuous, max_cycles=max_cycles, **sc.mpe2_kwargs()
    )


def record(
    scenario: str, continuous: bool, episodes: int, steps: int = 25, seed: int = 0, **options
) -> Recording:
    _sc, env = mpe2_env(scenario, continuous, max_cycles=steps, **options)
    agents = env.possible_agents
    n = len(agents)
    rng = np.random.default_rng(seed)
    world = env.unwrapped.world
    pos0, vel0, pos, obs, rewards, state, actions = [], [], [], [], [], [], []
    obs_dims = [env.observation_space(a).shape[0] for a in agents]
    d = max(obs_dims)

    def pack(o):
        out = np.zeros((n, d), dtype=np.float32)
        for i, a in enumerate(agents):
            out[i, : obs_dims[i]] = o[a]
        return out

    for ep in range(episodes):
        o, _ = env.reset(seed=seed * 100_003 + ep)
        pos0.append(np.stack([e.state.p_pos.copy() for e in world.entities]))
        vel0.append(np.stack([e.state.p_vel.copy() for e in world.entities]))
        ep_obs, ep_pos, ep_rew, ep_state = [pack(o)], [], [], [env.state()]
        if continuous:
            act = rng.random((steps, n, 5), dtype=np.float32)
        else:
            act = rng.integers(0, 5, (steps, n))
        for t in range(steps):
            o, r, _term, trunc, _ = env.step({a: act[t, i] for i, a in enumerate(agents)})
            ep_pos.append(np.stack([e.state.p_pos.copy() for e in world.entities]))
            ep_rew.append([r[a] for a in agents])
            ep_state.append(env.state())
            ep_obs.append(pack(o))
            assert all(trunc.values()) == (t == steps - 1)
        actions.append(act)
        pos.append(ep_pos)
        obs.append(ep_obs)
        rewards.append(ep_rew)
        state.append(ep_state)
    env.close()
    return Recording(
        pos0=np.stack(pos0),
        vel0=np.stack(vel0),
        actions=np.stack(actions).swapaxes(0, 1),
        pos=np.asarray(pos).swapaxes(0, 1),
        obs=list(np.asarray(obs).swapaxes(0, 1)),
        rewards=np.asarray(rewards, dtype=np.float64).swapaxes(0, 1),
        state=np.asarray(state).swapaxes(0, 1),
        obs_dims=obs_dims,
    )
