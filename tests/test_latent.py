"""MIRA's latent variable: encoder inputs, held z, warm-up, anneal, probe, controls."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.mira import MIRA, Trajectories, history_input, opponent_motion_target
from mira_marl.analysis.diagnostics import latent_information, probe_gain
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.runner import Runner, evaluate
from tests.script_loader import load_script
from tests.test_mira import SMALL_SAC, small_mira, tiny

# ------------------------------------------------------------------------------- probe


def test_probe_finds_a_known_variable_and_nothing_in_noise() -> None:
    torch.manual_seed(0)
    g, b = 3, 4096
    x = torch.randn(g, b, 10)
    hidden = torch.randn(g, b, 1)  # what y holds beyond x
    y = torch.cat((torch.sin(x[..., :2]), hidden + 0.3 * torch.randn(g, b, 1)), -1)
    informative = torch.cat((hidden + 0.3 * torch.randn(g, b, 1), torch.randn(g, b, 7)), -1)
    noise = torch.randn(g, b, 8)
    encodes_x = x[..., :8] + 0.1 * torch.randn(g, b, 8)  # z that only repeats o
    gain_info = probe_gain(x, informative, y)
    assert gain_info.shape == (g,) and bool((gain_info > 0.2).all())
    for z in (noise, encodes_x):
        assert bool((probe_gain(x, z, y).abs() < 0.03).all())


def test_a_target_entry_constant_on_the_fitted_rows_cannot_blow_the_probe_up() -> None:
    """An entry that did not move in the fitted rows (std ~1e-9) but moves in the held-out
    ones would be standardised by 1e-9 and swamp the score (a probe once read -6.4)."""
    from mira_marl.analysis.diagnostics import probe_r2

    torch.manual_seed(0)
    g, b = 2, 4096
    x = torch.randn(g, b, 6)
    y = torch.cat((x[..., :2] + 0.1 * torch.randn(g, b, 2), torch.zeros(g, b, 1)), -1)
    n_fit = int(b * 0.75)
    y[:, :n_fit, 2] = 1e-9 * torch.randn(g, n_fit)
    y[:, n_fit:, 2] = torch.randn(g, b - n_fit)  # moves only where the probe scores
    r2_x, r2_xz = probe_r2(x, torch.randn(g, b, 4), y)
    assert bool((r2_x > 0.9).all() & (r2_xz > 0.9).all())


def test_probe_gain_is_measured_against_z_shuffled() -> None:
    """A one-hot target that is a non-linear function of x (a hidden type that x partly
    reveals): the (x, z) regressor has more random features than the x-only one, which
    alone changes its fit (``capacity``); the gain compares it with the same regressor on
    z shuffled across rows, so noise scores about 0 and a z that knows the type clearly
    more. (On a mixture prey, noise z once "gained" 0.019 against o alone.)"""
    from mira_marl.analysis.diagnostics import probe_r2, probe_scores

    torch.manual_seed(0)
    g, b = 2, 4096
    x = torch.randn(g, b, 6)
    kind = (x[..., 0] * x[..., 1] > 0).long() + 2 * (x[..., 2].abs() > 1).long()  # 4 types
    y = torch.nn.functional.one_hot(kind, 4).float()
    noise = torch.randn(g, b, 8)
    scores = probe_scores(x, noise, y)
    r2_x, r2_xz = probe_r2(x, noise, y)
    assert torch.allclose(scores["gain"] + scores["capacity"], r2_xz - r2_x, atol=1e-5)
    assert bool((scores["gain"].abs() < 0.03).all())
    knows = torch.nn.functional.one_hot(kind, 4).float() + 0.3 * torch.randn(g, b, 4)
    assert bool((probe_gain(x, knows, y) > 0.2).all())


def test_probe_runs_on_several_threads() -> None:
    """A run with ``--system.threads 2`` probes on two torch threads. Batched LU on the CPU
    (``torch.linalg.solve``) then runs MKL's getrf concurrently and corrupts its pivots
    (pytorch/pytorch#142815): such a run died at its first probe. The probe's ridge fit
    must give the same R^2 on two threads as on one."""
    from mira_marl.analysis.diagnostics import probe_r2

    torch.manual_seed(0)
    g, b = 3, 1024
    x = torch.randn(g, b, 6)
    z = torch.randn(g, b, 4)
    y = x[..., :3] + 0.5 * torch.randn(g, b, 3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = probe_r2(x, z, y)
        torch.set_num_threads(2)
        two = probe_r2(x, z, y)
    finally:
        torch.set_num_threads(threads)
    for a, c in zip(one, two, strict=True):
        assert torch.allclose(a, c, atol=1e-5)
    assert bool((one[0] > 0.6).all())  # a real fit, not a degenerate one


def test_probe_needs_rows() -> None:
    with pytest.raises(ValueError, match="at least 4 rows"):
        probe_gain(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), torch.zeros(1, 3, 1))


# --------------------------------------------------------------------- acting and holding


def spec_env(num_envs: int = 4, max_cycles: int = 6):
    env = make_vec_env("predator_prey", num_envs, seed=0, max_cycles=max_cycles)
    return env, EnvSpec.from_env(env)


def play(algo: MIRA, env, steps: int, buf: ReplayBuffer | None = None):
    """Act ``steps`` vector steps; returns the extras of every step."""
    obs, state = env.reset(seed=1)
    extras = []
    for _ in range(steps):
        action = algo.act(obs, state)
        extras.append({k: v.clone() for k, v in algo.act_extras().items()})
        out = env.step(action)
        if buf is not None:
            buf.add_step(obs, state, action, out, algo.act_extras())
        algo.reset_episodes(out.done)
        obs, state = out.obs, out.state
    return extras


@pytest.mark.parametrize("hold", [1, 2, 0])
def test_z_is_held_for_k_steps_and_redrawn_at_episode_starts(hold: int) -> None:
    env, spec = spec_env(max_cycles=6)
    algo = MIRA(spec, SMALL_SAC, small_mira(z_hold=hold, encoder_input="history"))
    extras = play(algo, env, 12)  # two episodes of 6 steps
    ages = torch.stack([x["z_age"][0] for x in extras]).tolist()
    expected = {1: [0] * 12, 2: [0, 1] * 6, 0: list(range(6)) * 2}[hold]
    assert ages == expected
    zs = torch.stack([x["z"] for x in extras])  # [T, E, N, Z]
    for t in range(1, 12):
        same = torch.equal(zs[t], zs[t - 1])
        assert same == (expected[t] > 0), t  # unchanged exactly while held


def test_update_infers_z_from_the_step_it_was_acted_with() -> None:
    # With the history input and a held z, the update re-infers each transition's z from
    # the replayed window ending where the acting z was drawn: its posterior mean equals
    # the one the actor used.
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=4, max_cycles=6)
    cfg = small_mira(z_hold=3, encoder_input="history", act_z="mean")
    algo = MIRA(spec, SMALL_SAC, cfg)
    algo.encoder.in_norm.update(
        torch.randn(spec.num_agents, 64, algo.encoder.in_norm.mean.shape[-1])
    )
    buf = ReplayBuffer.for_env(env, 4 * 30, extra=algo.replay_extras())
    play(algo, env, 30, buf)
    windows = buf.sample_windows(
        256, algo.window_back + algo.window_length, pad=True, back=algo.window_back
    )
    _, mean, _ = algo.latent_at(windows, algo.window_back)
    acted = windows.extra["z"][:, algo.window_back].transpose(0, 1)  # [N, B, Z]
    torch.testing.assert_close(mean, acted, atol=1e-5, rtol=1e-4)
    assert bool((windows.extra["z_age"][:, algo.window_back] > 0).any())


def test_history_input_masks_steps_before_the_episode_start() -> None:
    _, spec = spec_env()
    # history_others="true": every action slot holds the real (here all-ones) actions.
    algo = MIRA(
        spec,
        SMALL_SAC,
        small_mira(encoder_input="history", rollout_horizon=3, history_others="true"),
    )
    b, length, n, d, a = 2, 6, spec.num_agents, spec.obs_dim, spec.action_dim
    obs = torch.arange(length, dtype=torch.float32)[None, :, None, None].expand(b, length, n, d)
    action = torch.ones(b, length, n, a)
    valid = torch.tensor([[False, False, True, True, True, True]] * b)
    tr = Trajectories(obs, action, valid, torch.tensor([3, 5]))
    tau, mask = history_input(algo, tr)
    assert tau.shape[:3] == (n, b, 4)
    assert mask[0].tolist() == [[False, False, True, True], [True, True, True, True]]
    assert tau[0, 0, :, 0].tolist() == [0.0, 1.0, 2.0, 3.0] and tau[0, 1, :, 0].tolist() == [
        2.0,
        3.0,
        4.0,
        5.0,
    ]
    assert bool((tau[..., -1, d:] == 0).all())  # the action at t is not taken yet
    assert bool((tau[..., :-1, d:] == 1).all())


def test_act_keeps_history_and_evaluation_leaves_it_alone() -> None:
    env, spec = spec_env(num_envs=4, max_cycles=6)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history+imagined", z_hold=0))
    play(algo, env, 4)
    before = algo.act_state()
    assert before[4]["valid"].sum(1).tolist() == [4, 4, 4, 4]  # H + 1 = 4 slots, all this episode
    evaluate(algo, make_vec_env("predator_prey", 4, seed=5, max_cycles=6), 4)
    after = algo.act_state()
    for k, v in before[4].items():
        assert torch.equal(after[4][k], v), k


# ------------------------------------------------------------------ warm-up, anneal, noise


def test_model_warmup_keeps_z_zero_and_the_encoder_still_then_beta_ramps() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    cfg = small_mira(model_warmup_updates=3, beta_anneal_updates=4, beta=0.1)
    algo = MIRA(spec, SMALL_SAC, cfg)
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    extras = play(algo, env, 40, buf)
    assert all(bool((x["z"] == 0).all()) for x in extras)  # acting in the warm-up: z = 0
    enc = {k: v.clone() for k, v in algo.encoder.state_dict().items()}
    dyn = algo.dynamics.net.layers[0].weight.detach().clone()
    betas = []
    for _ in range(8):
        w = buf.sample_windows(
            32, algo.window_back + algo.window_length, pad=True, back=algo.window_back
        )
        betas.append(float(algo.update(w.step(algo.window_back), w)["charts/beta"]))
        if algo._updates == 3:
            assert all(torch.equal(enc[k], v) for k, v in algo.encoder.state_dict().items())
            assert not torch.equal(dyn, algo.dynamics.net.layers[0].weight)
    assert betas == pytest.approx([0, 0, 0, 0.025, 0.05, 0.075, 0.1, 0.1])
    assert any(not torch.equal(enc[k], v) for k, v in algo.encoder.state_dict().items())


def test_noise_control_draws_n01_and_trains_no_world_model() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="noise", beta=0.0))
    assert algo.window_back == 0
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    extras = play(algo, env, 40, buf)
    z = torch.stack([x["z"] for x in extras])
    assert abs(float(z.mean())) < 0.1 and abs(float(z.std()) - 1) < 0.1
    before = {k: v.clone() for k, v in algo.state_dict().items()}
    w = buf.sample_windows(64, algo.window_length, pad=True)
    out = algo.update(w.first(), w)
    assert "losses/dynamics_nll" not in out and float(out["losses/kl"]) == 0
    after = algo.state_dict()
    for prefix, changed in (("dynamics", False), ("encoder", False), ("critic.net", True)):
        keys = [k for k in after if k.startswith(prefix) and after[k].is_floating_point()]
        assert any(not torch.equal(before[k], after[k]) for k in keys) == changed, prefix
    # The critic is handed exactly the z each action was taken with.
    z_used, _, _ = algo.latent_at(w, 0)
    torch.testing.assert_close(z_used, w.extra["z"][:, 0].transpose(0, 1))


def test_decoders_train_the_encoder_to_predict_their_targets() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    buf = None
    grads = {}
    for dec in ("none", "others_action", "future_obs", "opponent_motion"):
        torch.manual_seed(0)
        algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", decoder=dec))
        if buf is None:
            buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
            play(algo, env, 40, buf)
        torch.manual_seed(1)
        back = algo.window_back
        w = buf.sample_windows(64, back + algo.window_length, pad=True, back=back)
        out = algo.update(w.step(back), w)
        grads[dec] = algo.encoder.head.weight.grad.clone()
        if dec == "none":
            assert algo.decoder is None and "losses/decoder" not in out
            continue
        first = float(out["losses/decoder"])
        for _ in range(60):
            w = buf.sample_windows(64, back + algo.window_length, pad=True, back=back)
            last = float(algo.update(w.step(back), w)["losses/decoder"])
        assert last < first
    for dec in ("others_action", "future_obs", "opponent_motion"):
        assert not torch.allclose(grads["none"], grads[dec])  # it reaches the encoder
    with pytest.raises(ValueError, match="decoder must be 'none' with encoder_input='noise'"):
        small_mira(encoder_input="noise", decoder="others_action").validate()


def test_the_opponent_decoder_targets_the_scripted_preys_next_velocity() -> None:
    env, spec = spec_env(num_envs=8, max_cycles=25)
    torch.manual_seed(0)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", decoder="opponent_motion"))
    assert algo.decoder is not None
    buf = ReplayBuffer.for_env(env, 8 * 12, extra=algo.replay_extras())
    play(algo, env, 12, buf)
    back = algo.window_back
    w = buf.sample_windows(32, back + algo.window_length, pad=True, back=back)
    target = opponent_motion_target(algo, w, back)  # [N, B, 2]: one prey
    assert target.shape == (3, 32, 2)
    assert torch.equal(target[0], target[2])  # every predator predicts the same motion
    # The prey observes its own velocity first: its entries of the next state.
    prey = sum(spec.obs_dims)  # the state is every agent's observation; the prey's is last
    assert torch.allclose(target[0], w.next_state[:, back, prey : prey + 2], atol=1e-5)
    assert float(target.abs().max()) > 0.05
    nav = make_vec_env("cooperative_navigation", 2, seed=0)
    with pytest.raises(ValueError, match=r"mira\.decoder='opponent_motion' predicts scripted"):
        MIRA(EnvSpec.from_env(nav), SMALL_SAC, small_mira(decoder="opponent_motion"))


def test_critic_z_mean_hands_the_critic_the_posterior_mean() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", critic_z="mean"))
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    play(algo, env, 40, buf)
    back = algo.window_back
    w = buf.sample_windows(64, back + algo.window_length, pad=True, back=back)
    critic_z, policy_z = [], []
    for seed in (3, 4):  # the same update under two random streams
        clone = copy.deepcopy(algo)
        real_critic, real_actor = clone._critic_loss_fn, clone._actor_loss_fn
        clone._critic_loss_fn = lambda *a, f=real_critic: critic_z.append(a[6].detach()) or f(*a)
        clone._actor_loss_fn = lambda *a, f=real_actor: policy_z.append(a[3]) or f(*a)
        torch.manual_seed(seed)
        clone.update(w.step(back), w)
    assert torch.equal(critic_z[0], critic_z[1])  # the mean: no sampling noise
    assert not torch.allclose(policy_z[0], policy_z[1])  # the policy conditions on samples


def test_act_z_mean_trains_the_actor_on_the_posterior_mean() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    cfg = small_mira(encoder_input="history", critic_z="none", act_z="mean")
    algo = MIRA(spec, SMALL_SAC, cfg)
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    play(algo, env, 40, buf)
    back = algo.window_back
    w = buf.sample_windows(64, back + algo.window_length, pad=True, back=back)
    policy_z = []
    for seed in (3, 4):  # the same update under two random streams
        clone = copy.deepcopy(algo)
        real_actor = clone._actor_loss_fn
        clone._actor_loss_fn = lambda *a, f=real_actor: policy_z.append(a[3]) or f(*a)
        torch.manual_seed(seed)
        clone.update(w.step(back), w)
    assert torch.count_nonzero(policy_z[0]) > 0
    # The mean the actor acts with: the same under any random stream (a sample is not;
    # test_critic_z_mean_hands_the_critic_the_posterior_mean checks that side).
    assert torch.equal(policy_z[0], policy_z[1])


def test_critic_z_none_gives_the_critics_zeros_and_the_actors_z() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    cfg = small_mira(encoder_input="history", critic_z="none", decoder="others_action")
    algo = MIRA(spec, SMALL_SAC, cfg)
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    play(algo, env, 40, buf)
    back = algo.window_back
    w = buf.sample_windows(64, back + algo.window_length, pad=True, back=back)
    seen = {}
    real_critic, real_actor = algo._critic_loss_fn, algo._actor_loss_fn
    algo._critic_loss_fn = lambda *a: seen.update(q=a[6], q_next=a[7]) or real_critic(*a)
    algo._actor_loss_fn = lambda *a: seen.update(pi=a[3], pi_q=a[4]) or real_actor(*a)
    enc = [p.detach().clone() for p in algo.encoder.parameters()]
    algo.update(w.step(back), w)
    for key in ("q", "q_next", "pi_q"):
        assert torch.count_nonzero(seen[key]) == 0, key  # the critics never see z
    assert torch.count_nonzero(seen["pi"]) > 0  # the policy does
    # The decoder (and the KL) still train the encoder.
    assert any(not torch.equal(a, b) for a, b in zip(enc, algo.encoder.parameters(), strict=True))
    from mira_marl.analysis.diagnostics import latent_information

    probe = buf.sample_windows(256, back + algo.window_length, pad=True, back=back)
    out = latent_information(algo, probe, back)
    assert float(out["z/critic_sensitivity"]) == 0.0


def test_latent_information_reports_probe_and_sensitivity() -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history"))
    buf = ReplayBuffer.for_env(env, 8 * 60, extra=algo.replay_extras())
    play(algo, env, 60, buf)
    back = algo.window_back
    w = buf.sample_windows(512, back + 4, pad=True, back=back)
    out = latent_information(algo, w, back)
    for key in (
        "z/probe_gain",
        "z/probe_gain/others_action",
        "z/probe_gain/future_obs",
        "z/probe_capacity",
        "z/probe_capacity/others_action",
        "z/critic_sensitivity",
    ):
        assert key in out and torch.isfinite(out[key]), key
    assert float(out["z/critic_sensitivity"]) > 0
    assert abs(float(out["z/probe_capacity"])) < 0.05


# ------------------------------------------------------------------------ runs and resume


@pytest.mark.parametrize(
    "kw",
    [
        {"encoder_input": "history"},
        {"encoder_input": "history+imagined", "z_hold": 2, "target_z": "next"},
        {"encoder_input": "imagined", "z_hold": 0},
    ],
)
def test_new_inputs_train_end_to_end_with_probe_metrics(tmp_path, kw) -> None:
    cfg = tiny(tmp_path / "r")
    cfg.mira = small_mira(diagnostics_every=5, probe_every=40, probe_samples=256, **kw)
    summary = Runner(cfg).run()
    assert np.isfinite(summary["convergence_reward"])
    rows = io.read_csv(tmp_path / "r" / "metrics.csv")
    gains = [r["z/probe_gain"] for r in rows if np.isfinite(r.get("z/probe_gain", np.nan))]
    assert gains and all(np.isfinite(gains))
    # The world model trains (and its k-step error is logged) only where z reads it.
    reads_model = kw["encoder_input"] != "history"
    assert any(np.isfinite(r.get("model/k_step_error/3", np.nan)) for r in rows) == reads_model
    assert ("losses/dynamics_nll" in rows[-1]) == reads_model


def test_world_model_trains_only_where_read_unless_asked(tmp_path) -> None:
    from mira_marl.envs import make_vec_env
    from mira_marl.training.runner import fill_random

    env = make_vec_env("predator_prey", 4, seed=0)
    spec = EnvSpec.from_env(env)
    for world_model, trains in (("auto", False), ("always", True)):
        algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history", world_model=world_model))
        buf = ReplayBuffer.for_env(env, 2000, seed=0)
        fill_random(env, buf, 120)
        # Where nothing reads it the dynamics ensemble is not kept.
        assert (algo.dynamics is not None) == trains
        before = [p.clone() for p in algo.dynamics.parameters()] if trains else []
        w = buf.sample_windows(
            64, algo.window_back + algo.window_length, pad=True, back=algo.window_back
        )
        out = algo.update(w.step(algo.window_back), w)
        moved = trains and any(
            not torch.equal(a, b) for a, b in zip(before, algo.dynamics.parameters(), strict=True)
        )
        assert moved == trains and ("losses/dynamics_nll" in out) == trains
    # Imagined inputs read the model, so auto trains it there.
    assert MIRA(spec, SMALL_SAC, small_mira(encoder_input="imagined")).trains_world_model


def test_defaults_read_the_real_past_and_the_next_z_and_literal_is_one_flag_away(
    tmp_path,
) -> None:
    from mira_marl.algos.mira import MIRAConfig

    default = MIRAConfig()
    assert (default.encoder_input, default.target_z, default.z_hold) == ("history", "next", 1)
    # z for the actors only, shaped by a decoder of the others' actions (docs/mira.md).
    assert (default.critic_z, default.decoder, default.decoder_weight) == (
        "none",
        "others_action",
        100.0,
    )
    cfg = tiny(tmp_path / "d")
    cfg.mira = MIRAConfig(
        model_hidden=(32, 32), encoder_hidden=16, latent_dim=4, rollout_horizon=3
    )  # every latent-variable field at its default
    Runner(cfg).run()
    saved = json.loads((tmp_path / "d" / "config.json").read_text())["mira"]
    assert (saved["encoder_input"], saved["target_z"]) == ("history", "next")
    lit = tiny(tmp_path / "l", "mira-literal")
    lit.mira = MIRAConfig(model_hidden=(32, 32), encoder_hidden=16, latent_dim=4, rollout_horizon=3)
    Runner(lit).run()
    saved = json.loads((tmp_path / "l" / "config.json").read_text())["mira"]
    assert (
        saved["encoder_input"],
        saved["target_z"],
        saved["z_hold"],
        saved["critic_z"],
        saved["decoder"],
    ) == ("imagined", "current", 1, "sample", "none")


def test_masac_noise_preset_trains_and_records_its_config(tmp_path) -> None:
    Runner(tiny(tmp_path / "n", "masac-noise")).run()
    saved = json.loads((tmp_path / "n" / "config.json").read_text())
    assert saved["algo"] == "masac-noise" and saved["mira"]["encoder_input"] == "noise"
    row = io.read_csv(tmp_path / "n" / "metrics.csv")[-1]
    assert "losses/dynamics_nll" not in row


def test_resume_restores_held_z_and_history(tmp_path) -> None:
    def cfg(d):
        c = tiny(d, episodes=48)
        c.mira = small_mira(diagnostics_every=5, z_hold=0, encoder_input="history")
        return c

    full = Runner(cfg(tmp_path / "full"))
    full.run()
    part = Runner(cfg(tmp_path / "part"))
    part.cfg.schedule.episodes = 32
    part.run()
    resumed = Runner(cfg(tmp_path / "part"), resume=True)
    saved = part.algo.act_state()
    for k, v in saved[8].items():
        assert torch.equal(resumed.algo.act_state()[8][k], v), k
    assert bool(saved[8]["step"].sum() >= 0)
    resumed.cfg.schedule.episodes = 48
    resumed.run()
    a = io.read_csv(tmp_path / "full" / "episodes.csv")
    b = io.read_csv(tmp_path / "part" / "episodes.csv")
    assert [r["return"] for r in a] == [r["return"] for r in b]


def test_z_hold_zero_needs_an_episode_limit() -> None:
    _, spec = spec_env()
    spec = EnvSpec(**{**spec.__dict__, "max_episode_steps": 0})
    with pytest.raises(ValueError, match="z_hold=0"):
        MIRA(spec, SMALL_SAC, small_mira(z_hold=0))


def test_probing_does_not_change_training(tmp_path) -> None:
    returns = []
    for every in (0, 10):
        cfg = tiny(tmp_path / f"p{every}")
        cfg.mira = small_mira(diagnostics_every=0, probe_every=every, probe_samples=128)
        Runner(cfg).run()
        rows = io.read_csv(tmp_path / f"p{every}" / "metrics.csv")
        returns.append([r["return"] for r in io.read_csv(tmp_path / f"p{every}" / "episodes.csv")])
        probed = any(np.isfinite(r.get("z/probe_gain", np.nan)) for r in rows)
        assert probed == (every > 0)
    assert returns[0] == returns[1]


@pytest.mark.parametrize("critic_grad", [True, False])
def test_critic_grad_decides_whether_the_critic_trains_the_encoder(critic_grad: bool) -> None:
    torch.manual_seed(0)
    env, spec = spec_env(num_envs=8, max_cycles=25)
    cfg = small_mira(encoder_input="history", beta=0.0, critic_grad=critic_grad)
    algo = MIRA(spec, SMALL_SAC, cfg)
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    play(algo, env, 40, buf)
    before = {k: v.clone() for k, v in algo.encoder.cell.state_dict().items()}
    back = algo.window_back
    w = buf.sample_windows(64, back + algo.window_length, pad=True, back=back)
    algo.update(w.step(back), w)
    changed = any(not torch.equal(before[k], v) for k, v in algo.encoder.cell.state_dict().items())
    assert changed == critic_grad  # beta = 0 and no decoder: the critic is the only teacher


def test_reprobe_and_compare_scripts_read_a_finished_run(tmp_path) -> None:
    run = tmp_path / "r"
    cfg = tiny(run)
    cfg.mira = small_mira(diagnostics_every=5, probe_every=40, probe_samples=256)
    Runner(cfg).run()
    before = sorted(p.name for p in run.rglob("*"))
    res = load_script("research/reprobe").main([str(run), "--draws", "2", "--samples", "128"])[0]
    assert res["run"] == "r" and "z/probe_gain/others_action" in res
    assert sorted(p.name for p in run.rglob("*")) == before  # only read
    out = ["--env", "predator_prey", "--out", str(tmp_path / "c"), "--window", "16"]
    table = load_script("compare_runs").main([*out, "--reach=-1e9", f"m={run}", f"m={run}"])
    assert table["m"][0]["finished"] and (tmp_path / "c" / "compare.md").exists()
    # Every curve is above -1e9 from its first episode; none reaches 1e9.
    assert [r["reach"] for r in table["m"]] == [1, 1]
    assert "| m | 1, 1 | 1 | 2/2 |" in (tmp_path / "c" / "compare.md").read_text()
    table = load_script("compare_runs").main([*out, "--reach", "1e9", f"m={run}"])
    assert table["m"][0]["reach"] is None
    # "=" in a label and in a run's path (a sweep's trial names hold their grid values).
    grid = tmp_path / "trials" / "predator_prey__mira__mira.rollout_horizon=1__s0"
    grid.parent.mkdir()
    run.rename(grid)
    table = load_script("compare_runs").main([*out, f"H=1={grid}"])
    assert list(table) == ["H=1"] and table["H=1"][0]["finished"]
    with pytest.raises(SystemExit):
        load_script("compare_runs").main([*out, f"H=1={tmp_path / 'missing'}"])
