"""A run's own evaluations, stored in its directory and reused.

The non-stationarity suite's crossplay, adaptation and random-against-the-learned-prey
references play each trained run, so they need its final checkpoint. Kept runs
(``mira_marl.experiments.keep``) have no checkpoints: the evaluations they need are made
while the checkpoints exist, stored beside the run's tables (one JSON file per kind,
``keep.EVALUATIONS``) and read back from there, so the tables built on them come out the
same from a kept run as from the live one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mira_marl.analysis.report import read_json_object
from mira_marl.core.provenance import provenance
from mira_marl.training import io


def stored_run_evaluation(
    run_dir: Path,
    name: str,
    want: dict[str, Any],
    make: Callable[[Path], dict[str, Any]],
    types: Sequence[str] = (),
) -> dict[str, Any]:
    """A run's stored evaluation ``name`` where it was made with ``want``'s settings (and,
    for a crossplay, holds every one of ``types`` in its ``returns``) from the run's newest
    checkpoint; otherwise made by ``make`` and stored. A run with neither its evaluation
    nor a checkpoint (a kept run without it) is an error, not a gap in a table."""
    path = Path(run_dir) / name
    paths = io.checkpoint_paths(run_dir)
    newest = paths[-1].name if paths else None
    try:
        stored = read_json_object(path) if path.exists() else None
    except ValueError:  # damaged: made again, if the run can
        stored = None
    if (
        stored is not None
        and all(stored.get(k) == v for k, v in want.items())
        and all(t in stored.get("returns", {}) for t in types)
        # A run trained on after its evaluation (a resumed run) is evaluated again.
        and (newest is None or stored.get("checkpoint") == newest)
    ):
        return stored
    if newest is None:
        raise ValueError(
            f"run {str(run_dir)!r} has no checkpoint and no {name} made with {want}: its "
            "evaluation cannot be made; keep a sweep's runs with their evaluations "
            "(scripts/keep_runs.py --evaluate) while their checkpoints exist"
        )
    result = make(Path(run_dir))
    io.write_json(path, {**result, "provenance": provenance()})
    return result
