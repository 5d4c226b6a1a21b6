"""Load a trained run and evaluate it, in our env or inside the reference mpe2 env."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

import torch

from mira_marl.algos.base import Algorithm, EnvSpec
from mira_marl.config import TrainConfig, from_dict
from mira_marl.envs.vec_env import VecEnv
from mira_marl.training import io
from mira_marl.training.runner import (
    CONFIG_FILE,
    algorithm_class,
    build_algorithm,
    build_envs,
    evaluate,
)


def load_run_config(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{str(run_dir)!r} is not a run directory (no {CONFIG_FILE})")
    cfg = from_dict(TrainConfig, json.loads(path.read_text()))
    cfg.run_dir = Path(run_dir)
    return cfg


def load_policy(
    run_dir: Path, checkpoint: str | None = None
) -> tuple[TrainConfig, Algorithm, Path]:
    """The run's config and its algorithm with the checkpoint's weights."""
    cfg = load_run_config(run_dir)
    cfg.system.device = "cpu"
    cfg.system.compile = False
    spec_env = build_envs(cfg, 1, cfg.seed)
    algo = build_algorithm(cfg, EnvSpec.from_env(spec_env))
    path, ck = io.load_checkpoint(run_dir, checkpoint)
    algo.load_train_state(ck["algo"])
    algo.eval()
    return cfg, algo, path


def mpe2_vec_env(cfg: TrainConfig, num_envs: int, seed: int) -> VecEnv:
    """The same task inside mpe2, behind our vectorized interface."""
    try:
        importlib.import_module("mpe2")
    except ImportError as exc:
        raise ImportError("--backend mpe2 needs mpe2: pip install 'mira-marl[mpe2]'") from exc
    from mira_marl.envs import PettingZooVecEnv

    ours = build_envs(cfg, 1, seed)
    scenario = ours.scenario
    for agent, policy in ours.scripted.items():
        if policy not in ("random", "still"):
            raise ValueError(
                f"scripted policy {policy!r} of {agent!r} has no mpe2 equivalent; allowed: random, still"
            )
    module = importlib.import_module(f"mpe2.{scenario.mpe2_name}")
    kwargs: dict[str, Any] = dict(
        continuous_actions=ours.continuous_actions,
        max_cycles=cfg.schedule.max_cycles,
        **scenario.mpe2_kwargs(),
    )
    return PettingZooVecEnv(
        lambda: module.parallel_env(**kwargs), num_envs, seed=seed, scripted=dict(ours.scripted)
    )


def evaluate_run(
    run_dir: Path,
    *,
    checkpoint: str | None = None,
    episodes: int = 100,
    seed: int = 0,
    backend: str = "mira",
    deterministic: bool = True,
) -> dict[str, Any]:
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if backend not in ("mira", "mpe2"):
        raise ValueError(f"backend must be 'mira' or 'mpe2', got {backend!r}")
    cfg, algo, path = load_policy(run_dir, checkpoint)
    torch.manual_seed(seed)
    batch = min(episodes, 256 if backend == "mira" else 32)
    env = build_envs(cfg, batch, seed) if backend == "mira" else mpe2_vec_env(cfg, batch, seed)
    returns = evaluate(algo, env, episodes, deterministic=deterministic)
    env.close()
    return {
        "checkpoint": path.name,
        "backend": backend,
        "episodes": episodes,
        "mean": float(returns.mean()),
        "std": float(returns.std(unbiased=False)),
        "returns": returns.tolist(),
        "algo": algorithm_class(cfg.algo).name,
    }
