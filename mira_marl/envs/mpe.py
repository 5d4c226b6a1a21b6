"""``MPEVecEnv``: a scenario on batched tensors, stepping ``E`` worlds per call."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces

from mira_marl.envs import mpe_rollout
from mira_marl.envs.core import (
    DEFAULT_ACCEL,
    NUM_MOVE_ACTIONS,
    MPEPhysics,
    continuous_to_direction,
    discrete_directions,
    tracing_step,
)
from mira_marl.envs.render import render_world
from mira_marl.envs.scenarios.base import Scenario
from mira_marl.envs.scripted import (
    MIXTURE,
    SCRIPTED_POLICIES,
    ScriptContext,
    ScriptedPolicy,
    check_scripted_option,
    resolve_scripted_policy,
)
from mira_marl.envs.vec_env import Rollout, VecEnv, VecStep


class MPEVecEnv(VecEnv):
    """``num_envs`` copies of ``scenario`` stepped together.

    Args:
        scenario: the task (see ``mira_marl.envs.SCENARIOS``).
        num_envs: ``E``, the number of independent envs.
        seed: seeds the env's own ``torch.Generator`` (resets and scripted agents).
        device, dtype: where state lives and its precision (float32 or float64).
        continuous_actions: Box(0, 1, (5,)) actions if true (mpe2's continuous mode),
            Discrete(5) if false.
        max_cycles: episode length; an episode is truncated after this many steps.
        scripted: agent name -> scripted policy name (``random``, ``still``, ``flee``,
            or a registered one) or callable. Agents not listed learn. ``None`` takes
            the scenario's default (predator_prey: the prey acts at random).
        compile: step through one compiled graph (TorchInductor) holding the action
            values' checks and clipping, the actions to controls (the scripted agents'
            too), physics, rewards, step counter and observations; the scripted agents'
            draws (from the env's generator; any callable), resets and the redo of a
            non-finite world stay eager. The first step compiles (2-8 s on a CPU);
            results match eager to float rounding (tests). ``rollout`` runs K steps a
            call, draws and resets included, as compiled graphs of several steps.
    """

    def __init__(
        self,
        scenario: Scenario,
        num_envs: int,
        *,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        continuous_actions: bool = True,
        max_cycles: int = 25,
        scripted: Mapping[str, str | ScriptedPolicy] | None = None,
        compile: bool = False,
    ) -> None:
        self._check_sizes(num_envs, max_cycles, dtype)
        self.scenario = scenario
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.dtype = dtype
        self.continuous_actions = bool(continuous_actions)
        self.max_cycles = max_cycles
        self.action_dim = NUM_MOVE_ACTIONS
        self.possible_agents = scenario.agent_names
        # Each agent's position among all agents: a dict, as ``list.index`` in the loops
        # below made building the env quadratic in the agent count.
        position = {a: i for i, a in enumerate(self.possible_agents)}
        self._setup_scripted(scripted, position)
        self._setup_physics()
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed) if seed is not None else int(torch.seed() % 2**63))
        self._setup_spaces(position)
        self._setup_state()
        # The compiled step (``compile``): built at the first step, when its inputs exist.
        self._compile = bool(compile)
        self._compiled_step = None
        # ``rollout``'s compiled graphs: (steps, policy) -> (policy, graph or None).
        self._rollout_graphs: dict[tuple[int, Any], tuple[Any, Any]] = {}
        self._runs_ok: bool | None = None  # ``_draws_in_runs``, checked at first use
        # Like mpe2's constructor, start from a valid world (all-zero positions would put
        # every entity on top of each other).
        self.reset()

    @staticmethod
    def _check_sizes(num_envs: int, max_cycles: int, dtype: torch.dtype) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1:
            raise ValueError(f"option 'max_cycles' must be an integer >= 1, got {max_cycles!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")

    def _setup_scripted(
        self,
        scripted: Mapping[str, str | ScriptedPolicy] | None,
        position: dict[str, int],
    ) -> None:
        """The learning agents, the mixture group and the scripted agents' policy groups."""
        scenario = self.scenario
        scripted = (
            scenario.default_scripted() if scripted is None else check_scripted_option(scripted)
        )
        unknown = sorted(set(scripted) - set(self.possible_agents))
        if unknown:
            raise ValueError(
                f"option 'scripted' names unknown agents {unknown}; agents are {self.possible_agents}"
            )
        self.agents = [a for a in self.possible_agents if a not in scripted]
        if not self.agents:
            raise ValueError("option 'scripted' leaves no learning agent; at least one must learn")
        # Agents on the scenario's hidden-type mixture form one group of their own.
        self.mixture = scenario.mixture()
        mixed = [n for n, spec in scripted.items() if isinstance(spec, str) and spec == MIXTURE]
        if mixed and self.mixture is None:
            resolve_scripted_policy(mixed[0], MIXTURE)  # raises the explanatory error
        mixed_set = set(mixed)
        self._mix_index = torch.tensor(
            [position[a] for a in self.possible_agents if a in mixed_set],
            dtype=torch.long,
            device=self.device,
        )
        self._mix_policies = (
            [SCRIPTED_POLICIES[p] for p in self.mixture.pool] if mixed and self.mixture else []
        )
        if not mixed:
            self.mixture = None
        # Group scripted agents by policy so each policy runs once per step over its agents.
        groups: dict[int, tuple[ScriptedPolicy, list[int]]] = {}
        for name, spec in scripted.items():
            if name in mixed:
                continue
            policy = resolve_scripted_policy(name, spec)
            groups.setdefault(id(policy), (policy, []))[1].append(position[name])
        self.scripted = {name: scripted[name] for name in self.possible_agents if name in scripted}
        self._script_groups = [
            (policy, torch.tensor(idx, device=self.device)) for policy, idx in groups.values()
        ]
        self.learn_index = torch.tensor([position[a] for a in self.agents], device=self.device)
        self._all_learn = len(self.agents) == scenario.num_agents

    def _setup_physics(self) -> None:
        scenario, dtype = self.scenario, self.dtype
        n = scenario.num_agents
        self.physics = MPEPhysics(scenario.entities, device=self.device, dtype=dtype)
        agent_specs = scenario.entities[:n]
        self.accel = torch.tensor(
            [s.accel if s.accel is not None else DEFAULT_ACCEL for s in agent_specs],
            device=self.device,
            dtype=dtype,
        )[:, None]  # [n, 1]
        self.teams = torch.tensor(scenario.teams, device=self.device)
        self._directions = discrete_directions(self.device, dtype)
        self._landmark_pad = scenario.num_landmarks

    def _setup_spaces(self, position: dict[str, int]) -> None:
        """Observation and action widths and spaces."""
        scenario, dtype = self.scenario, self.dtype
        # Observation widths of every agent, from one probe world.
        probe = scenario.observations(
            torch.zeros((1, len(scenario.entities), 2), device=self.device, dtype=dtype),
            torch.zeros((1, len(scenario.entities), 2), device=self.device, dtype=dtype),
        )
        widths = [g.shape[-1] for g in probe for _ in range(g.shape[1])]
        self.all_obs_dims = tuple(widths)
        self.obs_dims = tuple(widths[position[a]] for a in self.agents)
        self.state_dim = sum(widths)
        self._all_obs_dim = max(widths)
        inf = np.float32(np.inf)
        self.observation_spaces = {
            a: spaces.Box(-inf, inf, shape=(d,), dtype=np.float32)
            for a, d in zip(self.agents, self.obs_dims, strict=True)
        }
        if self.continuous_actions:
            self.action_spaces = {
                a: spaces.Box(0.0, 1.0, shape=(NUM_MOVE_ACTIONS,), dtype=np.float32)
                for a in self.agents
            }
        else:
            self.action_spaces = {a: spaces.Discrete(NUM_MOVE_ACTIONS) for a in self.agents}
        self.state_space = spaces.Box(-inf, inf, shape=(self.state_dim,), dtype=np.float32)

    def _setup_state(self) -> None:
        """The batched world's tensors (filled by the first reset)."""
        dtype = self.dtype
        e, k = self.num_envs, len(self.scenario.entities)
        self.pos = torch.zeros((e, k, 2), device=self.device, dtype=dtype)
        self.vel = torch.zeros_like(self.pos)
        self.t = torch.zeros(e, dtype=torch.long, device=self.device)
        #: ``[E, k]`` hidden type (index into ``mixture.pool``) of each mixture agent.
        self.hidden_type = torch.zeros(
            (e, self._mix_index.numel()), dtype=torch.long, device=self.device
        )
        # Camera range at each env's reset, for rendering as mpe2 does.
        self.cam_range0 = torch.ones(e, device=self.device, dtype=dtype)
        self._final_pos, self._final_cam = self.pos, self.cam_range0
        # MPE observations are linear in (pos, vel): one matmul instead of many gathers.
        self._obs_maps = (
            self._linear_observation_map() if self.scenario.linear_observations else None
        )

    # ------------------------------------------------------------------ state
    def _observe_direct(
        self, pos: torch.Tensor, vel: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(obs [E, N, D], state [E, S])`` straight from the scenario's definition."""
        groups = self.scenario.observations(pos, vel)
        e = pos.shape[0]
        state = torch.cat([g.reshape(e, -1) for g in groups], dim=1)  # [E, S]
        width = self._all_obs_dim
        padded = [g if g.shape[-1] == width else F.pad(g, (0, width - g.shape[-1])) for g in groups]
        obs = padded[0] if len(padded) == 1 else torch.cat(padded, dim=1)  # [E, n, D_all]
        if not self._all_learn:
            obs = obs[:, self.learn_index, : self.obs_dim]
        return obs, state

    def _linear_observation_map(self) -> tuple[torch.Tensor, ...]:
        """Matrices ``W`` with ``obs = pos @ W_p + vel @ W_v`` (same for state).

        Derived by evaluating the scenario's own ``observations`` on unit worlds, so the
        fast path cannot drift from the readable definition; checked on random worlds.
        """
        k2 = 2 * len(self.scenario.entities)
        kw: dict[str, Any] = {"device": self.device, "dtype": self.dtype}
        basis = torch.eye(2 * k2, **kw).reshape(2 * k2, 2, k2 // 2, 2)
        obs, state = self._observe_direct(basis[:, 0], basis[:, 1])
        zero_obs, zero_state = self._observe_direct(
            torch.zeros((1, k2 // 2, 2), **kw), torch.zeros((1, k2 // 2, 2), **kw)
        )
        if zero_obs.abs().max() > 0 or zero_state.abs().max() > 0:
            raise RuntimeError(f"{self.scenario.name}: linear_observations needs obs(0) == 0")
        w_obs, w_state = obs.reshape(2 * k2, -1), state
        maps = (w_obs[:k2], w_obs[k2:], w_state[:k2], w_state[k2:])
        gen = torch.Generator(device=self.device).manual_seed(0)
        pos = torch.randn((4, k2 // 2, 2), generator=gen, **kw)
        vel = torch.randn((4, k2 // 2, 2), generator=gen, **kw)
        want_obs, want_state = self._observe_direct(pos, vel)
        got_obs, got_state = self._observe_linear(pos, vel, maps)
        if not (
            torch.allclose(got_obs, want_obs, atol=1e-5)
            and torch.allclose(got_state, want_state, atol=1e-5)
        ):
            raise RuntimeError(
                f"{self.scenario.name} declares linear_observations but its observations are not linear"
            )
        return maps

    def _observe_linear(self, pos, vel, maps) -> tuple[torch.Tensor, torch.Tensor]:
        e = pos.shape[0]
        p, v = pos.reshape(e, -1), vel.reshape(e, -1)
        w_op, w_ov, w_sp, w_sv = maps
        obs = torch.addmm(p @ w_op, v, w_ov).reshape(e, self.num_agents, self.obs_dim)
        state = torch.addmm(p @ w_sp, v, w_sv)
        return obs, state

    def _observe(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._finite_observations(*self._observe_of(self.pos, self.vel))

    def _observe_of(self, pos, vel) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations of a world, by the linear map where the scenario has one."""
        if self._obs_maps is None:
            return self._observe_direct(pos, vel)
        return self._observe_linear(pos, vel, self._obs_maps)

    def _finite_observations(self, obs, state) -> tuple[torch.Tensor, torch.Tensor]:
        # The matmul spreads one non-finite input (0 * NaN = NaN) over its whole env, so a
        # NaN world (e.g. after coincident entities, see ``MPEPhysics.contact_forces``)
        # shows as a non-finite state; the definition keeps each NaN where mpe2 has it.
        if self._obs_maps is not None and not math.isfinite(state.sum()):
            bad = (~torch.isfinite(state).all(dim=1)).nonzero().squeeze(1)  # [B]
            obs[bad], state[bad] = self._observe_direct(self.pos[bad], self.vel[bad])
        return obs, state

    def _fresh_positions(self) -> torch.Tensor:
        return self.scenario.reset_positions(self.num_envs, self.generator, self.device, self.dtype)

    def reset(self, seed: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if seed is not None:
            self.generator.manual_seed(int(seed))
        self.pos = self._fresh_positions()
        self.vel = torch.zeros_like(self.pos)
        self.t = torch.zeros_like(self.t)
        self._redraw_types(torch.ones_like(self.t, dtype=torch.bool), switch=False)
        self.cam_range0 = self.pos.abs().amax(dim=(1, 2))
        self._final_pos, self._final_cam = self.pos, self.cam_range0
        self._obs, self._state = self._observe()
        return self._obs, self._state

    def set_world(
        self, pos: torch.Tensor, vel: torch.Tensor, steps: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Place every env in a given state (``pos, vel [E, K, 2]``), e.g. copied from mpe2."""
        want = tuple(self.pos.shape)
        for name, value in (("pos", pos), ("vel", vel)):
            if tuple(value.shape) != want:
                raise ValueError(f"{name} must have shape {list(want)}, got {list(value.shape)}")
        self.pos = torch.as_tensor(pos, device=self.device, dtype=self.dtype).clone()
        self.vel = torch.as_tensor(vel, device=self.device, dtype=self.dtype).clone()
        self.t = (
            torch.zeros_like(self.t) if steps is None else torch.as_tensor(steps).to(self.t).clone()
        )
        self.cam_range0 = self.pos.abs().amax(dim=(1, 2))
        self._final_pos, self._final_cam = self.pos, self.cam_range0
        self._obs, self._state = self._observe()
        return self._obs, self._state

    def current(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._obs, self._state

    def get_state(self) -> dict[str, Any]:
        return {
            "pos": self.pos.clone(),
            "vel": self.vel.clone(),
            "t": self.t.clone(),
            "cam_range0": self.cam_range0.clone(),
            "generator": self.generator.get_state(),
            "hidden_type": self.hidden_type.clone(),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.set_world(state["pos"], state["vel"], state["t"])
        self.cam_range0 = state["cam_range0"].to(self.cam_range0).clone()
        self.generator.set_state(state["generator"])
        if "hidden_type" in state:
            self.hidden_type = state["hidden_type"].to(self.hidden_type).clone()

    def learner_teams(self) -> list[str]:
        names = self.scenario.team_names
        return [names[self.scenario.teams[i]] for i in self.learn_index.tolist()]

    def learner_contacts(self, threshold: float = 1e-3) -> torch.Tensor:
        """``[E, N]`` bool: each learner is touching another entity now, i.e. the contact
        force on it at the current positions exceeds ``threshold`` (MPE's softplus force is
        never exactly 0; it is below 1e-5 a hundredth of a unit apart). The next step's
        velocity change of such a learner includes a contact force, the stiff, nearly
        discontinuous part of MPE's dynamics; analysis splits model errors by it."""
        force = self.physics.contact_forces(self.pos)  # [E, K, 2]
        return force[:, self.learn_index].norm(dim=-1) > threshold

    # ------------------------------------------------------------ hidden types
    def info_spec(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        if self.mixture is None:
            return {}
        return {self.mixture.info_key: ((self._mix_index.numel(),), torch.long)}

    def state_obs_index(self) -> torch.Tensor | None:
        # Matched column by column on the linear observation maps (the scenario's own
        # definition): an observation entry is the state column with the same map.
        if self._obs_maps is None:
            return None
        w_op, w_ov, w_sp, w_sv = self._obs_maps
        w_obs = torch.cat((w_op, w_ov))  # [4K, N*D]
        w_state = torch.cat((w_sp, w_sv))  # [4K, S]
        index = torch.full((w_obs.shape[1],), -1, dtype=torch.long)
        for j in range(w_obs.shape[1]):
            col = w_obs[:, j : j + 1]
            if not bool(col.any()):
                continue  # padding (or an entry that is always 0)
            hits = (w_state == col).all(0).nonzero()
            if hits.numel() == 0:
                return None
            index[j] = int(hits[0])
        return index.view(self.num_agents, self.obs_dim)

    def world_from_state(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Positions and velocities ``[B, K, 2]`` of the world a global state ``[B, S]``
        describes, read back by least squares on the linear observation map (exact where
        the state observes every position, as in both MPE scenarios here; unobserved
        velocities, e.g. of landmarks, come back 0). None without a linear map."""
        if self._obs_maps is None:
            return None
        if not hasattr(self, "_state_inverse"):
            _, _, w_sp, w_sv = self._obs_maps
            w = torch.cat((w_sp, w_sv)).double()  # [4K, S]
            self._state_inverse = torch.linalg.pinv(w).to(self.dtype)  # [S, 4K]
        k = len(self.scenario.entities)
        x = state.to(self._state_inverse.dtype) @ self._state_inverse  # [B, 4K]
        b = x.shape[0]
        return x[:, : 2 * k].reshape(b, k, 2), x[:, 2 * k :].reshape(b, k, 2)

    def state_from_obs(self):
        """``obs [B, N, D] -> state [B, S]``: the world that best explains the learners'
        observations (least squares on the linear observation map), observed as the
        global state. Observations that disagree (each agent's own prediction of where
        the others are) are reconciled into one world. Checked on random worlds; None
        where the learners' observations do not determine the state (or no linear map)."""
        if self._obs_maps is None:
            return None
        w_op, w_ov, w_sp, w_sv = self._obs_maps
        w_obs = torch.cat((w_op, w_ov)).double()  # [4K, N*D]: world -> observations
        w_state = torch.cat((w_sp, w_sv)).double()  # [4K, S]: world -> state
        read = (torch.linalg.pinv(w_obs) @ w_state).to(self.dtype)  # [N*D, S]

        def assemble(obs: torch.Tensor) -> torch.Tensor:
            return obs.flatten(1).to(read.dtype) @ read

        k = len(self.scenario.entities)
        gen = torch.Generator(device=self.device).manual_seed(2)
        kw: dict[str, Any] = {"device": self.device, "dtype": self.dtype, "generator": gen}
        pos, vel = torch.rand((256, k, 2), **kw) * 2 - 1, torch.randn((256, k, 2), **kw)
        obs, state = self._observe_direct(pos, vel)
        return assemble if torch.allclose(assemble(obs), state, atol=1e-4) else None

    def opponent_motion(self):
        """The scripted agents' velocities ``[B, K, 2]`` in the world a state ``[B, S]``
        describes (``world_from_state``); None without a linear map or a scripted agent."""
        if self._obs_maps is None or not self.scripted:
            return None
        index = torch.tensor(
            [i for i, name in enumerate(self.possible_agents) if name in self.scripted],
            device=self.device,
        )  # [K]: the agents come first among the entities, in possible_agents' order
        read = self.world_from_state

        def motion(state: torch.Tensor) -> torch.Tensor:
            world = read(state)
            assert world is not None  # a linear map (checked above)
            return world[1][:, index]  # [B, K, 2]

        return motion

    def reward_rule(self):
        """The scenario's reward of the world a reached state describes
        (``world_from_state``, then ``scenario.rewards``), checked against the scenario on
        random worlds; None where that read-back does not give the scenario's rewards."""
        if self._obs_maps is None:
            return None
        scenario, learn, read = self.scenario, self.learn_index, self.world_from_state

        def rule(next_state: torch.Tensor) -> torch.Tensor:
            world = read(next_state)
            assert world is not None  # the linear map exists (checked above)
            pos, vel = world
            return scenario.rewards(pos, vel)[:, learn].to(next_state.dtype)

        k = len(self.scenario.entities)
        gen = torch.Generator(device=self.device).manual_seed(1)
        kw: dict[str, Any] = {"device": self.device, "dtype": self.dtype, "generator": gen}
        pos, vel = torch.rand((256, k, 2), **kw) * 2 - 1, torch.randn((256, k, 2), **kw)
        _, state = self._observe_direct(pos, vel)
        want = self.scenario.rewards(pos, vel)[:, learn]
        return rule if torch.allclose(rule(state), want, atol=1e-4) else None

    def hidden_pools(self) -> dict[str, tuple[str, ...]]:
        return {} if self.mixture is None else {self.mixture.info_key: self.mixture.pool}

    def current_info(self) -> dict[str, torch.Tensor]:
        # ``step`` reports the type it starts from; redraws and switches happen after it.
        return {} if self.mixture is None else {self.mixture.info_key: self.hidden_type.clone()}

    def _redraw_types(self, new_episode: torch.Tensor, switch: bool) -> None:
        """Draw the hidden type of envs starting an episode, and (``switch``) switch the
        type of envs whose step count reached a multiple of ``mixture.switch``."""
        if self.mixture is None:
            return
        fresh, shift = self._type_draws(switch)
        self.hidden_type = self._next_types(self.hidden_type, self.t, new_episode, fresh, shift)

    def _type_draws(self, switch: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``_redraw_types``'s draws ``[E, k]``: a fresh type, and (``switch``, with
        switching on) the shift of a switch."""
        assert self.mixture is not None
        e, k, p = self.num_envs, self._mix_index.numel(), len(self.mixture.pool)
        # Both draws happen every time, whatever the masks, so the env's random stream
        # does not depend on which envs needed one.
        fresh = torch.randint(0, p, (e, k), generator=self.generator, device=self.device)
        if not (switch and self.mixture.switch):
            return fresh, None
        shift = torch.randint(1, max(p, 2), (e, k), generator=self.generator, device=self.device)
        return fresh, shift

    def _next_types(
        self,
        kind: torch.Tensor,
        t: torch.Tensor,
        new_episode: torch.Tensor,
        fresh: torch.Tensor,
        shift: torch.Tensor | None,
    ) -> torch.Tensor:
        """The hidden types ``[E, k]`` after ``_type_draws``' draws, from the types
        ``kind`` and the step counts ``t [E]`` (after any reset): pure tensor code."""
        assert self.mixture is not None
        if shift is not None:
            p = len(self.mixture.pool)
            due = (t % self.mixture.switch == 0) & (t > 0) & ~new_episode  # [E]
            kind = torch.where(due[:, None], (kind + shift) % p, kind)
        return torch.where(new_episode[:, None], fresh, kind)

    def _mixture_actions(self) -> torch.Tensor:
        """Actions of the mixture agents, each from its env's hidden type."""
        ctx = ScriptContext(
            self._mix_index, self.pos, self.vel, self.teams, self.continuous_actions, self.generator
        )
        # Every type's action for every env ([P, E, k, ...]); then each env's own type.
        acts = torch.stack([policy(ctx) for policy in self._mix_policies])
        return self._pick_types(acts, self.hidden_type)

    def _pick_types(self, acts: torch.Tensor, hidden_type: torch.Tensor) -> torch.Tensor:
        """Each env's own type's actions, from every type's ``acts [P, E, k, ...]`` and the
        types ``hidden_type [E, k]``."""
        kind = hidden_type[None]  # [1, E, k]
        if self.continuous_actions:
            kind = kind[..., None].expand(1, *acts.shape[1:])
        return torch.gather(acts, 0, kind).squeeze(0)

    # ------------------------------------------------------------------- step
    def _directions_of(self, actions: torch.Tensor) -> torch.Tensor:
        """Unit-accel control ``[E, k, 2]`` from actions in this env's action format."""
        if self.continuous_actions:
            return continuous_to_direction(actions)
        return self._directions[actions]

    def _advance(self, pos, vel, t, actions, scripted, exact: bool = True, observe=None):
        """The deterministic part of a step: the learners' ``actions`` and the scripted
        agents' controls (``_scripted_control``) -> the next world, the learners'
        rewards, the step counter, truncation and the observations (before the
        non-finite guard). ``exact=False`` (the compiled step): pure tensor code without
        the physics' non-finite branch. ``observe``: ``(pos, vel) -> (obs, state)`` in
        place of ``_observe_of``."""
        control = self._directions_of(actions)  # [E, N, 2]
        if scripted is not None:
            full = scripted.clone()
            full[:, self.learn_index] = control
            control = full
        force = control * self.accel  # [E, n, 2]
        if self._landmark_pad:
            force = F.pad(force, (0, 0, 0, self._landmark_pad))  # landmarks get no control
        pos, vel = self.physics.step(pos, vel, force, exact_nonfinite=exact)
        reward = self.scenario.rewards(pos, vel)
        if not self._all_learn:
            reward = reward[:, self.learn_index]
        t = t + 1
        truncated = t >= self.max_cycles
        obs, state = (observe or self._observe_of)(pos, vel)
        return pos, vel, reward, t, truncated, obs, state

    def _scripted_actions(self) -> tuple[torch.Tensor, ...]:
        """The scripted agents' actions this step, in the action format, one tensor per
        policy group (``_script_groups``, then the mixture agents). Eager: scripted
        policies draw from the env's generator and may be any callable."""
        if self._all_learn:
            return ()
        out = []
        for policy, idx in self._script_groups:
            ctx = ScriptContext(
                idx, self.pos, self.vel, self.teams, self.continuous_actions, self.generator
            )
            out.append(policy(ctx))
        if self.mixture is not None:
            out.append(self._mixture_actions())
        return tuple(out)

    def _scripted_control(
        self, scripted: tuple[torch.Tensor, ...], like: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """``[E, n, 2]``: the ``scripted`` actions' unit controls in their agents' rows (the
        learners' rows zero), or None when every agent learns. ``like``: a tensor of the
        positions' dtype and device (default ``self.pos``; a traced graph's own input)."""
        if self._all_learn:
            return None
        like = self.pos if like is None else like
        full = like.new_zeros((self.num_envs, len(self.possible_agents), 2))
        groups = [idx for _, idx in self._script_groups]
        if self.mixture is not None:
            groups.append(self._mix_index)
        for idx, actions in zip(groups, scripted, strict=True):
            full[:, idx] = self._directions_of(actions)
        return full

    def _checked_actions(
        self, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Graph code for eager's action value checks: ``(actions clipped into range, NaN
        flag, out-of-range flag)``, the flags 0-d bool tensors."""
        if self.continuous_actions:
            low, high = self._cached_bounds()
            nan = torch.isnan(actions).any()
            out_of_range = ((actions < low) | (actions > high)).any()
            # As eager (``stack_actions``): clipping leaves in-range actions unchanged.
            actions = torch.maximum(torch.minimum(actions, high), low)
        else:
            nan = torch.zeros((), dtype=torch.bool, device=actions.device)
            out_of_range = ((actions < 0) | (actions >= self.action_dim)).any()
            # Kept in range for the graph's indexing; a flagged step raises anyway.
            actions = actions.clamp(0, self.action_dim - 1)
        return actions, nan, out_of_range

    def _fused_step(self, pos, vel, t, actions, scripted):
        """What the compiled step runs as one graph: ``actions`` from ``action_tensor``
        (format checked, values not) and the ``scripted`` actions -> ``_advance``'s
        outputs (pure tensor code, ``exact=False``) and ``flags`` ``[4]`` bool: NaN
        actions, actions out of range, a non-finite next world, any env truncated. The
        step reads the flags in one sync and acts on them eagerly."""
        actions, nan, out_of_range = self._checked_actions(actions)
        out = self._advance(pos, vel, t, actions, self._scripted_control(scripted), exact=False)
        finite = torch.isfinite(out[0]).all() & torch.isfinite(out[1]).all()
        flags = torch.stack((nan, out_of_range, ~finite, out[4].any()))
        return out, flags

    def _compile_step(self, *example: torch.Tensor) -> Any:
        """``_fused_step`` traced to one ATen graph (``make_fx``) on the first step's flat
        inputs ``(pos, vel, t, actions, *scripted)`` and compiled by TorchInductor; the
        compiled function returns ``(*_advance's outputs, flags)``. Going past
        ``torch.compile``'s frame evaluation and guards halves a step's overhead at
        training sizes. The step's shapes never change, so its graph is specialised to
        them (as ``dynamic=False`` would be); the env's constants (masses, maps, bounds)
        are baked in, as they are fixed at construction."""
        from torch.fx.experimental.proxy_tensor import make_fx

        def flat(pos, vel, t, actions, *scripted):
            out, flags = self._fused_step(pos, vel, t, actions, scripted)
            return (*out, flags)

        with tracing_step():
            graph = make_fx(flat)(*example)
        return torch._inductor.compile(graph, list(example))

    def step(self, actions: torch.Tensor | Mapping[str, Any]) -> VecStep:
        info = {} if self.mixture is None else {self.mixture.info_key: self.hidden_type}
        if self._compile:
            a = self.action_tensor(actions)
            # The scripted draws come before the graph that checks the actions; a refused
            # step puts the generator back, so that, as eager, it changes nothing.
            drawn_from = None if self._all_learn else self.generator.get_state()
            scripted = self._scripted_actions()
            # The graph is specialised to contiguous inputs (a no-op when they are).
            inputs = tuple(x.contiguous() for x in (self.pos, self.vel, self.t, a, *scripted))
            if self._compiled_step is None:
                self._compiled_step = self._compile_step(*inputs)
            *out, flags = self._compiled_step(*inputs)
            nan, out_of_range, non_finite, _ = flags.tolist()
            if nan or (out_of_range and not self.continuous_actions):
                if drawn_from is not None:
                    self.generator.set_state(drawn_from)
                if nan:
                    self.raise_nan_actions()
                self.raise_action_range(a)
            if out_of_range:
                self.warn_clipped_actions()
            # A world with a non-finite value takes the eager step, whose physics confines
            # NaN pairs as mpe2 does (rare: coincident entities).
            if non_finite:
                a = self.stack_actions(a)
                out = self._advance(self.pos, self.vel, self.t, a, self._scripted_control(scripted))
        else:
            a = self.stack_actions(actions)
            control = self._scripted_control(self._scripted_actions())
            out = self._advance(self.pos, self.vel, self.t, a, control)
        self.pos, self.vel, reward, self.t, truncated, final_obs, final_state = out
        final_obs, final_state = self._finite_observations(final_obs, final_state)
        terminated = torch.zeros_like(truncated)
        obs, state = final_obs, final_state
        # Kept (by reference, no copy) so the state a step reached can be drawn after a reset.
        self._final_pos, self._final_cam = self.pos, self.cam_range0
        if bool(truncated.any()):
            done = truncated[:, None, None]
            self.pos = torch.where(done, self._fresh_positions(), self.pos)
            self.vel = torch.where(done, torch.zeros_like(self.vel), self.vel)
            self.t = torch.where(truncated, torch.zeros_like(self.t), self.t)
            self.cam_range0 = torch.where(
                truncated, self.pos.abs().amax(dim=(1, 2)), self.cam_range0
            )
            obs, state = self._observe()
        self._redraw_types(truncated, switch=True)
        self._obs, self._state = obs, state
        return VecStep(obs, state, reward, terminated, truncated, final_obs, final_state, info)

    # ---------------------------------------------------------------- rollout
    def rollout(
        self,
        actions: torch.Tensor | None = None,
        *,
        policy: Callable[[torch.Tensor], torch.Tensor] | None = None,
        steps: int | None = None,
        unroll: int = 10,
    ) -> Rollout:
        """``K`` env steps in one call, stacked (``Rollout``, entries ``[K, E, ...]``), from
        ``actions [K, E, N, ...]`` or ``policy`` (``obs [E, N, D] -> actions``) with
        ``steps=K``; the env ends where K calls of ``step`` leave it, its random stream
        included. With ``compile=True``, compiled graphs of ``unroll`` steps; else a loop
        of ``step``. Every detail: ``mpe_rollout.rollout``."""
        return mpe_rollout.rollout(self, actions, policy=policy, steps=steps, unroll=unroll)

    # ------------------------------------------------------------- rendering
    def render(self, index: int = 0, final: bool = False) -> np.ndarray:
        """RGB frame of env ``index``; ``final=True`` draws the state the last step reached
        (before an automatic reset) instead of the current one."""
        if not 0 <= index < self.num_envs:
            raise IndexError(f"env index must be in [0, {self.num_envs - 1}], got {index}")
        pos, cam = (self._final_pos, self._final_cam) if final else (self.pos, self.cam_range0)
        ents = self.scenario.entities
        return render_world(
            pos[index].detach().cpu().double().numpy(),
            sizes=[e.size for e in ents],
            colors=[e.color for e in ents],
            original_cam_range=float(cam[index]),
        )

    def __repr__(self) -> str:
        kind = "continuous" if self.continuous_actions else "discrete"
        return (
            f"MPEVecEnv({self.scenario.name}, num_envs={self.num_envs}, agents={self.agents}, "
            f"scripted={ {k: getattr(v, '__name__', v) for k, v in self.scripted.items()} }, "
            f"{kind}, dtype={self.dtype}, device={self.device})"
        )
