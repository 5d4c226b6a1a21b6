"""MIRA's world model and latent-variable encoder, stacked over agents (and members).

* ``DynamicsEnsemble``: M probabilistic networks per agent, ``(o_i, a_i, a_-i) -> N(mu, Sigma)``
  over the observation change, as one stacked MLP of ``M * N`` groups (member-major).
* ``OpponentModel``: per agent i, ``o_i -> pi_hat(a_j | o_i)`` for every other agent j
  (Eq. 4), squashed Gaussians like the actors.
* ``TrajectoryEncoder``: an LSTM per agent over an H-step trajectory, giving the mean and
  log-variance of z (or, for MIRA-q, a real-valued embedding).
* ``RunningNorm``: per-agent input/output normalisation statistics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from mira_marl.core.nn import LOG_STD_MIN, StackedLinear, StackedMLP, seedwise


class RunningNorm(nn.Module):
    """Per-group running mean and std of features ``[G, F]`` (counts shared by a group)."""

    count: torch.Tensor
    mean: torch.Tensor
    m2: torch.Tensor

    def __init__(self, groups: int, features: int, min_std: float = 1e-4) -> None:
        super().__init__()
        self.min_std = min_std
        self.register_buffer("count", torch.zeros(()))
        self.register_buffer("mean", torch.zeros(groups, features))
        self.register_buffer("m2", torch.zeros(groups, features))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch ``x [G, B, F]`` (Chan et al.'s parallel variance update)."""
        b = x.shape[1]
        if b == 0:
            return
        batch_mean = x.mean(1)
        batch_m2 = ((x - batch_mean[:, None]) ** 2).sum(1)
        total = self.count + b
        delta = batch_mean - self.mean
        self.mean += delta * (b / total)
        self.m2 += batch_m2 + delta**2 * (self.count * b / total)
        self.count.fill_(total)

    @property
    def std(self) -> torch.Tensor:
        var = self.m2 / self.count.clamp_min(1.0)
        return var.sqrt().clamp_min(self.min_std)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:  # [G, B, F]
        return (x - self.mean[:, None]) / self.std[:, None]

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std[:, None] + self.mean[:, None]


class DynamicsEnsemble(nn.Module):
    """``M`` Gaussian dynamics models per agent over ``delta o_i``, with bounded log-variance.

    Inputs and targets are normalised with statistics of the training data; the
    log-variance is softly bounded between learned limits (as in PETS / mbrl-lib).
    ``obs_mask [N, D]`` marks each agent's real (unpadded) observation entries.

    ``seeds`` S > 0 (seed-batched runs): S independent ensembles, each with its own
    normalisers, in one stacked network of ``S * M * N`` groups (seed outermost, then
    member, then agent); ``forward``, ``loss`` and ``predict_delta`` then take a leading
    seed dimension (``x [S, N, B, in]``) and give one back (``[S, M, N, B, D]``).
    """

    obs_mask: torch.Tensor

    def __init__(
        self,
        members: int,
        num_agents: int,
        obs_dim: int,
        joint_action_dim: int,
        hidden: Sequence[int],
        obs_mask: torch.Tensor,
        nll_beta: float = 0.0,
        activation: str = "relu",
        seeds: int = 0,
    ) -> None:
        super().__init__()
        self.m, self.n, self.d = members, num_agents, obs_dim
        self.seeds = seeds
        stack = max(seeds, 1)
        self.nll_beta = float(nll_beta)  # 0: the plain Gaussian NLL (Eq. 7)
        in_dim = obs_dim + joint_action_dim
        groups = stack * members * num_agents
        self.net = StackedMLP(groups, in_dim, hidden, 2 * obs_dim, activation)
        self.in_norm = RunningNorm(stack * num_agents, in_dim)
        self.out_norm = RunningNorm(stack * num_agents, obs_dim)
        self.max_logvar = nn.Parameter(torch.full((groups, 1, obs_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((groups, 1, obs_dim), -10.0))
        self.register_buffer("obs_mask", obs_mask.float())  # [N, D]

    def _seeded(self, x: torch.Tensor) -> bool:
        """Whether ``x`` (``[N, B, F]``, or ``[S, N, B, F]`` seed-batched) has the seed dim."""
        if self.seeds and x.dim() != 4:
            raise ValueError(
                f"seed-batched dynamics take [S, N, B, F] inputs, got {tuple(x.shape)}"
            )
        return bool(self.seeds)

    def _stats(self, norm: RunningNorm, seeded: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """A normaliser's mean and std shaped to broadcast over ``[M, N, B, F]`` (seeded:
        ``[S, M, N, B, F]``)."""
        if not seeded:
            return norm.mean[None, :, None], norm.std[None, :, None]
        shape = (self.seeds, 1, self.n, 1, norm.mean.shape[-1])
        return norm.mean.view(shape), norm.std.view(shape)

    def _exp(self, x: torch.Tensor) -> torch.Tensor:
        """``exp``; seed-batched, a seed at a time (``nn.per_seed``), so that a seed's values
        do not depend on how many seeds share the tensor."""
        return seedwise(self.seeds)(torch.exp, x)

    def _heads(
        self, out: torch.Tensor, shape: tuple[int, ...]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's ``[G, B, 2D]`` output -> bounded mean and log-variance of ``shape``."""
        mean, logvar = out.chunk(2, dim=-1)
        # Seed-batched ([S * M * N, B, D], seed outermost), a seed at a time
        # (``nn.per_seed``): a seed's values then do not depend on how many seeds share it.
        ew = seedwise(self.seeds)
        logvar = self.max_logvar - ew(F.softplus, self.max_logvar - logvar)
        logvar = self.min_logvar + ew(F.softplus, logvar - self.min_logvar)
        return mean.view(shape), logvar.view(shape)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [N, B, in]`` (raw) -> normalised mean and log-variance ``[M, N, B, D]``
        (seed-batched: ``[S, N, B, in]`` -> ``[S, M, N, B, D]``)."""
        seeded = self._seeded(x)
        s, (n, b) = max(self.seeds, 1), x.shape[-3:-1]
        xn = self.in_norm.normalize(x.reshape(s * n, b, -1))  # [S * N, B, in]
        xn = xn.view(s, 1, n, b, -1).expand(s, self.m, n, b, -1)
        out = self.net(xn.reshape(s * self.m * n, b, -1))
        shape = (s, self.m, n, b, self.d) if seeded else (self.m, n, b, self.d)
        return self._heads(out, shape)

    def loss(
        self, x: torch.Tensor, delta: torch.Tensor, member_index: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 7 summed over members: ``(mu - d)^T Sigma^-1 (mu - d) + log det Sigma``.

        ``x [N, B, in]``, ``delta [N, B, D]``; ``member_index [M, B]`` optionally gives each
        member its own bootstrap resample of the batch. Returns (loss, per-agent NLL [N]).
        Seed-batched: ``x [S, N, B, in]``, ``delta [S, N, B, D]``, ``member_index [S, M,
        B]``, per-agent NLL ``[S, N]``; the loss sums the seeds' (each seed's gradient is
        its own).
        """
        seeded = self._seeded(x)
        s, (n, b) = max(self.seeds, 1), x.shape[-3:-1]
        target = self.out_norm.normalize(delta.reshape(s * n, b, -1)).view(delta.shape)
        if member_index is not None:
            if seeded:  # member m of seed s reads rows member_index[s, m] of seed s's batch
                idx = member_index[:, :, None, :, None]  # [S, M, 1, B, 1]
                x = x[:, None].expand(-1, self.m, -1, -1, -1)
                x = x.gather(3, idx.expand(-1, -1, n, -1, x.shape[-1]))  # [S, M, N, B, in]
                target = target[:, None].expand(-1, self.m, -1, -1, -1)
                target = target.gather(3, idx.expand(-1, -1, n, -1, self.d))  # [S, M, N, B, D]
            else:
                x = x[:, member_index].permute(1, 0, 2, 3)  # [M, N, B, in]
                target = target[:, member_index].permute(1, 0, 2, 3)  # [M, N, B, D]
            mean, logvar = self._forward_members(x)
        else:
            mean, logvar = self(x)
            target = target.unsqueeze(-4)
        mask = self.obs_mask[None, :, None, :]  # [1, N, 1, D]
        nll = (((mean - target) ** 2) * self._exp(-logvar) + logvar) * mask
        if self.nll_beta:
            # beta-NLL (Seitzer et al. 2022): each entry's NLL weighted by sigma^(2 beta),
            # detached, so that entries the variance explains away still train the mean.
            nll = nll * self._exp(self.nll_beta * logvar.detach())
        per_agent = nll.sum(-1).mean(-1)  # [M, N] ([S, M, N])
        bound = 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        return per_agent.sum() + bound, per_agent.mean(-2).detach() / self.obs_mask.sum(-1)

    def _forward_members(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Like ``forward`` but member m gets its own inputs ``x [M, N, B, in]`` (seed-batched
        ``[S, M, N, B, in]``)."""
        seeded = x.dim() == 5
        if self.seeds and not seeded:
            raise ValueError(f"seed-batched dynamics take [S, M, N, B, in], got {tuple(x.shape)}")
        mean_in, std_in = self._stats(self.in_norm, seeded)
        xn = (x - mean_in) / std_in
        out = self.net(xn.reshape(-1, *x.shape[-2:]))
        return self._heads(out, (*x.shape[:-1], self.d))

    def predict_delta_members(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Like ``predict_delta`` but member m predicts only its own rows ``x [M, N, B, in]``
        (a rollout that uses one member per row computes M times less); seed-batched
        ``[S, M, N, B, in]`` -> ``[S, M, N, B, D]``."""
        mean, logvar = self._forward_members(x)
        mean_out, std_out = self._stats(self.out_norm, x.dim() == 5)
        mask = self.obs_mask[:, None]  # [N, 1, D]
        mu = mean * std_out + mean_out
        return mu * mask, self._exp(0.5 * logvar) * std_out * mask

    def sample_one_member(
        self,
        x: torch.Tensor,
        perm: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        sample: bool = True,
    ) -> torch.Tensor:
        """A sample of ``delta o`` ``[N, B, D]`` for ``x [N, B, in]`` from one member per row
        (PETS' TS1; the same member for every group of a row). Rows are dealt to the members
        by a random permutation, so each member computes only its own share of the batch.
        ``sample=False``: the member's mean instead of a draw (no noise is drawn or read).

        Seed-batched (``x [S, N, B, in]`` -> ``[S, N, B, D]``): ``perm [S, B]``, each seed's
        permutation of its rows, and ``noise [S, M, N, ceil(B / M), D]``, standard normal,
        both drawn by the caller from each seed's generator; an ordinary call draws them
        from the global generator."""
        b, m = x.shape[-2], self.m
        share = -(-b // m)
        if not self.seeds:
            perm = torch.randperm(b, device=x.device)
            deal = torch.cat((perm, perm[: share * m - b])).view(m, share)  # [M, share]
            mu, std = self.predict_delta_members(x[:, deal].movedim(1, 0))  # [M, N, share, D]
            delta = mu + std * torch.randn_like(mu) if sample else mu
            out = x.new_empty(x.shape[0], b, self.d)
            out[:, deal.reshape(-1)] = delta.movedim(0, 1).flatten(1, 2)  # padded rows: last wins
            return out
        if perm is None or (sample and noise is None):
            raise ValueError("a seed-batched draw takes the caller's perm (and noise to sample)")
        s, n = x.shape[0], x.shape[1]
        deal = torch.cat((perm, perm[:, : share * m - b]), dim=1).view(s, m, share)
        idx = deal[:, :, None, :, None].expand(s, m, n, share, x.shape[-1])
        rows = x[:, None].expand(s, m, n, b, x.shape[-1]).gather(3, idx)  # [S, M, N, share, in]
        mu, std = self.predict_delta_members(rows)  # [S, M, N, share, D]
        delta = mu + std * noise if noise is not None and sample else mu  # noise: checked above
        out = x.new_empty(s, b, n, self.d)  # rows first, for the per-seed scatter
        seed = torch.arange(s, device=x.device)[:, None]
        out[seed, deal.reshape(s, -1)] = delta.permute(0, 1, 3, 2, 4).reshape(s, m * share, n, -1)
        return out.transpose(1, 2)

    def predict_delta(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Denormalised mean and std of ``delta o`` per member, ``[M, N, B, D]`` (seed-batched:
        ``x [S, N, B, in]`` -> ``[S, M, N, B, D]``)."""
        mean, logvar = self(x)
        mean_out, std_out = self._stats(self.out_norm, self._seeded(x))
        mask = self.obs_mask[:, None]  # [N, 1, D]
        mu = mean * std_out + mean_out
        return mu * mask, self._exp(0.5 * logvar) * std_out * mask


class OpponentModel(nn.Module):
    """Agent i's model of every other agent's policy from its own observation (Eq. 4).

    For each other agent j, a diagonal Gaussian over a_j directly in j's Box: the mean is
    squashed into the Box, samples are clipped to it. (A tanh-squashed density would be
    dominated by the many saturated actions of trained policies, whose atanh is huge.)
    """

    other_index: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor

    def __init__(
        self,
        num_agents: int,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        low: torch.Tensor,
        high: torch.Tensor,
        seeds: int = 1,
    ) -> None:
        super().__init__()
        if num_agents < 2:
            raise ValueError("an opponent model needs at least two learning agents")
        self.n, self.a = num_agents, action_dim
        self.others = num_agents - 1
        # seeds > 1: one model per agent of each seed of a seed-batched run (groups seed
        # outermost); its methods then take a leading seed dim.
        self.net = StackedMLP(seeds * num_agents, obs_dim, hidden, 2 * self.others * action_dim)
        self.seeds = seeds
        # Row i: the other agents in increasing order; their Boxes are [N, N-1, A].
        idx = torch.tensor([[j for j in range(num_agents) if j != i] for i in range(num_agents)])
        self.register_buffer("other_index", idx)
        self.register_buffer("low", low[idx].clone())
        self.register_buffer("high", high[idx].clone())

    def _seeds(self, obs: torch.Tensor) -> int:
        """The seed blocks of ``obs``'s leading dim (1 unless seed-batched ``[S, N, B, D]``)."""
        return self.seeds if obs.dim() == 4 else 1

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs [N, B, D]`` -> mean and log-std ``[N, B, N-1, A]`` of the others' actions
        (seed-batched: ``[S, N, B, D]`` -> ``[S, N, B, N-1, A]``)."""
        b = obs.shape[-2]
        out = self.net(obs.reshape(-1, b, obs.shape[-1]))
        out = out.view(*obs.shape[:-1], self.others, 2 * self.a)
        raw_mean, log_std = out.chunk(2, dim=-1)
        low, high = self.low[:, None], self.high[:, None]
        mean = low + (high - low) * seedwise(self._seeds(obs))(torch.sigmoid, raw_mean)
        return mean, log_std.clamp(LOG_STD_MIN, 1.0)

    def loss(
        self, obs: torch.Tensor, others: torch.Tensor, rho: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 9: NLL of the true actions ``others [N, B, N-1, A]`` minus ``rho`` times the
        policy entropy. Returns (loss, per-agent loss [N], each averaged per action entry);
        seed-batched (a leading seed dim on both) the per-agent loss is ``[S, N]``."""
        mean, log_std = self(obs)
        std = seedwise(self._seeds(obs))(torch.exp, log_std)
        nll = 0.5 * ((others - mean) / std) ** 2 + log_std + 0.5 * math.log(2 * math.pi)
        entropy = log_std + 0.5 * math.log(2 * math.pi * math.e)
        per_entry = (nll - rho * entropy).mean(-3)  # [N, N-1, A] ([S, N, N-1, A])
        return per_entry.sum(), per_entry.detach().mean((-2, -1))

    def sample(
        self, obs: torch.Tensor, deterministic: bool = False, eps: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Predicted actions of the other agents ``[N, B, N-1, A]`` in their Box (seed-batched
        ``[S, N, B, N-1, A]``). ``eps``: the standard-normal draw to use (seed-batched runs
        draw it from each seed's own generator); default a fresh ``randn``."""
        mean, log_std = self(obs)
        if deterministic:
            return mean
        noise = torch.randn_like(mean) if eps is None else eps
        a = mean + seedwise(self._seeds(obs))(torch.exp, log_std) * noise
        return torch.maximum(torch.minimum(a, self.high[:, None]), self.low[:, None])


class StackedLSTMCell(nn.Module):
    """``G`` LSTM cells as batched matmuls: ``x [G, B, in], (h, c) [G, B, H]``.

    Holds the parameters; ``lstm_final_state`` runs a whole masked sequence with them.
    ``forward`` (one step, plain autograd) is the reference the tests check it against.
    """

    def __init__(self, groups: int, in_features: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        # Gates (i, f, o, g) along the 4H axis; one bias (ih's), as a second would be redundant.
        self.ih = StackedLinear(groups, in_features, 4 * hidden)
        bound = 1.0 / math.sqrt(hidden)
        self.hh_weight = nn.Parameter(
            torch.empty(groups, hidden, 4 * hidden).uniform_(-bound, bound)
        )
        with torch.no_grad():  # forget-gate bias 1: remember by default
            self.ih.bias[..., hidden : 2 * hidden].fill_(1.0)

    def forward(
        self, x_proj: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step from the input projection ``x_proj = ih(x) [G, B, 4H]`` and ``(h, c)``."""
        h, c = state
        gates = torch.baddbmm(x_proj, h, self.hh_weight)  # [G, B, 4H]
        ifo = torch.sigmoid(gates[..., : 3 * self.hidden])
        g = torch.tanh(gates[..., 3 * self.hidden :])
        i, f, o = ifo.chunk(3, dim=-1)
        c = f * c + i * g
        h = o * torch.tanh(c)
        return h, c


class _LSTMFinalState(torch.autograd.Function):
    """Final hidden state of ``G`` stacked LSTMs over a masked sequence, zero initial state.

    Why hand-written: autograd through the step cell records ~30 small ops per step
    (slice views whose backward zero-fills a full 4H gradient, ``where`` for the mask),
    and on a CPU these, not the matmuls, dominated MIRA's update. Inputs are step-major
    (``x_proj [G, L, B, 4H]``) so every per-step tensor is contiguous; the backward
    keeps every step's gate gradients (together the gradient of ``x_proj``) and forms
    ``dW_hh`` from them in one batched matmul over all steps. Step 0 skips the recurrent
    matmul (h = 0).

    ``traceable`` picks how the backward stores the gate gradients; the math is the same.
    False (eager): written through ``out=`` into slices of one ``[G, L, B, 4H]`` buffer
    (no per-step concatenation), with ``W_hh^T`` made contiguous once for the steps'
    matmuls. True: concatenated per step and stacked, the form torch.compile (Dynamo)
    traces, as it does not trace ``out=`` into slices. The two agree to float rounding.
    """

    @staticmethod
    def forward(
        ctx: Any,
        x_proj: torch.Tensor,
        w_hh: torch.Tensor,
        mask: torch.Tensor | None,
        traceable: bool,
    ) -> torch.Tensor:
        g_, steps, b, four_h = x_proj.shape
        hid = four_h // 4
        h = x_proj.new_zeros(g_, b, hid)
        c = torch.zeros_like(h)
        saved: list[torch.Tensor] = []
        hs = [h]
        for k in range(steps):
            pre = x_proj[:, k] if k == 0 else torch.baddbmm(x_proj[:, k], h, w_hh)  # [G, B, 4H]
            a = torch.sigmoid(pre)  # i, f, o (the 4th block is unused: contiguous is faster)
            g = torch.tanh(pre[..., 3 * hid :])
            i, f, o = a[..., :hid], a[..., hid : 2 * hid], a[..., 2 * hid : 3 * hid]
            c_new = torch.addcmul(i * g, f, c)
            tc = torch.tanh(c_new)
            h_new = o * tc
            saved += [a, g, c, tc]
            if mask is None:
                h, c = h_new, c_new
            else:  # the state is held over padded steps
                m = mask[:, k, :, None]
                h, c = torch.where(m, h_new, h), torch.where(m, c_new, c)
            hs.append(h)
        ctx.steps = steps
        ctx.masked = mask is not None
        ctx.traceable = traceable
        # h^1 .. h^{L-1}, the recurrent inputs of steps 1 .. L-1 (none for a single step).
        h_prev = torch.stack(hs[1:steps], dim=1) if steps > 1 else h.new_zeros(g_, 0, b, hid)
        # The mask, where there is one, goes last: no None among the saved tensors.
        if mask is None:
            ctx.save_for_backward(w_hh, h_prev, *saved)
        else:
            ctx.save_for_backward(w_hh, h_prev, *saved, mask)
        return h

    @staticmethod
    def backward(ctx: Any, dh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None, None]:
        w_hh, h_prev, *saved = ctx.saved_tensors
        mask = saved.pop() if ctx.masked else None
        steps = ctx.steps
        g_, b, hid = dh.shape
        w_t = w_hh.transpose(1, 2)  # [G, 4H, H]
        # d x_proj [G, L, B, 4H]: one buffer the steps write into (eager), or None and the
        # steps' gradients collected in ``per_step`` (traceable).
        buf: torch.Tensor | None = None
        per_step: list[torch.Tensor] = []
        if not ctx.traceable:
            w_t = w_t.contiguous()  # one copy, not a strided read in every step's matmul
            buf = dh.new_empty(g_, steps, b, 4 * hid)
            dh = dh.contiguous()
        maskf = None if mask is None else mask.to(dh.dtype)
        dc = torch.zeros_like(dh)
        for k in range(steps - 1, -1, -1):
            a, g, c_prev, tc = saved[4 * k : 4 * k + 4]
            i, f, o = a[..., :hid], a[..., hid : 2 * hid], a[..., 2 * hid : 3 * hid]
            if maskf is None:
                dh_v, dc_v = dh, dc
            else:  # padded steps pass the gradient straight to the previous state
                m = maskf[:, k, :, None]
                dh_v, dc_v = dh * m, dc * m
                dh_skip, dc_skip = dh - dh_v, dc - dc_v
            dct = torch.addcmul(dc_v, dh_v * o, 1.0 - tc * tc)  # total dL/dc^k
            a3 = a[..., : 3 * hid]
            # The pre-activation gradients [G, B, 4H]: d i, d f, d o through the sigmoid,
            # d g through the tanh.
            if buf is None:
                d_ifo = torch.cat((dct * g, dct * c_prev, dh_v * tc), dim=-1) * (a3 * (1.0 - a3))
                dpre = torch.cat((d_ifo, (dct * i) * (1.0 - g * g)), dim=-1)
                per_step.append(dpre)
            else:
                dpre = buf[:, k]
                torch.mul(dct, g, out=dpre[..., :hid])  # d i
                torch.mul(dct, c_prev, out=dpre[..., hid : 2 * hid])  # d f
                torch.mul(dh_v, tc, out=dpre[..., 2 * hid : 3 * hid])  # d o
                dpre[..., : 3 * hid].mul_(a3 * (1.0 - a3))
                torch.mul(dct * i, 1.0 - g * g, out=dpre[..., 3 * hid :])  # d g (pre-tanh)
            dc = dct * f
            if k > 0:
                dh = torch.bmm(dpre, w_t)
            if maskf is not None:
                dc = dc + dc_skip
                dh = dh + dh_skip
        dgates = torch.stack(per_step[::-1], dim=1) if buf is None else buf  # [G, L, B, 4H]
        # dW_hh = sum_{k >= 1} (h^k)^T dgates^k, all steps in one matmul (h^0 = 0 adds nothing).
        dw = torch.bmm(
            h_prev.reshape(g_, -1, hid).transpose(1, 2), dgates[:, 1:].reshape(g_, -1, 4 * hid)
        )
        return dgates, dw, None, None


def lstm_final_state(
    cell: StackedLSTMCell,
    x: torch.Tensor,
    mask: torch.Tensor | None = None,
    traceable: bool = False,
) -> torch.Tensor:
    """``x [G, B, L, in]`` -> final hidden state ``[G, B, H]`` of ``cell`` from a zero state.

    ``mask [G or 1, B, L]`` (bool) marks valid steps; the state is held over the others.
    ``traceable``: the backward in the form torch.compile traces (``_LSTMFinalState``),
    for compiled updates; the same math to float rounding.
    """
    g_, b, steps, _ = x.shape
    # Step-major input projections of every step in one batched matmul: [G, L, B, 4H].
    x_proj = cell.ih(x.transpose(1, 2).reshape(g_, steps * b, -1)).view(g_, steps, b, -1)
    if mask is not None:
        mask = mask.expand(g_, b, steps).transpose(1, 2).contiguous()  # [G, L, B]
    return _LSTMFinalState.apply(x_proj, cell.hh_weight, mask, traceable)


class TrajectoryEncoder(nn.Module):
    """``q_phi(z | tau)``: an LSTM per agent over ``tau [N, B, H, F]`` (section 4.3).

    ``gaussian=True`` returns the mean and log-variance of a diagonal Gaussian over z;
    ``gaussian=False`` (MIRA-q) a real-valued embedding as the mean and no log-variance.
    ``mask [N or 1, B, H]`` marks valid steps; the state is held over masked ones.
    """

    def __init__(
        self, num_agents: int, in_features: int, hidden: int, latent_dim: int, gaussian: bool = True
    ) -> None:
        super().__init__()
        self.gaussian = gaussian
        self.cell = StackedLSTMCell(num_agents, in_features, hidden)
        self.head = StackedLinear(num_agents, hidden, latent_dim * (2 if gaussian else 1))
        self.in_norm = RunningNorm(num_agents, in_features)

    def forward(
        self, tau: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``tau [G, B, H, F]`` -> ``[G, B, Z]``; leading dimensions that multiply to the
        groups also work (seed-batched: ``[S, N, B, H, F]``, mask ``[S, N or 1, B, H]``)."""
        lead = tau.shape[:-3]
        if len(lead) > 1:  # fold them into the groups
            if mask is not None:
                mask = mask.expand(*lead, *tau.shape[-3:-1]).reshape(-1, *tau.shape[-3:-1])
            tau = tau.reshape(-1, *tau.shape[-3:])
        x = (tau - self.in_norm.mean[:, None, None]) / self.in_norm.std[:, None, None]
        out = self.head(lstm_final_state(self.cell, x, mask))
        out = out.view(*lead, *out.shape[-2:])
        if not self.gaussian:
            return out, None
        mean, logvar = out.chunk(2, dim=-1)
        return mean, logvar.clamp(-10.0, 2.0)


def kl_to_standard_normal(mean: torch.Tensor, logvar: torch.Tensor, seeds: int = 0) -> torch.Tensor:
    """``KL(N(mean, exp(logvar)) || N(0, I))`` summed over the last dimension (``seeds`` > 1:
    ``[S, ...]`` inputs, the exp a seed at a time, ``nn.per_seed``)."""
    return 0.5 * (mean**2 + seedwise(seeds)(torch.exp, logvar) - 1.0 - logvar).sum(-1)
