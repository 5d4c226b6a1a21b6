"""The runner, MASAC, configs, checkpoints, resume and evaluation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path

import numpy as np
import pytest
import torch

from mira_marl.algos.base import EnvSpec
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.cli import main
from mira_marl.core.buffers import ReplayBuffer
from mira_marl.envs import make_vec_env
from mira_marl.training import io
from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig, load_config_file
from mira_marl.training.runner import Runner, fill_random

ROOT = Path(__file__).resolve().parents[1]


def tiny(
    run_dir: Path, episodes: int = 48, seed: int = 0, checkpoint_every: int = 16
) -> TrainConfig:
    return TrainConfig(
        run_dir=run_dir,
        seed=seed,
        schedule=ScheduleConfig(episodes=episodes, num_envs=8, warmup_steps=200),
        logging=LoggingConfig(
            log_every=16,
            eval_every=32,
            eval_episodes=8,
            checkpoint_every=checkpoint_every,
            progress="off",
        ),
        masac=MASACConfig(hidden=(32, 32), batch_size=32),
    )


def filled_buffer(env, steps: int = 40) -> ReplayBuffer:
    buf = ReplayBuffer.for_env(env, env.num_envs * steps)
    fill_random(env, buf, steps)
    return buf


# ----------------------------------------------------------------------------------- MASAC


def test_masac_shapes_and_action_bounds() -> None:
    env = make_vec_env("predator_prey", 5, seed=0)
    algo = MASAC(EnvSpec.from_env(env), MASACConfig(hidden=(16,)))
    obs, state = env.reset()
    a = algo.act(obs, state)
    assert a.shape == (5, 3, 5) and a.min() >= 0 and a.max() <= 1
    assert torch.equal(
        algo.act(obs, state, deterministic=True), algo.act(obs, state, deterministic=True)
    )
    joint = algo.joint(torch.arange(2 * 3 * 5, dtype=torch.float32).reshape(2, 3, 5))
    assert joint.shape == (3, 2, 15)
    # Critic 1 sees agent 1's action first, then agents 0 and 2.
    torch.testing.assert_close(joint[1, 0, :5], torch.arange(5, 10, dtype=torch.float32))
    torch.testing.assert_close(joint[1, 0, 5:10], torch.arange(0, 5, dtype=torch.float32))
    own = torch.full((3, 2, 5), -1.0)
    mixed = algo.joint_own(own, torch.zeros(2, 3, 5))
    assert torch.all(mixed[:, :, :5] == -1) and torch.all(mixed[:, :, 5:] == 0)


def test_masac_rejects_discrete_env() -> None:
    env = make_vec_env("predator_prey", 2, continuous_actions=False)
    with pytest.raises(ValueError, match="continuous"):
        MASAC(EnvSpec.from_env(env), MASACConfig())


def test_masac_critic_loss_falls_on_fixed_data() -> None:
    torch.manual_seed(0)
    env = make_vec_env("cooperative_navigation", 8, seed=0)
    algo = MASAC(EnvSpec.from_env(env), MASACConfig(hidden=(64, 64), batch_size=256))
    batch = filled_buffer(env).sample(256)
    losses = [float(algo.update(batch)["losses/critic"]) for _ in range(150)]
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:5])


def test_actor_gradient_only_reaches_own_policy_through_own_critic() -> None:
    torch.manual_seed(0)
    env = make_vec_env("cooperative_navigation", 4, seed=0)
    algo = MASAC(EnvSpec.from_env(env), MASACConfig(hidden=(16,)))
    obs = torch.randn(3, 4, 18)
    a_new, _ = algo.actor.sample(obs)
    q = algo.critic(torch.randn(4, 54), algo.joint_own(a_new, a_new.detach().transpose(0, 1)))
    q[0, 1].sum().backward()  # critic of agent 1 only
    grads = algo.actor.net.layers[0].weight.grad  # [N, in, out]
    assert grads[1].abs().sum() > 0 and grads[0].abs().sum() == 0 and grads[2].abs().sum() == 0


# ----------------------------------------------------------------------------------- runner


def test_runner_writes_run_directory(tmp_path) -> None:
    summary = Runner(tiny(tmp_path / "run")).run()
    run = tmp_path / "run"
    for name in (
        "config.json",
        "metrics.csv",
        "episodes.csv",
        "summary.json",
        "learning_curve.png",
    ):
        assert (run / name).exists(), name
    assert list((run / "tb").glob("events.out.tfevents.*"))
    rows = io.read_csv(run / "metrics.csv")
    assert [r["episodes"] for r in rows] == [16, 32, 48]
    assert all(
        k in rows[-1]
        for k in (
            "env_steps",
            "wall_time",
            "train_return",
            "eval_return",
            "losses/critic",
            "charts/alpha",
        )
    )
    assert np.isnan(rows[0]["eval_return"]) and np.isfinite(rows[1]["eval_return"])
    assert len(io.read_csv(run / "episodes.csv")) == 48
    assert [p.name for p in io.checkpoint_paths(run)] == ["ckpt_00000032.pt", "ckpt_00000048.pt"]
    assert summary["episodes"] == 48 and np.isfinite(summary["convergence_reward"])
    saved = json.loads((run / "config.json").read_text())
    assert saved["masac"]["hidden"] == [32, 32] and saved["run_dir"] == str(run)
    with pytest.raises(ValueError, match="already holds a run"):
        Runner(tiny(run))


def test_same_seed_same_updates(tmp_path) -> None:
    a = Runner(tiny(tmp_path / "a", episodes=32)).run()
    b = Runner(tiny(tmp_path / "b", episodes=32)).run()
    ra, rb = (
        io.read_csv(tmp_path / "a" / "metrics.csv"),
        io.read_csv(tmp_path / "b" / "metrics.csv"),
    )
    for x, y in zip(ra, rb, strict=True):
        for k in ("train_return", "losses/critic", "losses/actor", "charts/alpha"):
            assert x[k] == y[k], k
    assert a["convergence_reward"] == b["convergence_reward"]
    c = Runner(tiny(tmp_path / "c", episodes=32, seed=1)).run()
    assert (
        c["convergence_reward"] != a["convergence_reward"]
        or io.read_csv(tmp_path / "c" / "metrics.csv")[-1]["losses/critic"]
        != ra[-1]["losses/critic"]
    )


def test_checkpoint_round_trip_restores_everything(tmp_path) -> None:
    cfg = tiny(tmp_path / "run", episodes=32)
    runner = Runner(cfg)
    runner.run()
    _, ck = io.load_checkpoint(tmp_path / "run")
    fresh = Runner(tiny(tmp_path / "run", episodes=32), resume=True)
    for k, v in runner.algo.state_dict().items():
        torch.testing.assert_close(fresh.algo.state_dict()[k], v)
    assert (
        fresh.algo.actor_opt.state_dict()["state"][0]["step"]
        == runner.algo.actor_opt.state_dict()["state"][0]["step"]
    )
    assert (
        fresh.env_steps == runner.env_steps
        and fresh.episodes == 32
        and len(fresh.buffer) == len(runner.buffer)
    )
    torch.testing.assert_close(fresh.obs, runner.obs)
    # Both continue identically: same actions, same update.
    torch.set_rng_state(ck["rng"]["torch"])
    a1 = runner.algo.act(runner.obs, runner.state)
    torch.set_rng_state(ck["rng"]["torch"])
    a2 = fresh.algo.act(fresh.obs, fresh.state)
    torch.testing.assert_close(a1, a2)


def _cli_train(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "mira_marl.cli", "train", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_sigkill_then_resume_loses_and_duplicates_nothing(tmp_path) -> None:
    args = [
        "--schedule.episodes",
        "96",
        "--schedule.num_envs",
        "8",
        "--schedule.warmup_steps",
        "200",
        "--logging.log_every",
        "8",
        "--logging.checkpoint_every",
        "16",
        "--logging.eval_every",
        "48",
        "--logging.eval_episodes",
        "8",
        "--logging.progress",
        "off",
        "--masac.hidden",
        "32",
        "32",
        "--masac.batch-size",
        "32",
    ]
    run = tmp_path / "killed"
    proc = _cli_train([*args, "--run-dir", str(run)])
    deadline = time.time() + 120
    while time.time() < deadline:
        paths = io.checkpoint_paths(run)
        if paths and int(paths[-1].stem.split("_")[1]) >= 48:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    rows_before = io.read_csv(run / "metrics.csv")
    assert 0 < rows_before[-1]["episodes"] < 96  # really interrupted
    out = subprocess.run(
        [sys.executable, "-m", "mira_marl.cli", "train", "--resume", str(run)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "resumed" in out.stdout
    rows = io.read_csv(run / "metrics.csv")
    assert [r["episodes"] for r in rows] == [8 * (i + 1) for i in range(12)]
    assert len(io.read_csv(run / "episodes.csv")) == 96
    # The resumed run is the run that was never interrupted (trained in this process from
    # the same command line: the CLI's run is the in-process one bit for bit).
    ref = tmp_path / "straight"
    main(["train", *args, "--run-dir", str(ref)])
    ref_rows = io.read_csv(ref / "metrics.csv")
    np.testing.assert_array_equal(
        [r["train_return"] for r in rows], [r["train_return"] for r in ref_rows]
    )
    np.testing.assert_array_equal(
        [r["losses/critic"] for r in rows], [r["losses/critic"] for r in ref_rows]
    )


# ------------------------------------------------------------------------------ config/CLI


def test_config_file_then_flags(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    cfg_file = tmp_path / "exp.toml"
    cfg_file.write_text(
        'env = "cooperative_navigation"\nseed = 3\n\n'
        "[schedule]\nepisodes = 16\nnum_envs = 8\nwarmup_steps = 100\n\n"
        '[logging]\nlog_every = 8\neval_every = 0\neval_episodes = 4\nprogress = "off"\n\n'
        "[masac]\nhidden = [16, 16]\nbatch_size = 16\nlr_actor = 0.0005\n"
    )
    assert load_config_file(cfg_file).masac.lr_actor == 5e-4
    main(["train", "--config", str(cfg_file), "--seed", "5", "--run-dir", "r"])
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["seed"] == 5 and saved["env"] == "cooperative_navigation"
    assert saved["masac"]["lr_actor"] == 5e-4 and saved["masac"]["hidden"] == [16, 16]
    assert saved["schedule"]["episodes"] == 16 and saved["logging"]["log_every"] == 8
    assert len(io.read_csv(tmp_path / "r" / "metrics.csv")) == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--algo", "ppo"],
            "algo must be one of ['coma', 'maac', 'maddpg', 'mambpo', 'masac', 'masac-noise', 'masac-oracle', 'masac-rnn', 'mira', 'mira-i', 'mira-literal', 'mira-q', 'mira-w', 'vdn'], got 'ppo'",
        ),
        (["--env", "simple_adversary"], "unknown scenario 'simple_adversary'"),
        (["--schedule.episodes", "0"], "episodes must be an integer >= 1, got 0"),
        (["--masac.gamma", "1.5"], "masac.gamma must be in [0, 1), got 1.5"),
        (["--masac.lr-actor", "-1"], "masac.lr_actor must be > 0, got -1.0"),
        (["--schedule.updates_per_step", "0"], "updates_per_step must be a positive number"),
        (["--env-option", "num_wolves=3"], "env_option ['num_wolves'] unknown for 'predator_prey'"),
    ],
)
def test_invalid_config_rejected_before_running(tmp_path, capsys, args, message) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["train", "--run-dir", str(tmp_path / "never"), *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_bad_config_file_keys(tmp_path) -> None:
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"seed": 1, "masac": {"learning_rate": 1}}))
    with pytest.raises(ValueError, match=r"bad.json.*unknown config key 'masac.learning_rate'"):
        load_config_file(f)


# ------------------------------------------------------------------------------- evaluation


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("eval") / "run"
    Runner(tiny(run, episodes=64, checkpoint_every=32)).run()
    return run


def test_eval_ours_and_mpe2_agree(trained_run, capsys) -> None:
    pytest.importorskip("mpe2")
    from mira_marl.training.evaluation import evaluate_run

    ours = evaluate_run(trained_run, episodes=256, seed=0)
    ref = evaluate_run(trained_run, episodes=256, seed=1, backend="mpe2")
    se = np.sqrt(ours["std"] ** 2 / 256 + ref["std"] ** 2 / 256)
    assert abs(ours["mean"] - ref["mean"]) < 4 * se + 1e-6
    main(["eval", str(trained_run), "--episodes", "8", "--checkpoint", "ckpt_00000032.pt"])
    assert "ckpt_00000032.pt on mira: return" in capsys.readouterr().out


def test_eval_render_and_errors(trained_run, tmp_path, capsys) -> None:
    gif = tmp_path / "policy.gif"
    main(["eval", str(trained_run), "--episodes", "4", "--render", str(gif)])
    assert gif.exists()
    with pytest.raises(SystemExit):
        main(["eval", str(trained_run), "--checkpoint", "nope.pt"])
    assert "checkpoint 'nope.pt' not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", str(tmp_path)])
    assert "is not a run directory" in capsys.readouterr().err


def test_every_algorithm_config_round_trips_through_json() -> None:
    from mira_marl.training.config import ALGORITHMS, from_dict

    for algo in ALGORITHMS:
        # (The oracle needs a prey of hidden type; the default random prey has none.)
        options = ["prey_policy=mixture"] if algo == "masac-oracle" else []
        cfg = TrainConfig(algo=algo, env_option=options)
        back = from_dict(TrainConfig, json.loads(json.dumps(cfg.to_dict())))
        assert back == cfg, algo
        back.validate()


def test_progress_eta_follows_the_recent_rate(monkeypatch) -> None:
    # A fast warm-up (100 episodes in 10 s) then 1 episode/s: after the slow stretch has
    # filled the rate window, the ETA must be the remaining episodes at 1 episode/s.
    clock = [0.0]
    monkeypatch.setattr(io.time, "monotonic", lambda: clock[0])
    out = StringIO()
    prog = io.Progress(1000, "lines", every_s=0.0, stream=out)
    for t in range(11):
        clock[0] = float(t)
        prog.update(10 * t, 0, 0.0, 0.0, clock[0])
    for k in range(1, 301):
        clock[0] = 10.0 + k
        prog.update(100 + k, 0, 0.0, 0.0, clock[0])
    last = out.getvalue().strip().splitlines()[-1]
    assert last.endswith("eta 10:00"), last  # 600 episodes left at 1 per second
