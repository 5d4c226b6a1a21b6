"""Teams that learn with different algorithms in one run (MIRA predators against a MASAC
prey, for instance).

``Teams`` is an ``Algorithm`` made of one member algorithm per team. Each member is built
for the env as its own agents see it (``team_spec``: their observations, actions and
rewards; the global state stays whole, as a centralised critic sees it) and treats the
other teams as part of the environment, as independent learners in a competitive game
do. The runner drives ``Teams`` like any algorithm: ``act`` stitches the members' actions
back into agent order, ``update`` hands each member its own slice of the batch.

Metric keys: the first team's are unchanged (``losses/critic``), so reports read a
competitive run like any other; every other team's get its name in front
(``prey/losses/critic``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, ClassVar, Self, cast

import torch
from torch import nn

from mira_marl.algos.base import Algorithm, Capabilities, EnvSpec
from mira_marl.core.buffers import Batch
from mira_marl.core.nn import PARAMS_MARKER


def team_spec(spec: EnvSpec, index: Sequence[int]) -> EnvSpec:
    """The env as the agents at ``index`` see it (the state stays the whole global state)."""
    idx = list(index)
    return replace(
        spec,
        agents=tuple(spec.agents[i] for i in idx),
        obs_dims=tuple(spec.obs_dims[i] for i in idx),
        action_low=None if spec.action_low is None else spec.action_low[idx],
        action_high=None if spec.action_high is None else spec.action_high[idx],
        state_obs_index=None if spec.state_obs_index is None else spec.state_obs_index[idx],
        reward_rule=None
        if spec.reward_rule is None
        else (lambda next_state, rule=spec.reward_rule: rule(next_state)[:, idx]),
        state_from_obs=None,  # one team's observations do not determine the state
    )


class Teams(Algorithm):
    """One member algorithm per team; see the module docstring.

    Seed-batched (``seeds`` = S > 0): every member is built with the same ``seeds`` and
    takes ``[S, ...]`` inputs; a seed's members draw from that seed's generator, one after
    the other, so a seed's run does not depend on the seeds beside it."""

    name = "teams"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=True, seed_batch=True
    )
    config_cls = type(None)

    def __init__(
        self,
        spec: EnvSpec,
        members: Sequence[tuple[str, Sequence[int], Algorithm]],
        seeds: int = 0,
    ) -> None:
        nn.Module.__init__(self)  # the members validated their own configs
        self.spec, self.cfg = spec, None
        self.seeds = seeds
        self._seed_generators = None
        for team, _, algo in members:
            if algo.seeds != seeds:
                raise ValueError(
                    f"team {team!r}: its {algo.name} holds {algo.seeds} seeds, the teams {seeds}"
                )
        covered = sorted(i for _, idx, _ in members for i in idx)
        if covered != list(range(spec.num_agents)):
            raise ValueError(
                f"teams must cover every learning agent exactly once; got agent indices {covered} "
                f"for {spec.num_agents} agents"
            )
        for team, _, algo in members:
            if not algo.capabilities.off_policy:
                raise ValueError(
                    f"team {team!r}: {algo.name} is on-policy; teams with their own algorithm "
                    "must all learn off-policy from the shared replay"
                )
        self.team_names = [t for t, _, _ in members]
        self.members = nn.ModuleList([a for _, _, a in members])
        for k, (_, idx, _) in enumerate(members):
            self.register_buffer(f"_index{k}", torch.as_tensor(list(idx)), persistent=False)
        # The runner samples one batch for everyone: the largest any member asks for (a
        # member that wants fewer takes a prefix, itself a uniform sample).
        self.batch_size = max(a.batch_size for a in self.algos)

    # ----------------------------------------------------------------- layout
    @property
    def algos(self) -> list[Algorithm]:
        """The member algorithms in team order (``members`` holds them as modules)."""
        return cast("list[Algorithm]", list(self.members))

    def _index(self, k: int) -> torch.Tensor:
        return getattr(self, f"_index{k}")

    def _prefix(self, k: int) -> str:
        """Key prefix of member ``k``'s replay extras and metrics (none for the first)."""
        return "" if k == 0 else f"{self.team_names[k]}/"

    @property
    def window_back(self) -> int:
        return max(a.window_back for a in self.algos)

    @property
    def window_length(self) -> int:
        # The runner samples windows of window_back + window_length steps with the
        # transition at step window_back; member k's own span (its window_back steps
        # before the transition, its window_length from it) is cut out of them.
        return max(a.window_length for a in self.algos)

    @property
    def _row_dim(self) -> int:
        """The dimension of a batch's rows: 0, or 1 behind the seeds (``[S, B, ...]``)."""
        return 1 if self.seeds else 0

    def _member_batch(
        self, k: int, batch: Batch, env_keys: set[str], rows: int | None = None
    ) -> Batch:
        """Member ``k``'s agents' slice of ``batch`` (its first ``rows``, by default its
        batch size): its own extras (unprefixed) and the env's info entries; the global
        state whole."""
        idx = self._index(k)
        b = self.algos[k].batch_size if rows is None else rows
        pre = self._prefix(k)
        own = {
            key[len(pre) :]: v
            for key, v in batch.extra.items()
            if key not in env_keys and (key.startswith(pre) if pre else "/" not in key)
        }
        env = {key: v for key, v in batch.extra.items() if key in env_keys}
        agent_dim = batch.reward.dim() - 1  # [(S,) B, N] or [(S,) B, H, N]

        def head(v: torch.Tensor) -> torch.Tensor:  # the first b rows
            return v.narrow(self._row_dim, 0, b)

        return Batch(
            obs=head(batch.obs.index_select(agent_dim, idx)),
            state=head(batch.state),
            action=head(batch.action.index_select(agent_dim, idx)),
            reward=head(batch.reward.index_select(agent_dim, idx)),
            next_obs=head(batch.next_obs.index_select(agent_dim, idx)),
            next_state=head(batch.next_state),
            terminated=head(batch.terminated),
            truncated=head(batch.truncated),
            valid=None if batch.valid is None else head(batch.valid),
            extra={key: head(v) for key, v in {**env, **own}.items()},
        )

    def _env_keys(self) -> set[str]:
        return set(self.spec.hidden_pools)

    def _member_windows(self, k: int, windows: Batch, env_keys: set[str]) -> Batch:
        member = self.algos[k]
        start = self.window_back - member.window_back
        span = member.window_back + member.window_length
        time_dim = self._row_dim + 1  # windows are [(S,) B, L, ...]
        cut = windows.map(lambda v: v.narrow(time_dim, start, span))
        return self._member_batch(k, cut, env_keys)

    # -------------------------------------------------------------- interface
    def replay_extras(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        return {
            self._prefix(k) + name: spec
            for k, a in enumerate(self.algos)
            for name, spec in a.replay_extras().items()
        }

    def act_extras(self) -> dict[str, torch.Tensor]:
        return {
            self._prefix(k) + name: v
            for k, a in enumerate(self.algos)
            for name, v in a.act_extras().items()
        }

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        agent_dim = obs.dim() - 2  # obs [(S,) E, N, D]
        parts = [
            a.act(obs.index_select(agent_dim, self._index(k)), state, deterministic=deterministic)
            for k, a in enumerate(self.algos)
        ]  # each [(S,) E, n_k(, A)]
        lead, tail = parts[0].shape[:agent_dim], parts[0].shape[agent_dim + 1 :]
        out = parts[0].new_empty((*lead, self.spec.num_agents, *tail))
        for k, part in enumerate(parts):
            out.index_copy_(agent_dim, self._index(k), part)  # back into agent order
        return out

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        env_keys = self._env_keys()
        metrics: dict[str, torch.Tensor] = {}
        markers: list[torch.Tensor | None] = []
        for k, member in enumerate(self.algos):
            if member.window_length:
                assert windows is not None, "a member needs replay windows"
                w = self._member_windows(k, windows, env_keys)
                out = member.update(w.step(member.window_back, lead=self._row_dim + 1), w)
            else:
                out = member.update(self._member_batch(k, batch, env_keys))
            # A member's parameter check covers its own parameters only.
            markers.append(out.pop(PARAMS_MARKER, None))
            metrics.update({self._prefix(k) + key: v for key, v in out.items()})
        if all(m is not None for m in markers):
            # Every member checked its own: together they check all of ours (NaN if any
            # is). Otherwise the loop checks every parameter itself.
            metrics[PARAMS_MARKER] = torch.stack(cast("list[torch.Tensor]", markers)).sum(0)
        return metrics

    def _requests(self) -> dict[int, tuple[int, int, int]]:
        """The members' diagnostics requests now (each reads its member's own counters,
        which a seed's own instance holds too once its state is copied in)."""
        return {
            k: req for k, a in enumerate(self.algos) if (req := a.diagnostics_request()) is not None
        }

    def diagnostics_request(self) -> tuple[int, int, int] | None:
        pending = self._requests()
        if not pending:
            return None
        count = max(c for c, _, _ in pending.values())
        back = max(b for _, b, _ in pending.values())
        length = max(back - b + n for _, b, n in pending.values())
        return count, back, length

    def diagnose(self, windows: Batch) -> dict[str, torch.Tensor]:
        env_keys = self._env_keys()
        pending = self._requests()
        back = max(b for _, b, _ in pending.values())
        metrics: dict[str, torch.Tensor] = {}
        for k, (count, b, n) in sorted(pending.items()):
            start = back - b
            # Member k's first ``count`` windows, its own span of each: [count, n, ...]
            # (the loop diagnoses on each seed's own, unstacked instance: no seed dim).
            cut = windows.map(lambda v, s=start, n=n, c=count: v[:c, s : s + n])
            out = self.algos[k].diagnose(self._member_batch(k, cut, env_keys, rows=count))
            metrics.update({self._prefix(k) + key: v for key, v in out.items()})
        return metrics

    def interval_metrics(self) -> dict[str, float]:
        return {
            self._prefix(k) + key: v
            for k, a in enumerate(self.algos)
            for key, v in a.interval_metrics().items()
        }

    def reset_episodes(self, done: torch.Tensor) -> None:
        for a in self.algos:
            a.reset_episodes(done)

    def act_state(self) -> list[Any]:
        return [a.act_state() for a in self.algos]

    def load_act_state(self, state: list[Any] | None) -> None:
        for a, st in zip(self.algos, state or [None] * len(self.algos), strict=True):
            a.load_act_state(st)

    # ------------------------------------------------------- seed-batched parts
    def set_seed_generators(self, generators: list[torch.Generator]) -> None:
        super().set_seed_generators(generators)
        for a in self.algos:
            a.set_seed_generators(generators)

    def seed_train_state(self, index: int, like: Self) -> dict[str, Any]:
        return {
            "teams": self.team_names,
            "members": [
                a.seed_train_state(index, own)
                for a, own in zip(self.algos, like.algos, strict=True)
            ],
        }

    def load_seed_train_states(self, states: list[dict[str, Any]]) -> None:
        if len(states) != self.seeds:
            raise ValueError(f"{self.name}: {len(states)} states for {self.seeds} seeds")
        for st in states:
            if st.get("teams") != self.team_names:
                raise ValueError(
                    f"checkpoint holds teams {st.get('teams')}, this run has {self.team_names}"
                )
        for k, a in enumerate(self.algos):
            a.load_seed_train_states([st["members"][k] for st in states])

    def hand_over_interval(self, likes: list[Self]) -> None:
        for k, a in enumerate(self.algos):
            a.hand_over_interval([like.algos[k] for like in likes])

    def take_diagnoses(self, likes: list[Self]) -> None:
        for k, a in enumerate(self.algos):
            a.take_diagnoses([like.algos[k] for like in likes])

    def train_state(self) -> dict[str, Any]:
        return {"teams": self.team_names, "members": [a.train_state() for a in self.algos]}

    def load_train_state(self, state: dict[str, Any]) -> None:
        if state.get("teams") != self.team_names:
            raise ValueError(
                f"checkpoint holds teams {state.get('teams')}, this run has {self.team_names}"
            )
        for a, st in zip(self.algos, state["members"], strict=True):
            a.load_train_state(st)
