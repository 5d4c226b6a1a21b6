"""MIRA's world model as training data (``mira.model_data``): the assembled state, an
oracle model, truncation, the mixed actor-critic batch with the rollouts' z, the reward
model, checkpoints with the model buffer, and the errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.masac import MASACConfig
from mira_marl.algos.mira import MIRA, MIRAConfig
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import Runner

SMALL_SAC = MASACConfig(hidden=(32, 32), batch_size=64)


def small_mira(**kw) -> dict:
    base = dict(
        ensemble_size=4,
        model_hidden=(32, 32),
        reward_hidden=(32,),
        encoder_hidden=16,
        latent_dim=4,
        model_data=True,
        model_rollout_batch=64,
        model_data_warmup=4,
        diagnostics_every=0,
        probe_every=0,
    )
    return {**base, **kw}


def tiny(run_dir: Path, episodes: int = 48, env: str = "cooperative_navigation", **kw):
    return TrainConfig(
        algo="mira",
        env=env,
        run_dir=run_dir,
        schedule=ScheduleConfig(episodes=episodes, warmup_steps=200, updates_per_step=1.0),
        logging=LoggingConfig(
            log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
        ),
        masac=SMALL_SAC,
        mira=MIRAConfig(**small_mira(**kw)),
    )


def collected(cfg: TrainConfig, rows: int = 400) -> Runner:
    """A runner whose replay holds ``rows`` random warm-up transitions (no update yet)."""
    runner = Runner(cfg)
    assert runner.buffer.capacity >= rows
    while len(runner.buffer) < rows:
        runner._collect_step()
    return runner


def start_windows(runner: Runner, count: int):
    return runner.buffer.sample_windows(
        count, runner.back + runner.window, pad=True, back=runner.back
    )


@pytest.mark.parametrize("scenario", ["predator_prey", "cooperative_navigation"])
def test_the_state_assembled_from_the_observations_is_the_env_state(scenario, tmp_path) -> None:
    runner = collected(tiny(tmp_path / scenario, env=scenario))
    try:
        b, algo = runner.buffer.sample(1024), runner.algo
        # The learners' observations determine the state (in predator-prey the prey's
        # observation too, which no learner has): least squares recovers it.
        torch.testing.assert_close(algo.state_of(b.obs), b.state, atol=1e-4, rtol=0)
        torch.testing.assert_close(algo.state_of(b.next_obs), b.next_state, atol=1e-4, rtol=0)
        assert torch.equal(algo.observations_of(b.state), b.obs)
        # Observations that disagree are reconciled into one world: a consistent state.
        noisy = b.obs + 0.1 * torch.randn_like(b.obs) * algo.obs_mask
        state = algo.state_of(noisy)
        torch.testing.assert_close(
            algo.state_of(algo.observations_of(state)), state, atol=1e-4, rtol=0
        )
    finally:
        runner.lock.release()


def test_an_oracle_world_model_makes_exactly_the_real_transitions(tmp_path) -> None:
    # Cooperative navigation is deterministic given (state, action): with the true env
    # step as every agent's dynamics model and the scenario's reward rule, model data must
    # reproduce the replay (state assembly, rewards and step-limit flags included).
    runner = collected(
        tiny(tmp_path / "o", model_first_action="replay", model_reward="rule"), rows=600
    )
    try:
        algo, env = runner.algo, runner.env

        def oracle(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            world = make_vec_env("cooperative_navigation", num_envs=obs.shape[0], seed=0)
            world.pos, world.vel = env.world_from_state(algo.state_of(obs))
            return world.step(action).final_obs

        algo.predict_next_obs = oracle
        algo._model_steps = algo.mcfg.model_data_warmup  # the model counts as trained
        start = start_windows(runner, 512)
        real = start.step(runner.back)
        made = algo.model_transitions(start)
        assert made.obs.shape[0] == 512 and made.extra["z"].shape == (512, 3, 4)
        for name in ("obs", "state", "action", "next_obs", "next_state", "reward", "truncated"):
            torch.testing.assert_close(getattr(made, name), getattr(real, name), atol=1e-4, rtol=0)
    finally:
        runner.lock.release()


def test_rollouts_hold_z_and_stop_at_the_episode_limit(tmp_path) -> None:
    runner = collected(tiny(tmp_path / "t", model_rollout_length=3), rows=600)
    try:
        algo = runner.algo
        start = start_windows(runner, 200)
        assert algo.model_transitions(start) is None  # the model has not trained yet
        algo._model_steps = algo.mcfg.model_data_warmup
        t = start.extra["episode_step"][:, runner.back]
        made = algo.model_transitions(start)
        # A start at step t yields min(3, 25 - t) rows; the one at step 24 is truncated.
        assert made.obs.shape[0] == int((25 - t).clamp(max=3).sum())
        assert int(made.truncated.sum()) == int((t >= 22).sum())
        assert (made.terminated == 0).all() and torch.isfinite(made.next_state).all()
        # Later steps start where the earlier ones ended, and the state follows the obs.
        torch.testing.assert_close(algo.observations_of(made.next_state), made.next_obs)
    finally:
        runner.lock.release()


def test_the_actor_critic_batch_mixes_real_and_model_rows(tmp_path) -> None:
    runner = collected(tiny(tmp_path / "m", real_ratio=0.25))
    try:
        b = runner.algo.batch_size
        fake = runner.buffer.sample(300)
        fake.reward = torch.full_like(fake.reward, 1e6)
        fake.extra = {"z": torch.full((300, 3, 4), 7.0)}
        runner.model_buffer.add(fake)
        batch, windows = runner.sample_update_batch()
        n_real = round(0.25 * b)
        # The windows stay a whole batch of real windows; the batch's real rows are theirs.
        assert windows.obs.shape[0] == b and batch.obs.shape[0] == b
        assert torch.equal(batch.obs[:n_real], windows.step(runner.back).obs[:n_real])
        assert int(batch.extra["from_model"].sum()) == b - n_real
        assert (batch.reward[n_real:] == 1e6).all() and (batch.extra["z"][n_real:] == 7).all()
        # The update trains the actors on the model rows' own z: a different stored z
        # gives a different actor loss from the same state.
        torch.manual_seed(0)
        state = {k: v.clone() for k, v in runner.algo.state_dict().items()}
        losses = []
        for value in (7.0, -7.0):
            runner.algo.load_state_dict(state)
            batch.extra["z"][n_real:] = value
            torch.manual_seed(1)
            losses.append(float(runner.algo.update(batch, windows)["losses/actor"]))
        assert losses[0] != losses[1]
    finally:
        runner.lock.release()


def test_the_reward_model_learns(tmp_path) -> None:
    torch.manual_seed(0)
    runner = collected(tiny(tmp_path / "r"), rows=1000)
    try:
        algo = runner.algo
        first = algo._model_step(runner.buffer.sample(256))
        for _ in range(300):
            last = algo._model_step(runner.buffer.sample(256))
        assert float(last["losses/reward_model"]) < 0.3 * float(first["losses/reward_model"])
        assert algo._model_steps == 301
    finally:
        runner.lock.release()


def test_mira_with_model_data_trains_resumes_and_is_deterministic(tmp_path) -> None:
    a = Runner(tiny(tmp_path / "a")).run()
    b = Runner(tiny(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    last = io.read_csv(tmp_path / "a" / "metrics.csv")[-1]
    for key in ("losses/dynamics_nll", "losses/reward_model", "losses/decoder"):
        assert key in last and last[key] == last[key], key
    assert last["charts/model_buffer"] > 0
    saved = json.loads((tmp_path / "a" / "config.json").read_text())
    assert saved["mira"]["model_data"] is True and saved["mira"]["real_ratio"] == 0.1
    # Resume: the model buffer comes back with the z of every row.
    src = Runner(tiny(tmp_path / "c", episodes=32))
    src.run()
    again = Runner(tiny(tmp_path / "c", episodes=32), resume=True)
    try:
        n = len(src.model_buffer)
        assert n > 0 and len(again.model_buffer) == n
        assert torch.equal(again.model_buffer.extra["z"][:n], src.model_buffer.extra["z"][:n])
        assert again.algo._model_steps == src.algo._model_steps > 0
    finally:
        again.lock.release()


def test_model_data_says_what_it_needs(tmp_path) -> None:
    with pytest.raises(ValueError, match="model_data needs a world model"):
        MIRAConfig(model_data=True, encoder_input="noise", decoder="none").validate()
    with pytest.raises(ValueError, match="real_ratio must be in"):
        MIRAConfig(real_ratio=-0.1).validate()
    env = make_vec_env("cooperative_navigation", num_envs=2, seed=0)
    spec = EnvSpec.from_env(env)
    no_rule = EnvSpec(**{**spec.__dict__, "reward_rule": None})
    with pytest.raises(ValueError, match="model_reward='rule' needs an env with a reward rule"):
        MIRA(no_rule, SMALL_SAC, MIRAConfig(**small_mira(model_reward="rule")))
    partial = EnvSpec(**{**spec.__dict__, "state_from_obs": None})
    with pytest.raises(ValueError, match="observations determine the global state"):
        MIRA(partial, SMALL_SAC, MIRAConfig(**small_mira()))
    # Without model_data nothing changes: no reward model, no model buffer.
    plain = MIRA(spec, SMALL_SAC, MIRAConfig(**small_mira(model_data=False)))
    assert plain.reward_model is None and not plain.capabilities.model_data
    cfg = TrainConfig.from_settings(
        {
            "algo": "masac",
            "env_option": ["prey_policy=None"],
            "team_algo": ["prey=mira"],
            "mira.model_data": True,
            "run_dir": str(tmp_path / "t"),
        }
    )
    with pytest.raises(ValueError, match="cannot be one team's algorithm"):
        Runner(cfg)


@pytest.mark.parametrize("seeds", [0, 2])
def test_mean_model_steps_are_one_members_mean_for_every_agent(seeds) -> None:
    """``model_step="mean"``: each row's next observations are one member's predicted
    means, the same member for every agent of the row; ``sample`` rows are no member's."""
    env = make_vec_env("cooperative_navigation", num_envs=8, seed=0)
    spec = EnvSpec.from_env(env)
    gen = torch.Generator().manual_seed(0)
    b, n = 96, spec.num_agents
    obs = torch.randn(max(seeds, 1) * b, n, spec.obs_dim, generator=gen)  # [S * B, N, D]
    action = torch.rand(max(seeds, 1) * b, n, spec.action_dim, generator=gen)
    torch.manual_seed(0)
    sample = MIRA(spec, SMALL_SAC, MIRAConfig(**small_mira()), seeds=seeds)
    mean = MIRA(spec, SMALL_SAC, MIRAConfig(**small_mira(model_step="mean")), seeds=seeds)
    mean.load_state_dict(sample.state_dict())
    for algo in (sample, mean):
        if seeds:
            algo.set_seed_generators([torch.Generator().manual_seed(i) for i in range(seeds)])
    x = mean._grouped(mean.model_input(obs, action))  # [(S,) N, B, in]
    mu, _ = mean.dynamics.predict_delta(x)  # [(S,) M, N, B, D]
    if seeds:  # [S, M, N, B, D] -> [M, N, S * B, D], the rows as predict_next_obs returns them
        mu = mu.permute(1, 2, 0, 3, 4).flatten(2, 3)
    members = obs.transpose(0, 1)[None] + mu  # [M, N, S * B, D]: each member's mean
    for algo, is_mean in ((mean, True), (sample, False)):
        nxt = algo.predict_next_obs(obs, action).transpose(0, 1)  # [N, S * B, D]
        gap = (nxt[None] - members).abs().amax(-1).amax(1).amin(0)  # [S * B]: nearest member
        assert bool((gap < 1e-5).all()) if is_mean else bool((gap > 2e-5).all())
    with pytest.raises(ValueError, match="model_step"):
        MIRAConfig(**small_mira(model_step="median")).validate()
