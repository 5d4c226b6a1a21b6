"""A PettingZoo env given as MODULE:FACTORY end to end, on mpe2's own envs: it trains, is
interrupted mid-episode and resumes to the uninterrupted run (episodes.csv and weights
identical, without pickling the envs), renders a GIF, evaluates (also with --backend
mpe2), refuses crossplay of a one-team env in one line, and a competitive env
(simple_adversary_v3) is trained, evaluated and reported per team, and its runs play each
other's teams (team crossplay)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("mpe2")

from gymnasium import spaces
from mpe2 import simple_spread_v3, simple_tag_v3

from mira_marl.analysis.team_crossplay import TwoTeams
from mira_marl.cli import main
from mira_marl.core.errors import UserError
from mira_marl.envs.pettingzoo_adapters import PettingZooVecEnv, team_of
from mira_marl.experiments import sweep as sw
from mira_marl.training import io
from mira_marl.training.build import build_envs
from mira_marl.training.config import TrainConfig
from mira_marl.training.errors import RunInterrupted
from mira_marl.training.runner import Runner
from tests.signals import interrupt_at

from .pz_toy import Rendezvous

SPREAD = "mpe2.simple_spread_v3:parallel_env"
ADVERSARY = "mpe2.simple_adversary_v3:parallel_env"
TOY = "tests.pz_toy:parallel_env"
CYCLES = 10  # short episodes keep every run here to a few seconds


def pz_config(run: Path, env: str, algo: str = "masac", episodes: int = 32, **extra) -> TrainConfig:
    """A small run on a PettingZoo factory: 4 envs, 10-step episodes, 16-unit networks."""
    continuous = algo != "vdn"
    options = [f"max_cycles={CYCLES}", f"continuous_actions={continuous}"]
    if env == TOY:
        options = [f"length={CYCLES}", f"discrete={not continuous}"]
    settings = {
        "algo": algo, "env": env, "env_option": options, "schedule.episodes": episodes,
        "schedule.num_envs": 4, "schedule.max_cycles": CYCLES, "schedule.warmup_steps": 60,
        f"{algo}.hidden": [16], f"{algo}.batch_size": 32, "logging.progress": "off",
        "logging.log_every": 8, "logging.eval_every": 16, "logging.eval_episodes": 3,
        "logging.checkpoint_every": 8, "run_dir": str(run), **extra,
    }  # fmt: skip
    return TrainConfig.from_settings(settings)


def tables(run: Path) -> tuple[list[dict], str]:
    """metrics.csv without its timings, and episodes.csv as text."""
    rows = [
        {k: v for k, v in r.items() if not k.startswith("time/") and k not in ("wall_time", "env_steps_per_s")}
        for r in io.read_csv(run / "metrics.csv")
    ]  # fmt: skip
    return rows, (run / "episodes.csv").read_text()


def final_weights(run: Path) -> dict[str, torch.Tensor]:
    """Every tensor of the newest checkpoint's algorithm state, by dotted name."""
    out: dict[str, torch.Tensor] = {}

    def walk(value, name: str) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{name}.{k}")
        elif isinstance(value, torch.Tensor):
            out[name] = value

    walk(io.read_checkpoint(io.checkpoint_paths(run)[-1])["algo"], "algo")
    return out


def one_error_line(capsys) -> str:
    lines = [s for s in capsys.readouterr().err.strip().splitlines() if s.startswith("mira:")]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def spread_run(tmp_path_factory) -> Path:
    """A finished 32-episode MASAC run on mpe2's simple_spread_v3 (continuous actions)."""
    run = tmp_path_factory.mktemp("spread") / "run"
    Runner(pz_config(run, SPREAD)).run()
    return run


# ------------------------------------------------------------------- exact resume
@pytest.mark.parametrize(
    ("algo", "sig", "step"),
    [
        ("masac", signal.SIGINT, 4 * CYCLES + 3),  # after the evaluation at episode 16
        ("vdn", signal.SIGTERM, CYCLES + 6),  # Discrete actions, before any evaluation
    ],
)
def test_an_interrupted_mpe2_run_resumes_to_the_uninterrupted_run(
    tmp_path, capsys, algo, sig, step
) -> None:
    straight = tmp_path / "straight"
    Runner(pz_config(straight, SPREAD, algo)).run()

    cut = tmp_path / "cut"
    runner = Runner(pz_config(cut, SPREAD, algo))
    interrupt_at(runner, step, sig)  # mid-episode: the envs are 3 or 6 steps into theirs
    with pytest.raises(RunInterrupted, match=rf"stopped at episode {step // CYCLES * 4}"):
        runner.run()
    ck = io.read_checkpoint(io.checkpoint_paths(cut)[-1])
    assert ck["env"]["pickle"] is None  # plain data: each copy's episode and actions so far
    assert [len(a) for a in ck["env"]["actions"]] == [step % CYCLES] * 4
    capsys.readouterr()
    # The saved config names a factory: the resume builds it only with --trust-env.
    main(["train", "--resume", str(cut), "--trust-env", SPREAD])
    err = capsys.readouterr().err
    assert "mira: note" not in err, err  # nothing dropped, nothing to say

    assert tables(cut) == tables(straight)
    got, want = final_weights(cut), final_weights(straight)
    assert got.keys() == want.keys() and got
    for name in want:
        assert torch.equal(got[name], want[name]), name


def test_sigint_to_mira_train_on_mpe2_resumes_to_the_uninterrupted_run(tmp_path) -> None:
    """The whole command: ``mira train`` on mpe2 gets a SIGINT wherever it is (mid-episode
    as a rule), exits 130 with the resume command, and ``--resume`` finishes the same run."""
    import subprocess
    import sys
    import time

    args = [
        "--env", SPREAD, "--env_option", f"max_cycles={CYCLES}", "--env_option",
        "continuous_actions=True", "--schedule.max_cycles", str(CYCLES), "--schedule.episodes",
        "240", "--schedule.num_envs", "4", "--schedule.warmup_steps", "60", "--masac.hidden",
        "16", "--masac.batch_size", "32", "--logging.progress", "off", "--logging.eval_every",
        "80", "--logging.eval_episodes", "3", "--logging.log_every", "8",
        "--logging.checkpoint_every", "40",
    ]  # fmt: skip
    cut = tmp_path / "cut"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mira_marl.cli", "train", "--run-dir", str(cut), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
    )
    deadline = time.time() + 120
    while not (cut / "metrics.csv").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and f"mira train --resume {cut}" in err
    assert not (cut / "summary.json").exists()
    main(["train", "--resume", str(cut), "--trust-env", SPREAD])
    straight = tmp_path / "straight"
    main(["train", "--run-dir", str(straight), *args])
    assert tables(cut) == tables(straight)
    got, want = final_weights(cut), final_weights(straight)
    assert got.keys() == want.keys()
    assert all(torch.equal(got[k], want[k]) for k in want)


def test_a_fresh_env_replays_an_episode_from_its_seed_with_scripted_agents() -> None:
    """Mid-episode state into a new wrapper: the same observations, rewards, scripted
    actions and ends from there on, and the pickle opt-in stores nothing for mpe2's envs
    (EzPickle pickles only the constructor's arguments, not the episode)."""

    def make(pickle_state: bool = False) -> PettingZooVecEnv:
        return PettingZooVecEnv(
            lambda: simple_tag_v3.parallel_env(continuous_actions=True, max_cycles=8),
            3,
            seed=5,
            scripted={"agent_0": "random"},
            pickle_state=pickle_state,
        )

    gen = torch.Generator().manual_seed(0)
    acts = [torch.rand(3, 3, 5, generator=gen) for _ in range(20)]
    a = make(pickle_state=True)
    a.reset()
    for act in acts[:11]:  # one episode done, three steps into the next
        a.step(act)
    state = a.get_state()
    assert state["pickle"] is None
    b = make()
    b.set_state(state)
    torch.testing.assert_close(b.current()[0], a.current()[0], rtol=0, atol=0)
    for act in acts[11:]:
        x, y = a.step(act), b.step(act)
        for field in ("obs", "state", "reward", "terminated", "truncated", "final_obs"):
            assert torch.equal(getattr(x, field), getattr(y, field)), field
    assert b.fresh_restart is None
    # Episode k of copy e has a seed of its own, a function of (seed, e, k) alone.
    assert a.episode_seed(1, 0) == 6 and a.episode_seed(1, 2) == b.episode_seed(1, 2)
    assert len({a.episode_seed(e, k) for e in range(3) for k in range(4)}) == 12


class _Unseeded(Rendezvous):
    """The toy env with a reset that ignores its seed: not reproducible from it."""

    def reset(self, seed=None, options=None):
        return super().reset(seed=None, options=options)


def _unseeded(**kwargs) -> _Unseeded:
    return _Unseeded(**kwargs)


def test_an_env_that_does_not_replay_restarts_its_episodes_and_says_why() -> None:
    a = PettingZooVecEnv(_unseeded, 2, seed=0)
    a.reset()
    for _ in range(4):
        a.step(torch.zeros(2, 2, 1))
    b = PettingZooVecEnv(_unseeded, 2, seed=0)
    b.set_state(a.get_state())
    b.current()
    assert "not deterministic given its reset seed" in b.fresh_restart
    assert [len(x) for x in b.get_state()["actions"]] == [0, 0]  # new episodes begun
    with pytest.raises(ValueError, match="holds episode numbers for"):
        PettingZooVecEnv(_unseeded, 3, seed=0).set_state(a.get_state())
    with pytest.raises(ValueError, match="is not a PettingZoo env's"):
        b.set_state({"resets": 8, "pickle": None})
    with pytest.raises(ValueError, match="is not a PettingZoo env's"):
        b.set_state({"version": 99})


def test_final_frames_and_teams() -> None:
    env = PettingZooVecEnv(
        lambda: simple_spread_v3.parallel_env(max_cycles=2, render_mode="rgb_array"), 1, seed=0
    )
    env.reset()
    env.step(torch.zeros(1, 3, dtype=torch.long))
    before = env.render(0)
    out = env.step(torch.zeros(1, 3, dtype=torch.long))
    assert bool(out.truncated[0])
    final, fresh = env.render(0, final=True), env.render(0)
    assert final.shape == (700, 700, 3) and not np.array_equal(final, fresh)
    assert np.array_equal(final, before)  # zero actions at rest: the world did not move
    assert [team_of(a) for a in ("adversary_0", "agent_12", "speaker", "lead_x")] == [
        "adversary", "agent", "speaker", "lead_x"
    ]  # fmt: skip
    assert env.learner_teams() == ["agent"] * 3
    both = PettingZooVecEnv(simple_spread_v3.parallel_env, 1, teams={"agent_2": "solo"})
    assert both.learner_teams() == ["agent", "agent", "solo"]
    with pytest.raises(ValueError, match=r"teams names \['wolf'\], which are not learning"):
        PettingZooVecEnv(simple_spread_v3.parallel_env, 1, teams={"wolf": "x"})


# ------------------------------------------------------------- eval, render, crossplay
def test_eval_renders_a_gif_and_backend_mpe2_runs_the_same_env(spread_run, tmp_path, capsys):
    from PIL import Image

    gif = tmp_path / "policy.gif"
    main(["eval", str(spread_run), "--episodes", "4", "--render", str(gif), "--trust-env", SPREAD])
    out = capsys.readouterr().out
    assert "on mira: return" in out and f"wrote {CYCLES + 1} frames" in out
    with Image.open(gif) as im:
        assert im.size == (700, 700) and im.n_frames > 1
    main(["eval", str(spread_run), "--episodes", "4", "--backend", "mpe2", "--trust-env", SPREAD])
    mpe2_line = capsys.readouterr().out
    # The run's env already is mpe2's: --backend mpe2 evaluates it as it is, the same episodes.
    assert (
        out.splitlines()[0].split(": return")[1] == mpe2_line.splitlines()[0].split(": return")[1]
    )


def test_a_factory_outside_mpe2_refuses_backend_mpe2_and_rendering_in_one_line(tmp_path, capsys):
    run = tmp_path / "toy"
    Runner(pz_config(run, TOY, episodes=8)).run()
    with pytest.raises(SystemExit):
        main(["eval", str(run), "--episodes", "2", "--backend", "mpe2", "--trust-env", TOY])
    err = one_error_line(capsys)
    assert f"env {TOY!r} is a PettingZoo factory outside mpe2" in err and "backend='mira'" in err
    with pytest.raises(SystemExit):
        main(["eval", str(run), "--episodes", "2", "--render", str(tmp_path / "x.gif"),
              "--trust-env", TOY])  # fmt: skip
    err = one_error_line(capsys)
    assert "does not take render_mode='rgb_array'" in err and not (tmp_path / "x.gif").exists()


def test_crossplay_of_a_one_team_factory_run_is_refused_in_one_line(spread_run, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["crossplay", str(spread_run), "--episodes", "2", "--out", str(tmp_path / "cp"),
              "--trust-env", SPREAD])  # fmt: skip
    err = one_error_line(capsys)
    assert "no prey to swap and one learning team" in err and "mira eval" in err


def test_env_team_puts_agents_on_teams_their_names_do_not_tell(tmp_path) -> None:
    cfg = pz_config(tmp_path / "r", SPREAD, env_team=["agent_2=solo"])
    cfg.validate()
    env = build_envs(cfg, 1, 0)
    assert env.learner_teams() == ["agent", "agent", "solo"]
    cfg = pz_config(tmp_path / "r", SPREAD, env_team=["wolf=x"])
    with pytest.raises(ValueError, match=r"teams names \['wolf'\], which are not learning"):
        build_envs(cfg, 1, 0)
    bad = [
        ({"env": "predator_prey", "env_team": ["predator_0=a"]}, "applies to PettingZoo"),
        ({"env": SPREAD, "env_team": ["agent_0"]}, "must be AGENT=TEAM"),
        ({"env": SPREAD, "env_team": ["agent_0=a", "agent_0=b"]}, "names agent 'agent_0' twice"),
    ]
    for settings, message in bad:
        with pytest.raises(UserError, match=message):
            TrainConfig.from_settings(settings).validate()


class _Constant:
    """A policy that plays ``value`` for every agent (an ``Acting``), counting its calls."""

    def __init__(self, value: float) -> None:
        self.value, self.calls = value, 0

    def act(self, obs, state, deterministic=True):
        self.calls += 1
        return torch.full((*obs.shape[:2], 2), self.value)

    def act_state(self):
        return self.calls

    def load_act_state(self, state) -> None:
        pass

    def reset_episodes(self, done) -> None:
        pass


def test_two_teams_takes_each_teams_rows_from_its_own_run() -> None:
    first, second = _Constant(1.0), _Constant(-1.0)
    mask = torch.tensor([True, False, False])
    both = TwoTeams(first, second, mask, env=None)  # type: ignore[arg-type]
    action = both.act(torch.zeros(4, 3, 5), torch.zeros(4, 7))
    assert action.shape == (4, 3, 2)
    assert (action[:, 0] == 1).all() and (action[:, 1:] == -1).all()
    assert (first.calls, second.calls) == (1, 1) and both.act_state() == (1, 1)


def test_adversary_runs_play_each_others_teams(spread_run, tmp_path, capsys) -> None:
    from mira_marl.training.evaluation import evaluate_run

    runs = [tmp_path / f"adv{s}" for s in (0, 1)]
    for s, run in enumerate(runs):
        Runner(pz_config(run, ADVERSARY, episodes=16, seed=s)).run()
    out = tmp_path / "cp"
    main(["crossplay", f"a={runs[0]}", f"b={runs[1]}", f"again={runs[0]}", "--episodes", "4",
          "--out", str(out), "--trust-env", ADVERSARY])  # fmt: skip
    assert "team crossplay:" in capsys.readouterr().out
    with open(out / "team_crossplay.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 3 * 2  # first-team label x second-team label x team
    cell = {(r["first"], r["second"], r["team"]): float(r["mean"]) for r in rows}
    for label, run in (("a", runs[0]), ("b", runs[1])):  # the diagonal is the run alone
        alone = evaluate_run(run, episodes=4, trust_env=[ADVERSARY])["teams"]
        for team in ("adversary", "agent"):
            assert cell[(label, label, team)] == pytest.approx(alone[team]["mean"], abs=1e-4)
    # Two loaded copies of one run play that run's own game, through the mixing of rows.
    for team in ("adversary", "agent"):
        assert cell[("a", "again", team)] == pytest.approx(cell[("a", "a", team)], abs=1e-4)
    # a's adversary against b's agents is a game neither run played in training.
    assert cell[("a", "b", "adversary")] != pytest.approx(cell[("a", "a", "adversary")])
    text = (out / "team_crossplay.md").read_text()
    assert "## Return of team adversary" in text and "## Return of team agent" in text
    assert "| adversary \\ agent | a | b | again |" in text
    assert (out / "team_crossplay.png").stat().st_size > 0
    saved = json.loads((out / "team_crossplay.json").read_text())
    assert saved["teams"] == ["adversary", "agent"] and "provenance" in saved
    with pytest.raises(SystemExit):
        main(["crossplay", str(runs[0]), "--switch", "4", "--out", str(out),
              "--trust-env", ADVERSARY])  # fmt: skip
    assert "is a game of learning teams (drop --switch and --pool)" in one_error_line(capsys)
    with pytest.raises(SystemExit):
        main(["crossplay", f"a={runs[0]}", f"s={spread_run}", "--out", str(out),
              "--trust-env", ADVERSARY, "--trust-env", SPREAD])  # fmt: skip
    err = one_error_line(capsys)
    assert "plays another game than the first run" in err and "agents" in err


# ------------------------------------------------------------------ competitive env
def test_simple_adversary_trains_evaluates_and_reports_two_teams(tmp_path, capsys):
    from mira_marl.analysis.report import build_report
    from mira_marl.training.evaluation import evaluate_run

    run = tmp_path / "adv"
    Runner(pz_config(run, ADVERSARY, episodes=24)).run()
    summary = json.loads((run / "summary.json").read_text())
    assert list(summary["teams"]) == ["adversary", "agent"]
    for team in summary["teams"].values():
        assert np.isfinite(team["convergence_reward"]) and np.isfinite(team["final_eval_return"])
    rows = io.read_csv(run / "episodes.csv")
    assert len(rows) == 24
    for row in rows:  # one adversary against two good agents: each side's own return
        assert row["return"] == pytest.approx(
            row["return/adversary"] + row["return/agent"], abs=1e-3
        )
    metrics = io.read_csv(run / "metrics.csv")[-1]
    assert {"eval_return/adversary", "eval_return/agent", "train_return/agent"} <= set(metrics)

    res = evaluate_run(run, episodes=4, trust_env=[ADVERSARY])
    assert set(res["teams"]) == {"adversary", "agent"}
    capsys.readouterr()
    main(["eval", str(run), "--episodes", "4", "--trust-env", ADVERSARY])
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("  adversary: ") and lines[2].startswith("  agent: ")

    # The run as a one-trial sweep: the report gives each team's CR.
    groups = [sw.SweepGroup(algos=["masac"], envs=[ADVERSARY], seeds=[0])]
    trials = sw.expand(groups)
    sweep = tmp_path / "sweep"
    sw.write_manifest(sweep, trials, groups)
    shutil.copytree(run, sw.trial_dir(sweep, trials[0]))
    report = build_report(sweep, bootstrap=100)
    text = Path(report).read_text()
    assert (
        "### Teams" in text
        and "| masac | adversary | 1 |" in text
        and "| masac | agent | 1 |" in text
    )
    with open(Path(report).parent / "tables" / "teams.csv", newline="") as f:
        teams = list(csv.DictReader(f))
    assert [r["team"] for r in teams] == ["adversary", "agent"]
    cr = {r["team"]: float(r["cr_mean"]) for r in teams}
    assert cr["adversary"] == pytest.approx(summary["teams"]["adversary"]["convergence_reward"])


def test_discrete_spaces_of_the_spread_env_are_what_the_runner_sees() -> None:
    env = PettingZooVecEnv(lambda: simple_spread_v3.parallel_env(max_cycles=CYCLES), 2, seed=1)
    assert not env.continuous_actions and env.action_dim == 5
    assert isinstance(env.action_spaces["agent_0"], spaces.Discrete)
