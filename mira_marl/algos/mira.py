"""MIRA: Model-based Imagined Rollouts Augmentation (Xu et al. 2022, sections 4.1-4.4).

Every learning agent i has a world model W_i (a probabilistic dynamics ensemble over its
own observation and opponent models predicting the other agents' actions from o_i), an
LSTM encoder q_phi(z | tau) and a soft actor-critic conditioned on z:
pi_i(a | o_i, z_i), Q_i(s, a_i, a_-i, z_i).

* Acting (Algorithm 2): from the real o_i^t, imagine H steps with W_i (own action from
  the actor, the others' from the opponent models, the next observation from a random
  ensemble member), encode the imagined trajectory, sample z ~ q(z | tau_hat), act.
* Training (Algorithm 1): the dynamics ensemble (Eq. 7) and opponent models (Eq. 9) fit
  replayed transitions; the encoder sees *real* (H+1)-step windows from the replay buffer
  and is trained through the critic loss plus beta * KL(q(z | tau) || N(0, I)) (Eq. 10);
  critic (Eq. 11-12), actor (Eq. 13-14, with z detached) and temperature as in MASAC.

The soft actor-critic losses are MASAC's (``mira_marl.algos.masac``), which take z. The
ablations are presets of this class: ``mira-i`` (beta = 0) and ``mira-q`` (a
deterministic LSTM embedding instead of q(z | tau)). All networks are stacked over agents
(and ensemble members); the only Python loops run over the H rollout steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch

from mira_marl.algos.base import Capabilities, EnvSpec
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.buffers import Batch
from mira_marl.models import (
    DynamicsEnsemble,
    OpponentModel,
    TrajectoryEncoder,
    kl_to_standard_normal,
)
from mira_marl.nn import polyak_update
from mira_marl.validation import (
    check_choice,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)


@dataclass
class MIRAConfig:
    """MIRA's own settings (the soft actor-critic ones are the masac group's)."""

    rollout_horizon: int = 5
    """H: imagined steps per rollout; trajectories hold the real o^t plus H imagined steps."""
    ensemble_size: int = 5
    """M: dynamics networks per agent (Table 1)."""
    model_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the dynamics and opponent networks."""
    lr_model: float = 1e-3
    """Learning rate of the dynamics ensemble and the opponent models (Table 1)."""
    lr_encoder: float = 1e-3
    """Learning rate of the trajectory encoder."""
    opponent_rho: float = 0.01
    """rho: entropy bonus of the opponent models (Eq. 9, Table 1)."""
    latent_dim: int = 8
    """Dimension of z."""
    encoder_hidden: int = 128
    """LSTM hidden size of the encoder (Table 1's inference module)."""
    beta: float = 0.1
    """Weight of KL(q(z | tau) || N(0, I)) in the encoder loss (Eq. 10); mira-i sets 0."""
    latent: Literal["gaussian", "embedding"] = "gaussian"
    """z ~ q(z | tau) Gaussian (mira) or a real-valued LSTM embedding (mira-q)."""
    propagation: Literal["random_member", "random_member_mean", "ensemble_mean"] = "random_member"
    """Next imagined observation: a sample from one member drawn at random per step, env
    and agent; that member's mean; or the mean over members."""
    opponent_actions: Literal["sample", "mean"] = "sample"
    """Other agents' imagined actions: samples of the opponent models, or their means."""
    rollout_z: Literal["zero", "previous"] = "zero"
    """z the actor uses inside a rollout: the prior mean 0, or the z chosen at the previous step."""
    target_z: Literal["current", "next"] = "current"
    """z in the Bellman target: the transition's own (detached), or one encoded from the window starting at t+1."""
    encoder_input: Literal["real", "imagined"] = "imagined"
    """Trajectories z is inferred from in the update: rollouts imagined from the batch's o^t,
    as at act time (Algorithm 1, lines 7-8), or the real replay windows stored by line 11.
    The real window shows the critic the next H steps, so it can read the outcome from z;
    on predator_prey imagined reached CR 98 +- 6 against 61 +- 14 (3 seeds; docs/mira.md)."""
    act_z: Literal["sample", "mean"] = "sample"
    """z for stochastic acting: sampled from q(z | tau_hat) (Algorithm 2) or its mean (evaluation always uses the mean)."""
    model_every: int = 1
    """Train the world model once every this many RL updates."""
    bootstrap: bool = True
    """Give each ensemble member its own bootstrap resample of every model batch."""
    diagnostics_every: int = 50
    """Compute the k-step prediction error every this many updates (0: never)."""

    def validate(self, where: str = "") -> None:
        check_ints(
            self,
            where,
            {
                "rollout_horizon": 1,
                "ensemble_size": 1,
                "latent_dim": 1,
                "encoder_hidden": 1,
                "model_every": 1,
                "diagnostics_every": 0,
            },
        )
        check_widths(self, where, "model_hidden")
        check_positive(self, where, "lr_model", "lr_encoder")
        check_nonnegative(self, where, "beta", "opponent_rho")
        check_choice(self, where, "latent", ("gaussian", "embedding"))
        check_choice(
            self, where, "propagation", ("random_member", "random_member_mean", "ensemble_mean")
        )
        check_choice(self, where, "opponent_actions", ("sample", "mean"))
        check_choice(self, where, "rollout_z", ("zero", "previous"))
        check_choice(self, where, "target_z", ("current", "next"))
        check_choice(self, where, "act_z", ("sample", "mean"))
        check_choice(self, where, "encoder_input", ("real", "imagined"))
        if self.latent == "embedding" and self.beta != 0:
            raise ValueError(
                f"{where}beta must be 0 with latent='embedding' (there is no distribution to regularise)"
            )


class MIRA(MASAC):
    name: ClassVar[str] = "mira"
    # Windows of H + 1 steps (H = 5 by default); the instance property gives the real length.
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=False, window_length=6
    )
    config_cls: ClassVar[type] = MIRAConfig

    @classmethod
    def build(cls, spec: EnvSpec, cfg: Any) -> MIRA:
        return cls(
            spec, cfg.masac, cfg.algo_config(), device=cfg.system.device, compile=cfg.system.compile
        )

    def __init__(
        self,
        spec: EnvSpec,
        sac: MASACConfig,
        cfg: MIRAConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
    ) -> None:
        cfg.validate()
        super().__init__(spec, sac, device=device, compile=False, latent_dim=cfg.latent_dim)
        self.mcfg = cfg
        n, a, d = spec.num_agents, spec.action_dim, spec.obs_dim
        obs_mask = torch.zeros(n, d)
        for i, width in enumerate(spec.obs_dims):
            obs_mask[i, :width] = 1.0
        self.dynamics = DynamicsEnsemble(cfg.ensemble_size, n, d, n * a, cfg.model_hidden, obs_mask)
        # With a single learning agent there are no opponents to model (a_-i is empty).
        self.opponent = (
            OpponentModel(n, d, a, cfg.model_hidden, spec.action_low, spec.action_high)
            if n > 1
            else None
        )
        self.encoder = TrajectoryEncoder(
            n, d + n * a, cfg.encoder_hidden, cfg.latent_dim, gaussian=cfg.latent == "gaussian"
        )
        self.to(device)
        model_params = list(self.dynamics.parameters()) + (
            list(self.opponent.parameters()) if self.opponent else []
        )
        self.model_opt = torch.optim.Adam(model_params, lr=cfg.lr_model, fused=True)
        self.encoder_opt = torch.optim.Adam(
            self.encoder.parameters(), lr=cfg.lr_encoder, fused=True
        )
        if compile:  # MASAC's loss functions, which take z
            self._critic_loss_fn = torch.compile(self._critic_loss, fullgraph=True)
            self._actor_loss_fn = torch.compile(self._actor_loss, fullgraph=True)
        self._prev_z: dict[int, torch.Tensor] = {}  # rollout_z="previous": per env-batch size
        self._timers = {"imagine": 0.0, "policy": 0.0}
        self._z_stats: list[torch.Tensor] = []
        self._updates = 0

    @property
    def window_length(self) -> int:
        # Real trajectories tau_i^t = (o^t, a^t) ... (o^{t+H}, a^{t+H}); one more for a next-state z.
        return self.mcfg.rollout_horizon + 1 + (self.mcfg.target_z == "next")

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {**super().optimizers(), "model": self.model_opt, "encoder": self.encoder_opt}

    def train_state(self) -> dict[str, Any]:
        return {
            **super().train_state(),
            "prev_z": {k: v.clone() for k, v in self._prev_z.items()},
            "updates": self._updates,
        }

    def load_train_state(self, state: dict[str, Any]) -> None:
        super().load_train_state(state)
        self._prev_z = {int(k): v.clone() for k, v in state.get("prev_z", {}).items()}
        self._updates = int(state.get("updates", 0))

    # --------------------------------------------------------------- world model
    def joint_of(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        """``own [N, B, A]`` and ``others [N, B, N-1, A]`` -> ``[N, B, N*A]``, own first."""
        if others is None:
            return own
        return torch.cat((own.unsqueeze(2), others), dim=2).flatten(2)

    def other_actions(self, actions: torch.Tensor) -> torch.Tensor | None:
        """Real joint actions ``[..., N, A]`` -> each agent's others ``[N, ..., N-1, A]``."""
        if self.opponent is None:
            return None
        others = actions[..., self.opponent.other_index, :]  # [..., N, N-1, A]
        return others.movedim(-3, 0)

    def trajectory_features(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Real windows ``obs [B, L, N, D]``, ``actions [B, L, N, A]`` -> ``tau [N, B, L, F]``."""
        o = obs.movedim(2, 0)  # [N, B, L, D]
        own = actions.movedim(2, 0)  # [N, B, L, A]
        return torch.cat((o, self.joint_of_steps(own, self.other_actions(actions))), dim=-1)

    def joint_of_steps(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        if others is None:
            return own
        return torch.cat((own.unsqueeze(-2), others), dim=-2).flatten(-2)

    @torch.no_grad()
    def imagine(self, obs: torch.Tensor, z_roll: torch.Tensor) -> torch.Tensor:
        """Imagined trajectory from real ``obs [N, E, D]`` -> ``tau_hat [N, E, H+1, F]``.

        Step 0 is the real observation; steps 1..H are predicted by the dynamics model
        under the agent's own action (actor with ``z_roll``) and the opponent models' actions.
        """
        cfg = self.mcfg
        n, e, _ = obs.shape
        o = obs
        steps = []
        for k in range(cfg.rollout_horizon + 1):
            own, _ = self.actor.sample(torch.cat((o, z_roll), dim=-1))  # [N, E, A]
            others = (
                None
                if self.opponent is None
                else self.opponent.sample(o, deterministic=cfg.opponent_actions == "mean")
            )
            joint = self.joint_of(own, others)  # [N, E, N*A]
            steps.append(torch.cat((o, joint), dim=-1))
            if k == cfg.rollout_horizon:
                break
            mu, std = self.dynamics.predict_delta(torch.cat((o, joint), dim=-1))  # [M, N, E, D]
            if cfg.propagation == "ensemble_mean":
                delta = mu.mean(0)
            else:
                member = torch.randint(0, mu.shape[0], (1, n, e, 1), device=o.device).expand(
                    1, n, e, mu.shape[-1]
                )
                delta = mu.gather(0, member)[0]
                if cfg.propagation == "random_member":
                    delta = delta + std.gather(0, member)[0] * torch.randn_like(delta)
            o = o + delta
        return torch.stack(steps, dim=2)

    def encode(
        self, tau: torch.Tensor, mask: torch.Tensor | None = None, sample: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """``tau [N, B, L, F]`` -> (z [N, B, Z], mean, logvar); embedding: z = mean, logvar None."""
        mean, logvar = self.encoder(tau, mask)
        if logvar is None:
            return mean, mean, None
        z = mean + (0.5 * logvar).exp() * torch.randn_like(mean) if sample else mean
        return z, mean, logvar

    # --------------------------------------------------------------------- acting
    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        cfg = self.mcfg
        t0 = time.perf_counter()
        o = obs.transpose(0, 1)  # [N, E, D]
        n, e, _ = o.shape
        z_roll = o.new_zeros(n, e, cfg.latent_dim)
        if cfg.rollout_z == "previous" and e in self._prev_z:
            z_roll = self._prev_z[e]
        tau_hat = self.imagine(o, z_roll)
        z, _, _ = self.encode(tau_hat, sample=not deterministic and cfg.act_z == "sample")
        if cfg.rollout_z == "previous":
            self._prev_z[e] = z
        t1 = time.perf_counter()
        action, _ = self.actor.sample(torch.cat((o, z), dim=-1), deterministic)
        self._timers["imagine"] += t1 - t0
        self._timers["policy"] += time.perf_counter() - t1
        if not deterministic:
            self._z_stats.append(torch.stack((z.abs().mean(), z.std())))
        return action.transpose(0, 1)

    def reset_episodes(self, done: torch.Tensor) -> None:
        e = done.shape[0]
        if e in self._prev_z and bool(done.any()):
            self._prev_z[e] = torch.where(done[None, :, None], 0.0, self._prev_z[e])

    def interval_metrics(self) -> dict[str, float]:
        out = {f"time/{k}_s": round(v, 4) for k, v in self._timers.items()}
        if self._z_stats:
            stats = torch.stack(self._z_stats).mean(0)
            out["charts/z_abs_mean"], out["charts/z_std"] = float(stats[0]), float(stats[1])
        self._timers = dict.fromkeys(self._timers, 0.0)
        self._z_stats = []
        return out

    # --------------------------------------------------------------------- update
    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        if windows is None or windows.valid is None:
            raise ValueError("mira needs padded replay windows (the runner provides them)")
        cfg = self.mcfg
        metrics: dict[str, torch.Tensor] = {}
        self._updates += 1

        # World model (Algorithm 1, lines 13 and 17): dynamics NLL (Eq. 7) and opponent loss (Eq. 9).
        if self._updates % cfg.model_every == 0:
            metrics.update(self._model_step(batch))

        # Encoder input: real windows tau_i^t = (o^t, a^t, a_-i^t) .. (o^{t+H}, ...), masked
        # after an episode end, or (encoder_input="imagined") rollouts from o^t as at act time.
        # The input normaliser learns from the real step 0 either way, so imagined rollouts
        # need the features of that step only.
        steps = 1 if cfg.encoder_input == "imagined" else windows.obs.shape[1]
        tau = self.trajectory_features(windows.obs[:, :steps], windows.action[:, :steps])
        self.encoder.in_norm.update(tau[:, :, 0])  # tau: [N, B, steps, F]
        z_next = None  # stays None for target_z="current": the transition's own z
        if cfg.encoder_input == "imagined":
            z_roll = tau.new_zeros(tau.shape[0], tau.shape[1], cfg.latent_dim)
            z, mean, logvar = self.encode(self.imagine(batch.obs.transpose(0, 1), z_roll))
            if cfg.target_z == "next":
                z_next, _, _ = self.encode(self.imagine(batch.next_obs.transpose(0, 1), z_roll))
        else:
            h1 = cfg.rollout_horizon + 1
            mask = windows.valid[None].expand(tau.shape[0], -1, -1)  # [N, B, L]
            z, mean, logvar = self.encode(tau[:, :, :h1], mask[:, :, :h1])
            if cfg.target_z == "next":
                z_next, _, _ = self.encode(tau[:, :, 1:], mask[:, :, 1:])
                # A transition that ended its episode has no next window: keep its own z.
                z_next = torch.where(windows.valid[:, 1][None, :, None], z_next, z)
        z_next = (z if z_next is None else z_next).detach()
        kl = (
            kl_to_standard_normal(mean, logvar).mean(-1).sum()
            if logvar is not None
            else z.new_zeros(())
        )

        # Critic with z (gradient flows into the encoder) plus beta * KL (Eq. 10-12, Algorithm 1 line 19).
        critic_loss, q_mean = self._critic_loss_fn(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            z,
            z_next,
        )
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        (critic_loss + cfg.beta * kl).backward()
        self._clip(self.critic.parameters())
        self.critic_opt.step()
        self.encoder_opt.step()

        # Actor and temperature (Eq. 13-14) with z detached (z-bar), as in MASAC.
        metrics.update(self._actor_step(batch.obs, batch.state, batch.action, z.detach()))
        polyak_update(self.critic_target, self.critic, self.cfg.tau)

        n = self.spec.num_agents
        metrics.update(
            {
                "losses/critic": critic_loss.detach() / n,
                "losses/kl": kl.detach() / n,
                "charts/q": q_mean,
                "charts/z_posterior_std": (0.5 * logvar).exp().mean().detach()
                if logvar is not None
                else z.std().detach(),
            }
        )
        if cfg.diagnostics_every and self._updates % cfg.diagnostics_every == 0:
            from mira_marl.diagnostics import k_step_errors

            for k, err in enumerate(
                k_step_errors(self, windows, cfg.rollout_horizon).tolist(), start=1
            ):
                metrics[f"model/k_step_error/{k}"] = torch.tensor(err)
        return metrics

    def _model_step(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.mcfg
        o = batch.obs.transpose(0, 1)  # [N, B, D]
        own = batch.action.transpose(0, 1)  # [N, B, A]
        others = self.other_actions(batch.action)  # [N, B, N-1, A]
        x = torch.cat((o, self.joint_of(own, others)), dim=-1)
        delta = batch.next_obs.transpose(0, 1) - o
        self.dynamics.in_norm.update(x)
        self.dynamics.out_norm.update(delta)
        b = x.shape[1]
        member_index = (
            torch.randint(0, b, (cfg.ensemble_size, b), device=x.device) if cfg.bootstrap else None
        )
        dyn_loss, nll = self.dynamics.loss(x, delta, member_index)
        loss = dyn_loss
        out = {"losses/dynamics_nll": nll.mean()}
        if self.opponent is not None:
            opp_loss, per_agent = self.opponent.loss(o, others, cfg.opponent_rho)
            loss = loss + opp_loss
            out["losses/opponent"] = per_agent.mean()
            for name, value in zip(self.spec.agents, per_agent, strict=True):
                out[f"losses/opponent/{name}"] = value
        self.model_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.model_opt.step()
        return out
