"""The uniform random policy's episode return on each scenario, kept as data.

    python scripts/random_reference.py [--episodes 2000] [--seed 12345]
        [--envs predator_prey cooperative_navigation] [--actions continuous]
        [--nonstationary] [--prey-types TYPE ...] [--out results/random]

Runs the random policy (uniform actions over the action space, the warm-up's) for
``--episodes`` episodes per scenario at its default settings (predator-prey with the
default random prey), through ``evaluation.random_returns``, the measurement behind the
``random policy`` row of ``mira report`` (same seed by default, so the same numbers for
the same episode count). Writes, under ``--out``, ``episodes-<setting>.csv`` (one row per
episode: its return summed over the learning agents, as the training ``episodes.csv``
sums it) and ``summary.json``: per setting the mean, the population std (ddof 0), n, a
95% percentile-bootstrap interval of the mean, the standard error of a 100-episode mean
(the spread of a CR that has learned nothing), the settings, and the code's provenance.
``--actions discrete`` draws the Discrete(5) actions that COMA, MAAC and VDN train with
(and mpe2's own default) instead of the Box actions every other algorithm uses.
``--nonstationary`` measures predator-prey in the settings of ``mira reproduce --profile
nonstationary`` instead (``profiles.nonstationary_settings``: the mixture prey, the
switching prey, and the learning prey, which then acts randomly too), named
``predator_prey-<setting>``. ``--prey-types T ...`` also measures predator-prey against
each scripted prey type alone (``predator_prey-prey-<T>``: a crossplay cell's
reference). ``--against-prey RUN ...`` measures random predators against each
learning-prey run's trained prey (its final checkpoint, deterministic actions:
``team_crossplay.random_against_second_team``), named ``against-prey-<RUN name>``, and
their mean over the runs with a 95% t-interval as ``against-prey`` (the random reference
of a setting whose prey learns: the prey the predators ended up facing). A sweep stores
each learning-prey run's part in the run (``eval_random_against_prey.json``, at this
script's default episodes and seed) and ``keep_runs.py --evaluate`` keeps it, so kept
runs without checkpoints give the reference again; other settings need the checkpoint.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Literal

import torch

from mira_marl.analysis.stats import summarize
from mira_marl.analysis.team_crossplay import (
    RANDOM_EPISODES,
    RANDOM_SEED,
    random_against_second_team,
)
from mira_marl.core.provenance import provenance
from mira_marl.envs.scripted import SCRIPTED_POLICIES
from mira_marl.experiments.profiles import nonstationary_settings
from mira_marl.training import io
from mira_marl.training.config import TrainConfig
from mira_marl.training.evaluation import random_returns

SCENARIOS = ("predator_prey", "cooperative_navigation")
#: Episodes of a CR (its standard error is reported beside the per-episode spread).
CR_WINDOW = 100


#: The action kinds the random policy draws from (``--actions``).
ActionKind = Literal["continuous", "discrete"]


def acting_algo(actions: ActionKind) -> str:
    """An algorithm that takes ``actions`` (discrete or continuous); the random policy only
    borrows its action kind."""
    return "vdn" if actions == "discrete" else "masac"


def prey_type_settings(types: list[str], actions: ActionKind) -> dict[str, TrainConfig]:
    """Predator-prey against each scripted prey type alone (``prey_policy=TYPE``), named
    ``predator_prey-prey-<TYPE>``: the random team's reference for a crossplay cell."""
    algo = acting_algo(actions)
    return {
        f"predator_prey-prey-{t}": TrainConfig(
            env="predator_prey", algo=algo, actions=actions, env_option=[f"prey_policy={t}"]
        )
        for t in types
    }


def settings(envs: list[str], actions: ActionKind, nonstationary: bool) -> dict[str, TrainConfig]:
    """Setting name -> the config it runs in. The algorithm only fixes which action kinds
    are allowed (and, for the learning prey, that the prey is a learner); the random
    policy ignores it."""
    algo = acting_algo(actions)
    if not nonstationary:
        return {env: TrainConfig(env=env, algo=algo, actions=actions) for env in envs}
    return {
        f"predator_prey-{tag}": TrainConfig(
            env="predator_prey", algo=algo, actions=actions, **flags
        )
        for tag, flags in nonstationary_settings().items()
    }


def measure(cfg: TrainConfig, episodes: int, seed: int) -> tuple[list[float], dict]:
    ret = random_returns(cfg, episodes, seed)
    stats = summarize(ret.tolist())
    return ret.tolist(), {
        "n": stats["n"],
        "mean": stats["mean"],
        "std": stats["std"],
        "ci95_mean": [stats["ci_low"], stats["ci_high"]],
        "cr_se": float(ret.std(unbiased=True)) / CR_WINDOW**0.5,
        "settings": {
            "env": cfg.env,
            "env_option": list(cfg.env_option),  # empty: the scenario defaults
            "team_algo": list(cfg.team_algo),
            "max_cycles": cfg.schedule.max_cycles,
            "actions": cfg.actions,
            "seed": seed,
        },
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=RANDOM_EPISODES)
    p.add_argument("--seed", type=int, default=RANDOM_SEED)
    p.add_argument("--envs", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    p.add_argument("--actions", default="continuous", choices=("continuous", "discrete"))
    p.add_argument("--nonstationary", action="store_true")
    p.add_argument(
        "--prey-types",
        nargs="+",
        default=[],
        metavar="TYPE",
        help="also predator-prey against each of these scripted prey types alone",
    )
    p.add_argument(
        "--against-prey",
        nargs="+",
        type=Path,
        default=[],
        metavar="RUN",
        help="learning-prey run directories: random predators against each one's trained prey",
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("results/random"))
    args = p.parse_args(argv)
    if args.episodes < 2:
        p.error("--episodes must be >= 2")
    allowed = sorted(SCRIPTED_POLICIES)
    bad = [t for t in args.prey_types if t not in SCRIPTED_POLICIES]
    if bad:
        p.error(f"--prey-types: unknown prey types {bad}; allowed: {allowed}")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    result: dict = {
        "command": shlex.join(["python", "scripts/random_reference.py", *(argv or sys.argv[1:])]),
        "provenance": provenance(),
        "what": (
            "uniform random actions for every learner (and for a learning team's agents); "
            "return per episode summed over the learning agents (the first team's where "
            "teams compete)"
        ),
        "settings": {},
    }
    todo = settings(args.envs, args.actions, args.nonstationary)
    todo |= prey_type_settings(args.prey_types, args.actions)
    for name, cfg in todo.items():
        returns, summary = measure(cfg, args.episodes, args.seed)
        rows = [{"episode": i + 1, "return": r} for i, r in enumerate(returns)]
        io.write_csv(args.out / f"episodes-{name}.csv", rows, ("episode", "return"))
        result["settings"][name] = summary
        lo, hi = summary["ci95_mean"]
        print(
            f"{name}: {summary['mean']:.2f} +- {summary['std']:.2f} per episode "
            f"(n {summary['n']}, 95% CI of the mean [{lo:.2f}, {hi:.2f}], "
            f"SE of a {CR_WINDOW}-episode mean {summary['cr_se']:.2f})"
        )
    if args.against_prey:
        # Each run's part as the sweep stored it in the run (the same settings: reused; a
        # kept run has no checkpoint), else made from its final checkpoint and stored.
        try:
            against = random_against_second_team(
                args.against_prey, episodes=args.episodes, seed=args.seed, stored=True
            )
        except ValueError as e:  # not a two-team run, another game, no checkpoint
            p.exit(2, f"random_reference: --against-prey: {e}\n")
        for row in against["runs"]:
            name = f"against-prey-{Path(row['run']).name}"
            returns = row.pop("returns")
            rows = [{"episode": i + 1, "return": r} for i, r in enumerate(returns)]
            io.write_csv(args.out / f"episodes-{name}.csv", rows, ("episode", "return"))
            stats = summarize(returns)
            result["settings"][name] = {**row, "ci95_mean": [stats["ci_low"], stats["ci_high"]],
                                        "std": stats["std"]}  # fmt: skip
            print(f"{name}: {row['mean']:.2f} +- {stats['std']:.2f} per episode (n {row['n']})")
        result["settings"]["against-prey"] = {
            k: against[k]
            for k in ("env", "env_option", "episodes", "seed", "mean", "ci_low", "ci_high")
        } | {"runs": len(against["runs"]), "ci_over": "runs (t-interval)"}
        print(
            f"against-prey: {against['mean']:.2f} [{against['ci_low']:.2f}, "
            f"{against['ci_high']:.2f}] over {len(against['runs'])} run(s)"
        )
    io.write_json(args.out / "summary.json", result)
    return result


if __name__ == "__main__":
    main()
