"""Non-stationary opponents: prey types, hidden-type mixtures, switches, and the hidden type
kept out of what the learners see but stored for analysis."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.mira import MIRA
from mira_marl.analysis.diagnostics import probe_targets
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.core.nn import PARAMS_MARKER
from mira_marl.envs import make_parallel_env, make_vec_env
from mira_marl.envs.scenarios.predator_prey import DEFAULT_PREY_POOL
from mira_marl.envs.scripted import CIRCLE_RADIUS, SHY_RADIUS, direction_to_action
from mira_marl.training import io
from mira_marl.training.runner import Runner, fill_random
from tests.test_mira import SMALL_SAC, small_mira, tiny

PREY = 3  # index of the prey in the default predator_prey (three predators first)


def idle(env) -> torch.Tensor:
    """Predators that do nothing (continuous no-op)."""
    return torch.zeros(env.num_envs, env.num_agents, env.action_dim)


def place_far(env, prey_offset: tuple[float, float]) -> None:
    """Predators parked in a far corner; the prey at ``prey_offset`` from landmark 0."""
    pos = env.pos.clone()
    pos[:, :3] = torch.tensor([[-0.9, -0.9], [-0.9, -0.75], [-0.75, -0.9]])
    pos[:, 4] = torch.tensor([0.3, 0.3])  # the one obstacle
    pos[:, PREY] = pos[:, 4] + torch.tensor(prey_offset)
    env.set_world(pos, torch.zeros_like(pos))


@pytest.mark.parametrize("continuous", [True, False])
def test_circle_orbits_its_landmark_counter_clockwise(continuous: bool) -> None:
    env = make_vec_env(
        "predator_prey",
        4,
        seed=0,
        num_obstacles=1,
        prey_policy="circle",
        continuous_actions=continuous,
    )
    place_far(env, (CIRCLE_RADIUS, 0.0))
    angle, turned, radii = 0.0, 0.0, []
    for _ in range(24):
        if not continuous:
            env.step(torch.zeros(4, 3, dtype=torch.long))
        else:
            env.step(idle(env))
        rel = env.pos[0, PREY] - env.pos[0, 4]
        new = math.atan2(float(rel[1]), float(rel[0]))
        turned += (new - angle + math.pi) % (2 * math.pi) - math.pi
        angle = new
        radii.append(float(rel.norm()))
    assert turned > 2.0  # counter-clockwise, a third of a turn or more in 24 steps
    assert min(radii) > 0.3 and max(radii) < 0.55  # on the orbit


@pytest.mark.parametrize("continuous", [True, False])
def test_shy_prey_flees_only_the_predator_it_fears(continuous: bool) -> None:
    """``shy_1`` stays put while predators 0 and 2 sit next to it, and runs from predator 1
    (and from it alone) once predator 1 is inside ``SHY_RADIUS``."""
    env = make_vec_env(
        "predator_prey",
        2,
        seed=0,
        num_obstacles=0,
        prey_policy="shy_1",
        continuous_actions=continuous,
    )
    noop = torch.zeros(2, 3, dtype=torch.long) if not continuous else idle(env)

    def place(feared_at: tuple[float, float]) -> None:
        pos = env.pos.clone()
        pos[:, PREY] = torch.tensor([0.0, 0.0])
        pos[:, 0] = torch.tensor([0.0, 0.2])  # a predator it does not fear, close by
        pos[:, 2] = torch.tensor([0.0, -0.2])
        pos[:, 1] = torch.tensor(feared_at)
        env.set_world(pos, torch.zeros_like(pos))

    place((SHY_RADIUS + 0.2, 0.0))  # the feared one outside the radius: no move
    for _ in range(3):
        env.step(noop)
    assert float(env.pos[0, PREY].norm()) < 1e-6
    place((SHY_RADIUS - 0.1, 0.0))  # inside: away from predator 1, along -x
    for _ in range(3):
        env.step(noop)
    moved = env.pos[0, PREY]
    assert float(moved[0]) < -0.05 and abs(float(moved[1])) < 1e-6


def test_landmark_heads_for_the_nearest_obstacle() -> None:
    env = make_vec_env("predator_prey", 2, seed=0, num_obstacles=1, prey_policy="landmark")
    place_far(env, (0.0, 0.8))
    start = float((env.pos[0, PREY] - env.pos[0, 4]).norm())
    for _ in range(20):
        env.step(idle(env))
    end = float((env.pos[0, PREY] - env.pos[0, 4]).norm())
    assert start > 0.7 and end < 0.2 + 0.05 + 0.05  # pressed against the obstacle


def test_mixture_agents_act_as_their_hidden_type() -> None:
    """Each env's prey moves exactly as a pure env of its drawn type would."""
    e = 32
    mix = make_vec_env(
        "predator_prey",
        e,
        seed=3,
        num_obstacles=1,
        prey_policy="mixture",
        prey_pool="still,landmark",
    )
    pure = {
        t: make_vec_env("predator_prey", e, seed=3, num_obstacles=1, prey_policy=t)
        for t in ("still", "landmark")
    }
    place_far(mix, (0.0, 0.8))
    for env in pure.values():
        place_far(env, (0.0, 0.8))
    kind = mix.hidden_type[:, 0].clone()
    assert 0 < int(kind.sum()) < e  # both types drawn
    for _ in range(5):
        out = mix.step(idle(mix))
        assert torch.equal(out.info["prey_type"][:, 0], kind)
        for env in pure.values():
            env.step(idle(env))
    for index, name in enumerate(("still", "landmark")):
        rows = kind == index
        assert torch.allclose(mix.pos[rows, PREY], pure[name].pos[rows, PREY])
    assert torch.all(mix.vel[kind == 0, PREY] == 0)


def test_types_hold_for_an_episode_and_are_redrawn_at_its_start() -> None:
    env = make_vec_env("predator_prey", 16, seed=0, prey_policy="mixture", max_cycles=5)
    types = []
    for _ in range(40):
        types.append(env.step(idle(env)).info["prey_type"][:, 0].clone())
    types = torch.stack(types).view(8, 5, 16)  # [episode, step, env]
    assert torch.all(types == types[:, :1])  # constant within an episode
    assert bool((types[1:, 0] != types[:-1, 0]).any())  # redrawn at some episode starts
    assert len(set(types.flatten().tolist())) == len(DEFAULT_PREY_POOL)


def test_switch_changes_the_type_exactly_every_k_steps() -> None:
    k = 4
    env = make_vec_env(
        "predator_prey", 16, seed=0, prey_policy="mixture", prey_switch=k, max_cycles=25
    )
    types = torch.stack([env.step(idle(env)).info["prey_type"][:, 0].clone() for _ in range(25)])
    for t in range(1, 25):
        changed = types[t] != types[t - 1]
        if t % k == 0:
            assert bool(changed.all()), t  # every switch is a change of type
        else:
            assert not bool(changed.any()), t


def test_mixture_seeding_and_per_env_independence() -> None:
    def types(seed: int, num_envs: int = 64) -> torch.Tensor:
        env = make_vec_env(
            "predator_prey", num_envs, seed=seed, prey_policy="mixture", max_cycles=3
        )
        return torch.stack([env.step(idle(env)).info["prey_type"][:, 0] for _ in range(9)])

    assert torch.equal(types(1), types(1))
    assert not torch.equal(types(1), types(2))
    first = types(1)[0]
    assert len(set(first.tolist())) == len(DEFAULT_PREY_POOL)  # envs draw independently
    counts = torch.bincount(types(5, 2000)[0], minlength=5).float()
    assert bool((counts > 300).all()) and bool((counts < 500).all())  # about uniform (400 each)


def test_hidden_type_never_reaches_observations_or_state() -> None:
    env = make_vec_env("predator_prey", 2, seed=0, prey_policy="mixture", prey_pool="flee,circle")
    plain = make_vec_env("predator_prey", 2, seed=0)
    assert env.obs_dims == plain.obs_dims and env.state_dim == plain.state_dim
    pos = env.pos[:1].expand(2, -1, -1).clone()
    env.set_world(pos, torch.zeros_like(pos))
    env.hidden_type = torch.tensor([[0], [1]])
    obs, state = env._observe()
    assert torch.equal(obs[0], obs[1]) and torch.equal(state[0], state[1])
    # The learners' spec names the pool, but no input width changes with it.
    spec = EnvSpec.from_env(env)
    assert spec.hidden_pools == {"prey_type": ("flee", "circle")}
    assert (spec.obs_dim, spec.state_dim) == (plain.obs_dim, plain.state_dim)


def test_state_round_trip_keeps_the_hidden_type() -> None:
    env = make_vec_env("predator_prey", 8, seed=0, prey_policy="mixture", prey_switch=3)
    for _ in range(4):
        env.step(idle(env))
    saved = env.get_state()
    a = [env.step(idle(env)).info["prey_type"].clone() for _ in range(10)]
    env.set_state(saved)
    b = [env.step(idle(env)).info["prey_type"].clone() for _ in range(10)]
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_replay_stores_the_hidden_type_and_probe_targets_use_it() -> None:
    env = make_vec_env("predator_prey", 8, seed=0, prey_policy="mixture", max_cycles=10)
    spec = EnvSpec.from_env(env)
    algo = MIRA(spec, SMALL_SAC, small_mira(encoder_input="history"))
    buf = ReplayBuffer.for_env(env, 8 * 30, extra=algo.replay_extras())
    assert "prey_type" in buf.extra
    obs, state = env.reset(seed=1)
    seen = []
    for _ in range(30):
        action = algo.act(obs, state)
        out = env.step(action)
        seen.append(out.info["prey_type"].clone())
        buf.add_step(obs, state, action, out, algo.act_extras())
        obs, state = out.obs, out.state
    assert torch.equal(buf.extra["prey_type"][:30], torch.stack(seen))
    back = algo.window_back
    w = buf.sample_windows(64, back + 4, pad=True, back=back)
    y = probe_targets(algo, w, back)["prey_type"]  # [N, B, P] one-hot
    assert y.shape == (3, 64, len(DEFAULT_PREY_POOL))
    assert torch.equal(y[0].argmax(-1), w.extra["prey_type"][:, back, 0])


def test_runs_on_a_mixture_log_the_probe_of_the_hidden_type(tmp_path) -> None:
    cfg = tiny(tmp_path / "r")
    cfg.env_option = ["prey_policy=mixture", "prey_switch=5"]
    cfg.mira = small_mira(
        diagnostics_every=5, probe_every=40, probe_samples=256, encoder_input="history"
    )
    summary = Runner(cfg).run()
    rows = io.read_csv(tmp_path / "r" / "metrics.csv")
    gains = [r.get("z/probe_gain/prey_type", np.nan) for r in rows]
    assert any(np.isfinite(g) for g in gains)
    # Per run and target, with the permutation null beside it.
    assert "prey_type" in summary["z_probe_gain_targets"]
    assert "prey_type" in summary["z_probe_capacity_targets"]


def test_pettingzoo_infos_carry_the_hidden_type() -> None:
    env = make_parallel_env("predator_prey", seed=0, prey_policy="mixture", prey_pool="still,flee")
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert set(infos) == set(env.possible_agents)
    assert all(info["prey_type"][0] in (0, 1) for info in infos.values())


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"prey_pool": "flee"}, "need prey_policy='mixture'"),
        ({"prey_switch": 3}, "need prey_policy='mixture'"),
        ({"prey_policy": "mixture", "prey_pool": "flee,dance"}, "'prey_pool' must name"),
        ({"prey_policy": "mixture", "prey_pool": "flee,flee"}, "names a type twice"),
        ({"prey_policy": "mixture", "prey_switch": -1}, "'prey_switch' must be an integer >= 0"),
        ({"prey_policy": "mixture", "prey_pool": "flee", "prey_switch": 2}, "at least two types"),
        ({"scripted": {"agent_0": "mixture"}}, "needs a scenario that defines the pool"),
    ],
)
def test_bad_mixture_options(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        make_vec_env("predator_prey", 2, **kwargs)


# ---------------------------------------------------------- evaluation against other prey


@pytest.fixture(scope="module")
def trained_runs(tmp_path_factory) -> list:
    """Two tiny MASAC runs (seeds 0 and 1) on predator_prey with a random prey."""
    root = tmp_path_factory.mktemp("teams")
    runs = []
    for seed in (0, 1):
        cfg = tiny(root / f"s{seed}", algo="masac", episodes=16)
        cfg.seed = seed
        Runner(cfg).run()
        runs.append(root / f"s{seed}")
    return runs


def test_eval_overrides_the_prey_and_refuses_shape_changes(trained_runs) -> None:
    from mira_marl.training.evaluation import (
        eval_envs,
        evaluate_run,
        load_run_config,
        prey_overrides,
    )

    run = trained_runs[0]
    cfg = load_run_config(run)
    assert eval_envs(cfg, 2, 0, prey_overrides("flee")).scripted == {"agent_0": "flee"}
    mix = eval_envs(cfg, 2, 0, {"prey_policy": "mixture", "prey_switch": 4})
    assert mix.hidden_pools() == {"prey_type": DEFAULT_PREY_POOL}
    res = evaluate_run(run, episodes=8, env_options={"prey_policy": "flee"})
    assert res["env_options"] == {"prey_policy": "flee"} and len(res["returns"]) == 8
    with pytest.raises(ValueError, match="change the learners' agents"):
        evaluate_run(run, episodes=4, env_options={"num_predators": 4})
    with pytest.raises(ValueError, match="change the learners' obs_dims"):
        evaluate_run(run, episodes=4, env_options={"num_obstacles": 3})


def test_crossplay_matrix_marks_seen_types_and_pools_seeds(trained_runs, tmp_path) -> None:
    from mira_marl.analysis import crossplay as cp

    teams = cp.parse_teams(
        [f"masac={trained_runs[0]}", f"masac={trained_runs[1]}", str(trained_runs[0])]
    )
    assert [(label, len(runs)) for label, runs in teams] == [("masac", 3)]
    teams = [("two", trained_runs), ("one", trained_runs[:1])]
    result = cp.crossplay(teams, ["random", "still"], episodes=6)
    rows = {(r["team"], r["prey"]): r for r in result["rows"]}
    assert (
        rows[("two", "random")]["seen_in_training"]
        and not rows[("two", "still")]["seen_in_training"]
    )
    assert (
        rows[("two", "still")]["ci_over"] == "seeds"
        and rows[("one", "still")]["ci_over"] == "episodes"
    )
    # One run's cell equals its own evaluation against that prey.
    from mira_marl.training.evaluation import evaluate_run

    direct = evaluate_run(trained_runs[0], episodes=6, env_options={"prey_policy": "still"})
    assert rows[("one", "still")]["mean"] == pytest.approx(direct["mean"], rel=1e-5)
    md = cp.write_crossplay(result, tmp_path / "x")
    assert (
        "| two (2 runs) |" in md.read_text() and (tmp_path / "x" / "crossplay.png").stat().st_size
    )
    with pytest.raises(ValueError, match="prey types must be one or more of"):
        cp.crossplay(teams, ["dance"], episodes=4)


def test_adaptation_curves_and_recovery(trained_runs, tmp_path) -> None:
    from mira_marl.analysis import crossplay as cp

    res = cp.adaptation([("masac", trained_runs)], ["still", "flee"], 5, episodes=8)
    team = res["teams"][0]
    assert len(team["curve"]) == 5 == len(team["reference"]) and team["ci_over"] == "seeds"
    assert 0 <= team["recovery_steps"] <= 5 and math.isfinite(team["deficit"])
    md = cp.write_adaptation(res, tmp_path / "a")
    assert "deficit" in md.read_text() and (tmp_path / "a" / "adaptation.png").exists()
    with pytest.raises(ValueError, match="use switch <= 12"):
        cp.adaptation([("masac", trained_runs)], ["still", "flee"], 13, episodes=4)
    with pytest.raises(ValueError, match="two or more distinct prey types"):
        cp.adaptation([("masac", trained_runs)], ["still"], 5, episodes=4)


def test_recovery_steps() -> None:
    from mira_marl.analysis.crossplay import recovery_steps

    ref = np.zeros(6)
    assert recovery_steps(np.array([-3.0, -2, -1, 0, 0, 0]), ref) == 3
    assert recovery_steps(np.zeros(6), ref) == 0
    assert recovery_steps(np.array([0.0, 0, 0, 0, 0, -9]), ref) == 6  # falls behind at the end


def test_crossplay_needs_a_prey(tmp_path) -> None:
    from mira_marl.analysis import crossplay as cp

    cfg = tiny(tmp_path / "nav", algo="masac", episodes=8)
    cfg.env = "cooperative_navigation"
    Runner(cfg).run()
    with pytest.raises(ValueError, match="has no prey"):
        cp.crossplay([("nav", [tmp_path / "nav"])], ["random"], episodes=4)


def test_cli_eval_and_crossplay_against_other_prey(trained_runs, tmp_path, capsys) -> None:
    from mira_marl.cli import main

    main(["eval", str(trained_runs[0]), "--episodes", "4", "--env-option", "prey_policy=circle"])
    assert "with {'prey_policy': 'circle'}" in capsys.readouterr().out
    out = tmp_path / "cp"
    args = ["crossplay", f"m={trained_runs[0]}", f"m={trained_runs[1]}"]
    main(
        [
            *args,
            "--prey-types",
            "random",
            "flee",
            "--episodes",
            "4",
            "--switch",
            "5",
            "--out",
            str(out),
        ]
    )
    assert {"crossplay.md", "crossplay.png", "adaptation.md", "adaptation.png"} <= {
        p.name for p in out.iterdir()
    }
    with pytest.raises(SystemExit):
        main(["eval", str(trained_runs[0]), "--env-option", "num_predators=5"])
    assert "change the learners' agents" in capsys.readouterr().err


# ------------------------------------------------------- cooperative navigation teammate


def test_follow_heads_for_the_nearest_other_agent() -> None:
    env = make_vec_env("cooperative_navigation", 8, seed=0, teammate_policy="follow")
    assert env.agents == ["agent_0", "agent_1"] and env.scripted == {"agent_2": "follow"}

    def gap() -> torch.Tensor:
        d = (env.pos[:, 2:3] - env.pos[:, :2]).norm(dim=-1)  # [E, 2]
        return d.min(-1).values

    start = gap()
    for _ in range(6):
        env.step(torch.zeros(8, 2, 5))  # the learners stay put
    assert bool((gap() < start).all() | (gap() < 0.35).all())


def test_navigation_teammate_mixture_reports_its_hidden_type() -> None:
    env = make_vec_env(
        "cooperative_navigation", 16, seed=0, teammate_policy="mixture", teammate_switch=5
    )
    plain = make_vec_env("cooperative_navigation", 16, seed=0, num_agents=3)
    assert env.hidden_pools() == {"teammate_type": ("landmark", "still", "follow", "random")}
    assert env.obs_dims == plain.obs_dims[:2] and env.state_dim == plain.state_dim  # all agents
    out = env.step(torch.zeros(16, 2, 5))
    assert out.info["teammate_type"].shape == (16, 1)
    spec = EnvSpec.from_env(env)
    assert spec.num_agents == 2 and "teammate_type" in spec.hidden_pools
    # Default navigation is unchanged: every agent learns and no info is reported.
    assert plain.agents == ["agent_0", "agent_1", "agent_2"] and plain.info_spec() == {}
    with pytest.raises(ValueError, match="needs num_agents >= 2"):
        make_vec_env("cooperative_navigation", 2, num_agents=1, teammate_policy="still")


# ------------------------------------------------------------------------- learning prey


def test_learning_prey_logs_both_teams_and_resumes(tmp_path) -> None:
    def cfg(d, episodes):
        c = tiny(d, algo="masac", episodes=episodes)
        c.env_option = ["prey_policy=None"]
        return c

    summary = Runner(cfg(tmp_path / "full", 48)).run()
    assert set(summary["teams"]) == {"predators", "prey"}
    rows = io.read_csv(tmp_path / "full" / "episodes.csv")
    assert len(rows) == 48
    for r in rows:
        assert r["return"] == pytest.approx(r["return/predators"] + r["return/prey"], abs=1e-3)
    # Every capture pays the three predators +10 each and costs the prey -10.
    assert any(r["return/predators"] > 0 for r in rows) and all(r["return/prey"] <= 0 for r in rows)
    metrics = io.read_csv(tmp_path / "full" / "metrics.csv")
    assert all(np.isfinite(m["train_return/prey"]) for m in metrics)
    # A run stopped at 32 episodes and resumed ends exactly where the uninterrupted one does.
    Runner(cfg(tmp_path / "part", 32)).run()
    resumed = Runner(cfg(tmp_path / "part", 48), resume=True)
    resumed.run()
    again = io.read_csv(tmp_path / "part" / "episodes.csv")
    assert [r["return/prey"] for r in again] == [r["return/prey"] for r in rows]
    assert [r["return/predators"] for r in again] == [r["return/predators"] for r in rows]


def test_teams_hand_back_one_parameter_check_only_when_every_member_made_one(tmp_path) -> None:
    """A member's ``params_marker`` covers its own parameters: the team's update combines
    them (NaN if any member's is) and drops them where a member made none, so that the
    loop then checks every parameter itself."""
    cfg = tiny(tmp_path / "t", algo="masac", episodes=8)
    cfg.env_option = ["prey_policy=None"]
    cfg.team_algo = ["prey=masac"]
    runner = Runner(cfg)
    teams = runner.algo
    fill_random(runner.env, runner.buffer, 20)
    batch = runner.buffer.sample(teams.batch_size)
    predators, prey = teams.algos
    real = {a: a.update for a in (predators, prey)}

    def marking(algo, value):
        def update(b, w=None):
            return {**real[algo](b), PARAMS_MARKER: torch.tensor(value)}

        return update

    predators.update = marking(predators, 0.0)
    prey.update = marking(prey, math.nan)
    out = teams.update(batch)
    assert torch.isnan(out[PARAMS_MARKER]) and "prey/" + PARAMS_MARKER not in out
    prey.update = marking(prey, 0.0)
    assert float(teams.update(batch)[PARAMS_MARKER]) == 0.0
    prey.update = real[prey]  # one member without a check: no marker for the team
    out = teams.update(batch)
    assert PARAMS_MARKER not in out and "prey/" + PARAMS_MARKER not in out
    assert "losses/critic" in out and "prey/losses/critic" in out


def test_single_team_runs_keep_the_plain_tables(tmp_path) -> None:
    Runner(tiny(tmp_path / "r", algo="masac", episodes=16)).run()
    row = io.read_csv(tmp_path / "r" / "episodes.csv")[0]
    assert set(row) == {"episode", "env_steps", "return"}


# ----------------------------------------------------------- teams with their own algorithm
def _teams_cfg(d, episodes: int, encoder_input: str = "history"):
    c = tiny(d, algo="mira", episodes=episodes)
    c.mira.encoder_input, c.mira.probe_every, c.mira.probe_samples = encoder_input, 10, 256
    c.env_option = ["prey_policy=None"]
    c.team_algo = ["prey=masac"]
    c.team_set = ["prey:masac.lr_actor=0.002", "prey:masac.hidden=[16]"]
    return c


def test_a_prey_with_its_own_algorithm_and_settings_trains_and_resumes(tmp_path) -> None:
    from mira_marl.algos.masac import MASAC
    from mira_marl.algos.teams import Teams

    runner = Runner(_teams_cfg(tmp_path / "full", 48))
    algo = runner.algo
    assert isinstance(algo, Teams) and algo.team_names == ["predators", "prey"]
    predators, prey = algo.members
    assert isinstance(predators, MIRA) and type(prey) is MASAC
    assert predators.spec.agents == ("adversary_0", "adversary_1", "adversary_2")
    assert prey.spec.agents == ("agent_0",) and prey.spec.state_dim == runner.spec.state_dim
    assert prey.cfg.lr_actor == 0.002 and prey.cfg.hidden == (16,)
    assert predators.cfg.lr_actor == SMALL_SAC.lr_actor  # the other team keeps the run's
    summary = runner.run()
    assert summary["teams"]["predators"]["algo"] == "mira"
    assert summary["teams"]["prey"]["algo"] == "masac"
    assert math.isfinite(summary["teams"]["prey"]["final_eval_return"])
    rows = io.read_csv(tmp_path / "full" / "metrics.csv")
    last = rows[-1]
    # The first team's keys are the plain ones; the prey's carry its name.
    assert {"losses/critic", "losses/kl", "prey/losses/critic", "prey/losses/actor"} <= set(last)
    assert "prey/losses/kl" not in last and any(k.startswith("z/probe_gain") for k in last)
    assert {"eval_return/predators", "eval_return/prey"} <= set(last)
    assert last["eval_return"] == pytest.approx(
        last["eval_return/predators"] + last["eval_return/prey"], abs=1e-3
    )
    # Stopped at 32 and resumed: both sides continue exactly.
    Runner(_teams_cfg(tmp_path / "part", 32)).run()
    Runner(_teams_cfg(tmp_path / "part", 48), resume=True).run()
    again = io.read_csv(tmp_path / "part" / "metrics.csv")
    for key in ("train_return/prey", "prey/losses/critic", "losses/critic", "eval_return/prey"):
        assert [r[key] for r in again] == [r[key] for r in rows], key


@pytest.mark.parametrize(
    ("team_algo", "team_set", "options", "message"),
    [
        (["cats=masac"], [], ["prey_policy=None"], r"team\(s\) \['predators', 'prey'\]"),
        (["prey=masac"], [], [], r"learners .* form the team\(s\) \['predators'\]"),
        (["prey=coma"], [], ["prey_policy=None"], "must all learn off-policy; coma"),
        (["prey=nope"], [], ["prey_policy=None"], "must be TEAM=ALGO"),
        (["prey=masac"], ["prey:masac.nope=1"], ["prey_policy=None"], "no setting 'masac.nope'"),
        (["prey=masac"], ["prey:masac.lr_actor=fast"], ["prey_policy=None"], "must be float"),
        (["prey=masac"], ["prey-masac.lr_actor=1"], ["prey_policy=None"], "TEAM:group.field"),
        ([], ["prey:masac.lr_actor=0.1"], ["prey_policy=None"], "has no team_algo"),
        (["prey=vdn"], [], ["prey_policy=None"], "share no action kind"),
    ],
)
def test_bad_team_settings_are_one_line_errors(tmp_path, team_algo, team_set, options, message):
    from mira_marl.training.config import TrainConfig

    cfg = TrainConfig(
        algo="masac", team_algo=team_algo, team_set=team_set, env_option=options,
        run_dir=tmp_path / "r",
    )  # fmt: skip
    with pytest.raises(ValueError, match=message):
        cfg.validate()
        Runner(cfg)


def test_pool_check_tells_a_pool_that_rewards_the_type_from_one_that_does_not(tmp_path) -> None:
    """``scripts/research/prey_pool_check.py``: against the shy pool the best scripted play
    depends on the type (hold back the feared predator), so knowing it is worth a lot;
    against still and random prey one play (rush) is best for both, so it is worth 0."""
    from tests.script_loader import load_script

    check = load_script("research/prey_pool_check")
    out = tmp_path / "shy.json"
    shy = check.main(["--pool", "shy_0,shy_1,shy_2", "--envs", "300", "--out", str(out)])
    assert shy["informed"]["plays"] == {f"shy_{k}": f"hold_{k}" for k in range(3)}
    assert shy["gap"] > 50
    assert json.loads(out.read_text())["gap"] == shy["gap"]
    plain = check.main(["--pool", "still,random", "--envs", "300"])
    assert plain["blind"]["play"] == "rush" and plain["gap"] == 0.0


def test_random_reference_per_prey_type(tmp_path) -> None:
    """``scripts/random_reference.py --prey-types``: one setting per type, each measured
    with that prey alone (a flee prey is touched less than a still one); an unknown type
    is refused before any work."""
    from tests.script_loader import load_script

    ref = load_script("random_reference")
    out = ref.main(
        ["--envs", "predator_prey", "--prey-types", "still", "flee", "--episodes", "300",
         "--out", str(tmp_path)]
    )  # fmt: skip
    got = out["settings"]
    assert got["predator_prey-prey-still"]["settings"]["env_option"] == ["prey_policy=still"]
    assert got["predator_prey-prey-flee"]["mean"] < got["predator_prey-prey-still"]["mean"]
    assert (tmp_path / "episodes-predator_prey-prey-flee.csv").exists()
    with pytest.raises(SystemExit):
        ref.main(["--prey-types", "sleepy", "--out", str(tmp_path / "no")])
    assert not (tmp_path / "no").exists()


def test_random_predators_against_a_trained_prey_play_that_prey(tmp_path, monkeypatch) -> None:
    """``random_reference.py --against-prey RUN``: random predators against the run's own
    trained prey. The prey's rows come from the run's policy: made to stand still it is
    touched as often as the scripted still prey is (random predators alike), made to run
    off it is touched less."""
    from mira_marl.analysis import team_crossplay as tc
    from mira_marl.training.config import TrainConfig
    from mira_marl.training.evaluation import random_returns
    from tests.script_loader import load_script

    run = tmp_path / "learning"
    c = tiny(run, algo="masac", episodes=16)
    c.env_option = ["prey_policy=None"]
    Runner(c).run()
    ref = load_script("random_reference")
    out = ref.main(["--envs", "predator_prey", "--against-prey", str(run), "--episodes", "64",
                    "--out", str(tmp_path / "ref")])  # fmt: skip
    got = out["settings"]
    assert got["against-prey-learning"]["n"] == 64 and got["against-prey"]["runs"] == 1
    assert got["against-prey-learning"]["checkpoint"].startswith("ckpt_")
    assert (tmp_path / "ref" / "episodes-against-prey-learning.csv").exists()
    # Each run's part is stored in the run: a copy without checkpoints (a kept run) gives
    # the same reference; asked at other settings it has none to give, and says so.
    from mira_marl.experiments.keep import RUN_AGAINST_PREY

    kept = tmp_path / "kept" / "learning"
    kept.mkdir(parents=True)
    for f in run.iterdir():
        if f.is_file():
            shutil.copy(f, kept / f.name)
    assert (kept / RUN_AGAINST_PREY).exists() and not list(kept.rglob("*.pt"))
    again = ref.main(["--envs", "predator_prey", "--against-prey", str(kept), "--episodes", "64",
                      "--out", str(tmp_path / "ref2")])  # fmt: skip
    assert (
        again["settings"]["against-prey-learning"]["mean"] == got["against-prey-learning"]["mean"]
    )
    with pytest.raises(SystemExit) as exc:
        ref.main(["--envs", "predator_prey", "--against-prey", str(kept), "--episodes", "65",
                  "--out", str(tmp_path / "ref3")])  # fmt: skip
    assert exc.value.code == 2

    real_load = tc.load_policy

    def prey_acting(rule):
        class Ruled:  # the trained algorithm, its acts replaced by ``rule(obs)``
            def __init__(self, algo):
                self.algo = algo

            def act(self, obs, state, deterministic=True):
                return rule(obs)

            def __getattr__(self, name):
                return getattr(self.algo, name)

        def load(*args, **kwargs):
            cfg, algo, path = real_load(*args, **kwargs)
            return cfg, Ruled(algo), path

        return load

    rules = {
        "still": lambda obs: obs.new_zeros((*obs.shape[:2], 5)),
        # Full thrust at the first predator (the prey's observation holds its offset at
        # 8:10, after its velocity, position and the two landmarks' offsets).
        "chase": lambda obs: direction_to_action(obs[..., 8:10], True),
    }
    means = {}
    for name, rule in rules.items():
        monkeypatch.setattr(tc, "load_policy", prey_acting(rule))
        means[name] = tc.random_against_second_team([run], episodes=1000, seed=3)["mean"]
    scripted = random_returns(
        TrainConfig(env="predator_prey", algo="masac", env_option=["prey_policy=still"]), 1000, 3
    )
    se = float(scripted.std()) / 1000**0.5
    assert abs(means["still"] - float(scripted.mean())) < 4 * 2**0.5 * se
    assert means["chase"] > means["still"] + 10 * se
