"""Training creates every tensor on the run's device: the CPU stand-in for `--system.device
cuda`.

A tensor made without ``device=`` lands on torch's default device: on a GPU run that is
the CPU, and the first op that mixes it with the run's CUDA tensors fails (or, for a
0-dim one, silently syncs and copies). No GPU is needed to catch such tensors: the runner
is built as usual on the CPU, then torch's default device is set to ``meta``, so any
tensor made without a device during training is a meta tensor, and mixing it with the
CPU run's tensors, or reading its value, raises at once. Each case trains a tiny run to
its end: acting, env steps, replay, updates, model data, logging, evaluation,
checkpoints and the summary.
"""

from __future__ import annotations

import pytest
import torch

from mira_marl.training.config import LoggingConfig, ScheduleConfig, TrainConfig
from mira_marl.training.runner import Runner
from mira_marl.training.seed_batch import SeedBatchRunner

SMALL_MIRA = {"model_hidden": (32, 32), "encoder_hidden": 16, "probe_every": 8, "probe_samples": 64}

CASES = {
    "masac": ("masac", {}),
    "mira": ("mira", {"mira": SMALL_MIRA}),
    "mira-literal-auto": (
        "mira-literal",
        {"mira": {**SMALL_MIRA, "rollout_horizon": "auto", "max_rollout_horizon": 3,
                  "horizon_every": 4, "diagnostics_every": 4}},
    ),
    "mira-model-data": (
        "mira",
        {"mira": {**SMALL_MIRA, "model_data": True, "model_data_warmup": 2,
                  "model_rollout_batch": 16}},
    ),
    "mambpo-auto": (
        "mambpo",
        {"mambpo": {"ensemble_size": 2, "model_hidden": (32, 32), "reward_hidden": (16,),
                    "model_train_every": 4, "model_train_steps": 2, "model_batch": 32,
                    "rollout_batch": 16, "rollout_length": "auto", "horizon_every": 4}},
    ),
    "maddpg": ("maddpg", {}),
    "coma": ("coma", {}),
    "maac": ("maac", {}),
    "vdn": ("vdn", {}),
    # A learning prey (a second team with its own algorithm) and a PettingZoo env.
    "learning-prey": ("masac", {"": {"env_option": ["prey_policy=None"], "team_algo": ["prey=masac"]}}),
    "pettingzoo": ("masac", {"": {"env": "tests.pz_toy:parallel_env"}}),
}  # fmt: skip


def config(tmp_path, algo: str, groups: dict, seeds: list[int] | None = None) -> TrainConfig:
    cfg = TrainConfig(
        algo=algo,
        run_dir=tmp_path / "run",
        seeds=seeds or [],
        schedule=ScheduleConfig(episodes=8, num_envs=4, warmup_steps=100),
        logging=LoggingConfig(
            progress="off", eval_every=4, eval_episodes=2, log_every=4, checkpoint_every=4
        ),
    )
    cfg.masac.hidden = (32, 32)
    cfg.masac.batch_size = 32
    for group, fields in groups.items():  # "": the run's own fields
        for k, v in fields.items():
            setattr(getattr(cfg, group) if group else cfg, k, v)
    return cfg


def train_on_meta_default(runner) -> None:
    try:
        torch.set_default_device("meta")
        runner.run()
    finally:
        torch.set_default_device(None)


@pytest.mark.parametrize("case", list(CASES))
def test_training_makes_no_tensor_off_the_run_device(tmp_path, case) -> None:
    algo, groups = CASES[case]
    runner = Runner(config(tmp_path, algo, groups))
    train_on_meta_default(runner)
    assert runner.episodes >= 8 and runner.updates > 0


@pytest.mark.parametrize("case", ["masac", "mira", "mambpo-auto"])
def test_seed_batched_training_makes_no_tensor_off_the_run_device(tmp_path, case) -> None:
    algo, groups = CASES[case]
    batch = SeedBatchRunner(config(tmp_path, algo, groups, seeds=[0, 1]))
    train_on_meta_default(batch)
    assert all(r.episodes >= 8 for r in batch.runners)


def test_the_check_catches_a_tensor_made_without_a_device(tmp_path, monkeypatch) -> None:
    """The test above can fail: an update metric made on the default device breaks it."""
    runner = Runner(config(tmp_path, "masac", {}))
    algo = runner.loop().algo  # the run's one-seed stack: metrics [1]
    update = algo.update

    def careless(batch, windows=None):
        metrics = update(batch, windows)
        metrics["charts/careless"] = torch.ones(1)  # no device=: the default device
        return metrics

    monkeypatch.setattr(algo, "update", careless)
    with pytest.raises(RuntimeError, match="meta"):
        train_on_meta_default(runner)
