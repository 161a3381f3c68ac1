"""Floor patterns: the bare exchange patterns of the distributed co-simulation with the same hop count,
three OS processes (a coordinator and two workers) on loopback, no models, no codec of the project, so
that the benchmark can report "our step / floor step" ratios measured in the same run.

    python bench/bench_floor.py [--quick] [--peers] [--k 64[,8,...]] [--out bench/results/floor.json]

Patterns (per macro step, N steps, median over R repetitions interleaved across patterns):

- ``direct-1hop`` (Jacobi floor): both workers publish ~58 bytes (6 float64 as JSON) to each other and
  wait for the other's; the coordinator grants steps ahead (``upto`` every k steps, window 2k) and
  receives one batch of k records (400 bytes each) per worker every k steps.
- ``direct-2hop`` (Gauss-Seidel floor): the same, serial: A publishes, B waits for it and publishes,
  A waits for B's before its next step.
- ``hub-2hop`` (the old pattern): the coordinator sends each worker its inputs every step and waits for
  both replies (outputs + the step's record).

Receive strategy, the same in every process of a pattern: ``blocking`` (Python callback into a
``queue.SimpleQueue``, ``get(timeout)``) or ``spin-yield`` (default FIFO handler, ``try_recv`` +
``os.sched_yield``, then 50 us sleeps after a spin budget). Per-hop cost = us per step / hops per step,
so iterative schemes compare as iterations x hops.

``--peers`` adds HELICS (2 value federates + broker, tcp core) and mosaik 3 (2 simulators as processes)
when they import (``pip install -e '.[bench]'``); skipped with a note otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import platform
import queue
import resource
import shlex
import signal
import socket
import statistics
import struct
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PATTERNS = ("direct-1hop", "direct-2hop", "hub-2hop")
RECEIVES = ("blocking", "spin-yield")
PEERS = ("helics", "mosaik")
HOPS = {"direct-1hop": 1, "direct-2hop": 2, "hub-2hop": 2}
RECORD = struct.Struct("<qq6d6d288x")  # seq, step, outputs, inputs, padding: one 400-byte step record
BATCH = struct.Struct("<qqq")  # worker index, first step, record count; the records follow
REPLY = struct.Struct("<H")  # hub reply: length of the JSON outputs; the JSON and one record follow
# outputs: 4-decimal values so that {"s": step, "y": [6 floats]} is ~58 bytes of JSON
TABLE = [[round(((i * 7 + j * 13) % 9973) / 9973, 4) for j in range(6)] for i in range(256)]
SLEEP_S = 50e-6  # spin-yield: poll period after the spin budget
THIS = Path(__file__).resolve()


# ---------------------------------------------------------------------------------------------------------
# child side: zenoh coordinator and workers


def _zenoh_config(listen: str, connect: Sequence[str]) -> Any:
    import zenoh

    from cosim.transport import one_runtime

    one_runtime()  # the runtime our master and participants run Zenoh on (read at the first open): like for like

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")  # the mesh is the explicit endpoints below
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("connect/exit_on_failure", "false")  # the peer may not listen yet: retry
    conf.insert_json5("connect/timeout_ms", "-1")
    if os.environ.get("COSIM_LOWLATENCY", "").strip().lower() in ("1", "true", "yes"):
        # the transport `cosim launch` uses (cosim.transport.config), so the floor is like for like
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


class Receiver:
    """One subscriber with the receive strategy of the run: ``recv(timeout)`` and non-blocking ``poll()``."""

    def __init__(self, session: Any, key: str, mode: str, spin_budget_s: float) -> None:
        self.key = key
        self.spin_budget_s = spin_budget_s
        if mode == "blocking":
            q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            put = q.put
            self._q = q
            self._sub = session.declare_subscriber(key, lambda sample: put(sample.payload.to_bytes()))
            self.recv: Callable[[float], bytes] = self._recv_blocking
            self.poll: Callable[[], bytes | None] = self._poll_blocking
        elif mode == "spin-yield":
            self._sub = session.declare_subscriber(key)
            self.recv = self._recv_spin
            self.poll = self._poll_spin
        else:
            raise ValueError(f"receive strategy {mode!r}: one of {RECEIVES}")

    def _recv_blocking(self, timeout: float) -> bytes:
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"nothing on {self.key} within {timeout} s") from None

    def _poll_blocking(self) -> bytes | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    def _recv_spin(self, timeout: float) -> bytes:
        try_recv = self._sub.try_recv
        sample = try_recv()
        if sample is not None:
            return sample.payload.to_bytes()
        now = t0 = time.perf_counter()
        spin_end, deadline = t0 + self.spin_budget_s, t0 + timeout
        while now < spin_end:
            os.sched_yield()
            sample = try_recv()
            if sample is not None:
                return sample.payload.to_bytes()
            now = time.perf_counter()
        while now < deadline:
            time.sleep(SLEEP_S)
            sample = try_recv()
            if sample is not None:
                return sample.payload.to_bytes()
            now = time.perf_counter()
        raise TimeoutError(f"nothing on {self.key} within {timeout} s")

    def _poll_spin(self) -> bytes | None:
        sample = self._sub.try_recv()
        return None if sample is None else sample.payload.to_bytes()


def _wait_matching(publishers: Iterable[Any], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for pub in publishers:
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no subscriber for {pub.key_expr} within {timeout} s")
            time.sleep(0.005)


def _publisher(session: Any, key: str) -> Any:
    import zenoh

    return session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)


def _coordinator(spec: dict[str, Any]) -> dict[str, Any]:
    import zenoh

    p, n, k, pattern = spec["prefix"], spec["n"], spec["k"], spec["pattern"]
    timeout, setup = spec["step_timeout_s"], spec["setup_timeout_s"]
    session = zenoh.open(_zenoh_config(spec["listen"], spec["connect"]))
    try:
        def mk(key: str) -> Receiver:
            return Receiver(session, key, spec["receive"], spec["spin_budget_s"])

        grant = _publisher(session, f"{p}/g")
        hello = mk(f"{p}/h/*")
        hub = pattern == "hub-2hop"
        if hub:
            inputs = [_publisher(session, f"{p}/s/a"), _publisher(session, f"{p}/s/b")]
            replies = [mk(f"{p}/r/a"), mk(f"{p}/r/b")]
        else:
            batches = mk(f"{p}/r/*")
        seen: set[bytes] = set()
        deadline = time.monotonic() + setup
        while len(seen) < 2:  # each worker says hello once its own publishers have their subscribers
            try:
                msg = hello.recv(max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise TimeoutError(f"hello from {2 - len(seen)} worker(s) missing after {setup} s") from None
            if msg.startswith(b"hello "):
                seen.add(msg)
        _wait_matching([grant] + (inputs if hub else []), setup)
        first = n if hub else min(n, 2 * k)
        t0 = time.perf_counter()
        c0 = time.process_time()
        grant.put(str(first).encode())
        gone: set[bytes] = set()
        deadline = time.monotonic() + setup
        while len(gone) < 2:  # the start is idempotent: repeat it until both workers acknowledged it
            try:
                msg = hello.recv(0.2)
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise TimeoutError("start not acknowledged") from None
                grant.put(str(first).encode())
                continue
            if msg.startswith(b"go "):
                gone.add(msg)
        if hub:
            t0, c0 = time.perf_counter(), time.process_time()  # the coordinator drives every step: from here
            ya = yb = b'{"s":0,"y":[0.0,0.0,0.0,0.0,0.0,0.0]}'
            loads = _json_loads()
            for s in range(n):
                inputs[0].put(yb)
                inputs[1].put(ya)
                ra, rb = replies[0].recv(timeout), replies[1].recv(timeout)
                (la,), (lb,) = REPLY.unpack_from(ra), REPLY.unpack_from(rb)
                ya, yb = ra[REPLY.size:REPLY.size + la], rb[REPLY.size:REPLY.size + lb]
                if loads(ya)["s"] != s or loads(yb)["s"] != s:
                    raise RuntimeError(f"hub: replies out of step at {s}")
            t1, c1 = time.perf_counter(), time.process_time()
            batch_bytes = len(ra)
        else:
            done, granted, batch_bytes = [0, 0], first, 0
            while min(done) < n:
                msg = batches.recv(timeout)
                w, start, count = BATCH.unpack_from(msg)
                if start != done[w] or len(msg) != BATCH.size + count * RECORD.size:
                    raise RuntimeError(f"batch of worker {w}: steps {start}+{count}, expected from {done[w]}")
                done[w] += count
                batch_bytes = max(batch_bytes, len(msg))
                upto = min(n, min(done) + 2 * k)
                if upto > granted:
                    granted = upto
                    grant.put(str(upto).encode())
            t1, c1 = time.perf_counter(), time.process_time()
        grant.put(b"-1")
        bye: set[bytes] = set()
        deadline = time.monotonic() + 5
        while len(bye) < 2 and time.monotonic() < deadline:
            try:
                msg = hello.recv(max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                break
            if msg.startswith(b"bye "):
                bye.add(msg)
        return {"us_per_step": (t1 - t0) / n * 1e6, "cpu_us_per_step": (c1 - c0) / n * 1e6,
                "batch_bytes": batch_bytes, "byes": len(bye)}
    finally:
        session.close()


def _json_loads() -> Callable[[bytes], Any]:
    try:
        import msgspec

        return msgspec.json.decode
    except ImportError:
        return json.loads


def _json_dumps() -> Callable[[Any], bytes]:
    try:
        import msgspec

        return msgspec.json.encode
    except ImportError:
        return lambda obj: json.dumps(obj, separators=(",", ":")).encode()


def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    import zenoh

    p, n, k, pattern, me = spec["prefix"], spec["n"], spec["k"], spec["pattern"], spec["role"]
    timeout, setup = spec["step_timeout_s"], spec["setup_timeout_s"]
    index, other = (0, "b") if me == "a" else (1, "a")
    dumps, loads = _json_dumps(), _json_loads()
    session = zenoh.open(_zenoh_config(spec["listen"], spec["connect"]))
    try:
        def mk(key: str) -> Receiver:
            return Receiver(session, key, spec["receive"], spec["spin_budget_s"])

        hello = _publisher(session, f"{p}/h/{me}")
        results = _publisher(session, f"{p}/r/{me}")
        grants = mk(f"{p}/g")
        hub = pattern == "hub-2hop"
        if hub:
            inputs = mk(f"{p}/s/{me}")
            pubs = [hello, results]
        else:
            data = _publisher(session, f"{p}/d/{me}")
            peer = mk(f"{p}/d/{other}")
            pubs = [hello, results, data]
        _wait_matching(pubs, setup)
        deadline = time.monotonic() + setup
        upto = None
        while upto is None:  # hello until the start (the first grant) comes
            hello.put(f"hello {me}".encode())
            try:
                upto = int(grants.recv(0.05))
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no start within {setup} s") from None
        hello.put(f"go {me}".encode())
        t0, c0 = time.perf_counter(), time.process_time()
        record = bytearray(RECORD.size)
        size = 0
        if hub:
            for s in range(n):
                u = loads(inputs.recv(timeout))
                y = TABLE[s & 255]
                out = dumps({"s": s, "y": y})
                RECORD.pack_into(record, 0, s, s, *y, *u["y"])
                results.put(REPLY.pack(len(out)) + out + record)
                size = len(out)
        else:
            serial_wait_first = pattern == "direct-2hop" and me == "b"
            buf = bytearray(k * RECORD.size)
            first = 0
            for s in range(n):
                if s >= upto:
                    upto = _wait_grant(grants, upto, s, timeout)
                y = TABLE[s & 255]
                if serial_wait_first:
                    u = loads(peer.recv(timeout))
                    out = dumps({"s": s, "y": y})
                    data.put(out)
                else:
                    out = dumps({"s": s, "y": y})
                    data.put(out)
                    u = loads(peer.recv(timeout))
                if u["s"] != s:
                    raise RuntimeError(f"worker {me}: step {u['s']} from {other} at step {s}")
                i = s - first
                RECORD.pack_into(buf, i * RECORD.size, s, s, *y, *u["y"])
                if i + 1 == k or s == n - 1:
                    results.put(BATCH.pack(index, first, i + 1) + buf[:(i + 1) * RECORD.size])
                    first = s + 1
                size = len(out)
        t1, c1 = time.perf_counter(), time.process_time()
        deadline = time.monotonic() + setup
        while upto >= 0:  # the coordinator's end (-1) says every message arrived
            upto = int(grants.recv(max(0.0, deadline - time.monotonic())))
        hello.put(f"bye {me}".encode())
        return {"us_per_step": (t1 - t0) / n * 1e6, "cpu_us_per_step": (c1 - c0) / n * 1e6, "payload_bytes": size}
    finally:
        session.close()


def _wait_grant(grants: Receiver, upto: int, step: int, timeout: float) -> int:
    while True:
        msg = grants.poll()
        while msg is not None:
            upto = max(upto, int(msg))
            msg = grants.poll()
        if upto > step:
            return upto
        value = int(grants.recv(timeout))
        if value < 0:
            raise RuntimeError(f"end before step {step}")
        upto = max(upto, value)


# ---------------------------------------------------------------------------------------------------------
# child side: HELICS and mosaik


def _helics_broker(spec: dict[str, Any]) -> dict[str, Any]:
    import helics as h

    broker = h.helicsCreateBroker("tcp", "floor_broker",
                                  f"--federates=2 --local_interface=127.0.0.1 --port={spec['port']}")
    try:
        if not h.helicsBrokerWaitForDisconnect(broker, int(spec["run_timeout_s"] * 1000)):
            raise TimeoutError("the federates did not finish in time")
        return {}
    finally:
        h.helicsBrokerDisconnect(broker)
        h.helicsBrokerFree(broker)
        h.helicsCloseLibrary()


def _helics_federate(spec: dict[str, Any]) -> dict[str, Any]:
    import helics as h

    me, other, n = spec["role"], "b" if spec["role"] == "a" else "a", spec["n"]
    fi = h.helicsCreateFederateInfo()
    h.helicsFederateInfoSetCoreTypeFromString(fi, "tcp")
    h.helicsFederateInfoSetCoreInitString(
        fi, f"--federates=1 --broker_address=127.0.0.1 --brokerport={spec['port']} --local_interface=127.0.0.1 "
            f"--timeout={int(spec['setup_timeout_s'] * 1000)}ms")
    h.helicsFederateInfoSetTimeProperty(fi, h.HELICS_PROPERTY_TIME_PERIOD, 1.0)
    fed = h.helicsCreateValueFederate(f"floor_{me}", fi)
    try:
        pub = h.helicsFederateRegisterGlobalPublication(fed, f"floor/{me}", h.HELICS_DATA_TYPE_VECTOR, "")
        sub = h.helicsFederateRegisterSubscription(fed, f"floor/{other}", "")
        h.helicsFederateEnterExecutingMode(fed)
        t0, c0 = time.perf_counter(), time.process_time()
        for s in range(n):
            h.helicsPublicationPublishVector(pub, [float(s)] + TABLE[s & 255][1:])
            granted = h.helicsFederateRequestTime(fed, s + 1)
            u = h.helicsInputGetVector(sub)
            if int(granted) != s + 1 or int(u[0]) != s:
                raise RuntimeError(f"helics {me}: granted {granted}, value of step {u[0]} at step {s}")
        t1, c1 = time.perf_counter(), time.process_time()
        return {"us_per_step": (t1 - t0) / n * 1e6, "cpu_us_per_step": (c1 - c0) / n * 1e6}
    finally:
        h.helicsFederateDisconnect(fed)
        h.helicsFederateFree(fed)
        h.helicsFederateInfoFree(fi)
        h.helicsCloseLibrary()


def _mosaik_world(spec: dict[str, Any]) -> dict[str, Any]:
    import mosaik

    cmd = f"{shlex.quote(sys.executable)} {shlex.quote(str(THIS))} --_mosaik-sim %(addr)s"
    sim_config: Any = {"A": {"cmd": cmd, "posix": True}, "B": {"cmd": cmd, "posix": True}}
    world = mosaik.World(sim_config, mosaik_config={"addr": ("127.0.0.1", spec["port"]),
                                                    "start_timeout": spec["setup_timeout_s"], "stop_timeout": 10},
                         skip_greetings=True, configure_logging=False)
    with world:
        a = world.start("A").M()
        b = world.start("B").M()
        zero = {"y": [0.0] * 6}
        world.connect(a, b, ("y", "u"), time_shifted=True, initial_data=zero)  # Jacobi: both see t - 1
        world.connect(b, a, ("y", "u"), time_shifted=True, initial_data=zero)
        t0 = time.perf_counter()
        world.run(until=spec["n"], print_progress=False)
        t1 = time.perf_counter()
    return {"us_per_step": (t1 - t0) / spec["n"] * 1e6}


def _mosaik_sim(addr: str) -> None:
    import asyncio

    import mosaik_api_v3

    meta: Any = {"api_version": "3.0", "type": "time-based",
                 "models": {"M": {"public": True, "params": [], "attrs": ["u", "y"]}}}

    class FloorSim(mosaik_api_v3.Simulator):
        def __init__(self) -> None:
            super().__init__(meta)
            self.y: list[float] = [0.0] * 6

        def init(self, sid: str, time_resolution: float = 1.0, **params: Any) -> Any:
            return self.meta

        def create(self, num: int, model: str, **params: Any) -> Any:
            return [{"eid": "m0", "type": model}]

        def step(self, time: int, inputs: Any, max_advance: int) -> int:
            u = next(iter(inputs["m0"]["u"].values()))
            if time > 0 and int(u[0]) != time - 1:
                raise RuntimeError(f"mosaik: input of step {u[0]} at {time}")
            self.y = [float(time)] + TABLE[time & 255][1:]
            return time + 1

        def get_data(self, outputs: Any) -> Any:
            return {"m0": {"y": self.y}}

    host, port = addr.rsplit(":", 1)
    asyncio.run(mosaik_api_v3.run_as_client(FloorSim(), host, int(port)))


def _child(spec: dict[str, Any]) -> dict[str, Any]:
    role = spec["role"]
    if spec["pattern"] == "helics":
        return _helics_broker(spec) if role == "coord" else _helics_federate(spec)
    if spec["pattern"] == "mosaik":
        return _mosaik_world(spec)
    return _coordinator(spec) if role == "coord" else _worker(spec)


# ---------------------------------------------------------------------------------------------------------
# bench side


def _free_ports(count: int) -> list[int]:
    socks = []
    try:
        for _ in range(count):  # held open together: distinct ports
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.bind(("127.0.0.1", 0))
            socks.append(sock)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _kill(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # its own session: its group is itself and its children
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


def _tail(text: str | None, lines: int = 8) -> str:
    return "\n".join((text or "").strip().splitlines()[-lines:])


def _machine_busy_s() -> float:
    """CPU seconds the whole machine spent busy since boot (all cores, /proc/stat), 0 where unknown."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return 0.0
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in fields[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _run_children(specs: list[dict[str, Any]], timeout: float) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """Start one process per spec, wait for all (``timeout`` in all), return each one's JSON line and the
    CPU use (ours: these processes and the ones they waited for; other: the rest of the machine meanwhile);
    every process is killed on every way out, and a failure reports the stderr of each."""
    procs: list[subprocess.Popen[str]] = []
    done: dict[int, tuple[str, str]] = {}
    wall0, busy0, ours0 = time.monotonic(), _machine_busy_s(), _children_cpu_s()
    try:
        for spec in specs:
            procs.append(subprocess.Popen([sys.executable, str(THIS), "--_child", json.dumps(spec)],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          text=True, cwd=str(ROOT), start_new_session=True))
        deadline = time.monotonic() + timeout
        for i, proc in enumerate(procs):
            try:
                done[i] = proc.communicate(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise RuntimeError(f"{specs[i]['pattern']} {specs[i]['role']}: no end within {timeout:.0f} s") from None
            if proc.returncode != 0:
                raise RuntimeError(f"{specs[i]['pattern']} {specs[i]['role']} exited {proc.returncode}")
        wall, busy, ours = time.monotonic() - wall0, _machine_busy_s() - busy0, _children_cpu_s() - ours0
        usage = {"wall_s": wall, "cpu_ours_s": ours, "cpu_other_s": max(0.0, busy - ours),
                 "other_cores": max(0.0, busy - ours) / wall}
        return [json.loads(out.strip().splitlines()[-1]) for out, _ in done.values()], usage
    except RuntimeError as e:
        details = []
        for i, proc in enumerate(procs):
            _kill(proc)
            if i not in done:
                with contextlib.suppress(subprocess.TimeoutExpired, ValueError, OSError):
                    done[i] = proc.communicate(timeout=5)
            err = _tail(done.get(i, ("", ""))[1])
            details.append(f"--- {specs[i]['role']} (exit {proc.returncode}):\n{err}" if err else
                           f"--- {specs[i]['role']} (exit {proc.returncode})")
        raise RuntimeError(f"{e}\n" + "\n".join(details)) from None
    finally:
        for proc in procs:
            _kill(proc)


def run_zenoh(pattern: str, receive: str, n: int, k: int, spin_budget_s: float = 0.002,
              step_timeout_s: float = 10.0) -> dict[str, Any]:
    """One run of a zenoh floor pattern: three processes, the coordinator's time per step."""
    if pattern not in PATTERNS:
        raise ValueError(f"pattern {pattern!r}: one of {PATTERNS}")
    pc, pa, pb = _free_ports(3)
    ep = "tcp/127.0.0.1:{}".format
    base = {"pattern": pattern, "receive": receive, "n": n, "k": k, "spin_budget_s": spin_budget_s,
            "step_timeout_s": step_timeout_s, "setup_timeout_s": 30.0, "prefix": f"floor/{uuid.uuid4().hex[:12]}"}
    specs = [{**base, "role": "coord", "listen": ep(pc), "connect": []},
             {**base, "role": "a", "listen": ep(pa), "connect": [ep(pc)]},
             {**base, "role": "b", "listen": ep(pb), "connect": [ep(pc), ep(pa)]}]
    (c, a, b), usage = _run_children(specs, 60 + n * 5e-3)
    return {**usage, "pattern": pattern, "receive": receive, "k": None if pattern == "hub-2hop" else k, "n": n,
            "us_per_step": c["us_per_step"], "workers_us_per_step": [a["us_per_step"], b["us_per_step"]],
            "payload_bytes": a["payload_bytes"], "to_coordinator_bytes": c["batch_bytes"],
            "cpu_us_per_step": c["cpu_us_per_step"] + a["cpu_us_per_step"] + b["cpu_us_per_step"],
            "cpu_us_per_step_coordinator_a_b": [c["cpu_us_per_step"], a["cpu_us_per_step"], b["cpu_us_per_step"]]}


def run_peer(name: str, n: int) -> dict[str, Any]:
    """One run of HELICS (broker + 2 federates) or mosaik (world + 2 simulator processes)."""
    (port,) = _free_ports(1)
    base = {"pattern": name, "n": n, "port": port, "setup_timeout_s": 30.0, "run_timeout_s": 60 + n * 0.02}
    if name == "helics":
        outs, usage = _run_children([{**base, "role": "coord"}, {**base, "role": "a"}, {**base, "role": "b"}],
                                    90 + n * 0.02)
        per_step = max(o["us_per_step"] for o in outs[1:])
        cpu = sum(o["cpu_us_per_step"] for o in outs[1:])  # the two federates; the broker is not counted
    elif name == "mosaik":
        outs, usage = _run_children([{**base, "role": "coord"}], 90 + n * 0.02)
        per_step, cpu = outs[0]["us_per_step"], None  # the simulators' CPU is not measured
    else:
        raise ValueError(f"peer {name!r}: one of {PEERS}")
    return {**usage, "pattern": name, "receive": name, "k": None, "n": n, "us_per_step": per_step,
            "cpu_us_per_step": cpu}


def machine_info() -> dict[str, Any]:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from importlib.metadata import version

        zv = version("eclipse-zenoh")
    except Exception:  # noqa: BLE001
        zv = "?"
    return {"platform": platform.platform(), "node": platform.node(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "cpu_affinity": len(os.sched_getaffinity(0)), "cpu_model": model,
            "zenoh": zv, "loadavg": list(os.getloadavg())}


def _peer_available(name: str) -> str | None:
    mods = {"helics": ("helics",), "mosaik": ("mosaik", "mosaik_api_v3")}[name]
    missing = [m for m in mods if importlib.util.find_spec(m) is None]
    return f"{name}: not installed ({', '.join(missing)}; pip install -e '.[bench]')" if missing else None


def measure(patterns: Sequence[str] = PATTERNS, n: int = 20000, reps: int = 3, k: int | Sequence[int] = 64,
            receive: Sequence[str] = RECEIVES, peers: bool | Sequence[str] = False, peer_n: int | None = None,
            spin_budget_s: float = 0.002, step_timeout_s: float = 10.0,
            log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every (pattern, receive, k) and peer, ``reps`` times interleaved (the order rotates each repetition);
    returns {"machine", "config", "rows" (median/min/max us per step, hops, us per hop), "runs", "notes"}."""
    ks = [k] if isinstance(k, int) else list(k)
    receive = [receive] if isinstance(receive, str) else list(receive)
    configs: list[tuple[str, str, int | None]] = []
    for pat in patterns:
        for rcv in receive:
            configs += [(pat, rcv, kk) for kk in ks] if pat != "hub-2hop" else [(pat, rcv, None)]
    notes: list[str] = []
    peer_names = list(PEERS if peers is True else (peers or []))
    for name in peer_names:
        missing = _peer_available(name)
        if missing:
            notes.append(f"skipped {missing}")
        else:
            configs.append((name, name, None))
    peer_n = peer_n or min(n, 5000)
    machine = machine_info()
    runs: dict[tuple[str, str, int | None], list[dict[str, Any]]] = {c: [] for c in configs}
    failed: set[tuple[str, str, int | None]] = set()
    for rep in range(reps):
        order = configs[rep % len(configs):] + configs[:rep % len(configs)] if configs else []
        for cfg in order:
            pat, rcv, kk = cfg
            if cfg in failed:
                continue
            if pat in PEERS:
                try:
                    r = run_peer(pat, peer_n)
                except RuntimeError as e:  # an optional peer that does not run is a note, not a failure
                    failed.add(cfg)
                    notes.append(f"skipped {pat}: {e}")
                    continue
            else:
                r = run_zenoh(pat, rcv, n, kk or 1, spin_budget_s, step_timeout_s)
                r["k"] = kk
            runs[cfg].append(r)
            if log:
                log(f"rep {rep + 1}/{reps} {pat} {rcv} k={kk or '-'}: {r['us_per_step']:.1f} us/step")
    rows = []
    for cfg, rs in runs.items():
        if not rs:
            continue
        pat, rcv, kk = cfg
        vals = [r["us_per_step"] for r in rs]
        med = statistics.median(vals)
        hops = HOPS.get(pat)
        cpus = [r["cpu_us_per_step"] for r in rs if r.get("cpu_us_per_step") is not None]
        rows.append({"pattern": pat, "receive": rcv, "k": kk, "n": rs[0]["n"], "hops": hops, "median_us": med,
                     "min_us": min(vals), "max_us": max(vals), "us_per_hop": med / hops if hops else None,
                     "reps": vals, "cpu_us_per_step": statistics.median(cpus) if cpus else None,
                     "other_cores": statistics.median(r["other_cores"] for r in rs),
                     "payload_bytes": rs[0].get("payload_bytes"),
                     "to_coordinator_bytes": rs[0].get("to_coordinator_bytes")})
    machine["loadavg_end"] = list(os.getloadavg())
    return {"date": datetime.now(UTC).isoformat(), "machine": machine,
            "config": {"patterns": list(patterns), "n": n, "reps": reps, "k": ks, "receive": receive,
                       "peers": peer_names, "peer_n": peer_n, "spin_budget_s": spin_budget_s,
                       "step_timeout_s": step_timeout_s},
            "rows": rows, "runs": [r for rs in runs.values() for r in rs], "notes": notes}


def markdown(result: dict[str, Any]) -> str:
    m, c = result["machine"], result["config"]
    lines = [f"Floor patterns, {result['date'][:10]}, {m['node']}, {m['cpu_count']} CPUs ({m['cpu_model']}), "
             f"zenoh {m['zenoh']}, N = {c['n']} steps (peers {c['peer_n']}), medians of {c['reps']} interleaved "
             f"runs, load average {m['loadavg'][0]:.2f} -> {m['loadavg_end'][0]:.2f}", "",
             "| pattern | receive | k | hops/step | median us/step | min | max | us/hop | CPU us/step | "
             "other load [cores] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        per_hop = f"{r['us_per_hop']:.1f}" if r["us_per_hop"] else "-"
        cpu = f"{r['cpu_us_per_step']:.0f}" if r["cpu_us_per_step"] is not None else "-"
        lines.append(f"| {r['pattern']} | {r['receive']} | {r['k'] or '-'} | {r['hops'] or '-'} | "
                     f"{r['median_us']:.1f} | {r['min_us']:.1f} | {r['max_us']:.1f} | {per_hop} | {cpu} | "
                     f"{r['other_cores']:.2f} |")
    lines += ["", "CPU us/step: process CPU time (all threads) of the three processes while stepping (HELICS: the two "
              "federates; mosaik: not measured). Other load: CPU cores busy with processes not of the run, meanwhile "
              "(/proc/stat), a sign of a shared machine."]
    lines += [f"\n- {note}" for note in result["notes"]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_child"]:  # one process of a pattern, started by _run_children
        print(json.dumps(_child(json.loads(argv[1]))), flush=True)
        return
    if argv[:1] == ["--_mosaik-sim"]:  # a mosaik simulator, started by mosaik's cmd starter
        _mosaik_sim(argv[1])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 3000, R = 1")
    ap.add_argument("--peers", action="store_true", help="also HELICS and mosaik, if they import")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "floor.json"))
    ap.add_argument("--n", type=int, help="steps per run (default 20000, --quick 3000)")
    ap.add_argument("--reps", type=int, help="repetitions (default 3, --quick 1)")
    ap.add_argument("--peer-n", type=int, help="steps per HELICS/mosaik run (default min(N, 5000))")
    ap.add_argument("--k", default="64", help="batch/grant block in steps, comma-separated for a sweep")
    ap.add_argument("--patterns", default=",".join(PATTERNS))
    ap.add_argument("--receive", default=",".join(RECEIVES))
    ap.add_argument("--spin-budget-ms", type=float, default=2.0)
    args = ap.parse_args(argv)
    n = args.n or (3000 if args.quick else 20000)
    reps = args.reps or (1 if args.quick else 3)
    result = measure(patterns=args.patterns.split(","), n=n, reps=reps, k=[int(x) for x in args.k.split(",")],
                     receive=args.receive.split(","), peers=args.peers, peer_n=args.peer_n,
                     spin_budget_s=args.spin_budget_ms / 1000, log=lambda s: print(s, file=sys.stderr, flush=True))
    text = markdown(result)
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**result, "markdown": text}, indent=2))


if __name__ == "__main__":
    main()
