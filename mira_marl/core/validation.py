"""Config checks shared by every settings dataclass.

Each raises ``ValueError`` naming the field (prefixed with ``where``, e.g. ``"masac."``),
the value and what is allowed, before anything runs.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from mira_marl.core.errors import UserError


def check_ints(obj: Any, where: str, minimums: Mapping[str, int]) -> None:
    """Integer fields with a lower bound."""
    for name, minimum in minimums.items():
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise UserError(f"{where}{name} must be an integer >= {minimum}, got {value!r}")


def check_int_or_auto(obj: Any, where: str, name: str, minimum: int = 1) -> None:
    """An integer field with a lower bound that may also be the string ``"auto"``."""
    value = getattr(obj, name)
    if value == "auto":
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise UserError(f"{where}{name} must be an integer >= {minimum} or 'auto', got {value!r}")


def check_positive(obj: Any, where: str, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) > 0:
            raise UserError(f"{where}{name} must be > 0, got {getattr(obj, name)}")


def check_nonnegative(obj: Any, where: str, *names: str) -> None:
    for name in names:
        if getattr(obj, name) < 0:
            raise UserError(f"{where}{name} must be >= 0, got {getattr(obj, name)}")


def check_interval(
    obj: Any,
    where: str,
    names: Iterable[str],
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Fields in ``[low, high]``, with either end open on request."""
    text = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
    for name in names:
        v = getattr(obj, name)
        above = v > low if low_open else v >= low
        below = v < high if high_open else v <= high
        if not (above and below):
            raise UserError(f"{where}{name} must be in {text}, got {v}")


def check_widths(obj: Any, where: str, name: str = "hidden") -> None:
    """A non-empty tuple of positive layer widths."""
    widths = getattr(obj, name)
    if not widths or any(h < 1 for h in widths):
        raise UserError(f"{where}{name} must be one or more positive widths, got {widths}")


def check_choice(obj: Any, where: str, name: str, allowed: Iterable[Any]) -> None:
    allowed = list(allowed)
    if getattr(obj, name) not in allowed:
        raise UserError(f"{where}{name} must be one of {allowed}, got {getattr(obj, name)!r}")


def check_discount_and_polyak(obj: Any, where: str) -> None:
    """``gamma`` in [0, 1) and the target-network rate ``tau`` in (0, 1]."""
    check_interval(obj, where, ["gamma"], 0, 1, high_open=True)
    check_interval(obj, where, ["tau"], 0, 1, low_open=True)
