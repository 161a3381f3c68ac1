"""Observers of a run in their own processes, fed through a pipe from the master's bus tap.

The master is the hub: it sees every message of the protocol in the order it acted on them. Its
tap only appends to a list; a feeder thread packs the list into one buffer every 20 ms and writes
it to the observer's stdin (the write releases the GIL). The observer (``cosim record --stdin``,
``cosim view --stdin``) runs niced, in the idle scheduling class, and does the expensive part
(MCAP writing, Rerun logging) on whatever core is free, without the GIL the stepping loop needs
and without a second subscriber on the wire (which would make every participant send every
message twice).

Frame: ``<HIqq`` (key length, payload length, log time ns, publish time ns or -1), key, payload.
"""

from __future__ import annotations

import contextlib
import logging
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import BinaryIO

# Where a live view sends its picture (``--rerun KIND ...``): the master checks the kind before it
# starts a view process, which needs the view extra the master itself runs without.
RERUN_SINKS = ("spawn", "connect", "save", "serve")
FRAME = struct.Struct("<HIqq")
log = logging.getLogger("cosim.observer")


class Feed:
    """One observer process and the tap that feeds it (``bus.taps.append(feed.tap)``)."""

    def __init__(self, name: str, args: list[str], period_s: float = 0.02, output: str | None = None) -> None:
        """``output``: the file the observer writes, named in the summary if it ends cut short."""
        self.name = name
        self.output = output
        self.proc = subprocess.Popen([sys.executable, "-m", "cosim.cli", *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL)
        self._pending: list[tuple[str, bytes, int, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.period_s = period_s
        self.sent = 0
        self.broken = False
        self._thread = threading.Thread(target=self._run, name=f"feed-{name}", daemon=True)
        self._thread.start()

    def tap(self, key: str, payload: bytes, publish_ns: int | None) -> None:
        item = (key, payload, time.time_ns(), -1 if publish_ns is None else publish_ns)
        with self._lock:
            self._pending.append(item)

    def _send(self) -> None:
        with self._lock:
            batch, self._pending = self._pending, []
        if not batch or self.broken or self.proc.stdin is None:
            return
        parts: list[bytes] = []
        pack = FRAME.pack
        for key, payload, log_ns, pub_ns in batch:
            k = key.encode()
            parts += (pack(len(k), len(payload), log_ns, pub_ns), k, payload)
        try:
            self.proc.stdin.write(b"".join(parts))
            self.proc.stdin.flush()
            self.sent += len(batch)
        except (BrokenPipeError, OSError):
            self.broken = True
            code = self.proc.poll()
            log.error("the %s process stopped reading (%s): it gets no more messages", self.name,
                      "still running" if code is None else f"exit code {code}")

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._send()

    def close(self, timeout_s: float = 120.0) -> int | None:
        """Send what is left, close the pipe, wait for the observer to finish its output."""
        self._stop.set()
        self._thread.join(timeout=10)
        self._send()
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(timeout=10)


def lower_priority(nice: int) -> None:
    """An observer's process: ``nice`` added, and on Linux the idle scheduling class, in which it
    runs only on a core that no process of the run wants (and yields it the moment one does)."""
    import os

    if nice:
        os.nice(nice)
        sched_idle = getattr(os, "SCHED_IDLE", None)
        if sched_idle is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, sched_idle, os.sched_param(0))


def read_frames(stream: BinaryIO) -> Iterator[tuple[str, bytes, int, int | None]]:
    """(key, payload, log ns, publish ns or None) until end of stream; a torn last frame is dropped."""
    while True:
        head = stream.read(FRAME.size)
        if len(head) < FRAME.size:
            return
        nkey, npayload, log_ns, pub_ns = FRAME.unpack(head)
        body = stream.read(nkey + npayload)
        if len(body) < nkey + npayload:
            return
        yield body[:nkey].decode(), body[nkey:], log_ns, None if pub_ns < 0 else pub_ns
