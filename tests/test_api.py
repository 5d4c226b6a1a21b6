"""The Python API as a notebook uses it (docs/api.md): train twice in one process, act on
an mpe2 observation dict with the loaded policy, export it and load it back with plain
``torch.load(weights_only=True)``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import mira_marl
from mira_marl.api import TrainResult, train_config
from mira_marl.cli import main
from mira_marl.training.config import TrainConfig

mpe2 = pytest.importorskip("mpe2")
from mpe2 import simple_spread_v3  # noqa: E402

#: A few seconds per run: tiny networks, a short warm-up, 4 envs.
TINY = {
    "schedule.num_envs": 4,
    "schedule.warmup_steps": 100,
    "masac.hidden": (32, 32),
    "masac.batch_size": 32,
    "logging.progress": "off",
    "logging.eval_episodes": 4,
}
SMALL_MIRA = {"model_hidden": (32,), "encoder_hidden": 16, "latent_dim": 4, "rollout_horizon": 3}
FACTORY = "mpe2.simple_spread_v3:parallel_env"


@pytest.fixture(scope="module")
def notebook(tmp_path_factory):
    """One process, one working directory, runs trained as notebook cells would train
    them (the same cell twice among them)."""
    where = tmp_path_factory.mktemp("notebook")
    old = os.getcwd()
    os.chdir(where)
    try:
        runs = {
            "first": mira_marl.train(
                algo="masac", env="cooperative_navigation", episodes=16, **TINY
            ),
            "again": mira_marl.train(
                algo="masac", env="cooperative_navigation", episodes=16, **TINY
            ),
            "mpe2": mira_marl.train(
                algo="masac",
                env=simple_spread_v3.parallel_env,
                env_options={"continuous_actions": True},
                episodes=8,
                **TINY,
            ),
            "mira": mira_marl.train(
                algo="mira",
                env="cooperative_navigation",
                episodes=16,
                **{k: v for k, v in TINY.items() if k != "masac.hidden"},
                masac__hidden=(32,),
                mira=SMALL_MIRA,
            ),
            "vdn": mira_marl.train(
                algo="vdn",
                env="cooperative_navigation",
                episodes=16,
                vdn__hidden=(32,),
                **{k: v for k, v in TINY.items() if not k.startswith("masac.")},
            ),
            # A learning prey with an algorithm of its own: one member algorithm per team.
            "teams": mira_marl.train(
                algo="masac",
                env="predator_prey",
                env_options={"prey_policy": None},
                team_algo=["prey=masac"],
                episodes=16,
                **TINY,
            ),
        }
        yield where, runs
    finally:
        os.chdir(old)


def mpe2_episode(policy, env, seed: int) -> list[dict[str, np.ndarray]]:
    """Every action ``policy`` takes over one mpe2 episode from ``env.reset(seed)``."""
    policy.reset()
    obs, _ = env.reset(seed=seed)
    actions = []
    while env.agents:
        act = policy.act(obs)
        actions.append(act)
        obs, *_ = env.step(act)
    return actions


def same_actions(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
        for x, y in zip(a, b, strict=True)
    )


# ------------------------------------------------------------------------------ train
def test_the_same_cell_twice_makes_two_runs(notebook):
    where, runs = notebook
    first, again = runs["first"], runs["again"]
    assert isinstance(first, TrainResult) and first.run_dir != again.run_dir
    for r in (first, again):
        assert (where / r.run_dir / "summary.json").exists()
        assert r.summary["run_dir"] == str(r.run_dir) and r.episodes == 16
        assert r.cr == r.convergence_reward == r.summary["convergence_reward"]
        assert r.cd == r.summary["convergence_duration"] and not r.teams
    saved = json.loads((where / first.run_dir / "config.json").read_text())
    assert saved["masac"]["hidden"] == [32, 32] and saved["schedule"]["warmup_steps"] == 100
    # The same settings and seed on this deterministic CPU: the same learning curve.
    assert first.convergence_reward == again.convergence_reward


def test_a_train_config_is_copied_not_changed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = TrainConfig.from_settings({"env": "cooperative_navigation", **TINY})
    a = mira_marl.train(cfg, episodes=8)
    b = mira_marl.train(cfg, episodes=8)
    assert cfg.run_dir is None and cfg.schedule.episodes == TrainConfig().schedule.episodes
    assert a.run_dir != b.run_dir and a.config is not cfg and a.config.schedule.episodes == 8


def test_settings_by_dotted_name_in_every_spelling():
    a = train_config(algo="masac", **{"masac.hidden": (64, 64), "schedule.warmup_steps": 7})
    b = train_config(algo="masac", masac__hidden=[64, 64], schedule__warmup_steps=7)
    c = train_config(algo="masac", masac={"hidden": (64, 64)}, schedule={"warmup_steps": 7})
    assert a == b == c and a.masac.hidden == (64, 64) and a.schedule.warmup_steps == 7
    d = train_config(env="cooperative_navigation", env_options={"num_agents": 4}, episodes=40)
    assert d.env_option == ["num_agents=4"] and d.schedule.episodes == 40


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"masac__hiden": (8,)}, "unknown setting 'masac.hiden'; did you mean 'masac.hidden'"),
        ({"warmup_steps": 10}, "unknown setting 'warmup_steps'; did you mean 'schedule.warmup_steps'"),
        ({"episodes": 8, "schedule__episodes": 8}, "'schedule.episodes' is given twice"),
        ({"algo": "masac", "mira__rollout_horizon": 3}, "'mira.rollout_horizon' is not read by algo 'masac'"),
        ({"masac__hidden": "wide"}, "masac.hidden must be a list, got 'wide'"),
        ({"seeds": [0, 1]}, "call it once per seed"),
        ({"env": "no_such_env"}, "unknown scenario 'no_such_env'"),
        ({"env_options": {"prey_policy": object()}}, "options must be Python literals"),
        ({"env": lambda: None}, "is a lambda, which has no name to import it by"),
    ],
)  # fmt: skip
def test_bad_arguments_are_one_line_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=None) as exc:
        train_config(**kwargs)
    text = str(exc.value)
    assert message in text and "\n" not in text


def test_a_factory_is_recorded_by_its_importable_name(notebook):
    where, runs = notebook
    run = runs["mpe2"]
    assert run.env == FACTORY and run.config.env == FACTORY
    assert json.loads((where / run.run_dir / "config.json").read_text())["env"] == FACTORY

    def local_factory():
        return simple_spread_v3.parallel_env()

    with pytest.raises(ValueError, match="defined inside a function") as exc:
        train_config(env=local_factory)
    assert "pass its name as 'MODULE:FACTORY'" in str(exc.value)
    # The lower-level entry point takes the same factory by reference.
    from mira_marl.envs import factory_name

    assert factory_name(simple_spread_v3.parallel_env) == FACTORY


# ------------------------------------------------------------------------------- act
def test_the_loaded_policy_acts_on_an_mpe2_observation_dict(notebook):
    where, runs = notebook
    policy = mira_marl.load_policy(where / runs["first"].run_dir)
    assert policy.agents == ("agent_0", "agent_1", "agent_2") and not policy.stateful
    obs, _ = simple_spread_v3.parallel_env().reset(seed=0)
    act = policy.act(obs)
    assert act.keys() == obs.keys()
    env = simple_spread_v3.parallel_env(continuous_actions=True)
    for a, action in act.items():
        assert action.shape == (5,) and action.dtype == np.float32
        assert env.action_space(a).contains(action)
    assert all(np.array_equal(act[a], policy.act(obs)[a]) for a in act)  # deterministic
    # A batch of observations per agent: a batch of actions, row by row the same.
    batch = {a: np.stack([o, o * 0.5]) for a, o in obs.items()}
    rows = policy.act(batch)
    assert rows["agent_0"].shape == (2, 5) and np.allclose(rows["agent_0"][0], act["agent_0"])
    assert len(mpe2_episode(policy, env, seed=1)) == 25  # steps mpe2 to the end


def test_a_discrete_policy_returns_actions_of_mpe2_s_discrete_space(notebook):
    where, runs = notebook
    policy = mira_marl.load_policy(where / runs["vdn"].run_dir)
    env = simple_spread_v3.parallel_env()  # Discrete(5) actions, the mpe2 default
    obs, _ = env.reset(seed=0)
    act = policy.act(obs)
    for a, action in act.items():
        assert action.shape == () and np.issubdtype(action.dtype, np.integer)
        assert env.action_space(a).contains(action)
    assert len(mpe2_episode(policy, env, seed=0)) == 25


def test_observation_dict_errors_name_the_agent_and_the_shape(notebook):
    where, runs = notebook
    policy = mira_marl.load_policy(where / runs["first"].run_dir)
    obs, _ = simple_spread_v3.parallel_env().reset(seed=0)
    cases = [
        ({k: v for k, v in obs.items() if k != "agent_2"}, "no observation of agent(s) ['agent_2']"),
        ({**obs, "adversary_0": obs["agent_0"]}, "holds agent(s) ['adversary_0'] this policy does not act for"),
        ({**obs, "agent_1": obs["agent_1"][:-1]}, "obs['agent_1'] has shape (17,); this policy takes (18,)"),
        ({**obs, "agent_1": np.stack([obs["agent_1"]] * 2)}, "mix single observations and batches"),
        ({**obs, "agent_0": np.full(18, np.nan)}, "obs['agent_0'] holds NaN or inf"),
        ({**obs, "agent_0": "far away"}, "obs['agent_0'] must be a numeric array"),
        (list(obs.values()), "obs must be a dict of agent name -> observation array"),
    ]  # fmt: skip
    for bad, message in cases:
        with pytest.raises(ValueError) as exc:
            policy.act(bad)
        assert message in str(exc.value) and "\n" not in str(exc.value), message


def test_a_run_on_a_factory_loads_only_when_trusted(notebook):
    where, runs = notebook
    run_dir = where / runs["mpe2"].run_dir
    with pytest.raises(ValueError, match=r"trust_env=\['mpe2.simple_spread_v3:parallel_env'\]"):
        mira_marl.load_policy(run_dir)
    policy = mira_marl.load_policy(run_dir, trust_env=[FACTORY])
    env = simple_spread_v3.parallel_env(continuous_actions=True)
    assert same_actions(
        mpe2_episode(policy, env, 2), mpe2_episode(runs["mpe2"].load_policy(), env, 2)
    )


def test_a_stateful_policy_remembers_until_reset(notebook):
    _, runs = notebook
    policy = runs["mira"].load_policy()
    assert policy.stateful
    obs, _ = simple_spread_v3.parallel_env().reset(seed=0)
    first = policy.act(obs)
    second = policy.act(obs)  # the same observation, now with a step of history
    assert not np.array_equal(first["agent_0"], second["agent_0"])
    policy.reset()
    assert np.array_equal(policy.act(obs)["agent_0"], first["agent_0"])
    with pytest.raises(ValueError, match="call reset\\(\\) before acting on another batch size"):
        policy.act({a: np.stack([o, o]) for a, o in obs.items()})


# ---------------------------------------------------------------------------- export
def all_keys(obj) -> set[str]:
    if isinstance(obj, dict):
        return {str(k) for k in obj} | set().union(*(all_keys(v) for v in obj.values()))
    if isinstance(obj, list | tuple):
        return set().union(*(all_keys(v) for v in obj)) if obj else set()
    return set()


@pytest.mark.parametrize("run", ["first", "mira"])
def test_export_loads_with_weights_only_and_acts_the_same(notebook, run, tmp_path, capsys):
    where, runs = notebook
    run_dir = where / runs[run].run_dir
    out = tmp_path / "policy.pt"
    main(["export", str(run_dir), str(out)])
    assert f"wrote {out}" in capsys.readouterr().out
    data = torch.load(out, weights_only=True)  # plain torch, no mira-marl reader
    assert data["format"] == "mira-marl-policy" and data["version"] == 1
    assert data["algo"] == runs[run].algo and data["agents"] == ["agent_0", "agent_1", "agent_2"]
    space = data["spaces"]["agent_0"]
    assert space["obs_shape"] == (18,) and space["action_kind"] == "box"
    assert space["action_low"] == (0.0,) * 5 and space["action_high"] == (1.0,) * 5
    assert data["config"]["run_dir"] is None and data["source"]["episodes"] == 16
    keys = all_keys(data)
    assert not keys & {"optimizers", "buffer", "replay", "act", "z_stats"}
    exported = mira_marl.load_exported(out)
    loaded = mira_marl.load_policy(run_dir)
    assert exported.stateful == loaded.stateful == (run == "mira")
    env = simple_spread_v3.parallel_env(continuous_actions=True)
    for seed in (3, 4):
        assert same_actions(mpe2_episode(exported, env, seed), mpe2_episode(loaded, env, seed))


def test_a_team_per_algorithm_run_exports_every_team(notebook, tmp_path):
    from mira_marl.envs import make_parallel_env

    where, runs = notebook
    run_dir = where / runs["teams"].run_dir
    loaded = mira_marl.load_policy(run_dir)
    exported = mira_marl.load_exported(mira_marl.export_policy(run_dir, tmp_path / "t.pt"))
    assert loaded.agents == exported.agents and len(loaded.agents) == 4  # the prey learns too
    env = make_parallel_env("predator_prey", prey_policy=None)  # PettingZoo, as mpe2's
    assert same_actions(mpe2_episode(exported, env, 5), mpe2_episode(loaded, env, 5))
    data = torch.load(tmp_path / "t.pt", weights_only=True)
    assert len(data["weights"]["members"]) == len(data["weights"]["teams"]) == 2


def test_export_of_a_factory_run_needs_trust_env(notebook, tmp_path, capsys):
    where, runs = notebook
    run_dir = str(where / runs["mpe2"].run_dir)
    with pytest.raises(SystemExit) as exc:
        main(["export", run_dir, str(tmp_path / "p.pt")])
    assert exc.value.code == 2 and f"--trust-env {FACTORY}" in capsys.readouterr().err
    main(["export", run_dir, str(tmp_path / "p.pt"), "--trust-env", FACTORY])
    # The exported file names the factory but never builds it.
    policy = mira_marl.load_exported(tmp_path / "p.pt")
    assert policy.config.env == FACTORY and policy.source["env"] == FACTORY


def test_load_exported_refuses_what_is_not_an_export(notebook, tmp_path):
    where, runs = notebook
    checkpoint = sorted((where / runs["first"].run_dir / "checkpoints").glob("ckpt_*.pt"))[-1]
    with pytest.raises(ValueError, match="cannot be loaded with weights_only=True"):
        mira_marl.load_exported(checkpoint)  # a checkpoint's own header
    torch.save({"module": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not an exported mira-marl policy"):
        mira_marl.load_exported(tmp_path / "other.pt")
    mira_marl.export_policy(where / runs["first"].run_dir, tmp_path / "p.pt")
    data = torch.load(tmp_path / "p.pt", weights_only=True)
    torch.save({**data, "version": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="format version 99"):
        mira_marl.load_exported(tmp_path / "future.pt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        mira_marl.load_exported(tmp_path / "missing.pt")
    assert Path(tmp_path / "p.pt").stat().st_size < 2_000_000
