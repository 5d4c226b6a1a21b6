"""Ray backend of ``mira sweep``: every trial attempt is a Ray task.

``address=None`` starts a private single-machine Ray cluster for the sweep
(``init_local_cluster``); otherwise the sweep joins the cluster at ``address``
(``"auto"``, or ``"ray://host:10001"``) with none of the settings below. If Ray is
already initialised in the process, that cluster is used as it is.
Each attempt is one task reserving ``threads`` CPUs that runs the trial's ``mira train``
subprocess, so retries, resume and the directory layout are exactly the local backend's.
On a multi-node cluster the sweep directory must be on a filesystem every node sees
(the trials write their run directories there). Ray's usage statistics are switched off.

The private cluster is on loopback only. Each Ray server binds to all interfaces (``::``,
``0.0.0.0``, or the node's address) unless the node's IP address is a loopback one, and
``ray.init`` replaces a loopback ``_node_ip_address`` with the machine's routable address
while ``ray._private.ray_constants.ENABLE_RAY_CLUSTER`` is true (the default on Linux,
which no ``ray.init`` argument changes). The flag is read from the environment variable
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` when Ray is imported, and choosing that address is
its only effect outside ``ray start``. So for the private
cluster only, ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` is set in the environment (every
Ray process inherits it, and so do the trials' subprocesses) and the flag is cleared in
the imported module (Ray may have been imported before); both are restored when the
cluster shuts down. With the node on 127.0.0.1 (``::1`` where localhost is IPv6):

* GCS server, raylet (node manager and object manager), the driver's and every worker's
  core-worker gRPC server listen on 127.0.0.1 (listed in ``/proc/net/tcp6`` as
  ``::ffff:127.0.0.1``), instead of ``::``;
* the runtime-env agent's HTTP server listens on 127.0.0.1, instead of the machine's
  external address;
* the dashboard is off (``include_dashboard=False``): its head process runs but serves no
  HTTP. With ``ray[default]`` installed, the dashboard agent's gRPC, HTTP (52365) and
  Prometheus metrics servers, and the metrics servers of the dashboard head (44227) and
  of the autoscaler monitor (44217), listen on 127.0.0.1 too (instead of ``::``,
  ``0.0.0.0`` and the external address); a minimal ``ray`` install starts none of them;
* every address the Ray processes are given for each other is 127.0.0.1, so their
  connections stay on loopback (besides TCP they use Unix sockets in Ray's session
  directory).

The private cluster's workers, and so the trials, keep the sweep's priority
(``RAY_worker_niceness=0``; Ray's default is nice 15). Nothing is left listening on, or
connecting to, a non-loopback address. Should a future
Ray still put the node on a routable address, ``init_local_cluster`` shuts the cluster
down and refuses to run the sweep.
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mira_marl.experiments.sweep import SeedBatch, SweepState, Trial

# Logging stays the sweep's, and no dashboard unless the cluster already has one.
_INIT_KWARGS: dict[str, Any] = dict(
    include_dashboard=False, log_to_driver=False, configure_logging=False
)
# Environment of the private cluster only (see the module docstring): "0" keeps Ray
# from replacing the loopback node address with the machine's routable one in every Ray
# process the cluster starts (they inherit it and read it when they import Ray).
# ``RAY_worker_niceness`` (read by the raylet at start): Ray would start its workers, and
# so the trials they run, at nice 15, where on a machine with any other work they get a
# sliver of a core (a 10 s trial took 32 s beside two nice-19 runs on 2 cores); "0"
# keeps them at the sweep's own priority, as the local backend's trials are.
_LOCAL_CLUSTER_ENV: dict[str, str] = {
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_worker_niceness": "0",
}


def _import_ray() -> ModuleType:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray backend needs Ray: pip install 'mira-marl[ray]' (or pip install ray)"
        ) from None
    return ray


def _is_loopback(host: str) -> bool:
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host == "localhost"
    mapped = getattr(ip, "ipv4_mapped", None)  # ::ffff:127.0.0.1
    return (mapped or ip).is_loopback


def init_local_cluster(ray: ModuleType, **kwargs: Any) -> Callable[[], None]:
    """Start a private single-machine Ray cluster listening on loopback only.

    Returns the function that shuts it down and restores the environment (and Ray's
    flag) as they were before. ``kwargs`` go to ``ray.init`` (e.g. ``num_cpus``).
    """
    saved_env = {name: os.environ.get(name) for name in _LOCAL_CLUSTER_ENV}
    # The variable is read only when Ray is imported, which in this process may have
    # happened already: clear the flag it set, too.
    # Any: the flag is not in every Ray's module (read and written only where it is).
    ray_constants: Any
    try:
        from ray._private import ray_constants
    except ImportError:  # moved in some Ray: the node-address check below still guards
        ray_constants = None
    saved_flag = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)

    def restore() -> None:
        for name, value in saved_env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        if ray_constants is not None and saved_flag is not None:
            ray_constants.ENABLE_RAY_CLUSTER = saved_flag

    def shutdown() -> None:
        try:
            ray.shutdown()
        finally:
            restore()

    os.environ.update(_LOCAL_CLUSTER_ENV)
    if ray_constants is not None and saved_flag is not None:
        ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        ray.init(_node_ip_address="127.0.0.1", **_INIT_KWARGS, **kwargs)
    except BaseException:
        shutdown()
        raise
    # Every Ray server binds to the node's address, so a routable one means listeners
    # on all interfaces: refuse rather than run the sweep exposed.
    exposed = [
        n["NodeManagerAddress"] for n in ray.nodes() if not _is_loopback(n["NodeManagerAddress"])
    ]
    if exposed:
        shutdown()
        raise RuntimeError(
            f"the local Ray cluster came up on {', '.join(exposed)}, not on loopback; "
            "start a cluster yourself and pass --address to use it"
        )
    return shutdown


def run_ray(
    sweep_dir: Path,
    todo: Sequence[Trial | SeedBatch],
    state: SweepState,
    threads: int,
    max_retries: int,
    address: str | None,
    echo: Callable[[str], None],
    *,
    pool: Callable[..., dict[str, str]],
    run_trial: Callable[[list[str], str], tuple[int, float, str]],
    stopping: Callable[[], int],
) -> dict[str, str]:
    """Run ``todo`` as Ray tasks: the sweep's own ``pool`` of attempts (``sweep.run_pool``:
    retries, status, logs), each attempt ``run_trial`` (``sweep.run_trial_process``) on a
    Ray worker, and a task cancelled once ``stopping()`` names a signal. The sweep hands
    its functions over, so that this module, which it imports, need not import it."""
    ray = _import_ray()
    shutdown: Callable[[], None] | None = None  # set when this sweep started Ray
    if not ray.is_initialized():
        if address is None:
            # A private single-machine cluster on loopback, sized to this machine.
            shutdown = init_local_cluster(ray)
        else:
            ray.init(address=address, **_INIT_KWARGS)
            shutdown = ray.shutdown
    try:
        echo(f"ray cluster: {ray.cluster_resources().get('CPU', 0):.0f} CPUs")
        # Retries are the sweep's own (they resume from the trial's checkpoint), not Ray's.
        remote = ray.remote(num_cpus=threads, max_retries=0)(run_trial)

        def launch(command: list[str], log: str) -> tuple[int, float, str]:
            # Absolute, not resolved: a link at the log's name is refused where the log is
            # opened (``run_trial_process``), never followed here.
            ref = remote.remote(command, str(Path(log).absolute()))
            try:
                while not ray.wait([ref], timeout=0.5)[0]:
                    if stopping():
                        # Killing the task's worker SIGTERMs its trial (the trial asked the
                        # kernel for that: training.errors.die_with_parent), which
                        # checkpoints and stops.
                        ray.cancel(ref, force=True)
                        return -stopping(), 0.0, "interrupted with the sweep"
                return ray.get(ref)
            except ray.exceptions.RayError as exc:  # worker died, node lost, ...
                return -1, 0.0, f"ray task failed: {exc}"

        # Ray queues what the cluster cannot run yet; the threads only wait on tasks.
        return pool(sweep_dir, todo, state, threads, max_retries, min(len(todo), 256), echo, launch)
    finally:
        if shutdown is not None:
            shutdown()
