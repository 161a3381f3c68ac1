"""Hang detection by progress, not by wall time: a participant on this host is hung when its
process's main thread gets no CPU time at all for ``hang_s``.

Why not wall time: on a loaded machine (load 8 on 2 cores) a healthy participant can take longer
than any wall-clock deadline short enough to catch a hang quickly, and a paper run was aborted at
step 2342 for it. A healthy participant's main thread, though, never stops running: it steps, or
it polls for a peer's output, a grant or the master's stop every few milliseconds
(cosim.transport.Receiver, cosim.node). Under load those polls come later, but in a second they
come many times, or the thread is at least runnable (state R); a stopped (SIGSTOP) or
deadlocked process gets no CPU time and is not runnable (state T or S). So for participants on this
host (same host name and network namespace, a live pid running that participant) the master watches the main thread's
run time (``/proc/PID/schedstat``, nanoseconds) and gives the wall-clock deadline a wide margin
(:func:`wall_deadline`); participants elsewhere keep the plain step deadline.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

POLL_S = 0.1
BLOCKED_FACTOR = 10.0  # asleep without a single poll for this many step timeouts: blocked for good
WALL_FACTOR = 30.0  # the wall deadline of a watched participant, in units of the step timeout ...
WALL_MIN_S = 60.0  # ... and at least this: what still catches a participant that spins without output


def wall_deadline(step_timeout_s: float) -> float:
    """The wall-clock deadline for participants whose progress is watched."""
    return max(WALL_MIN_S, WALL_FACTOR * step_timeout_s)


def _run_ns(pid: int) -> int | None:
    """Nanoseconds the main thread of ``pid`` has run, or None if the process is gone."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "?"


def local_pid(host: str, pid: int, role: str) -> int | None:
    """``pid`` if that participant runs on this host, in this network namespace (a container or a
    namespace of its own is a host of its own: its links can fail apart from ours), and its
    progress can be read here."""
    if host != socket.gethostname() or _run_ns(pid) is None:
        return None
    try:
        if os.stat(f"/proc/{pid}/ns/net").st_ino != os.stat("/proc/self/ns/net").st_ino:
            return None
    except OSError:
        return None
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return None
    # `python -m robot_node ...`, `cosim robot ...`; an FMU in the role: `cosim fmu FILE ...`
    return pid if role in cmdline or "cosim fmu " in cmdline or "cosim.cli fmu " in cmdline else None


class Watchdog:
    """A thread calling ``on_hung(name, reason)`` once for each watched participant whose main
    thread gets no CPU time for ``hang_s`` while stopped (SIGSTOP, a debugger), or for
    ``BLOCKED_FACTOR * hang_s`` while asleep. A thread that is runnable but not run counts as
    alive however long it waits: that is load, measured here at 1.5 s on this 2-core VM with 8
    CPU hogs beside the other work (tests/test_load.py)."""

    def __init__(self, pids: dict[str, int], hang_s: float, on_hung: Callable[[str, str], None]) -> None:
        self.pids = pids
        self.hang_s = hang_s
        self.on_hung = on_hung
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)

    def start(self) -> None:
        if self.pids:
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        now = time.monotonic()
        last = {name: (_run_ns(pid), now) for name, pid in self.pids.items()}
        while not self._stop.wait(POLL_S):
            now = time.monotonic()
            for name, pid in list(self.pids.items()):
                ran = _run_ns(pid)
                if ran is None:  # gone: its liveliness token says so, with the exit
                    del self.pids[name]
                    continue
                before, since = last[name]
                if ran != before:
                    last[name] = (ran, now)
                    continue
                state = _state(pid)
                frozen = now - since
                # runnable (R) but not run: the machine is busy, not the participant hung
                if state in ("T", "t") and frozen >= self.hang_s:
                    why = "stopped (state T)"
                elif state in ("S", "D") and frozen >= BLOCKED_FACTOR * self.hang_s:
                    why = f"asleep in a call that does not return (state {state})"
                else:
                    continue
                self.on_hung(name, f"its process, pid {pid} on this host, got no CPU time for {frozen:.1f} s: {why}")
                del self.pids[name]
