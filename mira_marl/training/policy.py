"""A trained policy outside the training loop, and the exported policy file.

``Policy.act(obs)`` takes a PettingZoo observation dict (agent name -> observation array,
for the learning agents) and returns an action dict (agent name -> action in that agent's
action space). ``Policy.save`` writes the policy as plain data (``mira export``), which
``torch.load(path, weights_only=True)`` reads and ``load_exported`` turns back into a
``Policy``; the format is described in docs/api.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from gymnasium import spaces

from mira_marl.algos.base import Algorithm, EnvSpec
from mira_marl.core.provenance import __version__
from mira_marl.envs.vec_env import VecEnv
from mira_marl.training import io
from mira_marl.training.build import build_algorithm
from mira_marl.training.config import TrainConfig, saved_config
from mira_marl.training.resume import load_algorithm_state

#: What the exported file says it is, and the version of its layout.
FORMAT = "mira-marl-policy"
FORMAT_VERSION = 1
#: The parts of an algorithm's ``train_state`` that only training reads (optimiser
#: moments, the training envs' acting state, the logging interval's statistics): left out
#: of an export, and taken from a freshly built algorithm when it is loaded.
TRAINING_ONLY = ("optimizers", "act", "z_stats")
#: The config fields that name files of the machine that trained (left out of an export).
MACHINE_FIELDS = ("run_dir", "config", "resume", "checkpoint")


@dataclass(frozen=True)
class AgentSpaces:
    """One learning agent's observation and action spaces, as plain data."""

    obs_shape: tuple[int, ...]
    """Shape of the agent's observation, ``(D_i,)``."""
    obs_low: tuple[float, ...]
    """Lower bound of each observation entry (``-inf`` where unbounded)."""
    obs_high: tuple[float, ...]
    """Upper bound of each observation entry (``inf`` where unbounded)."""
    action_kind: Literal["box", "discrete"]
    """``box`` (continuous, ``gymnasium.spaces.Box``) or ``discrete`` (``Discrete``)."""
    action_shape: tuple[int, ...]
    """Shape of one action: ``(A,)`` for a Box, ``()`` for a Discrete."""
    action_low: tuple[float, ...] | None
    """Box: lower bound of each action entry; None for a Discrete."""
    action_high: tuple[float, ...] | None
    """Box: upper bound of each action entry; None for a Discrete."""
    action_n: int | None
    """Discrete: the number of actions; None for a Box."""
    action_start: int | None
    """Discrete: the first action's value (actions are ``start .. start + n - 1``)."""
    action_dtype: str
    """NumPy dtype of the actions ``Policy.act`` returns (``float32``, ``int64``)."""

    @classmethod
    def of(cls, obs_space: spaces.Space, action_space: spaces.Space) -> AgentSpaces:
        if not isinstance(obs_space, spaces.Box):
            raise TypeError(f"observation space must be a Box, got {obs_space}")
        obs: dict[str, Any] = {
            "obs_shape": tuple(int(d) for d in obs_space.shape),
            "obs_low": tuple(float(x) for x in np.ravel(obs_space.low)),
            "obs_high": tuple(float(x) for x in np.ravel(obs_space.high)),
        }
        if isinstance(action_space, spaces.Box):
            return cls(
                **obs,
                action_kind="box",
                action_shape=tuple(int(d) for d in action_space.shape),
                action_low=tuple(float(x) for x in np.ravel(action_space.low)),
                action_high=tuple(float(x) for x in np.ravel(action_space.high)),
                action_n=None,
                action_start=None,
                action_dtype=np.dtype(action_space.dtype).name,
            )
        if isinstance(action_space, spaces.Discrete):
            return cls(
                **obs,
                action_kind="discrete",
                action_shape=(),
                action_low=None,
                action_high=None,
                action_n=int(action_space.n),
                action_start=int(action_space.start),
                action_dtype=np.dtype(action_space.dtype).name,
            )
        raise TypeError(f"action space must be a Box or a Discrete, got {action_space}")

    def observation_space(self) -> spaces.Box:
        low = np.asarray(self.obs_low, dtype=np.float32).reshape(self.obs_shape)
        high = np.asarray(self.obs_high, dtype=np.float32).reshape(self.obs_shape)
        return spaces.Box(low, high, dtype=np.float32)

    def _discrete_actions(self) -> tuple[int, int]:
        """Discrete: the number of actions and the first one's value (``action_n``,
        ``action_start``)."""
        if self.action_n is None or self.action_start is None:
            raise ValueError(f"{self.action_kind} actions have no action_n and action_start")
        return int(self.action_n), int(self.action_start)

    def action_space(self) -> spaces.Space:
        if self.action_kind == "discrete":
            n, start = self._discrete_actions()
            return spaces.Discrete(n, start=start)
        low = np.asarray(self.action_low, dtype=self.action_dtype).reshape(self.action_shape)
        high = np.asarray(self.action_high, dtype=self.action_dtype).reshape(self.action_shape)
        return spaces.Box(low, high, dtype=np.dtype(self.action_dtype))

    def to_data(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_data(cls, data: Any, where: str) -> AgentSpaces:
        names = [f.name for f in dataclasses.fields(cls)]
        if not isinstance(data, dict) or sorted(data) != sorted(names):
            raise ValueError(f"{where} must hold the fields {names}, got {data!r:.200}")

        def tup(v: Any) -> tuple | None:
            return None if v is None else tuple(v)

        return cls(
            obs_shape=tuple(int(d) for d in data["obs_shape"]),
            obs_low=tuple(float(x) for x in data["obs_low"]),
            obs_high=tuple(float(x) for x in data["obs_high"]),
            action_kind=data["action_kind"],
            action_shape=tuple(int(d) for d in data["action_shape"]),
            action_low=tup(data["action_low"]),
            action_high=tup(data["action_high"]),
            action_n=data["action_n"],
            action_start=data["action_start"],
            action_dtype=str(data["action_dtype"]),
        )


class Policy:
    """A trained policy acting on PettingZoo observation dicts.

    ``act(obs)`` maps ``{agent: observation}`` for every learning agent (``agents``) to
    ``{agent: action}`` in that agent's action space: a float array for a Box, a 0-d
    integer array for a Discrete. One observation per agent gives one action per agent; a
    batch ``[B, D_i]`` per agent (the same B for all) gives ``[B, ...]`` actions. Actions
    are deterministic (the policy's mean or greedy action) unless ``deterministic=False``
    is asked for, here or per call; sampled actions draw from torch's global generator.

    A ``stateful`` policy (MIRA's history and held z, masac-rnn's memory) remembers the
    steps it acted on: call ``reset()`` at the start of every episode.
    """

    def __init__(
        self,
        algo: Algorithm,
        agent_spaces: Mapping[str, AgentSpaces],
        config: TrainConfig,
        *,
        deterministic: bool = True,
        source: Mapping[str, Any] | None = None,
    ) -> None:
        spec: EnvSpec = algo.spec
        if list(agent_spaces) != list(spec.agents):
            raise ValueError(
                f"agent spaces {list(agent_spaces)} do not match the algorithm's agents "
                f"{list(spec.agents)}"
            )
        privileged = [a.name for a in _algorithms(algo) if a.capabilities.hidden_input]
        if privileged:
            raise ValueError(
                f"algo {privileged[0]!r} acts on the env's hidden types (a privileged "
                "control), which an observation dict does not hold; it cannot act from "
                "observations alone"
            )
        self.algo = algo
        self.spec = spec
        self.config = config
        #: The algorithm's name (``--algo``).
        self.algo_name: str = config.algo
        #: The learning agents this policy acts for, in the env's order.
        self.agents: tuple[str, ...] = tuple(spec.agents)
        #: Each agent's spaces, as plain data.
        self.agent_spaces: dict[str, AgentSpaces] = dict(agent_spaces)
        #: Each agent's observation and action space, as gymnasium spaces.
        self.observation_spaces = {a: s.observation_space() for a, s in agent_spaces.items()}
        self.action_spaces = {a: s.action_space() for a, s in agent_spaces.items()}
        #: True where the algorithm keeps an acting state between steps (``reset()``).
        self.stateful: bool = any(_keeps_act_state(a) for a in _algorithms(algo))
        self.deterministic = bool(deterministic)
        #: Where the weights came from (checkpoint, episodes trained, env, versions).
        self.source: dict[str, Any] = dict(source or {})
        self._rows: int | None = None
        algo.eval()
        self.reset()

    def __repr__(self) -> str:
        return (
            f"Policy({self.algo_name}, agents={list(self.agents)}, stateful={self.stateful}, "
            f"deterministic={self.deterministic})"
        )

    @classmethod
    def from_env(
        cls,
        algo: Algorithm,
        env: VecEnv,
        config: TrainConfig,
        *,
        deterministic: bool = True,
        source: Mapping[str, Any] | None = None,
    ) -> Policy:
        """The policy of ``algo``, trained on ``env`` (whose learners' spaces it acts in)."""
        agent_spaces = {
            a: AgentSpaces.of(env.observation_spaces[a], env.action_spaces[a]) for a in env.agents
        }
        return cls(algo, agent_spaces, config, deterministic=deterministic, source=source)

    # ---------------------------------------------------------------------- acting
    def reset(self) -> None:
        """Forget the steps acted on so far (a stateful policy's history): call it at the
        start of every episode. A no-op for a policy without acting state."""
        self.algo.load_act_state(None)
        self._rows = None

    @torch.no_grad()
    def act(
        self, obs: Mapping[str, Any], deterministic: bool | None = None
    ) -> dict[str, np.ndarray]:
        """``{agent: action}`` for ``obs``, ``{agent: observation}`` of every learning agent
        (``agents``); ``deterministic``: this call's choice (default: the policy's)."""
        det = self.deterministic if deterministic is None else bool(deterministic)
        x, rows, single = self._observations(obs)
        if self.stateful:
            if self._rows is not None and rows != self._rows:
                raise ValueError(
                    f"obs holds {rows} row(s) per agent, but this policy's acting state (the "
                    f"steps {self.algo_name} remembers) is for {self._rows}; call reset() "
                    "before acting on another batch size"
                )
            self._rows = rows
        state = x.new_zeros(rows, self.spec.state_dim)  # the actors read observations only
        action = self.algo.act(x, state, deterministic=det)
        self.algo.interval_metrics()  # drop what acting accumulates for training's logs
        return self._actions(action, single)

    def _observations(self, obs: Mapping[str, Any]) -> tuple[torch.Tensor, int, bool]:
        """``obs`` as the ``[B, N, D]`` float32 tensor the algorithm acts on (each agent's
        observation zero-padded to the widest), its B, and whether it was unbatched."""
        if not isinstance(obs, Mapping):
            raise ValueError(
                "obs must be a dict of agent name -> observation array (a PettingZoo "
                f"observation dict), got {type(obs).__name__}"
            )
        agents = list(self.agents)
        missing = [a for a in agents if a not in obs]
        if missing:
            raise ValueError(
                f"obs has no observation of agent(s) {missing}; this policy acts for {agents}"
            )
        extra = [k for k in obs if k not in self.agent_spaces]
        if extra:
            raise ValueError(
                f"obs holds agent(s) {extra} this policy does not act for; pass only its "
                f"learning agents {agents}"
            )
        arrays, shapes = [], {}
        for a in agents:
            value = obs[a]
            try:
                arr = np.asarray(value, dtype=np.float32)
            except (TypeError, ValueError):
                raise ValueError(
                    f"obs[{a!r}] must be a numeric array, got {type(value).__name__}"
                ) from None
            shape = self.agent_spaces[a].obs_shape
            if arr.shape != shape and arr.shape[1:] != shape:
                batch = "(B, " + ", ".join(map(str, shape)) + ")"
                raise ValueError(
                    f"obs[{a!r}] has shape {arr.shape}; this policy takes {shape} (or a "
                    f"batch {batch})"
                )
            if arr.size == 0:
                raise ValueError(f"obs[{a!r}] has shape {arr.shape}: no rows to act on")
            if not np.isfinite(arr).all():
                raise ValueError(f"obs[{a!r}] holds NaN or inf")
            shapes[a] = arr.shape
            arrays.append(arr if arr.shape != shape else arr[None])
        # One observation per agent, or the same number of rows for every agent.
        kinds = {(s != self.agent_spaces[a].obs_shape, x.shape[0])
                 for (a, s), x in zip(shapes.items(), arrays, strict=True)}  # fmt: skip
        if len(kinds) > 1:
            raise ValueError(
                f"obs shapes {shapes} mix single observations and batches (or batch sizes); "
                "give every agent one observation, or every agent B rows"
            )
        batched, rows = kinds.pop()
        x = np.zeros((rows, len(agents), self.spec.obs_dim), dtype=np.float32)
        for i, arr in enumerate(arrays):
            x[:, i, : arr.shape[1]] = arr
        device = next(iter(self.algo.parameters()), torch.empty(0)).device
        return torch.from_numpy(x).to(device), rows, not batched

    def _actions(self, action: torch.Tensor, single: bool) -> dict[str, np.ndarray]:
        a = action.detach().cpu().numpy()
        out = {}
        for i, agent in enumerate(self.agents):
            sp = self.agent_spaces[agent]
            if sp.action_kind == "box":
                low = np.asarray(sp.action_low, dtype=np.float64)
                high = np.asarray(sp.action_high, dtype=np.float64)
                value = np.clip(a[:, i], low, high).astype(sp.action_dtype)
            else:
                start = sp._discrete_actions()[1]
                value = (a[:, i].astype(np.int64) + start).astype(sp.action_dtype)
            out[agent] = np.asarray(value[0]) if single else value
        return out

    # ---------------------------------------------------------------------- export
    def to_data(self) -> dict[str, Any]:
        """The exported policy as plain data (docs/api.md, "Exported policy file")."""
        cfg = self.config.to_dict()
        for name in MACHINE_FIELDS:
            cfg[name] = None
        data = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "algo": self.algo_name,
            "agents": list(self.agents),
            "spaces": {a: s.to_data() for a, s in self.agent_spaces.items()},
            "stateful": self.stateful,
            "env_spec": env_spec_data(self.spec),
            "config": cfg,
            "weights": acting_state(self.algo.train_state()),
            "source": {**self.source, "mira_marl": __version__, "torch": str(torch.__version__)},
        }
        io.check_plain(data, "exported policy")
        return data

    def save(self, path: Path | str) -> Path:
        """Write the exported policy file (``torch.save`` of ``to_data()``, atomically)."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(
                f"export path {str(path)!r} is a directory; give a file name such as policy.pt"
            )
        data = self.to_data()
        with io.atomic_writer(path) as f:
            torch.save(data, f)
        return path

    @classmethod
    def from_data(cls, data: Any, where: str, *, deterministic: bool = True) -> Policy:
        """The policy an exported file holds (``to_data``'s layout); one ``ValueError``
        line naming ``where`` and what is wrong for anything else."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            found = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ValueError(
                f"{where} is not an exported mira-marl policy (format {found!r}, expected "
                f"{FORMAT!r}); write one with: mira export RUN policy.pt"
            )
        version = data.get("version")
        if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
            raise ValueError(
                f"{where} has format version {version!r}; this mira-marl reads versions 1 to "
                f"{FORMAT_VERSION} (a newer mira-marl wrote it: upgrade)"
            )
        needed = ("algo", "agents", "spaces", "env_spec", "config", "weights")
        lacking = [k for k in needed if k not in data]
        if lacking:
            raise ValueError(
                f"{where} lacks {lacking}; it is damaged or not written by mira export"
            )
        try:
            cfg = saved_config(data["config"])
            spec = env_spec_from_data(data["env_spec"])
            agent_spaces = {
                a: AgentSpaces.from_data(data["spaces"].get(a), f"{where}: spaces[{a!r}]")
                for a in data["agents"]
            }
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        if cfg.algo != data["algo"]:
            raise ValueError(f"{where}: algo {data['algo']!r} but its config says {cfg.algo!r}")
        # Acting only: on the CPU, eager; the env is never built (nothing the file names runs).
        cfg.system.device, cfg.system.compile = "cpu", False
        try:
            algo = build_algorithm(cfg, spec)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{where}: its config and spec build no algorithm: {exc}") from None
        state = full_state(data["weights"], algo.train_state())
        load_algorithm_state(algo, state, f"{where} (weights)")
        return cls(algo, agent_spaces, cfg, deterministic=deterministic, source=data.get("source"))


def load_exported(path: Path | str, *, deterministic: bool = True) -> Policy:
    """The ``Policy`` in a file written by ``mira export`` (``Policy.save``); the file is
    read with ``torch.load(weights_only=True)``, so it can only hold plain data."""
    path = Path(path)
    where = f"exported policy {str(path)!r}"
    if not path.is_file():
        raise FileNotFoundError(f"{where} does not exist (or is not a file)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged or foreign file
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
        raise ValueError(f"{where} cannot be loaded with weights_only=True: {reason}") from None
    return Policy.from_data(data, where, deterministic=deterministic)


# ------------------------------------------------------------------------ plain data
def acting_state(state: Any) -> Any:
    """An algorithm's ``train_state`` without what only training reads
    (``TRAINING_ONLY``), for each member of a ``Teams`` too."""
    if not isinstance(state, dict):
        return state
    out = {k: v for k, v in state.items() if k not in TRAINING_ONLY}
    if isinstance(out.get("members"), list):
        out["members"] = [acting_state(m) for m in out["members"]]
    return out


def full_state(acting: Any, fresh: Any) -> Any:
    """``acting`` (``acting_state``'s) completed with the training-only parts of
    ``fresh``, a newly built algorithm's ``train_state``, so that ``load_train_state``
    takes it."""
    if not isinstance(acting, dict) or not isinstance(fresh, dict):
        return acting
    out = {**{k: v for k, v in fresh.items() if k in TRAINING_ONLY}, **acting}
    members, like = acting.get("members"), fresh.get("members")
    if isinstance(members, list) and isinstance(like, list) and len(members) == len(like):
        out["members"] = [full_state(m, f) for m, f in zip(members, like, strict=True)]
    return out


def env_spec_data(spec: EnvSpec) -> dict[str, Any]:
    """The ``EnvSpec`` the networks were built for, as plain data; the env's reward rule
    and state map, code that acting never calls, only as whether the env had them."""
    return {
        "agents": list(spec.agents),
        "obs_dim": spec.obs_dim,
        "obs_dims": list(spec.obs_dims),
        "state_dim": spec.state_dim,
        "action_dim": spec.action_dim,
        "continuous_actions": spec.continuous_actions,
        "action_low": spec.action_low,
        "action_high": spec.action_high,
        "max_episode_steps": spec.max_episode_steps,
        "hidden_pools": {k: list(v) for k, v in spec.hidden_pools.items()},
        "hidden_shapes": {k: list(v) for k, v in spec.hidden_shapes.items()},
        "teams": list(spec.teams),
        "state_obs_index": spec.state_obs_index,
        "reward_rule": spec.reward_rule is not None,
        "state_from_obs": spec.state_from_obs is not None,
    }


def _not_exported(what: str):
    def unavailable(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError(f"an exported policy acts only; the env's {what} is not in the file")

    return unavailable


def env_spec_from_data(data: dict[str, Any]) -> EnvSpec:
    """The inverse of ``env_spec_data``."""
    if not isinstance(data, dict):
        raise ValueError(f"env_spec must be a table, got {type(data).__name__}")
    return EnvSpec(
        agents=tuple(data["agents"]),
        obs_dim=int(data["obs_dim"]),
        obs_dims=tuple(int(d) for d in data["obs_dims"]),
        state_dim=int(data["state_dim"]),
        action_dim=int(data["action_dim"]),
        continuous_actions=bool(data["continuous_actions"]),
        action_low=data["action_low"],
        action_high=data["action_high"],
        max_episode_steps=int(data["max_episode_steps"]),
        hidden_pools={k: tuple(v) for k, v in data["hidden_pools"].items()},
        hidden_shapes={k: tuple(v) for k, v in data["hidden_shapes"].items()},
        teams=tuple(data["teams"]),
        state_obs_index=data["state_obs_index"],
        reward_rule=_not_exported("reward rule") if data["reward_rule"] else None,
        state_from_obs=_not_exported("state map") if data["state_from_obs"] else None,
    )


def _algorithms(algo: Algorithm) -> list[Algorithm]:
    """``algo``, or a ``Teams``' member algorithms."""
    members = getattr(algo, "members", None)
    return list(members) if members is not None else [algo]


def _keeps_act_state(algo: Algorithm) -> bool:
    return type(algo).act_state is not Algorithm.act_state
