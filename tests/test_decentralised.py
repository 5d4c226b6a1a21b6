"""Decentralised execution: an agent's action reads only what it observes itself.

``mira.history_others`` decides what MIRA's history encoder sees of the other agents'
past actions: nothing (``none``), the opponent model's prediction from o_i
(``predicted``), or their real actions (``true``, privileged). The first two must leave an
agent's action unchanged when everything about the *other* agents (their observations,
hence their actions) changes while its own observations stay fixed.
"""

from __future__ import annotations

import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.mira import MIRA, MIRAConfig, Trajectories, history_input
from mira_marl.envs import make_vec_env
from tests.test_mira import SMALL_SAC, small_mira


def _spec() -> EnvSpec:
    return EnvSpec.from_env(make_vec_env("predator_prey", 2, seed=0, max_cycles=25))


def _default_reading(history_others: str) -> MIRAConfig:
    """The default MIRA reading (history input, decoder, z for the actors), small."""
    return MIRAConfig(
        model_hidden=(32, 32),
        encoder_hidden=16,
        latent_dim=4,
        rollout_horizon=3,
        diagnostics_every=0,
        probe_every=0,
        history_others=history_others,
    )


def _randomise(algo: MIRA) -> None:
    """Weights and normalisers far from their initial values, so that every input matters."""
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in algo.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
    d = algo.encoder.in_norm.mean.shape[-1]
    algo.encoder.in_norm.update(torch.randn(algo.spec.num_agents, 256, d, generator=gen) * 3)


def _act_sequence(algo: MIRA, obs_seq: torch.Tensor) -> torch.Tensor:
    """Deterministic actions ``[T, E, N, A]`` of a fresh acting state along ``obs_seq [T,
    E, N, D]`` (no env: the observations are given)."""
    algo.load_act_state(None)
    state = torch.zeros(obs_seq.shape[1], algo.spec.state_dim)
    return torch.stack([algo.act(o, state, deterministic=True) for o in obs_seq])


@pytest.mark.parametrize("history_others", ["none", "predicted", "true"])
def test_an_agents_action_ignores_the_other_agents_past(history_others: str) -> None:
    spec = _spec()
    algo = MIRA(spec, SMALL_SAC, _default_reading(history_others))
    _randomise(algo)
    gen = torch.Generator().manual_seed(1)
    t, e, n, d = 6, 3, spec.num_agents, spec.obs_dim
    obs = torch.randn(t, e, n, d, generator=gen)
    other = obs.clone()
    # Agent 0's own observations stay; every other agent's change (so do their actions).
    other[:, :, 1:] = torch.randn(t, e, n - 1, d, generator=gen) * 2
    a, b = _act_sequence(algo, obs), _act_sequence(algo, other)
    assert not torch.allclose(a[:, :, 1:], b[:, :, 1:])  # the others did act differently
    same_for_agent0 = torch.allclose(a[:, :, 0], b[:, :, 0], atol=1e-6)
    # The privileged reading reads the others' real actions, so it changes (the check can
    # fail); the decentralised ones cannot.
    assert same_for_agent0 == (history_others != "true")


def test_the_default_reading_is_decentralised() -> None:
    assert MIRAConfig().history_others in ("none", "predicted")


def test_history_others_fills_the_others_slots_as_named() -> None:
    spec = _spec()
    b, length, n, d, a = 2, 5, spec.num_agents, spec.obs_dim, spec.action_dim
    obs = torch.randn(b, length, n, d)
    action = torch.rand(b, length, n, a)
    tr = Trajectories(obs, action, torch.ones(b, length, dtype=torch.bool), torch.tensor([4, 4]))
    taus = {}
    for mode in ("none", "predicted", "true"):
        algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", history_others=mode))
        taus[mode], _ = history_input(algo, tr)
        own = taus[mode][..., :-1, d : d + a]  # [N, B, H, A] the agent's own past actions
        torch.testing.assert_close(own, action[:, 1:-1].movedim(2, 0)[:, :, -own.shape[2] :])
    others = slice(d + a, None)
    assert bool((taus["none"][..., others] == 0).all())
    assert not torch.equal(taus["predicted"][..., :-1, others], taus["true"][..., :-1, others])
    # predicted: the opponent model's mean from o_i at each past step
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", history_others="predicted"))
    tau, _ = history_input(algo, tr)
    o_prev = obs[:, 1].transpose(0, 1)  # [N, B, D], the window's first step (H = 3)
    mean, _ = algo.opponent(o_prev)
    torch.testing.assert_close(tau[:, :, 0, others], mean.flatten(2))


def test_predicted_trains_the_opponent_model_and_not_the_dynamics() -> None:
    from mira_marl.core.buffers import ReplayBuffer
    from mira_marl.training.runner import fill_random

    env = make_vec_env("predator_prey", 4, seed=0)
    spec = EnvSpec.from_env(env)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", history_others="predicted"))
    assert not algo.trains_world_model and algo.trains_opponent_model
    buf = ReplayBuffer.for_env(env, 2000, seed=0)
    fill_random(env, buf, 120)
    assert algo.dynamics is None  # nothing reads it: not kept
    opp = [p.clone() for p in algo.opponent.parameters()]
    w = buf.sample_windows(
        64, algo.window_back + algo.window_length, pad=True, back=algo.window_back
    )
    out = algo.update(w.step(algo.window_back), w)
    assert "losses/opponent" in out and "losses/dynamics_nll" not in out
    assert any(not torch.equal(x, y) for x, y in zip(opp, algo.opponent.parameters(), strict=True))
    none = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", history_others="none"))
    assert not none.trains_opponent_model


def test_history_others_is_validated() -> None:
    with pytest.raises(ValueError, match="history_others"):
        MIRAConfig(history_others="real").validate()


def test_a_run_saved_before_history_others_is_read_as_it_trained(tmp_path) -> None:
    """Runs saved before the setting existed read the others' real actions; loading them
    with today's default would rebuild another algorithm than the one they trained."""
    import json
    from pathlib import Path

    from mira_marl.training.config import saved_config
    from mira_marl.training.evaluation import load_run_config

    kept = Path(__file__).resolve().parent.parent / "results/mira-model-data/runs/predator_prey-s0"
    data = json.loads((kept / "config.json").read_text())
    assert "history_others" not in data["mira"]
    data.pop("provenance", None)
    assert saved_config(data).mira.history_others == "true"
    (tmp_path / "config.json").write_text(json.dumps(data))
    assert load_run_config(tmp_path).mira.history_others == "true"
    data["mira"]["history_others"] = "predicted"
    assert saved_config(data).mira.history_others == "predicted"
