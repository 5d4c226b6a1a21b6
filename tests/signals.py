"""Signals in the middle of a run, for the interrupt-and-resume tests."""

from __future__ import annotations

import os
from typing import Any


def interrupt_at(runner: Any, step: int, sig: int) -> None:
    """Send ``sig`` to this process during the runner's ``step``-th vector step (wrapping
    ``Runner._collect_step``, whose done mask the loop still gets)."""
    real, calls = runner._collect_step, {"n": 0}

    def collect(*args, **kwargs):
        done = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == step:
            os.kill(os.getpid(), sig)
        return done

    runner._collect_step = collect
