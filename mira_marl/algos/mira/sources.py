"""Context sources: what z is inferred from (``encoder_input``), one small named object per
reading, each declaring what it needs (the world model, the past window, the real future,
an act state of recent steps) so that the algorithm asks the source instead of branching
on the setting's string. The trajectory functions build ``tau`` from real steps; the
algorithm supplies the world model and the features."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from mira_marl.algos.mira.algorithm import MIRA

ENCODER_INPUTS = ("imagined", "real", "history", "history+imagined", "noise")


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
    # Seed-batched, each seed's agents' own H, on the seeds' rows.
    rows = algo.layout.per_seed(tau.shape[1])
    return tau, algo.layout.ungrouped(mask.expand(*mask.shape[:-2], rows, -1))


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


#: (algo, trajectories, z_roll, active) -> (tau [N, B, L, F], mask [N|1, B, L] or None).
InputFn = Callable[..., tuple[torch.Tensor, torch.Tensor | None]]


@dataclass(frozen=True)
class ContextSource:
    """One reading of ``encoder_input``: how tau is built in the update (from replay
    windows) and at act time (from the envs' recent steps), and what that needs."""

    name: str
    update_input: InputFn | None
    """tau from the replay windows around a transition; None: no encoder, the update
    reads the z stored at act time (the noise control)."""
    act_input: InputFn | None
    """tau from what an agent has at act time; None: z ~ N(0, I) is drawn instead."""
    reads_history: bool
    """Reads the real past window (H steps back): the replay windows reach H further
    back, the act state keeps the last H + 1 steps, and the update's input normaliser
    sees history features."""
    imagines: bool
    """Reads rollouts imagined with the world model (in the update or at act time): the
    dynamics ensemble must train, and ``rollout_horizon=auto`` can pick their length."""
    looks_ahead: bool
    """Reads the real future window o^t..o^{t+H} in the update (the windows hold it for
    every source: the k-step diagnostics read it too)."""

    @property
    def encodes(self) -> bool:
        """An encoder q(z | tau) infers z (False: z is noise, no encoder to train)."""
        return self.update_input is not None

    @property
    def has_world_model(self) -> bool:
        """The instance has a world model to train (only the noise control has none)."""
        return self.encodes

    def steps_back(self, horizon: int) -> int:
        """Real steps before the acting z's step that tau reads."""
        return horizon if self.reads_history else 0

    def steps_ahead(self, horizon: int) -> int:
        """Real steps after the transition's step that tau reads in the update."""
        return horizon if self.looks_ahead else 0

    def window_back(self, horizon: int, max_z_age: int) -> int:
        """Replay window steps before the sampled transition: back to the step its z was
        drawn at (the stored age), and the past window before that. The noise control
        reads the stored z itself."""
        if not self.encodes:
            return 0
        return max_z_age + self.steps_back(horizon)

    def trains_world_model(self, world_model: str, model_data: bool) -> bool:
        """The dynamics ensemble trains: never without one; with ``world_model=auto``
        only where something reads it (imagined rollouts, model data)."""
        if not self.has_world_model:
            return False
        return world_model == "always" or self.imagines or model_data


# At act time the real future is unknown; ``real`` then acts on an imagined rollout.
SOURCES: dict[str, ContextSource] = {
    "imagined": ContextSource(
        "imagined",
        imagined_input,
        imagined_input,
        reads_history=False,
        imagines=True,
        looks_ahead=False,
    ),
    "real": ContextSource(
        "real",
        real_future_input,
        imagined_input,
        reads_history=False,
        imagines=True,
        looks_ahead=True,
    ),
    "history": ContextSource(
        "history",
        history_input,
        history_input,
        reads_history=True,
        imagines=False,
        looks_ahead=False,
    ),
    "history+imagined": ContextSource(
        "history+imagined",
        history_imagined_input,
        history_imagined_input,
        reads_history=True,
        imagines=True,
        looks_ahead=False,
    ),
    "noise": ContextSource(
        "noise", None, None, reads_history=False, imagines=False, looks_ahead=False
    ),
}
assert tuple(SOURCES) == ENCODER_INPUTS

#: Each reading's update input and act input by name (what z is inferred from).
LATENT_INPUTS: dict[str, InputFn] = {
    k: s.update_input for k, s in SOURCES.items() if s.update_input is not None
}
ACT_INPUTS: dict[str, InputFn] = {
    k: s.act_input for k, s in SOURCES.items() if s.act_input is not None
}


def source_of(encoder_input: Any) -> ContextSource | None:
    """The context source of an ``encoder_input`` value (None for one that is not)."""
    return SOURCES.get(encoder_input) if isinstance(encoder_input, str) else None
