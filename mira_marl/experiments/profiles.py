"""``mira reproduce`` profiles: the paper's whole evidence as predefined sweeps.

Each profile returns sweep groups (``mira_marl.experiments.sweep.SweepGroup``):

- the comparison of Tables 2-3 / Figures 4-5: mira, maddpg, coma, maac, vdn on both scenarios;
- the ablations of Table 4 / Figure 6: mira-w, mira-q, mira-i (with mira from the comparison);
- the H sweep of Table 5 / Figure 9: ``mira-literal`` (whose z encodes an imagined H-step
  rollout, as Table 5's H means) with H in 1, 3, 5, 10 and ``auto`` on predator_prey, mira-w
  the baseline; the report groups its runs by H. (The comparison's ``mira`` reads z from the
  real past window, where H is that window's length, not an imagination horizon.)

``nonstationary`` (quick budget) and ``nonstationary-full`` test the paper's claim where it
could hold, against opponents that change (``NONSTATIONARY``): MIRA (the default reading
and Algorithms 1-2's literal one), MIRA-w, MADDPG and the masac-noise, masac-rnn and
masac-oracle controls on predator-prey against a mixture prey of hidden type (the shy
types, ``TRAIN_POOL``), a prey whose type switches within the episode, and a prey that
learns (MASAC, the same for every predator algorithm); the
report plays the mixture-trained teams against every type, the held-out one included
(crossplay), and measures adaptation after a switch.

``quick`` is a reduced budget for a 2-core machine (about 1.5 hours): 1,000 episodes, 2
seeds, 2,000 warm-up steps (COMA's actor warm-up too), one update per vector step.
``paper`` is the paper's: 5 seeds, 5x10^4 predator-prey and 4x10^4 navigation episodes,
the default schedule.
"""

from __future__ import annotations

from collections.abc import Callable

from mira_marl.algos.registry import ALGORITHMS
from mira_marl.experiments.sweep import SweepGroup
from mira_marl.training.config import setting_applies

COMPARISON = ["mira", "maddpg", "coma", "maac", "vdn"]
ABLATIONS = ["mira-w", "mira-q", "mira-i"]
#: The flag that keeps a world model training, and the algorithms of the comparison and
#: the ablations it applies to (the registry's: those reading the group, without a
#: preset fixing it; mira, mira-q and mira-i, not mira-w, which is masac).
PAPER_WORLD_MODEL = {"mira.world_model": "always"}
MODEL_VARIANTS = [
    a
    for a in dict.fromkeys(COMPARISON + ABLATIONS)
    if all(setting_applies(key, a) for key in PAPER_WORLD_MODEL)
]
SCENARIOS = ["predator_prey", "cooperative_navigation"]
#: Table 5's grid, and the self-adjusted H (Section 6's future work).
H_SWEEP: list[int | str] = [1, 3, 5, 10, "auto"]
#: The preset whose H is an imagination horizon (its z encodes an imagined rollout).
H_SWEEP_ALGO = "mira-literal"


def _groups(
    seeds: list[int],
    episodes: dict[str, int],
    extra: dict,
    per_algo: dict[str, dict] | None = None,
) -> list[SweepGroup]:
    """``extra``: flags for every trial; ``per_algo``: more flags for one algorithm's trials
    (a group of its own, so the others' command lines stay free of them)."""
    # The paper trains every MIRA variant's world model and plots its opponent-model loss
    # (Figures 7-8); under the default history input nothing else reads it, so it is asked for.
    per_algo = {**{a: dict(PAPER_WORLD_MODEL) for a in MODEL_VARIANTS}, **(per_algo or {})}
    groups = []
    for env in SCENARIOS:
        fixed = {"schedule.episodes": episodes[env], **extra}
        shared = [a for a in COMPARISON + ABLATIONS if a not in per_algo]
        groups.append(SweepGroup(shared, [env], seeds, set=dict(fixed)))
        for algo, flags in per_algo.items():
            groups.append(SweepGroup([algo], [env], seeds, set={**fixed, **flags}))
    groups.append(
        SweepGroup(
            [H_SWEEP_ALGO],
            ["predator_prey"],
            seeds,
            set={"schedule.episodes": episodes["predator_prey"], **extra},
            grid={"mira.rollout_horizon": H_SWEEP},
        )
    )
    return groups


#: The reduced schedule of the quick budgets (``quick``, ``nonstationary``).
QUICK_SCHEDULE = {
    "schedule.warmup_steps": 2000,
    "schedule.updates_per_step": 1.0,
    "logging.eval_every": 500,
    "logging.eval_episodes": 16,
    "logging.checkpoint_every": 250,
    "logging.log_every": 25,
}


def quick() -> list[SweepGroup]:
    """Reduced budget: trends on a laptop in about 1.5 hours, not the paper's numbers."""
    extra = dict(QUICK_SCHEDULE)
    # COMA's default actor warm-up (1,000 episodes) would be the whole quick budget.
    coma = {"coma.actor_warmup_steps": 2000}
    return _groups(
        [0, 1], {"predator_prey": 1000, "cooperative_navigation": 1000}, extra, {"coma": coma}
    )


def paper() -> list[SweepGroup]:
    """The paper's budget: 5 seeds, 5x10^4 (predator-prey) / 4x10^4 (navigation) episodes."""
    extra = {"logging.eval_every": 2500, "logging.checkpoint_every": 2500}
    return _groups(
        [0, 1, 2, 3, 4], {"predator_prey": 50_000, "cooperative_navigation": 40_000}, extra
    )


# --------------------------------------------------------------------- non-stationarity
NONSTATIONARY_ALGOS = [
    "mira",
    "mira-literal",
    "mira-w",
    "maddpg",
    "masac-noise",
    "masac-rnn",
    "masac-oracle",
]
#: The prey types the mixture and switching settings train against: the shy types, still
#: until predator k comes near and then fleeing that one, so that which predator must
#: hold back depends on the hidden type (the pool on which knowing the type is worth
#: something: docs/research/nonstationary.md). HELD_OUT, a prey that looks like every
#: one of them from afar and never flees, is never met in training; crossplay plays it
#: (with the scenario's default pool).
TRAIN_POOL = ("shy_0", "shy_1", "shy_2")
HELD_OUT = "still"
#: Steps between switches of the switching prey (an episode has 25).
SWITCH_EVERY = 10


def nonstationary_settings() -> dict[str, dict]:
    """Setting tag -> the fixed flags that make it."""
    pool = f"prey_pool={TRAIN_POOL!r}"
    return {
        "mixture": {"env_option": ["prey_policy=mixture", pool]},
        "switching": {"env_option": ["prey_policy=mixture", pool, f"prey_switch={SWITCH_EVERY}"]},
        "learning": {"env_option": ["prey_policy=None"], "team_algo": ["prey=masac"]},
    }


def _nonstationary(seeds: list[int], episodes: int, extra: dict) -> list[SweepGroup]:
    groups = []
    for tag, flags in nonstationary_settings().items():
        # An algorithm that reads the prey's hidden type (the oracle control) runs where
        # the prey has one: the mixture settings, not the learning prey.
        hidden = "prey_policy=mixture" in flags["env_option"]
        algos = [a for a in NONSTATIONARY_ALGOS if hidden or not reads_hidden_type(a)]
        groups.append(
            SweepGroup(
                algos,
                ["predator_prey"],
                seeds,
                set={"schedule.episodes": episodes, **extra, **flags},
                tag=tag,
            )
        )
    return groups


def reads_hidden_type(algo: str) -> bool:
    """Whether ``algo`` is handed the opponents' hidden type (``Capabilities.hidden_input``)."""
    return ALGORITHMS[algo].capabilities.hidden_input


def nonstationary() -> list[SweepGroup]:
    """The non-stationarity suite on the quick profile's reduced budget."""
    return _nonstationary([0, 1], 1000, dict(QUICK_SCHEDULE))


def nonstationary_full() -> list[SweepGroup]:
    """The non-stationarity suite at a budget where the teams learn: 5 seeds x 5,000
    episodes, the default schedule."""
    return _nonstationary([0, 1, 2, 3, 4], 5000, {})


PROFILES: dict[str, Callable[[], list[SweepGroup]]] = {
    "quick": quick,
    "paper": paper,
    "nonstationary": nonstationary,
    "nonstationary-full": nonstationary_full,
}
