"""Model and latent diagnostics: how far the learned world model's predictions drift from
reality, and how much information MIRA's latent z carries beyond the observation."""

from __future__ import annotations

import torch

from mira_marl.buffers import Batch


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

    * ``others_action``: the other learning agents' actions a_-i^t, which agent i does not
      see when it acts (what its opponent models predict);
    * ``future_obs``: o_i^{t+k} - o_i^t, k = H or the steps left in the episode: where the
      prey (predator_prey), the landmarks and the agent itself will have moved;
    * each hidden type the env reports (``EnvSpec.hidden_pools``, e.g. ``prey_type`` with
      ``prey_policy="mixture"``), one-hot: the opponent's behaviour, which only a window
      of its past motion reveals.
    """
    from mira_marl.algos.mira import future_obs_target, others_action_target

    out = {}
    if algo.spec.num_agents > 1:
        out["others_action"] = others_action_target(algo, windows, back)
    out["future_obs"] = future_obs_target(algo, windows, back)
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
