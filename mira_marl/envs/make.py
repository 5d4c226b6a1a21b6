"""The built-in scenarios by name (and their mpe2 aliases), and the batched env built
from one: what every layer that builds an env imports, the PettingZoo adapters too."""

from __future__ import annotations

from typing import Any

import torch

from mira_marl.envs.mpe import MPEVecEnv
from mira_marl.envs.scenarios.base import Scenario
from mira_marl.envs.scenarios.cooperative_navigation import CooperativeNavigation
from mira_marl.envs.scenarios.predator_prey import PredatorPrey

#: Scenario name -> class.
SCENARIOS: dict[str, type[Scenario]] = {
    PredatorPrey.name: PredatorPrey,
    CooperativeNavigation.name: CooperativeNavigation,
}
#: mpe2 names accepted as aliases.
ALIASES = {"simple_tag": "predator_prey", "simple_spread": "cooperative_navigation"}
#: Options every scenario takes (see ``MPEVecEnv``).
COMMON_OPTIONS = {"continuous_actions": True, "max_cycles": 25, "scripted": None}

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def scenario_class(name: str) -> type[Scenario]:
    """Look up a scenario by name or mpe2 alias, with a clear error."""
    key = ALIASES.get(name, name)
    if key not in SCENARIOS:
        raise ValueError(
            f"unknown scenario {name!r}; allowed: {sorted(SCENARIOS)} (aliases "
            f"{sorted(ALIASES)}), or a PettingZoo ParallelEnv factory as MODULE:FACTORY, "
            "e.g. mpe2.simple_spread_v3:parallel_env"
        )
    return SCENARIOS[key]


def scenario_options(name: str) -> dict[str, Any]:
    """Every option ``make_vec_env`` accepts for ``name``, with its default."""
    return {**COMMON_OPTIONS, **scenario_class(name).option_defaults}


def resolve_dtype(dtype: torch.dtype | str) -> torch.dtype:
    if isinstance(dtype, str):
        if dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        return _DTYPES[dtype]
    if dtype not in _DTYPES.values():
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def make_scenario(name: str, **options: Any) -> Scenario:
    cls = scenario_class(name)
    unknown = sorted(set(options) - set(cls.option_defaults))
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for scenario {cls.name!r}; "
            f"allowed: {sorted(scenario_options(cls.name))}"
        )
    return cls(**options)


def make_vec_env(
    scenario: str,
    num_envs: int,
    *,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | str = torch.float32,
    compile: bool = False,
    **options: Any,
) -> MPEVecEnv:
    """Build ``num_envs`` batched copies of a scenario.

    ``options`` are the scenario's own (e.g. ``num_predators``, ``num_agents``,
    ``local_ratio``) plus ``continuous_actions`` (default True), ``max_cycles``
    (default 25) and ``scripted`` (agent -> policy; default: the scenario's). Call
    ``scenario_options(name)`` for the full list with defaults. ``compile``: the
    compiled step (``MPEVecEnv``).
    """
    common = {k: options.pop(k) for k in list(options) if k in COMMON_OPTIONS}
    sc = make_scenario(scenario, **options)
    return MPEVecEnv(
        sc,
        num_envs,
        seed=seed,
        device=device,
        dtype=resolve_dtype(dtype),
        compile=compile,
        **common,
    )
