"""Model and latent diagnostics: how far the learned world model's predictions drift from
reality, and how much information MIRA's latent z carries beyond the observation.

The probes that run during training (k-step errors, the horizon they choose, the latent's
information) read the algorithms' own networks and live with them
(``mira_marl.algos.probes``); they are importable from here too. The checks below judge
a trained model offline (``scripts/model_error.py``).
"""

from __future__ import annotations

import torch

from mira_marl.algos.probes import (
    k_step_errors,
    latent_information,
    observation_scale,
    probe_gain,
    probe_r2,
    probe_scores,
    probe_targets,
    register_targets,
    select_horizon,
    ungroup_rows,
)
from mira_marl.core.buffers import Batch

__all__ = [
    "entry_model_errors",
    "k_step_errors",
    "latent_information",
    "observation_scale",
    "probe_gain",
    "probe_r2",
    "probe_scores",
    "probe_targets",
    "r2",
    "register_targets",
    "select_horizon",
    "state_model_errors",
    "ungroup_rows",
]


def r2(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Coefficient of determination over the rows of ``[B, ...]`` (all entries pooled):
    1 - SSE / SST around the target's mean; 1 is a perfect model, 0 the mean's."""
    sse = (pred - target).pow(2).sum()
    sst = (target - target.mean(0, keepdim=True)).pow(2).sum()
    return 1.0 - sse / sst.clamp_min(1e-12)


@torch.no_grad()
def state_model_errors(algo, batch: Batch, blocks: dict[str, torch.Tensor]) -> dict[str, float]:
    """How well a centralised model-data algorithm (MAMBPO) predicts real transitions
    ``batch [B]``: the R^2 of its ensemble-mean one-step state change (and RMSE), per
    block of state entries (``blocks``: name -> index, e.g. each agent's observation),
    and of its rewards (model or rule), overall and on the rows where a reward is not 0
    (MPE's sparse capture rewards). Model data is only as good as these."""
    mu, _ = algo.dynamics.predict_delta(algo._model_input(batch.state, batch.action))
    pred, change = mu.mean(0)[0], batch.next_state - batch.state  # [B, S]
    out = {
        "state_change_r2": float(r2(pred, change)),
        "state_change_rmse": float((pred - change).pow(2).mean().sqrt()),
        "state_change_rms": float(change.pow(2).mean().sqrt()),
    }
    for name, idx in blocks.items():
        out[f"state_change_r2/{name}"] = float(r2(pred[:, idx], change[:, idx]))
    reward = algo.rewards(batch.state, batch.action, batch.next_state)  # [B, N]
    out["reward_r2"] = float(r2(reward, batch.reward))
    out["reward_rmse"] = float((reward - batch.reward).pow(2).mean().sqrt())
    hit = batch.reward != 0
    out["reward_nonzero_fraction"] = float(hit.float().mean())
    if bool(hit.any()):
        out["reward_on_nonzero_rows"] = float(reward[hit].mean())
        out["true_reward_on_nonzero_rows"] = float(batch.reward[hit].mean())
        out["reward_on_zero_rows"] = float(reward[~hit].mean())
    return out


@torch.no_grad()
def entry_model_errors(
    pred: torch.Tensor,
    change: torch.Tensor,
    inputs: torch.Tensor,
    contact: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Per-entry R^2 of a model's predicted one-step change beside a linear yardstick.

    ``pred, change [B, K]``: predicted and real changes of K entries (e.g. an agent's
    own velocity); ``inputs [B, F]``: what the model saw. The yardstick is an ordinary
    least-squares fit of ``change`` on ``inputs`` (with an intercept) on the even rows
    (for ``.../no_contact``, on the contact-free ones among them); both it and the model
    are scored on the odd rows, so a model that explains less than a linear map of its
    own inputs shows at once. ``contact [B]`` bool (optional):
    rows where the agent touches another entity (``MPEVecEnv.learner_contacts``); the
    ``.../no_contact`` figures leave them out, separating the smooth part of the
    dynamics from MPE's stiff contact forces. Returns ``[K]`` tensors under ``model``,
    ``linear`` and, with ``contact``, ``model/no_contact`` and ``linear/no_contact``.
    """
    fit, test = slice(0, None, 2), slice(1, None, 2)
    x = torch.cat((inputs, inputs.new_ones(inputs.shape[0], 1)), dim=-1).double()  # [B, F+1]
    y, p = change[test], pred[test]

    def linear(rows: torch.Tensor | None) -> torch.Tensor:
        """The least-squares map fitted on the even rows (those of ``rows``), applied to
        the odd ones."""
        xf, yf = x[fit], change[fit].double()
        if rows is not None:
            xf, yf = xf[rows[fit]], yf[rows[fit]]
        # gelsd (SVD): states hold duplicate entries (one agent's view of another), so the
        # design matrix is rank-deficient and the default QR driver is not reliable.
        w = torch.linalg.lstsq(xf, yf, driver="gelsd").solution  # [F+1, K]
        return (x[test] @ w).to(change.dtype)  # [B/2, K]

    def per_entry(guess: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        yy, gg = (y, guess) if rows is None else (y[rows], guess[rows])
        sst = (yy - yy.mean(0)).pow(2).sum(0).clamp_min(1e-12)
        return 1.0 - (gg - yy).pow(2).sum(0) / sst  # [K]

    out = {"model": per_entry(p, None), "linear": per_entry(linear(None), None)}
    if contact is not None:
        free = ~contact
        out["model/no_contact"] = per_entry(p, free[test])
        # The yardstick of the smooth part is fitted on contact-free rows only.
        out["linear/no_contact"] = per_entry(linear(free), free[test])
    return out
