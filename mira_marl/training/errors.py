"""Why a run stopped early (importable without torch, for the command line)."""

from __future__ import annotations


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


__all__ = ["NonFiniteError", "RunInterrupted"]
