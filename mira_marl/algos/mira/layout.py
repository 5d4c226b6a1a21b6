"""Seed layout: MIRA's row-wise data work and its per-agent networks side by side
(``SeedLayout``, chosen once per instance), and the attributes every part of the
algorithm shares."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from mira_marl.algos.masac import MASAC
from mira_marl.algos.mira.config import MIRAConfig
from mira_marl.algos.mira.sources import ContextSource
from mira_marl.core.buffers import Batch, split_rows

if TYPE_CHECKING:
    from mira_marl.algos.mira.world_model import WorldModel


class SeedLayout:
    """How an ordinary run lays out its data: rows ``[B, ...]`` and per-agent groups ``[N,
    B, ...]`` are the same thing, so every reshape is the identity.

    Seed-batched (``SeedBatchedLayout``), MIRA's row-wise data work (windows, masks,
    histories, the act state) runs on the seeds' rows side by side, ``[S * B, ...]``,
    exactly as an ordinary run's on its ``[B, ...]``; the networks take per-seed groups,
    ``[S, N, B, ...]`` (seed outermost, as the stacked weights)."""

    seeds = 0

    def rows(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, B, ...]`` -> ``[S * B, ...]``."""
        return x

    def seeded(self, x: torch.Tensor) -> torch.Tensor:
        """``[S * B, ...]`` -> ``[S, B, ...]`` (the inverse of ``rows``)."""
        return x

    def grouped(self, x: torch.Tensor) -> torch.Tensor:
        """Per agent on rows, ``[N or 1, S * B, ...]`` -> ``[S, N or 1, B, ...]``."""
        return x

    def ungrouped(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, N, B, ...]`` -> ``[N, S * B, ...]`` (the inverse of ``grouped``)."""
        return x

    def model_groups(self, x: torch.Tensor) -> torch.Tensor:
        """``grouped``, contiguous where it copies: the world model's input, so that its
        reductions over B run alike whatever S is (at S = 1 the grouped view keeps the
        rows' strides, at S > 1 it is a copy); an ordinary run's as it is."""
        return x

    def stacked_call(self, net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
        """A per-agent stacked network (``[S * N]`` groups seed-batched) on rows ``x [N, B,
        in]`` (seed-batched ``[N, S * B, in]``) -> ``[N, B, out]`` (``[S, N, B, out]``)."""
        return net(x)

    def per_seed(self, rows: int) -> int:
        """Each seed's share of ``rows`` rows (all of them for an ordinary run)."""
        return rows

    def draw_shape(self, n: int, rows: int, *tail: int) -> tuple[int, ...]:
        """The shape of a per-agent draw for ``rows`` rows: ``[N, B, *tail]`` (seed-batched
        ``[S, N, B_s, *tail]``, the shape ``Algorithm.seed_noise`` takes)."""
        return (n, rows, *tail)

    def drawing(self, draw: torch.Tensor) -> list[bool] | None:
        """The seeds with a row of ``draw [S * B]`` set (``active`` of ``seed_noise``);
        None for an ordinary run (every draw from the global generator)."""
        return None

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """The mean of each seed's entries of ``x [S, ...]``, ``[S]`` (a scalar)."""
        return x.mean()

    def std(self, x: torch.Tensor) -> torch.Tensor:
        """The standard deviation of each seed's entries of ``x [S, ...]``, ``[S]``."""
        return x.std()

    def full(self, value: float, device: torch.device) -> torch.Tensor:
        """``value`` as a metric, ``[S]`` (a scalar)."""
        return torch.tensor(value, device=device)

    def row_seeds(self, rows: int, device: torch.device) -> dict[str, torch.Tensor]:
        """Each row's seed on the seeds' rows (``{"seed": [S * B]}``), to hand every seed
        its own rows at the end; nothing for an ordinary run."""
        return {}

    def split(self, made: Batch) -> Batch | list[Batch]:
        """Rows tagged by ``row_seeds`` -> one batch per seed (an ordinary run's as it is)."""
        return made


class SeedBatchedLayout(SeedLayout):
    """The seed-batched layout of ``seeds`` S > 0 seeds (``SeedLayout``)."""

    def __init__(self, seeds: int) -> None:
        self.seeds = seeds

    def rows(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(0, 1)

    def seeded(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(0, (self.seeds, -1))

    def grouped(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(1, (self.seeds, -1)).transpose(0, 1)

    def ungrouped(self, x: torch.Tensor) -> torch.Tensor:
        return x.transpose(0, 1).flatten(1, 2)

    def model_groups(self, x: torch.Tensor) -> torch.Tensor:
        return self.grouped(x).contiguous()

    def stacked_call(self, net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
        g = self.grouped(x)  # [S, N, B, in]
        return net(g.reshape(-1, *g.shape[-2:])).view(*g.shape[:-1], -1)

    def per_seed(self, rows: int) -> int:
        return rows // self.seeds

    def draw_shape(self, n: int, rows: int, *tail: int) -> tuple[int, ...]:
        return (self.seeds, n, rows // self.seeds, *tail)

    def drawing(self, draw: torch.Tensor) -> list[bool] | None:
        return self.seeded(draw).any(1).tolist()

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1).mean(1)

    def std(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1).std(1)

    def full(self, value: float, device: torch.device) -> torch.Tensor:
        return torch.full((self.seeds,), value, device=device)

    def row_seeds(self, rows: int, device: torch.device) -> dict[str, torch.Tensor]:
        seed = torch.arange(self.seeds, device=device)
        return {"seed": seed.repeat_interleave(rows // self.seeds)}

    def split(self, made: Batch) -> Batch | list[Batch]:
        return split_rows(made, "seed", self.seeds)


def seed_layout(seeds: int) -> SeedLayout:
    """The layout of an instance with ``seeds`` seeds (0: an ordinary run)."""
    return SeedBatchedLayout(seeds) if seeds else SeedLayout()


class SeedRows(MASAC):
    """MASAC with MIRA's shared state declared and its seed layout's functions."""

    mcfg: MIRAConfig
    source: ContextSource  # what z is inferred from (``encoder_input``)
    layout: SeedLayout
    horizon: int  # H (the longest one with rollout_horizon=auto)
    auto_horizon: bool
    agent_horizon: torch.Tensor  # [N] ([S, N] seed-batched), each agent's own H
    world_model: WorldModel  # the dynamics ensemble, opponent and reward models
    obs_index: torch.Tensor  # model data only
    obs_mask: torch.Tensor
    _model_steps: int

    # -------------------------------------------------------------- seed layout
    # The layout's reshapes (``SeedLayout``), under the names the probes read.
    def _rows(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, B, ...]`` -> ``[S * B, ...]``."""
        return self.layout.rows(x)

    def _seeded(self, x: torch.Tensor) -> torch.Tensor:
        """``[S * B, ...]`` -> ``[S, B, ...]`` (the inverse of ``_rows``)."""
        return self.layout.seeded(x)

    def _grouped(self, x: torch.Tensor) -> torch.Tensor:
        """Per agent on rows, ``[N or 1, S * B, ...]`` -> ``[S, N or 1, B, ...]``."""
        return self.layout.grouped(x)

    def _ungrouped(self, x: torch.Tensor) -> torch.Tensor:
        """``[S, N, B, ...]`` -> ``[N, S * B, ...]`` (the inverse of ``_grouped``)."""
        return self.layout.ungrouped(x)

    def _normal_rows(self, n: int, rows: int, active=None) -> torch.Tensor | None:
        """Seed-batched: standard-normal ``[N, rows, Z]`` on the seeds' rows, each seed's
        from its own generator (``active``: the seeds that draw); None for an ordinary run
        (whose caller draws from the global generator)."""
        shape = self.layout.draw_shape(n, rows, self.mcfg.latent_dim)
        noise = self.seed_noise(shape, active)
        return None if noise is None else self.layout.ungrouped(noise)
