"""Reading MCAP files that may be damaged: flipped bytes, zeroed blocks, cut ends.

Every record is checked before anything in it is used: its framing (a known opcode and a length
that fits the file), the CRC of a chunk's records and of an attachment, the summary section's
CRC (in the footer), and the data section's CRC (in DataEnd) when nothing else was found
damaged. A record that fails is skipped whole -- a chunk with all its messages, since nothing
says which of them the damage hit -- and reading carries on after it, or, when its length
cannot be trusted, at the next offset where a record starts that passes every check (found by
scanning for a plausible record header). So no damaged message is ever passed on, and every
intact chunk after the damage is.

What was skipped is kept as :class:`Damage` (byte ranges and why), with how many messages of
each channel were lost: from the summary's statistics when the summary is intact, else from the
message indexes written after each chunk and from gaps in the per-channel sequence numbers.
One record is in memory at a time (a chunk: 256 KiB in cosim's recordings).
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
MAX_RECORD = 1 << 30  # no record of a recording comes near: a longer one is damage
WINDOW = 1 << 20  # bytes searched at a time for the next record after damage
_HEAD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_FOOTER = 9 + 20
# a known opcode and a length below 4 GiB: where a record may start (zero-width, so overlapping)
_CANDIDATE = re.compile(rb"(?=[\x01-\x0f][\x00-\xff]{4}\x00\x00\x00\x00)", re.DOTALL)
_READERS: dict[int, Any] = {Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema,
                            Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex,
                            Opcode.CHUNK_INDEX: ChunkIndex, Opcode.ATTACHMENT: Attachment,
                            Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.STATISTICS: Statistics,
                            Opcode.METADATA: Metadata, Opcode.METADATA_INDEX: MetadataIndex,
                            Opcode.SUMMARY_OFFSET: SummaryOffset, Opcode.DATA_END: DataEnd}
_NAMES = {int(op): op.name.lower().replace("_", " ") for op in Opcode}
# where reading resumes after damage: never a record that also occurs inside a chunk, lest the
# records of a damaged uncompressed chunk be taken for intact ones (cosim's files are chunked)
_RESUME = frozenset(_READERS) - {Opcode.SCHEMA, Opcode.CHANNEL}


class NotMcapError(ValueError):
    """Not an MCAP file at all (no magic bytes, no header record)."""


class _BadRecordError(Exception):
    """A record that fails a check; ``cut``: it runs past the end of the file."""

    def __init__(self, why: str, cut: bool = False) -> None:
        super().__init__(why)
        self.cut = cut


class _Strict(ReadDataStream):
    """The library's record parsing, refusing a field that runs past the record's end."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


@dataclass
class Damage:
    """Bytes ``start`` .. ``end`` skipped, and why; ``lost``: messages per channel id known to be in them."""

    start: int
    end: int
    what: str
    lost: Counter[int] = field(default_factory=Counter)

    def __str__(self) -> str:
        return f"bytes {self.start}-{self.end} ({self.what})"


@dataclass
class Summary:
    """The summary section of a finished file, used only when its CRC holds."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    start: int


def _parse(op: int, body: bytes | memoryview) -> McapRecord:
    """One record's content; the library's types, every field inside the record."""
    stream = _Strict(BytesIO(body))
    try:
        if op == Opcode.MESSAGE:
            if len(body) < _MESSAGE.size:
                raise _BadRecordError("message shorter than its fixed fields")
            channel_id, sequence, log_time, publish_time = _MESSAGE.unpack_from(body)
            return Message(channel_id, log_time, bytes(body[_MESSAGE.size:]), publish_time, sequence)
        rec: McapRecord = _READERS[op].read(stream)
    except (EndOfFile, struct.error) as exc:
        raise _BadRecordError(f"{_NAMES[op]}: a field runs past the record's end ({type(exc).__name__})") from None
    except UnicodeDecodeError:
        raise _BadRecordError(f"{_NAMES[op]}: a text field is not UTF-8") from None
    # the spec allows trailing bytes for fields of later versions, but the mcap writers of this
    # project write none, and a length grown by damage would otherwise swallow the records after it
    if stream.count != len(body):
        raise _BadRecordError(f"{_NAMES[op]}: {len(body) - stream.count} bytes left over after its fields")
    return rec


def _decompress(chunk: Chunk) -> bytes:
    limit = chunk.uncompressed_size + 1  # a damaged frame must not inflate without bound
    try:
        if chunk.compression == "lz4":
            import lz4.frame

            data: bytes = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=limit)
        elif chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=limit)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _BadRecordError(f"chunk: compression {chunk.compression[:20]!r} unknown")
    except _BadRecordError:
        raise
    except Exception as exc:  # noqa: BLE001 (lz4/zstd raise RuntimeError or their own on damaged frames)
        raise _BadRecordError(f"chunk: does not decompress ({str(exc)[:60]})") from None
    if len(data) != chunk.uncompressed_size:
        raise _BadRecordError(f"chunk: {len(data)} bytes decompressed, the chunk says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _BadRecordError("chunk: CRC mismatch")
    return data


def _chunk_records(chunk: Chunk) -> tuple[list[McapRecord], dict[int, list[tuple[int, int]]]]:
    """The schemas, channels and messages of a chunk that checks out, and per channel the
    (log time, offset) of its messages, as the chunk's message indexes list them."""
    data = memoryview(_decompress(chunk))
    out: list[McapRecord] = []
    index: dict[int, list[tuple[int, int]]] = {}
    pos = 0
    while pos < len(data):
        if pos + 9 > len(data):
            raise _BadRecordError("chunk: its last record is cut")
        op, length = _HEAD.unpack_from(data, pos)
        end = pos + 9 + length
        if end > len(data):
            raise _BadRecordError(f"chunk: a record of {length} bytes runs past the chunk's end")
        if op in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
            rec = _parse(op, data[pos + 9:end])
            out.append(rec)
            if isinstance(rec, Message):
                index.setdefault(rec.channel_id, []).append((rec.log_time, pos))
        pos = end
    return out, index


class _Read(NamedTuple):
    record: McapRecord | None  # None: a chunk skipped unread
    inner: list[McapRecord]  # a chunk's records
    positions: dict[int, list[tuple[int, int]]]  # a chunk's messages: channel -> (log time, offset)
    raw: bytes  # the record's bytes, header included (for the data section's CRC)
    end: int


class McapScan:
    """One pass over a possibly damaged MCAP file (a context manager; ``records`` once)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh = open(self.path, "rb")  # noqa: SIM115 (closed in close)
        self.size = os.fstat(self._fh.fileno()).st_size
        self.position = 0  # where reading is: a progress figure
        self.damage: list[Damage] = []
        self.notes: list[str] = []
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.seen: Counter[int] = Counter()  # messages passed on, per channel id
        self.orphans: Counter[int] = Counter()  # messages of a channel whose record was lost
        self._gaps: Counter[int] = Counter()
        self._last_seq: dict[int, int] = {}
        self.cut = False  # the file ends inside a record: what came after is lost
        try:
            self._open()
        except BaseException:
            self._fh.close()
            raise

    def _open(self) -> None:
        head = self._pread(0, 8)
        if head != MAGIC:
            try:
                self._read(8, decompress=False, strict=True)
                if self._pread(8, 1) != bytes([Opcode.HEADER]):
                    raise _BadRecordError("no header")
            except _BadRecordError:
                raise NotMcapError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)") from None
            self.damage.append(Damage(0, 8, "the magic bytes"))
        self.summary = self._read_summary()
        if self.summary is not None:
            self.schemas.update(self.summary.schemas)
            self.channels.update(self.summary.channels)

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> McapScan:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _pread(self, pos: int, n: int) -> bytes:
        return os.pread(self._fh.fileno(), n, pos)

    def _read_summary(self) -> Summary | None:
        """The summary section, if the file was finished and its footer and CRC hold."""
        tail = self._pread(self.size - 8 - _FOOTER, 8 + _FOOTER) if self.size >= 16 + _FOOTER else b""
        if tail[-8:] != MAGIC:
            self.notes.append("no footer (the file was cut, or its writer stopped before it closed it)")
            return None
        footer_at = self.size - 8 - _FOOTER
        op, length = _HEAD.unpack_from(tail)
        if op != Opcode.FOOTER or length != 20:
            self.notes.append(f"the footer at byte {footer_at} is damaged (summary ignored)")
            return None
        footer = _parse(op, tail[9:_FOOTER])
        assert isinstance(footer, Footer)
        if footer.summary_start == 0:
            return Summary({}, {}, None, footer_at)
        if not 8 < footer.summary_start <= footer_at:
            self.notes.append(f"the footer at byte {footer_at} is damaged (summary start {footer.summary_start}; "
                              "summary ignored)")
            return None
        data = self._pread(footer.summary_start, footer_at - footer.summary_start)
        if footer.summary_crc and zlib.crc32(tail[:9 + 16], zlib.crc32(data)) != footer.summary_crc:
            self.notes.append(f"the summary section (bytes {footer.summary_start}-{self.size}) is damaged: CRC "
                              "mismatch (summary ignored)")
            return None
        summary = Summary({}, {}, None, footer.summary_start)
        pos = 0
        try:
            while pos < len(data):
                op, length = _HEAD.unpack_from(data, pos)
                if op not in _READERS or pos + 9 + length > len(data):
                    raise _BadRecordError("a record that does not fit")
                rec = _parse(op, data[pos + 9:pos + 9 + length])
                if isinstance(rec, Schema):
                    summary.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    summary.channels[rec.id] = rec
                elif isinstance(rec, Statistics):
                    summary.statistics = rec
                pos += 9 + length
        except (_BadRecordError, struct.error):
            self.notes.append(f"the summary section (bytes {footer.summary_start}-{self.size}) is unreadable "
                              "(summary ignored)")
            return None
        return summary

    def _head(self, pos: int) -> tuple[int, int]:
        head = self._pread(pos, 9)
        if len(head) < 9:
            raise _BadRecordError("the file ends inside a record's header", cut=True)
        op, length = _HEAD.unpack(head)
        if op not in _READERS and op != Opcode.MESSAGE:
            raise _BadRecordError(f"opcode 0x{op:02x} unknown")
        if pos + 9 + length > self.size:
            raise _BadRecordError(f"{_NAMES[op]} of {length} bytes runs past the end of the file", cut=length <= MAX_RECORD)
        if length > MAX_RECORD:
            raise _BadRecordError(f"{_NAMES[op]} of {length} bytes, more than any record of a recording")
        return op, length

    def _read(self, pos: int, decompress: bool, strict: bool) -> _Read:
        """The record at ``pos``; :class:`_BadRecordError` if any check fails. ``strict`` (looking for where
        to resume): only a record that never occurs inside a chunk, and the record after it must
        start plausibly, unless a CRC vouches for this one."""
        op, length = self._head(pos)
        if strict and op not in _RESUME:
            raise _BadRecordError("not a record to resume at")
        end = pos + 9 + length
        inner: list[McapRecord] = []
        index: dict[int, list[tuple[int, int]]] = {}
        if op == Opcode.CHUNK and not decompress:  # the fixed fields only: they must add up to the length
            fixed = self._pread(pos + 9, min(length, 4096))
            try:
                n_comp = struct.unpack_from("<I", fixed, 28)[0]
                comp = fixed[32:32 + n_comp].decode()
                n_data = struct.unpack_from("<Q", fixed, 32 + n_comp)[0]
            except (struct.error, UnicodeDecodeError):
                raise _BadRecordError("chunk: its fixed fields are damaged") from None
            if 32 + n_comp + 8 + n_data != length or comp not in ("", "lz4", "zstd"):
                raise _BadRecordError("chunk: its fixed fields are damaged")
            rec: McapRecord | None = None
            vouched = False
            body = b""
        else:
            body = self._pread(pos + 9, length)
            rec = _parse(op, body)
            vouched = False
            if isinstance(rec, Chunk):
                inner, index = _chunk_records(rec)
                vouched = rec.uncompressed_crc != 0
            elif isinstance(rec, Attachment):
                crc = struct.unpack_from("<I", body, len(body) - 4)[0]
                if crc and zlib.crc32(memoryview(body)[:-4]) != crc:
                    raise _BadRecordError(f"attachment {rec.name[:40]!r}: CRC mismatch")
                vouched = crc != 0
        if strict and not vouched and end < self.size:
            if op == Opcode.FOOTER:
                if end != self.size - 8 or self._pread(end, 8) != MAGIC:
                    raise _BadRecordError("footer: not followed by the magic bytes")
            else:
                self._head(end)
        return _Read(rec, inner, index, _HEAD.pack(op, length) + body, end)

    def _framed(self, pos: int) -> int | None:
        """The end of the (failed) record at ``pos`` if its length can be trusted: the record
        after it starts plausibly, or it ends the file. None if not."""
        try:
            op, length = self._head(pos)
            end = pos + 9 + length
            if end < self.size:
                self._head(end)
        except _BadRecordError:
            return None
        return end

    def _resync(self, start: int, decompress: bool) -> int:
        """The first offset from ``start`` where a record starts that passes every check, or the file's size."""
        pos = start
        while pos < self.size:
            window = self._pread(pos, WINDOW + 8)
            for m in _CANDIDATE.finditer(window):
                if m.start() >= WINDOW:
                    break
                try:
                    self._read(pos + m.start(), decompress, strict=True)
                except _BadRecordError:
                    continue
                return pos + m.start()
            pos += WINDOW
        return self.size

    def _skipped(self, start: int, end: int, what: str) -> Damage:
        if self.damage and self.damage[-1].end == start:  # one stretch of damage, one entry
            last = self.damage[-1]
            last.end = end
            if what not in last.what:
                last.what += f"; {what}"
            return last
        self.damage.append(Damage(start, end, what))
        return self.damage[-1]

    def records(self, decompress: bool = True) -> Iterator[McapRecord]:
        """Every record of the data section that checks out, in file order: header, schemas,
        channels, messages (those of a known channel), metadata, attachments, message indexes.
        ``decompress=False``: chunks are skipped unread (their messages are not wanted)."""
        pos = 8
        crc: int | None = zlib.crc32(self._pread(0, 8)) if decompress and not self.damage else None
        last_index: dict[int, list[tuple[int, int]]] = {}  # the last good chunk's, to tell its indexes
        lost_chunk: Damage | None = None  # damage since the last good chunk: the indexes after it are its
        while pos < self.size:
            self.position = pos
            try:
                got = self._read(pos, decompress, strict=False)
            except _BadRecordError as exc:
                end = self._framed(pos) or self._resync(pos + 1, decompress)
                if end == self.size and exc.cut:
                    self.cut = True
                lost_chunk = self._skipped(pos, end, str(exc))
                crc = None
                pos = end
                continue
            rec = got.record
            if crc is not None and not isinstance(rec, DataEnd):
                crc = zlib.crc32(got.raw, crc)
            pos = got.end
            if isinstance(rec, Chunk):
                last_index, lost_chunk = got.positions, None
                for item in got.inner:
                    yield from self._take(item)
                continue
            if isinstance(rec, MessageIndex):
                if lost_chunk is not None and last_index.get(rec.channel_id) != rec.records:
                    lost_chunk.lost[rec.channel_id] += len(rec.records)
            elif isinstance(rec, Header):
                self.header = rec
            elif isinstance(rec, DataEnd):
                if crc is not None and rec.data_section_crc and rec.data_section_crc != crc:
                    self.damage.append(Damage(8, pos - 13, "data section CRC mismatch: a record outside the "
                                                           "chunks (header, metadata, index) is damaged"))
                break
            elif isinstance(rec, Footer):
                break
            if rec is not None:
                yield from self._take(rec)
        self.position = self.size

    def _take(self, rec: McapRecord) -> Iterator[McapRecord]:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Message):
            cid = rec.channel_id
            if cid not in self.channels:
                self.orphans[cid] += 1
                return
            if rec.sequence:
                gap = rec.sequence - self._last_seq.get(cid, 0) - 1
                if gap > 0:
                    self._gaps[cid] += gap
                self._last_seq[cid] = rec.sequence
            self.seen[cid] += 1
        yield rec

    def messages(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """(schema, channel, message) of every message that checks out, in file order."""
        for rec in self.records():
            if isinstance(rec, Message):
                channel = self.channels[rec.channel_id]
                yield self.schemas.get(channel.schema_id), channel, rec

    def lost(self) -> Counter[int]:
        """Messages lost per channel id (after a full pass): exact from an intact summary, else
        what the message indexes and sequence numbers after the damage show (a cut end's unknown)."""
        stats = self.summary.statistics if self.summary is not None else None
        if stats is not None:
            return Counter({c: n - self.seen[c] for c, n in stats.channel_message_counts.items() if n > self.seen[c]})
        indexed: Counter[int] = Counter()
        for d in self.damage:
            indexed.update(d.lost)
        out = Counter({c: max(indexed[c], self._gaps[c]) for c in set(indexed) | set(self._gaps)})
        out.update(self.orphans)
        return +out

    def topic(self, channel_id: int) -> str:
        """A channel's name without the ``cosim/<run>/`` every channel of a run shares."""
        ch = self.channels.get(channel_id)
        if ch is None:
            return f"channel {channel_id}"
        parts = ch.topic.split("/")
        return "/".join(parts[2:]) if len(parts) == 4 and parts[0] == "cosim" else ch.topic

    def describe(self, counts: bool = True) -> str | None:
        """One line on what was skipped, None for an intact file; ``counts``: with the messages
        lost per channel (only after a full pass over the messages)."""
        parts: list[str] = []
        if self.damage:
            shown = ", ".join(str(d) for d in self.damage[:3])
            more = f" and {len(self.damage) - 3} more" if len(self.damage) > 3 else ""
            parts.append(f"{len(self.damage)} damaged part{'s' if len(self.damage) > 1 else ''} skipped: {shown}{more}")
        lost = self.lost() if counts else Counter()
        if lost:
            per = ", ".join(f"{self.topic(c)} {n}" for c, n in sorted(lost.items()))
            parts.append(f"{sum(lost.values())} messages lost ({per})")
        if self.cut and (self.summary is None or self.summary.statistics is None):
            parts.append(f"cut at byte {self.size}: what followed is lost")
        parts += self.notes
        return f"{self.path}: " + "; ".join(parts) if parts else None
