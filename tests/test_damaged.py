"""Damaged recordings: a real recording (the short scenario's robot and workpiece driven by hand,
2000 macro steps, written by the recorder's ``McapLog``: tests/driven_run.py) damaged in eleven
seeded ways -- 1, 10, 100 and 1000 flipped bytes, a zeroed 64 KiB
block, a chunk's length, the header and metadata, the summary and footer, cuts inside a chunk,
at a chunk's end and inside the summary -- then through ``cosim recover``, ``export``, ``replay``
(to a Rerun file, and ``--redrive``) and ``compare`` as the user runs them.

Every command ends with exit 0 (a warning line saying what was skipped) or exit 2 (one error
line), never a traceback. What recover must keep is worked out here from the undamaged file with
the mcap library alone: exactly the messages of the chunks the damage missed, bit for bit (a
message whose channel record went with a damaged chunk only if the summary survived to name it),
and every metadata record and attachment the damage missed."""

from __future__ import annotations

import random
import struct
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import pytest
from driven_run import drive
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from cosim import codec, records

PY = sys.executable
KiB = 1024


@dataclass
class Part:
    """A stretch of the undamaged file: a chunk (its messages and the channels it defines), a
    metadata record or an attachment."""

    start: int
    end: int
    messages: list[tuple[str, int, bytes]]  # topic, sequence, payload
    channels: set[int]


@dataclass
class Original:
    path: Path
    data: bytes
    chunks: list[Part]
    metadata: dict[str, tuple[Part, dict[str, str]]]
    attachments: dict[str, tuple[Part, bytes]]
    topics: dict[int, str]
    summary_start: int
    counts: Counter[str]


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> Original:
    return layout(drive(tmp_path_factory.mktemp("damaged") / "run.mcap", batch=64,
                        sets=["scenario.duration_s=0.2"]).path)


def layout(path: Path) -> Original:
    """The undamaged file's chunks, their messages and channels, its metadata and attachments."""
    data = path.read_bytes()
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    chunks = []
    for index in summary.chunk_indexes:
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        chunk = next(iter(StreamReader(BytesIO(data[start:end]), skip_magic=True, emit_chunks=True).records))
        assert isinstance(chunk, Chunk)
        inner = breakup_chunk(chunk, validate_crc=True)
        chunks.append(Part(start, end, [(topics[m.channel_id], m.sequence, m.data) for m in inner
                                        if isinstance(m, Message)],
                           {c.id for c in inner if isinstance(c, Channel)}))
    assert len(chunks) >= 6  # enough that damage leaves some intact
    summary_start = struct.unpack("<QQI", data[-8 - 20:-8])[0]
    return Original(path, data, chunks,
                    {i.name: (Part(i.offset, i.offset + i.length, [], set()), metadata[i.name])
                     for i in summary.metadata_indexes},
                    {i.name: (Part(i.offset, i.offset + i.length, [], set()), attachments[i.name])
                     for i in summary.attachment_indexes},
                    topics, summary_start, Counter({topics[c]: n for c, n in
                                                    summary.statistics.channel_message_counts.items()}))


def flip(data: bytearray, offsets: list[int]) -> list[tuple[int, int]]:
    for o in offsets:
        data[o] ^= 0xFF
    return [(o, o + 1) for o in offsets]


# each: the damaged bytes (a copy of the file's) and the ranges it damaged; a cut is the length
Variant = Callable[[bytearray, Original, random.Random], list[tuple[int, int]]]


def flips(n: int) -> Variant:
    return lambda d, o, rng: flip(d, rng.sample(range(8, len(d)), n))


def zero_block(d: bytearray, o: Original, rng: random.Random) -> list[tuple[int, int]]:
    start = rng.randrange(len(d) // 3, 2 * len(d) // 3)
    d[start:start + 64 * KiB] = bytes(64 * KiB)
    return [(start, start + 64 * KiB)]


def chunk_length(d: bytearray, o: Original, rng: random.Random) -> list[tuple[int, int]]:
    return flip(d, [o.chunks[2].start + 1 + rng.randrange(3)])  # its length, low bytes: the framing is lost


def header_and_metadata(d: bytearray, o: Original, rng: random.Random) -> list[tuple[int, int]]:
    meta = o.metadata["scenario"][0]
    att = next(iter(o.attachments.values()))[0]
    return flip(d, [8 + 9 + 4 + 2, rng.randrange(meta.start + 40, meta.end - 8), rng.randrange(att.start + 60, att.end - 4)])


def summary_and_footer(d: bytearray, o: Original, rng: random.Random) -> list[tuple[int, int]]:
    return flip(d, [rng.randrange(o.summary_start, len(d) - 40), len(d) - 8 - 12])


def cut(where: Callable[[Original, random.Random], int]) -> Variant:
    def damage(d: bytearray, o: Original, rng: random.Random) -> list[tuple[int, int]]:
        at = where(o, rng)
        del d[at:]
        return []
    return damage


VARIANTS: dict[str, Variant] = {
    "flip-1": flips(1),
    "flip-10": flips(10),
    "flip-100": flips(100),
    "flip-1000": flips(1000),
    "zero-64k": zero_block,
    "chunk-length": chunk_length,
    "header-metadata-attachment": header_and_metadata,
    "summary-footer": summary_and_footer,
    "cut-in-a-chunk": cut(lambda o, rng: rng.randrange(o.chunks[3].start + 9, o.chunks[3].end)),
    "cut-at-a-chunk-end": cut(lambda o, rng: o.chunks[4].start),  # after chunk 3's message indexes
    "cut-in-the-summary": cut(lambda o, rng: rng.randrange(o.summary_start + 1, len(o.data) - 8)),
}
REDRIVE = {"zero-64k", "cut-in-a-chunk", "chunk-length"}


def hit(part: Part, damaged: list[tuple[int, int]], length: int, skip: tuple[int, int] | None = None) -> bool:
    """Whether damage or the cut at ``length`` touches the part (but for the bytes ``skip``)."""
    if part.end > length:
        return True
    return any(a < part.end and b > part.start and not (skip and skip[0] <= a and b <= skip[1])
               for a, b in damaged)


def unchanged(c: Part, data: bytes) -> bool:
    """Whether the damaged file's bytes of chunk ``c`` still read as its messages, CRC checked:
    a flipped bit in LZ4's compressed stream can leave the decompressed records as they were
    (seen once in 10 flips), and then the chunk is intact to any reader."""
    if c.end > len(data):
        return False
    try:
        chunk = next(iter(StreamReader(BytesIO(data[c.start:c.end]), skip_magic=True, emit_chunks=True).records))
        inner = breakup_chunk(chunk, validate_crc=True) if isinstance(chunk, Chunk) else []
    except Exception:  # whatever the damage makes of it: not intact
        return False
    return [(m.sequence, m.data) for m in inner if isinstance(m, Message)] == [(m[1], m[2]) for m in c.messages]


def expected(o: Original, damaged: list[tuple[int, int]], data: bytes) -> tuple[list[tuple[str, int, bytes]], bool]:
    """The messages recover must keep, in file order, and whether the summary survived."""
    length = len(data)
    summary_ok = length == len(o.data) and not any(b > o.summary_start for a, b in damaged)
    # a chunk's start and end times are covered by no CRC and say nothing about its messages
    intact = [not hit(c, damaged, length, (c.start + 9, c.start + 25)) or unchanged(c, data) for c in o.chunks]
    named = {cid for c, ok in zip(o.chunks, intact, strict=True) if ok for cid in c.channels}
    known = {o.topics[cid] for cid in (o.topics if summary_ok else named)}
    return [m for c, ok in zip(o.chunks, intact, strict=True) if ok for m in c.messages if m[0] in known], summary_ok


def comparable(messages: list[tuple[str, int, bytes]], scenario_kept: bool) -> bool:
    """Whether ``cosim compare`` can read a series from these messages: announce and ready of
    both sides, and every step from 0 up to where the shorter side ends."""
    steps: dict[str, set[int]] = {"robot": set(), "workpiece": set()}
    kinds: set[str] = set()
    for topic, _seq, payload in messages:
        _c, _run, name, kind = topic.split("/")
        kinds.add(f"{name}/{kind}")
        if kind == "results" and name in steps:
            steps[name] |= set(records.unpack(codec.decode("results", payload))["step"].tolist())
    n = min(len(s) for s in steps.values())
    return scenario_kept and {"robot/announce", "robot/ready", "workpiece/announce", "workpiece/ready"} <= kinds \
        and all(set(range(n)) <= s for s in steps.values())


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PY, "-m", "cosim.cli", *map(str, args)], capture_output=True, text=True, timeout=300)


def check(proc: subprocess.CompletedProcess[str]) -> None:
    """Exit 0 with a warning line, or exit 2 with one error line; never a traceback."""
    what = (proc.args[3:], proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr and proc.returncode in (0, 2), what
    lines = proc.stderr.splitlines()
    if proc.returncode == 2:
        assert len(lines) == 1 and lines[0].startswith("error: "), what
    else:
        assert sum(line.startswith("warning: ") for line in lines) >= 1, what  # the damage said, not ignored
        assert all(line.startswith(("warning: ", "-> ")) for line in lines), what


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_a_damaged_recording(variant: str, original: Original, tmp_path: Path) -> None:
    rng = random.Random(f"damaged-{variant}")
    data = bytearray(original.data)
    damaged = VARIANTS[variant](data, original, rng)
    src = tmp_path / "damaged.mcap"
    src.write_bytes(data)
    want, summary_ok = expected(original, damaged, bytes(data))
    fixed = tmp_path / "recovered.mcap"
    jobs = {"recover": ("recover", src, "--out", fixed),
            "export": ("export", src, "--csv", tmp_path / "csv", "--quiet"),
            "replay": ("replay", src, "--rerun", "save", tmp_path / "replay.rrd"),
            "compare": ("compare", src, original.path, "--json", tmp_path / "compare.json")}
    if variant in REDRIVE:
        jobs["redrive"] = ("replay", src, "--redrive", "workpiece", "--json", tmp_path / "redrive.json")
    with ThreadPoolExecutor(len(jobs)) as pool:  # independent processes: side by side
        done = dict(zip(jobs, pool.map(lambda args: cli(*args), jobs.values()), strict=True))
    for proc in done.values():
        check(proc)
    recover = done["recover"]
    if recover.returncode == 2:  # nothing says it is a cosim recording any more: every channel and the cosim metadata hit
        assert not want and hit(original.metadata["cosim"][0], damaged, len(data)), recover.stderr
        return
    # recover: exactly the intact messages, bit for bit, in order; the metadata and attachments the damage missed
    with open(fixed, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        got = [(ch.topic, m.sequence, m.data) for _s, ch, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attached = {a.name: a.data for a in reader.iter_attachments()}
    assert got == want
    assert summary.statistics.message_count == len(want) == int(recover.stdout.split()[1])
    for name, (part, values) in original.metadata.items():
        if not hit(part, damaged, len(data)) or (name == "scenario" and "rebuilt from the init" in recover.stdout):
            assert meta[name] == values, name
        else:  # dropped, or kept with the data section's CRC saying something outside the chunks is damaged
            assert name not in meta or "data section CRC" in recover.stderr, name
    for name, (part, blob) in original.attachments.items():
        assert (attached.get(name) == blob) is not hit(part, damaged, len(data)), name
    # its report: saved and dropped per channel, the dropped counted exactly when the summary survived
    report = {line.split(": ")[0].strip(): line.split(": ")[1] for line in recover.stdout.splitlines()[1:]}
    saved = Counter(t for t, _s, _d in want)
    for topic in saved:
        n_saved, n_dropped = (int(x.split()[1]) for x in report[topic].split(", "))
        assert n_saved == saved[topic], topic
        if summary_ok:
            assert n_saved + n_dropped == original.counts[topic], topic
    # compare works on the recovered file exactly when the intact steps run from 0 without a gap and
    # the scenario survived (its metadata, or an init message, which recover rebuilds it from)
    scenario_kept = not hit(original.metadata["scenario"][0], damaged, len(data))
    assert ("scenario" in meta) is (scenario_kept or any(t.endswith("/init") for t, _s, _d in want))
    proc = cli("compare", fixed, original.path, "--json", tmp_path / "recovered.compare.json")
    assert "Traceback" not in proc.stderr and proc.stderr.count("error: ") <= 1, proc.stderr
    assert (proc.returncode == 0) is comparable(want, "scenario" in meta), proc.stderr
    assert (done["compare"].returncode == 0) is comparable(want, scenario_kept), done["compare"].stderr
    if variant == "cut-at-a-chunk-end":  # undamaged but cut short: everything before the cut, compared
        assert proc.returncode == 0 and "miss steps" not in proc.stderr


def test_no_damage_lets_a_changed_message_through(original: Original, tmp_path: Path) -> None:
    """Many more damages, in this process (the scanner alone): flipped bytes, zeroed, random and
    inserted stretches, cuts, a damaged magic; every message passed on is one of the original's,
    bit for bit, and nothing raises but the one-line errors."""
    import warnings

    from cosim.tools import recording
    from cosim.tools.mcapscan import McapScan

    messages = {(topic, seq): data for c in original.chunks for topic, seq, data in c.messages}
    path = tmp_path / "fuzzed.mcap"
    for seed in range(36):
        rng = random.Random(seed)
        d = bytearray(original.data)
        at = rng.randrange(len(d))
        kind = ("flip", "zero", "random", "insert", "cut", "magic")[seed % 6]
        if kind == "flip":
            for o in rng.sample(range(len(d)), rng.choice([1, 3, 30])):
                d[o] ^= rng.randrange(1, 256)
        elif kind in ("zero", "random"):
            n = min(rng.choice([1, 9, 4 * KiB, 64 * KiB]), len(d) - at)
            d[at:at + n] = bytes(n) if kind == "zero" else rng.randbytes(n)
        elif kind == "insert":
            d[at:at] = rng.randbytes(rng.randrange(1, 300))
        elif kind == "cut":
            del d[at:]
        else:
            d[rng.randrange(8)] ^= 0xFF
        path.write_bytes(d)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                with McapScan(path) as scan:
                    for _schema, channel, message in scan.messages():
                        assert messages[(channel.topic, message.sequence)] == message.data, (seed, kind)
                    scan.describe()
                recording.recover(path, tmp_path / "fuzzed.recovered.mcap")
            except ValueError as exc:  # NotMcapError, RecordingError: the CLI's one line
                assert "\n" not in str(exc), (seed, kind)


def test_damage_outside_the_chunks_is_seen_by_the_data_section_crc(original: Original, tmp_path: Path) -> None:
    """A digit changed in the scenario metadata still parses as text and as JSON; only the data
    section's CRC (the recorder writes it) tells: every reader warns, recover says so."""
    d = bytearray(original.data)
    part = original.metadata["scenario"][0]
    at = d.index(b'"mass_kg": 1000.0', part.start) + len(b'"mass_kg": ')
    assert at < part.end
    d[at] ^= 0x03  # "1000.0" -> "2000.0"
    path = tmp_path / "metadata.mcap"
    path.write_bytes(d)
    proc = cli("recover", path, "--out", tmp_path / "recovered.mcap")
    assert proc.returncode == 0 and "data section CRC mismatch" in proc.stderr, proc.stderr
    assert int(proc.stdout.split()[1]) == sum(original.counts.values())  # no message lost


def test_recover_does_not_write_over_its_input(original: Original, tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(original.data[: len(original.data) // 2])
    proc = cli("recover", path, "--out", tmp_path / "." / "run.mcap")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "the damaged file itself" in proc.stderr
    assert path.read_bytes() == original.data[: len(original.data) // 2]
