"""The optional extras, imported where a run asks for one: its absence is one line saying
how to install it, before any work starts (the config checks as it validates, the code
that uses the package imports it the same way)."""

from __future__ import annotations

from types import ModuleType

from mira_marl.core.errors import UserError


def wandb_module() -> ModuleType:
    """``import wandb``, or a ``UserError`` saying how to install it."""
    try:
        import wandb
    except ImportError:
        raise UserError(
            "logging.wandb needs the wandb package, which is not installed: pip install "
            "'mira-marl[wandb]' (or drop --logging.wandb)"
        ) from None
    return wandb
