"""PettingZoo both ways.

* ``MPEParallelEnv``: one of our envs as a PettingZoo ``ParallelEnv`` (NumPy I/O), for
  tools that speak PettingZoo.
* ``PettingZooVecEnv``: ``E`` copies of any PettingZoo ``ParallelEnv`` (mpe2's among
  them) behind our ``VecEnv`` interface, so every algorithm trains on a user's env
  unchanged. The copies step in a Python loop: correct for any env, but not fast.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mira_marl.envs.make import make_vec_env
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
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.vec = make_vec_env(scenario, 1, seed=seed, dtype=dtype, **options)
        self.render_mode = render_mode
        # Each instance's own copy with its name (a ClassVar to the checker, as in PettingZoo).
        self.metadata = {**self.metadata, "name": f"mira_{self.vec.scenario.name}"}  # type: ignore[misc]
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
        batch: dict[str, np.ndarray]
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
#: wrapped PettingZoo env (the observation None where the env's last step gave the agent
#: none); the names ``"random"`` and ``"still"`` are built in.
PZScriptedPolicy = Callable[[str, np.ndarray | None, spaces.Space], Any]

#: The layout of ``PettingZooVecEnv.get_state`` (checkpoints before it held only a count
#: of the episodes started, and the envs restarted fresh on resume).
STATE_VERSION = 2
#: The first entry of the pickled tuple (``system.pickle_env_state``), so that a restore
#: can tell a tuple this adapter wrote from any other pickle.
_PICKLE_TAG = "mira-pettingzoo-envs"


def _still_action(space: spaces.Space) -> Any:
    if isinstance(space, spaces.Discrete):
        return space.start
    if isinstance(space, spaces.Box):
        return np.clip(np.zeros(space.shape, dtype=space.dtype), space.low, space.high)
    raise TypeError(f"'still' is not defined for action space {space}")


def team_of(agent: str) -> str:
    """An agent's team by PettingZoo's naming: the name without a trailing ``_<number>``
    (``adversary_0`` -> ``adversary``, ``agent_1`` -> ``agent``); a name without one is
    its own team."""
    head, sep, tail = agent.rpartition("_")
    return head if sep and head and tail.isdigit() else agent


def pickles_only_its_arguments(env: Any) -> bool:
    """Whether pickling ``env`` keeps only how it was built, not its episode: gymnasium's
    ``EzPickle`` (every mpe2 env) pickles the constructor's arguments and builds a fresh,
    never reset env on load, so its pickle cannot continue an episode."""
    from gymnasium.utils import EzPickle

    return isinstance(getattr(env, "unwrapped", env), EzPickle)


class PettingZooVecEnv(VecEnv):
    """``num_envs`` copies of a PettingZoo ``ParallelEnv`` behind the ``VecEnv`` interface.

    Args:
        env_fn: builds one ``ParallelEnv`` (e.g. ``mpe2.simple_tag_v3.parallel_env``).
        num_envs: copies to run.
        seed: every episode is reset with its own seed, a function of ``seed``, the copy
            ``e`` and the episode's number ``k`` in that copy only (``episode_seed``; the
            first is ``seed + e``, as one would seed ``e`` mpe2 envs by hand). A fresh env
            reset with it and given the same actions plays the same episode: that is how a
            checkpoint restores the envs exactly without pickling them (see below).
            ``None``: the envs seed themselves, and a restore restarts them fresh.
        scripted: agent -> ``"random"``, ``"still"`` or a ``PZScriptedPolicy``; those
            agents act inside the wrapper and are not learning agents. ``"random"`` draws
            from per-copy action spaces reseeded at every episode, like the env.
        teams: learning agent -> team name, for agents whose team their name does not
            tell (``team_of``: ``adversary_0`` is on team ``adversary``); learners on
            several teams make a competitive run, reported per team.
        pickle_state: checkpoints (``get_state``) also hold the wrapped envs pickled, and
            ``set_state`` unpickles them instead of replaying, for an env whose episode is
            not determined by its reset seed and the actions. Off by default: unpickling
            runs whatever code the bytes name, so it is for checkpoints you trust. Envs
            that pickle only their constructor's arguments (``EzPickle``, all of mpe2's)
            are never pickled: their pickle holds no episode, and the replay restores them.

    Checkpoints: ``get_state`` is plain data (no pickle): each copy's episode number, the
    learners' actions since that episode's reset and the observation reached. A restore
    resets each copy with its episode's seed and replays those actions (scripted agents act
    again as they did), which continues the episode exactly where the env is deterministic
    given its seed and actions; where the replay does not reach the saved observation, the
    envs start their next episodes and ``fresh_restart`` says why. The replay runs when the
    envs are next stepped or read (``current``), not at all if they are reset first (an
    evaluation env).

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
        teams: Mapping[str, str] | None = None,
        pickle_state: bool = False,
    ) -> None:
        self.pickle_state = bool(pickle_state)
        #: After a restore: None if the envs continue where they were, else why they
        #: started new episodes instead (one clause, for the resume's note).
        self.fresh_restart: str | None = None
        #: After a restore that continues the episodes: anything worth a note (one clause).
        self.restore_note: str | None = None
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
                raise ValueError(f"seed must be an integer or None, got {seed!r}")
            seed = int(seed)
        self.envs = [env_fn() for _ in range(num_envs)]
        first = self.envs[0]
        if not isinstance(first, ParallelEnv) and not hasattr(first, "possible_agents"):
            raise TypeError(
                f"env_fn must build a PettingZoo ParallelEnv, got {type(first).__name__}"
            )
        self.num_envs = num_envs
        self.device, self.dtype = torch.device(device), dtype
        self.possible_agents = list(first.possible_agents)
        self.scripted = self._check_scripted(scripted)
        self.agents = [a for a in self.possible_agents if a not in self.scripted]
        if not self.agents:
            raise ValueError("scripted leaves no learning agent; at least one must learn")
        self._teams = self._check_teams(teams)
        self._read_spaces(first)
        self._init_copies(first, seed)

    def _check_scripted(
        self, scripted: Mapping[str, str | PZScriptedPolicy] | None
    ) -> dict[str, str | PZScriptedPolicy]:
        """``scripted`` as a dict, after checking its agents and policies."""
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
        return scripted

    def _read_spaces(self, first: ParallelEnv) -> None:
        """Observation, action and state spaces, from the first copy."""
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

    def _init_copies(self, first: ParallelEnv, seed: int | None) -> None:
        """Each copy's episode bookkeeping (what checkpoints and restores use)."""
        num_envs = self.num_envs
        self._seed = seed
        #: Each copy's episode number since the seed was set (-1: not reset yet).
        self._episode = [-1] * num_envs
        #: Each copy's learner actions since its episode's reset (what a restore replays).
        self._actions: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self._last_obs: list[dict[str, np.ndarray]] = [{} for _ in range(num_envs)]
        # One action space per copy and scripted agent: reseeded at each of that copy's
        # episodes, so that the copy's scripted actions depend on its episode alone.
        self._script_spaces = [
            {a: copy.deepcopy(first.action_space(a)) for a in self.scripted}
            for _ in range(num_envs)
        ]
        # A restore's replay, pending until the envs are next stepped or read.
        self._pending: tuple[list[int], list[np.ndarray], torch.Tensor] | None = None
        # With render_mode="rgb_array", the frame an episode ended on, drawn before the
        # automatic reset (``render(final=True)``).
        self._capture_final = getattr(first, "render_mode", None) == "rgb_array"
        self._final_frames: list[np.ndarray | None] = [None] * num_envs

    def _check_teams(self, teams: Mapping[str, str] | None) -> dict[str, str]:
        """Every learning agent's team: ``teams`` where given, else ``team_of`` its name."""
        teams = dict(teams or {})
        unknown = sorted(set(teams) - set(self.agents))
        if unknown:
            raise ValueError(
                f"teams names {unknown}, which are not learning agents; the learning agents "
                f"are {self.agents}"
            )
        bad = {a: t for a, t in teams.items() if not isinstance(t, str) or not t}
        if bad:
            raise ValueError(f"teams must map agents to non-empty team names, got {bad}")
        return {a: teams.get(a, team_of(a)) for a in self.agents}

    def learner_teams(self) -> list[str]:
        return [self._teams[a] for a in self.agents]

    # ------------------------------------------------------------------ helpers
    def _pack_obs(self, obs_list: Sequence[Mapping[str, np.ndarray]]) -> torch.Tensor:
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

    def episode_seed(self, e: int, k: int, stream: int = 0) -> int | None:
        """The seed of copy ``e``'s ``k``-th episode (stream 0: the env's reset; stream
        ``1 + j``: scripted agent ``j``'s action sampling), None when unseeded. It depends on
        the seed, ``e`` and ``k`` only, never on what ran before, so a fresh env reproduces
        any episode from its start."""
        if self._seed is None:
            return None
        if k == 0 and stream == 0 and self._seed >= 0:
            return self._seed + e
        entropy = [self._seed % 2**64, e, k, stream]
        return int(np.random.SeedSequence(entropy).generate_state(1)[0])

    def _begin_episode(self, e: int, k: int) -> dict[str, np.ndarray]:
        """Reset copy ``e`` as its ``k``-th episode: the reset seed, the scripted agents'
        streams and the action log all start over."""
        self._episode[e] = k
        self._actions[e] = []
        for j, space in enumerate(self._script_spaces[e].values()):
            space.seed(self.episode_seed(e, k, 1 + j))
        obs, _ = self.envs[e].reset(seed=self.episode_seed(e, k))
        return obs

    def _reset_one(self, e: int) -> dict[str, np.ndarray]:
        return self._begin_episode(e, self._episode[e] + 1)

    def _scripted_action(self, e: int, agent: str, obs: np.ndarray | None):
        spec = self.scripted[agent]
        space = self._script_spaces[e][agent]
        if spec == "random":
            return space.sample()
        if spec == "still":
            return _still_action(space)
        assert not isinstance(spec, str)  # validated: "random", "still" or a callable
        return spec(agent, obs, space)

    def _env_step(self, e: int, row: np.ndarray) -> tuple[dict, dict, dict, dict]:
        """Step copy ``e`` with the learners' actions ``row`` (``[N, A]`` or ``[N]``), the
        scripted agents acting on its last observations; the row joins the episode's log."""
        env = self.envs[e]
        live = list(env.agents)
        act = {}
        for i, name in enumerate(self.agents):
            if name in live:
                if self.continuous_actions:
                    act[name] = row[i].astype(self.action_spaces[name].dtype)
                else:
                    act[name] = int(row[i]) + self._discrete_start[name]
        for name in self.scripted:
            if name in live:
                act[name] = self._scripted_action(e, name, self._last_obs[e].get(name))
        self._actions[e].append(np.array(row, copy=True))
        obs, rew, term, trunc, _ = env.step(act)
        return obs, rew, term, trunc

    @staticmethod
    def _episode_over(env: Any, term: Mapping[str, bool], trunc: Mapping[str, bool]) -> bool:
        return not env.agents or all(term.get(x, False) or trunc.get(x, False) for x in env.agents)

    # ---------------------------------------------------------------------- API
    def reset(self, seed: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Every copy starts its next episode; ``seed`` sets a new seed and numbers the
        episodes from 0 again."""
        self._pending = None  # a restore's replay would be discarded by this reset
        if seed is not None:
            self._seed, self._episode = int(seed), [-1] * self.num_envs
        self._last_obs = [self._reset_one(e) for e in range(self.num_envs)]
        return self._pack_obs(self._last_obs), self._states(self._last_obs)

    def step(self, actions: torch.Tensor | Mapping[str, Any]) -> VecStep:
        self._settle()
        a = self.stack_actions(actions).detach().cpu().numpy()
        e_n = self.num_envs
        reward = np.zeros((e_n, self.num_agents))
        terminated = np.zeros(e_n, dtype=bool)
        truncated = np.zeros(e_n, dtype=bool)
        final_obs, final_state, next_obs = [], [], []
        self._final_frames = [None] * e_n
        for e, env in enumerate(self.envs):
            obs, rew, term, trunc = self._env_step(e, a[e])
            for i, name in enumerate(self.agents):
                reward[e, i] = float(rew.get(name, 0.0))
            merged = obs
            final_obs.append(obs)
            final_state.append(self._state_of(e, obs))
            if self._episode_over(env, term, trunc):
                truncated[e] = any(trunc.values())
                terminated[e] = not truncated[e]
                if self._capture_final:
                    self._final_frames[e] = env.render()
                merged = self._reset_one(e)
            next_obs.append(merged)
        self._last_obs = next_obs
        kw: dict[str, Any] = {"device": self.device}
        return VecStep(
            obs=self._pack_obs(next_obs),
            state=self._states(next_obs),
            reward=torch.as_tensor(reward, dtype=self.dtype, **kw),
            terminated=torch.as_tensor(terminated, **kw),
            truncated=torch.as_tensor(truncated, **kw),
            final_obs=self._pack_obs(final_obs),
            final_state=torch.as_tensor(np.stack(final_state), dtype=self.dtype, **kw),
        )

    def render(self, index: int = 0, final: bool = False) -> np.ndarray:
        """Copy ``index``'s frame; ``final``: where the last step ended its episode, the
        frame it ended on rather than the next episode's first (as ``MPEVecEnv``)."""
        self._settle()
        frame = self._final_frames[index] if final else None
        if frame is None:
            frame = self.envs[index].render()
        if frame is None:
            raise RuntimeError(
                "the wrapped env does not return frames; build it with render_mode='rgb_array'"
            )
        return np.asarray(frame)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def current(self) -> tuple[torch.Tensor, torch.Tensor]:
        self._settle()
        return self._pack_obs(self._last_obs), self._states(self._last_obs)

    # ---------------------------------------------------------------- checkpoints
    def _action_log(self, e: int) -> torch.Tensor:
        """Copy ``e``'s actions since its reset, ``[T, N, A]`` (Box) or ``[T, N]`` long."""
        shape = (
            (0, self.num_agents, self.action_dim)
            if self.continuous_actions
            else (0, self.num_agents)
        )
        log = self._actions[e]
        if not log:
            dtype = self.dtype if self.continuous_actions else torch.long
            return torch.zeros(shape, dtype=dtype)
        return torch.from_numpy(np.stack(log))

    def get_state(self) -> dict[str, Any]:
        self._settle()
        state: dict[str, Any] = {
            "version": STATE_VERSION,
            "seed": self._seed,
            "episode": torch.tensor(self._episode, dtype=torch.long),  # [E]
            "actions": [self._action_log(e) for e in range(self.num_envs)],
            "obs": self._pack_obs(self._last_obs).cpu(),  # [E, N, D], checks the replay
            "pickle": None,
        }
        if not self.pickle_state or pickles_only_its_arguments(self.envs[0]):
            return state
        import pickle

        try:
            blob = pickle.dumps((_PICKLE_TAG, self.envs, self._last_obs, self._script_spaces))
        except Exception as exc:  # a wrapped env holding a window, a socket, a lambda...
            raise TypeError(
                f"cannot checkpoint {type(self.envs[0]).__name__}: the env does not pickle "
                f"({exc}); leave system.pickle_env_state off to checkpoint without it"
            ) from None
        # A uint8 tensor, so that the checkpoint stays plain data for the safe loader.
        state["pickle"] = torch.frombuffer(bytearray(blob), dtype=torch.uint8)
        return state

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.fresh_restart = self.restore_note = None
        self._pending = None
        if state.get("version") != STATE_VERSION:
            raise ValueError(
                f"the checkpoint's env state is not a PettingZoo env's (version "
                f"{state.get('version')!r}, this adapter writes {STATE_VERSION})"
            )
        seed, episode, actions, obs = self._checked_state(state)
        self._seed = seed
        blob = state.get("pickle")
        if blob is not None and self.pickle_state:
            self._unpickle(blob, episode, actions)
            return
        if blob is not None:
            self.restore_note = (
                "the checkpoint holds the PettingZoo envs' pickled state, which is unpickled "
                "only with --system.pickle_env_state (unpickling runs code named in the file: "
                "give it only for a run you trust); the envs replay their episodes in "
                "progress from their seeds instead"
            )
        if seed is None:
            self._episode = list(episode)
            self._restart_all(
                "the PettingZoo envs were not seeded, so their episodes in progress cannot "
                "be replayed"
            )
            return
        self._episode = list(episode)
        self._pending = (list(episode), actions, obs)

    def _checked_state(
        self, state: Mapping[str, Any]
    ) -> tuple[int | None, list[int], list[np.ndarray], torch.Tensor]:
        """The plain-data fields of a checkpoint's env state, checked against this env (a
        checkpoint is a file: a damaged or foreign one is one line, not a replay of junk)."""
        e_n, n = self.num_envs, self.num_agents
        seed = state.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"the checkpoint's env state: seed must be an integer, got {seed!r}")
        episode = state.get("episode")
        if not isinstance(episode, torch.Tensor) or tuple(episode.shape) != (e_n,):
            raise ValueError(
                f"the checkpoint's env state holds episode numbers for "
                f"{getattr(episode, 'shape', '?')} envs, this env has {e_n}"
            )
        episode_list = [int(k) for k in episode.tolist()]
        if min(episode_list) < -1:  # -1: a copy not reset yet (an eval env before its first use)
            raise ValueError(
                f"the checkpoint's env state has episode number {min(episode_list)}; "
                "allowed: -1 (not reset yet) or more"
            )
        actions = state.get("actions")
        want = (n, self.action_dim) if self.continuous_actions else (n,)
        dtype = self.dtype if self.continuous_actions else torch.long
        if not isinstance(actions, list) or len(actions) != e_n:
            raise ValueError(f"the checkpoint's env state must hold {e_n} action logs")
        for log in actions:
            if (
                not isinstance(log, torch.Tensor)
                or tuple(log.shape[1:]) != want
                or log.dtype != dtype
            ):
                raise ValueError(
                    f"the checkpoint's action logs must be {dtype} tensors [steps, "
                    f"{', '.join(map(str, want))}], got {getattr(log, 'dtype', type(log))} "
                    f"{list(getattr(log, 'shape', []))}"
                )
        obs = state.get("obs")
        if not isinstance(obs, torch.Tensor) or tuple(obs.shape) != (e_n, n, self.obs_dim):
            raise ValueError(
                f"the checkpoint's env observations must be [{e_n}, {n}, {self.obs_dim}], got "
                f"{list(getattr(obs, 'shape', []))}"
            )
        return seed, episode_list, [log.numpy() for log in actions], obs

    def _settle(self) -> None:
        """Run a restore's pending replay: each copy resets as its episode and takes the
        logged actions again; then the observations must be the checkpoint's."""
        if self._pending is None:
            return
        episode, actions, saved = self._pending
        self._pending = None
        replayed = True
        for e in range(self.num_envs):
            if episode[e] < 0:  # never reset: nothing to replay
                continue
            self._last_obs[e] = self._begin_episode(e, episode[e])
            for row in actions[e]:
                obs, _, term, trunc = self._env_step(e, row)
                self._last_obs[e] = obs
                # A logged episode was still running after its last action (the log starts
                # over at each reset): one that ends in the replay is another episode.
                if self._episode_over(self.envs[e], term, trunc):
                    replayed = False
                    break
            if not replayed:
                break
        # Bit for bit on the machine that wrote the checkpoint; a tolerance for another
        # machine's floating point.
        now = self._pack_obs(self._last_obs).cpu().to(saved.dtype)
        if not replayed or not torch.allclose(now, saved, rtol=1e-5, atol=1e-6):
            self._restart_all(
                "the PettingZoo env did not replay its episodes in progress to the "
                "checkpoint's observations (it is not deterministic given its reset seed "
                "and the actions; --system.pickle_env_state saves envs that pickle their "
                "state)"
            )

    def _restart_all(self, why: str) -> None:
        """Every copy starts its next episode (the ones in progress are lost): ``why``."""
        self.fresh_restart = why
        self._last_obs = [self._reset_one(e) for e in range(self.num_envs)]

    def _unpickle(self, blob: Any, episode: list[int], actions: list[np.ndarray]) -> None:
        import pickle

        data = blob.numpy().tobytes() if isinstance(blob, torch.Tensor) else bytes(blob)
        loaded = pickle.loads(data)
        if not (isinstance(loaded, tuple) and len(loaded) == 4 and loaded[0] == _PICKLE_TAG):
            raise ValueError("the checkpoint's pickled env state is not one this adapter wrote")
        _, envs, last_obs, script_spaces = loaded
        if len(envs) != self.num_envs:
            raise ValueError(f"the saved state holds {len(envs)} envs, this one {self.num_envs}")
        self.envs, self._last_obs, self._script_spaces = envs, last_obs, script_spaces
        self._episode = list(episode)
        self._actions = [list(log) for log in actions]
