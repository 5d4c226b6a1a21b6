"""Batched Multi-agent Particle Environment, identical to mpe2, and PettingZoo adapters.

Entry points:

* ``make_vec_env(scenario, num_envs, ...)``: our batched env (``MPEVecEnv``).
* ``make_parallel_env(scenario, ...)``: one of our envs as a PettingZoo ``ParallelEnv``.
* ``PettingZooVecEnv(env_fn, num_envs)``: any PettingZoo ``ParallelEnv`` factory behind
  the same vectorized interface, so every algorithm trains on it unchanged.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

from mira_marl.envs.make import (
    ALIASES,
    COMMON_OPTIONS,
    SCENARIOS,
    make_scenario,
    make_vec_env,
    resolve_dtype,
    scenario_class,
    scenario_options,
)
from mira_marl.envs.mpe import MPEVecEnv
from mira_marl.envs.scenarios.base import Scenario
from mira_marl.envs.scenarios.cooperative_navigation import CooperativeNavigation
from mira_marl.envs.scenarios.predator_prey import PredatorPrey
from mira_marl.envs.scripted import SCRIPTED_POLICIES, ScriptContext, register_scripted_policy
from mira_marl.envs.vec_env import Rollout, VecEnv, VecStep


def is_factory_name(name: str) -> bool:
    """``MODULE:FACTORY`` names a PettingZoo ParallelEnv factory rather than a scenario."""
    return ":" in name


def check_env_trusted(name: str, where: str, trusted: Collection[str] = ()) -> None:
    """Refuse a ``MODULE:FACTORY`` env read from a saved file (a run's config.json, a
    sweep's sweep.json) unless ``trusted`` (``--trust-env``) names exactly that factory.

    Building such an env imports the module and calls the factory: whatever code the
    file points at runs (``subprocess:run`` with ``env_option`` ``shell=True``, say), and
    run and sweep directories travel between people. A factory the user names
    themselves (``--env``, a ``--config`` file, a sweep file) is their own choice and is
    not checked here; neither is a scenario name, which builds only our own code."""
    if is_factory_name(name) and name not in set(trusted):
        raise ValueError(
            f"{where}: env {name!r} is a MODULE:FACTORY, and building it would import and "
            f"run that code; a factory read from a saved file runs only when allowed by "
            f"name: --trust-env {name} (allowed without the flag: {', '.join(SCENARIOS)})"
        )


def env_factory(name: str):
    """The callable ``MODULE:FACTORY`` names (``mpe2.simple_spread_v3:parallel_env``), with
    a one-line error when the module or the attribute is missing."""
    import importlib

    module, _, attr = name.partition(":")
    if not module or not attr:
        raise ValueError(
            f"env {name!r} must be MODULE:FACTORY, e.g. mpe2.simple_spread_v3:parallel_env"
        )
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"env {name!r}: cannot import module {module!r} ({exc})") from None
    fn: Any = mod
    for part in attr.split("."):
        fn = getattr(fn, part, None)
        if fn is None:
            raise ValueError(f"env {name!r}: module {module!r} has no {attr!r}")
    if not callable(fn):
        raise ValueError(f"env {name!r}: {attr!r} is not callable")
    return fn


def factory_name(fn: Any) -> str:
    """The ``MODULE:FACTORY`` name that ``env_factory`` resolves back to the callable
    ``fn`` (a PettingZoo ParallelEnv factory), so that a run can record its env by
    reference: ``fn.__module__:fn.__qualname__`` where that names it, else a public module
    attribute bound to it (``mpe2.simple_spread_v3.parallel_env`` is PettingZoo's wrapper
    ``parallel_wrapper_fn.<locals>.par_fn``, bound as ``mpe2.simple_spread_v3:parallel_env``).

    ``ValueError`` in one line for a callable no other process could import by name (a
    lambda, a function defined inside another, one defined in ``__main__``, a
    ``functools.partial``), saying what to pass instead."""
    import functools
    import sys

    instead = (
        "define the factory at module level in an importable module and pass it (keyword "
        "arguments go in the env options), or pass its name as 'MODULE:FACTORY'"
    )
    if not callable(fn):
        raise ValueError(
            f"env must be a scenario name, 'MODULE:FACTORY' or a PettingZoo ParallelEnv "
            f"factory, got {fn!r} of type {type(fn).__name__}"
        )
    module = getattr(fn, "__module__", None)
    qualname = getattr(fn, "__qualname__", None)
    label = qualname or type(fn).__name__
    candidates = []
    if isinstance(module, str) and isinstance(qualname, str) and module != "__main__":
        candidates.append(f"{module}:{qualname}")
    main = sys.modules.get("__main__")
    for name, mod in list(sys.modules.items()):  # where it was re-exported under a name
        if mod is None or mod is main or name in ("__main__", "__mp_main__"):
            continue
        try:
            items = list(vars(mod).items())
        except TypeError:
            continue
        candidates += [f"{name}:{attr}" for attr, v in items if v is fn and attr[:1] != "_"]

    def public_and_short(name: str) -> tuple[bool, int, int, str]:
        mod = name.partition(":")[0]
        return (any(p.startswith("_") for p in mod.split(".")), mod.count("."), len(name), name)

    first = candidates[:1]
    for name in dict.fromkeys(first + sorted(set(candidates) - set(first), key=public_and_short)):
        if "<" in name:
            continue
        try:
            found = env_factory(name)
        except ValueError:
            continue
        if found is fn or found == fn:
            return name
    if isinstance(qualname, str) and "<lambda>" in qualname:
        why = "is a lambda, which has no name to import it by"
    elif isinstance(qualname, str) and "<locals>" in qualname:
        why = "is defined inside a function, so it cannot be imported by name"
    elif isinstance(fn, functools.partial):
        why, label = "is a functools.partial, which has no name to import it by", repr(fn)
    elif module == "__main__":
        why = "is defined in __main__ (a notebook or script), which no other process can import"
    else:
        why = f"is not importable by name (no module attribute holds it; module {module!r})"
    raise ValueError(
        f"env {label!r} {why}; eval and --resume rebuild a run's env from its recorded "
        f"name, so {instead}"
    )


def make_parallel_env(
    scenario: str, *, seed: int | None = None, render_mode: str | None = None, **options: Any
):
    """One of our envs as a PettingZoo ``ParallelEnv`` (NumPy in and out)."""
    return __getattr__("MPEParallelEnv")(scenario, seed=seed, render_mode=render_mode, **options)


def __getattr__(name: str):
    if name in ("PettingZooVecEnv", "MPEParallelEnv"):
        # lazy: the adapters import pettingzoo, which only a PettingZoo env needs
        from mira_marl.envs import pettingzoo_adapters

        return getattr(pettingzoo_adapters, name)
    raise AttributeError(name)


__all__ = [
    "ALIASES",
    "COMMON_OPTIONS",
    "SCENARIOS",
    "SCRIPTED_POLICIES",
    "CooperativeNavigation",
    "MPEParallelEnv",
    "MPEVecEnv",
    "PettingZooVecEnv",
    "PredatorPrey",
    "Rollout",
    "Scenario",
    "ScriptContext",
    "VecEnv",
    "VecStep",
    "make_parallel_env",
    "make_scenario",
    "make_vec_env",
    "register_scripted_policy",
    "resolve_dtype",
    "scenario_class",
    "scenario_options",
]
