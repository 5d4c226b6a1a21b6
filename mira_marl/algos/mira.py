"""MIRA: Model-based Imagined Rollouts Augmentation (Xu et al. 2022, sections 4.1-4.4).

Every learning agent i has a world model W_i (a probabilistic dynamics ensemble over its
own observation and opponent models predicting the other agents' actions from o_i), an
LSTM encoder q_phi(z | tau) and a soft actor-critic conditioned on z:
pi_i(a | o_i, z_i), Q_i(s, a_i, a_-i, z_i).

* Acting (Algorithm 2): encode a trajectory and sample z ~ q(z | tau), act. By default
  the trajectory is the real past window (``encoder_input="history"``); Algorithm 2's
  literal reading (preset ``mira-literal``) imagines H steps from the real o_i^t with W_i
  (own action from the actor, the others' from the opponent models, the next
  observation from a random ensemble member) and encodes that.
* Training (Algorithm 1): the dynamics ensemble (Eq. 7) and opponent models (Eq. 9) fit
  replayed transitions; the encoder infers z from the same kind of trajectory as at act
  time (``encoder_input``: an imagined rollout, the real past window, both, or the real
  future window) and is trained by beta * KL(q(z | tau) || N(0, I)) (Eq. 10), the
  decoder's loss (``decoder``), and the critic loss only where the critics see z
  (``critic_z`` ``sample`` or ``mean``, as Algorithm 1 writes; under the default ``none``
  the critics get z = 0 and the critic loss does not reach the encoder); critic (Eq.
  11-12), actor (Eq. 13-14, with z detached) and temperature as in MASAC.
* The history input's slots for the other agents' past actions hold what
  ``history_others`` allows: nothing, the opponent model's predictions from o_i, or their
  real actions (privileged: not decentralised execution).

What z is inferred from is one small strategy per ``encoder_input`` (``LATENT_INPUTS``),
used both at act time and in the update. ``z_hold`` keeps a drawn z for K env steps; the
replay stores its age, so the update re-infers z from the step it was drawn at.

The soft actor-critic losses are MASAC's (``mira_marl.algos.masac``), which take z. The
ablations are presets of this class: ``mira-literal`` (Algorithms 1-2 as written),
``mira-i`` (beta = 0), ``mira-q`` (a deterministic
LSTM embedding instead of q(z | tau)) and the null control ``masac-noise`` (z ~ N(0, I),
no world model). All networks are stacked over agents (and ensemble members); the only
Python loops run over the H rollout steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal, Self

import torch

from mira_marl.algos.base import (
    Capabilities,
    EnvSpec,
    ModelDataSpec,
    check_model_data_spec,
)
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.algos.probes import (
    k_step_errors,
    latent_information,
    observation_scale,
    register_targets,
    select_horizon,
)
from mira_marl.algos.registry import config_group, register
from mira_marl.buffers import Batch, cat_batches, rollout_step, split_rows
from mira_marl.models import (
    DynamicsEnsemble,
    OpponentModel,
    TrajectoryEncoder,
    kl_to_standard_normal,
)
from mira_marl.nn import StackedMLP, polyak_update, seedwise
from mira_marl.validation import (
    check_choice,
    check_int_or_auto,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)

ENCODER_INPUTS = ("imagined", "real", "history", "history+imagined", "noise")
HISTORY_OTHERS = ("none", "predicted", "true")


@dataclass
class MIRAConfig:
    """MIRA's own settings (the soft actor-critic ones are the masac group's)."""

    rollout_horizon: int | Literal["auto"] = 5
    """H: imagined steps per rollout; trajectories hold the real o^t plus H imagined steps
    (with ``history``, the past window's length). ``auto``: each agent picks its own H
    from its dynamics model's measured k-step error (``horizon_threshold``), at most
    ``max_rollout_horizon`` (Section 6's "self-adjusting the rollout length H")."""
    max_rollout_horizon: int = 10
    """With ``rollout_horizon=auto``: the longest H an agent may pick (rollouts, windows
    and the history part of ``history+imagined`` are this long; steps past an agent's H
    are masked out of its encoder input)."""
    horizon_threshold: float = 0.1
    """With ``rollout_horizon=auto``: an agent's H is the largest k whose open-loop k-step
    error (mean square over its real observation entries, ensemble mean under the real
    actions), and every shorter one's, stays at most this fraction of its observations'
    variance (``diagnostics.select_horizon``)."""
    horizon_every: int = 500
    """With ``rollout_horizon=auto``: updates between two choices of H (from the update's
    replay windows); until the first, every agent uses H = 1."""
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
    target_z: Literal["current", "next"] = "next"
    """z in the Bellman target: ``next``, inferred at t+1 from the same kind of trajectory
    (default: a z that encodes o^t paired with s^{t+1} is an input the target critic never
    trains on; docs/mira.md, "Learning check"), or ``current``, the transition's own z
    (detached), as Algorithm 1 reads literally (preset ``mira-literal``)."""
    encoder_input: Literal["imagined", "real", "history", "history+imagined", "noise"] = "history"
    """What z is inferred from, at act time and in the update alike: ``history`` (default),
    the real past window o^{t-H}..o^t with the joint actions before t (masked before the
    episode start); ``imagined``, a rollout imagined from o^t (Algorithm 1, lines 7-8;
    preset ``mira-literal``);
    ``history+imagined``, that past followed by the H steps imagined from o^t; ``real``,
    the real future window o^t..o^{t+H} in the update (imagined at act time; it shows the
    critic the outcome); ``noise``, z ~ N(0, I) with no encoder or world model (the
    masac-noise control). Measured effects: docs/mira.md."""
    history_others: Literal["none", "predicted", "true"] = "predicted"
    """What a history input (``history``, ``history+imagined``) shows of the *other* agents'
    past actions, at act time and in the update alike: ``predicted`` (default), the
    opponent model's mean prediction of them from the agent's own o_i at each past step
    (Algorithm 2's use of the opponent model; the opponent model then trains); ``none``,
    nothing (their slots are 0: the agent's own observations and actions only); ``true``,
    their real actions, **privileged**: an agent cannot observe them when it executes
    decentralised, and the decoder's target a_-i^t sits next to them in the input. The
    decoder may still target the real actions: that is training-time information only."""
    decoder: Literal["none", "others_action", "future_obs"] = "others_action"
    """An extra term that shapes z: ``others_action`` also trains the encoder (through z) to
    predict the other learning agents' actions a_-i^t from (o_i^t, z_i), squared error
    weighted by ``decoder_weight``: the likelihood term of an ELBO whose KL is Eq. 10, in
    the manner of LIAM (opponent-representation decoders); ``future_obs`` predicts
    o_i^{t+H} - o_i^t (to the episode end if sooner) instead: where the opponents and the
    agent will be, which a non-stationary opponent's type decides; ``none``: only the
    KL and, where the critics see z (``critic_z`` not ``none``), the critic shape z, as
    Algorithm 1 writes (preset ``mira-literal``). Default
    ``others_action`` at weight 100: without it the posterior holds nothing the probe can
    find beyond o_i^t (docs/mira.md, "Learning check")."""
    decoder_weight: float = 100.0
    """Weight of the decoder's squared error in the encoder loss."""
    critic_grad: bool = True
    """Where the critics see z (``critic_z`` ``sample`` or ``mean``), the critic loss trains
    the encoder through it (Algorithm 1, line 19); under the default ``critic_z="none"``
    the critics get z = 0 and this has no effect. False: the critics see z detached, so
    only the KL and the decoder shape it (the critic cannot make z a noisy copy of
    features it already has)."""
    z_hold: int = 1
    """Draw a new z every this many env steps of an episode (1: every step, Algorithm 2);
    0: once per episode, at its first step (PEARL-style posterior sampling). The replay
    stores the acting z and its age, so the update infers z from the step it was drawn at."""
    model_warmup_updates: int = 0
    """Updates in which only the world model trains and z is 0 everywhere (acting, critic
    and actor); the encoder starts training after them."""
    beta_anneal_updates: int = 0
    """Ramp beta linearly from 0 to ``beta`` over this many updates after the model warm-up
    (0: beta from the start)."""
    probe_every: int = 2000
    """Refit the latent probe and measure the critic's sensitivity to z every this many
    updates (0: never); metrics ``z/probe_gain``, ``z/critic_sensitivity``."""
    probe_samples: int = 4096
    """Replay transitions per probe (a quarter held out for scoring)."""
    critic_z: Literal["sample", "mean", "none"] = "none"
    """z the critics see (Eq. 11's Q(s, a, z) and Eq. 14's z-bar): a reparameterised sample
    of q(z | tau) (Algorithm 1), or its mean, so that the critic's value is not blurred by
    the posterior's noise while the policy still conditions on a sample (posterior
    sampling for exploration, Section 5.2.2); ``none`` (default): the critics get z = 0,
    so only the actors condition on z (the centralised critic already sees the global
    state) and only the KL and the decoder shape it; a critic that sees z fits it as if it
    were state and learns worse (docs/mira.md). ``sample`` is Algorithm 1's reading
    (preset ``mira-literal``)."""
    act_z: Literal["sample", "mean"] = "sample"
    """z the actors act and train with: a sample of q(z | tau) (Algorithm 2) or its mean, a
    deterministic function of the trajectory (evaluation always uses the mean)."""
    model_every: int = 1
    """Train the world model once every this many RL updates."""
    world_model: Literal["auto", "always"] = "auto"
    """Whether the dynamics ensemble and opponent models train: ``auto`` only where
    something reads them, i.e. z comes from imagined rollouts (``encoder_input`` imagined,
    history+imagined, or real, which imagines at act time); with ``history`` nothing does,
    so they are neither trained nor probed for their k-step error (the update's cost
    without them: docs/mira.md, "Cost"). ``always`` trains them whatever the input (for
    the k-step diagnostics; what every run before this option did). The noise control
    has no world model either way."""
    bootstrap: bool = True
    """Give each ensemble member its own bootstrap resample of every model batch."""
    diagnostics_every: int = 50
    """Compute the k-step prediction error every this many updates (0: never)."""
    model_data: bool = False
    """The world model also makes training data (MAMBPO-style, docs/mira.md "Model
    data"): branched rollouts from real replay windows under the current actors (each
    acting with the z it infers from the start's past), each agent's next observation
    from its own dynamics ensemble (one member per row, a sample) under the rollout's
    joint action, the agents' predictions reconciled into one world (least squares,
    ``VecEnv.state_from_obs``) whose state and observations the transition holds, rewards
    from ``model_reward``; the soft actor-critic then trains on ``real_ratio`` real rows
    and the rest model rows. The world model and the encoder keep training on real
    windows only (so the world model trains whatever ``world_model`` says)."""
    real_ratio: float = 0.1
    """With ``model_data``: fraction of real transitions in every actor-critic batch
    (MAMBPO on MPE: 0.1)."""
    model_rollout_every: int = 1
    """With ``model_data``: vector steps between branched rollouts."""
    model_rollout_batch: int = 256
    """With ``model_data``: start windows per branched rollout, drawn from the replay."""
    model_rollout_length: int = 1
    """With ``model_data``: model steps per branched rollout (MAMBPO's MPE setting: 1);
    z stays the one inferred at the start (a held z), cut at the episode's step limit."""
    model_buffer_size: int = 20_000
    """With ``model_data``: model transitions kept, newest first."""
    model_reward: Literal["model", "rule"] = "model"
    """With ``model_data``: rewards of model transitions from a learned reward model per
    agent, ``r_i(o_i, a, o_i')``, trained with the world model (``model``; it needs nothing
    from the env), or the scenario's reward rule applied to the assembled state (``rule``,
    exact; needs ``VecEnv.reward_rule``)."""
    reward_hidden: tuple[int, ...] = (128, 128)
    """With ``model_data`` and ``model_reward=model``: hidden widths of the reward models."""
    model_first_action: Literal["policy", "replay"] = "policy"
    """With ``model_data``: a branched rollout's first action, a sample of the current
    policy (MAMBPO's default) or the replayed one (later steps always use the policy)."""
    model_step: Literal["sample", "mean"] = "sample"
    """With ``model_data``: a model step's next observations, a draw of each row's member's
    Gaussian (``sample``; MBPO, MAMBPO) or that member's mean (``mean``, no noise). The
    imagined rollouts that produce z follow ``propagation`` whatever this says."""
    model_data_warmup: int = 64
    """With ``model_data``: world-model gradient steps before the first rollout (an
    untrained model's transitions would fill the model buffer; MAMBPO's first round)."""

    def validate(self, where: str = "mira.") -> None:
        check_ints(
            self,
            where,
            {
                "ensemble_size": 1,
                "max_rollout_horizon": 1,
                "horizon_every": 1,
                "latent_dim": 1,
                "encoder_hidden": 1,
                "model_every": 1,
                "diagnostics_every": 0,
                "z_hold": 0,
                "model_warmup_updates": 0,
                "beta_anneal_updates": 0,
                "probe_every": 0,
                "probe_samples": 64,
                "model_rollout_every": 1,
                "model_rollout_batch": 1,
                "model_rollout_length": 1,
                "model_buffer_size": 1,
                "model_data_warmup": 0,
            },
        )
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"{where}real_ratio must be in [0, 1], got {self.real_ratio}")
        check_choice(self, where, "model_reward", ("model", "rule"))
        check_choice(self, where, "model_first_action", ("policy", "replay"))
        check_choice(self, where, "model_step", ("sample", "mean"))
        check_widths(self, where, "reward_hidden")
        if self.model_data and self.encoder_input == "noise":
            raise ValueError(
                f"{where}model_data needs a world model, but encoder_input='noise' has none; "
                "allowed with history, imagined, history+imagined or real"
            )
        check_int_or_auto(self, where, "rollout_horizon")
        if self.rollout_horizon == "auto" and self.encoder_input in ("history", "noise"):
            raise ValueError(
                f"{where}rollout_horizon='auto' picks the imagined rollout's length from the "
                f"model's error, but encoder_input={self.encoder_input!r} imagines nothing; "
                "allowed with imagined, history+imagined or real"
            )
        check_widths(self, where, "model_hidden")
        check_positive(self, where, "lr_model", "lr_encoder", "horizon_threshold")
        check_nonnegative(self, where, "beta", "opponent_rho", "decoder_weight")
        check_choice(self, where, "decoder", (*DECODER_TARGETS, "none"))
        if self.decoder != "none" and self.encoder_input == "noise":
            raise ValueError(
                f"{where}decoder must be 'none' with encoder_input='noise' (no encoder to "
                f"shape), got {self.decoder!r}; set {where}decoder=none, or use --algo masac-noise"
            )
        check_choice(self, where, "latent", ("gaussian", "embedding"))
        check_choice(
            self, where, "propagation", ("random_member", "random_member_mean", "ensemble_mean")
        )
        check_choice(self, where, "opponent_actions", ("sample", "mean"))
        check_choice(self, where, "rollout_z", ("zero", "previous"))
        check_choice(self, where, "target_z", ("current", "next"))
        check_choice(self, where, "act_z", ("sample", "mean"))
        check_choice(self, where, "critic_z", ("sample", "mean", "none"))
        check_choice(self, where, "encoder_input", ENCODER_INPUTS)
        check_choice(self, where, "history_others", HISTORY_OTHERS)
        check_choice(self, where, "world_model", ("auto", "always"))
        if self.latent == "embedding" and self.beta != 0:
            raise ValueError(
                f"{where}beta must be 0 with latent='embedding' (there is no distribution to regularise)"
            )


config_group(
    "mira",
    MIRAConfig,
    "World model, imagined rollouts and latent variable (mira, mira-literal, mira-i, "
    "mira-q, masac-noise).",
)


def take_steps(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Per-row steps of windows: ``x [B, L, ...]``, ``idx [B, K]`` (clamped into range) ->
    ``[B, K, ...]``."""
    rows = torch.arange(x.shape[0], device=x.device)[:, None]
    return x[rows, idx.clamp(0, x.shape[1] - 1)]


@dataclass
class Trajectories:
    """Real steps around the transitions whose z is wanted, ``[B, L, ...]``: replay windows
    in the update, the recent steps of every env at act time. ``anchor [B]`` is the step
    z is inferred at; the action stored there is never shown to the encoder (at act time
    it is not taken yet)."""

    obs: torch.Tensor  # [B, L, N, D]
    action: torch.Tensor  # [B, L, N, A]
    valid: torch.Tensor  # [B, L] bool, step belongs to the anchor's episode
    anchor: torch.Tensor  # [B] long


# Each encoder input is one function (algo, trajectories, z_roll, active) -> (tau [N, B,
# L, F], mask [N|1, B, L] or None). ``z_roll [N, B, Z]`` is the z the actor uses inside an
# imagined rollout (None: the prior mean 0); ``active``: seed-batched, the seeds that
# draw (``Algorithm.seed_noise``).


def imagined_input(algo: MIRA, tr: Trajectories, z_roll: torch.Tensor | None = None, active=None):
    """tau_hat: the real o^t and H steps imagined from it (Algorithm 1, lines 7-8); with
    ``rollout_horizon=auto`` the steps past each agent's own H are masked out."""
    o = take_steps(tr.obs, tr.anchor[:, None])[:, 0].transpose(0, 1)  # [N, B, D]
    if z_roll is None:
        z_roll = o.new_zeros(o.shape[0], o.shape[1], algo.mcfg.latent_dim)
    tau = algo.imagine(o, z_roll, active)  # [N, B, H+1, F]
    if not algo.auto_horizon:
        return tau, None
    steps = torch.arange(tau.shape[2], device=tau.device)
    mask = steps <= algo.agent_horizon[..., None, None]  # [N, 1, H+1] ([S, N, 1, H+1])
    if algo.seeds:  # each seed's agents' own H, on the seeds' rows
        return tau, algo._ungrouped(mask.expand(-1, -1, tau.shape[1] // algo.seeds, -1))
    return tau, mask.expand(-1, tau.shape[1], -1)


def history_input(algo: MIRA, tr: Trajectories, z_roll: torch.Tensor | None = None, active=None):
    """The real past (o^{t-H}, a^{t-H}) .. (o^{t-1}, a^{t-1}), (o^t, 0), masked before the
    episode start: what an agent has seen by the time it acts."""
    h = algo.horizon
    idx = tr.anchor[:, None] + torch.arange(-h, 1, device=tr.anchor.device)  # [B, H+1]
    obs, action = take_steps(tr.obs, idx), take_steps(tr.action, idx)
    valid = take_steps(tr.valid, idx) & (idx >= 0) & (idx < tr.obs.shape[1])
    tau = algo.history_features(obs, action)  # [N, B, H+1, D + N*A]
    # Step t's actions are not taken yet when the agent acts: zero all of them.
    d = obs.shape[-1]
    last = torch.cat((tau[:, :, -1:, :d], torch.zeros_like(tau[:, :, -1:, d:])), dim=-1)
    return torch.cat((tau[:, :, :-1], last), dim=2), valid[None]


def history_imagined_input(
    algo: MIRA, tr: Trajectories, z_roll: torch.Tensor | None = None, active=None
):
    """The real past H steps, then o^t and the H steps imagined from it."""
    past, mask = history_input(algo, tr)
    ahead, keep = imagined_input(algo, tr, z_roll, active)
    n = ahead.shape[0]
    if keep is None:
        keep = torch.ones_like(mask[..., :1]).expand(-1, -1, ahead.shape[2])
    mask = mask[..., :-1].expand(n, -1, -1)
    return torch.cat((past[:, :, :-1], ahead), dim=2), torch.cat(
        (mask, keep.expand(n, -1, -1)), dim=-1
    )


def real_future_input(
    algo: MIRA, tr: Trajectories, z_roll: torch.Tensor | None = None, active=None
):
    """The real window (o^t, a^t) .. (o^{t+H}, a^{t+H}), masked after the episode end."""
    h = algo.horizon
    idx = tr.anchor[:, None] + torch.arange(0, h + 1, device=tr.anchor.device)  # [B, H+1]
    valid = take_steps(tr.valid, idx) & (idx < tr.obs.shape[1])
    tau = algo.trajectory_features(take_steps(tr.obs, idx), take_steps(tr.action, idx))
    return tau, valid[None]


LATENT_INPUTS: dict[str, Callable[..., tuple[torch.Tensor, torch.Tensor | None]]] = {
    "imagined": imagined_input,
    "history": history_input,
    "history+imagined": history_imagined_input,
    "real": real_future_input,
}


# At act time the real future is unknown; ``real`` then acts on an imagined rollout.
def others_action_target(algo: MIRA, windows: Batch, back: int) -> torch.Tensor:
    """``[N, B, (N-1) A]`` the other learning agents' actions a_-i^t."""
    others = algo.other_actions(windows.action[:, back])
    if others is None:
        raise ValueError("others_action needs at least two learning agents")
    return others.flatten(2)


def future_obs_target(algo: MIRA, windows: Batch, back: int) -> torch.Tensor:
    """``[N, B, D]`` o_i^{t+k} - o_i^t with k = H, or the steps left in the episode."""
    h = algo.horizon
    valid = windows.valid_steps()
    last = back + valid[:, back : back + h].sum(1) - 1  # [B] last step in the episode
    rows = torch.arange(windows.obs.shape[0], device=last.device)
    future = windows.next_obs[rows, last] - windows.obs[:, back]  # [B, N, D]
    return future.transpose(0, 1) * algo.dynamics.obs_mask[:, None, :]


#: What a decoder of (o_i^t, z_i) predicts (``decoder``); also the probe's targets.
DECODER_TARGETS = {"others_action": others_action_target, "future_obs": future_obs_target}

ACT_INPUTS = {**LATENT_INPUTS, "real": imagined_input}


class MIRA(MASAC):
    name: ClassVar[str] = "mira"
    # Windows of H + 1 steps (H = 5 by default); the instance property gives the real length.
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=False, window_length=6, seed_batch=True
    )
    config_cls: ClassVar[type] = MIRAConfig

    agent_horizon: torch.Tensor
    obs_index: torch.Tensor  # model data only
    obs_mask: torch.Tensor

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
        super().__init__(
            spec, sac, device=device, compile=False, latent_dim=cfg.latent_dim, seeds=seeds
        )
        self.mcfg = cfg
        # Seed-batched (seeds S > 0, ``Algorithm.seeds``): every per-agent network holds S * N
        # groups (the dynamics S * M * N), seed outermost, and each seed's draws come from
        # its own generator (``seed_noise``, ``seed_draw``).
        stack = max(seeds, 1)
        if cfg.model_data:  # this instance makes model data; the runner reads its capabilities
            # A per-instance override of the class's declaration (a ClassVar to the checker).
            self.capabilities = replace(type(self).capabilities, model_data=True)  # type: ignore[misc]
        n, a, d = spec.num_agents, spec.action_dim, spec.obs_dim
        # Each agent's imagined rollout length: H, or with rollout_horizon=auto its own
        # choice from its model's error (1 until the first choice); checkpointed.
        self.auto_horizon = cfg.rollout_horizon == "auto"
        self.horizon = cfg.max_rollout_horizon if self.auto_horizon else int(cfg.rollout_horizon)
        start = 1 if self.auto_horizon else self.horizon
        shape = (seeds, n) if seeds else (n,)  # [N] ([S, N] seed-batched)
        self.register_buffer("agent_horizon", torch.full(shape, start, dtype=torch.long))
        obs_mask = torch.zeros(n, d)
        for i, width in enumerate(spec.obs_dims):
            obs_mask[i, :width] = 1.0
        self.dynamics = DynamicsEnsemble(
            cfg.ensemble_size, n, d, n * a, cfg.model_hidden, obs_mask, seeds=seeds
        )
        # With a single learning agent there are no opponents to model (a_-i is empty).
        self.opponent = (
            OpponentModel(n, d, a, cfg.model_hidden, *spec.action_box(), seeds=stack)
            if n > 1
            else None
        )
        self.encoder = TrajectoryEncoder(
            stack * n,
            d + n * a,
            cfg.encoder_hidden,
            cfg.latent_dim,
            gaussian=cfg.latent == "gaussian",
        )
        # Decoder p(target | o_i^t, z_i) (``decoder``; DECODER_TARGETS), trained with the encoder.
        width = {"others_action": (n - 1) * a, "future_obs": d}.get(cfg.decoder, 0)
        self.decoder = (
            StackedMLP(stack * n, d + cfg.latent_dim, cfg.model_hidden, width)
            if width > 0
            else None
        )
        # Model data: r_i(o_i, a, o_i') per agent (``model_reward=model``), and where each
        # observation entry sits in the global state, to assemble a predicted state.
        self.reward_model = (
            StackedMLP(stack * n, 2 * d + n * a, cfg.reward_hidden, 1)
            if cfg.model_data and cfg.model_reward == "model"
            else None
        )
        if cfg.model_data:
            index = spec.state_obs_index
            assert index is not None  # check_model_data_spec refused an env without one
            self.register_buffer("obs_index", index.clamp(min=0))  # [N, D]
            self.register_buffer("obs_mask", (index >= 0).float())  # [N, D]
        self._model_steps = 0
        self.to(device)
        model_params = (
            list(self.dynamics.parameters())
            + (list(self.opponent.parameters()) if self.opponent else [])
            + (list(self.reward_model.parameters()) if self.reward_model is not None else [])
        )
        self.model_opt = self.adam(model_params, cfg.lr_model)
        encoder_params = list(self.encoder.parameters()) + (
            list(self.decoder.parameters()) if self.decoder is not None else []
        )
        self.encoder_opt = self.adam(encoder_params, cfg.lr_encoder)
        # The act path's latent (imagine + encode: many small kernels at training's env
        # counts, so dispatch-bound), compiled with the losses under ``compile``. Its draws
        # then come from TorchInductor's generator, not eager's, so compiled runs are not
        # eager runs bit for bit. Seed-batched runs draw from per-seed generators, which
        # the graph cannot hold: those draws break it (``fullgraph`` off).
        self._act_encode_fn = self._act_encode
        if compile:  # MASAC's loss functions, which take z, and the act path's latent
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

    # -------------------------------------------------------------- seed layout
    # Seed-batched, MIRA's row-wise data work (windows, masks, histories, the act state)
    # runs on the seeds' rows side by side, ``[S * B, ...]``, exactly as an ordinary run's
    # on its ``[B, ...]``; the networks take per-seed groups, ``[S, N, B, ...]`` (seed
    # outermost, as the stacked weights). For an ordinary run all three are the identity.
    def _rows(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, B, ...]`` -> ``[S * B, ...]``."""
        return x.flatten(0, 1) if self.seeds else x

    def _seeded(self, x: torch.Tensor) -> torch.Tensor:
        """``[S * B, ...]`` -> ``[S, B, ...]`` (the inverse of ``_rows``)."""
        return x.unflatten(0, (self.seeds, -1)) if self.seeds else x

    def _grouped(self, x: torch.Tensor) -> torch.Tensor:
        """Per agent on rows, ``[N or 1, S * B, ...]`` -> ``[S, N or 1, B, ...]``."""
        return x.unflatten(1, (self.seeds, -1)).transpose(0, 1) if self.seeds else x

    def _ungrouped(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, N, B, ...]`` -> ``[N, S * B, ...]`` (the inverse of ``_grouped``)."""
        return x.transpose(0, 1).flatten(1, 2) if self.seeds else x

    def _normal_rows(self, n: int, rows: int, active=None) -> torch.Tensor:
        """Seed-batched: standard-normal ``[N, rows, Z]``, each seed's rows from its own
        generator (``active``: the seeds that draw)."""
        shape = (self.seeds, n, rows // self.seeds, self.mcfg.latent_dim)
        noise = self.seed_noise(shape, active)
        assert noise is not None  # seed-batched: never None
        return self._ungrouped(noise)

    # ------------------------------------------------------------ window layout
    @property
    def uses_history(self) -> bool:
        return self.mcfg.encoder_input.startswith("history")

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
        if self.mcfg.encoder_input == "noise":
            return 0  # the stored z itself is used
        return self.max_z_age + (self.horizon if self.uses_history else 0)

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
        return {**super().optimizers(), "model": self.model_opt, "encoder": self.encoder_opt}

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
    def trains_world_model(self) -> bool:
        """The world model trains (``world_model``): never for the noise control; with
        ``auto`` only when z is read from imagined rollouts or it makes model data."""
        cfg = self.mcfg
        if cfg.encoder_input == "noise":
            return False
        return cfg.world_model == "always" or cfg.encoder_input != "history" or cfg.model_data

    @property
    def trains_opponent_model(self) -> bool:
        """The opponent models train: with the world model, or alone where only they are
        read (``history_others="predicted"`` on the ``history`` input)."""
        if self.trains_world_model:
            return self.opponent is not None
        return (
            self.opponent is not None
            and self.uses_history
            and self.mcfg.history_others == "predicted"
        )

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
        """Real windows ``obs [B, L, N, D]``, ``actions [B, L, N, A]`` -> ``tau [N, B, L, F]``
        with the others' real actions (the ``real`` input's future window, and
        ``history_others="true"``)."""
        o = obs.movedim(2, 0)  # [N, B, L, D]
        own = actions.movedim(2, 0)  # [N, B, L, A]
        return torch.cat((o, self.joint_of_steps(own, self.other_actions(actions))), dim=-1)

    def history_features(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """What a history input shows of real windows ``obs [B, L, N, D]``, ``actions [B, L,
        N, A]`` -> ``tau [N, B, L, D + N*A]``: agent i's own o_i and a_i, and in the others'
        slots what ``history_others`` allows (0, the opponent model's prediction from o_i,
        or the real actions). The width stays D + N*A whatever it says, so that the
        imagined part of ``history+imagined`` (whose others come from the opponent model)
        lines up with the past."""
        mode = self.mcfg.history_others
        if mode == "true" or self.opponent is None:
            return self.trajectory_features(obs, actions)
        o = obs.movedim(2, 0)  # [N, B, L, D]
        own = actions.movedim(2, 0)  # [N, B, L, A]
        n, b, length, _ = o.shape
        if mode == "none":
            others = own.new_zeros(n, b, length, n - 1, own.shape[-1])
        else:  # predicted: a_-i from o_i only, so the input stays decentralised
            others = self.predicted_others(o.flatten(1, 2)).unflatten(1, (b, length))
        return torch.cat((o, self.joint_of_steps(own, others)), dim=-1)

    @torch.no_grad()
    def predicted_others(self, o: torch.Tensor) -> torch.Tensor:
        """The opponent model's mean actions of the others from each agent's own
        observation: ``o [N, R, D]`` (seed-batched, the seeds' rows) -> ``[N, R, N-1, A]``.
        No gradient: the encoder does not train the opponent model."""
        assert self.opponent is not None
        mean, _ = self.opponent(self._grouped(o))  # [N, R, N-1, A] ([S, N, R_s, N-1, A])
        return self._ungrouped(mean)

    def model_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The world model's input ``[o_i, a_i, a_-i]`` of every agent, ``[N, B, D + N*A]``,
        from ``obs [B, N, D]`` and the joint ``action [B, N, A]`` (own action first)."""
        own, others = action.transpose(0, 1), self.other_actions(action)
        return torch.cat((obs.transpose(0, 1), self.joint_of(own, others)), dim=-1)

    def joint_of_steps(self, own: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        if others is None:
            return own
        return torch.cat((own.unsqueeze(-2), others), dim=-2).flatten(-2)

    @torch.no_grad()
    def imagine(
        self, obs: torch.Tensor, z_roll: torch.Tensor, active: list[bool] | None = None
    ) -> torch.Tensor:
        """Imagined trajectory from real ``obs [N, E, D]`` -> ``tau_hat [N, E, H+1, F]``.

        Step 0 is the real observation; steps 1..H are predicted by the dynamics model
        under the agent's own action (actor with ``z_roll``) and the opponent models' actions.
        Seed-batched: ``obs`` and ``z_roll`` on the seeds' rows (``[N, S * E, ...]``), each
        seed's models on its own rows and its draws from its own generator (``active``:
        the seeds that draw, as in ``Algorithm.seed_noise``); ``tau_hat`` on the rows.
        """
        cfg = self.mcfg
        n, e, _ = obs.shape
        s, a = self.seeds, self.spec.action_dim
        rows = e // max(s, 1)  # each seed's rows
        o = obs
        steps = []
        for k in range(self.horizon + 1):
            x = self._grouped(torch.cat((o, z_roll), dim=-1))  # [N, E, .] ([S, N, E_s, .])
            eps = self.seed_noise((s, n, rows, a), active)  # None: an ordinary run
            own = self._ungrouped(self.actor.sample(x, eps=eps)[0])  # [N, E, A]
            others = None
            if self.opponent is not None:
                mean_only = cfg.opponent_actions == "mean"
                eps = None if mean_only else self.seed_noise((s, n, rows, n - 1, a), active)
                others = self._ungrouped(
                    self.opponent.sample(self._grouped(o), deterministic=mean_only, eps=eps)
                )  # [N, E, N-1, A]
            joint = self.joint_of(own, others)  # [N, E, N*A]
            steps.append(torch.cat((o, joint), dim=-1))
            if k == self.horizon:
                break
            # [M, N, E, D] ([S, M, N, E_s, D] seed-batched): the members' predictions
            mu, std = self.dynamics.predict_delta(self._grouped(torch.cat((o, joint), dim=-1)))
            if cfg.propagation == "ensemble_mean":
                delta = mu.mean(-4)
            else:
                delta, std = self._one_member(mu, std, active)
                if cfg.propagation == "random_member":
                    noise = self.seed_noise(tuple(delta.shape), active)
                    delta = delta + std * (torch.randn_like(delta) if noise is None else noise)
            o = o + self._ungrouped(delta)
        return torch.stack(steps, dim=2)

    def _stacked_call(self, net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
        """A per-agent stacked network (``[S * N]`` groups seed-batched) on rows ``x [N, B,
        in]`` (seed-batched ``[N, S * B, in]``) -> ``[N, B, out]`` (``[S, N, B, out]``)."""
        if not self.seeds:
            return net(x)
        g = self._grouped(x)  # [S, N, B, in]
        return net(g.reshape(-1, *g.shape[-2:])).view(*g.shape[:-1], -1)

    def _one_member(
        self, mu: torch.Tensor, std: torch.Tensor, active: list[bool] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A random member's prediction for every agent and row (TS-inf propagation):
        ``mu, std [M, N, E, D]`` -> ``[N, E, D]`` each (seed-batched ``[S, M, N, E_s, D]`` ->
        ``[S, N, E_s, D]``, each seed's choice from its own generator)."""
        if not self.seeds:
            m, n, e, d = mu.shape
            member = torch.randint(0, m, (1, n, e, 1), device=mu.device).expand(1, n, e, d)
            return mu.gather(0, member)[0], std.gather(0, member)[0]
        s, m, n, e, d = mu.shape
        drawn = self.seed_randint(m, (s, 1, n, e, 1), active)
        assert drawn is not None  # seed-batched: never None
        member = drawn.expand(s, 1, n, e, d)
        return mu.gather(1, member)[:, 0], std.gather(1, member)[:, 0]

    def encode(
        self,
        tau: torch.Tensor,
        mask: torch.Tensor | None = None,
        sample: bool = True,
        active: list[bool] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """``tau [N, B, L, F]`` -> (z [N, B, Z], mean, logvar); embedding: z = mean, logvar None.

        Seed-batched: ``tau`` on rows ``[N, S * B, L, F]``, outputs ``[S, N, B, Z]``;
        ``active`` (the seeds that draw a sample) as in ``Algorithm.seed_noise``."""
        mean, logvar = self.encoder(
            self._grouped(tau), None if mask is None else self._grouped(mask)
        )
        if logvar is None:
            return mean, mean, None
        if not sample:
            return mean, mean, logvar
        eps = self.seed_noise(tuple(mean.shape), active)
        noise = torch.randn_like(mean) if eps is None else eps
        std = seedwise(self.seeds)(torch.exp, 0.5 * logvar)  # (``nn.per_seed``)
        return mean + std * noise, mean, logvar

    def infer(
        self,
        tr: Trajectories,
        inputs: dict,
        sample: bool = True,
        z_roll: torch.Tensor | None = None,
        active: list[bool] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """z for every row of ``tr`` from the configured encoder input -> (z, mean, logvar),
        each ``[N, B, Z]`` (seed-batched: rows in, ``[S, N, B, Z]`` out). ``z_roll``
        replaces the prior mean inside an imagined rollout."""
        tau, mask = inputs[self.mcfg.encoder_input](self, tr, z_roll, active)
        return self.encode(tau, mask, sample=sample, active=active)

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
            active = self._seeded(draw).any(1).tolist() if self.seeds else None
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
        if not deterministic:
            if self.seeds:  # [S, 2]: each seed's own statistics
                zs = self._grouped(z).flatten(1)
                self._z_stats.append(torch.stack((zs.abs().mean(1), zs.std(1)), dim=-1))
            else:
                self._z_stats.append(torch.stack((z.abs().mean(), z.std())))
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
        if not self.latent_on or (cfg.encoder_input == "noise" and deterministic):
            return obs.new_zeros(n, e, cfg.latent_dim)
        if cfg.encoder_input == "noise":
            if self.seeds:
                return self._normal_rows(n, e, active)
            return torch.randn(n, e, cfg.latent_dim, device=obs.device, dtype=obs.dtype)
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
        z, _, _ = self.infer(
            tr,
            ACT_INPUTS,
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
        self, windows: Batch, k: int, sample: bool = True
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
        if self.mcfg.encoder_input == "noise":
            b, n = windows.obs.shape[0], self.spec.num_agents
            if self.seeds:
                fresh = self._normal_rows(n, b)
            else:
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
        return self.infer(tr, LATENT_INPUTS, sample=sample)

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        if windows is None or windows.valid is None:
            raise ValueError("mira needs padded replay windows (the runner provides them)")
        cfg = self.mcfg
        metrics: dict[str, torch.Tensor] = {}
        # Seed-batched: ``batch`` [S, B, ...] goes to the soft actor-critic as it is; the
        # windows' work runs on the seeds' rows (``_rows``) and z comes back [S, N, B, Z].
        windows = windows.map(self._rows)
        latent_on = self.latent_on  # this update is past the world-model warm-up
        self._updates += 1
        back = self.window_back
        learn_z = cfg.encoder_input != "noise" and latent_on
        # ``real``: the windows' own transitions, on which the world model and the encoder
        # train. ``batch`` is the actor-critic's: the same rows, or (model data) the first
        # of them followed by model rows, which carry the z they were rolled out with.
        real = windows.step(back)
        from_model = batch.extra.get("from_model")  # [B] ([S, B]) bool, or None

        # World model (Algorithm 1, lines 13 and 17): dynamics NLL (Eq. 7) and opponent loss
        # (Eq. 9), where anything reads it (``trains_world_model``).
        if self._updates % cfg.model_every == 0:
            if self.trains_world_model:
                metrics.update(self._model_step(real))
            elif self.trains_opponent_model:  # history_others=predicted: nothing reads dynamics
                metrics.update(self._model_step(real, dynamics=False))

        # z of each transition from the same kind of trajectory it was acted on with
        # (LATENT_INPUTS); the input normaliser learns from the real step t.
        kl = batch.reward.new_zeros(batch.reward.shape[:-2])  # scalar ([S] seed-batched)
        mean = logvar = None
        if not latent_on:  # world-model warm-up: z is 0, as at act time
            z = real.obs.new_zeros(self.spec.num_agents, real.obs.shape[0], cfg.latent_dim)
            z = self._grouped(z)
            z_q = z_next = z
        else:
            if learn_z:
                step_features = (
                    self.history_features if self.uses_history else self.trajectory_features
                )
                features = step_features(real.obs[:, None], real.action[:, None])
                grouped = self._grouped(features[:, :, 0])  # [N, B, F] ([S, N, B, F])
                self.encoder.in_norm.update(grouped.reshape(-1, *grouped.shape[-2:]))
            z, mean, logvar = self.latent_at(windows, back)
            if mean is not None and logvar is not None:  # (a Gaussian z has both)
                kl = kl_to_standard_normal(mean, logvar, self.seeds).mean(-1).sum(-1)
            use_mean = cfg.critic_z == "mean" and mean is not None
            z_q = mean if use_mean and mean is not None else z  # what the critics see
            if not cfg.critic_grad:
                z_q = z_q.detach()
            z_next = z_q  # target_z="current": the transition's own z
            if cfg.critic_z == "none":  # z for the actors only; a constant for the critics
                z_q = z_next = torch.zeros_like(z)
            elif cfg.target_z == "next":
                with torch.no_grad():
                    nxt, _, _ = self.latent_at(windows, back + 1, sample=not use_mean)
                # A transition that ended its episode has no next step: keep its own z.
                going = self._grouped(windows.valid_steps()[:, back + 1][None, :, None])
                z_next = torch.where(going, nxt, z_q)
        z_next = z_next.detach()
        z_pi = mean if cfg.act_z == "mean" and mean is not None else z  # what the actors use
        if from_model is not None:
            # Model rows: the z their rollout acted with, held over the step (so also the
            # target's); the critics see it unless critic_z=none.
            # A selection, row by row (each seed of a seed-batched run has its own mix).
            z_m = self._grouped(self._rows(batch.extra["z"]).transpose(0, 1))  # [N, B, Z]
            z_m_q = torch.zeros_like(z_m) if cfg.critic_z == "none" else z_m
            model_row = self._grouped(self._rows(from_model)[None, :, None])  # [1, B, 1]
            z_q = torch.where(model_row, z_m_q, z_q)
            z_next = torch.where(model_row, z_m_q, z_next)
            z_pi = torch.where(model_row, z_m, z_pi)

        # Critic with z (gradient flows into the encoder) plus beta * KL (Eq. 10-12, Algorithm 1 line 19).
        eps_next = self.seed_noise(self._noise_shape(batch.next_obs))  # None: an ordinary run
        critic_loss, q_mean = self._critic_loss_fn(
            batch.state,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.next_state,
            batch.terminated,
            z_q,
            z_next,
            **({} if eps_next is None else {"eps": eps_next}),
        )
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        beta = self.current_beta() if latent_on else 0.0
        encoder_loss = beta * kl
        if self.decoder is not None and learn_z:
            # ELBO likelihood term: z should explain what the others do (will do).
            target = self._grouped(DECODER_TARGETS[cfg.decoder](self, windows, back))
            pred = self.decoder(torch.cat((self._grouped(real.obs.transpose(0, 1)), z), dim=-1))
            decoder_loss = ((pred - target) ** 2).mean(-1).mean(-1).sum(-1)  # [N, B, width]
            encoder_loss = encoder_loss + cfg.decoder_weight * decoder_loss
            metrics["losses/decoder"] = decoder_loss.detach() / self.spec.num_agents
        (critic_loss + encoder_loss).sum().backward()  # seed-batched: each seed's own gradient
        self._clip(self.critic.parameters())
        self.critic_opt.step()
        if learn_z:
            self.encoder_opt.step()

        # Actor and temperature (Eq. 13-14) with z detached (z-bar), as in MASAC. The actor
        # trains on the z it acts with: a posterior sample, or its mean under act_z="mean".
        metrics.update(
            self._actor_step(batch.obs, batch.state, batch.action, z_pi.detach(), z_q.detach())
        )
        polyak_update(self.critic_target, self.critic, self.cfg.tau)

        n = self.spec.num_agents
        if self.seeds:  # every metric per seed, [S]
            spread = (0.5 * logvar).exp() if logvar is not None else z
            z_spread = (
                spread.flatten(1).mean(1) if logvar is not None else spread.flatten(1).std(1)
            ).detach()
            beta_metric = torch.full((self.seeds,), float(beta), device=critic_loss.device)
        else:
            z_spread = (
                (0.5 * logvar).exp().mean().detach() if logvar is not None else z.std().detach()
            )
            beta_metric = torch.tensor(float(beta), device=critic_loss.device)
        metrics.update(
            {
                "losses/critic": critic_loss.detach() / n,
                "losses/kl": kl.detach() / n,
                "charts/q": q_mean,
                "charts/beta": beta_metric,
                "charts/z_posterior_std": z_spread,
            }
        )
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

    @torch.no_grad()
    def _choose_horizons(self, ahead: Batch) -> None:
        """``rollout_horizon=auto``: each agent's H from its k-step error on the real
        windows ``ahead`` (starting at the sampled transitions), judged against its
        observations' variance (``diagnostics.select_horizon``)."""
        errors = k_step_errors(self, ahead, self.horizon, per_agent=True)  # [H, N] ([S, H, N])
        first = self._seeded(ahead.obs[:, 0])  # [B, N, D] ([S, B, N, D])
        scale = observation_scale(first, self.dynamics.obs_mask)  # [N] ([S, N])
        self.agent_horizon.copy_(select_horizon(errors, scale, self.mcfg.horizon_threshold))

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

    def _model_step(self, batch: Batch, dynamics: bool = True) -> dict[str, torch.Tensor]:
        """One world-model gradient step on the real transitions ``batch`` (seed-batched: on
        the seeds' rows, each seed's models on its own, metrics ``[S]``). ``dynamics=False``:
        the opponent models only (Adam skips the parameters that get no gradient)."""
        cfg = self.mcfg
        o = batch.obs.transpose(0, 1)  # [N, B, D]
        others = self.other_actions(batch.action)  # [N, B, N-1, A]
        if not dynamics:
            assert self.opponent is not None and others is not None
            opp_loss, per_agent = self.opponent.loss(
                self._grouped(o), self._grouped(others), cfg.opponent_rho
            )
            self.model_opt.zero_grad(set_to_none=True)
            opp_loss.backward()
            self.model_opt.step()
            self._model_steps += 1
            out = {"losses/opponent": per_agent.mean(-1)}
            for i, name in enumerate(self.spec.agents):
                out[f"losses/opponent/{name}"] = per_agent[..., i]
            return out
        x = self.model_input(batch.obs, batch.action)  # [N, B, D + N*A]
        x_rows, delta = x, batch.next_obs.transpose(0, 1) - o
        # Seed-batched, the models take [S, N, B, ...] (for an ordinary run: as they are),
        # contiguous, so that the reductions over B run alike whatever S is (at S = 1 the
        # grouped view keeps the rows' strides, at S > 1 it is a copy).
        if self.seeds:
            x, delta = self._grouped(x).contiguous(), self._grouped(delta).contiguous()
        self.dynamics.in_norm.update(x.reshape(-1, *x.shape[-2:]))
        self.dynamics.out_norm.update(delta.reshape(-1, *delta.shape[-2:]))
        b, m = x.shape[-2], cfg.ensemble_size
        member_index = None
        if cfg.bootstrap and self.seeds:  # [S, M, B]: each seed's resample from its generator
            member_index = self.seed_randint(b, (self.seeds, m, b))
        elif cfg.bootstrap:
            member_index = torch.randint(0, b, (m, b), device=x.device)
        dyn_loss, nll = self.dynamics.loss(x, delta, member_index)  # nll [N] ([S, N])
        loss = dyn_loss
        out = {"losses/dynamics_nll": nll.mean(-1)}
        if self.opponent is not None and others is not None:  # (others: None without one)
            opp_loss, per_agent = self.opponent.loss(
                self._grouped(o), self._grouped(others), cfg.opponent_rho
            )  # per_agent [N] ([S, N])
            loss = loss + opp_loss
            out["losses/opponent"] = per_agent.mean(-1)
            for i, name in enumerate(self.spec.agents):
                out[f"losses/opponent/{name}"] = per_agent[..., i]
        if self.reward_model is not None:  # r_i(o_i, a, o_i'), squared error
            xr = torch.cat((x_rows, batch.next_obs.transpose(0, 1)), dim=-1)  # [N, B, in]
            r_pred = self._stacked_call(self.reward_model, xr)[..., 0]  # [N, B] ([S, N, B])
            r = self._grouped(batch.reward.transpose(0, 1))
            reward_loss = ((r_pred - r) ** 2).mean(-1).sum(-1)  # scalar ([S])
            loss = loss + reward_loss.sum()
            out["losses/reward_model"] = reward_loss.detach() / self.spec.num_agents
        self.model_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.model_opt.step()
        self._model_steps += 1
        return out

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

    def state_of(self, obs: torch.Tensor) -> torch.Tensor:
        """The global state ``[B, S]`` of the world the agents' observations ``obs [B, N, D]``
        describe (``EnvSpec.state_from_obs``: least squares where they disagree)."""
        return self.spec.state_from_obs(obs)

    def observations_of(self, state: torch.Tensor) -> torch.Tensor:
        """The learners' (padded) observations ``[B, N, D]`` in a global state ``[B, S]``."""
        return state[:, self.obs_index] * self.obs_mask

    def predict_next_obs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every agent's next observation ``[B, N, D]`` from its own dynamics ensemble, under
        the joint ``action [B, N, A]``: a sample of one member per row (its mean with
        ``model_step="mean"``), the same member for every agent of a row
        (``DynamicsEnsemble.sample_one_member``). Seed-batched: on the
        seeds' rows, each seed's rows dealt to its members from its own generator."""
        x = self.model_input(obs, action)  # [N, B, D + N*A]
        sample = self.mcfg.model_step == "sample"
        if not self.seeds:
            return obs + self.dynamics.sample_one_member(x, sample=sample).transpose(0, 1)
        s, n, rows = self.seeds, self.spec.num_agents, x.shape[1] // self.seeds
        m = self.mcfg.ensemble_size
        perm = self.seed_randperm(rows)
        noise = self.seed_noise((s, m, n, -(-rows // m), self.spec.obs_dim)) if sample else None
        x = self._grouped(x).contiguous()
        delta = self.dynamics.sample_one_member(x, perm, noise, sample=sample)
        return obs + self._ungrouped(delta).transpose(0, 1)

    def model_rewards(self, obs, action, next_obs, next_state) -> torch.Tensor:
        """``[B, N]`` rewards of model transitions (``model_reward``); seed-batched on the
        seeds' rows, each seed's reward models on its own."""
        if self.reward_model is None:
            return self.spec.reward_rule(next_state)
        x = torch.cat((self.model_input(obs, action), next_obs.transpose(0, 1)), dim=-1)
        r = self._stacked_call(self.reward_model, x)[..., 0]  # [N, B] ([S, N, B])
        return self._ungrouped(r).transpose(0, 1)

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
        seed = {}
        if self.seeds:
            rows_s = b // self.seeds
            seed["seed"] = torch.arange(self.seeds, device=t.device).repeat_interleave(rows_s)
        obs, state, rows = first.obs, first.state, []
        for j in range(cfg.model_rollout_length):
            if j == 0 and cfg.model_first_action == "replay":
                action = first.action
            else:  # [B, N, A]: a sample of every current policy
                x = self._grouped(torch.cat((obs.transpose(0, 1), z), dim=-1))
                eps = self.seed_noise(
                    (self.seeds, n, b // max(self.seeds, 1), self.spec.action_dim)
                )
                action = self._ungrouped(self.actor.sample(x, eps=eps)[0]).transpose(0, 1)
            # Each agent predicts its own next observation; they overlap (every predator
            # sees the prey), so they are reconciled into one world, whose state the
            # critic gets and whose observations the actors get: consistent, as real data.
            next_state = self.state_of(self.predict_next_obs(obs, action))
            next_obs = self.observations_of(next_state)
            reward = self.model_rewards(obs, action, next_obs, next_state)
            rows.append(
                rollout_step(
                    obs,
                    state,
                    action,
                    reward,
                    next_obs,
                    next_state,
                    t + j,
                    limit,
                    extra={"z": z.transpose(0, 1), **seed},
                )
            )
            obs, state = next_obs, next_state
        made = cat_batches(rows)
        return split_rows(made, "seed", self.seeds) if self.seeds else made


register_targets(MIRA, DECODER_TARGETS)
register(
    "mira",
    MIRA,
    group="mira",
    reads=("masac",),
    summary="world model, imagined rollouts, Gaussian z with KL bottleneck",
)
register(
    "mira-literal",
    MIRA,
    group="mira",
    preset=(
        ("encoder_input", "imagined"),
        ("target_z", "current"),
        ("z_hold", 1),
        ("critic_z", "sample"),
        ("decoder", "none"),
    ),
    reads=("masac",),
    summary="MIRA as Algorithms 1-2 read literally: z from imagined rollouts, redrawn every "
    "step, the transition's own z in the Bellman target",
)
register(
    "mira-i",
    MIRA,
    group="mira",
    preset=(("beta", 0.0),),
    reads=("masac",),
    summary="MIRA with beta = 0 (no information bottleneck)",
)
register(
    "mira-q",
    MIRA,
    group="mira",
    preset=(("latent", "embedding"), ("beta", 0.0)),
    reads=("masac",),
    summary="MIRA with a real-valued LSTM embedding instead of q(z | tau)",
)
register(
    "masac-noise",
    MIRA,
    group="mira",
    # target_z fixed as in every measured run of the control (for noise either is a draw
    # independent of the state).
    preset=(
        ("encoder_input", "noise"),
        ("beta", 0.0),
        ("target_z", "current"),
        ("critic_z", "sample"),
        ("decoder", "none"),
    ),
    reads=("masac",),
    summary="MASAC with an N(0, I) input of z's shape, drawn as MIRA draws z (the null control)",
)
