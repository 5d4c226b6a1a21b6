"""``mira reproduce`` profiles: the paper's whole evidence as predefined sweeps.

Each profile returns sweep groups (``mira_marl.sweep.SweepGroup``):

- the comparison of Tables 2-3 / Figures 4-5: mira, maddpg, coma, maac, vdn on both scenarios;
- the ablations of Table 4 / Figure 6: mira-w, mira-q, mira-i (with mira from the comparison);
- the H sweep of Table 5 / Figure 9: mira with H in 1, 3, 10 on predator_prey (H = 5 is the
  comparison's mira run, and mira-w the baseline), the report groups mira runs by H.

``quick`` is a reduced budget for a 2-core machine (about an hour): 1,000 episodes, 2
seeds, 2,000 warm-up steps (COMA's actor warm-up too), one update per vector step.
``paper`` is the paper's: 5 seeds, 5x10^4 predator-prey and 4x10^4 navigation episodes,
the default schedule.
"""

from __future__ import annotations

from collections.abc import Callable

from mira_marl.sweep import SweepGroup

COMPARISON = ["mira", "maddpg", "coma", "maac", "vdn"]
ABLATIONS = ["mira-w", "mira-q", "mira-i"]
SCENARIOS = ["predator_prey", "cooperative_navigation"]


def _groups(
    seeds: list[int],
    episodes: dict[str, int],
    extra: dict,
    per_algo: dict[str, dict] | None = None,
) -> list[SweepGroup]:
    """``extra``: flags for every trial; ``per_algo``: more flags for one algorithm's trials
    (a group of its own, so the others' command lines stay free of them)."""
    per_algo = per_algo or {}
    groups = []
    for env in SCENARIOS:
        fixed = {"episodes": episodes[env], **extra}
        shared = [a for a in COMPARISON + ABLATIONS if a not in per_algo]
        groups.append(SweepGroup(shared, [env], seeds, set=dict(fixed)))
        for algo, flags in per_algo.items():
            groups.append(SweepGroup([algo], [env], seeds, set={**fixed, **flags}))
    groups.append(
        SweepGroup(
            ["mira"],
            ["predator_prey"],
            seeds,
            set={"episodes": episodes["predator_prey"], **extra},
            grid={"rollout-horizon": [1, 3, 10]},
        )
    )
    return groups


def quick() -> list[SweepGroup]:
    """Reduced budget: trends on a laptop in about an hour, not the paper's numbers."""
    extra = {
        "warmup-steps": 2000,
        "updates-per-step": 1.0,
        "eval-every": 500,
        "eval-episodes": 16,
        "checkpoint-every": 250,
        "log-every": 25,
    }
    # COMA's default actor warm-up (1,000 episodes) would be the whole quick budget.
    coma = {"coma.actor-warmup-steps": 2000}
    return _groups(
        [0, 1], {"predator_prey": 1000, "cooperative_navigation": 1000}, extra, {"coma": coma}
    )


def paper() -> list[SweepGroup]:
    """The paper's budget: 5 seeds, 5x10^4 (predator-prey) / 4x10^4 (navigation) episodes."""
    extra = {"eval-every": 2500, "checkpoint-every": 2500}
    return _groups(
        [0, 1, 2, 3, 4], {"predator_prey": 50_000, "cooperative_navigation": 40_000}, extra
    )


PROFILES: dict[str, Callable[[], list[SweepGroup]]] = {"quick": quick, "paper": paper}
