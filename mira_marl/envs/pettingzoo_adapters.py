"""PettingZoo both ways.

* ``MPEParallelEnv``: one of our envs as a PettingZoo ``ParallelEnv`` (NumPy I/O), for
  tools that speak PettingZoo.
* ``PettingZooVecEnv``: ``E`` copies of any PettingZoo ``ParallelEnv`` (mpe2's among
  them) behind our ``VecEnv`` interface, so every algorithm trains on a user's env
  unchanged. The copies step in a Python loop: correct for any env, but not fast.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mira_marl.envs.vec_env import VecEnv, VecStep

# ----------------------------------------------------------------------------- ours -> PZ


class MPEParallelEnv(ParallelEnv):
    """A single env of ours behind the PettingZoo Parallel API.

    Only learning agents are PettingZoo agents; scripted ones act inside the env.
    Observations are float32 arrays as in mpe2. After the step that ends an episode,
    ``agents`` is empty until ``reset``.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(
        self,
        scenario: str,
        *,
        seed: int | None = None,
        render_mode: str | None = None,
        dtype: torch.dtype | str = torch.float64,
        **options: Any,
    ) -> None:
        from mira_marl.envs import make_vec_env

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.vec = make_vec_env(scenario, 1, seed=seed, dtype=dtype, **options)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "name": f"mira_{self.vec.scenario.name}"}
        self.possible_agents = list(self.vec.agents)
        self.agents: list[str] = []
        self.observation_spaces = dict(self.vec.observation_spaces)
        self.action_spaces = dict(self.vec.action_spaces)
        self.state_space = self.vec.state_space
        self._state = np.zeros(self.vec.state_dim, dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _obs_dict(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        o = obs[0].detach().cpu().numpy().astype(np.float32)
        return {
            a: o[i, :d].copy()
            for i, (a, d) in enumerate(zip(self.possible_agents, self.vec.obs_dims, strict=True))
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, state = self.vec.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self._state = state[0].cpu().numpy().astype(np.float32)
        return self._obs_dict(obs), {a: {} for a in self.agents}

    def step(self, actions: Mapping[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        if self.vec.continuous_actions:
            batch = {a: np.asarray(actions[a], dtype=np.float32)[None] for a in actions}
        else:
            for a in actions:
                self._check_discrete(a, actions[a])
            batch = {a: np.asarray(actions[a], dtype=np.int64).reshape(1) for a in actions}
        out = self.vec.step({a: torch.from_numpy(v) for a, v in batch.items()})
        obs = self._obs_dict(out.final_obs)
        self._state = out.final_state[0].cpu().numpy().astype(np.float32)
        reward = out.reward[0].cpu().numpy()
        rewards = {a: float(reward[i]) for i, a in enumerate(self.possible_agents)}
        term, trunc = bool(out.terminated[0]), bool(out.truncated[0])
        terminations = {a: term for a in self.agents}
        truncations = {a: trunc for a in self.agents}
        # Hidden types (e.g. ``prey_type`` of a mixture prey) for analysis, as in VecStep.info.
        hidden = {k: v[0].tolist() for k, v in out.info.items()}
        infos = {a: dict(hidden) for a in self.agents}
        if term or trunc:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _check_discrete(self, agent: str, action: Any) -> None:
        """Accept exactly what mpe2 accepts (its ``AssertOutOfBoundsWrapper`` asks
        gymnasium's ``Discrete.contains``): a Python int (bool included) or a NumPy integer
        scalar / 0-d array in range; not 2.7, 3.0, "2", [2] or a torch tensor, which a
        plain cast would silently turn into an action."""
        space = self.action_spaces.get(agent)
        if not isinstance(space, spaces.Discrete) or space.contains(action):
            return  # unknown agents are reported by the vectorized env
        lo, hi = int(space.start), int(space.start + space.n - 1)
        shown = " ".join(repr(action).split())  # one line, even for an array
        raise ValueError(
            f"action of agent {agent!r} must be an integer in [{lo}, {hi}] "
            f"(a Python int or a NumPy integer scalar), got {shown} of type "
            f"{type(action).__name__}"
        )

    def state(self) -> np.ndarray:
        return self._state.copy()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return self.vec.render(0, final=True)

    def close(self) -> None:
        self.vec.close()


# ----------------------------------------------------------------------------- PZ -> ours

#: ``policy(agent, observation, action_space) -> action`` for scripted agents of a
#: wrapped PettingZoo env; the names ``"random"`` and ``"still"`` are built in.
PZScriptedPolicy = Callable[[str, np.ndarray, spaces.Space], Any]


def _still_action(space: spaces.Space) -> Any:
    if isinstance(space, spaces.Discrete):
        return space.start
    if isinstance(space, spaces.Box):
        return np.clip(np.zeros(space.shape, dtype=space.dtype), space.low, space.high)
    raise TypeError(f"'still' is not defined for action space {space}")


class PettingZooVecEnv(VecEnv):
    """``num_envs`` copies of a PettingZoo ``ParallelEnv`` behind the ``VecEnv`` interface.

    Args:
        env_fn: builds one ``ParallelEnv`` (e.g. ``mpe2.simple_tag_v3.parallel_env``).
        num_envs: copies to run.
        seed: copy ``i`` is reset with ``seed + i`` the first time; later resets continue
            each copy's own RNG.
        scripted: agent -> ``"random"``, ``"still"`` or a ``PZScriptedPolicy``; those
            agents act inside the wrapper and are not learning agents.
        pickle_state: checkpoints (``get_state``) hold the wrapped envs pickled, and
            ``set_state`` unpickles them, so that a resumed run continues each copy's
            episode exactly. Off by default: unpickling runs whatever code the bytes name,
            so it is for checkpoints you trust; without it a restore restarts the envs
            fresh (``fresh_restart`` says why).

    Learning agents must share one action kind (all Box of one shape, or all Discrete
    of one size) and have 1-D Box observations. The global state is ``env.state()`` when
    the env provides it, else the concatenation of all agents' observations. An agent
    that leaves before the episode ends reads zeros and gets zero reward until it ends.
    """

    def __init__(
        self,
        env_fn: Callable[[], ParallelEnv],
        num_envs: int,
        *,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        scripted: Mapping[str, str | PZScriptedPolicy] | None = None,
        pickle_state: bool = False,
    ) -> None:
        self.pickle_state = bool(pickle_state)
        #: After ``set_state``: None if the envs continue where they were, else why they
        #: restarted fresh instead (one clause, for the resume's note).
        self.fresh_restart: str | None = None
        self._resets = 0  # episodes started over all copies: seeds a fresh restart
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.envs = [env_fn() for _ in range(num_envs)]
        first = self.envs[0]
        if not isinstance(first, ParallelEnv) and not hasattr(first, "possible_agents"):
            raise TypeError(
                f"env_fn must build a PettingZoo ParallelEnv, got {type(first).__name__}"
            )
        self.num_envs = num_envs
        self.device, self.dtype = torch.device(device), dtype
        self.possible_agents = list(first.possible_agents)
        allowed = "'random', 'still' or a callable(agent, obs, action_space)"
        if scripted is None:
            scripted = {}
        if not isinstance(scripted, Mapping):
            raise ValueError(
                f"scripted must map agent names to scripted policies ({allowed}), "
                f"e.g. {{{self.possible_agents[-1]!r}: 'random'}}; got {scripted!r}"
            )
        scripted = dict(scripted)
        unknown = sorted(set(scripted) - set(self.possible_agents))
        if unknown:
            raise ValueError(
                f"scripted names unknown agents {unknown}; agents are {self.possible_agents}"
            )
        for name, spec in scripted.items():
            if not callable(spec) and not (isinstance(spec, str) and spec in ("random", "still")):
                raise ValueError(
                    f"unknown scripted policy for agent {name!r}; allowed: {allowed}; got {spec!r}"
                )
        self.scripted = scripted
        self.agents = [a for a in self.possible_agents if a not in scripted]
        if not self.agents:
            raise ValueError("scripted leaves no learning agent; at least one must learn")

        obs_spaces = {a: first.observation_space(a) for a in self.possible_agents}
        for a, sp in obs_spaces.items():
            if not isinstance(sp, spaces.Box) or len(sp.shape) != 1:
                raise TypeError(f"observation space of {a!r} must be a 1-D Box, got {sp}")
        act_spaces = {a: first.action_space(a) for a in self.agents}
        kinds = {type(sp) for sp in act_spaces.values()}
        if kinds == {spaces.Box}:
            shapes = {sp.shape for sp in act_spaces.values()}
            if len(shapes) != 1 or len(next(iter(shapes))) != 1:
                raise TypeError(
                    f"learning agents' Box action spaces must share one 1-D shape, got {shapes}"
                )
            self.continuous_actions = True
            self.action_dim = next(iter(shapes))[0]
        elif kinds == {spaces.Discrete}:
            sizes = {int(sp.n) for sp in act_spaces.values()}
            if len(sizes) != 1:
                raise TypeError(
                    f"learning agents' Discrete action spaces must share one size, got {sizes}"
                )
            self.continuous_actions = False
            self.action_dim = next(iter(sizes))
            self._discrete_start = {a: int(sp.start) for a, sp in act_spaces.items()}
        else:
            raise TypeError(
                f"learning agents must all have Box or all Discrete action spaces, got {act_spaces}"
            )
        self._all_obs_dims = {a: int(sp.shape[0]) for a, sp in obs_spaces.items()}
        self.obs_dims = tuple(self._all_obs_dims[a] for a in self.agents)
        self._has_state = hasattr(first, "state_space") and callable(getattr(first, "state", None))
        self.state_dim = (
            int(np.prod(first.state_space.shape))
            if self._has_state
            else sum(self._all_obs_dims.values())
        )
        inf = np.float32(np.inf)
        self.observation_spaces = {a: obs_spaces[a] for a in self.agents}
        self.action_spaces = act_spaces
        self.state_space = spaces.Box(-inf, inf, shape=(self.state_dim,), dtype=np.float32)
        self._seed = seed
        self._first_reset = True
        self._last_obs: list[dict[str, np.ndarray]] = [{} for _ in range(num_envs)]
        self._rng = np.random.default_rng(seed)
        self._script_spaces = {a: first.action_space(a) for a in scripted}
        for i, a in enumerate(scripted):
            self._script_spaces[a].seed(None if seed is None else seed + 7919 * (i + 1))

    # ------------------------------------------------------------------ helpers
    def _pack_obs(self, obs_list: list[Mapping[str, np.ndarray]]) -> torch.Tensor:
        out = np.zeros((self.num_envs, self.num_agents, self.obs_dim), dtype=np.float64)
        for e, obs in enumerate(obs_list):
            for i, a in enumerate(self.agents):
                if a in obs:
                    out[e, i, : self.obs_dims[i]] = obs[a]
        return torch.as_tensor(out, device=self.device, dtype=self.dtype)

    def _state_of(self, e: int, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        if self._has_state:
            return np.asarray(self.envs[e].state(), dtype=np.float64).reshape(-1)
        parts = [
            np.asarray(obs[a], dtype=np.float64) if a in obs else np.zeros(self._all_obs_dims[a])
            for a in self.possible_agents
        ]
        return np.concatenate(parts)

    def _states(self, obs_list) -> torch.Tensor:
        s = np.stack([self._state_of(e, o) for e, o in enumerate(obs_list)])
        return torch.as_tensor(s, device=self.device, dtype=self.dtype)

    def _reset_one(self, e: int) -> dict[str, np.ndarray]:
        self._resets += 1
        seed = None
        if self._first_reset and self._seed is not None:
            seed = self._seed + e
        obs, _ = self.envs[e].reset(seed=seed)
        return obs

    # ---------------------------------------------------------------------- API
    def reset(self, seed: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if seed is not None:
            self._seed, self._first_reset = seed, True
        self._last_obs = [self._reset_one(e) for e in range(self.num_envs)]
        self._first_reset = False
        return self._pack_obs(self._last_obs), self._states(self._last_obs)

    def _scripted_action(self, agent: str, obs: np.ndarray):
        spec = self.scripted[agent]
        space = self._script_spaces[agent]
        if spec == "random":
            return space.sample()
        if spec == "still":
            return _still_action(space)
        return spec(agent, obs, space)

    def step(self, actions: torch.Tensor | Mapping[str, Any]) -> VecStep:
        a = self.stack_actions(actions).detach().cpu().numpy()
        e_n = self.num_envs
        reward = np.zeros((e_n, self.num_agents))
        terminated = np.zeros(e_n, dtype=bool)
        truncated = np.zeros(e_n, dtype=bool)
        final_obs, final_state, next_obs = [], [], []
        for e, env in enumerate(self.envs):
            live = list(env.agents)
            act = {}
            for i, name in enumerate(self.agents):
                if name in live:
                    if self.continuous_actions:
                        act[name] = a[e, i].astype(self.action_spaces[name].dtype)
                    else:
                        act[name] = int(a[e, i]) + self._discrete_start[name]
            for name in self.scripted:
                if name in live:
                    act[name] = self._scripted_action(name, self._last_obs[e].get(name))
            obs, rew, term, trunc, _ = env.step(act)
            for i, name in enumerate(self.agents):
                reward[e, i] = float(rew.get(name, 0.0))
            merged = obs
            final_obs.append(obs)
            final_state.append(self._state_of(e, obs))
            if not env.agents or all(term.get(x, False) or trunc.get(x, False) for x in env.agents):
                truncated[e] = any(trunc.values())
                terminated[e] = not truncated[e]
                merged = self._reset_one(e)
            next_obs.append(merged)
        self._last_obs = next_obs
        kw = {"device": self.device}
        return VecStep(
            obs=self._pack_obs(next_obs),
            state=self._states(next_obs),
            reward=torch.as_tensor(reward, dtype=self.dtype, **kw),
            terminated=torch.as_tensor(terminated, **kw),
            truncated=torch.as_tensor(truncated, **kw),
            final_obs=self._pack_obs(final_obs),
            final_state=torch.as_tensor(np.stack(final_state), dtype=self.dtype, **kw),
        )

    def render(self, index: int = 0) -> np.ndarray:
        frame = self.envs[index].render()
        if frame is None:
            raise RuntimeError(
                "the wrapped env does not return frames; build it with render_mode='rgb_array'"
            )
        return np.asarray(frame)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    # Checkpointing. Only with ``pickle_state``: the wrapped envs, their last observations
    # and every RNG, pickled (as a uint8 tensor, so that the checkpoint stays plain data),
    # so that a resumed run continues each copy's episode exactly where it was. Otherwise
    # only a count of episodes started, from which a restore seeds a fresh restart.
    def _picklable(self) -> tuple:
        return (self.envs, self._last_obs, self._rng, self._script_spaces, self._first_reset)

    def current(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._pack_obs(self._last_obs), self._states(self._last_obs)

    def get_state(self) -> dict[str, Any]:
        state: dict[str, Any] = {"resets": self._resets, "pickle": None}
        if not self.pickle_state:
            return state
        import pickle

        try:
            blob = pickle.dumps(self._picklable())
        except Exception as exc:  # a wrapped env holding a window, a socket, a lambda...
            raise TypeError(
                f"cannot checkpoint {type(self.envs[0]).__name__}: the env does not pickle "
                f"({exc}); leave system.pickle_env_state off to checkpoint without it"
            ) from None
        state["pickle"] = torch.frombuffer(bytearray(blob), dtype=torch.uint8)  # [bytes]
        return state

    def set_state(self, state: Mapping[str, Any]) -> None:
        blob = state.get("pickle")
        if blob is None or not self.pickle_state:
            self.fresh_restart = (
                "the checkpoint holds no state of the PettingZoo envs (it was written "
                "without system.pickle_env_state)"
                if blob is None
                else "the checkpoint holds the PettingZoo envs' pickled state, which is "
                "unpickled only with --system.pickle_env_state (unpickling runs code named "
                "in the file: give it only for a run you trust)"
            )
            self._resets = int(state.get("resets", 0))
            # New seeds, the same for every resume from this checkpoint: copy e gets
            # seed + episodes started so far + e (the first reset used seed + e).
            fresh = None if self._seed is None else self._seed + self._resets
            self.reset(seed=fresh)
            return
        import pickle

        data = blob.numpy().tobytes() if isinstance(blob, torch.Tensor) else bytes(blob)
        loaded = pickle.loads(data)
        if not (isinstance(loaded, tuple) and len(loaded) == 5):
            raise ValueError("the checkpoint's pickled env state is not one this adapter wrote")
        envs, last_obs, rng, script_spaces, first_reset = loaded
        if len(envs) != self.num_envs:
            raise ValueError(f"the saved state holds {len(envs)} envs, this one {self.num_envs}")
        self.fresh_restart = None
        self._resets = int(state.get("resets", 0))
        self.envs, self._last_obs, self._rng = envs, last_obs, rng
        self._script_spaces, self._first_reset = script_spaces, first_reset
