"""Zenoh transport: configuration, key expressions, and a small bus object.

Key expressions are namespaced by run id, so several co-simulations can share one Zenoh network
without seeing each other::

    cosim/<run>/<participant>/<message>          announce, init, ready, step, result, bye, error
    cosim/<run>/master/stop
    cosim/<run>/<participant>/alive/<instance>   liveliness token of each process

Defaults keep every process on loopback: peer mode, multicast scouting off, the master listening
on ``tcp/127.0.0.1:7447`` and the participants connecting to it. ``--listen``/``--connect`` (or
``COSIM_LISTEN``/``COSIM_CONNECT``, comma-separated) point them elsewhere, e.g. at a router.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from cosim import codec
from schemas.messages import Message

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class TransportError(RuntimeError):
    pass


def check_run_id(run: str) -> str:
    if not _RUN_ID.match(run):
        raise ValueError(f"run id {run!r}: expected 1-64 characters from A-Z a-z 0-9 _ . -")
    return run


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def split_endpoints(value: str | None) -> list[str]:
    return [e.strip() for e in (value or "").split(",") if e.strip()]


def endpoints(cli: list[str] | None, env: str) -> list[str]:
    """Endpoints from the command line, else from the environment variable ``env``."""
    if cli:
        out: list[str] = []
        for item in cli:
            out += split_endpoints(item)
        return out
    return split_endpoints(os.environ.get(env))


def process_config(mode: str, listen_cli: list[str] | None, connect_cli: list[str] | None,
                   hub: bool = False) -> zenoh.Config:
    """The configuration of one of our processes from its --listen/--connect (or the env vars):
    with neither given, the hub (the master, a router) listens on the default endpoint and
    everyone else connects to it."""
    listen = endpoints(listen_cli, "COSIM_LISTEN")
    connect = endpoints(connect_cli, "COSIM_CONNECT")
    if not listen and not connect:
        (listen if hub else connect).append(DEFAULT_ENDPOINT)
    return config(mode, listen, connect)


def config(mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (),
           extra: dict[str, Any] | None = None) -> zenoh.Config:
    """A Zenoh configuration that never scouts by multicast and listens where it is told (by
    default on an ephemeral loopback port, never on every interface)."""
    listen = list(listen) or ["tcp/127.0.0.1:0"]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # Keep retrying a connect endpoint that is not up yet instead of failing at open.
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/timeout_ms", "-1")
    # every put carries its publisher's clock: recorders use it as the publish time
    conf.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


class Bus:
    """One Zenoh session of one process in one run."""

    def __init__(self, run: str, conf: zenoh.Config) -> None:
        self.run = check_run_id(run)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open a Zenoh session: {exc}") from None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []
        self._lock = threading.Lock()
        self.closed = False
        # observers of every message this process sends or receives (the master's recorder, view)
        self.taps: list[Callable[[str, bytes, int | None], None]] = []

    def key(self, participant: str, message: str) -> str:
        return f"cosim/{self.run}/{participant}/{message}"

    def publish(self, participant: str, message: Message) -> None:
        key = self.key(participant, str(message.__struct_config__.tag))
        self.put(key, codec.encode(message))

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self.session.declare_publisher(key, express=True,
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
                self._pubs[key] = pub
        pub.put(payload)
        for tap in self.taps:
            tap(key, payload, None)

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            if self.taps:
                ts = sample.timestamp
                stamp = ts.get_time_as_ntp64().as_nanos() if ts is not None else None
                for tap in self.taps:
                    tap(key, payload, stamp)
            callback(key, payload)

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, callback: Callable[[str, bytes, int | None], None]) -> None:
        """As :meth:`subscribe`, plus the publish time (ns since the epoch) when stamped."""

        def on_sample(sample: zenoh.Sample) -> None:
            ts = sample.timestamp
            callback(str(sample.key_expr), sample.payload.to_bytes(),
                     ts.get_time_as_ntp64().as_nanos() if ts is not None else None)

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def connected_peers(self) -> int:
        return len(list(self.session.info.peers_zid())) + len(list(self.session.info.routers_zid()))

    def token(self, participant: str, instance: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(self.key(participant, f"alive/{instance}")))

    def watch_liveliness(self, key: str, callback: Callable[[str, bool], None], history: bool = True) -> None:
        """``callback(key, alive)`` for every liveliness token matching ``key`` appearing/leaving."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._entities.append(self.session.liveliness().declare_subscriber(key, on_sample, history=history))

    def alive(self, key: str, timeout_s: float = 0.5) -> list[str]:
        """Keys of the liveliness tokens matching ``key`` right now."""
        found = []
        for reply in self.session.liveliness().get(key, timeout=timeout_s):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))
        return found

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for entity in reversed(self._entities):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self.session.close()
