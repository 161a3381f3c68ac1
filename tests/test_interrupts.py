"""Whatever stops a run keeps every row it computed, says so in summary.json, prints no traceback
and leaves no process behind (issue 12, section 2).

Signals go both ways: to the whole process group, as a terminal's Ctrl-C does (each command is
started in a session of its own, so the test owns its group), and to single pids. Each run waits
for a marker on disk (``timeseries.npy`` announcing more than its t = 0 row: the run is stepping)
before the signal, never for a guessed time.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cosim import timeseries

psutil = pytest.importorskip("psutil")

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PY = sys.executable
# 45000 macro steps: long enough to be stopped mid-way on any machine, short if a signal is missed
LONG = ("scenario.duration_s=0.45", "cosim.scheme=iterative", "cosim.macro_step_s=1e-5")


class Command:
    """One ``cosim`` command in a session (and process group) of its own, output to files."""

    def __init__(self, tmp: Path, name: str, *args: str) -> None:
        self.err_path = tmp / f"{name}.stderr"
        self.out_path = tmp / f"{name}.stdout"
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen([PY, "-m", "cosim.cli", *args], stdout=out, stderr=err,
                                         start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.tree: list[psutil.Process] = []

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_stepping(self, out: Path, timeout_s: float = 120.0) -> None:
        """Until the run has written rows past t = 0; then note its processes."""
        deadline = time.monotonic() + timeout_s
        while timeseries.count(out / timeseries.FILENAME) < 2:
            assert self.proc.poll() is None, f"exited with {self.proc.returncode} before stepping: {self.stderr[-1500:]}"
            assert time.monotonic() < deadline, f"no rows within {timeout_s:g} s: {self.stderr[-1500:]}"
            time.sleep(0.02)
        me = psutil.Process(self.proc.pid)
        self.tree = [me, *me.children(recursive=True)]

    def child(self, word: str) -> psutil.Process:
        return next(p for p in self.tree[1:] if any(word in part for part in p.cmdline()))

    def send(self, sig: int, to: str = "group") -> None:
        if to == "group":
            os.killpg(self.proc.pid, sig)
        else:
            (self.child(to) if to != "self" else self.tree[0]).send_signal(sig)

    def wait(self, timeout_s: float = 60.0) -> int:
        return self.proc.wait(timeout=timeout_s)

    def assert_all_gone(self, timeout_s: float = 20.0) -> None:
        _, alive = psutil.wait_procs(self.tree, timeout=timeout_s)
        assert not alive, [p.cmdline() for p in alive]

    def cleanup(self) -> None:
        if self.proc.poll() is None or any(p.is_running() for p in self.tree):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)


@pytest.fixture
def commands(tmp_path: Path) -> Iterator[list[Command]]:
    started: list[Command] = []
    yield started
    for c in started:
        c.cleanup()


def _sets(*kv: str) -> list[str]:
    return [x for item in kv for x in ("--set", item)]


def assert_outputs(out: Path, status: str, cosim: bool = True) -> dict:
    """The summary says ``status``; every row it counts is on disk and readable, in time order."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == status, summary
    ts = np.load(out / timeseries.FILENAME)
    assert len(ts) > 1 and len(ts) == summary["rows"], (len(ts), summary["rows"])
    assert np.all(np.diff(ts["t_s"]) > 0)
    if cosim:
        assert len(np.load(out / "iterations.npy")) == len(ts) - 1
    return summary


def assert_no_traceback(c: Command, out: Path) -> None:
    for text in [c.stderr, *(p.read_text(errors="replace") for p in (out / "logs").glob("*.log"))]:
        assert "Traceback" not in text, text[-3000:]


@pytest.mark.parametrize(("target", "sig", "status"), [
    ("group", signal.SIGINT, "interrupted"),     # Ctrl-C in the terminal: every process at once
    ("group", signal.SIGTERM, "interrupted"),    # kill -TERM -PGID, a service manager
    ("self", signal.SIGTERM, "interrupted"),     # kill -TERM of launch alone: it stops the run
    ("self", signal.SIGKILL, "interrupted"),     # kill -9 of launch: its children get SIGTERM (death signal)
    ("master_node", signal.SIGTERM, "interrupted"),
    ("robot_node", signal.SIGTERM, "aborted"),   # a participant stopped: the master names it
])
def test_launch_stopped_by_a_signal_keeps_its_rows(target: str, sig: int, status: str, commands: list[Command],
                                                  tmp_path: Path) -> None:
    out = tmp_path / "out"
    c = Command(tmp_path, "launch", "launch", str(SHORT), "--out", str(out), "--quiet", *_sets(*LONG))
    commands.append(c)
    c.wait_stepping(out)
    assert len(c.tree) == 5, [p.cmdline() for p in c.tree]  # launch, master, robot, workpiece, recorder
    c.send(sig, target)
    code = c.wait()
    c.assert_all_gone()
    summary = assert_outputs(out, status)
    if status == "interrupted":
        assert signal.Signals(sig if target != "self" or sig != signal.SIGKILL else signal.SIGTERM).name \
            in summary["reason"], summary["reason"]
        assert summary["incomplete"] == [], summary["incomplete"]  # the recorder finished the MCAP
        if sig == signal.SIGKILL:
            assert "parent process is gone" in summary["reason"]
        else:
            assert code == 128 + sig
    else:
        # the participant said why before it left: the master names the signal, not a lost token
        assert code == 1 and "robot" in summary["reason"] and "SIGTERM" in summary["reason"], summary["reason"]
    assert_no_traceback(c, out)
    if target == "group" and sig == signal.SIGINT:  # what an interrupted run left is a run directory
        compare = subprocess.run([PY, "-m", "cosim.cli", "compare", str(out), str(out), "--json",
                                  str(tmp_path / "c.json")], capture_output=True, text=True, timeout=60)
        assert compare.returncode == 0, compare.stderr


@pytest.mark.parametrize("target", ["group", "master_node"])
def test_kill_9_keeps_the_rows_flushed_and_recover_says_killed(target: str, commands: list[Command],
                                                                tmp_path: Path) -> None:
    """kill -9 of the master (or of everything at once): the time series is readable as it is, up
    to the last flush (at most a second behind), and ``cosim recover RUN_DIR`` marks the run killed."""
    out = tmp_path / "out"
    c = Command(tmp_path, "launch", "launch", str(SHORT), "--out", str(out), "--quiet", *_sets(*LONG))
    commands.append(c)
    c.wait_stepping(out)
    c.send(signal.SIGKILL, target)
    c.wait()
    c.assert_all_gone()
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    before = np.load(out / timeseries.FILENAME)  # readable without any recovery
    assert len(before) > 1 and len(np.load(out / "iterations.npy")) == len(before) - 1
    rec = subprocess.run([PY, "-m", "cosim.cli", "recover", str(out)], capture_output=True, text=True, timeout=60)
    assert rec.returncode == 0 and "status killed" in rec.stdout, rec.stdout + rec.stderr
    summary = assert_outputs(out, "killed")
    assert summary["rows"] == len(before) and summary["scheme"] == "iterative"
    if target == "group":  # the recorder died too: its cut file is rewritten beside it
        assert (out / "run.recovered.mcap").exists() and summary["incomplete"][0]["file"] == "run.mcap"
    assert "Traceback" not in c.stderr + rec.stderr


@pytest.mark.parametrize(("command", "target", "sig"), [
    ("run", "group", signal.SIGINT),
    ("run", "self", signal.SIGTERM),
    ("mono", "group", signal.SIGTERM),
    ("mono", "self", signal.SIGINT),
])
def test_in_process_runs_stopped_by_a_signal_keep_their_rows(command: str, target: str, sig: int,
                                                            commands: list[Command], tmp_path: Path) -> None:
    out = tmp_path / "out"
    sets = LONG if command == "run" else ("scenario.duration_s=8",)  # mono: 0.8 M steps, a few s
    c = Command(tmp_path, command, command, str(SHORT), "--out", str(out), "--quiet", *_sets(*sets))
    commands.append(c)
    c.wait_stepping(out)
    if command == "run" and target == "group":  # a run at work is not "recovered" under its feet
        rec = subprocess.run([PY, "-m", "cosim.cli", "recover", str(out)], capture_output=True, text=True, timeout=60)
        assert rec.returncode == 2 and "still at work" in rec.stderr and "Traceback" not in rec.stderr
    c.send(sig, target)
    assert c.wait() == 128 + sig
    c.assert_all_gone()
    summary = assert_outputs(out, "interrupted", cosim=command == "run")
    assert signal.Signals(sig).name in summary["reason"]
    assert summary["rows"] < (800_001 if command == "mono" else 45_001)
    assert "Traceback" not in c.stderr and len(c.stderr.strip().splitlines()) == 1, c.stderr
    if command == "mono":  # the recording is closed with the same summary
        from cosim.tools.runlog import read_series

        series, meta, _ = read_series(out / "run.mcap")
        assert meta["status"] == "interrupted" and len(series) == summary["rows"]


def test_mono_kill_9_then_recover(commands: list[Command], tmp_path: Path) -> None:
    out = tmp_path / "out"
    c = Command(tmp_path, "mono", "mono", str(SHORT), "--out", str(out), "--quiet", "--no-record",
                *_sets("scenario.duration_s=8"))
    commands.append(c)
    c.wait_stepping(out)
    c.send(signal.SIGKILL, "self")
    c.wait()
    rows = len(np.load(out / timeseries.FILENAME))
    rec = subprocess.run([PY, "-m", "cosim.cli", "recover", str(out)], capture_output=True, text=True, timeout=60)
    assert rec.returncode == 0, rec.stderr
    summary = assert_outputs(out, "killed", cosim=False)
    # a kill between a chunk's rows and the header that counts them leaves rows the header does
    # not count yet: recover keeps them too (every complete row on disk), so never fewer
    assert summary["rows"] == len(np.load(out / timeseries.FILENAME)) >= rows > 1
    assert summary["kind"] == "monolithic"
    again = subprocess.run([PY, "-m", "cosim.cli", "recover", str(out)], capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "left as it is" in again.stdout


def test_recover_fits_a_header_that_promises_more_rows(tmp_path: Path) -> None:
    """A file written before the header was kept current (or cut mid-write): the header says the
    whole run, fewer rows and a torn one follow. Recover keeps the whole rows and says so."""
    from cosim.scenario import load
    from cosim.tools import salvage

    sc = load(SHORT)
    (tmp_path / "scenario.json").write_text(json.dumps(sc.data))
    rows = np.zeros(10, timeseries.DTYPE)
    rows["t_s"] = np.arange(10) * sc.micro_step
    with open(tmp_path / timeseries.FILENAME, "wb") as fh:
        np.lib.format.write_array_header_2_0(fh, {"descr": np.lib.format.dtype_to_descr(timeseries.DTYPE),
                                                  "fortran_order": False, "shape": (45001,)})
        fh.write(rows.tobytes() + b"\0" * 50)
    with pytest.raises(ValueError):
        np.load(tmp_path / timeseries.FILENAME)
    said = salvage.salvage(tmp_path)
    assert "10 rows (the header said 45001)" in said[0]
    assert np.array_equal(np.load(tmp_path / timeseries.FILENAME), rows)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "killed" and summary["rows"] == 10 and "9 of 45000 steps" in summary["reason"]


SIGNAL_IN_A_WRITE = '''
import os, signal, sys
import numpy as np
from cosim import interrupts, scenario, timeseries
from master_node import harness

calls = [0]
write = timeseries.TimeSeriesWriter.write
def write_then_signal(self, rows):
    write(self, rows)
    calls[0] += 1
    if calls[0] == 4:  # the initial row, then a block of rows and its iterations, then the next block
        os.kill(os.getpid(), signal.SIGINT)  # arrives while the write's signals are deferred
timeseries.TimeSeriesWriter.write = write_then_signal
interrupts.install()
tally = harness.Tally()
sc = scenario.load(sys.argv[1], ["scenario.duration_s=0.05", "cosim.scheme=jacobi", "cosim.macro_step_s=1e-4"])
try:
    harness.run(sc, sys.argv[2], chunk=64, tally=tally)
except KeyboardInterrupt:
    print(tally.macro_steps)
'''


def test_a_signal_during_a_write_keeps_each_row_once(tmp_path: Path) -> None:
    """A signal that arrives while a block of rows is being written is raised when the write is
    done: the rows already written are not written again on the way out."""
    out = tmp_path / "out"
    done = subprocess.run([PY, "-c", SIGNAL_IN_A_WRITE, str(SHORT), str(out)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-2000:]
    steps = int(done.stdout.split()[-1])
    ts, its = np.load(out / timeseries.FILENAME), np.load(out / "iterations.npy")
    assert steps == 128 and len(ts) == steps + 1 and len(its) == steps, (steps, len(ts), len(its))
    assert np.all(np.diff(ts["t_s"]) > 0) and np.all(np.diff(its["t_s"]) > 0)
