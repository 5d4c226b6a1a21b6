"""A small non-MPE PettingZoo ParallelEnv for the adapter tests: agents on a line, each
moving itself, all rewarded for meeting (the negative spread of their positions)."""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class Rendezvous(ParallelEnv):
    metadata = {"name": "rendezvous_v0"}  # noqa: RUF012 - PettingZoo's own convention

    def __init__(self, n: int = 2, length: int = 15, discrete: bool = False) -> None:
        self.possible_agents = [f"walker_{i}" for i in range(n)]
        self.length, self.discrete = length, discrete
        self._rng = np.random.default_rng()

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo expects
    def observation_space(self, agent):
        n = len(self.possible_agents)
        return spaces.Box(-4.0, 4.0, shape=(n,), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent):
        return spaces.Discrete(3) if self.discrete else spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self):
        # Own position, then the others' offsets from it.
        return {
            a: np.concatenate([[self.pos[i]], np.delete(self.pos, i) - self.pos[i]]).astype(
                np.float32
            )
            for i, a in enumerate(self.agents)
        }

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.pos = self._rng.uniform(-1.0, 1.0, len(self.agents))
        self.t = 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        for i, a in enumerate(self.agents):
            act = actions[a]
            move = (
                (int(act) - 1)
                if self.discrete
                else float(np.clip(np.asarray(act).reshape(-1)[0], -1, 1))
            )
            self.pos[i] = np.clip(self.pos[i] + 0.2 * move, -2.0, 2.0)
        self.t += 1
        reward = -float(np.ptp(self.pos))
        obs = self._obs()
        trunc = self.t >= self.length
        rewards = {a: reward for a in self.agents}
        terms = {a: False for a in self.agents}
        truncs = {a: trunc for a in self.agents}
        infos = {a: {} for a in self.agents}
        if trunc:
            self.agents = []
        return obs, rewards, terms, truncs, infos


def parallel_env(**kwargs) -> Rendezvous:
    return Rendezvous(**kwargs)
