"""What a decoder of (o_i^t, z_i) predicts (``decoder``), which also are the latent
probe's targets: the terms of the ELBO's likelihood that shape z."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from mira_marl.core.buffers import Batch

if TYPE_CHECKING:
    from mira_marl.algos.mira.algorithm import MIRA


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
    return future.transpose(0, 1) * algo.world_model.obs_mask[:, None, :]


def opponent_motion_target(algo: MIRA, windows: Batch, back: int) -> torch.Tensor:
    """``[N, B, 2K]`` the K non-learning agents' velocities at t+1 (what they did at t),
    read off the next state (``EnvSpec.opponent_motion``), the same target for every
    learner."""
    motion = algo.spec.opponent_motion
    if motion is None:
        raise ValueError("opponent_motion needs an env whose state gives its opponents' motion")
    velocity = motion(windows.next_state[:, back])  # [B, K, 2]
    return velocity.flatten(1)[None].expand(algo.spec.num_agents, -1, -1)


def opponent_motion_width(spec) -> int:
    """2K: the width of ``opponent_motion_target`` (0 where the env gives no motion)."""
    if spec.opponent_motion is None:
        return 0
    return int(spec.opponent_motion(torch.zeros(1, spec.state_dim)).flatten(1).shape[1])


#: What the latent is probed for (``probes.register_targets``), each also a decoder target.
PROBE_TARGETS = {"others_action": others_action_target, "future_obs": future_obs_target}
#: What a decoder of (o_i^t, z_i) predicts (``decoder``).
DECODER_TARGETS = {**PROBE_TARGETS, "opponent_motion": opponent_motion_target}
