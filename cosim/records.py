"""Step records: what a participant did in one attempt at a macro step, packed in blocks.

One record per attempt (iterations included): the inputs it used (the polynomial coefficients),
its outputs, observed columns, interface work and compute time. A participant sends them to the
master in ``results`` messages of up to ``batch`` records (the master verifies them and builds
the time series from them; its recorder writes them unchanged to MCAP), and ``cosim mono``
records its micro steps in the same blocks, without inputs. The layout is fixed by the sizes in
the message (``schemas.messages.RECORD_LAYOUT`` says it in words for readers of the file alone);
packing is a ``tobytes`` of a structured array, so a block costs one copy, not one float at a time.
"""

from __future__ import annotations

import struct
from functools import cache
from typing import Any

import numpy as np

from schemas.messages import Results

MAX_INPUT_ROWS = 3  # extrapolation order 2 is the highest polynomial the master builds
# Record bytes per block at most: a results message is JSON with the records in base64 (4/3 of
# this, 42.7 kB, plus its envelope), under what Zenoh's low-latency transport (`cosim launch`'s)
# carries in one message (cosim.transport.LOWLATENCY_MAX_BYTES, where the measurement is). Without
# the cap a block of 256 paper records lost both participants at step 0, and one of 64 records
# plus a step's 100 iterations (light_spindle's max_iterations) would have; a participant with
# 3 x 20 inputs, 30 outputs and 40 observed columns needs 94 kB for 64 records.
MAX_BLOCK_BYTES = 32_000
SAVE, RESTORE = 1, 2
_HEAD = struct.Struct("<qqiiqiiddd")  # the scalar fields of record_dtype, in order


@cache
def record_dtype(n_inputs: int, n_outputs: int, n_observe: int) -> np.dtype:
    return np.dtype([
        ("seq", "<i8"), ("step", "<i8"), ("iteration", "<i4"), ("flags", "<i4"), ("micro_index", "<i8"),
        ("n_micro", "<i4"), ("input_rows", "<i4"), ("t", "<f8"), ("work", "<f8"), ("compute_s", "<f8"),
        ("inputs", "<f8", (MAX_INPUT_ROWS, n_inputs)), ("outputs", "<f8", (n_outputs,)),
        ("observe", "<f8", (n_observe,)),
    ])


class RecordBuffer:
    """Records of one participant, appended one at a time and taken as ``results`` messages."""

    def __init__(self, run: str, name: str, instance: str, n_inputs: int, n_outputs: int, n_observe: int,
                 batch: int) -> None:
        self.run, self.name, self.instance = run, name, instance
        self.sizes = (n_inputs, n_outputs, n_observe)
        self.batch = batch
        dtype = record_dtype(n_inputs, n_outputs, n_observe)
        self.rows = np.zeros(batch + 16, dtype)
        self._bytes = self.rows.view(np.uint8).reshape(-1).data
        self._size = dtype.itemsize
        self._in_bytes = MAX_INPUT_ROWS * n_inputs * 8
        self._out_bytes, self._obs_bytes = n_outputs * 8, n_observe * 8
        self._zeros = bytes(self._in_bytes)
        self.limit = max(1, MAX_BLOCK_BYTES // self._size)  # records a block may hold, iterations included
        self.batch = min(batch, self.limit)
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def add(self, seq: int, step: int, iteration: int, flags: int, micro_index: int, n_micro: int, t: float,
            work: float, compute_s: float, coeffs: np.ndarray, outputs: np.ndarray, observe: np.ndarray) -> None:
        """Append one record from its values: the participants' hot path, a third of the cost
        of filling a structured row field by field (one ``pack_into`` for the scalars)."""
        if self.n == len(self.rows):
            self._grow()
        off = self.n * self._size
        rows = coeffs.shape[0]
        _HEAD.pack_into(self._bytes, off, seq, step, iteration, flags, micro_index, n_micro, rows, t, work, compute_s)
        o = off + _HEAD.size
        self._bytes[o:o + coeffs.nbytes] = coeffs.tobytes()
        self._bytes[o + coeffs.nbytes:o + self._in_bytes] = self._zeros[:self._in_bytes - coeffs.nbytes]
        o += self._in_bytes
        self._bytes[o:o + self._out_bytes] = outputs.tobytes()
        o += self._out_bytes
        self._bytes[o:o + self._obs_bytes] = observe.tobytes()
        self.n += 1

    def _grow(self) -> None:
        self.rows = np.concatenate([self.rows, np.zeros_like(self.rows)])
        self._bytes = self.rows.view(np.uint8).reshape(-1).data

    def full(self) -> bool:
        return self.n >= self.batch

    def over(self) -> bool:
        """Whether the block must go now, inside a macro step (its iterations filled it)."""
        return self.n >= self.limit

    def append(self) -> Any:
        """The next record (a structured-array row to fill in place). The buffer is taken when
        ``full`` between macro steps, so one step's iterations may go past ``batch``: it grows."""
        if self.n == len(self.rows):
            self._grow()
        row = self.rows[self.n]
        self.n += 1
        return row

    def take(self) -> Results:
        n_in, n_out, n_obs = self.sizes
        msg = Results(run=self.run, name=self.name, instance=self.instance, n_inputs=n_in, n_outputs=n_out,
                      n_observe=n_obs, count=self.n, data=self.rows[:self.n].tobytes())
        self.n = 0
        return msg


def pack(run: str, name: str, instance: str, rows: np.ndarray) -> Results:
    """A ``results`` message holding ``rows`` (a structured array of :func:`record_dtype`)."""
    n_in = rows.dtype["inputs"].shape[1]
    return Results(run=run, name=name, instance=instance, n_inputs=n_in, n_outputs=rows.dtype["outputs"].shape[0],
                   n_observe=rows.dtype["observe"].shape[0], count=len(rows), data=rows.tobytes())


class RecordError(ValueError):
    pass


class InSeq:
    """One participant's blocks of records in the order of their sequence numbers. A block the
    master asked for again (``resend``: the first was lost on the way) comes after later ones:
    those are held (``HOLD`` at most) until it comes, a copy of one taken already is counted and
    dropped. The master's check takes its records through one, and so does a redrive of a recording
    (which holds such a block where it came)."""

    HOLD = 64  # blocks held back waiting for an earlier one (~2.7 MB of paper records)

    def __init__(self, first: int | None = None) -> None:
        """``first``: the seq of the first record due (None: the first block's)."""
        self.next = first  # seq of the next record due
        self.held: dict[int, np.ndarray] = {}  # first seq -> block, past a gap
        self.copies = 0  # blocks that came twice
        self.gap: tuple[int, int] | None = None  # (first missing seq, first held) when HOLD ran out

    def take(self, rows: np.ndarray) -> list[np.ndarray]:
        """The blocks now due, in order: none (held, or a copy), this one, or this one and the
        ones it releases. Past ``HOLD`` held blocks, all of them go, the gap unfilled (``gap``)."""
        if not len(rows):
            return []
        first, last = int(rows["seq"][0]), int(rows["seq"][-1])
        if self.next is None:
            self.next = first
        if last < self.next or first in self.held:
            self.copies += 1
            return []
        if first < self.next or last < first:
            raise RecordError(f"records {first}..{last} overlap the ones taken (up to {self.next - 1})")
        if first > self.next and len(self.held) < self.HOLD:
            self.held[first] = rows
            return []
        if first > self.next:
            self.gap = (self.next, min(self.held))
        self.held[first] = rows
        due = []
        for key in sorted(k for k in self.held if k <= first):
            due.append(block := self.held.pop(key))
            self.next = int(block["seq"][-1]) + 1
        while self.next in self.held:
            due.append(block := self.held.pop(self.next))
            self.next = int(block["seq"][-1]) + 1
        return due


def unpack(msg: Results) -> np.ndarray:
    """The records of a ``results`` message (read-only view of its bytes); refuses a block whose
    size does not match its declared layout."""
    for field in ("n_inputs", "n_outputs", "n_observe", "count"):
        value = getattr(msg, field)
        if not 0 <= value <= 1_000_000:
            raise RecordError(f"results from {msg.name}: {field} = {value}, expected 0 .. 1000000")
    dtype = record_dtype(msg.n_inputs, msg.n_outputs, msg.n_observe)
    if len(msg.data) != msg.count * dtype.itemsize:
        raise RecordError(f"results from {msg.name}: {len(msg.data)} bytes for {msg.count} records of "
                          f"{dtype.itemsize} bytes")
    return np.frombuffer(msg.data, dtype)


def coefficients(record: Any) -> np.ndarray:
    """The input polynomial a record says was used (rows past ``input_rows`` dropped)."""
    return np.asarray(record["inputs"][:int(record["input_rows"])])


__all__ = ["record_dtype", "RecordBuffer", "pack", "unpack", "coefficients", "RecordError", "InSeq", "SAVE", "RESTORE",
           "MAX_INPUT_ROWS"]
