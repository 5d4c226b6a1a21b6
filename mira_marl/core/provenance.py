"""Which code produced a result: package version and git commit, for every file a run writes."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

#: The package's version (``mira_marl.__version__``), here with the rest of what names the
#: code that wrote a file, so that everything recording it imports it from below.
__version__ = "0.1.0"


@functools.cache
def provenance() -> dict[str, str | bool | None]:
    """``{"version", "git_commit", "dirty", "torch"}``: the package version, the checkout's
    commit and whether tracked files differ from it (both None outside a git checkout),
    and the torch version."""
    root = Path(__file__).resolve().parents[2]  # mira_marl/core/provenance.py -> the checkout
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
    try:
        from importlib.metadata import version

        torch_version = version("torch")
    except Exception:  # torch not installed (the torch-free parts of the package)
        torch_version = None
    return {"version": __version__, "git_commit": commit, "dirty": dirty, "torch": torch_version}


def commit_of(record: dict) -> str | None:
    """The commit a provenance record names (``commit`` in records written before 0.1.1)."""
    return record.get("git_commit", record.get("commit"))
