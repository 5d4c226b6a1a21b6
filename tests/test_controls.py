"""The two controls of the non-stationarity question: ``masac-oracle`` (MASAC told the
prey's hidden type) and ``masac-rnn`` (MASAC with a memory of the agent's own past)."""

from __future__ import annotations

import copy
import signal
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from mira_marl.algos.base import EnvSpec, act_in
from mira_marl.algos.controls import MASACRNN, MASACOracle, RNNConfig
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.algos.mira import MIRAConfig
from mira_marl.cli import main
from mira_marl.core.buffers import Batch, ReplayBuffer
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.config import (
    ALGORITHMS,
    LoggingConfig,
    ScheduleConfig,
    TrainConfig,
    _algo_class,
    setting_applies,
)
from mira_marl.training.errors import RunInterrupted
from mira_marl.training.runner import Runner, fill_random
from tests.signals import interrupt_at

SAC = MASACConfig(hidden=(32, 32), batch_size=32)
#: A small memory (a multiple of 16 wide, so that the stacked LSTM's elementwise ops
#: never end a seed's block in a scalar tail; see ``nn.per_seed``).
RNN = RNNConfig(hidden=16)
MIXTURE = ["prey_policy=mixture", "prey_switch=3"]


def mixture_env(num_envs: int, max_cycles: int = 8, seed: int = 0):
    """A mixture prey over the default pool whose type switches every 3 steps, in episodes
    of ``max_cycles`` steps."""
    return make_vec_env(
        "predator_prey",
        num_envs,
        seed=seed,
        prey_policy="mixture",
        prey_switch=3,
        max_cycles=max_cycles,
    )


def policy_inputs(algo) -> list[torch.Tensor]:
    """Every input the actors get from now on (``[..., N, B, D + extra]``), in order."""
    seen: list[torch.Tensor] = []
    algo.actor.net.register_forward_pre_hook(lambda _m, args: seen.append(args[0].detach().clone()))
    return seen


# ------------------------------------------------------------------------ masac-oracle
def test_oracle_acts_on_the_hidden_type_of_every_env_and_step_switches_included() -> None:
    env = mixture_env(6)
    spec = EnvSpec.from_env(env)
    algo = MASACOracle(spec, SAC)
    pool = spec.hidden_pools["prey_type"]
    d, z = spec.obs_dim, len(pool)
    seen = policy_inputs(algo)
    obs, state = env.reset(seed=1)
    switched = False
    previous = None
    for step in range(24):
        before = env.hidden_type[:, 0].clone()  # [E], the type the coming step runs under
        action = act_in(algo, env, obs, state)
        x = seen[-1]  # [N, E, D + Z]
        assert x.shape == (spec.num_agents, 6, d + z)
        want = F.one_hot(before, z).float()  # [E, Z]
        for i in range(spec.num_agents):  # every actor gets the same type, beside its o_i
            assert torch.equal(x[i, :, d:], want), step
            assert torch.equal(x[i, :, :d], obs[:, i])
        out = env.step(action)
        assert torch.equal(out.info["prey_type"][:, 0], before)  # the type the step ran under
        if previous is not None and step % 8 != 0:  # within an episode
            switched |= bool((before != previous).any())
        previous = before
        obs, state = out.obs, out.state
    assert switched  # the oracle was told the new type after a switch


def test_oracle_update_reads_each_transitions_type_and_its_next_steps() -> None:
    env = mixture_env(8)
    spec = EnvSpec.from_env(env)
    algo = MASACOracle(spec, SAC)
    buf = ReplayBuffer.for_env(env, 8 * 40, extra=algo.replay_extras())
    fill_random(env, buf, 40)  # warm-up play stores the type too: it is the env's info
    windows = buf.sample_windows(256, algo.window_length, pad=True, back=algo.window_back)
    z, z_next = algo.replay_types(windows)  # [N, B, Z]
    types = windows.extra["prey_type"][:, :, 0]  # [B, 2]
    p = len(spec.hidden_pools["prey_type"])
    assert torch.equal(z[0], F.one_hot(types[:, 0], p).float())
    going = windows.valid[:, 1]
    expect_next = torch.where(going, types[:, 1], types[:, 0])  # own type past the end
    assert torch.equal(z_next[2], F.one_hot(expect_next, p).float())
    assert bool((going & (types[:, 0] != types[:, 1])).any())  # switches inside the batch
    assert bool((~going).any())
    metrics = algo.update(windows.step(0), windows)
    assert all(bool(torch.isfinite(v).all()) for v in metrics.values())


def test_oracle_maps_an_evaluation_pool_by_name_and_refuses_types_it_never_met() -> None:
    env = make_vec_env(
        "predator_prey", 4, seed=0, prey_policy="mixture", prey_pool="random,flee,still"
    )
    algo = MASACOracle(EnvSpec.from_env(env), SAC)
    hidden = {"prey_type": torch.tensor([[0], [1], [0], [1]])}
    # An evaluation env whose pool is (still, random): its 0 is the oracle's 2.
    got = algo.acting_types(hidden, {"prey_type": ("still", "random")})
    assert got["prey_type"][:, 0].tolist() == [2, 0, 2, 0]
    with pytest.raises(ValueError, match=r"has no input for \['circle'\]"):
        algo.acting_types(hidden, {"prey_type": ("flee", "circle")})
    obs, state = env.reset()
    with pytest.raises(ValueError, match=r"acts on the prey's hidden type .* none was given"):
        algo.act(obs, state)  # not through act_in: no type


@pytest.mark.parametrize(
    ("env", "options"),
    [
        ("cooperative_navigation", []),
        ("predator_prey", []),  # the paper's random prey: one type, no hidden one
        ("predator_prey", ["prey_policy=flee"]),
    ],
)
def test_oracle_refuses_an_env_without_a_hidden_type_before_work(
    tmp_path, capsys, env, options
) -> None:
    run = tmp_path / "never"
    args = ["train", "--algo", "masac-oracle", "--env", env, "--run-dir", str(run)]
    for item in options:
        args += ["--env-option", item]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if "masac-oracle" in x)
    assert f"env {env!r}" in line and "prey_policy=mixture" in line and "prey_switch" in line
    assert not run.exists()
    # Built by hand on such an env, the algorithm says the same.
    spec = EnvSpec.from_env(make_vec_env(env, 2, seed=0))
    with pytest.raises(ValueError, match=r"reports none .* prey_policy=mixture"):
        MASACOracle(spec, SAC)


def test_no_other_algorithm_is_handed_the_hidden_type() -> None:
    """Only the oracle declares the hidden input; ``act_in`` gives every other algorithm
    the observations and state alone (the hidden type never reaches their observations
    or state either: test_nonstationary.py)."""
    privileged = [n for n, e in ALGORITHMS.items() if _algo_class(e).capabilities.hidden_input]
    assert privileged == ["masac-oracle"]
    env = mixture_env(4)
    masac = MASAC(EnvSpec.from_env(env), SAC)
    calls = []
    real = masac.act
    masac.act = lambda *a, **kw: calls.append(kw) or real(*a, **kw)
    obs, state = env.reset(seed=0)
    act_in(masac, env, obs, state)
    assert calls == [{"deterministic": False}]


# --------------------------------------------------------------------------- masac-rnn
def test_rnn_memory_is_miras_window_and_its_own_group() -> None:
    assert RNNConfig().history == MIRAConfig().rollout_horizon == 5
    env = mixture_env(2)
    algo = MASACRNN(EnvSpec.from_env(env), SAC, RNN)
    assert algo.window_back == 5 and algo.window_length == 1
    assert setting_applies("rnn.hidden", "masac-rnn") and setting_applies(
        "masac.lr_actor", "masac-rnn"
    )
    assert not setting_applies("rnn.hidden", "masac") and not setting_applies(
        "rnn.lr", "masac-oracle"
    )
    with pytest.raises(ValueError, match=r"rnn.history must be an integer >= 1, got 0"):
        RNNConfig(history=0).validate()


def test_rnn_actor_reads_only_its_own_past() -> None:
    """Agent 0's deterministic action depends on its own observations and actions over
    the window and nothing of the other agents': an episode that differs only in the
    others' observations (hence their actions) gives agent 0 the same action at every
    step; one whose agent 0 saw another past acts otherwise while that past is in the
    window. (Each episode acts in its own copy of the algorithm, one env each, so that
    the arithmetic is the same: in one batch, rows may take different matmul kernels.)"""
    torch.manual_seed(0)
    env = mixture_env(2)
    spec = EnvSpec.from_env(env)
    algo = MASACRNN(spec, SAC, RNN)
    n, d = spec.num_agents, spec.obs_dim
    base = torch.randn(8, n, d)  # [T, N, D]
    others = base.clone()
    others[:, 1:] = torch.randn(8, n - 1, d)  # the other agents' observations differ
    own = base.clone()
    own[:3, 0] = torch.randn(3, d)  # agent 0's own first three observations differ
    runs = {name: copy.deepcopy(algo) for name in ("base", "others", "own")}
    episodes = {"base": base, "others": others, "own": own}
    no_state = torch.zeros(1, spec.state_dim)
    for t in range(8):
        a = {k: runs[k].act(episodes[k][t][None], no_state, deterministic=True)[0] for k in runs}
        assert torch.equal(a["base"][0], a["others"][0]), t  # blind to the others' past
        assert not torch.equal(a["base"][1], a["others"][1])  # (whose actions did differ)
        if 3 <= t <= 7:  # the same o^t, another own past within the window
            assert not torch.equal(a["base"][0], a["own"][0]), t
    for k in runs:
        runs[k].reset_episodes(torch.tensor([True]))
    a = {k: runs[k].act(base[:1], no_state, deterministic=True)[0] for k in runs}
    assert torch.equal(a["base"], a["own"])  # a new episode: no past at all

    # The update's summaries, from replay windows, are just as blind to the others.
    buf = ReplayBuffer.for_env(env, 2 * 30)
    fill_random(env, buf, 30)
    w = buf.sample_windows(64, 6, pad=True, back=5)
    h, h_next = algo.window_summaries(w, w.next_obs[:, -1])
    w2 = w.map(lambda v: v.clone())
    w2.obs[:, :, 1:] = torch.randn_like(w2.obs[:, :, 1:])
    w2.action[:, :, 1:] = torch.rand_like(w2.action[:, :, 1:])
    nxt = w.next_obs[:, -1].clone()
    nxt[:, 1:] = torch.randn_like(nxt[:, 1:])
    g, g_next = algo.window_summaries(w2, nxt)
    assert torch.equal(h[0], g[0]) and torch.equal(h_next[0], g_next[0])
    assert not torch.equal(h[1], g[1])


def test_rnn_update_rereads_from_replay_the_window_it_acted_on() -> None:
    """The summary the actor acted on at step t is the one the update computes from that
    transition's replay window (its own past, masked before the episode start)."""
    torch.manual_seed(1)
    env = make_vec_env("predator_prey", 4, seed=2, max_cycles=5)
    spec = EnvSpec.from_env(env)
    algo = MASACRNN(spec, SAC, RNN)
    buf = ReplayBuffer.for_env(env, 4 * 40)
    seen = policy_inputs(algo)
    acted = []  # (o^t [E, N, D], h^t [N, E, hidden])
    obs, state = env.reset(seed=3)
    for _ in range(14):
        action = algo.act(obs, state)
        acted.append((obs.clone(), seen[-1][:, :, spec.obs_dim :]))
        out = env.step(action)
        buf.add_step(obs, state, action, out)
        algo.reset_episodes(out.done)
        obs, state = out.obs, out.state
    w = buf.sample_windows(128, 6, pad=True, back=5)
    h, _ = algo.window_summaries(w, w.next_obs[:, -1])  # [N, B, hidden]
    matched = 0
    for b in range(128):
        for o, h_act in acted:
            hit = (o == w.obs[b, -1]).all(-1).all(-1).nonzero()
            if len(hit):
                torch.testing.assert_close(h[:, b], h_act[:, int(hit[0])], rtol=0, atol=1e-6)
                matched += 1
    assert matched == 128


# ------------------------------------------------------------------ both: seeds, resume
def _build(algo_name: str, spec: EnvSpec, seeds: int = 0):
    if algo_name == "masac-oracle":
        return MASACOracle(spec, SAC, seeds=seeds)
    return MASACRNN(spec, SAC, RNN, seeds=seeds)


@pytest.mark.parametrize("algo_name", ["masac-oracle", "masac-rnn"])
def test_stacked_control_is_each_seeds_own(algo_name) -> None:
    """Two seeds in one instance act (per-env histories and types, episode resets) and
    update from replay windows for seed 1 exactly as seed 1 stacked alone."""
    env = mixture_env(4)
    spec = EnvSpec.from_env(env)
    buffers = []
    for s in range(2):
        buf = ReplayBuffer.for_env(env, 2000, seed=s)
        fill_random(env, buf, 60, seed=s)
        buffers.append(buf)
    ordinary = []
    for s in range(2):
        torch.manual_seed(s)
        ordinary.append(_build(algo_name, spec))

    def stacked(index: list[int]):
        algo = _build(algo_name, spec, seeds=len(index))
        algo.load_seed_train_states([ordinary[i].train_state() for i in index])
        algo.set_seed_generators([torch.Generator().manual_seed(100 + i) for i in index])
        return algo

    two, alone = stacked([0, 1]), stacked([1])
    back, length = two.window_back, two.window_length
    obs, state = env.reset(seed=3)
    for step in range(20):
        kw2, kw1 = {}, {}  # the oracle's types: each seed's envs', [S, E, k]
        if algo_name == "masac-oracle":
            types, pools = env.current_info()["prey_type"], env.hidden_pools()
            kw2 = {"hidden": {"prey_type": torch.stack([types] * 2)}, "pools": pools}
            kw1 = {"hidden": {"prey_type": types[None]}, "pools": pools}
        a2 = two.act(torch.stack([obs] * 2), torch.stack([state] * 2), **kw2)
        a1 = alone.act(obs[None], state[None], **kw1)
        assert torch.equal(a2[1], a1[0]), step
        out = env.step(a1[0])
        two.reset_episodes(torch.stack([out.done] * 2))
        alone.reset_episodes(out.done[None])
        obs, state = out.obs, out.state
        if step % 3 == 0:
            windows = [b.sample_windows(32, back + length, pad=True, back=back) for b in buffers]
            batches = [w.step(back) for w in windows]
            m2 = two.update(Batch.stack(batches), Batch.stack(windows))
            m1 = alone.update(Batch.stack(batches[1:]), Batch.stack(windows[1:]))
            assert all(v.shape == (2,) for v in m2.values())
            for key in m1:
                assert m2[key][1] == m1[key][0], (step, key)
    mine, ref = two.seed_train_state(1, ordinary[1]), alone.seed_train_state(0, ordinary[1])
    for k in mine["module"]:
        assert torch.equal(mine["module"][k], ref["module"][k]), k
    if algo_name == "masac-rnn":  # the acting state, in an ordinary run's layout
        for e, st in ref["act"].items():
            for k, v in st.items():
                assert torch.equal(mine["act"][e][k], v), k
    ordinary[1].load_train_state(mine)  # an ordinary instance takes it as its own


def small_run(run_dir: Path, algo: str) -> TrainConfig:
    return TrainConfig(
        algo=algo,
        run_dir=run_dir,
        env_option=list(MIXTURE),
        schedule=ScheduleConfig(episodes=40, warmup_steps=200),
        logging=LoggingConfig(
            log_every=8, eval_every=16, eval_episodes=4, checkpoint_every=8, progress="off"
        ),
        masac=SAC,
        rnn=RNN,
    )


def _tables(run_dir: Path) -> tuple[list[dict], list[dict]]:
    timing = ("wall_time", "env_steps_per_s")
    rows = [
        {k: v for k, v in r.items() if not k.startswith("time/") and k not in timing}
        for r in io.read_csv(run_dir / "metrics.csv")
    ]
    return rows, io.read_csv(run_dir / "episodes.csv")


@pytest.mark.parametrize("algo", ["masac-oracle", "masac-rnn"])
def test_interrupted_and_resumed_run_is_the_straight_run(tmp_path, algo) -> None:
    """SIGINT mid-episode (a switching prey's type and the memory's window in progress),
    then --resume: the same tables and weights as a run never interrupted."""
    cut = small_run(tmp_path / "cut", algo)
    runner = Runner(cut)
    interrupt_at(runner, 3 * 25 + 7, signal.SIGINT)  # inside the fourth batch, mid-interval
    with pytest.raises(RunInterrupted, match="stopped at episode 24"):
        runner.run()
    again = small_run(cut.run_dir, algo)
    again.resume = cut.run_dir
    resumed = Runner(again, resume=True)
    assert resumed.env_steps == (3 * 25 + 7) * 8
    resumed.run()
    straight = small_run(tmp_path / "straight", algo)
    Runner(straight).run()
    (rows, eps), (ref_rows, ref_eps) = _tables(cut.run_dir), _tables(straight.run_dir)
    assert eps == ref_eps and rows == ref_rows and len(rows) == 5
    _, ck = io.load_checkpoint(cut.run_dir, None)
    _, ref = io.load_checkpoint(straight.run_dir, None)
    for k, v in ref["algo"]["module"].items():
        assert torch.equal(ck["algo"]["module"][k], v), k
    assert rows[-1]["updates"] > 0


def test_crossplay_tells_the_oracle_each_type_it_knows_and_skips_the_others(tmp_path) -> None:
    """``mira crossplay`` plays an oracle run against a type of its training pool as a
    mixture of that one type, so its input is that type's one-hot (by name, whatever the
    type's place in the evaluation env's pool); a type it never met has no input, and the
    cell says n/a rather than failing or playing it on a wrong input."""
    from mira_marl.analysis import crossplay as xp

    cfg = small_run(tmp_path / "oracle", "masac-oracle")
    cfg.env_option = ["prey_policy=mixture", "prey_pool=shy_0,shy_1"]
    cfg.schedule = ScheduleConfig(episodes=16, warmup_steps=100)
    Runner(cfg).run()
    seen: list[torch.Tensor] = []
    real_load = xp.load_policy

    def load_and_watch(*args, **kwargs):
        run_cfg, algo, info = real_load(*args, **kwargs)
        algo.actor.net.register_forward_pre_hook(lambda _m, a: seen.append(a[0].detach()))
        return run_cfg, algo, info

    xp.load_policy = load_and_watch
    try:
        result = xp.crossplay([("oracle", [cfg.run_dir])], ["shy_1", "still"], episodes=4)
    finally:
        xp.load_policy = real_load
    rows = {r["prey"]: r for r in result["rows"]}
    assert rows["shy_1"]["playable"] and rows["shy_1"]["seen_in_training"]
    assert torch.isfinite(torch.tensor(rows["shy_1"]["mean"]))
    assert not rows["still"]["playable"] and torch.isnan(torch.tensor(rows["still"]["mean"]))
    one_hot = torch.cat([x[..., -2:].reshape(-1, 2) for x in seen])  # the type's input
    assert torch.equal(one_hot, torch.tensor([[0.0, 1.0]]).expand_as(one_hot))
    md = xp.write_crossplay(result, tmp_path / "xp").read_text()
    assert "n/a" in md
