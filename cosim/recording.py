"""Recording a run to MCAP, as an observer on the bus (like a bag recorder).

``cosim record`` subscribes to ``cosim/<run>/**`` and writes every message exchanged, one MCAP
channel per key expression, each with the JSON Schema of its message type (``schemas/``), so a
generic MCAP reader decodes every message from the file alone. Per message: log time (received),
publish time (the publisher's Zenoh timestamp), a per-channel sequence number; the simulated time
is in the message (``t``). The scenario and the software version go in as metadata, the scenario
file as an attachment.

Off the critical path: the subscriber callback only appends to a list; a writer thread drains it
in batches. Chunks are small (256 KiB) and flushed as they close, so a kill -9 at any moment
leaves every complete chunk readable; ``cosim recover`` rewrites such a file as a valid, indexed
one.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import schemas
from cosim import __version__

CHUNK_BYTES = 256 * 1024


def message_kind(key: str) -> str | None:
    """The message type of a key expression ``cosim/<run>/<participant>/<message>``."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == "cosim" and parts[3] in schemas.MESSAGES:
        return parts[3]
    return None


class McapLog:
    """An MCAP file of bus messages; ``add`` is thread-safe and cheap, ``drain`` writes."""

    def __init__(self, path: str | Path, run: str) -> None:
        self.path = Path(path)
        self.run = run
        self._fh = open(self.path, "wb")  # noqa: SIM115 (owned until close)
        self.writer = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=CompressionType.LZ4)
        self.writer.start(profile="", library=f"cosim {__version__}")
        self._schemas = {name: self.writer.register_schema(f"cosim.{name}", "jsonschema", schemas.text(name))
                         for name in schemas.MESSAGES}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._pending: list[tuple[str, bytes, int, int]] = []
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.written = 0
        self.closed = False

    def add(self, key: str, payload: bytes, publish_ns: int | None = None) -> None:
        now = time.time_ns()
        with self._lock:
            self._pending.append((key, payload, now, publish_ns or now))

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        now = time.time_ns()
        self.writer.add_attachment(now, now, name, media_type, data)

    def write(self, key: str, payload: bytes, log_ns: int, pub_ns: int) -> None:
        """Write one message now (the writer's thread only)."""
        kind = message_kind(key)
        if kind is None:
            return
        channel = self._channels.get(key)
        if channel is None:
            channel = self.writer.register_channel(key, "json", self._schemas[kind], {"message": kind})
            self._channels[key] = channel
            self._seq[key] = 0
        self._seq[key] += 1
        self.writer.add_message(channel, log_ns, payload, pub_ns, self._seq[key])
        self.counts[key] = self.counts.get(key, 0) + 1
        self.written += 1

    def flush(self) -> None:
        self._fh.flush()

    def drain(self) -> int:
        with self._lock:
            batch, self._pending = self._pending, []
        for key, payload, log_ns, pub_ns in batch:
            self.write(key, payload, log_ns, pub_ns)
        self._fh.flush()
        return len(batch)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.drain()
        self.writer.finish()
        self._fh.close()


def open_log(path: Path, run: str, scenario_file: Path | None, scenario: dict[str, Any] | None) -> McapLog:
    """An MCAP log of run ``run`` with the version and scenario as metadata and the file attached."""
    log = McapLog(path, run)
    log.metadata("cosim", {"version": __version__, "run": run, "schema_version": str(schemas.SCHEMA_VERSION)})
    if scenario is not None:
        log.metadata("scenario", {"name": str(scenario["scenario"]["name"]), "scenario": json.dumps(scenario)})
    if scenario_file is not None:
        log.attach(scenario_file.name, "application/toml", scenario_file.read_bytes())
    return log


def record_stream(stream: BinaryIO, log: McapLog, flush_s: float = 0.05) -> McapLog:
    """Write the frames of a master's tap (``cosim.observer``) until the pipe closes, flushing
    every ``flush_s`` so that a kill leaves every complete chunk on disk."""
    from cosim.observer import read_frames

    last = time.monotonic()
    try:
        for key, payload, log_ns, pub_ns in read_frames(stream):
            log.write(key, payload, log_ns, pub_ns or log_ns)
            now = time.monotonic()
            if now - last > flush_s:
                log.flush()
                last = now
    finally:
        log.close()
    return log


def record(run: str, out: Path, conf: Any, scenario_file: Path | None = None, ready: threading.Event | None = None,
           stop: threading.Event | None = None, grace_s: float = 1.0, idle_timeout_s: float = 600.0) -> McapLog:
    """Record run ``run`` until its master says stop (plus ``grace_s`` for the byes), the master
    leaves, or ``stop`` is set."""
    from cosim.transport import Bus

    log = McapLog(out, run)
    log.metadata("cosim", {"version": __version__, "run": run, "schema_version": str(schemas.SCHEMA_VERSION)})
    if scenario_file is not None:
        log.attach(scenario_file.name, "application/toml", scenario_file.read_bytes())
    bus = Bus(run, conf)
    finished = stop or threading.Event()
    end_at: list[float] = []
    saw_init = threading.Event()

    def on_sample(key: str, payload: bytes, publish_ns: int | None) -> None:
        log.add(key, payload, publish_ns)
        if key.endswith("/master/stop"):
            end_at.append(time.monotonic() + grace_s)
        elif key.endswith("/init") and not saw_init.is_set():
            saw_init.set()
            try:
                data = json.loads(payload)["scenario"]
                log_meta.append({"name": str(data["scenario"]["name"]), "scenario": json.dumps(data)})
            except (ValueError, KeyError, TypeError):
                pass

    log_meta: list[dict[str, str]] = []
    bus.subscribe_raw(f"cosim/{run}/**", on_sample)
    bus.watch_liveliness(f"cosim/{run}/master/alive/*",
                         lambda key, alive: None if alive else end_at.append(time.monotonic() + grace_s))
    deadline = time.monotonic() + 30.0
    while bus.connected_peers() == 0 and time.monotonic() < deadline and not finished.is_set():
        time.sleep(0.02)
    time.sleep(0.1)  # let the subscription reach the peers before saying ready
    if ready is not None:
        ready.set()
    last = time.monotonic()
    try:
        while not finished.is_set():
            if log.drain():
                last = time.monotonic()
            if log_meta:
                log.metadata("scenario", log_meta.pop())
            now = time.monotonic()
            if (end_at and now > min(end_at)) or now - last > idle_timeout_s:
                break
            finished.wait(0.05)
    finally:
        bus.close()
        log.close()
    return log


MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ValueError):
    """A file that is not a cosim recording: one line, exit code 2."""


def check_recording(path: str | Path) -> str:
    """The run id of a cosim MCAP recording; :class:`RecordingError` for anything else."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    with open(p, "rb") as fh:
        head = fh.read(len(MAGIC))
    if len(head) == 0:
        raise RecordingError(f"{p}: empty file, expected an MCAP recording")
    if head != MAGIC:
        raise RecordingError(f"{p}: not an MCAP file (it does not start with the MCAP magic bytes)")
    for _schema, channel, _msg in read_messages(p):
        if message_kind(channel.topic) is not None:
            return channel.topic.split("/")[1]
    raise RecordingError(f"{p}: no cosim messages in it (expected channels cosim/<run>/<participant>/<message>)")


def read_messages(path: str | Path) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every message of a (possibly truncated) MCAP file, in file order, with plain mcap."""
    schemas_by_id: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas_by_id[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    ch = channels[rec.channel_id]
                    yield schemas_by_id.get(ch.schema_id), ch, rec
        except (McapError, EOFError, ValueError, OSError, struct.error):
            return  # a truncated tail: everything before it was yielded


def paced(path: str | Path, speed: float) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """``read_messages`` at ``speed`` times the recorded pace (0: as fast as possible)."""
    start_wall = time.monotonic()
    start_log: int | None = None
    for item in read_messages(path):
        if speed > 0:
            log_time = item[2].log_time
            start_log = log_time if start_log is None else start_log
            lag = (log_time - start_log) / 1e9 / speed - (time.monotonic() - start_wall)
            if lag > 0:
                time.sleep(lag)
        yield item


def recover(src: str | Path, dst: str | Path) -> int:
    """Rewrite the readable part of ``src`` as a valid, indexed MCAP file; returns the count."""
    count = 0
    with open(dst, "wb") as fh:
        writer = Writer(fh, chunk_size=CHUNK_BYTES, compression=CompressionType.LZ4)
        writer.start(profile="", library=f"cosim {__version__} (recovered)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, ch, msg in read_messages(src):
            if ch.id not in channel_ids:
                sid = 0
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schema_ids[schema.id]
                channel_ids[ch.id] = writer.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            writer.add_message(channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            count += 1
        writer.finish()
    return count


FIELD_UNITS = {"t": "t_s", "h": "h_s", "work": "work_J", "compute_s": "compute_s"}


def _port_names(ports: list[dict[str, Any]]) -> list[str]:
    axes = "xyz"
    names = []
    for p in ports:
        for k in range(p["size"]):
            suffix = axes[k] if p["size"] == 3 else str(k)
            names.append(f"{p['name']}_{suffix}_{p['unit'].replace('/', '_')}")
    return names


def export_csv(path: str | Path, out_dir: str | Path, parquet: bool = False) -> list[Path]:
    """One CSV (or Parquet) table per channel; columns are the schema's fields, arrays spread over
    one column per component, named after the participant's announced ports and columns (units)."""
    import csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict[str, Any]]] = {}
    names: dict[str, dict[str, list[str]]] = {}
    for _schema, channel, message in read_messages(path):
        body = json.loads(message.data)
        topic = channel.topic
        participant = topic.split("/")[2]
        if body.get("type") == "announce":
            names[participant] = {"inputs": _port_names(body["inputs"]), "outputs": _port_names(body["outputs"]),
                                  "observe": list(body["columns"])}
        flat: dict[str, Any] = {"log_time_ns": message.log_time, "publish_time_ns": message.publish_time,
                                "sequence": message.sequence}
        labels = names.get(participant, {})
        for key, value in body.items():
            if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
                cols = labels.get(key) if key in ("outputs", "observe") else None
                for i, v in enumerate(value):
                    flat[cols[i] if cols and i < len(cols) else f"{key}_{i}"] = v
            elif isinstance(value, list) and value and all(isinstance(v, list) for v in value):  # input polynomial
                cols = labels.get("inputs")
                for i, row in enumerate(value):
                    for j, v in enumerate(row):
                        flat[f"inputs_s{i}_{cols[j] if cols and j < len(cols) else j}"] = v
            elif isinstance(value, (dict, list)):
                flat[key] = json.dumps(value)
            else:
                flat[FIELD_UNITS.get(key, key)] = value
        rows.setdefault(topic, []).append(flat)
    files = []
    for topic, items in rows.items():
        fields: list[str] = []
        for item in items:
            fields += [k for k in item if k not in fields]
        stem = "_".join(topic.split("/")[2:])
        if parquet:
            import pyarrow as pa
            import pyarrow.parquet as pq

            target = out / f"{stem}.parquet"
            pq.write_table(pa.Table.from_pylist([{k: item.get(k) for k in fields} for item in items]), target)
        else:
            target = out / f"{stem}.csv"
            with open(target, "w", newline="", encoding="utf-8") as fh:
                writer = csv.DictWriter(fh, fieldnames=fields)
                writer.writeheader()
                writer.writerows(items)
        files.append(target)
    return files


def redrive(path: str | Path, role: str, overrides: list[str] | None = None,
            factories: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run one subsystem fresh against the other's recorded outputs: the recorded init and step
    commands (inputs, save/restore flags, in order) go to a new model built from the recorded
    scenario (plus ``overrides``); its outputs are compared with the recorded results.

    Returns per-command differences and a summary; identical models give identical bits."""
    import numpy as np

    from cosim import codec
    from cosim.scenario import Scenario, validate

    init = None
    commands: list[Any] = []
    recorded: dict[int, Any] = {}
    for _schema, channel, message in read_messages(path):
        parts = channel.topic.split("/")
        if len(parts) != 4 or parts[2] != role:
            continue
        try:
            if parts[3] == "init" and init is None:
                init = codec.decode("init", message.data)
            elif parts[3] == "step":
                commands.append(codec.decode("step", message.data))
            elif parts[3] == "result":
                res = codec.decode("result", message.data)
                recorded[res.seq] = res
        except codec.DecodeError:
            continue
    if init is None:
        raise RecordingError(f"{path}: no init message for {role!r}; recorded participants are the ones to redrive")
    sc = Scenario(validate(init.scenario, "recording"), source=str(path))
    if overrides:
        sc = sc.with_overrides(overrides)
    if factories is None:
        from master_node.harness import load_participant

        model = load_participant(role, sc)
    else:
        model = factories[role](sc)
    model.initial_outputs(None if init.u0 is None else np.asarray(init.u0, dtype=np.float64))
    rows = []
    for cmd in commands:
        if cmd.restore:
            model.restore()
        if cmd.save:
            model.save()
        y = model.step(cmd.micro_index, cmd.n_micro, np.asarray(cmd.inputs, dtype=np.float64))
        ref = recorded.get(cmd.seq)
        if ref is None:
            continue
        diff = np.abs(y - np.asarray(ref.outputs, dtype=np.float64))
        rows.append({"seq": cmd.seq, "step": cmd.step, "iteration": cmd.iteration, "t_s": ref.t,
                     "identical": bool(np.array_equal(y, np.asarray(ref.outputs, dtype=np.float64))),
                     "max_abs_diff": float(diff.max()) if diff.size else 0.0})
    model.close()
    return {"role": role, "overrides": list(overrides or []), "commands": len(commands), "compared": len(rows),
            "identical": sum(r["identical"] for r in rows),
            "max_abs_diff": max((r["max_abs_diff"] for r in rows), default=0.0), "per_command": rows}
