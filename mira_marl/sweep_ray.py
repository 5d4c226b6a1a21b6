"""Ray backend of ``mira sweep``: every trial attempt is a Ray task.

``address=None`` starts a local Ray cluster for the sweep, bound to 127.0.0.1; otherwise
the sweep joins the cluster at ``address`` (``"auto"``, or ``"ray://host:10001"``).
Each attempt is one task reserving ``threads`` CPUs that runs the trial's ``mira train``
subprocess, so retries, resume and the directory layout are exactly the local backend's.
On a multi-node cluster the sweep directory must be on a filesystem every node sees
(the trials write their run directories there). Ray's usage statistics are switched off.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from mira_marl.sweep import SweepState, Trial, run_pool, run_trial_process


def _import_ray():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray backend needs Ray: pip install 'mira-marl[ray]' (or pip install ray)"
        ) from None
    return ray


def run_ray(
    sweep_dir: Path,
    todo: Sequence[Trial],
    state: SweepState,
    threads: int,
    max_retries: int,
    address: str | None,
    echo: Callable[[str], None],
) -> dict[str, str]:
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address is None:
            # A private single-machine cluster on loopback, sized to this machine.
            ray.init(_node_ip_address="127.0.0.1", **kwargs)
        else:
            ray.init(address=address, **kwargs)
    echo(f"ray cluster: {ray.cluster_resources().get('CPU', 0):.0f} CPUs")
    # Retries are the sweep's own (they resume from the trial's checkpoint), not Ray's.
    remote = ray.remote(num_cpus=threads, max_retries=0)(run_trial_process)

    def launch(command: list[str], log: str) -> tuple[int, float, str]:
        try:
            return ray.get(remote.remote(command, str(Path(log).resolve())))
        except ray.exceptions.RayError as exc:  # worker died, node lost, ...
            return -1, 0.0, f"ray task failed: {exc}"

    try:
        # Ray queues what the cluster cannot run yet; the threads only wait on tasks.
        return run_pool(
            sweep_dir, todo, state, threads, max_retries, min(len(todo), 256), echo, launch
        )
    finally:
        if started_here:
            ray.shutdown()
