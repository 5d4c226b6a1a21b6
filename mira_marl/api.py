"""The Python API, for notebooks and scripts (docs/api.md).

* ``train(algo=..., env=..., episodes=..., **settings)``: one training run, in a run
  directory of its own each call; returns a ``TrainResult``.
* ``load_policy(run_dir)``: the run's trained ``Policy``, whose ``act(obs)`` takes a
  PettingZoo observation dict and returns an action dict.
* ``export_policy(run_dir, path)`` (``mira export``) and ``load_exported(path)``: the
  policy as a plain-data file that ``torch.load(path, weights_only=True)`` reads.

Settings are the dotted names of ``mira train`` (``schedule.warmup_steps``,
``masac.hidden``), checked as the command line checks them.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mira_marl.core.config_options import parse_options
from mira_marl.envs import factory_name, is_factory_name
from mira_marl.training.config import (
    ALGORITHMS,
    TrainConfig,
    algo_groups,
    load_config_file,
    resolve_setting,
    setting_group,
    setting_types,
)
from mira_marl.training.evaluation import load_run_policy
from mira_marl.training.policy import Policy, load_exported
from mira_marl.training.runner import CONFIG_FILE
from mira_marl.training.runner import train as run_training

__all__ = [
    "Policy",
    "TrainResult",
    "export_policy",
    "load_exported",
    "load_policy",
    "train",
    "train_config",
]

#: Where ``train`` puts a run that names no ``run_dir``, as ``mira train`` does.
RUNS_ROOT = Path("runs")
#: The groups every run reads, whatever its algorithm.
RUN_GROUPS = ("", "schedule", "logging", "system")


@dataclass(frozen=True)
class TrainResult:
    """What ``train`` returns: the run, its convergence metrics and its summary."""

    run_dir: Path
    """The run directory (config.json, checkpoints/, metrics.csv, episodes.csv,
    summary.json, learning_curve.png, tb/)."""
    algo: str
    """The algorithm trained (``--algo``)."""
    env: str
    """The env trained on: a scenario name or the ``MODULE:FACTORY`` recorded for it."""
    seed: int
    """The run's seed."""
    episodes: int
    """Training episodes run (the budget rounded up to whole batches of envs)."""
    convergence_reward: float
    """CR: the mean return of the last 100 training episodes (the first team's in a
    competitive env; ``teams`` has each team's)."""
    convergence_duration: int
    """CD: episodes until the smoothed learning curve settles within 2.5% of CR."""
    final_eval_return: float
    """The last evaluation's mean return (deterministic actions; NaN if none ran)."""
    trained: bool
    """False where the run took too few gradient updates to say much (summary.json's
    ``trained``)."""
    teams: dict[str, dict[str, Any]]
    """Competitive envs: each learning team's CR, CD and evaluation return; else empty."""
    summary: dict[str, Any]
    """The run's summary.json, with its ``run_dir``."""
    config: TrainConfig
    """The run's resolved config (as config.json records it)."""

    @property
    def cr(self) -> float:
        """``convergence_reward``."""
        return self.convergence_reward

    @property
    def cd(self) -> int:
        """``convergence_duration``."""
        return self.convergence_duration

    def load_policy(self, checkpoint: str | None = None, *, deterministic: bool = True) -> Policy:
        """This run's trained policy (``load_policy``); a ``MODULE:FACTORY`` env this
        process trained on is trusted without ``trust_env``."""
        trusted = [self.env] if ":" in self.env else []
        return load_policy(
            self.run_dir, checkpoint=checkpoint, trust_env=trusted, deterministic=deterministic
        )


def train(
    config: TrainConfig | None = None,
    /,
    *,
    algo: str | None = None,
    env: str | Callable[..., Any] | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    run_dir: str | Path | None = None,
    env_options: Mapping[str, Any] | None = None,
    **settings: Any,
) -> TrainResult:
    """Train one run and return its ``TrainResult``; each call makes a run of its own.

    Args:
        config: a full ``TrainConfig`` to start from (copied, never changed); the other
            arguments override it.
        algo: the algorithm (``mira train --algo``; default masac).
        env: a scenario name (``predator_prey``), a PettingZoo ParallelEnv factory as
            ``"MODULE:FACTORY"``, or the factory itself (``mpe2.simple_spread_v3.parallel_env``),
            which the run records by its importable name (a lambda or a local function
            is refused, since eval and resume rebuild the env from that name).
        episodes: the training budget (``schedule.episodes``).
        seed: the run's seed.
        run_dir: the run directory (default: a new one under runs/, named as mira train
            names it).
        env_options: the scenario's options, or the factory's keyword arguments
            (``{"num_predators": 4}``, ``{"N": 3, "continuous_actions": True}``).
        settings: any other setting by its dotted name, as ``**{"masac.hidden": (64, 64)}``,
            with ``__`` for the dot (``schedule__warmup_steps=500``), or a group as a dict
            (``masac={"hidden": (64, 64)}``); ``config="exp.toml"`` starts from a config file.
    """
    cfg = train_config(
        config,
        algo=algo,
        env=env,
        episodes=episodes,
        seed=seed,
        run_dir=run_dir,
        env_options=env_options,
        **settings,
    )
    if cfg.run_dir is None:
        cfg.run_dir = _new_run_dir(cfg)
    summary = run_training(cfg)
    return TrainResult(
        run_dir=Path(summary["run_dir"]),
        algo=cfg.algo,
        env=cfg.env,
        seed=cfg.seed,
        episodes=int(summary["episodes"]),
        convergence_reward=float(summary["convergence_reward"]),
        convergence_duration=int(summary["convergence_duration"]),
        final_eval_return=float(summary["final_eval_return"]),
        trained=bool(summary["trained"]),
        teams=dict(summary.get("teams", {})),
        summary=summary,
        config=cfg,
    )


def train_config(
    config: TrainConfig | None = None,
    /,
    *,
    algo: str | None = None,
    env: str | Callable[..., Any] | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    run_dir: str | Path | None = None,
    env_options: Mapping[str, Any] | None = None,
    **settings: Any,
) -> TrainConfig:
    """The validated ``TrainConfig`` that ``train`` with these arguments runs (a new
    object; ``config`` is not changed), without running it."""
    given = _dotted(settings)
    for name, value in (("algo", algo), ("seed", seed), ("run_dir", run_dir)):
        if value is not None:
            _put(given, name, value, name)
    if episodes is not None:
        _put(given, "schedule.episodes", episodes, "episodes")
    if env is not None:
        _put(given, "env", _env_name(env), "env")
    if env_options is not None:
        _put(given, "env_option", _option_items(env_options), "env_options")
    base: dict[str, Any] = {}
    file = given.pop("config", None)
    if config is not None and file is not None:
        raise ValueError("give either a TrainConfig or config=FILE, not both")
    if file is not None:
        base = _flat(load_config_file(Path(file)).to_dict())
        base["config"] = str(file)
    elif config is not None:
        if not isinstance(config, TrainConfig):
            raise ValueError(
                f"config must be a TrainConfig (or pass settings by name), got "
                f"{type(config).__name__}"
            )
        base = _flat(config.to_dict())
    cfg = TrainConfig.from_settings({**base, **given})
    _check_read(cfg, [n for n in given if n not in base or base[n] != given[n]])
    for name in ("seeds", "resume", "checkpoint"):
        value = getattr(cfg, name)
        if value:
            how = (
                "call it once per seed (seed=...)"
                if name == "seeds"
                else "resume with mira train --resume RUN"
            )
            raise ValueError(f"{name}={value!r}: mira_marl.train makes one new run per call; {how}")
    cfg.validate()  # before a run directory is made for it
    return cfg


def load_policy(
    run_dir: str | Path,
    *,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
    deterministic: bool = True,
) -> Policy:
    """The trained policy of the run in ``run_dir`` (its newest intact checkpoint, or
    ``checkpoint``), acting deterministically unless ``deterministic=False``.

    ``trust_env``: the ``MODULE:FACTORY`` envs this may build (``--trust-env``). A run on
    such an env is refused without it, since building the env imports and runs the code
    the run's config.json names, and a run directory may come from someone else."""
    trusted = _trusted(trust_env)
    _check_trusted(Path(run_dir), trusted)
    return load_run_policy(Path(run_dir), checkpoint, trusted, deterministic=deterministic)


def export_policy(
    run_dir: str | Path,
    path: str | Path,
    *,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> Path:
    """Write the run's policy to ``path`` as plain data (``mira export RUN PATH``):
    ``torch.load(path, weights_only=True)`` reads it, ``load_exported`` acts with it."""
    return load_policy(run_dir, checkpoint=checkpoint, trust_env=trust_env).save(path)


# ----------------------------------------------------------------------------- helpers
def _dotted(settings: Mapping[str, Any]) -> dict[str, Any]:
    """``**settings`` by their dotted names: ``a__b`` is ``a.b``, and a group given as a
    dict (``masac={"hidden": (64,)}``) is its dotted settings."""
    groups = {n.split(".", 1)[0] for n in setting_types() if "." in n}
    out: dict[str, Any] = {}
    for key, value in settings.items():
        name = key.replace("__", ".")
        if name.replace("-", "_") in groups and isinstance(value, Mapping):
            for leaf, item in value.items():
                _put(out, resolve_setting(f"{name}.{leaf}"), item, f"{key}[{leaf!r}]")
        else:
            _put(out, resolve_setting(name), value, key)
    return out


def _put(out: dict[str, Any], name: str, value: Any, given_as: str) -> None:
    if name in out:
        raise ValueError(f"setting {name!r} is given twice (once as {given_as!r}); give it once")
    out[name] = value


def _flat(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict (``TrainConfig.to_dict``) as dotted settings."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and not prefix:
            out.update(_flat(value, f"{key}."))
        else:
            out[prefix + key] = value
    return out


def _env_name(env: Any) -> str:
    if isinstance(env, str):
        return env
    if isinstance(env, Path):
        raise ValueError(
            f"env must be a scenario name, 'MODULE:FACTORY' or a factory, got path {str(env)!r}"
        )
    return factory_name(env)


def _option_items(options: Mapping[str, Any]) -> list[str]:
    """``env_options`` as ``env_option``'s ``key=value`` items, each value written so that
    it reads back as itself (a Python literal)."""
    if not isinstance(options, Mapping):
        raise ValueError(
            f"env_options must be a dict of option -> value, got {type(options).__name__}"
        )
    items = []
    for key, value in options.items():
        if not isinstance(key, str) or not key.isidentifier():
            raise ValueError(f"env_options key {key!r} must be an option name (an identifier)")
        item = f"{key}={value!r}"
        try:
            same = parse_options([item]) == {key: value}
        except ValueError:
            same = False
        if not same:
            raise ValueError(
                f"env_options[{key!r}] = {value!r} is not recorded as itself; options must be "
                "Python literals (numbers, strings, bools, None, and lists, tuples or dicts of them)"
            )
        items.append(item)
    return items


def _check_read(cfg: TrainConfig, names: list[str]) -> None:
    """Refuse settings of an algorithm group that no algorithm of the run reads (e.g.
    ``mira.rollout_horizon`` with ``algo="masac"``): they would change nothing."""
    algos = [cfg.algo, *cfg.team_algos().values()] if cfg.algo in ALGORITHMS else []
    read = set().union(*(algo_groups(a) for a in algos)) if algos else set()
    unread = [n for n in names if setting_group(n) not in (*RUN_GROUPS, *read)]
    if algos and unread:
        readers = sorted(a for a in ALGORITHMS if setting_group(unread[0]) in algo_groups(a))
        raise ValueError(
            f"setting {unread[0]!r} is not read by algo {cfg.algo!r} (read by "
            f"{', '.join(readers)}); drop it or pick one of those algorithms"
        )


def _new_run_dir(cfg: TrainConfig) -> Path:
    """A new, empty directory under ``RUNS_ROOT`` named as ``mira train`` names a run
    (``<env>-<algo>-s<seed>-<time>``), with ``-2``, ``-3``, ... where that exists already
    (two calls in the same second): claimed by creating it, so no other call takes it."""
    env = re.sub(r"[^\w.-]+", "-", cfg.env)
    stem = f"{env}-{cfg.algo}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    RUNS_ROOT.mkdir(parents=True, exist_ok=True)
    for n in range(1, 10_000):
        path = RUNS_ROOT / (stem if n == 1 else f"{stem}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise ValueError(f"no free run directory name {stem}-N under {str(RUNS_ROOT)!r}")


def _check_trusted(run_dir: Path, trusted: list[str]) -> None:
    """The ``--trust-env`` rule in this API's words: a run whose config.json names a
    ``MODULE:FACTORY`` env loads only with ``trust_env`` naming it (``load_run_config``
    enforces it; a config.json that does not read is left to it to report)."""
    try:
        env = json.loads((run_dir / CONFIG_FILE).read_text()).get("env")
    except (OSError, ValueError, AttributeError):
        return
    if isinstance(env, str) and is_factory_name(env) and env not in trusted:
        raise ValueError(
            f"run {str(run_dir)!r} trains on env {env!r}, a MODULE:FACTORY: building it "
            "imports and runs that code, and a run directory may come from someone else, so "
            f"it is built only when allowed by name: trust_env=[{env!r}]"
        )


def _trusted(trust_env: Collection[str]) -> list[str]:
    if isinstance(trust_env, str):  # one factory, not its characters
        return [trust_env]
    return list(trust_env)
