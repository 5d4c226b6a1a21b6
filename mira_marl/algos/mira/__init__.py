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

What z is inferred from is one context source per ``encoder_input`` (``sources.SOURCES``),
used both at act time and in the update. ``z_hold`` keeps a drawn z for K env steps; the
replay stores its age, so the update re-infers z from the step it was drawn at.

The soft actor-critic losses are MASAC's (``mira_marl.algos.masac``), which take z. The
ablations are presets of this class: ``mira-literal`` (Algorithms 1-2 as written),
``mira-i`` (beta = 0), ``mira-q`` (a deterministic
LSTM embedding instead of q(z | tau)) and the null control ``masac-noise`` (z ~ N(0, I),
no world model). All networks are stacked over agents (and ensemble members); the only
Python loops run over the H rollout steps.

The parts, one module each: ``config`` (``MIRAConfig``, the ``--mira.*`` settings),
``sources`` (the context sources), ``routing`` (where z goes in the update), ``targets``
(the decoder's targets), ``layout`` (the seed layout), ``world_model`` (``WorldModel``:
fitting, imagining, model steps) and ``algorithm`` (the ``MIRA`` class). This module registers the presets.
"""

from __future__ import annotations

from mira_marl.algos.mira.algorithm import MIRA, Posterior, RoutedZ
from mira_marl.algos.mira.config import DECODER_NAMES, HISTORY_OTHERS, MIRAConfig
from mira_marl.algos.mira.routing import ZRoute, route_z
from mira_marl.algos.mira.sources import (
    ACT_INPUTS,
    ENCODER_INPUTS,
    LATENT_INPUTS,
    SOURCES,
    ContextSource,
    Trajectories,
    history_imagined_input,
    history_input,
    imagined_input,
    real_future_input,
    take_steps,
)
from mira_marl.algos.mira.targets import (
    DECODER_TARGETS,
    PROBE_TARGETS,
    future_obs_target,
    opponent_motion_target,
    others_action_target,
)
from mira_marl.algos.probes import register_targets
from mira_marl.algos.registry import Ablation, register

__all__ = [
    "ACT_INPUTS",
    "DECODER_NAMES",
    "DECODER_TARGETS",
    "ENCODER_INPUTS",
    "HISTORY_OTHERS",
    "LATENT_INPUTS",
    "MIRA",
    "SOURCES",
    "ContextSource",
    "MIRAConfig",
    "Posterior",
    "RoutedZ",
    "Trajectories",
    "ZRoute",
    "future_obs_target",
    "history_imagined_input",
    "history_input",
    "imagined_input",
    "opponent_motion_target",
    "others_action_target",
    "real_future_input",
    "route_z",
    "take_steps",
]

register_targets(MIRA, PROBE_TARGETS)
register(
    "mira",
    MIRA,
    group="mira",
    reads=("masac",),
    summary="world model, imagined rollouts, Gaussian z with KL bottleneck",
    ablation=Ablation(order=5, world_model=True, latent="Gaussian q(z | tau)", kl="beta"),
    compile_checked=True,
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
    ablation=Ablation(
        order=4,
        world_model=True,
        latent="Gaussian q(z | tau)",
        kl="0 (no bottleneck)",
        ablation_only=True,
    ),
)
register(
    "mira-q",
    MIRA,
    group="mira",
    preset=(("latent", "embedding"), ("beta", 0.0)),
    reads=("masac",),
    summary="MIRA with a real-valued LSTM embedding instead of q(z | tau)",
    ablation=Ablation(
        order=3, world_model=True, latent="real-valued LSTM embedding", ablation_only=True
    ),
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
    compile_checked=True,
)
