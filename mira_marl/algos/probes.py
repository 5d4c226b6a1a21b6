"""The probes an algorithm runs while it trains: how far its world model's k-step
predictions drift from reality (and the rollout lengths chosen from that), and how much
information its latent z carries beyond the observation (``latent_information``).

They read the algorithm's own networks on replay windows, so they sit with the
algorithms; ``mira_marl.analysis.diagnostics`` adds the offline checks of a trained model.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch

from mira_marl.core.buffers import Batch

#: A probe target: ``(algo, windows, back) -> [N, B, *]``, what z should know at window
#: step ``back``.
Target = Callable[[Any, Batch, int], torch.Tensor]

#: Algorithm class -> its probe targets by name (``register_targets``).
_TARGETS: dict[type, dict[str, Target]] = {}


def register_targets(cls: type, targets: Mapping[str, Target]) -> None:
    """Declare what the latent of ``cls`` (and of its subclasses) is probed for, in the
    order the probes report them; the algorithm's module calls it next to its class, so
    that the probes need not import the algorithms they probe."""
    _TARGETS[cls] = dict(targets)


@torch.no_grad()
def k_step_errors(algo, windows: Batch, horizon: int, per_agent: bool = False) -> torch.Tensor:
    """Open-loop k-step prediction error of the dynamics ensemble, k = 1..horizon.

    From the real ``o^t`` of each replay window, the model is rolled forward under the
    *real* joint actions (ensemble-mean prediction), and ``o_hat^{t+k}`` is compared with
    the real ``o^{t+k}``. Returns ``[horizon]`` mean squared errors per real observation
    entry, over windows whose step k is still in the same episode (NaN where none is);
    ``per_agent``: ``[horizon, N]``, each agent's own. Seed-batched ``algo`` (``seeds``
    S > 0; ``windows`` on the seeds' rows, ``[S * B, L, ...]``): each seed's errors from
    its own ensemble and windows, ``[S, horizon]`` (``[S, horizon, N]``).
    """
    dyn = algo.dynamics
    seeds = algo.seeds
    # Seed-batched, the rows [N, S * B, ...] go to the model as [S, N, B, ...] and back
    # (for an ordinary run both are the identity).
    group, ungroup = algo._grouped, algo._ungrouped
    obs = windows.obs.movedim(2, 0)  # [N, B, L, D]
    own = windows.action.movedim(2, 0)  # [N, B, L, A]
    joint = algo.joint_of_steps(own, algo.other_actions(windows.action))  # [N, B, L, N*A]
    mask = dyn.obs_mask[:, None, :]  # [N, 1, D]
    o_hat = obs[:, :, 0]
    errors = []
    steps = min(horizon, obs.shape[2] - 1)
    for k in range(1, steps + 1):
        mu, _ = dyn.predict_delta(group(torch.cat((o_hat, joint[:, :, k - 1]), dim=-1)))
        o_hat = o_hat + ungroup(mu.mean(-4))  # the ensemble's mean over members
        sq = ((o_hat - obs[:, :, k]) ** 2 * mask).sum(-1) / mask.sum(-1)  # [N, B]
        valid = (
            windows.valid[:, k][None].expand_as(sq)
            if windows.valid is not None
            else torch.ones_like(sq, dtype=torch.bool)
        )
        if seeds:  # each seed's rows apart, contiguous (its sums then do not depend on S)
            sq, valid = (ungroup_rows(t, seeds) for t in (sq, valid))  # [S, N, B]
            if not per_agent:  # [S, N * B]
                sq, valid = sq.flatten(1), valid.flatten(1)
            count = valid.sum(-1)  # [S, N] ([S])
            mean = (sq * valid).sum(-1) / count.clamp_min(1)
            errors.append(torch.where(count > 0, mean, torch.full_like(mean, float("nan"))))
        elif per_agent:
            count = valid.sum(1)  # [N]
            mean = (sq * valid).sum(1) / count.clamp_min(1)
            errors.append(torch.where(count > 0, mean, torch.full_like(mean, float("nan"))))
        else:
            errors.append(sq[valid].mean() if bool(valid.any()) else sq.new_tensor(float("nan")))
    return torch.stack(errors, dim=1 if seeds else 0)


def ungroup_rows(x: torch.Tensor, seeds: int) -> torch.Tensor:
    """Per agent on the seeds' rows ``[N, S * B]`` -> ``[S, N, B]``, contiguous."""
    return x.unflatten(1, (seeds, -1)).transpose(0, 1).contiguous()


def observation_scale(obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[N]`` each agent's observation variance over the batch ``obs [B, N, D]``, averaged
    over its real entries (``mask [N, D]``): the scale k-step errors are judged against.
    Leading dimensions before B are kept (seed-batched ``[S, B, N, D]`` -> ``[S, N]``)."""
    var = obs.var(-3, unbiased=False)  # [N, D]
    return (var * mask).sum(-1) / mask.sum(-1).clamp_min(1)


def select_horizon(
    errors: torch.Tensor, scale: torch.Tensor, threshold: float, longest: int | None = None
) -> torch.Tensor:
    """Each agent's rollout length from its k-step errors ``[K, N]`` (k = 1..K): the largest
    k such that every error up to k is at most ``threshold * scale`` (``scale [N]``), at
    least 1 and at most ``longest`` (default K). A NaN error (no window that long) ends
    the run of good steps, as a too-large one does. Returns ``[N]`` long. Leading
    dimensions are kept (seed-batched ``[S, K, N]`` and ``[S, N]`` -> ``[S, N]``)."""
    ok = (errors <= threshold * scale[..., None, :]) & torch.isfinite(errors)  # [K, N]
    run = torch.cumprod(ok.long(), dim=-2).sum(-2)  # [N] leading good steps
    cap = errors.shape[-2] if longest is None else min(longest, errors.shape[-2])
    return run.clamp(min=1, max=cap)


def probe_r2(
    x: torch.Tensor,
    z: torch.Tensor,
    y: torch.Tensor,
    *,
    held_out: float = 0.25,
    features: int = 128,
    ridge: float = 0.05,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Held-out R^2 ``[G]`` of a small regressor of ``y`` on ``x`` alone and on ``(x, z)``.

    ``x [G, B, X]``, ``z [G, B, Z]``, ``y [G, B, Y]``; the G groups (agents) are fitted at
    once. The regressor is ridge regression on the inputs plus ``features`` random ReLU
    features of them (a one-hidden-layer network whose hidden layer is drawn, not
    trained): closed form, so it is cheap and its estimate does not depend on an
    optimiser's luck; the ridge penalty is ``ridge`` times the number of fitted rows. The
    (x, z) model holds every feature of the x-only one plus z and as many features drawn
    from (x, z), so it has more capacity: even a z of pure noise changes its R^2 (see
    ``probe_gain``). Inputs and targets are standardised with the fitted rows' statistics
    (features centred); the last ``held_out`` of the rows only score. ``seed`` fixes the
    drawn features, so two calls with the same seed fit the same function class.
    """
    b = x.shape[1]
    n_fit = int(b * (1 - held_out))
    if n_fit < 2 or b - n_fit < 2:
        raise ValueError(f"probe needs at least 4 rows, got {b}")

    def standardise(t: torch.Tensor) -> torch.Tensor:
        mean = t[:, :n_fit].mean(1, keepdim=True)
        std = t[:, :n_fit].std(1, keepdim=True).clamp_min(1e-6)
        return (t - mean) / std

    # A target entry (nearly) constant on the fitted rows says nothing, and standardising
    # it would blow its held-out values up by 1 / std: such entries are left out of the
    # score (padding, or a coordinate that did not move in the fitted rows).
    y_std = y[:, :n_fit].std(1, keepdim=True)  # [G, 1, Y]
    informative = (y_std > 1e-3 * y_std.amax(-1, keepdim=True)).to(y)
    x, z, y = standardise(x), standardise(z), standardise(y) * informative
    gen = torch.Generator(device="cpu").manual_seed(seed)

    def relu_features(inp: torch.Tensor) -> torch.Tensor:
        w = torch.randn(inp.shape[-1], features, generator=gen) / inp.shape[-1] ** 0.5
        bias = torch.randn(features, generator=gen)
        return torch.relu(inp @ w.to(inp) + bias.to(inp))

    base = torch.cat((x, relu_features(x)), -1)  # [G, B, X + F]
    full = torch.cat((base, z, relu_features(torch.cat((x, z), -1))), -1)

    def held_out_r2(phi: torch.Tensor) -> torch.Tensor:
        # Centred, not scaled: a feature nearly constant on the fitted rows would explode.
        phi = phi - phi[:, :n_fit].mean(1, keepdim=True)
        phi = torch.cat((phi, torch.ones_like(phi[..., :1])), -1)
        fit, test = phi[:, :n_fit], phi[:, n_fit:]
        eye = torch.eye(phi.shape[-1], dtype=phi.dtype, device=phi.device)
        # The ridge system is symmetric positive definite: Cholesky, not linalg.solve. On
        # the CPU, torch's batched LU (behind linalg.solve) runs MKL's getrf on several
        # threads at once for matrices above ~14 rows, which corrupts the pivots ("Pivots
        # given to lu_solve must all be greater or equal to 1"; pytorch/pytorch#142815):
        # any run with --system.threads > 1 died at its first probe.
        gram = torch.linalg.cholesky(fit.mT @ fit + ridge * n_fit * eye)  # [G, P, P]
        w = torch.cholesky_solve(fit.mT @ y[:, :n_fit], gram)  # [G, P, Y]
        resid = test @ w - y[:, n_fit:]
        var = y[:, n_fit:].var(1, unbiased=False).sum(-1).clamp_min(1e-12)
        return 1.0 - (resid**2).sum(-1).mean(-1) / var  # [G]

    return held_out_r2(base), held_out_r2(full)


def probe_scores(
    x: torch.Tensor, z: torch.Tensor, y: torch.Tensor, *, seed: int = 0, perm_seed: int = 1, **kw
) -> dict[str, torch.Tensor]:
    """The information in ``z`` about ``y`` beyond ``x``, against a permutation null.

    * ``gain``: R^2(x, z) - R^2(x, z shuffled across rows), the same regressor class (same
      drawn features) fitted twice; shuffling keeps z's distribution and breaks its link
      with each row, so the difference is about 0 for a z that carries nothing about y
      beyond x (pure noise, or a copy of x) and positive for one that does;
    * ``capacity``: R^2(x, z shuffled) - R^2(x alone), what the extra inputs and features
      alone change. It is not information: for a target that is a non-linear function of
      x (a prey's hidden type from its position and velocity) the extra random features of
      x raise the fit even when z is noise, and for others they cost a little variance.
    Each ``[G]``.
    """
    perm = torch.randperm(z.shape[1], generator=torch.Generator().manual_seed(perm_seed))
    _, r2_z = probe_r2(x, z, y, seed=seed, **kw)
    r2_x, r2_null = probe_r2(x, z[:, perm.to(z.device)], y, seed=seed, **kw)
    return {"gain": r2_z - r2_null, "capacity": r2_null - r2_x}


def probe_gain(x: torch.Tensor, z: torch.Tensor, y: torch.Tensor, **kw) -> torch.Tensor:
    """``[G]`` held-out R^2 gain of z about y beyond x, against z shuffled across rows
    (``probe_scores``'s ``gain``)."""
    return probe_scores(x, z, y, **kw)["gain"]


def probe_targets(algo, windows: Batch, back: int) -> dict[str, torch.Tensor]:
    """What z should know at step ``back`` of each window, beyond o_i^t, as ``[N, B, *]``:

    * the targets the algorithm's module declares (``register_targets``); MIRA's:
      ``others_action``, the other learning agents' actions a_-i^t, which agent i does
      not see when it acts (what its opponent models predict; left out with one learning
      agent), and ``future_obs``, o_i^{t+k} - o_i^t, k = H or the steps left in the
      episode: where the prey (predator_prey), the landmarks and the agent itself will
      have moved;
    * each hidden type the env reports (``EnvSpec.hidden_pools``, e.g. ``prey_type`` with
      ``prey_policy="mixture"``), one-hot: the opponent's behaviour, which only a window
      of its past motion reveals.
    """
    targets = next((_TARGETS[c] for c in type(algo).__mro__ if c in _TARGETS), {})
    out = {}
    for name, target in targets.items():
        if name == "others_action" and algo.spec.num_agents < 2:
            continue  # no other learning agent to predict
        out[name] = target(algo, windows, back)
    n = windows.obs.shape[2]
    for key, pool in algo.spec.hidden_pools.items():
        if key in windows.extra:
            kind = windows.extra[key][:, back].long()  # [B, k]
            onehot = torch.nn.functional.one_hot(kind, len(pool)).flatten(1).float()  # [B, k*P]
            out[key] = onehot[None].expand(n, -1, -1).to(windows.obs.dtype)
    return out


@torch.no_grad()
def latent_information(
    algo, windows: Batch, back: int, min_rows: int = 64
) -> dict[str, torch.Tensor]:
    """MIRA's z diagnostics on replay windows whose transitions sit at step ``back``.

    ``z/probe_gain/<target>`` and their mean ``z/probe_gain`` (``probe_scores``' gain of
    z, as the critic sees it, over o_i^t, against z shuffled across rows);
    ``z/probe_capacity[/<target>]``, what the probe's extra inputs change with z shuffled
    (a property of the probe, not information); ``z/critic_sensitivity``: mean |Q(s, a, z) - Q(s, a, z')|
    with z' the batch's z shuffled across rows, and ``z/critic_sensitivity_rel``, the same
    over the spread of Q across the batch.
    """
    # Only steps the policy acted on: random warm-up steps would let z = 0 mark them out.
    if "acted" in windows.extra:
        windows = windows.map(lambda v: v[windows.extra["acted"][:, back]])
    if windows.obs.shape[0] < min_rows:
        return {}  # too early: hardly any policy steps in the replay yet
    z, _, _ = algo.latent_at(windows, back)  # [N, B, Z]
    o = windows.obs[:, back].transpose(0, 1)  # [N, B, D]
    metrics: dict[str, torch.Tensor] = {}
    gains, nulls = [], []
    for name, y in probe_targets(algo, windows, back).items():
        scores = probe_scores(o, z, y)
        gain, null = scores["gain"].mean(), scores["capacity"].mean()
        metrics[f"z/probe_gain/{name}"] = gain
        metrics[f"z/probe_capacity/{name}"] = null
        gains.append(gain)
        nulls.append(null)
    metrics["z/probe_gain"] = torch.stack(gains).mean()
    metrics["z/probe_capacity"] = torch.stack(nulls).mean()
    state, action = windows.state[:, back], windows.action[:, back]
    joint = algo.joint(action)
    if algo.mcfg.critic_z == "none":  # the critics see z = 0: they cannot depend on it
        metrics["z/critic_sensitivity"] = z.new_zeros(())
        metrics["z/critic_sensitivity_rel"] = z.new_zeros(())
        return metrics
    q = algo.critic(state, joint, z).min(0).values  # [N, B]
    perm = torch.randperm(z.shape[1], device=z.device)
    q_shuffled = algo.critic(state, joint, z[:, perm]).min(0).values
    sensitivity = (q - q_shuffled).abs().mean()
    metrics["z/critic_sensitivity"] = sensitivity
    metrics["z/critic_sensitivity_rel"] = sensitivity / q.std(1).mean().clamp_min(1e-8)
    return metrics
