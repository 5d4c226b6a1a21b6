"""Seed layout: MIRA's row-wise data work and its per-agent networks side by side, and the
attributes every part of the algorithm shares."""

from __future__ import annotations

import torch

from mira_marl.algos.masac import MASAC
from mira_marl.algos.mira.config import MIRAConfig
from mira_marl.algos.mira.sources import ContextSource
from mira_marl.core.models import DynamicsEnsemble, OpponentModel
from mira_marl.core.nn import StackedMLP


class SeedRows(MASAC):
    """MASAC with MIRA's shared state declared and its seed layout functions."""

    mcfg: MIRAConfig
    source: ContextSource  # what z is inferred from (``encoder_input``)
    horizon: int  # H (the longest one with rollout_horizon=auto)
    auto_horizon: bool
    agent_horizon: torch.Tensor  # [N] ([S, N] seed-batched), each agent's own H
    dynamics: DynamicsEnsemble
    opponent: OpponentModel | None
    reward_model: StackedMLP | None
    obs_index: torch.Tensor  # model data only
    obs_mask: torch.Tensor
    model_opt: torch.optim.Optimizer
    _model_steps: int

    # -------------------------------------------------------------- seed layout
    # Seed-batched, MIRA's row-wise data work (windows, masks, histories, the act state)
    # runs on the seeds' rows side by side, ``[S * B, ...]``, exactly as an ordinary run's
    # on its ``[B, ...]``; the networks take per-seed groups, ``[S, N, B, ...]`` (seed
    # outermost, as the stacked weights). For an ordinary run all three are the identity.
    def _rows(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, B, ...]`` -> ``[S * B, ...]``."""
        return x.flatten(0, 1) if self.seeds else x

    def _seeded(self, x: torch.Tensor) -> torch.Tensor:
        """``[S * B, ...]`` -> ``[S, B, ...]`` (the inverse of ``_rows``)."""
        return x.unflatten(0, (self.seeds, -1)) if self.seeds else x

    def _grouped(self, x: torch.Tensor) -> torch.Tensor:
        """Per agent on rows, ``[N or 1, S * B, ...]`` -> ``[S, N or 1, B, ...]``."""
        return x.unflatten(1, (self.seeds, -1)).transpose(0, 1) if self.seeds else x

    def _ungrouped(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, N, B, ...]`` -> ``[N, S * B, ...]`` (the inverse of ``_grouped``)."""
        return x.transpose(0, 1).flatten(1, 2) if self.seeds else x

    def _normal_rows(self, n: int, rows: int, active=None) -> torch.Tensor:
        """Seed-batched: standard-normal ``[N, rows, Z]``, each seed's rows from its own
        generator (``active``: the seeds that draw)."""
        shape = (self.seeds, n, rows // self.seeds, self.mcfg.latent_dim)
        noise = self.seed_noise(shape, active)
        assert noise is not None  # seed-batched: never None
        return self._ungrouped(noise)

    def _stacked_call(self, net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
        """A per-agent stacked network (``[S * N]`` groups seed-batched) on rows ``x [N, B,
        in]`` (seed-batched ``[N, S * B, in]``) -> ``[N, B, out]`` (``[S, N, B, out]``)."""
        if not self.seeds:
            return net(x)
        g = self._grouped(x)  # [S, N, B, in]
        return net(g.reshape(-1, *g.shape[-2:])).view(*g.shape[:-1], -1)
