"""VDN (Sunehag et al. 2018): value decomposition, Q_team(s, a) = sum_i Q_i(o_i, a_i).

Per-agent Q networks over the agent's own observation (stacked, MLPs as the paper's
"similar MLP networks"; the original used recurrent agents), trained end to end on the
team reward with one TD target, y = r_team + gamma * sum_i max_a Q'_i(o'_i, a), and
epsilon-greedy exploration with a linear schedule. Discrete actions only (the paper
discretises the action space for VDN).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F

from mira_marl.algos.base import Algorithm, Capabilities, EnvSpec, linear_schedule
from mira_marl.algos.registry import config_group, register
from mira_marl.core.buffers import Batch
from mira_marl.core.nn import StackedMLP, polyak_update
from mira_marl.core.validation import (
    check_choice,
    check_discount_and_polyak,
    check_interval,
    check_ints,
    check_nonnegative,
    check_positive,
    check_widths,
)


@dataclass
class VDNConfig:
    """VDN hyperparameters (shared ones: the paper's Table 1)."""

    lr: float = 1e-3
    """Learning rate of the agents' Q networks."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Target-network Polyak rate."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the Q networks."""
    batch_size: int = 128
    """Transitions per gradient update."""
    epsilon_start: float = 1.0
    """Exploration probability at the start of learning."""
    epsilon_end: float = 0.05
    """Final exploration probability (Table 1's epsilon 0.95 read as greedy 95% of the time)."""
    epsilon_steps: int = 50_000
    """Env steps (summed over envs) over which epsilon decays linearly."""
    team_reward: Literal["sum", "mean"] = "sum"
    """Team reward from the agents' rewards: their sum (the reported episode return) or mean."""
    double_q: bool = False
    """Pick the target's argmax with the online network (double DQN); the original VDN does not."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip (0 disables)."""

    def validate(self, where: str = "vdn.") -> None:
        check_positive(self, where, "lr")
        check_discount_and_polyak(self, where)
        check_widths(self, where)
        check_ints(self, where, {"batch_size": 1, "epsilon_steps": 1})
        check_interval(self, where, ["epsilon_start", "epsilon_end"], 0, 1)
        check_choice(self, where, "team_reward", ("sum", "mean"))
        check_nonnegative(self, where, "max_grad_norm")


config_group("vdn", VDNConfig, "VDN hyperparameters.")


class VDN(Algorithm):
    name: ClassVar[str] = "vdn"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=False, discrete_actions=True, seed_batch=True
    )
    config_cls: ClassVar[type] = VDNConfig

    explore_steps: torch.Tensor

    def __init__(
        self,
        spec: EnvSpec,
        cfg: VDNConfig,
        *,
        device: str | torch.device = "cpu",
        compile: bool = False,
        seeds: int = 0,
    ) -> None:
        super().__init__(spec, cfg)
        # seeds > 0: seed-batched (``Algorithm.seeds``), inputs and outputs with a leading [S].
        self.seeds = seeds
        n = max(seeds, 1) * spec.num_agents
        self.q = StackedMLP(n, spec.obs_dim, cfg.hidden, spec.action_dim)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        # Env steps acted with exploration so far (drives epsilon; saved with the module).
        self.register_buffer("explore_steps", torch.zeros((), dtype=torch.long))
        self.to(device)
        self.opt = self.adam(self.q.parameters(), cfg.lr)
        self._loss_fn = torch.compile(self._loss, fullgraph=True) if compile else self._loss

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"q": self.opt}

    def epsilon(self) -> float:
        c = self.cfg
        return linear_schedule(
            float(self.explore_steps), c.epsilon_start, c.epsilon_end, c.epsilon_steps
        )

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        greedy = self.q(obs.transpose(-3, -2)).argmax(-1).transpose(-2, -1)
        if deterministic:  # [..., E, N]
            return greedy
        e, n = greedy.shape[-2:]
        eps = self.epsilon()
        self.explore_steps += e
        a = self.spec.action_dim
        if self.seeds:  # each seed's draws from its own generator
            u = self.seed_draw(
                greedy.shape, lambda size, g, d: torch.rand(size, generator=g, device=d)
            )
            pick = self.seed_draw(
                greedy.shape, lambda size, g, d: torch.randint(0, a, size, generator=g, device=d)
            )
            assert u is not None and pick is not None  # seed-batched: never None
            return torch.where(u < eps, pick, greedy)
        explore = torch.rand((e, n), device=obs.device) < eps
        return torch.where(explore, torch.randint_like(greedy, a), greedy)

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        loss, q_team = self._loss_fn(
            batch.obs, batch.action, batch.reward, batch.next_obs, batch.terminated
        )
        self.opt.zero_grad(set_to_none=True)
        loss.sum().backward()  # seed-batched: [S] losses, each seed's own gradient
        self._clip(self.q.parameters())
        self.opt.step()
        polyak_update(self.q_target, self.q, self.cfg.tau)
        return {
            "losses/td": loss.detach(),
            "charts/q_team": q_team,
            "charts/epsilon": torch.full(loss.shape, self.epsilon(), device=loss.device),
        }

    def team_reward(self, reward: torch.Tensor) -> torch.Tensor:
        return reward.sum(-1) if self.cfg.team_reward == "sum" else reward.mean(-1)

    def _loss(self, obs, action, reward, next_obs, terminated):
        """TD error of Q_team = sum_i Q_i(o_i, a_i) against r_team + gamma * sum_i max_a Q'_i(o'_i, a)."""
        q_all = self.q(obs.transpose(-3, -2))  # [..., N, B, A]
        action = action.transpose(-2, -1)[..., None]  # [..., N, B, 1]
        q_taken = q_all.gather(-1, action).squeeze(-1)  # [..., N, B]
        q_team = q_taken.sum(-2)  # [..., B]
        with torch.no_grad():
            o2 = next_obs.transpose(-3, -2)
            q_next = self.q_target(o2)  # [..., N, B, A]
            if self.cfg.double_q:
                best = self.q(o2).argmax(-1, keepdim=True)
                v_next = q_next.gather(-1, best).squeeze(-1)
            else:
                v_next = q_next.max(-1).values  # [..., N, B]
            y = self.team_reward(reward) + self.cfg.gamma * (1.0 - terminated) * v_next.sum(-2)
        if self.seeds:  # one loss per seed
            return ((q_team - y) ** 2).mean(-1), q_team.detach().mean(-1)
        return F.mse_loss(q_team, y), q_team.detach().mean()


register(
    "vdn",
    VDN,
    group="vdn",
    summary="value decomposition, sum of per-agent Q (Sunehag et al. 2018)",
)
