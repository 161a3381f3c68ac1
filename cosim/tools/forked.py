"""``cosim launch``'s children made by fork of one interpreter that has loaded their code once.

Each process of a run pays numba's start (its import, its type system and the kernels' cache:
0.5 s of CPU) and numpy's, Zenoh's and our modules' imports (0.3 s) before it can join; three
processes on two cores took 1.6 s from the launch's first line to the first participant joined
(``bench/startup.py``). Launch now loads all of it once, then forks the master and each
participant, which start warm: an OS process each as before, with the command line, environment,
key pipe and log it had as an exec'd child (``ps`` shows the same command line, set with
``setproctitle``). ``COSIM_LAUNCH_FORK=0`` starts them by exec instead; so does a platform
without ``fork`` or a launch that already runs a thread besides numpy's.

Why fork is safe here: nothing in launch has opened a Zenoh session (its runtime threads start
with the first session, in the child), numba starts no threads, and OpenBLAS's pool handles fork
itself. The child runs the role's module as ``python -m`` would (``runpy``), then its exit
handlers and non-daemon threads as an interpreter's exit does, never launch's.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import os
import runpy
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

ENV = "COSIM_LAUNCH_FORK"


def wanted(environ: dict[str, str] | None = None) -> bool:
    """Whether launch forks its children (the default on Linux), from ``COSIM_LAUNCH_FORK``
    (a bad value is refused with the other flags, by cosim.usage.check_environment)."""
    env = os.environ if environ is None else environ
    off = env.get(ENV, "").strip().lower() in ("0", "false", "no")
    return not off and hasattr(os, "fork") and sys.platform == "linux"


def preload(roles: Sequence[str]) -> bool:
    """Import what the master and the participants of ``roles`` run and start numba; False (and
    nothing forked later) if this process then has threads that a fork would not carry over."""
    from cosim import algorithms, fmu, node  # noqa: F401  (the participants' entry point)
    from master_node import harness, process  # noqa: F401  (the master's)

    for role in roles:
        harness.participant_class(role)  # imports the role's model
    algorithms.warm_up()
    with contextlib.suppress(ImportError):
        # here, before a child changes its environment: it takes over argv's and environ's memory
        # for the titles at its first call, and finds nothing to take after an os.environ.clear()
        import setproctitle

        setproctitle.getproctitle()
        _keep_name()
    # a Python thread would not exist in the children; native ones here are OpenBLAS's pool, which
    # re-creates itself after a fork (Zenoh's start with a session, and launch opens none)
    return threading.active_count() == 1


class Forked:
    """A forked child with the part of ``subprocess.Popen``'s interface launch uses."""

    def __init__(self, pid: int, args: Sequence[str]) -> None:
        self.pid = pid
        self.args = list(args)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                self.returncode = 255
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if timeout is None:
            while self.returncode is None:
                try:
                    _, status = os.waitpid(self.pid, 0)  # a signal's handler raising interrupts it
                except ChildProcessError:
                    self.returncode = 255
                else:
                    self.returncode = os.waitstatus_to_exitcode(status)
            return self.returncode
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.005)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def spawn(args: Sequence[str], module: str, env: dict[str, str], key_hex: str | None,
          tied: Callable[[], None], log: Path | None = None) -> Forked:
    """Fork a child that runs ``python -m module args[3:]`` (``args``: the command line an exec'd
    child would have had, ``[python, -m, module, ...]``) in environment ``env``, with the run key
    on a pipe (``COSIM_KEY_FD``) when given, stdout and stderr to ``log`` when given."""
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:  # None: launch started with that descriptor closed
            stream.flush()  # else what is buffered now would be written by the child too
    # Python clears the signals a child caught before its after-fork handling: one sent the moment
    # it exists (a stop of launch as it starts) would be lost, and the child run on. Blocked over
    # the fork, it stays pending in the kernel until the child unblocks it, and is handled then.
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, (signal.SIGINT, signal.SIGTERM))
    try:
        pid = os.fork()
    except OSError:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        raise
    if pid:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        return Forked(pid, args)
    code = 1
    try:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        tied()
        atexit._clear()  # launch's exit handlers are launch's
        os.environ.clear()
        os.environ.update(env)
        if log is not None:  # first: with launch's stdout closed the log may come as descriptor 1
            fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            for target in (1, 2):
                if fd != target:
                    os.dup2(fd, target)
            if fd > 2:
                os.close(fd)
            if sys.stdout is None:
                sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115  (the process's, to its end)
            if sys.stderr is None:
                sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
        if key_hex is not None:  # after the log: the pipe takes a descriptor nothing else will
            read, write = os.pipe()
            os.write(write, key_hex.encode())  # 64 bytes: the pipe holds them until read
            os.close(write)
            os.environ["COSIM_KEY_FD"] = str(read)
        for stream in (sys.stdout, sys.stderr):
            if isinstance(stream, io.TextIOWrapper):  # as PYTHONUNBUFFERED makes them
                stream.reconfigure(line_buffering=True, write_through=True)
        _title(" ".join(args))
        sys.argv = [module, *args[3:]]
        runpy.run_module(module, run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if not isinstance(exc.code, int | None):
            print(exc.code, file=sys.stderr)
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # noqa: BLE001  (a child must never return into launch's code)
        traceback.print_exc()
        code = 1
    finally:
        try:
            threading._shutdown()  # type: ignore[attr-defined]  # as at an interpreter's exit
            atexit._run_exitfuncs()
            for stream in (sys.stdout, sys.stderr):
                if stream is not None:
                    stream.flush()
        except BaseException:  # noqa: BLE001
            pass
        os._exit(code)


def _title(text: str) -> None:
    try:
        import setproctitle
    except ImportError:
        return
    setproctitle.setproctitle(text)
    _keep_name()


def _keep_name() -> None:
    """The process's name (``comm``) stays the interpreter's, as an exec'd child's: setproctitle
    sets it from the title's first 15 characters."""
    with contextlib.suppress(OSError):
        Path("/proc/self/comm").write_text(Path(sys.executable).name[:15])
