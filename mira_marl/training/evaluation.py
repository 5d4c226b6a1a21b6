"""Load a trained run and evaluate it, in our env or inside the reference mpe2 env."""

from __future__ import annotations

import importlib
import json
from collections.abc import Collection
from pathlib import Path
from typing import Any, cast

import torch

from mira_marl.algos.base import Algorithm, EnvSpec, act_in
from mira_marl.envs import check_env_trusted, is_factory_name
from mira_marl.envs.mpe import MPEVecEnv
from mira_marl.envs.pettingzoo_adapters import PettingZooVecEnv
from mira_marl.envs.vec_env import VecEnv
from mira_marl.training import io
from mira_marl.training.build import algorithm_class, build_algorithm, build_envs
from mira_marl.training.config import TrainConfig, saved_config
from mira_marl.training.policy import Policy
from mira_marl.training.resume import load_algorithm_state
from mira_marl.training.runner import (
    CONFIG_FILE,
    evaluate_agents,
    random_actions,
    team_returns,
)


def load_run_config(run_dir: Path, trust_env: Collection[str] = ()) -> TrainConfig:
    """The config a run recorded in its config.json. Its env may be a ``MODULE:FACTORY``
    only where ``trust_env`` names that factory (``--trust-env``): anything else that
    points at code is refused in one line, before anything is imported, since a run
    directory may come from someone else."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{str(run_dir)!r} is not a run directory (no {CONFIG_FILE})")
    data = json.loads(path.read_text())
    data.pop("provenance", None)  # which code wrote the run, not a setting
    cfg = saved_config(data)
    # Unpickling a checkpoint's env state runs code named in the file, so a run directory
    # cannot opt in for itself: only the resuming command line can (--system.pickle_env_state).
    cfg.system.pickle_env_state = False
    check_env_trusted(cfg.env, f"run {str(run_dir)!r} ({CONFIG_FILE})", trust_env)
    cfg.run_dir = Path(run_dir)
    # Which checkpoint a resume starts from is the resuming command's choice (--checkpoint);
    # a run never records one, so an edited config.json cannot point a resume elsewhere.
    cfg.checkpoint = None
    return cfg


def load_policy(
    run_dir: Path, checkpoint: str | None = None, trust_env: Collection[str] = ()
) -> tuple[TrainConfig, Algorithm, Path]:
    """The run's config and its algorithm with the checkpoint's weights (``trust_env``:
    the ``MODULE:FACTORY`` envs the caller allows, see ``load_run_config``)."""
    cfg, algo, path, env = _load_trained(run_dir, checkpoint, trust_env)
    env.close()
    return cfg, algo, path


def load_run_policy(
    run_dir: Path,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
    *,
    deterministic: bool = True,
) -> Policy:
    """The run's trained policy as a ``Policy``: ``act(obs_dict)`` on PettingZoo
    observation dicts of its learning agents (``load_policy``'s arguments)."""
    cfg, algo, path, env = _load_trained(run_dir, checkpoint, trust_env)
    source = {"checkpoint": path.name, "episodes": io.checkpoint_episode(path), "env": cfg.env}
    try:
        return Policy.from_env(algo, env, cfg, deterministic=deterministic, source=source)
    finally:
        env.close()


def _load_trained(
    run_dir: Path, checkpoint: str | None, trust_env: Collection[str]
) -> tuple[TrainConfig, Algorithm, Path, VecEnv]:
    """``load_policy``'s, and the one copy of the run's env the algorithm was built for."""
    cfg = load_run_config(run_dir, trust_env)
    cfg.system.device = "cpu"
    cfg.system.compile = False
    spec_env = build_envs(cfg, 1, cfg.seed)
    algo = build_algorithm(cfg, EnvSpec.from_env(spec_env))
    path, ck = io.load_checkpoint(run_dir, checkpoint)
    load_algorithm_state(algo, ck["algo"], f"run {str(run_dir)!r}, checkpoint {path.name},")
    algo.eval()
    return cfg, algo, path, spec_env


def eval_envs(
    cfg: TrainConfig, num_envs: int, seed: int, overrides: dict[str, Any] | None = None
) -> VecEnv:
    """The run's env, with scenario options ``overrides`` (e.g. another prey type).

    Overrides may change anything but what the trained networks read and write: the
    learning agents, observation and state widths and the action space must stay as in
    training, else a clear error names what changed.
    """
    env = build_envs(cfg, num_envs, seed, overrides)
    if not overrides:
        return env
    trained = build_envs(cfg, 1, seed)
    for what in ("agents", "obs_dims", "state_dim", "action_dim", "continuous_actions"):
        if getattr(env, what) != getattr(trained, what):
            raise ValueError(
                f"env options {overrides} change the learners' {what} from "
                f"{getattr(trained, what)!r} to {getattr(env, what)!r}; evaluation options "
                f"must keep the trained agents' observation and action shapes"
            )
    return env


def prey_overrides(prey_policy: str) -> dict[str, Any]:
    """Scenario options that make the prey act as ``prey_policy`` (one type, or a mixture
    with the scenario's default pool), whatever the run trained against."""
    return {"prey_policy": prey_policy, "prey_pool": None, "prey_switch": 0}


@torch.no_grad()
def rollout_steps(
    algo: Algorithm, env: VecEnv, episodes: int, deterministic: bool = True
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per-step rewards ``[episodes, T]`` (summed over learning agents) and each step's
    ``info`` entries ``[episodes, T, ...]``, from fresh resets, ``env.num_envs`` at a time.
    Every env of a batch restarts together, so each batch is one episode per env (the
    env must truncate all episodes at the same step, as MPE does)."""
    rewards: list[torch.Tensor] = []
    infos: dict[str, list[torch.Tensor]] = {}
    saved = algo.act_state()
    done_rows = 0
    while done_rows < episodes:
        obs, state = env.reset()
        algo.reset_episodes(torch.ones(env.num_envs, dtype=torch.bool, device=env.device))
        steps, step_info = [], []
        while True:
            out = env.step(act_in(algo, env, obs, state, deterministic))
            steps.append(out.reward.sum(-1).float())
            step_info.append(out.info)
            algo.reset_episodes(out.done)
            obs, state = out.obs, out.state
            if bool(out.done.all()):
                break
            if bool(out.done.any()):
                raise ValueError("rollout_steps needs envs whose episodes all end together")
        rewards.append(torch.stack(steps, 1))  # [E, T]
        for key in step_info[0]:
            infos.setdefault(key, []).append(torch.stack([i[key] for i in step_info], 1))
        done_rows += env.num_envs
    algo.load_act_state(saved)
    reward = torch.cat(rewards)[:episodes].cpu()
    return reward, {k: torch.cat(v)[:episodes].cpu() for k, v in infos.items()}


def mpe2_vec_env(cfg: TrainConfig, num_envs: int, seed: int) -> VecEnv:
    """The same task inside mpe2, behind our vectorized interface."""
    try:
        importlib.import_module("mpe2")
    except ImportError as exc:
        raise ImportError("--backend mpe2 needs mpe2: pip install 'mira-marl[mpe2]'") from exc
    if is_factory_name(cfg.env):
        # A run on a PettingZoo factory has no scenario of ours to translate: one of mpe2's
        # already is the reference env, any other has no mpe2 counterpart.
        if cfg.env.partition(":")[0].split(".")[0] == "mpe2":
            return build_envs(cfg, num_envs, seed)
        raise ValueError(
            f"backend='mpe2' evaluates a built-in scenario's run inside mpe2, but env "
            f"{cfg.env!r} is a PettingZoo factory outside mpe2; allowed for this run: "
            "backend='mira' (its own env)"
        )
    ours = build_envs(cfg, 1, seed)
    assert isinstance(ours, MPEVecEnv)  # a built-in scenario (factories returned above)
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
    # Every scripted policy is random or still by now (checked above): names mpe2 knows.
    scripted = cast("dict[str, str]", dict(ours.scripted))
    return PettingZooVecEnv(
        lambda: module.parallel_env(**kwargs), num_envs, seed=seed, scripted=scripted
    )


def evaluate_run(
    run_dir: Path,
    *,
    checkpoint: str | None = None,
    episodes: int = 100,
    seed: int = 0,
    backend: str = "mira",
    deterministic: bool = True,
    env_options: dict[str, Any] | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """Mean and spread of the episode return of a trained run, in its own env (with
    ``env_options`` overriding scenario options) or in mpe2; ``trust_env``: see
    ``load_run_config``."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if backend not in ("mira", "mpe2"):
        raise ValueError(f"backend must be 'mira' or 'mpe2', got {backend!r}")
    if env_options and backend != "mira":
        raise ValueError("env options apply to backend 'mira' only (mpe2 has no such options)")
    cfg, algo, path = load_policy(run_dir, checkpoint, trust_env)
    torch.manual_seed(seed)
    batch = min(episodes, 256 if backend == "mira" else 32)
    env = (
        eval_envs(cfg, batch, seed, env_options)
        if backend == "mira"
        else mpe2_vec_env(cfg, batch, seed)
    )
    per_agent = evaluate_agents(algo, env, episodes, deterministic=deterministic)  # [K, N]
    teams = env.learner_teams()
    env.close()
    returns = per_agent.sum(-1)
    out_teams = {}
    if len(set(teams)) > 1:  # competitive: each team's own return
        out_teams = {
            name: {"mean": float(r.mean()), "std": float(r.std(unbiased=False))}
            for name, r in team_returns(per_agent, teams).items()
        }
    return {
        "checkpoint": path.name,
        "backend": backend,
        "episodes": episodes,
        "mean": float(returns.mean()),
        "std": float(returns.std(unbiased=False)),
        "returns": returns.tolist(),
        "algo": algorithm_class(cfg.algo).name,
        "env_options": dict(env_options or {}),
        "teams": out_teams,
    }


class RandomPolicy:
    """Uniform random actions over the action space (the warm-up's), as an ``Algorithm``
    for ``evaluate_agents``: the reference every learning curve is read against."""

    def __init__(self, env: VecEnv, seed: int = 0) -> None:
        self._env, self._random = env, random_actions
        self._gen = torch.Generator(device=env.device).manual_seed(seed)

    def act(self, obs, state, deterministic: bool = True) -> torch.Tensor:
        return self._random(self._env, self._gen)

    def act_state(self) -> None:
        return None

    def load_act_state(self, saved) -> None:
        pass

    def reset_episodes(self, done) -> None:
        pass


def random_returns(cfg: TrainConfig, episodes: int = 2000, seed: int = 12345) -> torch.Tensor:
    """``[episodes]``: the uniform random policy's episode returns in ``cfg``'s setting
    (scenario, its options, episode length, action kind; a learning team plays randomly
    too), summed over the learning agents as the training ``episodes.csv`` sums them (the
    first team's in a competitive setting, as the CR is)."""
    env = build_envs(cfg, min(episodes, 1000), seed)
    per_agent = evaluate_agents(RandomPolicy(env, seed), env, episodes)  # [episodes, N]
    teams = team_returns(per_agent, env.learner_teams())
    ret = next(iter(teams.values())) if len(teams) > 1 else per_agent.sum(-1)
    return ret.double()


def random_reference(
    cfg: TrainConfig, episodes: int = 2000, window: int = 100, seed: int = 12345
) -> dict[str, float]:
    """The uniform random policy in ``cfg``'s setting (``random_returns``).

    Returns the mean and std of the episode return, and ``cr_se``: the standard error of
    a ``window``-episode mean, i.e. the spread of the CR a policy that has learned nothing
    would show."""
    ret = random_returns(cfg, episodes, seed)
    std = float(ret.std(unbiased=True))
    return {
        "mean": float(ret.mean()),
        "std": std,
        "cr_se": std / window**0.5,
        "episodes": episodes,
    }
