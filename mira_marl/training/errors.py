"""Why a run stopped early, the signal scope that stops it, and the request that stops a
sweep's trial when its sweep dies (importable without torch, for the command line and
sweeps)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any


class NonFiniteError(RuntimeError):
    """An update produced NaN or inf; the run stopped and kept its last good checkpoint."""


class RunInterrupted(RuntimeError):
    """SIGINT or SIGTERM stopped the run after its current step; a checkpoint of that
    step was written, so ``--resume`` continues exactly where it stopped."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # the shell's convention: 130 for SIGINT, 143 for SIGTERM


class SignalScope:
    """While active (``with``), SIGINT and SIGTERM call ``_handle`` instead of their
    handlers; outside the main thread (where Python cannot take signals) it does nothing.
    The previous handlers come back on exit. ``signum``: the first signal received (0:
    none). Subclasses say what a signal does (``_handle``)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum = 0
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        raise NotImplementedError

    def __enter__(self) -> SignalScope:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


#: Set in a trial's environment: the trial asks the kernel for SIGTERM when the sweep
#: process that started it dies (``die_with_parent``), so no trial outlives its sweep.
PARENT_ENV = "MIRA_SWEEP_PARENT_PID"


def die_with_parent() -> None:
    """In a trial started by a sweep (``PARENT_ENV`` set): SIGTERM this process when its
    parent dies, even by SIGKILL (Linux ``PR_SET_PDEATHSIG``; a no-op elsewhere). The
    trial then checkpoints and exits like any interrupted run."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the sweep died before the request was made
        os.kill(os.getpid(), signal.SIGTERM)


__all__ = ["PARENT_ENV", "NonFiniteError", "RunInterrupted", "SignalScope", "die_with_parent"]
