"""Which code produced a result: package version and git commit, for every file a run writes."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from mira_marl import __version__


@functools.cache
def provenance() -> dict[str, str | bool | None]:
    """``{"version", "commit", "dirty"}``; commit and dirty are None outside a git checkout."""
    root = Path(__file__).resolve().parent.parent
    commit, dirty = None, None
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
        if commit:
            status = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=root,
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout
            dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"version": __version__, "commit": commit, "dirty": dirty}
