"""SIGINT and SIGTERM as one clean stop of a run, in every process that writes outputs.

The first signal raises :class:`Interrupted` in the main thread (after a ``deferred`` block, if
one is running: a block of rows is never half written). Any later one is only logged: the
process is then finishing its outputs, and a terminal's Ctrl-C reaches every process of the
group at once while ``cosim launch`` forwards it to the master as well, so a second signal is
the normal case, not a reason to give up on the summary.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)
log = logging.getLogger("cosim.interrupts")


class Interrupted(KeyboardInterrupt):
    """A stop asked for by a signal; ``code`` is the shell's exit status for it (128 + number)."""

    def __init__(self, signum: int, parent_gone: bool = False) -> None:
        self.signum = signum
        self.name = signal.Signals(signum).name
        self.code = 128 + signum
        self.parent_gone = parent_gone
        super().__init__(self.reason)

    @property
    def reason(self) -> str:
        return f"interrupted by {self.name}" + (" (the parent process is gone)" if self.parent_gone else "")


class _State:
    installed = False
    stopping = False
    deferring = 0
    pending: Interrupted | None = None
    parent = 0
    quick_exit = False


_state = _State()


def _handler(signum: int, frame: FrameType | None) -> None:
    if _state.stopping:
        log.warning("%s: already stopping, finishing the outputs first", signal.Signals(signum).name)
        return
    _state.stopping = True
    exc = Interrupted(signum, parent_gone=_state.parent > 1 and os.getppid() != _state.parent)
    if _state.deferring:
        _state.pending = exc
        return
    raise exc


def install() -> None:
    """Route SIGINT and SIGTERM through :func:`_handler` (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        return
    _state.parent = os.getppid()
    for sig in SIGNALS:
        signal.signal(sig, _handler)
    _state.installed = True
    no_collection_at_exit()


def no_collection_at_exit() -> None:
    """At this process's exit, no garbage collection over every object it ever made: over numba's
    type system alone that takes ~0.2 s of CPU, in every process of a run (``bench/startup.py``).
    Outputs are closed explicitly before, never left to a finalizer at exit; what dies at exit is
    still freed by reference counting, and the exit handlers still run."""
    if not _state.quick_exit:
        _state.quick_exit = True
        atexit.register(gc.freeze)


def finishing() -> None:
    """From now on signals are only logged: the outputs are being completed."""
    _state.stopping = True


def done() -> None:
    """The process has said how it ended: a signal now (while the interpreter shuts down, when
    Python would reset the handlers to the default and die of it) changes nothing."""
    if _state.installed and threading.current_thread() is threading.main_thread():
        for sig in SIGNALS:
            signal.signal(sig, signal.SIG_IGN)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A signal arriving inside the block is raised at its end."""
    _state.deferring += 1
    try:
        yield
    finally:
        _state.deferring -= 1
        if not _state.deferring and _state.pending is not None:
            exc, _state.pending = _state.pending, None
            raise exc


def guard(main: Callable[[], int], prog: str) -> int:
    """A process's ``main``: an interrupt that escapes it (one that came before the run, while
    starting up) ends the process with one line instead of a traceback."""
    install()
    try:
        return main()
    except KeyboardInterrupt as exc:
        print(f"{prog}: {exc.reason if isinstance(exc, Interrupted) else 'interrupted'}", file=sys.stderr)
        return exc.code if isinstance(exc, Interrupted) else 130
    finally:
        done()


def parent_death_signal(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``subprocess.Popen(preexec_fn=...)`` under which the child gets ``sig`` when this process
    dies, kill -9 included (Linux prctl PR_SET_PDEATHSIG; elsewhere the child is not tied)."""
    import ctypes
    import ctypes.util

    parent = os.getpid()
    try:  # loaded here, in the parent: the child between fork and exec only calls it
        prctl = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        prctl = None

    def preexec() -> None:
        if prctl is not None:
            prctl(1, int(sig), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        if os.getppid() != parent:  # the parent died before the prctl took effect
            os.kill(os.getpid(), sig)

    return preexec
