"""A progress bar on stderr that appears only for runs that last more than a couple of seconds, and
the reminder a process waiting for others prints."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO


class Progress:
    def __init__(self, label: str, total: int, enabled: bool = True, delay_s: float = 2.0,
                 stream: TextIO | None = None) -> None:
        self.label = label
        self.total = max(total, 1)
        self.enabled = enabled
        self.delay = delay_s
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.last = 0.0
        self.shown = False
        self.tty = self.stream.isatty()

    def __call__(self, done: int, total: int | None = None) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        elapsed = now - self.start
        # Without a terminal, one line every ten seconds at most, so logs stay short.
        interval = 0.2 if self.tty else 10.0
        if elapsed < self.delay or now - self.last < interval:
            return
        self.last = now
        frac = done / (total or self.total)
        eta = elapsed * (1 - frac) / frac if frac > 0 else 0.0
        bar = "#" * int(30 * frac)
        line = f"{self.label} [{bar:<30}] {100 * frac:5.1f}%  {elapsed:6.1f} s elapsed, {eta:6.1f} s left"
        if self.tty:
            self.stream.write("\r" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.enabled and self.shown and self.tty:
            self.stream.write("\n")
            self.stream.flush()


class Reminder:
    """A waiting process says, every ``every_s``, one line of what it waits for (``say``, e.g. a
    logger's info): an operator who started one process alone sees what else to start, and where."""

    def __init__(self, say: Callable[[str], None], every_s: float = 5.0) -> None:
        self.say = say
        self.every = every_s
        self.due = time.monotonic() + every_s

    def __call__(self, text: str) -> float:
        """Say ``text`` if it is time; the seconds until the next reminder is due."""
        now = time.monotonic()
        if now >= self.due:
            self.say(text)
            self.due = now + self.every
        return self.due - now
