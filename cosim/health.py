"""Container health checks, as docker-compose.yml runs them: ``python -m cosim.health listening|connected``.

``listening`` (the router): every TCP-based endpoint in ``COSIM_LISTEN`` accepts a connection
(a wildcard address such as 0.0.0.0 is tried on 127.0.0.1). ``connected`` (master, robot,
workpiece): this network namespace, i.e. the container, has an established TCP connection to
the port of an endpoint in ``COSIM_CONNECT``: the node's Zenoh session reached the router.

Exit 0 healthy, 1 not (with one line saying why). Reads the environment and ``/proc/net`` only:
no Zenoh session, so a check costs a Python start-up and nothing on the bus.
"""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

_TCP_BASED = ("tcp", "tls", "ws")
_WILDCARDS = ("0.0.0.0", "[::]", "::")


def _host_ports(env: str) -> list[tuple[str, int]]:
    out = []
    for endpoint in (e.strip() for e in os.environ.get(env, "").split(",")):
        proto, _, address = endpoint.partition("/")
        if proto not in _TCP_BASED or ":" not in address:
            continue
        host, _, port = address.split("#")[0].split("?")[0].rpartition(":")
        if port.isdigit():
            out.append((host, int(port)))
    return out


def listening() -> str | None:
    """None when every listen endpoint accepts a TCP connection, else what does not."""
    targets = _host_ports("COSIM_LISTEN") or [("127.0.0.1", 7447)]
    for host, port in targets:
        host = "127.0.0.1" if host in _WILDCARDS else host.strip("[]")
        try:
            with socket.create_connection((host, port), timeout=2.0):
                pass
        except OSError as exc:
            return f"nothing accepts connections on {host}:{port} ({exc.strerror or exc})"
    return None


def established_ports() -> set[int]:
    """Remote ports of the established TCP connections of this network namespace."""
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 3 and fields[3] == "01":  # TCP_ESTABLISHED
                ports.add(int(fields[2].rsplit(":", 1)[1], 16))
    return ports


def connected() -> str | None:
    """None when a connect endpoint's port has an established connection, else why not."""
    targets = _host_ports("COSIM_CONNECT")
    if not targets:
        return None  # nothing TCP-based to check (udp, quic): the process being up is all we know
    if {port for _, port in targets} & established_ports():
        return None
    return "no established connection to " + ", ".join(f"{h}:{p}" for h, p in targets)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    checks = {"listening": listening, "connected": connected}
    if len(argv) != 1 or argv[0] not in checks:
        print("usage: python -m cosim.health listening|connected", file=sys.stderr)
        return 2
    problem = checks[argv[0]]()
    if problem:
        print(f"unhealthy: {problem}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
