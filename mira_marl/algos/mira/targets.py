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


#: What a decoder of (o_i^t, z_i) predicts (``decoder``); also the probe's targets.
DECODER_TARGETS = {"others_action": others_action_target, "future_obs": future_obs_target}
