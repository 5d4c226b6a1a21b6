"""The private Ray cluster of ``mira sweep --backend ray`` stays on loopback.

The cluster is started by ``sweep_ray.init_local_cluster``, the function the sweep uses.
Its processes are this test process (the driver) and its descendants (GCS server,
raylet, agents, workers); their TCP sockets (listening and connected) are read from
Linux's ``/proc/<pid>/net/tcp{,6}``, matched to the sockets each process holds open.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import struct
import time
from pathlib import Path

import pytest

from mira_marl.experiments.sweep_ray import _LOCAL_CLUSTER_ENV, init_local_cluster

_LISTEN = "0A"  # TCP_LISTEN in the st column of /proc/net/tcp


def _descendants(root: int) -> set[int]:
    parent: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # exited meanwhile
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses.
        parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found: set[int] = set()
    frontier = {root}
    while frontier:
        frontier = {pid for pid, ppid in parent.items() if ppid in frontier} - found
        found |= frontier
    return found


def _socket_inodes(pid: int) -> set[int]:
    inodes: set[int] = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return inodes
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[len("socket:[") : -1]))
    return inodes


def _decode(hex_addr: str) -> str:
    # The kernel prints each 32-bit word of the address in host byte order; packing
    # the words natively gives back the address bytes in network order.
    words = [int(hex_addr[i : i + 8], 16) for i in range(0, len(hex_addr), 8)]
    raw = struct.pack(f"={len(words)}I", *words)
    return socket.inet_ntop(socket.AF_INET if len(raw) == 4 else socket.AF_INET6, raw)


def _tcp_sockets(pid: int) -> list[tuple[bool, tuple[str, int], str]]:
    """(listening, (local address, port), remote address) of the TCP sockets ``pid``
    holds open."""
    inodes = _socket_inodes(pid)
    found: list[tuple[bool, tuple[str, int], str]] = []
    for table in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:  # exited meanwhile, or no IPv6
            continue
        for line in lines:
            fields = line.split()
            if int(fields[9]) not in inodes:  # another process's socket
                continue
            local, port = fields[1].split(":")
            remote = fields[2].split(":")[0]
            found.append((fields[3] == _LISTEN, (_decode(local), int(port, 16)), _decode(remote)))
    return found


def _is_loopback(addr: str) -> bool:
    ip = ipaddress.ip_address(addr)
    mapped = getattr(ip, "ipv4_mapped", None)  # a tcp6 socket bound to ::ffff:127.0.0.1
    return (mapped or ip).is_loopback


def _cluster_sockets(pids: set[int]) -> tuple[dict[tuple[str, int], str], set[str]]:
    """The listeners of ``pids`` (address and port -> "pid program"), and the remote
    addresses of their connections."""
    listeners: dict[tuple[str, int], str] = {}
    remotes: set[str] = set()
    for pid in pids:
        try:
            name = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode()
        except OSError:
            continue
        for listening, local, remote in _tcp_sockets(pid):
            if listening:
                listeners[local] = f"{pid} {os.path.basename(name)}"
            else:
                remotes.add(remote)
    return listeners, remotes


# ------------------------------------------------------------------------------ Ray backend
# One worker runs every Ray test: two private clusters at once would each see the
# other's sockets and processes.
@pytest.mark.xdist_group("ray")
def test_local_cluster_stays_on_loopback(monkeypatch):
    ray = pytest.importorskip("ray")
    if not Path(f"/proc/{os.getpid()}/net/tcp").exists():
        pytest.skip("reads listening sockets from Linux's /proc")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    env_before = {name: os.environ.get(name) for name in _LOCAL_CLUSTER_ENV}
    shutdown = init_local_cluster(ray, num_cpus=1)
    try:
        node = ray.nodes()[0]
        gcs_port = int(ray.get_runtime_context().gcs_address.rsplit(":", 1)[1])
        # The servers of the GCS, the raylet, the runtime-env agent and one worker: all
        # must be among the listeners found, so the check cannot pass by finding none.
        expected = {
            gcs_port,
            node["NodeManagerPort"],
            node["ObjectManagerPort"],
            node["RuntimeEnvAgentPort"],
        }

        def pid() -> int:  # local, so Ray ships it by value, not by module name
            return os.getpid()

        worker = ray.get(ray.remote(num_cpus=1)(pid).remote())
        deadline = time.monotonic() + 30
        while True:
            pids = {os.getpid()} | _descendants(os.getpid())
            found, remotes = _cluster_sockets(pids)
            ports = {port for _, port in found}
            has_worker = any(who.startswith(f"{worker} ") for who in found.values())
            if (expected <= ports and has_worker) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        listing = "\n".join(f"{a}:{p}  {who}" for (a, p), who in sorted(found.items()))
        assert worker in pids
        # The worker (and so a trial it starts) runs at the sweep's priority, not Ray's
        # default nice 15.
        assert os.getpriority(os.PRIO_PROCESS, worker) == os.getpriority(os.PRIO_PROCESS, 0)
        assert expected <= ports and has_worker, f"missing Ray listeners:\n{listing}"
        exposed = [(a, p) for a, p in found if not _is_loopback(a)]
        assert not exposed, f"not on loopback: {exposed}\n{listing}"
        # Their connections (to each other) go to loopback addresses only.
        assert remotes, "no connections between the Ray processes found"
        off_loopback = sorted(a for a in remotes if not _is_loopback(a))
        assert not off_loopback, f"connections to {off_loopback}"
    finally:
        shutdown()
    # The environment of the private cluster is undone with it.
    assert {name: os.environ.get(name) for name in _LOCAL_CLUSTER_ENV} == env_before
