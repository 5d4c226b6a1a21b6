"""Scenario options as the command line and config files give them (``key=value``)."""

from __future__ import annotations

import ast
from collections.abc import Sequence
from typing import Any


def parse_options(items: Sequence[str]) -> dict[str, Any]:
    """``["num_predators=4", "scripted={}"]`` -> ``{"num_predators": 4, "scripted": {}}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"env option {item!r} must look like key=value")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw  # bare strings such as prey_policy=flee
        out[key.strip()] = value
    return out
