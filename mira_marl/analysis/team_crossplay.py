"""Team against team: trained runs of a two-team game playing each other's sides.

In a competitive run (a PettingZoo env such as ``simple_adversary_v3``, or predator_prey
with a learning prey) every run trains both teams. ``team_crossplay`` puts the first
team of one run against the second team of another: for labels A and B, cell (A, B) is
A's first team (e.g. the adversary) playing B's second team (the good agents), and it
reports each team's mean episode return. The diagonal is each label against itself
(each run with its own partner); off the diagonal a team meets partners it never trained
with, which is how far its policy generalises beyond its co-learner.

A label with several runs (seeds) plays every pairing of its runs with the other label's;
the 95% CI is a t-interval over those pairings' means (a run appears in several pairings,
so the interval is a guide, not an independent-sample one), and over the episodes where
there is only one pairing. Episodes are deterministic (greedy actions) and every pairing
sees the same env seeds.

Acting: each run's algorithm acts for every learner from the full observation, as in its
own training, and the joint action takes the first team's rows from one run and the
second team's from the other. A MIRA reading with ``mira.history_others=true`` reads its
own proposals for the other team's past actions here, not the actions played.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mira_marl.algos.base import Acting, Algorithm, act_in
from mira_marl.analysis.report import interval_text
from mira_marl.analysis.run_evals import stored_run_evaluation
from mira_marl.core.config_options import parse_options
from mira_marl.core.provenance import provenance
from mira_marl.envs.vec_env import VecEnv
from mira_marl.experiments.keep import RUN_AGAINST_PREY
from mira_marl.training import io
from mira_marl.training.config import TrainConfig
from mira_marl.training.evaluation import RandomPolicy, eval_envs, load_policy
from mira_marl.training.metrics import t_interval
from mira_marl.training.plots import pyplot, save_figure
from mira_marl.training.runner import evaluate_agents, team_returns


class TwoTeams:
    """Acts as ``first`` for the agents where ``mask`` is set and as ``second`` for the
    rest (an ``Acting`` for ``evaluate_agents``). Both act on every step, so each keeps
    its own act state (histories, held latents) as it would in its own run."""

    def __init__(self, first: Acting, second: Acting, mask: torch.Tensor, env: VecEnv):
        self.first, self.second, self.env = first, second, env
        self.mask = mask  # [N] bool: the first team's agents

    def act(self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = True):
        a = act_in(self.first, self.env, obs, state, deterministic)  # [E, N, ...]
        b = act_in(self.second, self.env, obs, state, deterministic)
        rows = self.mask.view(1, -1, *([1] * (a.dim() - 2))).to(a.device)
        return torch.where(rows, a, b)

    def act_state(self) -> Any:
        return self.first.act_state(), self.second.act_state()

    def load_act_state(self, state: Any) -> None:
        self.first.load_act_state(state[0])
        self.second.load_act_state(state[1])

    def reset_episodes(self, done: torch.Tensor) -> None:
        self.first.reset_episodes(done)
        self.second.reset_episodes(done)


def game_of(cfg: TrainConfig, env: VecEnv) -> dict[str, Any]:
    """What two runs must share to play each other: the env, its options, the learners,
    their teams and what the networks read and write."""
    return {
        "env": cfg.env,
        "env_option": parse_options(cfg.env_option),
        "max_cycles": cfg.schedule.max_cycles,
        "agents": list(env.agents),
        "teams": env.learner_teams(),
        "obs_dims": list(env.obs_dims),
        "action_dim": env.action_dim,
        "continuous_actions": env.continuous_actions,
    }


def learner_teams(cfg: TrainConfig) -> list[str]:
    """The team of each of the run's learners (several: a competitive run)."""
    env = eval_envs(cfg, 1, 0)
    teams = env.learner_teams()
    env.close()
    return teams


def two_teams(cfg: TrainConfig, run_dir: Path) -> tuple[list[str], list[str]]:
    """The run's learners' teams (one name per learner) and its two team names, or a
    one-line error where the run is not a two-team game."""
    teams = learner_teams(cfg)
    names = list(dict.fromkeys(teams))
    if len(names) != 2:
        raise ValueError(
            f"run {str(run_dir)!r} has {len(names)} learning team(s) ({', '.join(names)}); "
            "team-against-team crossplay needs exactly two (agents are put on teams by "
            "their name without a trailing _<number>, or by --env_team AGENT=TEAM)"
        )
    return teams, names


def _check_same_game(game: dict[str, Any], this: dict[str, Any], run_dir: Path, fix: str) -> None:
    """A one-line error naming what differs where ``run_dir``'s game (``game_of``) is not
    the first run's; ``fix`` says what the runs must share."""
    if this != game:
        diff = sorted(k for k in game if game[k] != this[k])
        raise ValueError(
            f"run {str(run_dir)!r} plays another game than the first run "
            f"({', '.join(diff)} differ); {fix}"
        )


def _load(
    teams: Sequence[tuple[str, Sequence[Path]]], checkpoint: str | None, trust_env
) -> tuple[dict[str, list[Algorithm]], TrainConfig, dict[str, Any]]:
    """Every run's algorithm by label, the first run's config and the game they share."""
    loaded: dict[str, list[Algorithm]] = {}
    first_cfg: TrainConfig | None = None
    game: dict[str, Any] | None = None
    for label, runs in teams:
        for run_dir in runs:
            cfg, algo, _ = load_policy(run_dir, checkpoint, trust_env)
            env = eval_envs(cfg, 1, 0)
            this = game_of(cfg, env)
            env.close()
            if game is None:
                first_cfg, game = cfg, this
            _check_same_game(
                game,
                this,
                run_dir,
                "every run of a team crossplay must share the env, its options and the learners",
            )
            loaded.setdefault(label, []).append(algo)
    assert first_cfg is not None and game is not None
    return loaded, first_cfg, game


def team_crossplay(
    teams: Sequence[tuple[str, Sequence[Path]]],
    *,
    episodes: int = 100,
    seed: int = 0,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """Each label's first team against each label's second team: both teams' mean episode
    return (95% CI) per cell; see the module docstring."""
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2, got {episodes}")
    run_dir = Path(teams[0][1][0])
    loaded, cfg, game = _load(teams, checkpoint, trust_env)
    per_agent_team, names = two_teams(cfg, run_dir)
    mask = torch.tensor([t == names[0] for t in per_agent_team])  # [N]
    rows = []
    for first_label, firsts in loaded.items():
        for second_label, seconds in loaded.items():
            pair_means, episode_returns = [], []
            for a in firsts:
                for b in seconds:
                    torch.manual_seed(seed)
                    env = eval_envs(cfg, min(episodes, 256), seed)
                    # The same run on both sides is that run alone (acting twice a step
                    # would move its act state on twice).
                    policy: Acting = a if a is b else TwoTeams(a, b, mask, env)
                    per_agent = evaluate_agents(policy, env, episodes)  # [episodes, N]
                    env.close()
                    by_team = team_returns(per_agent, per_agent_team)
                    ret = np.stack([by_team[n].double().numpy() for n in names], 1)  # [K, 2]
                    pair_means.append(ret.mean(0))
                    episode_returns.append(ret)
            means = np.array(pair_means)  # [pairs, 2]
            for j, team in enumerate(names):
                if len(means) >= 2:
                    mean, lo, hi = t_interval(means[:, j])
                    unit = "pairings"
                else:
                    mean, lo, hi = t_interval(episode_returns[0][:, j])
                    unit = "episodes"
                rows.append(
                    {
                        "first": first_label,
                        "second": second_label,
                        "team": team,
                        "mean": mean,
                        "ci_low": lo,
                        "ci_high": hi,
                        "pairings": len(means),
                        "episodes": episodes,
                        "ci_over": unit,
                    }
                )
    return {
        "kind": "team_crossplay",
        "env": game["env"],
        "teams": names,
        "labels": list(loaded),
        "runs": {label: [str(p) for p in runs] for label, runs in teams},
        "rows": rows,
        "seed": seed,
    }


#: The settings of the random reference against a learned team: those of
#: ``scripts/random_reference.py`` (2,000 episodes, seed 12345), so that the reference a
#: sweep stores in each learning-prey run is the one the script reports.
RANDOM_EPISODES = 2000
RANDOM_SEED = 12345


def random_against_prey_run(
    run_dir: Path,
    *,
    episodes: int = RANDOM_EPISODES,
    seed: int = RANDOM_SEED,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
) -> dict[str, Any]:
    """One run's part of ``random_against_second_team``: uniform random actions for its
    first team against its trained second team (deterministic), ``returns`` the first
    team's return per episode; ``game`` what the run plays (``game_of``), so runs can be
    checked to share one without their checkpoints."""
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2, got {episodes}")
    cfg, algo, ckpt = load_policy(Path(run_dir), checkpoint, trust_env)
    per_agent_team, names = two_teams(cfg, Path(run_dir))
    env = eval_envs(cfg, min(episodes, 256), seed)
    game = json.loads(json.dumps(game_of(cfg, env)))  # as stored: tuples read as lists
    mask = torch.tensor([t == names[0] for t in per_agent_team])  # [N] the random team
    torch.manual_seed(seed)
    policy = TwoTeams(RandomPolicy(env, seed), algo, mask, env)
    per_agent = evaluate_agents(policy, env, episodes)  # [episodes, N]
    env.close()
    ret = team_returns(per_agent, per_agent_team)[names[0]].double()  # [episodes]
    return {"kind": "random_against_prey_run", "episodes": episodes, "seed": seed,
            "checkpoint": ckpt.name, "random_team": names[0], "trained_team": names[1],
            "game": game, "returns": ret.tolist()}  # fmt: skip


def random_against_second_team(
    runs: Sequence[Path],
    *,
    episodes: int = RANDOM_EPISODES,
    seed: int = RANDOM_SEED,
    window: int = 100,
    checkpoint: str | None = None,
    trust_env: Collection[str] = (),
    stored: bool = False,
) -> dict[str, Any]:
    """Uniform random actions for the first team (the predators of a learning-prey run)
    against each run's trained second team (its prey, at the checkpoint: the final policy
    by default, deterministic): the random reference of a setting whose opponent learns.
    The first team's episode return per run (``returns``, their mean, std, n, ``cr_se``
    of a ``window``-episode mean), and over the runs the mean with a 95% t-interval. The random
    team draws from its own generator (seed ``seed``), the env from ``seed`` too, so every
    run meets the same random play. ``stored``: read each run's part from its directory
    where it was made with these settings from the final checkpoint (``RUN_AGAINST_PREY``,
    what a sweep stores), else make and store it, so a kept run without checkpoints gives
    it again."""
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2, got {episodes}")
    if not runs:
        raise ValueError("runs: give at least one run directory of a two-team game")
    rows, game = [], None
    for run_dir in runs:

        def make(path: Path) -> dict[str, Any]:
            return random_against_prey_run(
                path, episodes=episodes, seed=seed, checkpoint=checkpoint, trust_env=trust_env
            )

        if stored and checkpoint is None:
            want = {"kind": "random_against_prey_run", "episodes": episodes, "seed": seed}
            part = stored_run_evaluation(Path(run_dir), RUN_AGAINST_PREY, want, make)
        else:
            part = make(Path(run_dir))
        game = part["game"] if game is None else game
        _check_same_game(game, part["game"], run_dir, "give runs of one setting")
        ret = np.asarray(part["returns"], dtype=np.float64)  # [episodes]
        std = float(ret.std(ddof=1))
        rows.append({"run": str(run_dir), "checkpoint": part["checkpoint"],
                     "random_team": part["random_team"], "trained_team": part["trained_team"],
                     "n": int(ret.size), "mean": float(ret.mean()), "std": std,
                     "cr_se": std / window**0.5, "returns": ret.tolist()})  # fmt: skip
    means = np.array([r["mean"] for r in rows])
    mean, lo, hi = t_interval(means)
    assert game is not None
    return {"kind": "random_against_trained_team", "env": game["env"],
            "env_option": game["env_option"], "episodes": episodes, "seed": seed,
            "mean": mean, "ci_low": lo, "ci_high": hi, "runs": rows}  # fmt: skip


def write_team_crossplay(result: dict[str, Any], out: Path) -> Path:
    """``team_crossplay.md``, ``.csv``, ``.json`` and ``team_crossplay.png`` (a heatmap of
    each team's return)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, labels, (first, second) = result["rows"], result["labels"], result["teams"]
    cell = {(r["first"], r["second"], r["team"]): r for r in rows}
    io.write_csv(out / "team_crossplay.csv", rows, tuple(rows[0]))
    io.write_json(out / "team_crossplay.json", {**result, "provenance": provenance()})
    units = ", ".join(sorted({r["ci_over"] for r in rows}))
    lines = [
        f"# Team crossplay on {result['env']}: {first} against {second}",
        "",
        f"Rows: whose {first} team plays; columns: whose {second} team plays. Mean episode "
        f"return (95% CI over {units}); {rows[0]['episodes']} episodes per pairing of runs, "
        "deterministic actions. The diagonal is each label against itself.",
    ]
    for team in (first, second):
        lines += [
            "",
            f"## Return of team {team}",
            "",
            f"| {first} \\ {second} | " + " | ".join(labels) + " |",
            "| --- | " + " | ".join("---" for _ in labels) + " |",
        ]
        for a in labels:
            cells = [
                interval_text(c["mean"], c["ci_low"], c["ci_high"])
                for c in (cell[(a, b, team)] for b in labels)
            ]
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines += ["", f"Provenance: {json.dumps(provenance())}", ""]
    io.atomic_write_text(out / "team_crossplay.md", "\n".join(lines))  # never through a link
    _heatmaps(result, cell, out / "team_crossplay.png")
    return out / "team_crossplay.md"


def _heatmaps(result: dict[str, Any], cell, path: Path) -> None:
    plt = pyplot()
    labels, names = result["labels"], result["teams"]
    size = 1.2 + 0.9 * len(labels)
    fig, axes = plt.subplots(1, 2, figsize=(2 * size + 1.5, size))
    for ax, team in zip(axes, names, strict=True):
        grid = np.array([[cell[(a, b, team)]["mean"] for b in labels] for a in labels])
        im = ax.imshow(grid, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(labels)), labels)
        ax.set_yticks(range(len(labels)), labels)
        for i in range(len(labels)):
            for j in range(len(labels)):
                ax.text(j, i, f"{grid[i, j]:.1f}", ha="center", va="center", color="w", fontsize=8)
        ax.set_xlabel(f"{names[1]} team from")
        ax.set_ylabel(f"{names[0]} team from")
        ax.set_title(f"return of team {team}")
        fig.colorbar(im, ax=ax)
    save_figure(fig, path)
