"""Trained predators against other prey: the crossplay matrix and adaptation after a switch.

* ``crossplay``: the mean episode return (95% CI) of each trained team against each prey
  type, including types it never met in training;
* ``adaptation``: against a prey whose hidden type switches every K steps, the reward per
  step over the K steps after a switch, next to the same steps against a prey that keeps
  its type, and how many steps the team takes to get back to that level.

A *team* is one label with one or more run directories (seeds). With two or more runs
the CI is a t-interval over the runs' means (seeds are the unit); with one run, over its
evaluation episodes. Every output records the provenance of the code that made it.

``evaluate_sweep`` runs both on a non-stationarity sweep's teams (``mira sweep`` when the
sweep ends) and stores them in the sweep directory, where ``mira report`` reads them: the
report itself evaluates nothing.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mira_marl.analysis import team_crossplay as tc
from mira_marl.analysis.report import (
    ADAPTATION_DIR,
    ADAPTATION_TAG,
    CROSSPLAY_DIR,
    CROSSPLAY_TAG,
    interval_text,
    load_runs,
    read_json_object,
    tag_teams,
    team_trials,
)
from mira_marl.analysis.run_evals import stored_run_evaluation
from mira_marl.core.config_options import parse_options
from mira_marl.core.provenance import provenance
from mira_marl.envs import is_factory_name, scenario_options
from mira_marl.envs.scenarios.predator_prey import DEFAULT_PREY_POOL
from mira_marl.envs.scripted import MIXTURE, SCRIPTED_POLICIES
from mira_marl.experiments.keep import RUN_ADAPTATION, RUN_AGAINST_PREY, RUN_CROSSPLAY
from mira_marl.experiments.sweep import load_manifest
from mira_marl.training import io
from mira_marl.training.evaluation import (
    eval_envs,
    load_policy,
    load_run_config,
    prey_overrides,
    rollout_steps,
)
from mira_marl.training.metrics import t_interval
from mira_marl.training.plots import pyplot, save_figure

#: Evaluation episodes per run and prey type of a sweep's stored crossplay (its adaptation
#: takes at least as many): what the report evaluated with when it still ran them.
SWEEP_EPISODES = 64
#: Evaluation episodes per run of a sweep's stored adaptation, at least.
ADAPTATION_EPISODES = 64
#: Steps between a switching prey's switches where its settings name none.
DEFAULT_SWITCH = 10


def parse_teams(
    items: Sequence[str], trust_env: Collection[str] = ()
) -> list[tuple[str, list[Path]]]:
    """``["mira=runs/a", "mira=runs/b", "runs/c"]`` -> teams in first-seen order; a bare
    run directory is labelled with its algorithm (its config read as ``load_run_config``
    reads it, ``trust_env`` the factories allowed)."""
    teams: dict[str, list[Path]] = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not sep:
            path, label = item, load_run_config(Path(item), trust_env).algo
        if not label or not path:
            raise ValueError(f"team {item!r} must be RUN_DIR or LABEL=RUN_DIR")
        teams.setdefault(label, []).append(Path(path))
    if not teams:
        raise ValueError("give at least one run directory")
    return list(teams.items())


def trained_prey(cfg) -> tuple[str, ...]:
    """The prey types a run met in training (its pool for a mixture)."""
    return _trained(cfg.env, cfg.env_option)


def _trained(env: str, env_option: Sequence[str]) -> tuple[str, ...]:
    opts = {**scenario_options(env), **parse_options(env_option)}
    policy = opts.get("prey_policy")
    if policy == MIXTURE:
        pool = opts.get("prey_pool") or DEFAULT_PREY_POOL
        return tuple(p.strip() for p in pool.split(",")) if isinstance(pool, str) else tuple(pool)
    return (str(policy),) if policy is not None else ("learning",)


def _check_prey_types(types: Sequence[str]) -> None:
    allowed = sorted([*SCRIPTED_POLICIES, MIXTURE])
    bad = [t for t in types if t not in allowed]
    if not types or bad:
        raise ValueError(f"prey types must be one or more of {allowed}, got {list(types)}")


def _check_prey_run(cfg, run_dir: Path) -> None:
    # A MODULE:FACTORY env (allowed with --trust-env) has no scripted prey to swap either.
    if is_factory_name(cfg.env):
        raise ValueError(
            f"run {str(run_dir)!r} trains on {cfg.env!r}, a PettingZoo factory env, which "
            "has no prey to swap and one learning team: crossplay replaces predator_prey's "
            "scripted prey by other types, or plays two learning teams of different runs "
            "against each other; evaluate this run with mira eval"
        )
    if "prey_policy" not in scenario_options(cfg.env):
        raise ValueError(
            f"run {str(run_dir)!r} trains on {cfg.env!r}, which has no prey; "
            f"crossplay and adaptation need predator_prey runs"
        )


def _prey_for(algo: Any, cfg: Any, kind: str) -> dict[str, Any] | None:
    """The scenario options that make a run's prey play ``kind``. An algorithm that acts
    on the prey's hidden type (``Capabilities.hidden_input``: the ``masac-oracle``
    control) is told it through a mixture of that one type, which names it, so that the
    oracle's input is the type's own; it has no input for a type outside the pool it
    trained against, nor for a mixture holding one, and then there is nothing to play
    (None)."""
    caps = getattr(algo, "capabilities", None)
    if caps is None or not caps.hidden_input:
        return prey_overrides(kind)
    pool = trained_prey(cfg)
    if kind == MIXTURE:
        return None if set(DEFAULT_PREY_POOL) - set(pool) else prey_overrides(kind)
    if kind not in pool:
        return None
    return {"prey_policy": MIXTURE, "prey_pool": (kind,), "prey_switch": 0}


def crossplay_run(
    run_dir: Path,
    prey_types: Sequence[str],
    *,
    episodes: int = 100,
    seed: int = 0,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """One run against each prey type: ``returns[kind]``, its ``episodes`` returns
    (deterministic actions, the same evaluation envs for every run: ``seed``), or None
    where it cannot play ``kind`` (an oracle against a type outside its training pool);
    ``seen``, the types it met in training; the checkpoint it was made from."""
    _check_prey_types(prey_types)
    cfg, algo, path = load_policy(run_dir, checkpoint, trust_env)
    _check_prey_run(cfg, run_dir)
    returns: dict[str, list[float] | None] = {}
    for kind in prey_types:
        overrides = _prey_for(algo, cfg, kind)
        if overrides is None:  # an oracle has no input for a type it never met
            returns[kind] = None
            continue
        torch.manual_seed(seed)
        env = eval_envs(cfg, min(episodes, 256), seed, overrides)
        reward, _ = rollout_steps(algo, env, episodes)
        returns[kind] = reward.sum(1).double().tolist()  # [episodes]
    return {
        "kind": "crossplay_run",
        "episodes": episodes,
        "seed": seed,
        "checkpoint": path.name,
        "seen": list(trained_prey(cfg)),
        "returns": returns,
    }


def crossplay_table(
    teams: Sequence[tuple[str, Sequence[dict[str, Any]]]],
    prey_types: Sequence[str],
    *,
    episodes: int,
    seed: int = 0,
) -> dict[str, Any]:
    """The crossplay matrix from each team's runs' ``crossplay_run`` results: per team and
    prey type the mean return with a 95% t-interval over the runs' means (over one run's
    episodes where the team has one run)."""
    rows = []
    for label, evals in teams:
        seen = {kind for e in evals for kind in e["seen"]}
        # [runs, types]; NaN where a run cannot play the type
        per_run = np.array(
            [
                [
                    math.nan if e["returns"][k] is None else np.mean(e["returns"][k])
                    for k in prey_types
                ]
                for e in evals
            ]
        )
        for j, kind in enumerate(prey_types):
            playable = not np.isnan(per_run[:, j]).any()
            if not playable:
                mean = lo = hi = math.nan
                unit = "seeds" if len(evals) >= 2 else "episodes"
            elif len(evals) >= 2:
                mean, lo, hi = t_interval(per_run[:, j])
                unit = "seeds"
            else:
                mean, lo, hi = t_interval(np.array(evals[0]["returns"][kind]))
                unit = "episodes"
            rows.append(
                {
                    "team": label,
                    "prey": kind,
                    "seen_in_training": kind in seen,
                    "playable": playable,
                    "mean": mean,
                    "ci_low": lo,
                    "ci_high": hi,
                    "runs": len(evals),
                    "episodes": episodes,
                    "ci_over": unit,
                }
            )
    return {"kind": "crossplay", "prey_types": list(prey_types), "rows": rows, "seed": seed}


def crossplay(
    teams: Sequence[tuple[str, Sequence[Path]]],
    prey_types: Sequence[str],
    *,
    episodes: int = 100,
    seed: int = 0,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """Mean return (95% CI) of every team against every prey type (``trust_env``: the
    ``MODULE:FACTORY`` envs the runs' config.json may build, see ``load_run_config``). A
    cell a team cannot play (an oracle against a type outside its training pool) has
    ``playable`` False and NaN numbers."""
    _check_prey_types(prey_types)
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2, got {episodes}")

    def one(run_dir: Path) -> dict[str, Any]:
        return crossplay_run(
            run_dir, prey_types, episodes=episodes, seed=seed, checkpoint=checkpoint,
            trust_env=trust_env,
        )  # fmt: skip

    evals = per_team(teams, one)
    return crossplay_table(evals, prey_types, episodes=episodes, seed=seed)


def adaptation_run(
    run_dir: Path,
    pool: Sequence[str],
    switch: int,
    *,
    episodes: int = 256,
    seed: int = 0,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """One run's reward per step after each switch (``adaptation``): the curve and its
    no-switch reference over the K steps, the K steps before, the deficit, and each
    episode's mean reward after a switch and in the reference."""
    cfg, algo, path = load_policy(run_dir, checkpoint, trust_env)
    _check_prey_run(cfg, run_dir)
    t_len = cfg.schedule.max_cycles
    starts = [s for s in range(switch, t_len, switch) if s + switch <= t_len]
    if not starts:
        raise ValueError(
            f"switch={switch} leaves no switch with {switch} steps on both sides in "
            f"episodes of {t_len} steps; use switch <= {t_len // 2}"
        )
    opts = {"prey_policy": MIXTURE, "prey_pool": tuple(pool)}
    got = {}
    for name, k in (("switched", switch), ("reference", 0)):
        torch.manual_seed(seed)
        env = eval_envs(cfg, min(episodes, 256), seed, {**opts, "prey_switch": k})
        got[name], _ = rollout_steps(algo, env, episodes)
    idx = torch.tensor(starts)[:, None] + torch.arange(switch)[None]  # [S, K]
    post = got["switched"][:, idx].double()  # [B, S, K]
    ref = got["reference"][:, idx].double()
    pre_idx = torch.tensor(starts)[:, None] - torch.arange(1, switch + 1)[None]
    return {
        "kind": "adaptation_run",
        "pool": list(pool),
        "switch": switch,
        "episodes": episodes,
        "seed": seed,
        "checkpoint": path.name,
        "pre": float(got["switched"][:, pre_idx].double().mean()),
        "curve": post.mean((0, 1)).tolist(),  # [K]
        "reference": ref.mean((0, 1)).tolist(),  # [K]
        "deficit": float(ref.mean() - post.mean()),
        "post_episodes": post.mean((1, 2)).tolist(),  # [B]
        "reference_episodes": ref.mean((1, 2)).tolist(),  # [B]
    }


def adaptation_table(
    teams: Sequence[tuple[str, Sequence[dict[str, Any]]]],
    pool: Sequence[str],
    switch: int,
    *,
    episodes: int,
    seed: int = 0,
) -> dict[str, Any]:
    """The adaptation of every team from its runs' ``adaptation_run`` results: the mean
    curves, and the deficit with a 95% t-interval over the runs (over one run's episodes,
    post against reference, where the team has one run)."""
    out_teams = []
    for label, evals in teams:
        curve = np.mean([e["curve"] for e in evals], 0)
        ref = np.mean([e["reference"] for e in evals], 0)
        if len(evals) >= 2:
            deficit, lo, hi = t_interval(np.array([e["deficit"] for e in evals]))
            unit = "seeds"
        else:
            p = np.array(evals[0]["post_episodes"])
            q = np.array(evals[0]["reference_episodes"])
            deficit = float(q.mean() - p.mean())
            half = 1.96 * math.sqrt(p.var(ddof=1) / p.size + q.var(ddof=1) / q.size)
            lo, hi, unit = deficit - half, deficit + half, "episodes"
        out_teams.append(
            {
                "team": label,
                "runs": len(evals),
                "curve": curve.tolist(),
                "reference": ref.tolist(),
                "pre": float(np.mean([e["pre"] for e in evals])),
                "deficit": deficit,
                "ci_low": lo,
                "ci_high": hi,
                "ci_over": unit,
                "recovery_steps": recovery_steps(curve, ref),
            }
        )
    return {
        "kind": "adaptation",
        "pool": list(pool),
        "switch": switch,
        "episodes": episodes,
        "seed": seed,
        "teams": out_teams,
    }


def _check_adaptation(pool: Sequence[str], switch: int) -> None:
    _check_prey_types(pool)
    if MIXTURE in pool or len(pool) < 2 or len(set(pool)) != len(pool):
        raise ValueError(f"pool must be two or more distinct prey types, got {list(pool)}")
    if isinstance(switch, bool) or not isinstance(switch, int) or switch < 1:
        raise ValueError(f"switch must be an integer >= 1, got {switch!r}")


def adaptation(
    teams: Sequence[tuple[str, Sequence[Path]]],
    pool: Sequence[str],
    switch: int,
    *,
    episodes: int = 256,
    seed: int = 0,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """Reward per step after a switch of the prey's hidden type, against a prey that keeps it.

    Each team plays a mixture of ``pool`` switching every ``switch`` steps, and the same
    mixture without switches (the reference: the same steps of the episode, a prey of a
    stable type). For every switch at step s with a full window on both sides:

    * ``curve[k]``: mean reward per step at s + k, k = 0..K-1; ``reference[k]`` the same
      steps without switches; ``pre``: the mean over the K steps before the switch;
    * ``deficit``: mean of ``reference - curve`` over the K steps (reward lost to the
      switch per step), with a 95% CI;
    * ``recovery_steps``: the first k from which the 3-step moving average of ``curve``
      reaches that of ``reference`` (K: not within the window).

    ``trust_env``: as for ``crossplay``.
    """
    _check_adaptation(pool, switch)

    def one(run_dir: Path) -> dict[str, Any]:
        return adaptation_run(
            run_dir, pool, switch, episodes=episodes, seed=seed, checkpoint=checkpoint,
            trust_env=trust_env,
        )  # fmt: skip

    evals = per_team(teams, one)
    return adaptation_table(evals, pool, switch, episodes=episodes, seed=seed)


def per_team(
    teams: Sequence[tuple[str, Sequence[Any]]], evaluate: Callable[[Any], dict[str, Any]]
) -> list[tuple[str, list[dict[str, Any]]]]:
    """``evaluate`` applied to every run of every labelled team, labels kept."""
    return [(label, [evaluate(r) for r in runs]) for label, runs in teams]


def evaluate_sweep(
    sweep_dir: Path, *, episodes: int | None = None, trust_env: Collection[str] = ()
) -> list[Path]:
    """Store a non-stationarity sweep's evaluations, made from its finished intact runs,
    where ``mira report`` reads them: the crossplay of the teams trained against the
    mixture prey (``report.CROSSPLAY_TAG``) with every prey type, in
    ``SWEEP_DIR/crossplay/``, and the adaptation of those trained against the switching
    prey (``report.ADAPTATION_TAG``) in ``SWEEP_DIR/adaptation/``. Each run's own part is
    stored in its directory first (``RUN_CROSSPLAY``, ``RUN_ADAPTATION``) and reused where
    it was made with the same settings, so kept runs (tables and these files, no
    checkpoints) give the same evaluations again. An evaluation stored from the same runs
    and settings is kept. ``episodes``: per run and prey type (default
    ``SWEEP_EPISODES``; the adaptation takes at least ``ADAPTATION_EPISODES``);
    ``trust_env``: as for ``crossplay``. Returns the Markdown files written."""
    sweep_dir = Path(sweep_dir)
    episodes = SWEEP_EPISODES if episodes is None else episodes
    trials = load_manifest(sweep_dir)[1]
    two_teams = any("--team_algo" in t.args() for t in trials)
    if not {t.tag for t in trials} & {CROSSPLAY_TAG, ADAPTATION_TAG} and not two_teams:
        return []  # nothing to evaluate: the runs are not read
    runs = [r for r in load_runs(sweep_dir)[0] if not r.damage]
    written = []
    for r in runs:  # a run whose opponents learn: its random reference, in the run
        if r.config.get("team_algo"):
            stored_against_prey(r.run_dir, trust_env)
    teams = tag_teams(runs, CROSSPLAY_TAG)
    if teams:
        # Every type of the scenario's default pool, and the types the teams trained
        # against where those are others (a sweep on another pool).
        types = crossplay_types([r.config for _, group in teams for r in group])
        sources = {"trials": team_trials(teams), "episodes": episodes, "prey_types": types}
        if _stored_sources(sweep_dir, CROSSPLAY_DIR) != sources:
            evals = per_team(
                teams, lambda r: stored_crossplay(r.run_dir, types, episodes, trust_env)
            )
            result = crossplay_table(evals, types, episodes=episodes)
            out = sweep_dir / CROSSPLAY_DIR
            written.append(write_crossplay({**result, "sources": sources}, out))
    teams = tag_teams(runs, ADAPTATION_TAG)
    if teams:
        # The setting's prey: every run of the tag trained with the same options.
        sample = next(r for r in runs if r.trial.tag == ADAPTATION_TAG)
        pool, switch = switching_prey(sample.config)
        n = max(episodes, ADAPTATION_EPISODES)
        sources = {"trials": team_trials(teams), "episodes": n, "pool": pool, "switch": switch}
        if _stored_sources(sweep_dir, ADAPTATION_DIR) != sources:
            evals = per_team(
                teams, lambda r: stored_adaptation(r.run_dir, pool, switch, n, trust_env)
            )
            res = adaptation_table(evals, pool, switch, episodes=n)
            out = sweep_dir / ADAPTATION_DIR
            written.append(write_adaptation({**res, "sources": sources}, out))
    return written


def evaluate_run(
    run_dir: Path,
    tag: str,
    *,
    episodes: int | None = None,
    trust_env: Collection[str] = (),
) -> list[str]:
    """A finished run's own part of ``evaluate_sweep``, stored in its directory, with the
    settings ``evaluate_sweep`` gives it where the sweep's runs share their prey pool
    (then the sweep's evaluation reuses it): the crossplay of a run of ``CROSSPLAY_TAG``,
    the adaptation of one of ``ADAPTATION_TAG``, the random reference of one whose
    opponents learn. ``mira sweep --keep`` calls it as each trial finishes, so a sweep
    whose directory does not last keeps every finished run's evaluations. Returns the
    names of the files it stored or found."""
    episodes = SWEEP_EPISODES if episodes is None else episodes
    run_dir = Path(run_dir)
    config = read_json_object(run_dir / "config.json")
    needed = run_evaluations(tag, bool(config.get("team_algo")))
    if RUN_AGAINST_PREY in needed:
        stored_against_prey(run_dir, trust_env)
    if RUN_CROSSPLAY in needed:
        stored_crossplay(run_dir, crossplay_types([config]), episodes, trust_env)
    if RUN_ADAPTATION in needed:
        pool, switch = switching_prey(config)
        stored_adaptation(run_dir, pool, switch, max(episodes, ADAPTATION_EPISODES), trust_env)
    return needed


def run_evaluations(tag: str, opponents_learn: bool) -> list[str]:
    """The evaluation files ``evaluate_run`` stores in a run of setting ``tag``: the
    random reference where its opponents learn (a ``team_algo``), the crossplay in the
    mixture setting, the adaptation in the switching one."""
    needed = [RUN_AGAINST_PREY] if opponents_learn else []
    if tag == CROSSPLAY_TAG:
        needed.append(RUN_CROSSPLAY)
    elif tag == ADAPTATION_TAG:
        needed.append(RUN_ADAPTATION)
    return needed


def crossplay_types(configs: Sequence[dict[str, Any]]) -> list[str]:
    """The prey types a sweep's crossplay plays: the scenario's default pool, then the
    scripted types the runs (their config.json) trained against, in order."""
    trained = [
        t
        for c in configs
        for t in _trained(c["env"], c.get("env_option", []))
        if t in SCRIPTED_POLICIES
    ]
    return list(dict.fromkeys([*DEFAULT_PREY_POOL, *trained]))


def switching_prey(config: dict[str, Any]) -> tuple[list[str], int]:
    """The pool and switch interval of a switching-prey run (its config.json)."""
    opts = parse_options(config.get("env_option", []))
    pool = list(opts.get("prey_pool") or DEFAULT_PREY_POOL)
    switch = int(opts.get("prey_switch", 0)) or DEFAULT_SWITCH
    _check_adaptation(pool, switch)
    return pool, switch


def stored_crossplay(
    run_dir: Path, types: Sequence[str], episodes: int, trust_env: Collection[str]
) -> dict[str, Any]:
    """The run's ``crossplay_run`` against ``types``, stored in it (``RUN_CROSSPLAY``)."""
    want: dict[str, Any] = {"episodes": episodes, "seed": 0}

    def make(path: Path) -> dict[str, Any]:
        return crossplay_run(path, types, episodes=episodes, trust_env=trust_env)

    return stored_run_evaluation(run_dir, RUN_CROSSPLAY, want, make, types)


def stored_adaptation(
    run_dir: Path, pool: Sequence[str], switch: int, episodes: int, trust_env: Collection[str]
) -> dict[str, Any]:
    """The run's ``adaptation_run``, stored in it (``RUN_ADAPTATION``)."""
    want = {"episodes": episodes, "seed": 0, "pool": list(pool), "switch": switch}

    def make(path: Path) -> dict[str, Any]:
        return adaptation_run(path, pool, switch, episodes=episodes, trust_env=trust_env)

    return stored_run_evaluation(run_dir, RUN_ADAPTATION, want, make)


def stored_against_prey(run_dir: Path, trust_env: Collection[str]) -> dict[str, Any]:
    """Random predators against the run's trained prey (its random reference, what
    ``scripts/random_reference.py --against-prey`` reports), stored in it
    (``RUN_AGAINST_PREY``; it needs the final checkpoint to be made)."""
    return tc.random_against_second_team(
        [run_dir], episodes=tc.RANDOM_EPISODES, trust_env=trust_env, stored=True
    )


def _stored_sources(sweep_dir: Path, name: str) -> Any:
    """What a stored evaluation was made from (None: nothing stored, or unreadable)."""
    path = sweep_dir / name / f"{name}.json"
    try:
        return read_json_object(path).get("sources") if path.exists() else None
    except ValueError:  # damaged: made again
        return None


def recovery_steps(curve: np.ndarray, reference: np.ndarray, width: int = 3) -> int:
    """First k from which the ``width``-step moving average of ``curve`` stays at or above
    that of ``reference``; ``len(curve)`` if it never does."""
    k = len(curve)
    w = min(width, k)
    kernel = np.ones(w) / w
    gap = np.convolve(np.asarray(curve) - np.asarray(reference), kernel, mode="full")[
        w - 1 : k + w - 1
    ]
    # The moving average over steps k..k+w-1 (truncated at the end).
    ok = gap >= 0
    for i in range(k):
        if ok[i:].all():
            return i
    return k


def write_crossplay(result: dict[str, Any], out: Path) -> Path:
    """``crossplay.md``, ``crossplay.csv``, ``crossplay.json`` and ``crossplay.png`` (heatmap)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, types = result["rows"], result["prey_types"]
    teams = list(dict.fromkeys(r["team"] for r in rows))
    cell = {(r["team"], r["prey"]): r for r in rows}
    io.write_csv(out / "crossplay.csv", rows, tuple(rows[0]))
    io.write_json(out / "crossplay.json", {**result, "provenance": provenance()})
    lines = [
        "# Crossplay: mean episode return (95% CI) against each prey type",
        "",
        "`*`: a type the team met in training. CI over "
        + ", ".join(sorted({f"{r['ci_over']}" for r in rows}))
        + f"; {rows[0]['episodes']} episodes per run and type, deterministic actions.",
        "",
        "| team | " + " | ".join(types) + " |",
        "| --- | " + " | ".join("---" for _ in types) + " |",
    ]
    for team in teams:
        cells = []
        for kind in types:
            r = cell[(team, kind)]
            mark = "*" if r["seen_in_training"] else ""
            cells.append(interval_text(r["mean"], r["ci_low"], r["ci_high"]) + mark)
        lines.append(
            f"| {team} ({cell[(team, types[0])]['runs']} runs) | " + " | ".join(cells) + " |"
        )
    lines += ["", f"Provenance: {json.dumps(provenance())}", ""]
    io.atomic_write_text(out / "crossplay.md", "\n".join(lines))  # never through a link
    _heatmap(teams, types, cell, out / "crossplay.png")
    return out / "crossplay.md"


def _heatmap(teams, types, cell, path: Path) -> None:
    plt = pyplot()
    grid = np.array([[cell[(t, k)]["mean"] for k in types] for t in teams])
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(types), 1.0 + 0.6 * len(teams)))
    im = ax.imshow(grid, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(types)), types)
    ax.set_yticks(range(len(teams)), teams)
    for i, t in enumerate(teams):
        for j, k in enumerate(types):
            r = cell[(t, k)]
            half = (r["ci_high"] - r["ci_low"]) / 2 if not math.isnan(r["ci_low"]) else math.nan
            text = "n/a" if math.isnan(r["mean"]) else f"{r['mean']:.0f}"
            text += "" if math.isnan(half) else f"\n±{half:.0f}"
            text += "*" if r["seen_in_training"] else ""
            ax.text(j, i, text, ha="center", va="center", color="w", fontsize=8)
    ax.set_xlabel("prey type (*: seen in training)")
    ax.set_title("mean episode return")
    fig.colorbar(im, ax=ax)
    save_figure(fig, path)


def write_adaptation(result: dict[str, Any], out: Path) -> Path:
    """``adaptation.md``, ``adaptation.json`` and ``adaptation.png`` (curves)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    io.write_json(out / "adaptation.json", {**result, "provenance": provenance()})
    k = result["switch"]
    lines = [
        f"# Adaptation after a switch of the prey's type (every {k} steps, pool "
        f"{', '.join(result['pool'])})",
        "",
        "Deficit: reward per step lost over the K steps after a switch, against the same "
        "steps with a prey that keeps its type (95% CI). Recovery: steps until the 3-step "
        "moving average is back at the reference (K: not within the window).",
        "",
        "| team | runs | reward/step before | deficit | recovery steps |",
        "| --- | --- | --- | --- | --- |",
    ]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, team in enumerate(result["teams"]):
        color = f"C{i}"
        rec = team["recovery_steps"]
        lines.append(
            f"| {team['team']} | {team['runs']} | {team['pre']:.2f} | "
            f"{interval_text(team['deficit'], team['ci_low'], team['ci_high'])} | "
            f"{rec if rec < k else f'>= {k}'} |"
        )
        ax.plot(range(k), team["curve"], color=color, label=f"{team['team']} (switch)")
        ax.plot(
            range(k), team["reference"], color=color, ls="--", label=f"{team['team']} (no switch)"
        )
    ax.set_xlabel("steps after the switch")
    ax.set_ylabel("reward per step")
    ax.legend(fontsize=7)
    save_figure(fig, out / "adaptation.png")
    lines += ["", f"Provenance: {json.dumps(provenance())}", ""]
    io.atomic_write_text(out / "adaptation.md", "\n".join(lines))  # never through a link
    return out / "adaptation.md"
