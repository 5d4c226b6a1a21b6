"""Which code produced a result: package version and git commit, for every file a run writes."""

from __future__ import annotations

import functools
import platform
import subprocess
from pathlib import Path

#: The package's version (``mira_marl.__version__``), here with the rest of what names the
#: code that wrote a file, so that everything recording it imports it from below.
__version__ = "0.1.0"


@functools.cache
def cpu_description() -> str:
    """The CPU model, e.g. ``"AMD EPYC (family 25, model 1; avx2)"``.

    Runs record it because a seed repeats bit for bit only on one CPU type: two CPUs sold
    under one name (two AMD EPYC generations) can pick different SIMD kernels (AVX2 or
    AVX-512), so the family, model and widest vector extension are kept, not just the name.
    Read from /proc/cpuinfo where there is one, else from ``platform`` (less precise)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    return describe_cpuinfo(text)


def describe_cpuinfo(text: str) -> str:
    """``cpu_description`` of a /proc/cpuinfo text (empty: what ``platform`` knows)."""
    fields: dict[str, str] = {}
    for line in text.split("\n\n")[0].splitlines():  # the first processor's block
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown"
    flags = set(fields.get("flags", "").split())
    isa = next((f for f in ("avx512f", "avx2", "avx") if f in flags), "")
    ids = ", ".join(
        f"{label} {fields[key]}"
        for label, key in (("family", "cpu family"), ("model", "model"))
        if key in fields
    )
    ext = isa.replace("avx512f", "avx512") + (" amx" if isa and "amx_tile" in flags else "")
    parts = [x for x in (ids, ext) if x]
    return f"{name} ({'; '.join(parts)})" if parts else name


@functools.cache
def provenance() -> dict[str, str | bool | None]:
    """``{"version", "git_commit", "dirty", "torch", "cpu"}``: the package version, the
    checkout's commit and whether tracked files differ from it (both None outside a git
    checkout), the torch version and the CPU model (``cpu_description``)."""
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
    return {
        "version": __version__,
        "git_commit": commit,
        "dirty": dirty,
        "torch": torch_version,
        "cpu": cpu_description(),
    }


def commit_of(record: dict) -> str | None:
    """The commit a provenance record names (``commit`` in records written before 0.1.1)."""
    return record.get("git_commit", record.get("commit"))
