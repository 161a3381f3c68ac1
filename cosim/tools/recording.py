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

Every reader here reads through :mod:`cosim.tools.mcapscan`: a damaged record (flipped bytes, a zeroed
block, a cut end) is skipped whole, CRCs checked, and reading carries on with the intact records
after it. What each reader then does with a gap: ``recover`` keeps every intact message, the
metadata, schemas and attachments, and says what it saved and dropped per channel; ``export``,
``replay`` (Rerun, bus) read the intact part and warn (:class:`DamagedRecording`, one line);
``redrive`` stops at the first gap in its subsystem's records (the model's state after a gap is
unknown) and warns; ``cosim compare`` (``runlog.read_series``) refuses a series with missing steps,
naming them, and compares a series that is only cut short, with a warning.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import os
import sys
import threading
import time
import uuid
import warnings
from collections import Counter, deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

import schemas
from cosim import __version__
from cosim.tools.mcapscan import McapScan, NotMcapError

CHUNK_BYTES = 256 * 1024
COMPRESSION = CompressionType.LZ4


def message_kind(key: str) -> str | None:
    """The message type of a key expression ``cosim/<run>/<participant>/<message>``."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == "cosim" and parts[3] in schemas.MESSAGES:
        return parts[3]
    return None


class McapLog:
    """An MCAP file of bus messages; ``add`` is thread-safe and cheap, ``drain`` writes."""

    def __init__(self, path: str | Path, run: str, compression: CompressionType = COMPRESSION,
                 data_crc: bool = False) -> None:
        """``data_crc``: the data section's CRC too, so that damage outside the chunks (header,
        metadata, indexes) is seen; a second crc32 over every byte (1 GB/s here), so only where
        the writer is off the run's critical path: the recorder's process, not mono's thread."""
        self.path = Path(path)
        self.run = run
        self._fh = open(self.path, "wb")  # noqa: SIM115 (owned until close)
        self.writer = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=compression, enable_data_crcs=data_crc)
        self.writer.start(profile="", library=f"cosim {__version__}")
        self._schemas = {name: self.writer.register_schema(f"cosim.{name}", "jsonschema", schemas.text(name))
                         for name in schemas.MESSAGES}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._pending: list[tuple[str, bytes, int, int]] = []
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.written = 0
        self.refused: dict[str, int] = {}  # what the bus refused while recording (cosim.transport.Bus.refuse)
        self.incomplete: list[str] = []  # a bus recorder's participants whose outputs it did not all get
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
        try:
            self.drain()
            self.writer.finish()
        finally:  # a full disk: the handle is closed all the same (no second failure at exit)
            self._fh.close()


def open_log(path: Path, run: str, scenario_file: Path | None, scenario: dict[str, Any] | None) -> McapLog:
    """The recorder's MCAP log of run ``run`` with the version and scenario as metadata and the file attached."""
    log = McapLog(path, run, data_crc=True)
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


def _scenario_metadata(init: bytes) -> dict[str, str] | None:
    """The ``scenario`` metadata record from an init message's scenario (None if it has none)."""
    try:
        data = json.loads(init)["scenario"]
        return {"name": str(data["scenario"]["name"]), "scenario": json.dumps(data)}
    except (ValueError, KeyError, TypeError):
        return None


def record(run: str, out: Path, conf: Any, scenario_file: Path | None = None, ready: threading.Event | None = None,
           stop: threading.Event | None = None, grace_s: float = 1.0, idle_timeout_s: float = 600.0) -> McapLog:
    """Record run ``run`` until its master says stop (at least ``grace_s`` more, and until every
    participant that announced has said bye or left, at most ``BYES_S`` after the stop), the
    master leaves, or ``stop`` is set."""
    from cosim import auth, codec
    from cosim.transport import Bus
    from schemas.messages import RECORDER, Ack

    key = auth.load()  # before the file exists: no key, no recording
    log = McapLog(out, run, data_crc=True)
    log.metadata("cosim", {"version": __version__, "run": run, "schema_version": str(schemas.SCHEMA_VERSION)})
    if scenario_file is not None:
        log.attach(scenario_file.name, "application/toml", scenario_file.read_bytes())
    bus = Bus(run, conf, key)
    # a token and an ack per bye: a participant that sees this recorder keeps its session open
    # until the recorder has its bye (cosim.node), so a recorder that lags loses no tail
    instance = uuid.uuid4().hex[:12]
    bus.token(RECORDER, instance)
    acks: deque[Ack] = deque()
    finished = stop or threading.Event()
    end_at: list[float] = []
    saw_init = threading.Event()

    copies = _Copies(run)
    # What is still on its way after the stop: a participant's last outputs come before its bye on
    # the same route, and a loaded machine's links lag by seconds (the siege test beside two CPU
    # hogs, when the stop ended the recording 1 s after it: the robot's last 1229 steps missing).
    members: set[str] = set()  # participants that announced
    done: set[str] = set()  # of those, the ones that said bye or left

    sent: dict[str, int] = {}  # participant -> the outputs its bye says it sent

    def on_sample(key: str, payload: bytes, publish_ns: int | None) -> None:
        if key.endswith(auth.ORDERED_SUFFIXES):
            if bus.sealed and not copies.new(key, payload):
                bus.refuse(key, "seen before (a replay)")
                return
            if not bus.sealed:
                copies.tally(key, payload)
        log.add(key, payload, publish_ns)
        parts = key.split("/")
        if len(parts) == 4 and parts[2] != "master":
            if parts[3] == "announce" and len(members) < MAX_MEMBERS:
                members.add(parts[2])
            elif parts[3] == "bye":
                done.add(parts[2])
                with contextlib.suppress(Exception):  # what does not decode says nothing of the count
                    bye = codec.decode("bye", payload, run)
                    if len(sent) < MAX_MEMBERS:
                        sent[bye.name] = bye.stats.commands
                        acks.append(Ack(run=run, name=RECORDER, instance=instance, of=bye.name,
                                        of_instance=bye.instance))
        if key.endswith("/master/stop"):
            end_at.append(time.monotonic() + grace_s)
        elif key.endswith("/init") and not saw_init.is_set():
            saw_init.set()
            meta = _scenario_metadata(payload)
            if meta is not None:
                log_meta.append(meta)

    log_meta: list[dict[str, str]] = []
    bus.subscribe_raw(f"cosim/{run}/**", on_sample)
    started = time.monotonic()
    left_early: dict[str, float] = {}  # participant -> seconds into the recording its token left, before its bye

    def on_liveliness(key: str, alive: bool) -> None:
        name = key.split("/")[2]  # cosim/<run>/<name>/alive/<instance>
        if alive or name == RECORDER:  # another recorder: nothing of the run ends with it
            return
        if name == "master":
            if not end_at:  # no stop before it: the master died, or this recorder's link to it was lost
                print(f"warning: record: the master's liveliness token left {time.monotonic() - started:.1f} s into "
                      f"the recording, before its stop", file=sys.stderr, flush=True)
            end_at.append(time.monotonic() + grace_s)
        else:
            if name not in sent and len(left_early) < MAX_MEMBERS:
                left_early.setdefault(name, time.monotonic() - started)
            done.add(name)

    bus.watch_liveliness(f"cosim/{run}/*/alive/*", on_liveliness)
    deadline = time.monotonic() + 30.0
    while bus.connected_peers() == 0 and time.monotonic() < deadline and not finished.is_set():
        time.sleep(0.02)
    time.sleep(0.1)  # let the subscription reach the peers before saying ready
    if ready is not None:
        ready.set()
    last = time.monotonic()
    try:
        while not finished.is_set():
            while acks:  # from this loop, not Zenoh's callback thread
                bus.publish(RECORDER, acks.popleft())
            if log.drain():
                last = time.monotonic()
            if log_meta:
                log.metadata("scenario", log_meta.pop())
            now = time.monotonic()
            # a recorder started late knows the participants by their outputs, not their announcements
            if end_at and now > min(end_at) and ((members | copies.taken.keys()) <= done
                                                 or now > min(end_at) - grace_s + BYES_S):
                break
            if now - last > idle_timeout_s:
                break
            finished.wait(0.05)
    finally:
        log.refused = dict(bus.refused)
        bus.close()
        for name in sorted(members | copies.taken.keys() | sent.keys()):
            got = copies.taken.get(name, 0)
            if name not in sent:
                # a token that left with no bye before it: the process died, or this recorder's link to it did
                gone = (f" (its liveliness token left {left_early[name]:.1f} s into the recording, with no bye: it "
                        f"died or the link to it was lost)" if name in left_early else "")
                log.incomplete.append(f"{name}: {got} outputs, and no bye to say how many it sent{gone}")
            elif got < sent[name]:
                log.incomplete.append(f"{name}: {got} of the {sent[name]} outputs it sent")
        if log.incomplete:
            log.metadata("recording", {"complete": "false", "missing": "; ".join(log.incomplete)})
        log.close()
    return log


BYES_S = 30.0  # after the stop, how long a recorder waits for the byes of participants still on their way
MAX_MEMBERS = 64  # participants whose bye a recorder waits for (names from announcements: an open run's strangers)


class _Copies:
    """Which outputs and grants a recorder has taken already. Outputs carry the MAC alone (cosim.auth,
    version 2): a copy of one passes it, and whoever takes them must refuse copies. The
    participants do it by order (cosim.dataplane.Outputs: at most one output per peer is in
    flight there). A recorder sees them all, on links that may lag: a stranger's copy of a later
    output can come before the original of an earlier one. So it remembers each sender's latest
    ``WINDOW`` attempts, and counts one older than all of those as taken. The start barrier's
    hellos repeat by design (a copy is the same bytes and says nothing new); what does not decode
    is kept as it came (it is sealed: a process of the run sent it)."""

    WINDOW = 16384  # attempts per sender (~1 MB): an original that lags more is lost to its copies
    SENDERS = 16  # they hold the key, so they are few; past this, outputs are kept unchecked
    GRANTS = 1 << 16  # distinct grants (one per 1024 macro steps); past this, kept unchecked

    class _Sender:
        __slots__ = ("seen", "latest", "floor")

        def __init__(self) -> None:
            self.seen: set[int] = set()
            self.latest: list[int] = []  # a heap of the attempts in seen, the oldest on top
            self.floor = -1  # this and every attempt before it count as taken

    def __init__(self, run: str) -> None:
        from cosim import codec
        from cosim.dataplane import HELLO

        self.run = run
        self._decode, self._error, self._hello = codec.decode, codec.DecodeError, HELLO
        self._senders: dict[tuple[str, str], _Copies._Sender] = {}
        self._grants: set[int] = set()
        self.taken: Counter[str] = Counter()  # participant -> its outputs taken (the start barrier's hellos aside)

    def tally(self, topic: str, payload: bytes) -> None:
        """Count an output taken unchecked (a run without a key: nothing to refuse copies by)."""
        if not topic.endswith("/output"):
            return
        try:
            msg = self._decode("output", payload, self.run)
        except self._error:
            return
        if msg.step != self._hello and len(self.taken) < self.SENDERS:
            self.taken[msg.name] += 1

    def _new_grant(self, payload: bytes) -> bool:
        """The master's grants, once per value: its own re-sends are the same bytes, and a copy of
        a later grant can come before the original of an earlier one, so by value, not by order."""
        try:
            upto = self._decode("grant", payload, self.run).upto
        except self._error:
            return True
        if upto in self._grants:
            return False
        if len(self._grants) < self.GRANTS:
            self._grants.add(upto)
        return True

    def new(self, topic: str, payload: bytes) -> bool:
        if topic.endswith("/grant"):
            return self._new_grant(payload)
        try:
            msg = self._decode("output", payload, self.run)
        except self._error:
            return True
        if msg.step == self._hello:
            return True
        key, attempt = (msg.name, msg.instance), (msg.step << 24) + min(msg.iteration, (1 << 24) - 1)
        sender = self._senders.get(key)
        if sender is None:
            if len(self._senders) >= self.SENDERS:
                return True
            sender = self._senders[key] = self._Sender()
        if attempt <= sender.floor or attempt in sender.seen:
            return False
        self.taken[msg.name] += 1
        sender.seen.add(attempt)
        heapq.heappush(sender.latest, attempt)
        if len(sender.latest) > self.WINDOW:
            sender.floor = heapq.heappop(sender.latest)
            sender.seen.discard(sender.floor)
        return True


class RecordingError(ValueError):
    """A file that is not a cosim recording: one line, exit code 2."""


class DamagedRecording(UserWarning):
    """A recording read with parts of it skipped: the one line says which (``McapScan.describe``)."""


def open_scan(path: str | Path) -> McapScan:
    """A damage-tolerant pass over an MCAP file; :class:`RecordingError` if it is none."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise RecordingError(f"{p}: empty file, expected an MCAP recording")
    try:
        return McapScan(p)
    except NotMcapError as exc:
        raise RecordingError(str(exc)) from None


def check_recording(path: str | Path) -> str:
    """The run id of a cosim MCAP recording; :class:`RecordingError` for anything else."""
    with open_scan(path) as scan:
        for channel in list(scan.channels.values()):  # the summary's, when it is intact
            if message_kind(channel.topic) is not None:
                return channel.topic.split("/")[1]
        for rec in scan.records():
            if isinstance(rec, Channel) and message_kind(rec.topic) is not None:
                return rec.topic.split("/")[1]
            if isinstance(rec, Metadata) and rec.name == "cosim" and "run" in rec.metadata:
                return rec.metadata["run"]  # its channels may all be lost to damage: the rest is still its
    raise RecordingError(f"{path}: no cosim messages in it (expected channels cosim/<run>/<participant>/<message>)")


def warn_damage(scan: McapScan, what: str) -> None:
    """The reader's one-line warning, if anything was skipped; ``what``: what the reader did."""
    text = scan.describe()
    if text is not None:
        warnings.warn(f"{text}; {what}", DamagedRecording, stacklevel=3)


def read_messages(path: str | Path, what: str = "read the intact rest"
                  ) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every intact message of a (possibly cut or damaged) MCAP file, in file order, one chunk
    in memory at a time; having read to the end, a :class:`DamagedRecording` warning if anything
    was skipped."""
    with open_scan(path) as scan:
        yield from scan.messages()
        warn_damage(scan, what)


def paced(path: str | Path, speed: float) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """``read_messages`` at ``speed`` times the recorded pace (0: as fast as possible)."""
    start_wall = time.monotonic()
    start_log: int | None = None
    for item in read_messages(path, "replayed the intact rest"):
        if speed > 0:
            log_time = item[2].log_time
            start_log = log_time if start_log is None else start_log
            lag = (log_time - start_log) / 1e9 / speed - (time.monotonic() - start_wall)
            if lag > 0:
                time.sleep(lag)
        yield item


@dataclass
class Recovery:
    """What ``recover`` wrote: messages per channel saved and known lost, what else it kept."""

    saved: Counter[str]
    lost: Counter[str]
    metadata: int
    attachments: int
    schemas: int
    rebuilt_scenario: bool  # the scenario metadata was lost and is rebuilt from an init message
    damage: str | None  # the one line on what was skipped, None for an intact file
    uncounted: bool  # the file is cut and has no summary: what followed the cut is not counted
    seconds: float

    @property
    def count(self) -> int:
        return sum(self.saved.values())


def recover(src: str | Path, dst: str | Path) -> Recovery:
    """Rewrite every intact record of ``src`` as a valid, indexed MCAP file: messages (each of a
    chunk whose CRC holds), schemas, channels, metadata, attachments (CRC checked); damaged
    records are skipped and counted, per channel."""
    began = time.perf_counter()
    with open_scan(src) as scan, open(dst, "wb") as fh:
        writer = Writer(fh, chunk_size=CHUNK_BYTES, compression=COMPRESSION, enable_data_crcs=True)
        started = False
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        saved: Counter[int] = Counter()
        kept = Counter[str]()
        init_scenario: dict[str, str] | None = None

        def schema(old: int) -> int:
            if old not in schema_ids:
                if old not in scan.schemas:
                    return 0  # lost with its chunk, and no summary: the channel goes without
                s = scan.schemas[old]
                schema_ids[old] = writer.register_schema(s.name, s.encoding, s.data)
            return schema_ids[old]

        def channel(old: int) -> int:
            if old not in channel_ids:
                ch = scan.channels[old]
                channel_ids[old] = writer.register_channel(ch.topic, ch.message_encoding, schema(ch.schema_id),
                                                           dict(ch.metadata))
            return channel_ids[old]

        for rec in scan.records():
            if not started:
                writer.start(profile=rec.profile if isinstance(rec, Header) else "",
                             library=f"cosim {__version__} (recovered)")
                started = True
            if isinstance(rec, Schema):
                schema(rec.id)
            elif isinstance(rec, Channel):
                channel(rec.id)
            elif isinstance(rec, Message):
                writer.add_message(channel(rec.channel_id), rec.log_time, rec.data, rec.publish_time, rec.sequence)
                saved[rec.channel_id] += 1
                if init_scenario is None and message_kind(scan.channels[rec.channel_id].topic) == "init":
                    init_scenario = _scenario_metadata(rec.data)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
                kept[rec.name] += 1
                kept["metadata"] += 1
            elif isinstance(rec, Attachment):
                writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                kept["attachments"] += 1
        if not started:
            writer.start(profile="", library=f"cosim {__version__} (recovered)")
        if not kept["scenario"] and init_scenario is not None:  # lost to damage: the recorder's own second source
            writer.add_metadata("scenario", init_scenario)
            kept["metadata"] += 1
            kept["rebuilt"] = 1
        for cid in sorted(scan.channels):  # a channel whose every message was lost is still the run's
            channel(cid)
        for sid in sorted(scan.schemas):
            schema(sid)
        writer.finish()
        names = {cid: scan.channels[cid].topic for cid in scan.channels}
        lost = scan.lost()
        return Recovery(Counter({names[c]: n for c, n in saved.items()}),
                        Counter({names.get(c, f"channel {c}"): n for c, n in lost.items()}),
                        kept["metadata"], kept["attachments"], len(schema_ids), bool(kept["rebuilt"]),
                        scan.describe(),
                        scan.cut and (scan.summary is None or scan.summary.statistics is None),
                        time.perf_counter() - began)


FIELD_UNITS = {"t": "t_s", "h": "h_s", "work": "work_J", "compute_s": "compute_s", "step_timeout_s": "step_timeout_s"}
EXPORT_ROWS = 65536  # rows buffered per table before they are written (a Parquet row group)


def _port_names(ports: list[dict[str, Any]]) -> list[str]:
    axes = "xyz"
    names = []
    for p in ports:
        for k in range(p["size"]):
            suffix = axes[k] if p["size"] == 3 else str(k)
            names.append(f"{p['name']}_{suffix}_{p['unit'].replace('/', '_')}")
    return names


def _flatten(body: dict[str, Any], labels: dict[str, list[str]]) -> dict[str, Any]:
    """One message as one row: arrays spread over one column per component (named after the
    participant's ports and columns), nested values as JSON text."""
    flat: dict[str, Any] = {}
    for key, value in body.items():
        if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
            cols = labels.get(key) if key in ("outputs", "observe") else None
            for i, v in enumerate(value):
                flat[cols[i] if cols and len(cols) == len(value) else f"{key}_{i}"] = v
        elif isinstance(value, (dict, list)):
            flat[key] = json.dumps(value)
        else:
            flat[FIELD_UNITS.get(key, key)] = value
    return flat


def _record_columns(dtype: Any, labels: dict[str, list[str]]) -> list[tuple[str, str, tuple[Any, ...]]]:
    """(column, record field, its index in the field's array) of every column of a ``results`` table."""
    every = slice(None)
    out: list[tuple[str, str, tuple[Any, ...]]] = []
    for field in dtype.names:
        shape = dtype[field].shape
        if field == "inputs":
            names = labels.get("inputs")
            if not names or len(names) != shape[1]:
                names = [str(j) for j in range(shape[1])]
            out += [(f"inputs_s{i}_{names[j]}", field, (every, i, j)) for i in range(shape[0]) for j in range(shape[1])]
        elif shape:
            names = labels.get(field)
            if not names or len(names) != shape[0]:
                names = [f"{field}_{j}" for j in range(shape[0])]
            out += [(names[j], field, (every, j)) for j in range(shape[0])]
        else:
            out.append((FIELD_UNITS.get(field, field), field, (every,)))
    return out


class _TableOut:
    """One exported table, written in batches as its rows come: CSV and/or Parquet. A batch is
    written on ``pool`` (Arrow releases the GIL while it formats and compresses), so tables are
    written in parallel with each other and with the reading; one batch per table in flight."""

    def __init__(self, stem: str, schema: Any, csv_dir: Path | None, parquet_dir: Path | None,
                 pool: ThreadPoolExecutor) -> None:
        import csv

        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        self.schema = schema
        self.pool = pool
        self.paths: list[Path] = []
        self.csv = self.parquet = None
        if csv_dir is not None:
            path = csv_dir / f"{stem}.csv"
            with open(path, "w", newline="", encoding="utf-8") as fh:  # Arrow would quote every header name
                csv.writer(fh).writerow(schema.names)
            self._csv_fh = open(path, "ab")  # noqa: SIM115 (closed in close)
            self.csv = pacsv.CSVWriter(self._csv_fh, schema,
                                       write_options=pacsv.WriteOptions(include_header=False, quoting_style="needed"))
            self.paths.append(path)
        if parquet_dir is not None:
            path = parquet_dir / f"{stem}.parquet"
            self.parquet = pq.ParquetWriter(path, schema)
            self.paths.append(path)
        self.pending: list[Any] = []
        self.rows = 0
        self._writing: Future[None] | None = None
        self.closed = False

    def add(self, table: Any) -> None:
        self.pending.append(table)
        self.rows += table.num_rows
        if self.rows >= EXPORT_ROWS:
            self.flush()

    def _write(self, table: Any) -> None:
        if self.csv is not None:
            self.csv.write_table(table)
        if self.parquet is not None:
            self.parquet.write_table(table)

    def _wait(self) -> None:
        if self._writing is not None:
            writing, self._writing = self._writing, None
            writing.result()

    def flush(self) -> None:
        import pyarrow as pa

        if not self.pending:
            return
        table = pa.concat_tables(self.pending)
        self.pending, self.rows = [], 0
        self._wait()
        self._writing = self.pool.submit(self._write, table)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.flush()
            self._wait()
        finally:
            if self.csv is not None:
                self.csv.close()
                self._csv_fh.close()
            if self.parquet is not None:
                self.parquet.close()


def _arrow_type(seen: set[type]) -> Any:
    """The column type of the JSON values seen in it: numbers stay numbers, anything mixed is text."""
    import pyarrow as pa

    kinds = seen - {type(None)}
    if kinds == {bool}:
        return pa.bool_()
    if kinds and kinds <= {int, float}:
        return pa.float64() if float in kinds else pa.int64()
    return pa.string()


class _Exporter:
    """The tables of one export: ``results`` rows written as their blocks come, every other
    channel's rows spilled (its columns are known only once all its rows are seen) and written
    at the end."""

    STAMPS = ("log_time_ns", "publish_time_ns", "sequence")

    def __init__(self, path: Path, csv_dir: Path | None, parquet_dir: Path | None, spill_dir: Path,
                 pool: ThreadPoolExecutor) -> None:
        import msgspec

        self.path, self.csv_dir, self.parquet_dir, self.spill_dir, self.pool = path, csv_dir, parquet_dir, spill_dir, pool
        self.labels: dict[str, dict[str, list[str]]] = {}  # participant -> names of its ports and columns
        self.blocks: dict[str, tuple[_TableOut, Any, list[tuple[str, str, tuple[Any, ...]]]]] = {}
        self.spills: dict[str, tuple[BinaryIO, dict[str, set[type]]]] = {}
        self.order: list[str] = []  # channels in the order they first appear
        self._encode = msgspec.json.Encoder().encode

    def _bad(self, topic: str, message: Message, why: str) -> RecordingError:
        return RecordingError(f"{self.path}: {topic} message {message.sequence}: {why}")

    def results(self, topic: str, participant: str, message: Message) -> None:
        import numpy as np
        import pyarrow as pa

        from cosim import codec, records

        try:
            rec = records.unpack(codec.decode("results", message.data))
        except (codec.DecodeError, records.RecordError) as exc:
            raise self._bad(topic, message, str(exc)) from None
        if topic not in self.blocks:
            cols = _record_columns(rec.dtype, self.labels.get(participant, {}))
            names = [*self.STAMPS, *(c for c, _f, _i in cols)]
            if len(set(names)) != len(names):  # an observed column named like a field: prefix it
                cols = [(f"{f}_{c}" if names.count(c) > 1 else c, f, i) for c, f, i in cols]
            fields = [pa.field(k, pa.int64()) for k in self.STAMPS]
            fields += [pa.field(c, pa.from_numpy_dtype(rec.dtype[f].base)) for c, f, _i in cols]
            table = _TableOut(_stem(topic), pa.schema(fields), self.csv_dir, self.parquet_dir, self.pool)
            self.blocks[topic] = (table, rec.dtype, cols)
            self.order.append(topic)
        table, dtype, cols = self.blocks[topic]
        if rec.dtype != dtype:
            raise self._bad(topic, message, f"n_inputs, n_outputs, n_observe = {_sizes(rec.dtype)}, expected "
                                            f"{_sizes(dtype)} (the channel's first block)")
        stamps = (message.log_time, message.publish_time, message.sequence)
        arrays = [pa.array(np.full(len(rec), v, np.int64)) for v in stamps]
        arrays += [pa.array(np.ascontiguousarray(rec[f][i])) for _c, f, i in cols]
        table.add(pa.Table.from_arrays(arrays, schema=table.schema))

    def other(self, topic: str, participant: str, message: Message) -> None:
        try:
            body = json.loads(message.data)
        except ValueError as exc:
            raise self._bad(topic, message, f"not JSON ({exc})") from None
        if not isinstance(body, dict):
            raise self._bad(topic, message, f"a JSON {type(body).__name__}, expected an object")
        if body.get("type") == "announce":
            try:
                self.labels[participant] = {"inputs": _port_names(body["inputs"]),
                                            "outputs": _port_names(body["outputs"]), "observe": list(body["columns"])}
            except (KeyError, TypeError) as exc:
                raise self._bad(topic, message, f"announce without valid ports ({exc!r})") from None
        flat = {"log_time_ns": message.log_time, "publish_time_ns": message.publish_time,
                "sequence": message.sequence, **_flatten(body, self.labels.get(participant, {}))}
        if topic not in self.spills:
            self.spills[topic] = (open(self.spill_dir / f"{len(self.spills)}.jsonl", "wb"), {})  # noqa: SIM115
            self.order.append(topic)
        spill, types = self.spills[topic]
        for k, v in flat.items():
            types.setdefault(k, set()).add(type(v))
        spill.write(self._encode(flat) + b"\n")

    def close(self) -> None:
        """Closes what is open, whether or not the export got to its end."""
        for table, _dtype, _cols in self.blocks.values():
            table.close()
        for spill, _types in self.spills.values():
            spill.close()

    def finish(self) -> list[Path]:
        import pyarrow as pa

        self.close()
        files: list[Path] = []
        for topic in self.order:
            if topic in self.blocks:
                files += self.blocks[topic][0].paths
                continue
            spill, types = self.spills[topic]
            schema = pa.schema([pa.field(k, _arrow_type(seen)) for k, seen in types.items()])
            as_text = [k for k, seen in types.items() if _arrow_type(seen) == pa.string() and seen - {str, type(None)}]
            table = _TableOut(_stem(topic), schema, self.csv_dir, self.parquet_dir, self.pool)
            try:
                with open(spill.name, "rb") as lines:
                    batch: list[dict[str, Any]] = []
                    for line in lines:
                        row = json.loads(line)
                        for k in as_text:
                            if row.get(k) is not None and not isinstance(row[k], str):
                                row[k] = json.dumps(row[k])
                        batch.append(row)
                        if len(batch) == EXPORT_ROWS:
                            table.add(pa.Table.from_pylist(batch, schema=schema))
                            batch = []
                    if batch:
                        table.add(pa.Table.from_pylist(batch, schema=schema))
            finally:
                table.close()
            files += table.paths
        return files


def _sizes(dtype: Any) -> str:
    return f"{dtype['inputs'].shape[1]}, {dtype['outputs'].shape[0]}, {dtype['observe'].shape[0]}"


def _stem(topic: str) -> str:
    return "_".join(topic.split("/")[2:])


def export(path: str | Path, csv_dir: str | Path | None = None, parquet_dir: str | Path | None = None,
           progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """One table per channel, written as the messages are read, in memory bounded whatever the
    file's size. A ``results`` channel gives one row per record, columns named after the record's
    fields, the participant's ports and observed columns (from its ``announce``, with units);
    every other channel one row per message, columns named after the schema's fields (arrays
    spread, units). ``progress(done, total)``: messages read of the summary's count, or bytes."""
    import tempfile

    src = Path(path)
    outs = [Path(d) for d in (csv_dir, parquet_dir) if d is not None]
    for d in outs:
        d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=outs[0], prefix=".export-") as tmp, open_scan(src) as scan, \
            ThreadPoolExecutor(max(2, min(4, os.cpu_count() or 1))) as pool:
        stats = scan.summary.statistics if scan.summary is not None else None
        total = stats.message_count if stats is not None else 0
        out = _Exporter(src, None if csv_dir is None else Path(csv_dir), None if parquet_dir is None else Path(parquet_dir),
                        Path(tmp), pool)
        try:
            for n, (_schema, channel, message) in enumerate(scan.messages(), 1):
                if progress is not None:  # it draws a few times a second at most
                    if total:
                        progress(n, total)
                    else:
                        progress(scan.position, scan.size)
                kind = message_kind(channel.topic)
                if kind is None:  # not a cosim channel: McapLog never writes one
                    continue
                participant = channel.topic.split("/")[2]
                if kind == "results":
                    out.results(channel.topic, participant, message)
                else:
                    out.other(channel.topic, participant, message)
        finally:
            out.close()
        files = out.finish()
        warn_damage(scan, "exported the intact rest")
        return files


def redrive(path: str | Path, role: str, overrides: list[str] | None = None,
            factories: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run one subsystem fresh against the other's recorded outputs: each of its recorded step
    records, in order, gives its inputs (the polynomial it used), save/restore flags and micro
    steps to a new model built from the recorded scenario (plus ``overrides``); the new model's
    outputs are compared with the record's.

    Returns per-record differences and a summary; identical models give identical bits."""
    import numpy as np

    from cosim import codec, records
    from cosim.scenario import Scenario, validate

    init = None
    model = None
    seq: list[np.ndarray] = []
    step: list[np.ndarray] = []
    iteration: list[np.ndarray] = []
    t: list[np.ndarray] = []
    identical: list[np.ndarray] = []
    diff: list[np.ndarray] = []
    last_seq = 0
    gap: int | None = None  # the first results message lost to damage
    in_seq = records.InSeq()
    scan = open_scan(path)
    try:
        for _schema, channel, message in scan.messages():
            parts = channel.topic.split("/")
            if len(parts) != 4 or parts[2] != role or parts[3] not in ("init", "results"):
                continue
            if parts[3] == "init":
                if init is None:
                    with contextlib.suppress(codec.DecodeError):
                        init = codec.decode("init", message.data)
                continue
            if message.sequence > last_seq + 1 and init is not None:  # messages lost to damage before this one
                gap = last_seq + 1
                if not seq:
                    raise RecordingError(f"{path}: {role}/results messages {gap}-{message.sequence - 1} are lost to "
                                         "damage: a redrive needs its records from the first on")
                warnings.warn(f"{path}: {role}/results messages {gap}-{message.sequence - 1} are lost to damage: "
                              f"redrove the records before them, none after (the {role}'s state after a gap is "
                              "unknown)", DamagedRecording, stacklevel=2)
                break
            last_seq = message.sequence
            try:
                msg = codec.decode("results", message.data)
                rec = records.unpack(msg)
            except (codec.DecodeError, records.RecordError) as exc:
                raise RecordingError(f"{path}: {channel.topic} message {message.sequence}: {exc}") from None
            if init is None:
                break  # reported below
            if msg.instance != init.instance:  # a process the master did not pick
                continue
            if model is None:
                if rec.dtype["inputs"].shape[1] == 0:
                    raise RecordingError(f"{path}: the {role} records hold no inputs (n_inputs = 0), expected a "
                                         "co-simulation's records")
                sc = Scenario(validate(init.scenario, "recording"), source=str(path))
                if overrides:
                    sc = sc.with_overrides(overrides)
                if factories is None:
                    from master_node.harness import load_participant

                    model = load_participant(role, sc)
                else:
                    model = factories[role](sc)
                model.initial_outputs(None if init.u0 is None else np.asarray(init.u0, dtype=np.float64))
            try:
                due = in_seq.take(rec)  # a block the master asked for again comes after later ones
            except records.RecordError as exc:
                raise RecordingError(f"{path}: {channel.topic} message {message.sequence}: {exc}") from None
            for block in due:
                same = np.zeros(len(block), bool)
                worst = np.zeros(len(block))
                for i, r in enumerate(block):
                    if r["flags"] & records.RESTORE:
                        model.restore()
                    if r["flags"] & records.SAVE:
                        model.save()
                    try:
                        y = np.asarray(model.step(int(r["micro_index"]), int(r["n_micro"]), records.coefficients(r)),
                                       dtype=np.float64)
                    except (RuntimeError, ValueError) as exc:
                        raise RecordingError(f"{path}: {channel.topic} record seq {r['seq']} (step {r['step']}, iteration "
                                             f"{r['iteration']}): the {role} model refused it ({exc})") from None
                    same[i] = y.tobytes() == r["outputs"].tobytes()  # bit for bit, NaN included
                    worst[i] = float(np.abs(y - r["outputs"]).max()) if y.size else 0.0
                seq.append(block["seq"].copy())
                step.append(block["step"].copy())
                iteration.append(block["iteration"].copy())
                t.append(block["t"].copy())
                identical.append(same)
                diff.append(worst)
        else:
            warn_damage(scan, "redrove the intact records")
            if in_seq.held:
                warnings.warn(f"{path}: {role} records {in_seq.next} to {min(in_seq.held) - 1} are not in the "
                              f"recording: redrove the records before them, none after", DamagedRecording, stacklevel=2)
    finally:
        scan.close()
        if model is not None:
            model.close()
    if init is None:
        said = scan.describe(counts=False)
        if said is not None:
            raise RecordingError(f"no init message for {role!r} in a damaged recording: {said}")
        raise RecordingError(f"{path}: no init message for {role!r}; recorded participants are the ones to redrive")
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in
           (("seq", seq), ("step", step), ("iteration", iteration), ("t", t), ("identical", identical),
            ("diff", diff))}
    rows = [{"seq": int(a), "step": int(b), "iteration": int(c), "t_s": float(d), "identical": bool(e),
             "max_abs_diff": float(f)} for a, b, c, d, e, f in
            zip(cat["seq"], cat["step"], cat["iteration"], cat["t"], cat["identical"], cat["diff"], strict=True)]
    n = len(rows)
    return {"role": role, "overrides": list(overrides or []), "commands": n, "compared": n,
            "identical": int(cat["identical"].sum()), "max_abs_diff": float(cat["diff"].max()) if n else 0.0,
            "stopped_at_lost_message": gap, "per_command": rows}
