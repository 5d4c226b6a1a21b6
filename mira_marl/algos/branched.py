"""Branched model rollouts (MBPO's, shared by MAMBPO and MIRA's model data): from real
replay states, act with the current policy, step the learned model, reward the model
transition, and collect the transitions; each algorithm supplies its own pieces."""

from __future__ import annotations

from collections.abc import Callable

import torch

from mira_marl.core.buffers import Batch, cat_batches, rollout_step

#: ``(j, obs [B, N, D], state [B, S]) -> action [B, N, A]``: the action of model step j.
PolicyFn = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]
#: ``(j, obs, state, action) -> (next_obs [B, N, D], next_state [B, S])``: model step j.
ModelStepFn = Callable[
    [int, torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]
]
#: ``(obs, state, action, next_obs, next_state) -> reward [B, N]``.
RewardFn = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor
]
#: ``(j, [obs, state, action, reward, next_obs, next_state, t]) -> (those rows, extra)``:
#: the rows of model step j to keep, and what each kept row carries besides.
CollectFn = Callable[[int, list[torch.Tensor]], tuple[list[torch.Tensor], dict]]


def branched_rollout(
    obs: torch.Tensor,
    state: torch.Tensor,
    t: torch.Tensor,
    horizon: int,
    limit: int,
    policy: PolicyFn,
    model_step: ModelStepFn,
    reward: RewardFn,
    collect: CollectFn,
    first_action: torch.Tensor | None = None,
) -> Batch:
    """``horizon`` model steps from the real ``obs``, ``state`` at episode step ``t`` (each
    with a leading row dim, as the algorithm lays them out): step j acts with ``policy``
    (``first_action`` instead at j = 0 where given, the replayed action), steps the model
    (``model_step``) and rewards it (``reward``); ``collect`` picks each step's rows and
    their extras, which ``rollout_step`` turns into transitions at episode step ``t + j``
    (past ``limit``, the episode's step limit, dropped; its last step truncated). Returns
    every step's transitions, in order."""
    rows = []
    for j in range(horizon):
        action = first_action if j == 0 and first_action is not None else policy(j, obs, state)
        next_obs, next_state = model_step(j, obs, state, action)
        r = reward(obs, state, action, next_obs, next_state)
        (o, st, ac, rw, o2, st2, tj), extra = collect(
            j, [obs, state, action, r, next_obs, next_state, t + j]
        )
        rows.append(rollout_step(o, st, ac, rw, o2, st2, tj, limit, extra=extra))
        obs, state = next_obs, next_state
    return cat_batches(rows)
