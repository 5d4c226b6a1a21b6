"""Model-error tools: how far the learned world model's predictions drift from reality."""

from __future__ import annotations

import torch

from mira_marl.buffers import Batch


@torch.no_grad()
def k_step_errors(algo, windows: Batch, horizon: int) -> torch.Tensor:
    """Open-loop k-step prediction error of the dynamics ensemble, k = 1..horizon.

    From the real ``o^t`` of each replay window, the model is rolled forward under the
    *real* joint actions (ensemble-mean prediction), and ``o_hat^{t+k}`` is compared with
    the real ``o^{t+k}``. Returns ``[horizon]`` mean squared errors per real observation
    entry, over windows whose step k is still in the same episode (NaN where none is).
    """
    dyn = algo.dynamics
    obs = windows.obs.movedim(2, 0)  # [N, B, L, D]
    own = windows.action.movedim(2, 0)  # [N, B, L, A]
    joint = algo.joint_of_steps(own, algo.other_actions(windows.action))  # [N, B, L, N*A]
    mask = dyn.obs_mask[:, None, :]  # [N, 1, D]
    o_hat = obs[:, :, 0]
    errors = []
    steps = min(horizon, obs.shape[2] - 1)
    for k in range(1, steps + 1):
        mu, _ = dyn.predict_delta(torch.cat((o_hat, joint[:, :, k - 1]), dim=-1))
        o_hat = o_hat + mu.mean(0)
        sq = ((o_hat - obs[:, :, k]) ** 2 * mask).sum(-1) / mask.sum(-1)  # [N, B]
        valid = (
            windows.valid[:, k][None].expand_as(sq)
            if windows.valid is not None
            else torch.ones_like(sq, dtype=torch.bool)
        )
        errors.append(sq[valid].mean() if bool(valid.any()) else sq.new_tensor(float("nan")))
    return torch.stack(errors)
