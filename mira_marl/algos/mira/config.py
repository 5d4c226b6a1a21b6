"""MIRA's settings (``--mira.*``): one flat dataclass, since every field is a command-line
flag and a key of the saved config.json; the comments group the fields by concept, in the
order the flags have always been listed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from mira_marl.algos.mira.sources import ENCODER_INPUTS, source_of
from mira_marl.algos.registry import config_group
from mira_marl.core.validation import (
    check_choice,
    check_int_or_auto,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)

HISTORY_OTHERS = ("none", "predicted", "true")
#: What a decoder of (o_i^t, z_i) can predict (``decoder``; ``targets.DECODER_TARGETS``).
DECODER_NAMES = ("others_action", "future_obs", "opponent_motion")


@dataclass
class MIRAConfig:
    """MIRA's own settings (the soft actor-critic ones are the masac group's), in groups:
    the context source, the latent z (encoder, decoder, schedule and probes), z routing,
    the world model, imagined rollouts and model data. Every setting is ``mira.<field>``
    on the command line, in a config file and in a sweep."""

    # -- Context source (``sources.SOURCES``): what z is inferred from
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
    # -- Latent z: encoder q(z | tau) and its KL bottleneck
    latent_dim: int = 8
    """Dimension of z."""
    encoder_hidden: int = 128
    """LSTM hidden size of the encoder (Table 1's inference module)."""
    beta: float = 0.1
    """Weight of KL(q(z | tau) || N(0, I)) in the encoder loss (Eq. 10); mira-i sets 0."""
    latent: Literal["gaussian", "embedding"] = "gaussian"
    """z ~ q(z | tau) Gaussian (mira) or a real-valued LSTM embedding (mira-q)."""
    # -- Latent z: decoder term that shapes it
    decoder: Literal["none", "others_action", "future_obs", "opponent_motion"] = "others_action"
    """An extra term that shapes z: ``others_action`` also trains the encoder (through z) to
    predict the other learning agents' actions a_-i^t from (o_i^t, z_i), squared error
    weighted by ``decoder_weight``: the likelihood term of an ELBO whose KL is Eq. 10, in
    the manner of LIAM (opponent-representation decoders); ``future_obs`` predicts
    o_i^{t+H} - o_i^t (to the episode end if sooner) instead: where the opponents and the
    agent will be, which a non-stationary opponent's type decides; ``opponent_motion``
    predicts the non-learning agents' velocities at t+1 (the scripted prey's: what it did
    at t, which its hidden type decides), read off the replay's next state
    (``EnvSpec.opponent_motion``; training-time information, never an actor's input);
    ``none``: only the
    KL and, where the critics see z (``critic_z`` not ``none``), the critic shape z, as
    Algorithm 1 writes (preset ``mira-literal``). Default
    ``others_action`` at weight 100: without it the posterior holds nothing the probe can
    find beyond o_i^t (docs/mira.md, "Learning check")."""
    decoder_weight: float = 100.0
    """Weight of the decoder's squared error in the encoder loss."""
    # -- Latent z: schedule and probes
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
    # -- z routing (``routing.route_z``): the Bellman target's z
    target_z: Literal["current", "next"] = "next"
    """z in the Bellman target: ``next``, inferred at t+1 from the same kind of trajectory
    (default: a z that encodes o^t paired with s^{t+1} is an input the target critic never
    trains on; docs/mira.md, "Learning check"), or ``current``, the transition's own z
    (detached), as Algorithm 1 reads literally (preset ``mira-literal``)."""
    # -- z routing: what the critics and the actors see
    critic_z: Literal["sample", "mean", "none"] = "none"
    """z the critics see (Eq. 11's Q(s, a, z) and Eq. 14's z-bar): a reparameterised sample
    of q(z | tau) (Algorithm 1), or its mean, so that the critic's value is not blurred by
    the posterior's noise while the policy still conditions on a sample (posterior
    sampling for exploration, Section 5.2.2); ``none`` (default): the critics get z = 0,
    so only the actors condition on z (the centralised critic already sees the global
    state) and only the KL and the decoder shape it (why this is the default:
    docs/mira.md). ``sample`` is Algorithm 1's reading (preset ``mira-literal``)."""
    act_z: Literal["sample", "mean"] = "sample"
    """z the actors act and train with: a sample of q(z | tau) (Algorithm 2) or its mean, a
    deterministic function of the trajectory (evaluation always uses the mean)."""
    # -- z routing: whether the critic loss trains the encoder
    critic_grad: bool = True
    """Where the critics see z (``critic_z`` ``sample`` or ``mean``), the critic loss trains
    the encoder through it (Algorithm 1, line 19); under the default ``critic_z="none"``
    the critics get z = 0 and this has no effect. False: the critics see z detached, so
    only the KL and the decoder shape it (the critic cannot make z a noisy copy of
    features it already has)."""
    # -- World model: dynamics ensemble and opponent models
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
    # -- World model: training schedule and diagnostics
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
    # -- Imagined rollouts: their length H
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
    # -- Imagined rollouts: how each step is drawn
    propagation: Literal["random_member", "random_member_mean", "ensemble_mean"] = "random_member"
    """Next imagined observation: a sample from one member drawn at random per step, env
    and agent; that member's mean; or the mean over members."""
    opponent_actions: Literal["sample", "mean"] = "sample"
    """Other agents' imagined actions: samples of the opponent models, or their means."""
    rollout_z: Literal["zero", "previous"] = "zero"
    """z the actor uses inside a rollout: the prior mean 0, or the z chosen at the previous step."""
    # -- Model data (MAMBPO-style branched rollouts)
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
        source = source_of(self.encoder_input)  # None: not a reading (check_choice says so)
        if self.model_data and source is not None and not source.has_world_model:
            raise ValueError(
                f"{where}model_data needs a world model, but encoder_input='noise' has none; "
                "allowed with history, imagined, history+imagined or real"
            )
        check_int_or_auto(self, where, "rollout_horizon")
        if self.rollout_horizon == "auto" and source is not None and not source.imagines:
            raise ValueError(
                f"{where}rollout_horizon='auto' picks the imagined rollout's length from the "
                f"model's error, but encoder_input={self.encoder_input!r} imagines nothing; "
                "allowed with imagined, history+imagined or real"
            )
        check_widths(self, where, "model_hidden")
        check_positive(self, where, "lr_model", "lr_encoder", "horizon_threshold")
        check_nonnegative(self, where, "beta", "opponent_rho", "decoder_weight")
        check_choice(self, where, "decoder", (*DECODER_NAMES, "none"))
        if self.decoder != "none" and source is not None and not source.encodes:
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
