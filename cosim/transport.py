"""Zenoh transport: configuration, key expressions, and a small bus object.

Key expressions are namespaced by run id, so several co-simulations can share one Zenoh network
without seeing each other::

    cosim/<run>/<participant>/<message>                announce, init, ready, start, output, results, bye, error
    cosim/<run>/master/grant|stop
    cosim/<run>/<participant>/alive/<instance>/<tag>   liveliness token of each process (tag: cosim.auth)

With a run key (cosim.auth) every put is sealed and every sample opened before anyone sees it.

Defaults keep every process on loopback: peer mode, multicast scouting off, the master listening
on ``tcp/127.0.0.1:7447`` and the participants connecting to it. ``--listen``/``--connect`` (or
``COSIM_LISTEN``/``COSIM_CONNECT``, comma-separated) point them elsewhere, e.g. at a router.
``COSIM_LOWLATENCY=1`` selects Zenoh's low-latency transport (:func:`config`; `cosim launch` sets it
and wires its participants to each other explicitly).
For real networks (docs/deployment.md) :func:`process_config` also reads ``COSIM_MODE`` (peer or
client), ``COSIM_LEASE_S`` (how soon a silent link counts as dead; default 3 s) and TLS
certificates (``COSIM_TLS_CA``, ``COSIM_TLS_CERT``, ``COSIM_TLS_KEY``, ``COSIM_TLS_MTLS``); a bad
value is a :class:`ConfigError` naming the variable, the value and what was expected.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import os
import re
import socket
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import zenoh

from cosim import auth, codec
from cosim.usage import DEFAULT_ENDPOINT
from schemas.messages import Message

# The master and the participants run Zenoh on one runtime of one worker thread. Zenoh's default
# is five runtimes (app, acc, tx, net, and rx with two workers), and a link's socket is polled by
# the one that opened it (net when it dialled, acc when it accepted) while its messages are read on
# rx: two thread wake-ups per message received, each a context switch (on this 2-core VM, half the
# CPU is the kernel's, README "Quick start"). Handed over to rx, the worker that polls the socket
# reads the message itself: with Zenoh's default, a macro step took 9 % (iterative) and 12 %
# (jacobi) longer (docs/protocol.md "One Zenoh runtime per process"). Not in a router: one
# forwarding every message of a run on one worker stopped forwarding mid-run, in 2 of 4 compose
# runs (deploy/e2e.sh); routers, recorders and viewers keep Zenoh's default. A ZENOH_RUNTIME of
# the user's own is kept.
ONE_RUNTIME = "(rx: (worker_threads: 1), net: (handover: rx), acc: (handover: rx), tx: (handover: rx), app: (handover: rx))"


def one_runtime() -> None:
    """This process's Zenoh on :data:`ONE_RUNTIME`, unless ``ZENOH_RUNTIME`` says otherwise (before
    its first session: Zenoh reads the variable then)."""
    if not os.environ.get("ZENOH_RUNTIME", "").strip():
        os.environ["ZENOH_RUNTIME"] = ONE_RUNTIME


_POOL = r"(?:app|acc|tx|rx|net)"
_PARAM = rf"(?:(?:worker_threads|max_blocking_threads)\s*:\s*[0-9]+|handover\s*:\s*{_POOL})"
_RUNTIME = re.compile(rf"^\(\s*(?:{_POOL}\s*:\s*\(\s*(?:{_PARAM}\s*(?:,\s*{_PARAM}\s*)*,?\s*)?\)\s*"
                      rf"(?:,\s*{_POOL}\s*:\s*\(\s*(?:{_PARAM}\s*(?:,\s*{_PARAM}\s*)*,?\s*)?\)\s*)*,?\s*)?\)$")

DEFAULT_LEASE_S = 3.0  # zenoh's own default is 10 s; a link silent this long is closed
# Our largest message is a block of records (a mono recording's results: ~0.6 MB); Zenoh's own
# limit is 1 GiB, which lets one stranger's message take a gigabyte of a process's memory.
MAX_MESSAGE_BYTES = 4 << 20
# Zenoh's low-latency transport does not fragment (Zenoh issue 1087): a message whose frame passes
# 48 KiB is lost, and every later one on that link with it, the link still "up" (measured here,
# zenoh 1.10.2: unsealed, 49,100 bytes of payload arrive and 49,150 do not; with the 49-byte seal,
# 49,000 and 49,100). A session on it refuses, in one line, any put over this (payload and seal;
# the key expression and Zenoh's headers take the rest).
LOWLATENCY_MAX_BYTES = 48_000
MODES = ("peer", "client", "router")
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(.+)$")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):([0-9]{1,5})$")


class TransportError(RuntimeError):
    pass


class MessageTooLargeError(TransportError):
    """A message the session's transport cannot carry: one line, exit code 2."""


class ConfigError(ValueError):
    """A bad Zenoh setting from a flag or an environment variable: one line, exit code 2."""


def check_run_id(run: str, where: str = "--run") -> str:
    if not _RUN_ID.match(run):
        raise ConfigError(f"{where} = {run!r}: expected a run id of 1-64 characters from A-Z a-z 0-9 _ . -")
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


def check_endpoint(endpoint: str, where: str) -> str:
    """``proto/host:port`` (zenoh's locator syntax; ``#``/``?`` options allowed after it)."""
    m = _ENDPOINT.match(endpoint)
    if m and m.group(1) == "unixsock-stream":
        return endpoint
    host_port = _HOST_PORT.match(m.group(2).split("#")[0].split("?")[0]) if m else None
    if host_port is None or int(host_port.group(2)) > 65535:
        raise ConfigError(f"{where} = {endpoint!r}: expected a Zenoh endpoint PROTO/HOST:PORT with PROTO one of tcp, "
                          f"udp, tls, quic, ws, e.g. tcp/192.168.1.10:7447")
    return endpoint


def lowlatency() -> bool:
    value = os.environ.get("COSIM_LOWLATENCY", "").strip().lower()
    if value not in ("", "0", "1", "false", "true", "no", "yes"):
        raise ConfigError(f"COSIM_LOWLATENCY = {value!r}: expected 1 or 0 (true/false, yes/no)")
    return value in ("1", "true", "yes")


def _env_file(name: str) -> str | None:
    value = os.environ.get(name, "").strip()
    if value and not os.path.isfile(value):
        raise ConfigError(f"{name} = {value!r}: expected a readable PEM file, there is no such file")
    return value or None


def env_settings(listen: list[str], connect: list[str]) -> dict[str, Any]:
    """Zenoh settings from COSIM_LEASE_S and COSIM_TLS_* (unset or empty: defaults, no TLS)."""
    extra: dict[str, Any] = {}
    lease = os.environ.get("COSIM_LEASE_S", "").strip()
    if lease:
        try:
            seconds = float(lease)
        except ValueError:
            seconds = -1.0
        if not 0.1 <= seconds <= 3600:
            raise ConfigError(f"COSIM_LEASE_S = {lease!r}: expected seconds between 0.1 and 3600, e.g. 3")
        extra["transport/link/tx/lease"] = int(round(seconds * 1000))
    ca, cert, key = _env_file("COSIM_TLS_CA"), _env_file("COSIM_TLS_CERT"), _env_file("COSIM_TLS_KEY")
    mtls = os.environ.get("COSIM_TLS_MTLS", "").strip().lower()
    if mtls not in ("", "0", "1", "false", "true", "no", "yes"):
        raise ConfigError(f"COSIM_TLS_MTLS = {mtls!r}: expected 1 or 0 (true/false, yes/no)")
    if (cert is None) != (key is None):
        raise ConfigError(f"COSIM_TLS_CERT = {cert or ''!r}, COSIM_TLS_KEY = {key or ''!r}: expected both (this "
                          f"process's certificate and its private key) or neither")
    if any(e.startswith("tls/") for e in connect) and ca is None:
        raise ConfigError(f"COSIM_TLS_CA unset: expected the CA certificate that signed the router's, to connect to "
                          f"{next(e for e in connect if e.startswith('tls/'))}")
    if any(e.startswith("tls/") for e in listen) and cert is None:
        raise ConfigError(f"COSIM_TLS_CERT/COSIM_TLS_KEY unset: expected this process's certificate and key, to listen "
                          f"on {next(e for e in listen if e.startswith('tls/'))}")
    tls = "transport/link/tls/"
    if ca:
        extra[tls + "root_ca_certificate"] = ca
    if cert and key:
        extra.update({tls + "listen_certificate": cert, tls + "listen_private_key": key,
                      tls + "connect_certificate": cert, tls + "connect_private_key": key})
    if mtls in ("1", "true", "yes"):
        if ca is None or cert is None:
            raise ConfigError("COSIM_TLS_MTLS = 1: expected COSIM_TLS_CA, COSIM_TLS_CERT and COSIM_TLS_KEY as well")
        extra[tls + "enable_mtls"] = True
    return extra


def process_config(mode: str, listen_cli: list[str] | None, connect_cli: list[str] | None,
                   hub: bool = False) -> zenoh.Config:
    """The configuration of one of our processes from its --listen/--connect (or the env vars):
    with neither given, the hub (the master, a router) listens on the default endpoint and
    everyone else connects to it. Lease and TLS come from the environment (:func:`env_settings`)."""
    if mode not in MODES:
        raise ConfigError(f"mode (--mode or COSIM_MODE) = {mode!r}: expected peer or client")
    listen = [check_endpoint(e, "--listen/COSIM_LISTEN") for e in endpoints(listen_cli, "COSIM_LISTEN")]
    connect = [check_endpoint(e, "--connect/COSIM_CONNECT") for e in endpoints(connect_cli, "COSIM_CONNECT")]
    if not listen and not connect:
        (listen if hub else connect).append(DEFAULT_ENDPOINT)
    extra = env_settings(listen, connect)
    tls = [e for e in listen + connect if e.startswith("tls/")]
    if tls:
        # one plain listener beside the TLS links and anyone can connect without a certificate
        plain = [e for e in listen + connect if not e.startswith("tls/")]
        if plain:
            raise ConfigError(f"{plain[0]!r} beside {tls[0]!r}: with TLS every endpoint must be tls/ (a plain one "
                              f"lets anyone in without a certificate)")
        if not listen and mode == "peer" and "transport/link/tls/listen_certificate" in extra:
            listen = ["tls/127.0.0.1:0"]
    return config(mode, listen, connect, extra=extra, plain_listener=not tls)


def config(mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (),
           extra: dict[str, Any] | None = None, plain_listener: bool = True) -> zenoh.Config:
    """A Zenoh configuration that never scouts by multicast and listens where it is told (by
    default on an ephemeral loopback port, never on every interface; with ``plain_listener``
    false, nowhere)."""
    listen = list(listen) or (["tcp/127.0.0.1:0"] if plain_listener else [])
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # Keep retrying a connect endpoint that is not up yet instead of failing at open.
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/timeout_ms", "-1")
    # Zenoh's open waits scouting/delay (500 ms) when a connect endpoint is not up yet, and retries
    # it from 1 s: the processes of a launch start together, so a participant whose peer is still
    # importing paid both. Where every process dials every other itself (COSIM_WIRED, which launch
    # sets) nothing needs the wait: no wait, retries from 50 ms (bench/startup.py). Elsewhere the
    # defaults stay: with them off everywhere (commit 992e398), the peer-mode namespace test
    # (tests/test_deploy.py), where peers meet through a router's gossip, twice found robot and
    # workpiece never announcing within 60 s, a failure not seen before that change.
    if wired():
        conf.insert_json5("scouting/delay", "0")
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 1000,
                                                       "period_increase_factor": 2}))
    # Two peers that learn of each other by gossip both dial by default; with the door (Zenoh's
    # user/password) the duplicate is refused on both sides and they stay unlinked (Zenoh issue
    # 2577, fix not released in 1.10): the peer-mode namespace test lost the master-workpiece
    # link in 1 of 4-6 runs so. With "greater-zid" only one of the two dials.
    conf.insert_json5("scouting/gossip/autoconnect_strategy",
                      '{"peer": {"to_router": "always", "to_peer": "greater-zid"}}')
    # every put carries its publisher's clock: recorders use it as the publish time
    conf.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
    conf.insert_json5("transport/link/tx/lease", str(int(DEFAULT_LEASE_S * 1000)))
    conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    if lowlatency():
        # Zenoh's low-latency transport writes each message straight to the link instead of
        # through the batching pipeline: a loopback round trip 50-93 us instead of 78-124 and a
        # third to a half of the CPU per message (two processes, measured here). It has no QoS
        # priorities (we use none) and no fragmentation: a session on it takes no message over
        # LOWLATENCY_MAX_BYTES (a block of records holds at most cosim.records.MAX_BLOCK_BYTES).
        # But peers that meet by gossip while it is on fail to connect in about a third of the starts
        # (measured: 3 of 11, 0 of 10 without), so it is for processes wired explicitly, as
        # `cosim launch` does: off by default.
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


# Data-plane publishers are "express" (the put writes the link itself). Without it a put costs
# 14-17 instead of 24-28 us in the caller, and 4 interleaved pairs of short serial iterative runs
# favoured it by 2-7 %; but the full 5 s paper run then took 41.5 s instead of 31.6 s in the
# benchmark (one sample each, `python bench/bench.py --only-targets`), so it is not switched.
# Interleaved again on 2026-12-16 (1 s of the paper scenario, stepping): jacobi median 1.99 s
# express against 2.06 s without (5 pairs), iterative 4.50 against 5.19 s (4 pairs).
EXPRESS = True
try:  # how long a wait on the critical path spins before it sleeps; a bad value: cosim.usage says so
    SPIN_S = float(os.environ.get("COSIM_SPIN_S", "0.002"))
except ValueError:
    SPIN_S = 0.002


class Receiver:
    """A subscriber read by polling (Zenoh's FIFO channel, no Python callback): no thread hand-off
    and no GIL taken per message by Zenoh's thread. ``wait`` spins on ``try_recv`` with
    ``sched_yield`` for up to ``SPIN_S`` (waking a blocked thread on an idle virtual CPU costs
    ~45 us; a spin without the yield starves the other processes of a 2-core machine), then polls
    at 50 us, then 1 ms, so a long wait costs no CPU."""

    def __init__(self, sub: Any, accept: Callable[[Any], Sequence[bytes]]) -> None:
        self._sub = sub
        self._accept = accept
        self._due: deque[bytes] = deque()

    def wait(self, deadline: float, interrupted: Callable[[], bool] = lambda: False) -> bytes | None:
        """The next payload the run's key opens, or None at ``deadline`` (time.monotonic) or once
        ``interrupted()``. Refused samples are counted by the bus and skipped."""
        due, try_recv, accept = self._due, self._sub.try_recv, self._accept
        if due:
            return due.popleft()
        sample = try_recv()
        if sample is not None:
            due.extend(accept(sample))
            if due:
                return due.popleft()
        now = time.monotonic()
        spin_until = now + SPIN_S
        slow_after = now + 0.05
        yield_ = os.sched_yield
        while True:
            sample = try_recv()
            if sample is not None:
                due.extend(accept(sample))
                if due:
                    return due.popleft()
                continue
            now = time.monotonic()
            if now >= deadline or interrupted():
                return None
            if now < spin_until:
                yield_()
            else:
                time.sleep(5e-5 if now < slow_after else 1e-3)


def _on(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes")


def door() -> bool:
    """Whether this process's sessions link only with holders of the run key (``COSIM_ZENOH_AUTH``)."""
    return _on("COSIM_ZENOH_AUTH")


def wired() -> bool:
    """Whether every process of the run dials every process it links with by its own --connect
    (``COSIM_WIRED=1``, as in every process ``cosim launch`` starts), never through gossip."""
    return _on("COSIM_WIRED")


def _integral(endpoint: str) -> bool:
    """Whether the bytes of a link on this endpoint are out of reach of a process without root:
    TLS (``tls/``, ``quic/``), a unix socket, or TCP on loopback."""
    m = _ENDPOINT.match(endpoint)
    if m is None:
        return False
    proto, where = m.group(1), m.group(2).split("#")[0].split("?")[0]
    if proto in ("tls", "quic", "unixsock-stream"):
        return True
    host = where.rsplit(":", 1)[0].strip("[]").lower()
    return proto == "tcp" and (host.startswith("127.") or host in ("localhost", "::1"))


def _lowlatency(conf: zenoh.Config) -> bool:
    try:
        return json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    except (zenoh.ZError, ValueError):
        return False


def _endpoints(conf: zenoh.Config) -> list[str]:
    """This session's own listen and connect endpoints (a list, or lists per mode)."""
    data = json.loads(str(conf))
    found: list[str] = []
    for part in ("listen", "connect"):
        eps = (data.get(part) or {}).get("endpoints") or []
        for group in eps.values() if isinstance(eps, dict) else [eps]:
            found += [e for e in group if isinstance(e, str)]
    return found


def sealing(key: bytes | None, endpoints: Iterable[str] = ()) -> bool:
    """Whether every message is sealed and every seal required: with a key, unless ``COSIM_SEAL=0``,
    which is only taken behind the door (``COSIM_ZENOH_AUTH=1``: without it, anyone could speak)
    and with every one of this process's ``endpoints`` on TLS or loopback (on a plain link across
    a network, the seal is what keeps anyone on the path from writing into the run).
    `cosim launch` turns the seal off for the children of a run whose key it made itself: that key
    exists only in them, the door admits no one else, and their links are loopback TCP, which no
    process without root can alter; the seal would guard against no one (docs/protocol.md "Trust")."""
    if key is None:
        return False
    value = os.environ.get("COSIM_SEAL", "").strip().lower()
    if value not in ("", "0", "1", "false", "true", "no", "yes"):
        raise ConfigError(f"COSIM_SEAL = {value!r}: expected 1 or 0 (true/false, yes/no)")
    if value in ("0", "false", "no"):
        if not door():
            raise ConfigError("COSIM_SEAL = 0 without COSIM_ZENOH_AUTH = 1: expected the door as well (without both, "
                              "any process that reaches the run could speak in it)")
        exposed = [e for e in endpoints if not _integral(e)]
        if exposed:
            raise ConfigError(f"COSIM_SEAL = 0 with the endpoint {exposed[0]!r}: expected every endpoint on TLS (tls/) "
                              f"or loopback (on a plain link across a network the seal keeps anyone on the path from "
                              f"writing into the run)")
        return False
    return True


def open_session(conf: zenoh.Config, key: bytes | None) -> zenoh.Session:
    """A session; with a run key, one that links only with sessions holding the same key (Zenoh's
    user/password authentication, credentials derived from the key). Zenoh reads the password
    dictionary from a file at open: it lives in a private directory for that moment only."""
    # Off unless asked for (cosim launch and the compose file ask): peers that meet by Zenoh's
    # gossip failed to link in 2 of 12 hand-started runs with it on, 0 of 12 without (here);
    # explicitly wired processes and clients of a keyed router link every time
    if key is None or not door():
        return _open(conf)
    user, password = auth.zenoh_credentials(key)
    with tempfile.TemporaryDirectory(prefix="cosim-auth-") as private:  # mode 0700
        dictionary = os.path.join(private, "users")
        fd = os.open(dictionary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{user}:{password}\n")
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password,
                                                               "dictionary_file": dictionary}))
        return _open(conf)


def check_runtime(value: str) -> None:
    """Refuses (one line) a ``ZENOH_RUNTIME`` Zenoh could not parse: it would panic, backtrace and all."""
    if value.strip() and not _RUNTIME.match(value.strip()):
        raise ConfigError(f"ZENOH_RUNTIME = {value!r}: expected Zenoh's runtime settings, e.g. {ONE_RUNTIME!r} "
                          f"(the default), or leave it unset")


def _open(conf: zenoh.Config) -> zenoh.Session:
    check_runtime(os.environ.get("ZENOH_RUNTIME", ""))
    try:
        return zenoh.open(conf)
    except BaseException as exc:  # Zenoh panics on a ZENOH_RUNTIME it cannot parse (pyo3's PanicException)
        if type(exc).__name__ != "PanicException":
            raise
        value = os.environ.get("ZENOH_RUNTIME", "")
        detail = str(exc).split("code: ", 1)[-1].split(", span", 1)[0]
        raise ConfigError(f"ZENOH_RUNTIME = {value!r}: Zenoh cannot use it ({detail}); expected Zenoh's runtime "
                          f"settings, e.g. {ONE_RUNTIME!r} (the default), or leave it unset") from None


class Bus:
    """One Zenoh session of one process in one run. With a run key (:mod:`cosim.auth`) every put
    is sealed, every received message is opened before anyone sees it, and only tokens tagged with
    the key count; ``key=None`` is an open run (``COSIM_INSECURE=1``), where anyone may speak."""

    def __init__(self, run: str, conf: zenoh.Config, key: bytes | None) -> None:
        self.run = check_run_id(run)
        self.secret = key
        self.sealed = sealing(key, _endpoints(conf))
        self._sealer = auth.Sealer(key) if key is not None and self.sealed else None
        self._opener = auth.Opener(key, self._sealer) if key is not None and self._sealer is not None else None
        self.lowlatency = _lowlatency(conf)
        self.max_put = LOWLATENCY_MAX_BYTES if self.lowlatency else MAX_MESSAGE_BYTES
        self.refused: dict[str, int] = {}  # "<kind> from <name>: <why>" -> count
        self._refused_lock = threading.Lock()
        self._deliver = threading.RLock()
        self._log = logging.getLogger("cosim.bus")
        try:
            self.session = open_session(conf, key)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open a Zenoh session: {exc}") from None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []
        self._lock = threading.Lock()
        self.closed = False
        # observers of every message this process sends or receives (the master's recorder, view)
        self.taps: list[Callable[[str, bytes, int | None], None]] = []

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    def key(self, participant: str, message: str) -> str:
        return f"cosim/{self.run}/{participant}/{message}"

    def refuse(self, key: str, why: str) -> None:
        """Count (and log once per kind, sender and cause) a message the run does not take."""
        parts = key.split("/")
        name, kind = (parts[2], parts[3]) if len(parts) >= 4 else ("?", key)
        what = f"{kind} from {name!r}: {re.sub(r'[0-9]+', 'N', why.split(' (')[0])}"
        with self._refused_lock:
            first = what not in self.refused
            self.refused[what] = self.refused.get(what, 0) + 1
        if first:  # once per kind, sender and cause: a flood must not flood the log too
            self._log.warning("refused %s on %s: %s (further ones are only counted)", kind, key, why)

    def _accept(self, sample: Any) -> list[bytes]:
        """The payloads due with this sample of the run: usually just its own; none (counted) if the
        run's key does not open it; more if it completes a sender's sequence (cosim.auth.Opener)."""
        payload = sample.payload
        size = len(payload)
        if size > MAX_MESSAGE_BYTES:
            self.refuse(str(sample.key_expr), f"{size} bytes, more than {MAX_MESSAGE_BYTES}")
            return []
        if self._opener is None:
            return [payload.to_bytes()]
        att = sample.attachment
        key = str(sample.key_expr)
        ordered = key.endswith(auth.ORDERED_SUFFIXES)  # their seal is the payload's tail
        if att is None and not ordered:  # refused before its payload is copied: a flood costs no memory
            self.refuse(key, "no seal (sent without the run key)")
            return []
        why, due = self._opener.open(key, payload.to_bytes(), None if att is None else att.to_bytes())
        if why is not None:
            self.refuse(key, why)
        return due

    def publish(self, participant: str, message: Message) -> None:
        key = self.key(participant, str(message.__struct_config__.tag))
        self.put(key, codec.encode(message))

    def _publisher(self, key: str, express: bool) -> zenoh.Publisher:
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(
                    key, express=express, congestion_control=zenoh.CongestionControl.BLOCK)
        return pub

    def too_large(self, key: str, size: int) -> MessageTooLargeError:
        if self.lowlatency:
            return MessageTooLargeError(
                f"{key}: a message of {size} bytes, more than the {self.max_put} Zenoh's low-latency transport "
                f"carries (COSIM_LOWLATENCY=1, which `cosim launch` sets): run with COSIM_LOWLATENCY=0")
        return MessageTooLargeError(f"{key}: a message of {size} bytes, more than the {self.max_put} the processes "
                                    f"of a run take")

    def put(self, key: str, payload: bytes) -> None:
        if len(payload) > self.max_put:
            raise self.too_large(key, len(payload))
        pub = self._publisher(key, True)
        if self._sealer is not None:
            pub.put(payload, attachment=self._sealer.seal(key, payload))
        else:
            pub.put(payload)
        for tap in self.taps:
            tap(key, payload, None)

    def sender(self, participant: str, kind: str, ordered: bool = False) -> Callable[[bytes], None]:
        """A put on one key with its publisher declared once (the data plane's hot path).
        ``ordered``: the payloads carry their own origin and order, and whoever takes them
        (``receiver(..., ordered=True)``) refuses one that is not after the last
        (cosim.dataplane.Outputs), so the seal is the MAC alone (cosim.auth, version 2)."""
        key = self.key(participant, kind)
        pub = self._publisher(key, EXPRESS)
        put, limit, too_large = pub.put, self.max_put, self.too_large
        # the size checked here, in the one frame each put takes (it runs on every hop)
        if self._sealer is None:
            def send(payload: bytes) -> None:
                if len(payload) > limit:
                    raise too_large(key, len(payload))
                put(payload)
        elif ordered:
            seal = self._sealer.bare_sealer(key)  # its 17 bytes fit in the limit's headroom

            def send(payload: bytes) -> None:
                if len(payload) > limit:
                    raise too_large(key, len(payload))
                put(seal(payload))
        else:
            general = self._sealer.seal

            def send(payload: bytes) -> None:
                if len(payload) > limit:
                    raise too_large(key, len(payload))
                put(payload, attachment=general(key, payload))
        if not self.taps:
            return send
        taps = self.taps

        def send_tapped(payload: bytes) -> None:
            send(payload)
            for tap in taps:
                tap(key, payload, None)
        return send_tapped

    def receiver(self, key: str, capacity: int = 1024, ordered: bool = False) -> Receiver:
        """Polled subscriber of other processes' messages. Declare it well before the first
        message is due: a put reaches only the subscribers its session knows of already.
        ``ordered``: of ``sender(..., ordered=True)`` payloads, whose order the taker checks."""
        # a ring drops the oldest when full: a flood cannot grow memory or block Zenoh's receive
        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity),
                                              allowed_origin=zenoh.Locality.REMOTE)
        self._entities.append(sub)
        return Receiver(sub, self._accept_ordered() if ordered and self._opener is not None else self._accept)

    def _accept_ordered(self) -> Callable[[Any], tuple[bytes, ...]]:
        """:meth:`_accept` for ordered payloads: the version-2 seal at the payload's end only, in as
        few steps as it takes (it runs once per hop on the critical path: bench/bench_seal.py)."""
        assert self._opener is not None
        verify, refuse, why = self._opener.bare_opener(), self.refuse, auth.unsealed_why

        def accept(sample: Any) -> tuple[bytes, ...]:
            payload = sample.payload
            if len(payload) > MAX_MESSAGE_BYTES:  # refused before a copy: a flood costs no memory
                refuse(str(sample.key_expr), f"{len(payload)} bytes, more than {MAX_MESSAGE_BYTES}")
                return ()
            message, key = payload.to_bytes(), str(sample.key_expr)
            opened = verify(key, message)
            if opened is not None:
                return (opened,)
            refuse(key, why(message))
            return ()
        return accept

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            with self._deliver:  # the order the opener released them in, whichever link brought them
                due = self._accept(sample)
                key = str(sample.key_expr)
                for payload in due:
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
            with self._deliver:
                due = self._accept(sample)
                ts = sample.timestamp
                for payload in due:
                    callback(str(sample.key_expr), payload,
                             ts.get_time_as_ntp64().as_nanos() if ts is not None else None)

        # the bus's messages of other processes: a recorder's own acks are not part of the run
        self._entities.append(self.session.declare_subscriber(key, on_sample, allowed_origin=zenoh.Locality.REMOTE))

    def _logical(self, token_key: str) -> str | None:
        """``cosim/<run>/<name>/alive/<instance>`` of a token key that carries the run's tag, else None."""
        logical, _, tag = token_key.rpartition("/")
        if self.secret is None or hmac.compare_digest(tag, auth.token_tag(self.secret, logical)):
            return logical
        self.refuse(logical.replace("/alive/", "/alive-token/", 1), "liveliness token without the run's tag")
        return None

    def connected_peers(self) -> int:
        return len(list(self.session.info.peers_zid())) + len(list(self.session.info.routers_zid()))

    def token(self, participant: str, instance: str) -> None:
        logical = self.key(participant, f"alive/{instance}")
        tagged = f"{logical}/{auth.token_tag(self.secret, logical)}"
        self._entities.append(self.session.liveliness().declare_token(tagged))

    def watch_liveliness(self, key: str, callback: Callable[[str, bool], None], history: bool = True) -> None:
        """``callback(key, alive)`` for every liveliness token of the run matching ``key``
        (``.../alive/<instance>``, wildcards allowed) appearing/leaving; untagged ones count for nothing."""

        def on_sample(sample: zenoh.Sample) -> None:
            logical = self._logical(str(sample.key_expr))
            if logical is not None:
                callback(logical, sample.kind == zenoh.SampleKind.PUT)

        self._entities.append(self.session.liveliness().declare_subscriber(f"{key}/*", on_sample, history=history))

    def alive(self, key: str, timeout_s: float = 0.5) -> list[str]:
        """Keys (``.../alive/<instance>``) of the run's liveliness tokens matching ``key`` right now."""
        found = []
        for reply in self.session.liveliness().get(f"{key}/*", timeout=timeout_s):
            if reply.ok is not None and (logical := self._logical(str(reply.ok.key_expr))) is not None:
                found.append(logical)
        return found

    def close(self, timeout_s: float = 2.0) -> None:
        """Undeclare everything and close the session, waiting at most ``timeout_s``: with the
        router frozen or unplugged, zenoh's close waits for its own 10 s timeout, and the
        process that closes is on its way out."""
        if self.closed:
            return
        self.closed = True

        def shut() -> None:
            for entity in reversed(self._entities):
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()
            with contextlib.suppress(zenoh.ZError):
                self.session.close()

        worker = threading.Thread(target=shut, name="zenoh-close", daemon=True)
        worker.start()
        worker.join(timeout_s)
