"""The MIRA algorithm: building its parts, acting on z (Algorithm 2), the update
(Algorithm 1) and model data. The context source (``sources``) says what z is inferred
from, ``routing.route_z`` where z goes, ``world_model`` how the world model fits and
imagines."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Self

import torch

from mira_marl.algos.base import (
    Capabilities,
    EnvSpec,
    ModelDataSpec,
    check_model_data_spec,
)
from mira_marl.algos.branched import branched_rollout
from mira_marl.algos.masac import MASACConfig
from mira_marl.algos.mira.config import MIRAConfig
from mira_marl.algos.mira.layout import seed_layout
from mira_marl.algos.mira.routing import ZRoute, route_z
from mira_marl.algos.mira.sources import SOURCES, InputFn, Trajectories
from mira_marl.algos.mira.targets import DECODER_TARGETS, opponent_motion_width
from mira_marl.algos.mira.world_model import WorldModel, WorldModelPart
from mira_marl.algos.probes import k_step_errors, latent_information
from mira_marl.core.buffers import Batch
from mira_marl.core.models import TrajectoryEncoder, kl_to_standard_normal, lstm_final_state
from mira_marl.core.nn import StackedMLP, polyak_update, seedwise


@dataclass
class Posterior:
    """z of a batch's transitions from q(z | tau), each ``[N, B, Z]`` (``[S, N, B, Z]``):
    z (a sample, the embedding, or the noise control's stored z), its mean and log-variance
    (None where there is none), and KL(q || N(0, I)) summed over agents (scalar, ``[S]``)."""

    z: torch.Tensor
    mean: torch.Tensor | None
    logvar: torch.Tensor | None
    kl: torch.Tensor


@dataclass
class RoutedZ:
    """The z each consumer gets in an update (``ZRoute`` applied), ``[N, B, Z]``
    (``[S, N, B, Z]``): the critics' z_q, the Bellman target's z_next and the actors' z_pi."""

    critic: torch.Tensor
    target: torch.Tensor
    actor: torch.Tensor


class MIRA(WorldModelPart):
    name: ClassVar[str] = "mira"
    # Windows of H + 1 steps (H = 5 by default); the instance property gives the real length.
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=False, window_length=6, seed_batch=True
    )
    config_cls: ClassVar[type] = MIRAConfig

    def __init__(
        self,
        spec: EnvSpec,
        sac: MASACConfig,
        cfg: MIRAConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        self._check(spec, cfg, seeds)
        super().__init__(
            spec, sac, device=device, compile=False, latent_dim=cfg.latent_dim, seeds=seeds
        )
        self.mcfg = cfg
        self.source = SOURCES[cfg.encoder_input]
        self.layout = seed_layout(seeds)  # how the seeds' rows and groups are laid out
        if cfg.model_data:  # this instance makes model data; the runner reads its capabilities
            # A per-instance override of the class's declaration (a ClassVar to the checker).
            self.capabilities = replace(type(self).capabilities, model_data=True)  # type: ignore[misc]
        # Seed-batched (seeds S > 0, ``Algorithm.seeds``): every per-agent network holds S * N
        # groups (the dynamics S * M * N), seed outermost, and each seed's draws come from
        # its own generator (``seed_noise``, ``seed_draw``). The build order is that of
        # their initial draws from the random stream.
        dynamics, opponent, own_mask = self._build_world_model(spec, cfg, seeds)
        self._build_encoder(spec, cfg, seeds)
        reward_model = self._build_model_data(spec, cfg, seeds)
        self.world_model = WorldModel(
            spec, cfg, self.layout, self, dynamics, opponent, reward_model, own_mask
        )
        self._model_steps = 0
        self.to(device)
        self._build_optimizers()
        # The act path's latent (imagine + encode: many small kernels at training's env
        # counts, so dispatch-bound), compiled with the losses under ``compile``. Its draws
        # then come from TorchInductor's generator, not eager's, so compiled runs are not
        # eager runs bit for bit. Seed-batched runs draw from per-seed generators, which
        # the graph cannot hold: those draws break it (``fullgraph`` off).
        self._act_encode_fn = self._act_encode
        if compile:
            # Where no gradient reaches an encoder (the noise control; every reading before
            # the warm-up ends), the soft actor-critic's whole update as one graph
            # (``MASAC._compile_whole_update``); where the encoder trains, MASAC's loss
            # functions, which take z. And the act path's latent.
            self._compile_whole_update()
            self._latent_losses_fn: Any = None  # compiled at the first update that needs it
            self._critic_loss_fn = torch.compile(self._critic_loss, fullgraph=True)
            self._actor_loss_fn = torch.compile(self._actor_loss, fullgraph=True)
            self._act_encode_fn = torch.compile(self._act_encode, fullgraph=not seeds)
        # Per-env acting state, keyed by env-batch size: step in episode, age of the held
        # z, the held z, and (history inputs) the last H + 1 observations and actions.
        self._act: dict[int, dict[str, torch.Tensor]] = {}
        self._last_extras: dict[str, torch.Tensor] = {}
        self._timers = {"imagine": 0.0, "policy": 0.0}
        self._z_stats: list[torch.Tensor] = []
        self._updates = 0

    def _check(self, spec: EnvSpec, cfg: MIRAConfig, seeds: int) -> None:
        """Refuse settings this env spec or seed batch cannot run, before building."""
        cfg.validate()
        if seeds:
            reason = self.seed_batch_refusal(cfg)
            if reason is not None:
                raise ValueError(f"seeds: {reason}")
        if cfg.z_hold == 0 and spec.max_episode_steps < 1:
            raise ValueError(
                "z_hold=0 (one z per episode) needs the env's episode limit; this env spec has none"
            )
        if cfg.model_data:
            check_model_data_spec(spec, "mira.", "model_reward", cfg.model_reward, assemble=True)

    def _build_encoder(self, spec: EnvSpec, cfg: MIRAConfig, seeds: int) -> None:
        """q(z | tau) and the decoder p(target | o_i^t, z_i) (``decoder``; DECODER_TARGETS)."""
        stack, n, a, d = max(seeds, 1), spec.num_agents, spec.action_dim, spec.obs_dim
        self.encoder = TrajectoryEncoder(
            stack * n,
            d + n * a,
            cfg.encoder_hidden,
            cfg.latent_dim,
            gaussian=cfg.latent == "gaussian",
        )
        if cfg.decoder == "opponent_motion" and spec.opponent_motion is None:
            raise ValueError(
                "mira.decoder='opponent_motion' predicts scripted opponents' motion, read off "
                "the env's state (predator_prey's scripted prey); this env gives none; "
                "allowed here: none, others_action, future_obs"
            )
        width = {
            "others_action": (n - 1) * a,
            "future_obs": d,
            "opponent_motion": opponent_motion_width(spec),
        }.get(cfg.decoder, 0)
        self.decoder = (
            StackedMLP(stack * n, d + cfg.latent_dim, cfg.model_hidden, width)
            if width > 0
            else None
        )

    def _build_model_data(self, spec: EnvSpec, cfg: MIRAConfig, seeds: int) -> StackedMLP | None:
        """Model data: where each observation entry sits in the global state, to assemble
        a predicted state; returns r_i(o_i, a, o_i') per agent (``model_reward=model``)."""
        stack, n, a, d = max(seeds, 1), spec.num_agents, spec.action_dim, spec.obs_dim
        reward_model = (
            StackedMLP(stack * n, 2 * d + n * a, cfg.reward_hidden, 1)
            if cfg.model_data and cfg.model_reward == "model"
            else None
        )
        if cfg.model_data:
            index = spec.state_obs_index
            assert index is not None  # check_model_data_spec refused an env without one
            self.register_buffer("obs_index", index.clamp(min=0))  # [N, D]
            self.register_buffer("obs_mask", (index >= 0).float())  # [N, D]
        return reward_model

    def _build_optimizers(self) -> None:
        model_params = self.world_model.trained_parameters()
        if model_params:  # (none: one learning agent and no dynamics ensemble to train)
            self.world_model.opt = self.adam(model_params, self.mcfg.lr_model)
        encoder_params = list(self.encoder.parameters()) + (
            list(self.decoder.parameters()) if self.decoder is not None else []
        )
        self.encoder_opt = self.adam(encoder_params, self.mcfg.lr_encoder)

    # ------------------------------------------------------------ window layout
    @property
    def uses_history(self) -> bool:
        """z reads the real past window (the context source's ``reads_history``)."""
        return self.source.reads_history

    @property
    def max_z_age(self) -> int:
        """Oldest a held z can be when acting (in env steps)."""
        hold = self.mcfg.z_hold
        return hold - 1 if hold >= 1 else self.spec.max_episode_steps - 1

    @property
    def window_length(self) -> int:
        # From the sampled transition on: (o^t, a^t) ... (o^{t+H}, a^{t+H}) for the real
        # input and the k-step diagnostics, one more for a next-state z.
        return self.horizon + 1 + (self.mcfg.target_z == "next")

    @property
    def window_back(self) -> int:
        # Before it: back to the step the acting z was drawn at, and H more for history.
        return self.source.window_back(self.horizon, self.max_z_age)

    def replay_extras(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        n, zd = self.spec.num_agents, self.mcfg.latent_dim
        # acted: 1 where the policy chose the action (0 in the runner's random warm-up,
        # whose z and z_age are stored as 0).
        return {
            "z": ((n, zd), torch.float32),
            "z_age": ((), torch.long),
            "acted": ((), torch.bool),
        }

    def act_extras(self) -> dict[str, torch.Tensor]:
        return self._last_extras

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        model = {} if self.model_opt is None else {"model": self.model_opt}
        return {**super().optimizers(), **model, "encoder": self.encoder_opt}

    def act_state(self) -> dict[int, dict[str, torch.Tensor]]:
        return {e: {k: v.clone() for k, v in st.items()} for e, st in self._act.items()}

    def load_act_state(self, state: dict[int, dict[str, torch.Tensor]] | None) -> None:
        self._act = {
            int(e): {k: v.clone() for k, v in st.items()} for e, st in (state or {}).items()
        }

    def train_state(self) -> dict[str, Any]:
        return {
            **super().train_state(),
            "act": self.act_state(),
            "updates": self._updates,
            "model_steps": self._model_steps,
            # z statistics of the logging interval in progress (a checkpoint taken at an
            # interrupt falls inside one)
            "z_stats": [t.clone() for t in self._z_stats],
        }

    def load_train_state(self, state: dict[str, Any]) -> None:
        super().load_train_state(state)
        self.load_act_state(state.get("act"))
        self._updates = int(state.get("updates", 0))
        self._model_steps = int(state.get("model_steps", 0))
        self._z_stats = list(state.get("z_stats", []))

    # Seed-batched: the act state lives on the seeds' rows (keyed by S * E, ``z`` as
    # [N, S * E, Z], the rest [S * E, ...]); an ordinary instance's is keyed by E.
    def seed_train_state(self, index: int, like: Self) -> dict[str, Any]:
        out = super().seed_train_state(index, like)
        s = self.seeds

        def part(key: str, v: torch.Tensor) -> torch.Tensor:
            if key == "z":
                return v.unflatten(1, (s, -1))[:, index].clone()
            return v.unflatten(0, (s, -1))[index].clone()

        out["act"] = {e // s: {k: part(k, v) for k, v in st.items()} for e, st in self._act.items()}
        out["updates"], out["model_steps"] = self._updates, self._model_steps
        # What the seed's own instance has not logged yet; ``hand_over_interval`` adds the rest.
        out["z_stats"] = [t.clone() for t in like._z_stats]
        return out

    def load_seed_train_states(self, states: list[dict[str, Any]]) -> None:
        super().load_seed_train_states(states)
        counts = {(int(st.get("updates", 0)), int(st.get("model_steps", 0))) for st in states}
        if len(counts) > 1:
            raise ValueError(f"{self.name}: the seeds' update counts differ: {sorted(counts)}")
        self._updates, self._model_steps = counts.pop()
        acts = [st.get("act") or {} for st in states]
        self._act = {
            int(e) * self.seeds: {
                k: torch.cat([a[e][k] for a in acts], dim=1 if k == "z" else 0) for k in acts[0][e]
            }
            for e in acts[0]
        }
        # The seeds' unlogged z statistics stay in their own instances, which log them.
        self._z_stats = []

    def hand_over_interval(self, likes: list[Self]) -> None:
        for i, like in enumerate(likes):
            like._z_stats.extend(t[i].clone() for t in self._z_stats)
            for k, v in self._timers.items():  # the seeds share the process's time
                like._timers[k] += v
        self._z_stats = []
        self._timers = dict.fromkeys(self._timers, 0.0)

    @property
    def latent_on(self) -> bool:
        """False until the world-model warm-up's updates are done; z is 0 everywhere before."""
        return self._updates >= self.mcfg.model_warmup_updates

    def current_beta(self) -> float:
        cfg = self.mcfg
        if cfg.beta_anneal_updates == 0:
            return cfg.beta
        done = self._updates - cfg.model_warmup_updates
        return cfg.beta * min(max(done / cfg.beta_anneal_updates, 0.0), 1.0)

    # ------------------------------------------------------------------ encoder
    def encode(
        self,
        tau: torch.Tensor,
        mask: torch.Tensor | None = None,
        sample: bool = True,
        active: list[bool] | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """``tau [N, B, L, F]`` -> (z [N, B, Z], mean, logvar); embedding: z = mean, logvar None.

        Seed-batched: ``tau`` on rows ``[N, S * B, L, F]``, outputs ``[S, N, B, Z]``;
        ``active`` (the seeds that draw a sample) as in ``Algorithm.seed_noise``. ``noise``:
        the sample's standard-normal draw, drawn beforehand (the compiled update's); None:
        drawn here."""
        encoder = self._traced_encoder if self._whole is not None else self.encoder
        mean, logvar = encoder(self._grouped(tau), None if mask is None else self._grouped(mask))
        if logvar is None:
            return mean, mean, None
        if not sample:
            return mean, mean, logvar
        if noise is None:
            eps = self.seed_noise(tuple(mean.shape), active)
            noise = torch.randn_like(mean) if eps is None else eps
        std = seedwise(self.seeds)(torch.exp, 0.5 * logvar)  # (``nn.per_seed``)
        return mean + std * noise, mean, logvar

    def _traced_encoder(
        self, tau: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``self.encoder(tau, mask)`` with its LSTM run by ``lstm_final_state(...,
        traceable=True)`` (the same hand-written sequence backward, in a form Dynamo
        traces): compiled instances encode with it. The same math, to float rounding."""
        enc = self.encoder
        lead = tau.shape[:-3]
        if len(lead) > 1:  # fold them into the groups (as TrajectoryEncoder.forward)
            if mask is not None:
                mask = mask.expand(*lead, *tau.shape[-3:-1]).reshape(-1, *tau.shape[-3:-1])
            tau = tau.reshape(-1, *tau.shape[-3:])
        x = (tau - enc.in_norm.mean[:, None, None]) / enc.in_norm.std[:, None, None]
        out = enc.head(lstm_final_state(enc.cell, x, mask, traceable=True))
        out = out.view(*lead, *out.shape[-2:])
        if not enc.gaussian:
            return out, None
        mean, logvar = out.chunk(2, dim=-1)
        return mean, logvar.clamp(-10.0, 2.0)

    def infer(
        self,
        tr: Trajectories,
        reading: InputFn,
        sample: bool = True,
        z_roll: torch.Tensor | None = None,
        active: list[bool] | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """z for every row of ``tr`` from the configured encoder input -> (z, mean, logvar),
        each ``[N, B, Z]`` (seed-batched: rows in, ``[S, N, B, Z]`` out). ``reading``: the
        context source's update or act input. ``z_roll`` replaces the prior mean inside an
        imagined rollout."""
        tau, mask = reading(self, tr, z_roll, active)
        return self.encode(tau, mask, sample=sample, active=active, noise=noise)

    # --------------------------------------------------------------------- acting
    def _env_state(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        e, n, d = obs.shape
        if e not in self._act:
            h1, a, zd = self.horizon + 1, self.spec.action_dim, self.mcfg.latent_dim
            st = {
                "step": torch.zeros(e, dtype=torch.long, device=obs.device),
                "age": torch.zeros(e, dtype=torch.long, device=obs.device),
                "z": obs.new_zeros(n, e, zd),
            }
            if self.uses_history:
                st["obs"] = obs.new_zeros(e, h1, n, d)
                st["action"] = obs.new_zeros(e, h1, n, a)
                st["valid"] = torch.zeros(e, h1, dtype=torch.bool, device=obs.device)
            self._act[e] = st
        return self._act[e]

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        cfg = self.mcfg
        t0 = time.perf_counter()
        obs = self._rows(obs)  # seed-batched [S, E, N, D] -> the seeds' rows [S * E, N, D]
        st = self._env_state(obs)
        o = obs.transpose(0, 1)  # [N, E, D]
        e = o.shape[1]
        if self.uses_history:  # shift in this step's observation; its action is not taken yet
            st["obs"] = torch.cat((st["obs"][:, 1:], obs[:, None]), dim=1)
            st["action"] = torch.cat(
                (st["action"][:, 1:], torch.zeros_like(st["action"][:, :1])), 1
            )
            st["valid"] = torch.cat((st["valid"][:, 1:], st["valid"].new_ones(e, 1)), dim=1)
        # Draw a new z at the episode start and then every z_hold steps (0: never again).
        draw = st["step"] == 0
        if cfg.z_hold >= 1:
            draw = draw | (st["step"] % cfg.z_hold == 0)
        z = st["z"]
        if bool(draw.any()):
            # Seed-batched: only the seeds with an env drawing draw (as each would alone).
            active = self.layout.drawing(draw)
            z_new = self._act_latent(st, obs, deterministic, active)
            z = torch.where(draw[None, :, None], z_new, z)
        st["age"] = torch.where(draw, 0, st["age"] + 1)
        st["z"] = z
        t1 = time.perf_counter()
        x = self._grouped(torch.cat((o, z), dim=-1))  # [N, E, D + Z] (seed-batched [S, N, E, .])
        eps = None if deterministic else self.seed_noise((*x.shape[:-1], self.spec.action_dim))
        action, _ = self.actor.sample(x, deterministic, eps)  # [N, E, A] ([S, N, E, A])
        if self.uses_history:
            st["action"][:, -1] = self._ungrouped(action).transpose(0, 1)
        st["step"] = st["step"] + 1
        self._last_extras = {
            "z": self._seeded(z.transpose(0, 1).clone()),
            "z_age": self._seeded(st["age"].clone()),
            "acted": self._seeded(torch.ones(e, dtype=torch.bool, device=obs.device)),
        }
        self._timers["imagine"] += t1 - t0
        self._timers["policy"] += time.perf_counter() - t1
        if not deterministic:  # [2] ([S, 2]: each seed's own statistics)
            zs = self._grouped(z)
            lay = self.layout
            self._z_stats.append(torch.stack((lay.mean(zs.abs()), lay.std(zs)), dim=-1))
        return action.transpose(-3, -2)

    def _act_latent(
        self, st: dict, obs: torch.Tensor, deterministic: bool, active: list[bool] | None = None
    ) -> torch.Tensor:
        """A fresh z ``[N, E, Z]`` for every env (Algorithm 2, lines 2-7); seed-batched, on
        the seeds' rows, ``active`` the seeds that draw."""
        cfg = self.mcfg
        n, e = obs.shape[1], obs.shape[0]
        # Before the warm-up ends z is 0; the noise control's "posterior" is N(0, I), whose
        # mean (deterministic acting, as MIRA acts on the posterior mean) is 0 too.
        if not self.latent_on or (self.source.act_input is None and deterministic):
            return obs.new_zeros(n, e, cfg.latent_dim)
        if self.source.act_input is None:
            fresh = self._normal_rows(n, e, active)  # None: an ordinary run
            if fresh is None:
                fresh = torch.randn(n, e, cfg.latent_dim, device=obs.device, dtype=obs.dtype)
            return fresh
        return self._act_encode_fn(st, obs, deterministic, active)

    def _act_encode(
        self, st: dict, obs: torch.Tensor, deterministic: bool, active: list[bool] | None = None
    ) -> torch.Tensor:
        """The encoder's z from what the envs' acting state holds (``_act_latent`` past the
        warm-up): the part ``compile`` compiles, pure tensor code over fixed settings."""
        cfg = self.mcfg
        n, e = obs.shape[1], obs.shape[0]
        if self.uses_history:
            tr = Trajectories(
                st["obs"],
                st["action"],
                st["valid"],
                st["valid"].new_full((e,), self.horizon, dtype=torch.long),
            )
        else:
            tr = Trajectories(
                obs[:, None],
                obs.new_zeros(e, 1, n, self.spec.action_dim),
                obs.new_ones(e, 1, dtype=torch.bool),
                torch.zeros(e, dtype=torch.long, device=obs.device),
            )
        z_roll = st["z"] if cfg.rollout_z == "previous" else None
        act_input = self.source.act_input
        assert act_input is not None  # (_act_latent draws the noise control's z)
        z, _, _ = self.infer(
            tr,
            act_input,
            sample=not deterministic and cfg.act_z == "sample",
            z_roll=z_roll,
            active=active,
        )
        return self._ungrouped(z)

    def reset_episodes(self, done: torch.Tensor) -> None:
        done = self._rows(done)  # seed-batched [S, E] -> [S * E]
        st = self._act.get(done.shape[0])
        if st is None or not bool(done.any()):
            return
        st["step"] = torch.where(done, 0, st["step"])
        st["z"] = torch.where(done[None, :, None], 0.0, st["z"])
        if "valid" in st:
            st["valid"] = st["valid"] & ~done[:, None]

    def interval_metrics(self) -> dict[str, float]:
        out = {f"time/{k}_s": round(v, 4) for k, v in self._timers.items()}
        if self._z_stats:
            stats = torch.stack(self._z_stats).mean(0)
            out["charts/z_abs_mean"], out["charts/z_std"] = float(stats[0]), float(stats[1])
        self._timers = dict.fromkeys(self._timers, 0.0)
        self._z_stats = []
        return out

    # --------------------------------------------------------------------- update
    def latent_at(
        self, windows: Batch, k: int, sample: bool = True, noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """z of the transitions at window step ``k``, inferred from what the agent acted on:
        the stored z for ``noise``, else the encoder input at the step the acting z was
        drawn (``k`` minus the stored age). Returns (z, mean, logvar), each ``[N, B, Z]``.

        Seed-batched: ``windows`` on the seeds' rows (``[S * B, L, ...]``), outputs
        ``[S, N, B, Z]``."""
        extra = windows.extra
        if "z_age" not in extra and self.mcfg.z_hold != 1:
            raise ValueError(
                f"z_hold={self.mcfg.z_hold} needs replay windows with the stored z_age "
                "(build the buffer with extra=algo.replay_extras())"
            )
        update_input = self.source.update_input
        if update_input is None:  # the noise control: the z stored at act time
            b, n = windows.obs.shape[0], self.spec.num_agents
            fresh = self._normal_rows(n, b)  # None: an ordinary run
            if fresh is None:
                fresh = windows.obs.new_empty(n, b, self.mcfg.latent_dim).normal_()
            if "z" not in extra:  # a buffer without extras: z drawn anew at every step
                return self._grouped(fresh), None, None
            z = extra["z"][:, k].transpose(0, 1)  # [N, B, Z]
            # Warm-up steps stored z = 0; fresh noise keeps them indistinguishable.
            z = torch.where(extra["acted"][:, k][None, :, None], z, fresh)
            return self._grouped(z), None, None
        age = extra["z_age"][:, k] if "z_age" in extra else 0
        anchor = k - age + torch.zeros_like(windows.obs[:, 0, 0, 0], dtype=torch.long)  # [B]
        tr = Trajectories(windows.obs, windows.action, windows.valid_steps(), anchor)
        return self.infer(tr, update_input, sample=sample, noise=noise)

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        if windows is None or windows.valid is None:
            raise ValueError("mira needs padded replay windows (the runner provides them)")
        cfg = self.mcfg
        # Seed-batched: ``batch`` [S, B, ...] goes to the soft actor-critic as it is; the
        # windows' work runs on the seeds' rows (``_rows``) and z comes back [S, N, B, Z].
        windows = windows.map(self._rows)
        latent_on = self.latent_on  # this update is past the world-model warm-up
        self._updates += 1
        back, learn_z = self.window_back, self.source.encodes and latent_on
        # ``real``: the windows' own transitions, on which the world model and the encoder
        # train. ``batch`` is the actor-critic's: the same rows, or (model data) the first
        # of them followed by model rows, which carry the z they were rolled out with.
        real = windows.step(back)

        # World model (Algorithm 1, lines 13 and 17), where anything reads it.
        metrics = self.fit_world_model(real, self._updates)
        if self._whole is not None and learn_z and not self.source.imagines:
            # (An imagined input draws inside the encoder's input: those readings keep the
            # critic step below, over the compiled critic loss.)
            return self._compiled_encoder_update(batch, windows, real, back, metrics)

        # z of each transition from the same kind of trajectory it was acted on with (the
        # context source), and where it goes: actors, critics, Bellman target.
        post = self._posterior(batch, windows, real, back, latent_on, learn_z)
        route = route_z(
            cfg.act_z,
            cfg.critic_z,
            cfg.target_z,
            cfg.critic_grad,
            has_mean=post.mean is not None,
            latent_on=latent_on,
        )
        zs = self._with_model_rows(batch, route, self._routed(route, post, windows, back))

        # Critic with z plus beta * KL and the decoder's term, then the actor and the
        # temperature with z detached, and the Polyak average (``_soft_actor_critic``).
        beta = self.current_beta() if latent_on else 0.0
        critic_loss, q_mean = self._soft_actor_critic(
            batch, zs, post, beta, (windows, real, back), learn_z, metrics
        )
        metrics.update(self._latent_metrics(post, critic_loss, q_mean, beta))
        metrics.update(self._model_metrics(windows, back))
        return metrics

    def _soft_actor_critic(
        self,
        batch: Batch,
        zs: RoutedZ,
        post: Posterior,
        beta: float,
        context: tuple[Batch, Batch, int],
        learn_z: bool,
        metrics: dict[str, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The update's soft actor-critic on the routed z: the critic step (Eq. 11-12, with
        the encoder's loss where it trains), then the actor and temperature (Eq. 13-14) on
        z detached (z-bar, as in MASAC; the actor trains on the z it acts with) and the
        Polyak average. Returns the critic loss and the mean Q. Compiled, the steps run as
        graphs (``system.compile``)."""
        if self._whole is not None and not learn_z:
            # No gradient reaches an encoder (z is the noise control's, or 0 before the
            # warm-up ends): the soft actor-critic's whole update as one compiled call.
            critic_loss, q_mean, sac = self._compiled_sac_update(
                batch, zs.critic, zs.target, zs.actor.detach(), zs.critic.detach()
            )
            metrics.update(sac)
            return critic_loss, q_mean
        critic_loss, q_mean = self._critic_step(batch, zs, post, beta, context, learn_z, metrics)
        z_pi, z_q = zs.actor.detach(), zs.critic.detach()
        if self._whole is not None:  # the actor step and the Polyak average as one graph
            metrics.update(self._compiled_actor_update(batch, z_pi, z_q))
        else:
            metrics.update(self._actor_step(batch.obs, batch.state, batch.action, z_pi, z_q))
            polyak_update(self.critic_target, self.critic, self.cfg.tau)
        return critic_loss, q_mean

    def _compiled_encoder_update(
        self, batch: Batch, windows: Batch, real: Batch, back: int, metrics: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """``update`` where the encoder trains, compiled: the posterior, routing, critic and
        encoder losses as one compiled function (its forward and backward graphs,
        ``_latent_losses``), their optimiser steps, then the actor step and the Polyak
        average as one graph (``_compiled_actor_update``). Every draw is made here, in the
        eager update's order, and handed in."""
        cfg = self.mcfg
        route = route_z(
            cfg.act_z, cfg.critic_z, cfg.target_z, cfg.critic_grad, has_mean=True, latent_on=True
        )
        gaussian = cfg.latent == "gaussian"
        rows = real.obs.shape[0]
        z_noise = self._z_noise(rows) if gaussian else None
        next_noise = None
        if gaussian and route.target == "next" and route.next_sample:
            next_noise = self._z_noise(rows)
        eps_next = self._update_noise(batch.next_obs)
        beta = self.current_beta()
        if self._latent_losses_fn is None:
            self._latent_losses_fn = torch.compile(
                self._latent_losses, fullgraph=True, dynamic=False
            )
        critic_loss, q_mean, encoder_loss, post, zs, extra = self._latent_losses_fn(
            batch,
            windows,
            real,
            back,
            route,
            (z_noise, next_noise, eps_next),
            torch.tensor(beta, device=real.obs.device),
        )
        self._critic_and_encoder_step(critic_loss, encoder_loss, step_encoder=True)
        metrics.update(extra)
        metrics.update(self._compiled_actor_update(batch, zs[0].detach(), zs[1].detach()))
        metrics.update(self._latent_metrics(Posterior(*post), critic_loss, q_mean, beta))
        metrics.update(self._model_metrics(windows, back))
        return metrics

    def _z_noise(self, rows: int) -> torch.Tensor:
        """z's standard-normal draw for ``rows`` windows (all seeds' rows), ``[N, B, Z]``
        (``[S, N, B, Z]``), as ``encode`` draws it."""
        n, zd = self.spec.num_agents, self.mcfg.latent_dim
        shape = self.layout.draw_shape(n, rows, zd)
        eps = self.seed_noise(shape)
        return torch.randn(shape, device=self.log_alpha.device) if eps is None else eps

    def _latent_losses(self, batch, windows, real, back, route, noises, beta):
        """The compiled part of ``_compiled_encoder_update``: the eager update's posterior,
        routing, critic loss and encoder loss, on draws in hand. Returns (critic loss, mean
        Q, encoder loss, the posterior's fields, the actors' and critics' z, the decoder's
        metric)."""
        z_noise, next_noise, eps_next = noises
        post = self._posterior(batch, windows, real, back, True, True, noise=z_noise)
        routed = self._routed(route, post, windows, back, noise=next_noise)
        zs = self._with_model_rows(batch, route, routed)
        critic_loss, q_mean = self._critic_loss(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            zs.critic,
            zs.target,
            eps=eps_next,
        )
        extra: dict[str, torch.Tensor] = {}
        encoder_loss = self._encoder_loss(post, beta, windows, real, back, True, extra)
        fields = (post.z, post.mean, post.logvar, post.kl)
        return critic_loss, q_mean, encoder_loss, fields, (zs.actor, zs.critic), extra

    def _critic_step(
        self,
        batch: Batch,
        zs: RoutedZ,
        post: Posterior,
        beta: float,
        at: tuple[Batch, Batch, int],
        learn_z: bool,
        metrics: dict[str, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Critic with z (gradient flows into the encoder where route.critic_grad) plus
        beta * KL and the decoder's term (Eq. 10-12, Algorithm 1 line 19), and the encoder
        step where it trains; ``at``: (windows, real, back). Returns (critic loss, mean Q)."""
        windows, real, back = at
        critic_loss, q_mean = self._critic_loss_z(batch, zs)
        encoder_loss = self._encoder_loss(post, beta, windows, real, back, learn_z, metrics)
        self._critic_and_encoder_step(critic_loss, encoder_loss, step_encoder=learn_z)
        return critic_loss, q_mean

    def _critic_and_encoder_step(
        self, critic_loss: torch.Tensor, encoder_loss: torch.Tensor, step_encoder: bool
    ) -> None:
        """One gradient of the critic's loss plus the encoder's, the critic's clipped, then
        the critic's Adam step and (``step_encoder``) the encoder's; eager and compiled
        updates alike."""
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        (critic_loss + encoder_loss).sum().backward()  # seed-batched: each seed's own gradient
        self._clip(self.critic.parameters())
        self.critic_opt.step()
        if step_encoder:
            self.encoder_opt.step()

    def _posterior(
        self,
        batch: Batch,
        windows: Batch,
        real: Batch,
        back: int,
        latent_on: bool,
        learn_z: bool,
        noise: torch.Tensor | None = None,
    ) -> Posterior:
        """q(z | tau) of the transitions at window step ``back``; before the warm-up ends,
        z = 0 (as at act time) and nothing is drawn. The input normaliser learns from the
        real step t where the encoder trains. ``noise``: z's draw (``encode``)."""
        kl = batch.reward.new_zeros(batch.reward.shape[:-2])  # scalar ([S] seed-batched)
        if not latent_on:
            z = real.obs.new_zeros(self.spec.num_agents, real.obs.shape[0], self.mcfg.latent_dim)
            return Posterior(self._grouped(z), None, None, kl)
        if learn_z:
            step_features = self.history_features if self.uses_history else self.trajectory_features
            features = step_features(real.obs[:, None], real.action[:, None])
            grouped = self._grouped(features[:, :, 0])  # [N, B, F] ([S, N, B, F])
            self.encoder.in_norm.update(grouped.reshape(-1, *grouped.shape[-2:]))
        z, mean, logvar = self.latent_at(windows, back, noise=noise)  # [N, B, Z] ([S, N, B, Z])
        if mean is not None and logvar is not None:  # (a Gaussian z has both)
            kl = kl_to_standard_normal(mean, logvar, self.seeds).mean(-1).sum(-1)
        return Posterior(z, mean, logvar, kl)

    def _routed(
        self,
        route: ZRoute,
        post: Posterior,
        windows: Batch,
        back: int,
        noise: torch.Tensor | None = None,
    ) -> RoutedZ:
        """Apply ``route`` to the posterior: the critics', the target's and the actors' z
        (``noise``: the next step's z draw, ``encode``)."""
        zero = torch.zeros_like(post.z)
        pick = {"sample": post.z, "mean": post.z if post.mean is None else post.mean, "zero": zero}
        z_q = pick[route.critic]  # [N, B, Z] ([S, N, B, Z])
        if not route.critic_grad:
            z_q = z_q.detach()
        if route.target == "next":
            with torch.no_grad():
                nxt, _, _ = self.latent_at(windows, back + 1, sample=route.next_sample, noise=noise)
            # A transition that ended its episode has no next step: keep its own z.
            going = self._grouped(windows.valid_steps()[:, back + 1][None, :, None])
            z_next = torch.where(going, nxt, z_q)
        else:
            z_next = zero if route.target == "zero" else z_q
        return RoutedZ(z_q, z_next.detach(), pick[route.actor])

    def _with_model_rows(self, batch: Batch, route: ZRoute, zs: RoutedZ) -> RoutedZ:
        """Model rows (model data) get the z their rollout acted with, held over the step
        (so also the target's); the critics see it unless ``critic_z=none``. A selection,
        row by row (each seed of a seed-batched run has its own mix)."""
        from_model = batch.extra.get("from_model")  # [B] ([S, B]) bool, or None
        if from_model is None:
            return zs
        z_m = self._grouped(self._rows(batch.extra["z"]).transpose(0, 1))  # [N, B, Z]
        z_m_q = z_m if route.model_rows_critic else torch.zeros_like(z_m)
        model_row = self._grouped(self._rows(from_model)[None, :, None])  # [1, B, 1]
        return RoutedZ(
            critic=torch.where(model_row, z_m_q, zs.critic),
            target=torch.where(model_row, z_m_q, zs.target),
            actor=torch.where(model_row, z_m, zs.actor),
        )

    def _critic_loss_z(self, batch: Batch, zs: RoutedZ) -> tuple[torch.Tensor, torch.Tensor]:
        """MASAC's critic loss (Eq. 11-12) with the critics' z and the target's."""
        # None: an ordinary eager run (the loss draws it). Compiled, drawn here from the
        # same stream, so the graph draws nothing of its own.
        if self._whole is None:
            eps_next = self.seed_noise(self._noise_shape(batch.next_obs))
        else:
            eps_next = self._update_noise(batch.next_obs)
        return self._critic_loss_fn(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            zs.critic,
            zs.target,
            **({} if eps_next is None else {"eps": eps_next}),
        )

    def _encoder_loss(
        self,
        post: Posterior,
        beta: float,
        windows: Batch,
        real: Batch,
        back: int,
        learn_z: bool,
        metrics: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """beta * KL (Eq. 10) plus, where the encoder trains, the decoder's squared error:
        the ELBO's likelihood term (z should explain what the others do, will do)."""
        encoder_loss = beta * post.kl
        if self.decoder is None or not learn_z:
            return encoder_loss
        target = self._grouped(DECODER_TARGETS[self.mcfg.decoder](self, windows, back))
        o = self._grouped(real.obs.transpose(0, 1))  # [N, B, D] ([S, N, B, D])
        pred = self.decoder(torch.cat((o, post.z), dim=-1))
        decoder_loss = ((pred - target) ** 2).mean(-1).mean(-1).sum(-1)  # [N, B, width]
        metrics["losses/decoder"] = decoder_loss.detach() / self.spec.num_agents
        return encoder_loss + self.mcfg.decoder_weight * decoder_loss

    def _latent_metrics(
        self, post: Posterior, critic_loss: torch.Tensor, q_mean: torch.Tensor, beta: float
    ) -> dict[str, torch.Tensor]:
        """The update's critic, KL, beta and posterior-spread metrics (seed-batched ``[S]``)."""
        n, z, logvar, lay = self.spec.num_agents, post.z, post.logvar, self.layout
        # Seed-batched, every metric per seed, [S]
        z_spread = (lay.mean((0.5 * logvar).exp()) if logvar is not None else lay.std(z)).detach()
        beta_metric = lay.full(float(beta), critic_loss.device)
        return {
            "losses/critic": critic_loss.detach() / n,
            "losses/kl": post.kl.detach() / n,
            "charts/q": q_mean,
            "charts/beta": beta_metric,
            "charts/z_posterior_std": z_spread,
        }

    def _model_metrics(self, windows: Batch, back: int) -> dict[str, torch.Tensor]:
        """With ``rollout_horizon=auto`` the agents' H (rechosen every ``horizon_every``
        updates), and every ``diagnostics_every`` updates the k-step prediction error."""
        cfg, metrics = self.mcfg, {}
        if self.auto_horizon:
            if self._updates % cfg.horizon_every == 0:
                self._choose_horizons(windows.map(lambda v: v[:, back:]))
            for i, name in enumerate(self.spec.agents):  # [S] seed-batched
                metrics[f"model/horizon/{name}"] = self.agent_horizon[..., i].float()
        if (
            cfg.diagnostics_every
            and self.trains_world_model
            and self._updates % cfg.diagnostics_every == 0
        ):
            ahead = windows.map(lambda v: v[:, back:])
            errors = k_step_errors(self, ahead, self.horizon)  # [H] ([S, H] seed-batched)
            for k in range(1, errors.shape[-1] + 1):
                metrics[f"model/k_step_error/{k}"] = errors[..., k - 1]
        return metrics

    # -------------------------------------------------------------- diagnostics
    def diagnostics_request(self) -> tuple[int, int, int] | None:
        cfg = self.mcfg
        if not cfg.probe_every or self._updates % cfg.probe_every:
            return None
        back = self.window_back
        return cfg.probe_samples, back, back + max(self.window_length, self.horizon + 1)

    @torch.no_grad()
    def diagnose(self, windows: Batch) -> dict[str, torch.Tensor]:
        # Its own random stream: probing never changes what training draws next.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self._updates)
            return latent_information(self, windows, self.window_back)

    # -------------------------------------------------------------- model data
    def model_data_spec(self) -> ModelDataSpec:
        c = self.mcfg
        n, zd = self.spec.num_agents, c.latent_dim
        # The world model trains inside ``update`` at MIRA's own rate (``model_every``), so
        # the runner schedules no training rounds of its own (train_steps=0).
        return ModelDataSpec(
            train_every=1,
            train_steps=0,
            train_batch=1,
            rollout_every=c.model_rollout_every,
            rollout_batch=c.model_rollout_batch,
            buffer_size=c.model_buffer_size,
            real_ratio=c.real_ratio,
            extra={"z": ((n, zd), torch.float32)},
        )

    @torch.no_grad()
    def model_transitions(self, start: Batch) -> Batch | list[Batch] | None:
        """``model_rollout_length`` model steps from the real windows ``start`` (the start
        at step ``window_back``) under the current actors, each agent acting with the z it
        infers from the start's trajectory (held over the rollout). Rows past the
        episode's step limit are dropped; its last step is marked truncated. None until
        the world model has taken ``model_data_warmup`` steps. Seed-batched: ``start``
        ``[S, B, L, ...]``, each seed's rollout from its own windows with its own models
        and draws; one batch per seed (their lengths differ with the rows dropped)."""
        cfg, limit = self.mcfg, self.spec.max_episode_steps
        if self._model_steps < max(cfg.model_data_warmup, 1):
            return None
        start = start.map(self._rows)  # seed-batched: the seeds' rows [S * B, L, ...]
        back = self.window_back
        first = start.step(back)  # [B]
        n, b = self.spec.num_agents, first.obs.shape[0]
        if self.latent_on:
            z, mean, _ = self.latent_at(start, back)  # [N, B, Z] ([S, N, B_s, Z])
            z = self._ungrouped(mean if cfg.act_z == "mean" and mean is not None else z)
        else:
            z = first.obs.new_zeros(n, b, cfg.latent_dim)
        t = first.extra["episode_step"]  # [B]
        # Seed-batched, each row's seed, to hand every seed its own rows at the end.
        seed = self.layout.row_seeds(b, t.device)
        z_rows = z.transpose(0, 1)  # [B, N, Z]

        def policy(j: int, obs: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
            # [B, N, A]: a sample of every current policy
            x = self._grouped(torch.cat((obs.transpose(0, 1), z), dim=-1))
            eps = self.seed_noise((self.seeds, n, self.layout.per_seed(b), self.spec.action_dim))
            return self._ungrouped(self.actor.sample(x, eps=eps)[0]).transpose(0, 1)

        def model_step(j, obs, state, action) -> tuple[torch.Tensor, torch.Tensor]:
            # Each agent predicts its own next observation; they overlap (every predator
            # sees the prey), so they are reconciled into one world, whose state the
            # critic gets and whose observations the actors get: consistent, as real data.
            next_state = self.state_of(self.predict_next_obs(obs, action))
            return self.observations_of(next_state), next_state

        def collect(j: int, step: list[torch.Tensor]) -> tuple[list[torch.Tensor], dict]:
            return step, {"z": z_rows, **seed}

        made = branched_rollout(
            first.obs,
            first.state,
            t,
            cfg.model_rollout_length,
            limit,
            policy,
            model_step,
            lambda obs, state, action, next_obs, next_state: self.model_rewards(
                obs, action, next_obs, next_state
            ),
            collect,
            first_action=first.action if cfg.model_first_action == "replay" else None,
        )
        return self.layout.split(made)
