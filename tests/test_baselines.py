"""The paper's baselines under the same runner (MADDPG so far)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.maddpg import MADDPG, MADDPGConfig
from mira_marl.cli import main
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import Runner, fill_random
from tests.script_loader import load_script

SMALL = MADDPGConfig(hidden=(16,), batch_size=32)


def batch_for(continuous: bool):
    env = make_vec_env("cooperative_navigation", 4, seed=0, continuous_actions=continuous)
    buf = ReplayBuffer.for_env(env, 4 * 30)
    fill_random(env, buf, 30)
    return env, buf.sample(32)


@pytest.mark.parametrize("continuous", [True, False])
def test_maddpg_target_matches_hand_computation(continuous: bool) -> None:
    torch.manual_seed(0)
    env, b = batch_for(continuous)
    algo = MADDPG(EnvSpec.from_env(env), SMALL)
    n, a = 3, 5
    # By hand: every agent's target action from its target actor, the joint action with
    # agent i's own first, then the target critic i.
    torch.manual_seed(1)
    loss, _ = algo._critic_loss(
        b.state, algo.to_critic_space(b.action), b.reward, b.next_obs, b.next_state, b.terminated
    )
    torch.manual_seed(1)
    y_hand, q_hand = [], []
    logits = torch.stack(
        [
            algo.actor_target.layers[1](
                F.relu(algo.actor_target.layers[0](b.next_obs.transpose(0, 1)))
            )[i]
            for i in range(n)
        ]
    )
    # Box [0, 1]: center 0.5 + scale 0.5 * tanh; Discrete: a relaxed target sample.
    a2 = 0.5 + 0.5 * torch.tanh(logits) if continuous else F.gumbel_softmax(logits, tau=1.0)
    replay = b.action if continuous else F.one_hot(b.action, a).float()
    for i in range(n):
        order = [i] + [j for j in range(n) if j != i]
        x_next = torch.cat([b.next_state] + [a2[j] for j in order], dim=-1)
        x = torch.cat([b.state] + [replay[:, j] for j in order], dim=-1)
        layers = algo.critic_target.net.layers
        q_next = layers[1](F.relu(layers[0](x_next.expand(n, -1, -1))))[i, :, 0]
        y_hand.append(b.reward[:, i] + 0.95 * (1 - b.terminated) * q_next)
        layers = algo.critic.net.layers
        q_hand.append(layers[1](F.relu(layers[0](x.expand(n, -1, -1))))[i, :, 0])
    want = sum(((q - y) ** 2).mean() for q, y in zip(q_hand, y_hand, strict=True))
    torch.testing.assert_close(loss, want, rtol=1e-5, atol=1e-6)


def test_maddpg_actor_uses_replayed_actions_of_others() -> None:
    torch.manual_seed(0)
    env, b = batch_for(True)
    algo = MADDPG(EnvSpec.from_env(env), SMALL)
    obs = b.obs.clone().requires_grad_(True)
    loss, _ = algo._actor_loss(obs, b.state, b.action)
    loss.backward()
    grads = algo.actor.layers[0].weight.grad
    assert all(grads[i].abs().sum() > 0 for i in range(3))
    # Changing agent 0's replayed action changes the loss (it enters critics 1 and 2) ...
    act2 = b.action.clone()
    act2[:, 0] = 1 - act2[:, 0]
    loss2, _ = algo._actor_loss(b.obs, b.state, act2)
    assert not torch.allclose(loss, loss2)


@pytest.mark.parametrize("actions", ["continuous", "discrete"])
def test_maddpg_trains_end_to_end_and_is_deterministic(tmp_path, actions) -> None:
    def cfg(run: Path) -> TrainConfig:
        return TrainConfig(
            algo="maddpg",
            actions=actions,
            env="cooperative_navigation",
            run_dir=run,
            schedule=ScheduleConfig(episodes=32, warmup_steps=200),
            logging=LoggingConfig(
                log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
            ),
            maddpg=SMALL,
        )

    a = Runner(cfg(tmp_path / "a")).run()
    b = Runner(cfg(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    rows = io.read_csv(tmp_path / "a" / "metrics.csv")
    assert np.isfinite(rows[-1]["losses/critic"]) and np.isfinite(rows[-1]["eval_return"])
    resumed = Runner(cfg(tmp_path / "a"), resume=True)
    for k, v in Runner(cfg(tmp_path / "c")).algo.state_dict().items():
        assert resumed.algo.state_dict()[k].shape == v.shape
    assert resumed.episodes == 32


def test_maddpg_discrete_actions_are_integers() -> None:
    env = make_vec_env("predator_prey", 4, seed=0, continuous_actions=False)
    algo = MADDPG(EnvSpec.from_env(env), SMALL)
    obs, state = env.reset()
    act = algo.act(obs, state)
    assert act.shape == (4, 3) and act.dtype == torch.long
    env.step(act)
    assert torch.equal(
        algo.act(obs, state, deterministic=True), algo.act(obs, state, deterministic=True)
    )


def test_action_kind_validation(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit):
        main(
            ["train", "--algo", "masac", "--actions", "discrete", "--run-dir", str(tmp_path / "x")]
        )
    assert (
        "actions='discrete' is not supported by masac; allowed: ['continuous']"
        in capsys.readouterr().err
    )


# ----------------------------------------------------------------------------------- VDN


def test_vdn_sum_and_target_by_hand() -> None:
    from mira_marl.algos.vdn import VDN, VDNConfig

    torch.manual_seed(0)
    env, b = batch_for(False)
    algo = VDN(EnvSpec.from_env(env), VDNConfig(hidden=(16,), batch_size=32))
    loss, q_team = algo._loss(b.obs, b.action, b.reward, b.next_obs, b.terminated)
    q_sum = torch.zeros(32)
    v_sum = torch.zeros(32)
    for i in range(3):
        q_i = algo.q(b.obs.transpose(0, 1))[i]  # [B, A]
        q_sum += q_i.gather(1, b.action[:, i : i + 1]).squeeze(1)
        v_sum += algo.q_target(b.next_obs.transpose(0, 1))[i].max(-1).values
    y = b.reward.sum(-1) + 0.95 * (1 - b.terminated) * v_sum
    torch.testing.assert_close(loss, ((q_sum - y) ** 2).mean())
    torch.testing.assert_close(q_team, q_sum.mean())


def test_vdn_epsilon_schedule_and_greedy_eval() -> None:
    from mira_marl.algos.vdn import VDN, VDNConfig

    env = make_vec_env("cooperative_navigation", 10, seed=0, continuous_actions=False)
    algo = VDN(EnvSpec.from_env(env), VDNConfig(hidden=(16,), epsilon_steps=100))
    obs, state = env.reset()
    assert algo.epsilon() == 1.0
    for _ in range(5):
        algo.act(obs, state)
    assert algo.epsilon() == pytest.approx(1.0 - 0.5 * 0.95)
    for _ in range(10):
        algo.act(obs, state)
    assert algo.epsilon() == pytest.approx(0.05)
    g1, g2 = algo.act(obs, state, deterministic=True), algo.act(obs, state, deterministic=True)
    assert torch.equal(g1, g2) and algo.explore_steps == 150


def test_vdn_trains_end_to_end_and_resumes(tmp_path) -> None:
    from mira_marl.algos.vdn import VDNConfig

    def cfg(run: Path) -> TrainConfig:
        return TrainConfig(
            algo="vdn",
            env="cooperative_navigation",
            run_dir=run,
            schedule=ScheduleConfig(episodes=32, warmup_steps=200),
            logging=LoggingConfig(
                log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
            ),
            vdn=VDNConfig(hidden=(16,), batch_size=32, epsilon_steps=500),
        )

    a = Runner(cfg(tmp_path / "a")).run()
    b = Runner(cfg(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    again = Runner(cfg(tmp_path / "a"), resume=True)
    assert int(again.algo.explore_steps) > 0 and again.episodes == 32


# ---------------------------------------------------------------------------------- COMA


def test_coma_counterfactual_advantage_by_hand() -> None:
    from mira_marl.algos.coma import counterfactual_advantage

    # One agent, 3 actions: Q(s, a_-i, .) = [1, 4, -2], pi = [0.2, 0.5, 0.3], it took action 1.
    q = torch.tensor([[1.0, 4.0, -2.0]])
    pi = torch.tensor([[0.2, 0.5, 0.3]])
    baseline = 0.2 * 1 + 0.5 * 4 + 0.3 * -2  # 1.6
    adv = counterfactual_advantage(q, pi, torch.tensor([1]))
    torch.testing.assert_close(adv, torch.tensor([4.0 - baseline]))
    adv0 = counterfactual_advantage(q, pi, torch.tensor([2]))
    torch.testing.assert_close(adv0, torch.tensor([-2.0 - baseline]))
    # Under the policy the advantage averages to zero.
    exp = sum(pi[0, k] * counterfactual_advantage(q, pi, torch.tensor([k]))[0] for k in range(3))
    assert abs(float(exp)) < 1e-6


def test_lambda_returns_by_hand() -> None:
    from mira_marl.algos.coma import lambda_returns

    g, lam = 0.9, 0.5
    r = torch.tensor([1.0, 2.0, 3.0])
    nv = torch.tensor([10.0, 20.0, 0.0])  # Q'(s_{t+1}, a_{t+1})
    bv = torch.tensor([0.0, 0.0, 5.0])  # value where it stops
    stop = torch.tensor([0.0, 0.0, 1.0])
    out = lambda_returns(r, nv, bv, stop, g, lam)
    g2 = 3 + g * 5
    g1 = 2 + g * ((1 - lam) * 20 + lam * g2)
    g0 = 1 + g * ((1 - lam) * 10 + lam * g1)
    torch.testing.assert_close(out, torch.tensor([g0, g1, g2]))
    # An episode end in the middle cuts the recursion.
    stop_mid = torch.tensor([0.0, 1.0, 1.0])
    out2 = lambda_returns(r, nv, torch.tensor([0.0, 7.0, 5.0]), stop_mid, g, lam)
    torch.testing.assert_close(out2[1], torch.tensor(2 + g * 7))
    torch.testing.assert_close(out2[0], 1 + g * ((1 - lam) * 10 + lam * out2[1]))


def test_coma_expected_sarsa_target_by_hand() -> None:
    from mira_marl.algos.coma import expected_sarsa_target

    # Two agents, one transition, 3 actions; team reward 2, gamma 0.9.
    pi = torch.tensor([[[0.5, 0.25, 0.25]], [[0.0, 1.0, 0.0]]])  # [N=2, B=1, A=3]
    q = torch.tensor([[[4.0, 8.0, -4.0]], [[1.0, 3.0, 5.0]]])
    y = expected_sarsa_target(torch.tensor([2.0]), torch.tensor([0.0]), pi, q, 0.9)
    torch.testing.assert_close(y, torch.tensor([[2 + 0.9 * 3.0], [2 + 0.9 * 3.0]]))
    # After a terminal state there is nothing to bootstrap.
    y_end = expected_sarsa_target(torch.tensor([2.0]), torch.tensor([1.0]), pi, q, 0.9)
    torch.testing.assert_close(y_end, torch.tensor([[2.0], [2.0]]))


def test_coma_replay_critic_step_regresses_taken_action_on_expected_sarsa() -> None:
    from mira_marl.algos.coma import COMA, COMAConfig

    torch.manual_seed(0)
    env = make_vec_env("predator_prey", 4, seed=0, continuous_actions=False)
    buf = ReplayBuffer.for_env(env, 4 * 30)
    fill_random(env, buf, 30)
    algo = COMA(EnvSpec.from_env(env), COMAConfig(hidden=(16,)))
    b = buf.sample(32)
    n, a = 3, 5
    # By hand, with the same draw of the others' next actions.
    torch.manual_seed(5)
    with torch.no_grad():
        pi2 = algo.policy(b.next_obs, algo.epsilon())
        a2 = torch.distributions.Categorical(probs=pi2).sample().T
        q2 = algo.critic_target(algo.critic_input(b.next_state, a2)).view(n, 32, a)
        y = b.reward.sum(-1) + 0.95 * (1 - b.terminated) * (pi2 * q2).sum(-1)
        q = algo.critic(algo.critic_input(b.state, b.action)).view(n, 32, a)
        taken = torch.stack([q[i, torch.arange(32), b.action[:, i]] for i in range(n)])
        want = ((taken - y) ** 2).mean(1).sum()
    torch.manual_seed(5)
    loss = algo.replay_critic_step(b)
    torch.testing.assert_close(loss, want)
    # The replay critic refuses to run without its minibatches.
    with pytest.raises(ValueError, match="critic_data='replay' needs replay minibatches"):
        algo.update(buf.latest(2))


def test_coma_actors_wait_for_the_warmup_while_the_critic_learns() -> None:
    from mira_marl.algos.coma import COMA, COMAConfig

    torch.manual_seed(0)
    env = make_vec_env("predator_prey", 8, seed=0, continuous_actions=False)
    buf = ReplayBuffer.for_env(env, 8 * 30)
    fill_random(env, buf, 30)
    algo = COMA(EnvSpec.from_env(env), COMAConfig(hidden=(16,), actor_warmup_steps=16))

    def params(m: torch.nn.Module) -> list[torch.Tensor]:
        return [p.detach().clone() for p in m.parameters()]

    def step() -> tuple[bool, bool]:
        actor, critic = params(algo.actor), params(algo.critic)
        algo.update(buf.latest(2), replay=buf.sample(64).chunks(2))
        changed = [
            any(not torch.equal(a, b) for a, b in zip(old, m.parameters(), strict=True))
            for old, m in ((actor, algo.actor), (critic, algo.critic))
        ]
        return changed[0], changed[1]

    obs = buf.latest(1).obs[0]
    algo.act(obs, buf.latest(1).state[0])  # 8 env steps acted
    assert step() == (False, True)
    algo.act(obs, buf.latest(1).state[0])  # 16: the warm-up is over
    assert step() == (True, True)


@pytest.mark.parametrize("critic_data", ["replay", "rollout"])
def test_coma_trains_on_policy_end_to_end(tmp_path, critic_data: str) -> None:
    from mira_marl.algos.coma import COMAConfig

    rollout = 2 if critic_data == "replay" else 5

    def cfg(run: Path) -> TrainConfig:
        return TrainConfig(
            algo="coma",
            env="predator_prey",
            run_dir=run,
            schedule=ScheduleConfig(episodes=48, warmup_steps=5000),
            logging=LoggingConfig(
                log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
            ),
            coma=COMAConfig(
                hidden=(16,),
                critic_data=critic_data,
                rollout_steps=rollout,
                batch_size=32,
                actor_warmup_steps=400,
            ),
        )

    runner = Runner(cfg(tmp_path / "a"))
    if critic_data == "replay":  # the whole run fits: 56 episodes' room, 8 envs x 25 steps each
        assert runner.replay_batches == 4 and runner.buffer.capacity == 56 * 25
    else:
        assert runner.replay_batches == 0 and runner.buffer.capacity == 8 * 5  # one rollout
    seen: list[tuple[int, int]] = []
    algo = runner.loop().algo  # the run's one-seed stack: batches [1, T, ...]
    update = algo.update

    def spy(batch, windows=None, replay=None):
        seen.append((batch.obs.shape[1], len(replay or [])))
        return update(batch, replay=replay) if replay else update(batch)

    algo.update = spy
    a = runner.run()
    # Every rollout once, from the first step (no warm-up), with the replay when asked for.
    assert a["updates"] == 48 * 25 // (8 * rollout) == len(seen)
    assert set(seen) == {(rollout, 4 if critic_data == "replay" else 0)}
    b = Runner(cfg(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    rows = io.read_csv(tmp_path / "a" / "metrics.csv")
    assert np.isfinite(rows[-1]["losses/critic"]) and "charts/advantage_std" in rows[-1]
    again = Runner(cfg(tmp_path / "a"), resume=True)
    assert again.episodes == 48 and int(again.algo.explore_steps) == 48 * 25
    assert again.buffer.filled == runner.buffer.filled


# ---------------------------------------------------------------------------------- MAAC


def test_maac_attention_weights_by_hand_and_self_exclusion() -> None:
    from mira_marl.algos.maac import AttentionCritic

    torch.manual_seed(0)
    n, d, a, hidden, heads = 3, 4, 5, 8, 2
    critic = AttentionCritic(n, d, a, hidden, heads)
    obs = torch.randn(6, n, d)
    act = F.one_hot(torch.randint(0, a, (6, n)), a).float()
    s, x, logits = critic.attention(obs, act)
    # By hand for agent 1, head 0, sample 0: queries from s_1, keys and values from the
    # other agents' (o_j, a_j) encodings only.
    o = obs.transpose(0, 1)
    s_h = F.leaky_relu(critic.state_enc(o))
    e_h = F.leaky_relu(critic.sa_enc(torch.cat((o, act.transpose(0, 1)), -1)))
    dh = hidden // heads
    q1 = critic.query(s_h[1, 0])[:dh]
    ks = [critic.key(e_h[j, 0])[:dh] for j in (0, 2)]
    vs = [F.leaky_relu(critic.value(e_h[j, 0]))[:dh] for j in (0, 2)]
    scores = torch.stack([q1 @ k for k in ks]) / math.sqrt(dh)
    w = torch.softmax(scores, 0)
    torch.testing.assert_close(x[1, 0, :dh], w[0] * vs[0] + w[1] * vs[1])
    torch.testing.assert_close(s, s_h)
    # The regularised logits carry nothing for the masked self-pairs.
    assert torch.all(logits[:, :, torch.arange(n), torch.arange(n)] == 0)
    # Agent 1's own (o, a) does not enter its attention output.
    act2 = act.clone()
    act2[:, 1] = F.one_hot(torch.tensor(4), a).float()
    obs2 = obs.clone()
    _, x2, _ = critic.attention(obs2, act2)
    torch.testing.assert_close(x2[1], x[1])
    assert not torch.allclose(x2[0], x[0])


def test_maac_trains_end_to_end(tmp_path) -> None:
    from mira_marl.algos.maac import MAACConfig

    def cfg(run: Path) -> TrainConfig:
        return TrainConfig(
            algo="maac",
            env="cooperative_navigation",
            run_dir=run,
            schedule=ScheduleConfig(episodes=32, warmup_steps=200),
            logging=LoggingConfig(
                log_every=16, eval_every=16, eval_episodes=4, checkpoint_every=16, progress="off"
            ),
            maac=MAACConfig(hidden=16, heads=4, batch_size=32),
        )

    a = Runner(cfg(tmp_path / "a")).run()
    b = Runner(cfg(tmp_path / "b")).run()
    assert a["convergence_reward"] == b["convergence_reward"]
    rows = io.read_csv(tmp_path / "a" / "metrics.csv")
    assert np.isfinite(rows[-1]["losses/critic"])
    assert Runner(cfg(tmp_path / "a"), resume=True).episodes == 32


def test_coma_critic_probe_scores_and_runs(capsys) -> None:
    probe = load_script("research/coma_critic_probe")

    q = torch.tensor([[1.0, 3.0, 2.0, 0.0, 0.0], [0.0, 0.0, 5.0, 1.0, 0.0]] * 4)
    perfect = probe.compare(q, q)
    assert perfect["corr"] == pytest.approx(1.0) and perfect["best_top"] == 1.0
    # A critic with the own-action effect reversed is anti-correlated and never picks the best.
    flipped = probe.compare(-q, q)
    assert flipped["corr"] == pytest.approx(-1.0) and flipped["best_top"] == 0.0
    out = probe.main(
        [
            "--episodes",
            "16",
            "--states",
            "8",
            "--rollouts",
            "2",
            "--horizon",
            "5",
            "--report-every",
            "8",
            "--num-envs",
            "4",
        ]
    )
    assert (
        [r["episodes"] for r in out["rollout"]] == [8, 16] == [r["episodes"] for r in out["replay"]]
    )
    assert all(math.isfinite(r["adv_std"]) for rows in out.values() for r in rows)
    assert "ground truth: 8 states x 5 actions x 2 rollouts" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["coma", "maac"])
def test_compiled_update_matches_eager(algo: str) -> None:
    """``compile=True`` (torch.compile fullgraph of the losses; about 20 s to compile)."""
    from mira_marl.algos.coma import COMA, COMAConfig
    from mira_marl.algos.maac import MAAC, MAACConfig

    env = make_vec_env("predator_prey", 8, seed=0, continuous_actions=False)
    buf = ReplayBuffer.for_env(env, 8 * 40)
    fill_random(env, buf, 40)
    spec = EnvSpec.from_env(env)

    def build(compile: bool):
        torch.manual_seed(0)
        if algo == "coma":
            return COMA(spec, COMAConfig(hidden=(32, 32), actor_warmup_steps=0), compile=compile)
        return MAAC(spec, MAACConfig(hidden=32, batch_size=64), compile=compile)

    def update(m, step: int) -> dict[str, torch.Tensor]:
        torch.manual_seed(100 + step)
        if algo == "coma":
            rollout, replay = buf.latest(2), buf.sample(4 * 128).chunks(4)
            torch.manual_seed(step)
            return m.update(rollout, replay=replay)
        b = buf.sample(64)
        torch.manual_seed(step)
        return m.update(b)

    eager, compiled = build(False), build(True)
    for step in range(3):
        buf.generator.manual_seed(step)
        want = update(eager, step)
        buf.generator.manual_seed(step)
        got = update(compiled, step)
        assert want.keys() == got.keys()
        for key in want:
            torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-6)
        if algo == "coma":
            for m in (eager, compiled):
                m.explore_steps += 8  # a new epsilon each step must not need a new graph
    for p, q in zip(eager.parameters(), compiled.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
