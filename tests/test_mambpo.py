"""MAMBPO and model-based data: the state read-back, the reward rule, an oracle model,
truncation, batch mixing, the models' learning, and runs end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.mambpo import MAMBPO, MAMBPOConfig
from mira_marl.algos.masac import MASACConfig
from mira_marl.core.buffers import Batch, ModelBuffer, ReplayBuffer
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import Runner
from tests.script_loader import load_script

SMALL_SAC = MASACConfig(hidden=(32, 32), batch_size=64)


def small_mambpo(**kw) -> MAMBPOConfig:
    base = dict(ensemble_size=4, model_hidden=(32, 32), reward_hidden=(32,), rollout_batch=64)
    return MAMBPOConfig(**{**base, **kw})


def play(env, steps: int, seed: int = 0) -> ReplayBuffer:
    """Random play stored with each step's index in its episode, as the runner stores it."""
    buf = ReplayBuffer.for_env(env, env.num_envs * steps, extra={"episode_step": ((), torch.long)})
    gen = torch.Generator().manual_seed(seed)
    obs, state = env.reset(seed=seed)
    t = torch.zeros(env.num_envs, dtype=torch.long)
    for _ in range(steps):
        a = torch.rand(env.num_envs, env.num_agents, env.action_dim, generator=gen)
        out = env.step(a)
        buf.add_step(obs, state, a, out, {"episode_step": t})
        t = torch.where(out.done, 0, t + 1)
        obs, state = out.obs, out.state
    return buf


@pytest.mark.parametrize("scenario", ["predator_prey", "cooperative_navigation"])
def test_observations_and_rewards_read_off_the_state_match_the_env(scenario) -> None:
    env = make_vec_env(scenario, num_envs=256, seed=0)
    index, rule = env.state_obs_index(), env.reward_rule()
    assert index is not None and rule is not None
    buf = play(env, 40)
    b = buf.sample(4096)
    mask = index >= 0
    obs = b.next_state[:, index.clamp(min=0)] * mask
    assert torch.equal(obs, b.next_obs)
    torch.testing.assert_close(rule(b.next_state), b.reward, atol=1e-4, rtol=0)
    assert b.reward.abs().sum() > 0  # rewards that are not all 0 were compared
    if scenario == "predator_prey":
        assert (b.reward > 0).any()  # captures included


def oracle_step(env_template):
    """The true env step standing in for the model: set an MPE world to each state and step it."""

    def step(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        env = make_vec_env("cooperative_navigation", num_envs=state.shape[0], seed=0)
        env.pos, env.vel = env_template.world_from_state(state)
        return env.step(action).final_state

    return step


def test_an_oracle_model_makes_exactly_the_real_transitions() -> None:
    # Cooperative navigation has no scripted agents and no noise: the env step is a
    # function of (state, action), so an oracle model must reproduce the replay.
    env = make_vec_env("cooperative_navigation", num_envs=16, seed=3)
    buf = play(env, 60, seed=3)
    spec = EnvSpec.from_env(env)
    algo = MAMBPO(spec, SMALL_SAC, small_mambpo(first_action="replay", reward="rule"))
    algo.predict = oracle_step(env)
    algo.model_rounds += 1  # the model counts as trained
    real = buf.sample(512)
    made = algo.model_transitions(real)
    assert made.obs.shape[0] == 512  # rollout_length 1: one row per start, none cut
    for name in ("obs", "state", "action", "next_obs", "next_state", "reward", "truncated"):
        torch.testing.assert_close(getattr(made, name), getattr(real, name), atol=1e-4, rtol=0)


def test_rollouts_stop_at_the_episode_limit() -> None:
    env = make_vec_env("cooperative_navigation", num_envs=8, seed=0, max_cycles=25)
    buf = play(env, 30)
    spec = EnvSpec.from_env(env)
    algo = MAMBPO(spec, SMALL_SAC, small_mambpo(rollout_length=3))
    algo.model_rounds += 1
    start = buf.sample(200)
    t = start.extra["episode_step"]
    made = algo.model_transitions(start)
    # A start at step t yields min(3, 25 - t) rows; the one at step 24 is truncated.
    assert made.obs.shape[0] == int((25 - t).clamp(max=3).sum())
    assert int(made.truncated.sum()) == int((t >= 22).sum())
    assert (made.terminated == 0).all()
    # Before the model's first training round there is no model data.
    assert MAMBPO(spec, SMALL_SAC, small_mambpo()).model_transitions(start) is None


def test_the_models_learn_the_dynamics_and_the_rewards() -> None:
    torch.manual_seed(0)
    env = make_vec_env("cooperative_navigation", num_envs=32, seed=0)
    buf = play(env, 100)
    spec = EnvSpec.from_env(env)
    cfg = small_mambpo(lr_model=3e-3, model_batch=256, model_hidden=(64, 64))
    algo = MAMBPO(spec, SMALL_SAC, cfg)
    held = play(make_vec_env("cooperative_navigation", num_envs=32, seed=9), 30, seed=9).sample(
        1024
    )
    first = algo.model_update(buf.sample(256))
    for _ in range(400):
        last = algo.model_update(buf.sample(256))
    assert float(last["losses/dynamics_nll"]) < float(first["losses/dynamics_nll"]) - 1.0
    assert float(last["losses/reward_model"]) < 0.2 * float(first["losses/reward_model"])
    # On held-out play, the ensemble's mean step explains most of the state's change.
    with torch.no_grad():
        mu, _ = algo.dynamics.predict_delta(algo._model_input(held.state, held.action))
    change = held.next_state - held.state
    assert (mu.mean(0)[0] - change).pow(2).sum() < 0.5 * change.pow(2).sum()


def test_batches_mix_real_and_model_transitions_by_the_real_ratio(tmp_path) -> None:
    cfg = tiny(tmp_path / "r", real_ratio=0.25)
    runner = Runner(cfg)
    try:
        while len(runner.buffer) < 400:
            runner._collect_step()
        b = runner.algo.batch_size
        # Mark model rows so that they can be counted.
        fake = runner.buffer.sample(300)
        fake.reward = torch.full_like(fake.reward, 1e6)
        runner.model_buffer.add(fake)
        batch, windows = runner.sample_update_batch()
        assert windows is None and batch.obs.shape[0] == b
        n_model = int((batch.reward[:, 0] == 1e6).sum())
        assert n_model == b - round(0.25 * b)
    finally:
        runner.lock.release()


def test_model_buffer_keeps_the_newest_rows_and_round_trips() -> None:
    env = make_vec_env("cooperative_navigation", num_envs=4, seed=0)
    buf = play(env, 20)
    mb = ModelBuffer(50, env.num_agents, env.obs_dim, env.state_dim, env.action_dim)
    rows = [buf.sample(30) for _ in range(3)]
    for i, r in enumerate(rows):
        r.reward = torch.full_like(r.reward, float(i))
        mb.add(r)
    assert len(mb) == 50 and mb.added == 90
    # The oldest 40 rows are gone: 10 of batch 1 and all 30 of batch 2 remain... newest 50.
    kept = mb.data["reward"][:, 0]
    assert int((kept == 0).sum()) == 0 and int((kept == 1).sum()) == 20
    again = ModelBuffer(50, env.num_agents, env.obs_dim, env.state_dim, env.action_dim)
    again.load_state_dict(mb.state_dict())
    assert torch.equal(again.sample(64).reward, mb.sample(64).reward)


def tiny(run_dir: Path, episodes: int = 48, **kw) -> TrainConfig:
    return TrainConfig(
        algo="mambpo",
        env="cooperative_navigation",
        run_dir=run_dir,
        schedule=ScheduleConfig(episodes=episodes, warmup_steps=200, updates_per_step=1.0),
        logging=LoggingConfig(
            log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
        ),
        masac=SMALL_SAC,
        mambpo=small_mambpo(model_train_every=8, model_train_steps=4, **kw),
    )


def test_mambpo_trains_end_to_end_logs_its_model_and_is_deterministic(tmp_path) -> None:
    a = Runner(tiny(tmp_path / "a")).run()
    b = Runner(tiny(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    rows = io.read_csv(tmp_path / "a" / "metrics.csv")
    last = rows[-1]
    for key in ("losses/dynamics_nll", "losses/reward_model", "model/state_rmse"):
        assert key in last and last[key] == last[key], key  # logged, not NaN
    assert last["charts/model_buffer"] > 0
    saved = json.loads((tmp_path / "a" / "config.json").read_text())
    assert saved["mambpo"]["real_ratio"] == 0.1 and saved["masac"]["hidden"] == [32, 32]


def test_mambpo_resume_restores_the_model_buffer(tmp_path) -> None:
    src = Runner(tiny(tmp_path / "c", episodes=32))
    src.run()
    again = Runner(tiny(tmp_path / "c", episodes=32), resume=True)
    try:
        assert len(src.model_buffer) > 0
        assert again.model_buffer.ptr == src.model_buffer.ptr
        for k, v in src.model_buffer.data.items():
            assert torch.equal(
                again.model_buffer.data[k][: len(src.model_buffer)], v[: len(src.model_buffer)]
            ), k
        assert torch.equal(again.ep_step, src.ep_step)
        for k, v in src.algo.state_dict().items():
            torch.testing.assert_close(again.algo.state_dict()[k], v, msg=k)
    finally:
        again.lock.release()


def test_mambpo_says_what_it_needs(tmp_path) -> None:
    env = make_vec_env("cooperative_navigation", num_envs=2, seed=0)
    spec = EnvSpec.from_env(env)
    no_index = EnvSpec(**{**spec.__dict__, "state_obs_index": None})
    with pytest.raises(ValueError, match="state holds the agents' observations"):
        MAMBPO(no_index, SMALL_SAC, small_mambpo())
    no_rule = EnvSpec(**{**spec.__dict__, "reward_rule": None})
    with pytest.raises(ValueError, match="reward='rule' needs an env with a reward rule"):
        MAMBPO(no_rule, SMALL_SAC, small_mambpo(reward="rule"))
    with pytest.raises(ValueError, match="real_ratio must be in"):
        small_mambpo(real_ratio=1.5).validate()
    cfg = TrainConfig.from_settings(
        {
            "algo": "masac",
            "env_option": ["prey_policy=None"],
            "team_algo": ["prey=mambpo"],
            "run_dir": str(tmp_path / "t"),
        }
    )
    with pytest.raises(ValueError, match="cannot be one team's algorithm"):
        Runner(cfg)


def test_a_batch_without_model_data_is_plain_replay(tmp_path) -> None:
    cfg = tiny(tmp_path / "p")
    runner = Runner(cfg)
    try:
        while len(runner.buffer) < 200:
            runner._collect_step()
        batch, _ = runner.sample_update_batch()  # the model buffer is still empty
        assert isinstance(batch, Batch) and "episode_step" in batch.extra
    finally:
        runner.lock.release()


def test_auto_rollout_length_follows_the_models_error(tmp_path) -> None:
    with pytest.raises(ValueError, match="rollout_length must be an integer >= 1 or 'auto'"):
        small_mambpo(rollout_length=0).validate()
    env = make_vec_env("cooperative_navigation", num_envs=8, seed=0)
    buf = play(env, 60)
    spec = EnvSpec.from_env(env)
    algo = MAMBPO(spec, SMALL_SAC, small_mambpo(rollout_length="auto", max_rollout_length=4))
    assert int(algo.rollout_steps) == 1
    for _ in range(50):
        algo.model_update(buf.sample(256))
    w = buf.sample_windows(256, 5, pad=True)
    for threshold, want in ((1e-12, 1), (1e12, 4)):
        algo.mcfg.horizon_threshold = threshold
        out = algo.diagnose(w)
        assert int(algo.rollout_steps) == want and "model/k_step_error/4" in out
    algo.model_rounds += 1
    start = buf.sample(100)
    far = (start.extra["episode_step"] <= 25 - 4).sum()
    assert algo.model_transitions(start).obs.shape[0] >= 4 * int(far)  # 4 steps per start
    # End to end: the runner asks for the windows, and the length is logged.
    cfg = tiny(tmp_path / "auto", rollout_length="auto", max_rollout_length=3, horizon_every=10)
    Runner(cfg).run()
    last = io.read_csv(tmp_path / "auto" / "metrics.csv")[-1]
    assert 1 <= last["model/horizon"] <= 3 and "model/k_step_error/3" in last


def test_beta_nll_weights_each_entry_by_its_predicted_variance() -> None:
    from mira_marl.core.models import DynamicsEnsemble

    torch.manual_seed(0)
    plain = DynamicsEnsemble(2, 1, 3, 2, (8,), torch.ones(1, 3))
    beta = DynamicsEnsemble(2, 1, 3, 2, (8,), torch.ones(1, 3), nll_beta=0.5)
    beta.load_state_dict(plain.state_dict())
    x, delta = torch.randn(1, 16, 5), torch.randn(1, 16, 3)
    mean, logvar = plain(x)
    target = plain.out_norm.normalize(delta)[None]
    per_entry = ((mean - target) ** 2) * torch.exp(-logvar) + logvar  # [M, 1, B, D]
    bound = 0.01 * (plain.max_logvar.sum() - plain.min_logvar.sum())
    want = (per_entry * torch.exp(0.5 * logvar)).sum(-1).mean(-1).sum() + bound
    torch.testing.assert_close(beta.loss(x, delta)[0], want)
    torch.testing.assert_close(plain.loss(x, delta)[0], per_entry.sum(-1).mean(-1).sum() + bound)
    with pytest.raises(ValueError, match="nll_beta"):
        small_mambpo(nll_beta=-1.0).validate()


def test_learner_contacts_marks_touching_learners_only():
    env = make_vec_env("predator_prey", 2, seed=0)
    env.reset(seed=0)
    pos = torch.tensor([[5.0, 5.0], [-5.0, 5.0], [5.0, -5.0], [-5.0, -5.0]])  # agents
    pos = torch.cat((pos, torch.tensor([[0.0, 3.0], [0.0, -3.0]])))  # landmarks
    pos = pos[None].repeat(2, 1, 1)
    pos[1, 1] = pos[1, 0] + torch.tensor([0.1, 0.0])  # env 1: adversaries 0 and 1 overlap
    env.set_world(pos, torch.zeros_like(pos))
    touching = env.learner_contacts()
    assert touching.tolist() == [[False, False, False], [True, True, False]]


def test_entry_model_errors_linear_yardstick_and_contact_split():
    from mira_marl.analysis.diagnostics import entry_model_errors

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4000, 6, generator=gen)
    x = torch.cat((x, x[:, :3]), dim=-1)  # duplicate entries, as in MPE's joint states
    smooth = x @ torch.randn(9, 2, generator=gen)  # [B, 2] exactly linear in the inputs
    contact = torch.rand(4000, generator=gen) < 0.1
    kick = 20.0 * torch.sign(x[:, :2]) * contact[:, None]  # a stiff, non-linear part
    change = smooth + kick
    out = entry_model_errors(smooth, change, x, contact)  # a model that has only the smooth part
    assert torch.allclose(out["linear/no_contact"], torch.ones(2), atol=1e-4)
    assert torch.allclose(out["model/no_contact"], torch.ones(2), atol=1e-5)
    assert bool((out["linear"] < 0.9).all()) and bool((out["model"] < 0.9).all())
    blind = entry_model_errors(torch.zeros_like(change), change, x, contact)
    assert bool((blind["model/no_contact"] < 0.05).all())  # predicting no change explains nothing


def test_dynamics_activation_option_reaches_the_networks():
    from mira_marl.core.nn import StackedMLP

    torch.manual_seed(0)
    relu = StackedMLP(2, 3, (8,), 1)
    silu = StackedMLP(2, 3, (8,), 1, activation="silu")
    silu.load_state_dict(relu.state_dict())
    x = torch.randn(2, 5, 3)
    hidden = relu.layers[0](x)
    assert torch.allclose(relu(x), relu.layers[1](torch.relu(hidden)))
    assert torch.allclose(silu(x), relu.layers[1](torch.nn.functional.silu(hidden)))
    with pytest.raises(ValueError, match="activation must be one of"):
        StackedMLP(2, 3, (8,), 1, activation="tanh")
    env = make_vec_env("predator_prey", 2, seed=0)
    algo = MAMBPO(EnvSpec.from_env(env), SMALL_SAC, small_mambpo(model_activation="leaky_relu"))
    assert algo.dynamics.net.act is torch.nn.functional.leaky_relu
    with pytest.raises(ValueError, match="model_activation"):
        small_mambpo(model_activation="tanh").validate()


def test_model_error_and_refit_scripts_score_a_run(tmp_path, capsys) -> None:
    """scripts/model_error.py and scripts/research/model_refit.py on a short MAMBPO run:
    the figures the docs quote are there, within their ranges, and --out writes them once."""
    model_error = load_script("model_error")
    model_refit = load_script("research/model_refit")
    run = tmp_path / "m"
    Runner(tiny(run, episodes=16)).run()
    out = tmp_path / "errors.json"
    (res,) = model_error.main(
        [str(run), "--transitions", "512", "--per-entry", "2", "--out", str(out)]
    )
    for key in (
        "entry_r2/agent_0/0",
        "linear_r2/agent_0/1/no_contact",
        "predicted_std/agent_0/0/no_contact",
    ):
        assert key in res and res[key] == res[key], key
    assert 0.0 <= res["contact_fraction/agent_0"] <= 1.0
    # Navigation's velocity change away from contacts is linear in state and action.
    assert res["linear_r2/agent_0/0/no_contact"] > 0.99
    saved = json.loads(out.read_text())
    assert saved["runs"][0]["entry_r2/agent_0/0"] == res["entry_r2/agent_0/0"]
    assert "git_commit" in saved["provenance"]
    with pytest.raises(SystemExit):
        model_error.main([str(run), "--out", str(out)])  # never overwrites
    capsys.readouterr()
    fits = model_refit.main([str(run), "--transitions", "1024", "--steps", "8", "--hidden", "16"])
    assert [f["step"] for f in fits] == [2, 4, 6, 8]
    assert "r2/agent_0/velocity/no_contact" in fits[-1]
    # MIRA's per-agent observation models score the same way.
    from mira_marl.algos.mira import MIRAConfig

    lit = tiny(tmp_path / "lit", episodes=16)
    lit.algo, lit.mira = (
        "mira-literal",
        MIRAConfig(
            encoder_hidden=16, model_hidden=(32, 32), rollout_horizon=2, diagnostics_every=0
        ),
    )
    Runner(lit).run()
    (res,) = model_error.main([str(tmp_path / "lit"), "--transitions", "512", "--per-entry", "2"])
    assert "obs_change_r2/agent_0" in res and "entry_r2/agent_2/1/no_contact" in res


@pytest.mark.parametrize("seeds", [0, 2])
def test_mean_model_steps_are_one_members_mean_and_draw_no_noise(seeds) -> None:
    """``model_step="mean"``: every row's next state is its TS1 member's predicted mean
    (some member's, with no noise); ``sample`` rows are none of the members' means."""
    env = make_vec_env("cooperative_navigation", num_envs=8, seed=0)
    spec = EnvSpec.from_env(env)
    batch = play(env, 20).sample(96)
    torch.manual_seed(0)
    sample = MAMBPO(spec, SMALL_SAC, small_mambpo(), seeds=seeds)
    mean = MAMBPO(spec, SMALL_SAC, small_mambpo(model_step="mean"), seeds=seeds)
    mean.load_state_dict(sample.state_dict())
    if seeds:
        sample.set_seed_generators([torch.Generator().manual_seed(i) for i in range(seeds)])
        mean.set_seed_generators([torch.Generator().manual_seed(i) for i in range(seeds)])
    lead = (seeds,) if seeds else ()
    state = batch.state.expand(*lead, *batch.state.shape)  # [(S,) B, state]
    action = batch.action.expand(*lead, *batch.action.shape)  # [(S,) B, N, A]
    mu, _ = mean.dynamics.predict_delta(mean._model_input(state, action))  # [(S,) M, 1, B, D]
    members = state.unsqueeze(-3) + mu[..., 0, :, :]  # [(S,) M, B, state]: each member's mean
    for algo, is_mean in ((mean, True), (sample, False)):
        nxt = algo.predict(state, action)  # [(S,) B, state]
        gap = (nxt.unsqueeze(-3) - members).abs().amax(-1).amin(-2)  # [(S,) B]: nearest member
        # (an untrained member's std is small, yet its draws sit more than 2e-5 off every mean)
        assert bool((gap < 1e-6).all()) if is_mean else bool((gap > 2e-5).all())
    if seeds:  # the mean step drew no noise: each seed's generator moved by the deal only
        perm_only = [torch.Generator().manual_seed(i) for i in range(seeds)]
        for g in perm_only:
            torch.randperm(96, generator=g)
        for g, want in zip(mean.seed_generators(), perm_only, strict=True):
            assert torch.equal(g.get_state(), want.get_state())
    with pytest.raises(ValueError, match="model_step"):
        small_mambpo(model_step="median").validate()
