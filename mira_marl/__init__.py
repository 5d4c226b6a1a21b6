"""mira-marl: MIRA (Model-based Imagined Rollouts Augmentation) and MARL baselines.

The Python API (docs/api.md): ``mira_marl.train``, ``mira_marl.load_policy``,
``mira_marl.export_policy`` and ``mira_marl.load_exported``; imported on first use, so
that ``import mira_marl`` (and the ``mira`` command) stay light.
"""

from __future__ import annotations

from typing import Any

from mira_marl.core.provenance import __version__ as __version__

#: The names ``mira_marl`` takes from ``mira_marl.api``.
API = (
    "Policy",
    "TrainResult",
    "export_policy",
    "load_exported",
    "load_policy",
    "train",
    "train_config",
)


def __getattr__(name: str) -> Any:
    if name in API:
        # lazy: the API imports torch and every algorithm; import mira_marl stays light
        from mira_marl import api

        return getattr(api, name)
    raise AttributeError(f"module 'mira_marl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *API])
