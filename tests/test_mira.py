"""MIRA: world model, opponent models, encoder, rollouts, presets, resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.masac import MASACConfig
from mira_marl.algos.mira import MIRA, MIRAConfig, Trajectories
from mira_marl.analysis.diagnostics import k_step_errors
from mira_marl.cli import main
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.core.models import (
    DynamicsEnsemble,
    OpponentModel,
    StackedLSTMCell,
    TrajectoryEncoder,
    kl_to_standard_normal,
    lstm_final_state,
)
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import Runner, fill_random

SMALL_SAC = MASACConfig(hidden=(32, 32), batch_size=64)


def small_mira(**kw) -> MIRAConfig:
    """A small MIRA in Algorithms 1-2's literal reading (imagined rollouts, the
    transition's own z in the target, z in the critic, no decoder), which most of these
    tests are about; the defaults (real past window, next z in the target, z for the
    actors only with a decoder of the others' actions) are tested in test_latent.py."""
    base = dict(
        encoder_input="imagined",
        target_z="current",
        critic_z="sample",
        decoder="none",
        model_hidden=(32, 32),
        encoder_hidden=16,
        latent_dim=4,
        rollout_horizon=3,
        diagnostics_every=0,
    )
    base.update(kw)
    return MIRAConfig(**base)


def env_and_buffer(scenario: str = "predator_prey", steps: int = 60):
    env = make_vec_env(scenario, 8, seed=0)
    buf = ReplayBuffer.for_env(env, 8 * steps)
    fill_random(env, buf, steps)
    return env, buf


# ------------------------------------------------------------------------------ components


def test_dynamics_loss_falls_and_members_agree_on_data_only() -> None:
    torch.manual_seed(0)
    n, d, ja = 2, 4, 6
    model = DynamicsEnsemble(5, n, d, ja, (64, 64), torch.ones(n, d))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    x = torch.rand(n, 512, d + ja) * 2 - 1  # data lives in [-1, 1]
    delta = 0.1 * torch.sin(3 * x[..., :d]) + 0.05 * x[..., d : 2 * d]
    model.in_norm.update(x)
    model.out_norm.update(delta)
    losses = []
    for _ in range(400):
        loss, _ = model.loss(x, delta, torch.randint(0, 512, (5, 512)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) - 20
    with torch.no_grad():
        on, _ = model.predict_delta(x[:, :256])
        off, _ = model.predict_delta(x[:, :256] * 8.0)  # far outside the training range
    spread_on = on.std(0).mean()
    spread_off = off.std(0).mean()
    assert spread_off > 5 * spread_on
    # On data the ensemble mean fits the target (|delta| is ~0.07 on average).
    assert (on.mean(0) - delta[:, :256]).abs().mean() < 0.01


def test_opponent_model_learns_a_scripted_deterministic_policy() -> None:
    torch.manual_seed(0)
    n, d, a = 3, 6, 5
    low, high = torch.zeros(n, a), torch.ones(n, a)
    model = OpponentModel(n, d, a, (64, 64), low, high)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    w = torch.randn(d, a)
    obs = torch.randn(n, 1024, d)
    # Every other agent j plays sigmoid(o_i @ w + j): deterministic given o_i.
    target = torch.stack(
        [torch.sigmoid(obs @ w + j) for j in range(n - 1)], dim=2
    )  # [N, B, N-1, A]
    for _ in range(600):
        loss, per_agent = model.loss(obs, target, rho=0.01)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = model.sample(obs, deterministic=True)
    assert pred.shape == target.shape
    assert (pred - target).abs().mean() < 0.03
    assert per_agent.shape == (n,)
    sampled = model.sample(obs)
    assert sampled.min() >= 0 and sampled.max() <= 1


def test_kl_is_zero_for_the_prior_and_positive_otherwise() -> None:
    zero = torch.zeros(3, 7, 4)
    assert torch.all(kl_to_standard_normal(zero, zero) == 0)
    assert torch.all(kl_to_standard_normal(zero + 0.5, zero) > 0)
    assert torch.all(kl_to_standard_normal(zero, zero - 1) > 0)


def test_encoder_masks_padding_and_shapes() -> None:
    torch.manual_seed(0)
    enc = TrajectoryEncoder(2, 5, 16, 3)
    tau = torch.randn(2, 4, 6, 5)
    mask = torch.ones(2, 4, 6, dtype=torch.bool)
    mask[:, :, 3:] = False
    mean, logvar = enc(tau, mask)
    assert mean.shape == logvar.shape == (2, 4, 3)
    # Steps after the mask do not matter.
    tau2 = tau.clone()
    tau2[:, :, 3:] = 100.0
    mean2, _ = enc(tau2, mask)
    torch.testing.assert_close(mean, mean2)
    emb, none = TrajectoryEncoder(2, 5, 16, 3, gaussian=False)(tau)
    assert emb.shape == (2, 4, 3) and none is None


def _lstm_by_steps(cell: StackedLSTMCell, x: torch.Tensor, mask: torch.Tensor | None):
    """Reference: the step cell under plain autograd, state held where the mask is off."""
    g, b, steps, _ = x.shape
    h = x.new_zeros(g, b, cell.hidden)
    c = torch.zeros_like(h)
    for k in range(steps):
        h_new, c_new = cell(cell.ih(x[:, :, k]), (h, c))
        if mask is None:
            h, c = h_new, c_new
        else:
            keep = mask[:, :, k, None]
            h, c = torch.where(keep, h_new, h), torch.where(keep, c_new, c)
    return h


@pytest.mark.parametrize("masked", [False, True])
def test_hand_written_lstm_matches_autograd_and_finite_differences(masked: bool) -> None:
    torch.manual_seed(0)
    cell = StackedLSTMCell(2, 3, 4).double()
    x = torch.randn(2, 5, 4, 3, dtype=torch.float64)
    # Prefix masks as the replay windows have (valid until an episode ends), plus one
    # fully padded row and one with a gap, which must hold the state as well.
    mask = torch.ones(2, 5, 4, dtype=torch.bool)
    mask[:, 1, 2:] = False
    mask[0, 2, :] = False
    mask[1, 3, 1] = False
    mask = mask if masked else None
    # A single step has no recurrent matmul (h^0 = 0) and no dW_hh contribution.
    mask1 = None if mask is None else mask[:, :, :1]
    one = lstm_final_state(cell, x[:, :, :1], mask1)
    torch.testing.assert_close(one, _lstm_by_steps(cell, x[:, :, :1], mask1))
    if masked:
        assert torch.all(one[0, 2] == 0)
    one.sum().backward()
    assert torch.all(cell.hh_weight.grad == 0)
    cell.zero_grad()
    out = lstm_final_state(cell, x, mask)
    ref = _lstm_by_steps(cell, x, mask)
    torch.testing.assert_close(out, ref)
    w = torch.randn_like(out)
    grads = torch.autograd.grad((out * w).sum(), list(cell.parameters()))
    ref_grads = torch.autograd.grad((ref * w).sum(), list(cell.parameters()))
    for got, want in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want)
    x_in = x.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda xx, whh: lstm_final_state(cell, xx, mask) + 0 * whh.sum(),
        (x_in, cell.hh_weight),
    )
    if masked:  # a fully padded sequence keeps the zero initial state
        assert torch.all(out[0, 2] == 0)


# --------------------------------------------------------------------------------- MIRA


def test_imagined_rollout_and_window_shapes() -> None:
    env, buf = env_and_buffer()
    algo = MIRA(EnvSpec.from_env(env), SMALL_SAC, small_mira(rollout_horizon=4))
    assert algo.window_length == 5
    obs, state = env.reset()
    tau = algo.imagine(obs.transpose(0, 1), torch.zeros(3, 8, 4))
    feat = env.obs_dim + 3 * 5
    assert tau.shape == (3, 8, 5, feat)  # [agents, envs, H + 1, features]
    torch.testing.assert_close(tau[:, :, 0, : env.obs_dim], obs.transpose(0, 1))  # step 0 is real
    assert not torch.allclose(tau[:, :, 1, : env.obs_dim], tau[:, :, 0, : env.obs_dim])
    a = algo.act(obs, state)
    assert a.shape == (8, 3, 5) and a.min() >= 0 and a.max() <= 1
    w = buf.sample_windows(32, algo.window_length, pad=True)
    real = algo.trajectory_features(w.obs, w.action)
    assert real.shape == (3, 32, 5, feat)
    # Own action first, then the others in increasing order.
    torch.testing.assert_close(real[1, :, :, env.obs_dim : env.obs_dim + 5], w.action[:, :, 1])
    torch.testing.assert_close(real[1, :, :, env.obs_dim + 5 : env.obs_dim + 10], w.action[:, :, 0])


@pytest.mark.slow
def test_compiled_act_path_matches_eager() -> None:
    """``compile=True`` also compiles the act path's latent (imagine + encode; about a
    minute to compile). With its draws taken out (the actor's mean inside the rollout,
    the opponent models' mean, the ensemble's mean, z's mean) the compiled act gives
    eager's actions to float rounding, over a held z's resets and a new draw."""
    import functools

    env, _ = env_and_buffer(steps=10)
    spec = EnvSpec.from_env(env)
    changes = {"propagation": "ensemble_mean", "opponent_actions": "mean", "z_hold": 2}

    def build(compile: bool) -> MIRA:
        torch.manual_seed(0)
        algo = MIRA(spec, SMALL_SAC, small_mira(**changes), compile=compile)
        # The rollout's own actions as the actor's mean: nothing is drawn.
        mean_action = functools.partial(type(algo.actor).sample, algo.actor)
        algo.actor.sample = lambda x, deterministic=False, eps=None: mean_action(x, True)
        return algo

    eager, compiled = build(False), build(True)
    assert compiled._act_encode_fn is not compiled._act_encode
    obs, state = env.reset()
    for _ in range(4):
        want = eager.act(obs, state, deterministic=True)
        got = compiled.act(obs, state, deterministic=True)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(compiled._act[8]["z"], eager._act[8]["z"], rtol=1e-5, atol=1e-5)
        out = env.step(want)
        for m in (eager, compiled):
            m.reset_episodes(out.done)
        obs, state = out.obs, out.state


def test_ensemble_mean_rollout_follows_the_model() -> None:
    env, _ = env_and_buffer(steps=10)
    algo = MIRA(
        EnvSpec.from_env(env), SMALL_SAC, small_mira(propagation="ensemble_mean", rollout_horizon=1)
    )
    obs, _ = env.reset()
    o = obs.transpose(0, 1)
    torch.manual_seed(5)
    tau = algo.imagine(o, torch.zeros(3, 8, 4))
    torch.manual_seed(5)
    own, _ = algo.actor.sample(torch.cat((o, torch.zeros(3, 8, 4)), -1))
    others = algo.opponent.sample(o)
    mu, _ = algo.dynamics.predict_delta(torch.cat((o, algo.joint_of(own, others)), -1))
    torch.testing.assert_close(tau[:, :, 1, : env.obs_dim], o + mu.mean(0))


@pytest.mark.parametrize("encoder_input", ["imagined", "real"])
def test_mira_update_trains_every_part_and_reports_diagnostics(encoder_input: str) -> None:
    torch.manual_seed(0)
    env, buf = env_and_buffer()
    algo = MIRA(
        EnvSpec.from_env(env),
        SMALL_SAC,
        small_mira(diagnostics_every=1, encoder_input=encoder_input),
    )
    before = {k: v.clone() for k, v in algo.state_dict().items()}
    history = []
    for _ in range(40):
        w = buf.sample_windows(64, algo.window_length, pad=True)
        history.append(algo.update(w.first(), w))
    after = algo.state_dict()
    for prefix in (
        "world_model.dynamics.net",
        "world_model.opponent.net",
        "encoder.cell",
        "encoder.head",
        "actor.net",
        "critic.net",
    ):
        keys = [k for k in after if k.startswith(prefix)]
        assert keys and any(not torch.equal(before[k], after[k]) for k in keys), prefix
    for key in (
        "losses/dynamics_nll",
        "losses/opponent",
        "losses/opponent/adversary_1",
        "losses/kl",
        "model/k_step_error/3",
        "charts/z_posterior_std",
    ):
        assert key in history[-1], key
    nll = [float(h["losses/dynamics_nll"]) for h in history]
    assert np.mean(nll[-5:]) < np.mean(nll[:5])
    errs = k_step_errors(algo, buf.sample_windows(64, 4, pad=True), 3)
    assert errs.shape == (3,) and torch.isfinite(errs).all()
    assert errs[2] >= errs[0]  # open-loop error grows with k


@pytest.mark.parametrize("encoder_input", ["imagined", "real"])
def test_target_z_next_and_previous_rollout_z_run(encoder_input: str) -> None:
    env, buf = env_and_buffer()
    algo = MIRA(
        EnvSpec.from_env(env),
        SMALL_SAC,
        small_mira(target_z="next", rollout_z="previous", encoder_input=encoder_input),
    )
    assert algo.window_length == 5
    w = buf.sample_windows(32, algo.window_length, pad=True)
    out = algo.update(w.first(), w)
    assert torch.isfinite(out["losses/critic"])
    obs, state = env.reset()
    algo.act(obs, state)
    assert 8 in algo._act and bool(algo._act[8]["z"].abs().sum() > 0)
    algo.reset_episodes(torch.ones(8, dtype=torch.bool))
    assert torch.all(algo._act[8]["z"] == 0)


@pytest.mark.parametrize("target_z", ["current", "next"])
@pytest.mark.parametrize("encoder_input", ["imagined", "real"])
def test_encoder_input_decides_what_the_encoder_is_trained_on(
    encoder_input: str, target_z: str
) -> None:
    torch.manual_seed(0)
    env, buf = env_and_buffer()
    algo = MIRA(
        EnvSpec.from_env(env),
        SMALL_SAC,
        small_mira(encoder_input=encoder_input, target_z=target_z),
    )
    w = buf.sample_windows(32, algo.window_length, pad=True)
    seen: list[torch.Tensor] = []
    real_encode = algo.encode
    algo.encode = lambda tau, mask=None, sample=True, **kw: (  # type: ignore[method-assign]
        seen.append(tau) or real_encode(tau, mask, sample, **kw)
    )
    before = algo.encoder.cell.hh_weight.detach().clone()
    out = algo.update(w.first(), w)
    assert torch.isfinite(out["losses/critic"]) and torch.isfinite(out["losses/kl"])
    assert not torch.equal(before, algo.encoder.cell.hh_weight)  # trained through critic + KL
    n, h1 = algo.spec.num_agents, algo.mcfg.rollout_horizon + 1
    assert len(seen) == (2 if target_z == "next" else 1)
    assert seen[0].shape[:3] == (n, 32, h1)
    d = algo.spec.obs_dim
    real = w.obs[:, :h1].permute(2, 0, 1, 3)  # [N, B, H + 1, D]
    torch.testing.assert_close(seen[0][:, :, 0, :d], real[:, :, 0])  # both start at real o^t
    if encoder_input == "imagined":
        # Then the model's predictions from the batch's o^t, not the replay window.
        assert not torch.allclose(seen[0][:, :, 1, :d], real[:, :, 1])
    else:
        # The real window o^t .. o^{t+H} (padding after an episode end is masked, not dropped).
        torch.testing.assert_close(seen[0][..., :d], real)


def test_mira_config_validation() -> None:
    with pytest.raises(
        ValueError, match="rollout_horizon must be an integer >= 1 or 'auto', got 0"
    ):
        MIRAConfig(rollout_horizon=0).validate()
    with pytest.raises(ValueError, match="propagation must be one of"):
        MIRAConfig(propagation="tsinf").validate()
    with pytest.raises(ValueError, match="beta must be 0 with latent='embedding'"):
        MIRAConfig(latent="embedding").validate()
    with pytest.raises(ValueError, match="z_hold must be an integer >= 0, got -1"):
        MIRAConfig(z_hold=-1).validate()
    with pytest.raises(ValueError, match="encoder_input must be one of"):
        MIRAConfig(encoder_input="future").validate()
    with pytest.raises(ValueError, match="decoder must be one of"):
        MIRAConfig(decoder="state").validate()
    with pytest.raises(ValueError, match="probe_samples must be an integer >= 64"):
        MIRAConfig(probe_samples=8).validate()


# ------------------------------------------------------------------------ runner / presets


def tiny(run_dir: Path, algo: str = "mira", episodes: int = 32) -> TrainConfig:
    return TrainConfig(
        algo=algo,
        run_dir=run_dir,
        schedule=ScheduleConfig(episodes=episodes, warmup_steps=200, updates_per_step=1.0),
        logging=LoggingConfig(
            log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
        ),
        masac=SMALL_SAC,
        # Presets fix their own reading; only plain "mira" gets the literal one pinned.
        mira=small_mira(diagnostics_every=5)
        if algo == "mira"
        else small_mira(
            diagnostics_every=5,
            encoder_input=MIRAConfig.encoder_input,
            target_z=MIRAConfig.target_z,
        ),
    )


@pytest.mark.parametrize("algo", ["mira", "mira-i", "mira-q", "mira-w"])
def test_every_preset_trains_end_to_end(tmp_path, algo) -> None:
    summary = Runner(tiny(tmp_path / algo, algo)).run()
    assert summary["episodes"] == 32 and np.isfinite(summary["convergence_reward"])
    saved = json.loads((tmp_path / algo / "config.json").read_text())
    row = io.read_csv(tmp_path / algo / "metrics.csv")[-1]
    if algo == "mira":
        assert saved["mira"]["beta"] == 0.1 and saved["mira"]["latent"] == "gaussian"
        assert row["losses/kl"] > 0 and "time/imagine_s" in row and "model/k_step_error/1" in row
    if algo == "mira-i":
        assert saved["mira"]["beta"] == 0.0
    if algo == "mira-q":
        assert saved["mira"]["latent"] == "embedding" and row["losses/kl"] == 0
    if algo == "mira-w":
        assert "losses/kl" not in row


def test_preset_conflicts_are_errors(tmp_path) -> None:
    cfg = tiny(tmp_path / "x", "mira-i")
    cfg.mira.beta = 0.5
    with pytest.raises(ValueError, match=r"--algo mira-i fixes beta=0.0, but beta=0.5"):
        cfg.validate()
    cfg = tiny(tmp_path / "y", "mira-q")
    cfg.mira.latent = "gaussian"  # the default: the preset's value applies
    cfg.validate()
    cfg.mira.beta = 0.0  # agrees with the preset
    cfg.validate()


def test_cli_rollout_horizon_flag(tmp_path) -> None:
    run = tmp_path / "h2"
    main(
        [
            "train",
            "--algo",
            "mira",
            "--mira.rollout_horizon",
            "2",
            "--schedule.episodes",
            "16",
            "--schedule.warmup_steps",
            "100",
            "--logging.log_every",
            "16",
            "--logging.eval_episodes",
            "4",
            "--logging.progress",
            "off",
            "--run-dir",
            str(run),
            "--masac.hidden",
            "16",
            "--masac.batch-size",
            "32",
            "--mira.model_hidden",
            "16",
            "--mira.encoder_hidden",
            "8",
        ]
    )
    saved = json.loads((run / "config.json").read_text())
    assert saved["mira"]["rollout_horizon"] == 2


def test_mira_same_seed_same_results_and_resume_restores_everything(tmp_path) -> None:
    a = Runner(tiny(tmp_path / "a")).run()
    b = Runner(tiny(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    ra, rb = (
        io.read_csv(tmp_path / "a" / "metrics.csv"),
        io.read_csv(tmp_path / "b" / "metrics.csv"),
    )
    assert [r["losses/dynamics_nll"] for r in ra] == [r["losses/dynamics_nll"] for r in rb]
    assert [r["losses/critic"] for r in ra] == [r["losses/critic"] for r in rb]
    # Resume: every network, optimiser and normaliser comes back.
    first = Runner(tiny(tmp_path / "a"), resume=True)
    src = Runner(tiny(tmp_path / "c"))
    src.run()
    again = Runner(tiny(tmp_path / "c"), resume=True)
    for k, v in src.algo.state_dict().items():
        torch.testing.assert_close(again.algo.state_dict()[k], v, msg=k)
    for name in (
        "world_model.dynamics.in_norm.mean",
        "world_model.dynamics.out_norm.m2",
        "encoder.in_norm.count",
    ):
        assert (
            torch.equal(again.algo.state_dict()[name], src.algo.state_dict()[name])
            and src.algo.state_dict()[name].abs().sum() > 0
        )
    for opt_name, opt in src.algo.optimizers().items():
        assert (
            again.algo.optimizers()[opt_name].state_dict()["state"].keys()
            == opt.state_dict()["state"].keys()
        ), opt_name
    assert first.episodes == 32


# ------------------------------------------------------------ self-adjusting horizon
def test_select_horizon_on_known_error_curves() -> None:
    from mira_marl.analysis.diagnostics import select_horizon

    nan = float("nan")
    errors = torch.tensor(
        [
            # agent 0: good to k=3; agent 1: bad from k=1; agent 2: good throughout;
            # agent 3: good at k=1, 2, then no window that long (NaN), then "good" again
            [0.01, 0.50, 0.01, 0.01],
            [0.05, 0.60, 0.02, 0.02],
            [0.09, 0.70, 0.03, nan],
            [0.20, 0.80, 0.04, 0.01],
            [0.05, 0.90, 0.05, 0.01],  # below the threshold again, but after a bad step
        ]
    )  # [K=5, N=4]
    scale = torch.tensor([1.0, 1.0, 1.0, 1.0])
    assert select_horizon(errors, scale, 0.1).tolist() == [3, 1, 5, 2]
    assert select_horizon(errors, scale, 0.1, longest=4).tolist() == [3, 1, 4, 2]
    # The threshold is relative to each agent's observation scale.
    assert select_horizon(errors, torch.tensor([0.1, 10.0, 1.0, 1.0]), 0.1).tolist() == [1, 5, 5, 2]


def test_auto_horizon_picks_per_agent_lengths_and_masks_the_rest(tmp_path) -> None:
    env = make_vec_env("predator_prey", 4, seed=0)
    spec = EnvSpec.from_env(env)
    with pytest.raises(ValueError, match="rollout_horizon='auto' picks"):
        small_mira(encoder_input="history", rollout_horizon="auto").validate()
    with pytest.raises(ValueError, match="rollout_horizon must be an integer >= 1 or 'auto'"):
        small_mira(rollout_horizon=0).validate()
    cfg = small_mira(rollout_horizon="auto", max_rollout_horizon=4, horizon_every=3)
    algo = MIRA(spec, SMALL_SAC, cfg)
    assert algo.horizon == 4 and algo.window_length == 5
    assert algo.agent_horizon.tolist() == [1, 1, 1]  # until the model has been measured
    buf = ReplayBuffer.for_env(env, 2000, seed=0)
    fill_random(env, buf, 120)
    w = buf.sample_windows(64, algo.window_back + algo.window_length, pad=True, back=0)
    for _ in range(3):
        out = algo.update(w.step(0), w)
    assert {f"model/horizon/{a}" for a in spec.agents} <= set(out)
    # The choice is select_horizon on this update's windows; a threshold nothing meets
    # gives 1 and one everything meets gives the cap.
    algo.mcfg.horizon_threshold = 1e-12
    algo._choose_horizons(w)
    assert algo.agent_horizon.tolist() == [1, 1, 1]
    algo.mcfg.horizon_threshold = 1e12
    algo._choose_horizons(w)
    assert algo.agent_horizon.tolist() == [4, 4, 4]
    # Steps past an agent's H are masked out of its encoder input.
    from mira_marl.algos.mira import imagined_input

    algo.agent_horizon.copy_(torch.tensor([1, 2, 4]))
    tr = Trajectories(w.obs, w.action, w.valid, torch.zeros(64, dtype=torch.long))
    tau, mask = imagined_input(algo, tr)
    assert tau.shape[2] == 5 and mask.shape == (3, 64, 5)
    assert mask[:, 0].sum(-1).tolist() == [2, 3, 5]

    # A run end to end, resumed with its choices.
    def auto_run() -> TrainConfig:
        run = tiny(tmp_path / "auto")
        run.mira = small_mira(
            rollout_horizon="auto", max_rollout_horizon=3, horizon_every=20, horizon_threshold=0.3
        )
        return run

    src = Runner(auto_run())
    src.run()
    rows = io.read_csv(tmp_path / "auto" / "metrics.csv")
    assert all(1 <= rows[-1][f"model/horizon/{a}"] <= 3 for a in spec.agents)
    assert (
        json.loads((tmp_path / "auto" / "config.json").read_text())["mira"]["rollout_horizon"]
        == "auto"
    )
    again = Runner(auto_run(), resume=True)
    try:
        assert again.algo.horizon == 3
        assert torch.equal(again.algo.agent_horizon, src.algo.agent_horizon)
    finally:
        again.lock.release()
