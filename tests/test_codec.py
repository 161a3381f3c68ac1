"""Wire contract: the generated JSON Schemas match the message classes and describe the bytes the
codec puts on the wire (checked with an independent JSON Schema validator)."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema
import msgspec
import numpy as np
import pytest

import schemas
from cosim import codec, records
from schemas.messages import (
    Ack,
    Announce,
    Bye,
    Error,
    Grant,
    Init,
    Output,
    Peer,
    Port,
    Ready,
    Resend,
    Start,
    Stats,
    Stop,
)

ROOT = Path(__file__).resolve().parents[1]


def sample_records(n: int, n_inputs: int = 3, n_outputs: int = 6, n_observe: int = 9) -> np.ndarray:
    """Records with every field set, floats that need all 64 bits (and a NaN, an infinity, -0.0)."""
    rng = np.random.default_rng(11)
    rows = np.zeros(n, records.record_dtype(n_inputs, n_outputs, n_observe))
    rows["seq"] = np.arange(1, n + 1)
    rows["step"] = np.arange(n) // 2
    rows["iteration"] = np.arange(n) % 2
    rows["flags"] = np.where(rows["iteration"] == 0, records.SAVE, records.RESTORE)
    rows["micro_index"] = rows["step"] * 10
    rows["n_micro"] = 10
    rows["input_rows"] = 2
    rows["t"] = (rows["step"] + 1) * 1e-4
    rows["work"] = rng.standard_normal(n) * 1e-9
    rows["compute_s"] = rng.random(n) * 1e-5
    rows["inputs"][:, :2] = rng.standard_normal((n, 2, n_inputs))
    rows["outputs"] = rng.standard_normal((n, n_outputs)) / 3
    rows["observe"] = rng.standard_normal((n, n_observe)) * 1e-7
    if n:
        rows["observe"][0, :3] = (np.nan, np.inf, -0.0)
    return rows


SAMPLES = [
    Announce(run="r", name="robot", role="robot", instance="i", pid=1, host="h", inputs=[Port("force", "N", 3)],
             outputs=[Port("position", "m", 3)], columns=["q1_m"], capabilities=["save-restore"]),
    Init(run="r", name="robot", instance="i", scenario={"scenario": {"name": "x"}}, u0=None),
    Ready(run="r", name="robot", instance="i", outputs=[1.0, 2.0], observe=[0.5]),
    Start(run="r", name="robot", instance="i", grant=64, batch=32, step_timeout_s=1.0, participants=[
        Peer(name="robot", instance="i", inputs=[Port("force", "N", 3)], outputs=[Port("position", "m", 3)],
             y0=[1.0, 2.0, 3.0]),
        Peer(name="workpiece", instance="j", inputs=[Port("position", "m", 3)], outputs=[Port("force", "N", 3)],
             y0=[0.0, -0.0, 1e-300])]),
    Grant(run="r", upto=128),
    Output(run="r", name="workpiece", instance="j", step=7, iteration=2, outputs=[0.1 + 0.2, -1e-300, 5e-324]),
    records.pack("r", "robot", "i", sample_records(5)),
    records.pack("r", "robot", "mono", sample_records(0, 0, 6, 9)),
    Stop(run="r", status="ok", reason="done"),
    Bye(run="r", name="robot", instance="i", stats=Stats(steps=1, commands=2, restores=1, rejected=0, compute_s=0.1)),
    Error(run="r", name="robot", instance="i", step=None, message="boom"),
    Error(run="r", name="robot", instance="i", step=3, message="no output", blame="workpiece"),
    Ack(run="r", name="recorder", instance="k", of="robot", of_instance="i"),
    Resend(run="r", name="robot", instance="i", after=64),
    Resend(run="r", name="robot", instance="i", after=64, before=107),
]


def test_committed_schemas_are_generated_from_the_message_classes() -> None:
    for name in schemas.MESSAGES:
        assert (ROOT / "schemas" / f"{name}.schema.json").read_bytes() == schemas.text(name), \
            f"run python -m schemas to regenerate {name}.schema.json"


@pytest.mark.parametrize("msg", SAMPLES, ids=[f"{type(m).__name__}{i}" for i, m in enumerate(SAMPLES)])
def test_every_message_round_trips_and_matches_its_schema(msg: object) -> None:
    kind = type(msg).__struct_config__.tag  # type: ignore[attr-defined]
    payload = codec.encode(msg)  # type: ignore[arg-type]
    assert codec.decode(kind, payload, "r") == msg
    jsonschema.validate(json.loads(payload), schemas.json_schema(kind))


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\x00garbage", "malformed"),
    (b'{"type":"stop","sche', "malformed"),
    (b'{"type":"step"}', "Invalid value 'step'"),
    (b'{"type":"stop","schema_version":2,"run":"r","status":"maybe","reason":""}', "status"),
    (b'{"type":"stop","schema_version":1,"run":"r","status":"ok","reason":""}', "schema_version"),
    (b'{"type":"stop","schema_version":2,"run":"r","status":"ok","reason":"","extra":1}', "extra"),
    (b'{"type":"result","schema_version":2,"run":"r","status":"ok","reason":""}', "result"),
])
def test_bad_payloads_are_rejected_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode("stop", payload, "r")


def test_a_message_for_another_run_is_rejected() -> None:
    with pytest.raises(codec.DecodeError, match="for run 'other'"):
        codec.decode("stop", codec.encode(Stop(run="other", status="ok", reason="")), "r")


def test_records_pack_and_unpack_bit_for_bit() -> None:
    rows = sample_records(37)
    msg = records.pack("r", "robot", "i", rows)
    assert (msg.n_inputs, msg.n_outputs, msg.n_observe, msg.count) == (3, 6, 9, 37)
    back = records.unpack(codec.decode("results", codec.encode(msg), "r"))  # through the wire's JSON
    assert back.dtype == rows.dtype and back.tobytes() == rows.tobytes()
    assert np.array_equal(records.coefficients(back[3]), rows["inputs"][3, :2])
    # the buffer a participant fills in place gives the same bytes
    buf = records.RecordBuffer("r", "robot", "i", 3, 6, 9, 40)
    for row in rows:
        record = buf.append()
        for field in rows.dtype.names:
            record[field] = row[field]
    assert not buf.full() and len(buf) == 37
    taken = buf.take()
    assert taken == msg and len(buf) == 0


@pytest.mark.parametrize(("change", "reason"), [
    ({"count": 6}, "bytes for 6 records"),
    ({"count": 4}, "bytes for 4 records"),
    ({"n_observe": 8}, "bytes for 5 records"),
    ({"data": b""}, "0 bytes for 5 records"),
    ({"n_inputs": -1}, "n_inputs = -1, expected 0 .. 1000000"),
    ({"count": 10**12}, "count = 1000000000000"),
])
def test_a_block_whose_bytes_do_not_match_its_declared_layout_is_refused(change: dict, reason: str) -> None:
    good = records.pack("r", "robot", "i", sample_records(5))
    bad = codec.decode("results", codec.encode(msgspec.structs.replace(good, **change)), "r")
    with pytest.raises(records.RecordError, match=reason):
        records.unpack(bad)


def _linked_pair(run: str) -> tuple[Any, Any]:
    """Two buses of run ``run`` (the run key of the tests) on one loopback link, once it is up."""
    from cosim import auth
    from cosim.transport import Bus, config, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = auth.load()
    a, b = Bus(run, config("peer", [endpoint], []), key), Bus(run, config("peer", [], [endpoint]), key)
    deadline = time.monotonic() + 10
    while a.connected_peers() == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    return a, b


def test_a_block_of_records_crosses_a_low_latency_link_whatever_the_participant(monkeypatch: pytest.MonkeyPatch) -> None:
    """Zenoh's low-latency transport (`cosim launch`'s) does not fragment: a message over its 48 KiB
    frame is lost with every one after it. A block holds at most ``MAX_BLOCK_BYTES`` of records, so a
    full one of a wide participant (3 x 20 inputs, 30 outputs, 40 observed columns; 64 of its records
    would be 94 kB encoded) and of the paper's robot both arrive, through real sessions on loopback."""
    monkeypatch.setenv("COSIM_LOWLATENCY", "1")
    a, b = _linked_pair("blk")
    try:
        got = b.receiver(b.key("wide", "results"), capacity=8)
        send = a.sender("wide", "results")
        time.sleep(0.3)
        for sizes in ((20, 30, 40), (3, 6, 9)):
            buf = records.RecordBuffer("blk", "wide", "i", *sizes, 64)
            coeffs, out, obs = np.ones((3, sizes[0])), np.ones(sizes[1]), np.ones(sizes[2])
            blocks = []
            for n in range(64 + 100):  # a batch, then a macro step's 100 iterations (as Local.begin_step adds them)
                buf.add(n, n, 0, 0, n, 1, 0.0, 0.0, 0.0, coeffs, out, obs)
                if buf.over():
                    blocks.append(codec.encode(buf.take()))
            blocks.append(codec.encode(buf.take()))
            assert sum(len(records.unpack(codec.decode("results", b, "blk"))) for b in blocks) == 164
            for block in blocks:
                send(block)
                payload = got.wait(time.monotonic() + 5)
                assert payload == block, f"a block of {len(block)} bytes ({sizes}) did not arrive"
        assert a.connected_peers() == 1  # the link still up
    finally:
        b.close()
        a.close()


def test_a_low_latency_session_refuses_in_one_line_what_its_transport_would_lose(monkeypatch: pytest.MonkeyPatch) -> None:
    """Zenoh's low-latency transport loses a message over its 48 KiB frame, and every later one on
    the link (the first pair of sessions below shows it, so that the bound is known to matter). A
    bus on it sends a message of ``LOWLATENCY_MAX_BYTES`` sealed, and refuses one byte more with an
    error naming the key, the size and the way out, before anything leaves: the link carries on."""
    import zenoh

    from cosim.transport import LOWLATENCY_MAX_BYTES, MessageTooLargeError

    monkeypatch.setenv("COSIM_LOWLATENCY", "1")
    a, b = _linked_pair("big")
    try:  # the transport's own limit, without our bound: 49,200 bytes (unsealed, raw) and all after are lost
        got = b.receiver(b.key("w", "results"), capacity=8)
        time.sleep(0.3)
        raw = a.session.declare_publisher(a.key("w", "results"), congestion_control=zenoh.CongestionControl.BLOCK)
        raw.put(bytes(49_200))
        raw.put(bytes(100))
        assert got.wait(time.monotonic() + 1.5) is None
        raw.undeclare()
    finally:
        b.close()
        a.close()
    a, b = _linked_pair("big")
    try:
        assert a.lowlatency and a.max_put == LOWLATENCY_MAX_BYTES
        got = b.receiver(b.key("w", "results"), capacity=8)
        outputs = b.receiver(b.key("w", "output"), capacity=8, ordered=True)
        time.sleep(0.3)
        send = a.sender("w", "output", ordered=True)
        for what, put in (("put", lambda p: a.put(a.key("w", "results"), p)), ("sender", send)):
            with pytest.raises(MessageTooLargeError) as exc:
                put(bytes(LOWLATENCY_MAX_BYTES + 1))
            line = str(exc.value)
            assert "\n" not in line and f"{LOWLATENCY_MAX_BYTES + 1} bytes" in line and "COSIM_LOWLATENCY=0" in line
            assert line.startswith("cosim/big/w/"), line
            put(bytes(LOWLATENCY_MAX_BYTES))
            receiver = got if what == "put" else outputs
            assert receiver.wait(time.monotonic() + 5) == bytes(LOWLATENCY_MAX_BYTES), what
    finally:
        b.close()
        a.close()


def _zenoh_pools(argv: list[str], env: dict[str, str]) -> set[str]:
    """The Zenoh runtimes (thread name prefixes) of a real process of ours once its session is open."""
    from cosim.transport import free_port

    def pools(pid: int) -> set[str]:
        found = set()
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                found.add(Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip().split("-")[0])
        return found & {"rx", "net", "acc", "tx", "app"}

    proc = subprocess.Popen([sys.executable, *argv, "--listen", f"tcp/127.0.0.1:{free_port()}"], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and proc.poll() is None and not pools(proc.pid):
            time.sleep(0.1)
        time.sleep(1.0)  # the session open: every runtime it starts is there by now
        assert proc.poll() is None, f"{argv} exited with {proc.returncode}"
        return pools(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.mark.parametrize(("argv", "runtime", "expected"), [
    (["-m", "robot_node", "--run", "rt"], None, {"rx"}),
    (["-m", "master_node", "scenarios/short.toml", "--out", "OUT", "--run", "rt"], None, {"rx"}),
    (["-m", "robot_node", "--run", "rt"], "()", {"acc"}),
    (["-m", "cosim.cli", "router"], None, {"acc"}),
])
def test_the_master_and_participants_run_zenoh_on_one_runtime(argv: list[str], runtime: str | None,
                                                              expected: set[str], tmp_path: Path) -> None:
    """By default Zenoh polls a link's socket on one runtime (net or acc) and reads its messages on
    another (rx, two workers): two thread wake-ups per message. The master and the participants
    hand every runtime over to one rx worker (cosim.transport.ONE_RUNTIME): real processes, their
    threads read from /proc once their session is open. A ZENOH_RUNTIME of the user's own ("()":
    Zenoh's defaults) is kept, and a router keeps Zenoh's default (one on a single worker stopped
    forwarding mid-run in compose)."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    pools = _zenoh_pools([str(tmp_path / "run") if a == "OUT" else a for a in argv], env)
    if expected == {"rx"}:
        assert pools == {"rx"}, pools
    else:
        assert expected <= pools, pools
