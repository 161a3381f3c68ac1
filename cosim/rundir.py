"""Run directories: what every run writes besides its time series, and how it says how it ended.

``summary.json`` is written when the run starts, with ``status = "running"`` and the writing
process's pid, and rewritten when it ends. ``status``:

- ``ok``: every step computed, every output complete;
- ``incomplete``: every step computed, but an output is missing or cut (``incomplete`` lists
  which and why, e.g. the recording); exit 1;
- ``interrupted``: stopped by SIGINT or SIGTERM (``reason`` names it); every step computed
  before it is on disk; exit 128 + the signal's number;
- ``aborted``: a participant lost, a divergence, a storage fault, a refused handshake
  (``reason``); exit 1 (2 for the handshake);
- ``killed``: written by ``cosim recover RUN_DIR`` for a run whose process died without a word
  (kill -9, a crash of the machine);
- ``running``: the run is at work, or its process died and nobody has looked yet.

``rows`` is always the count of rows in ``timeseries.npy``.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import socket
import sys
from pathlib import Path
from typing import Any

from cosim.scenario import Scenario
from cosim.usage import UserError

# what a run leaves in its directory: one of these there means the directory holds a run
RUN_FILES = ("scenario.toml", "scenario.json", "timeseries.npy", "iterations.npy", "summary.json", "run.mcap",
             "compare.json")
SWEEP_FILES = ("sweep.json", "mono")

SUMMARY = "summary.json"


class OutputError(Exception):
    """An output place that cannot be written: one line naming it and the cause."""


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def prepare_out(out: Path, force: bool, flag: str = "--out", holds: tuple[str, ...] = RUN_FILES) -> None:
    """Make ``out`` a directory for a new run, or refuse with one line (before anything is written).

    A directory that already holds a run is refused: the new files would lie beside the old run's
    recording, logs and comparisons, and nothing would say which is which. With ``force`` it is
    removed first, whole. Removed rather than written beside and swapped in at the end: a run's
    files are written by up to four processes (master, recorder, the participants' logs of
    ``cosim launch``), each told the path at its start, and ``cosim recover`` looks for a killed
    run where it was started; and ``--force`` is the operator saying the old run is to go. Only a
    directory with a run's files in it is removed: ``--force`` on any other path never deletes."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag} {out}: is a file; expected a directory (new, or a run directory with --force)")
    found = [name for name in holds if (out / name).exists()] if out.is_dir() else []
    try:
        if found and not force:
            raise UserError(f"{flag} {out}: already holds a run ({', '.join(found)}); give a new directory, or "
                            f"--force to replace it")
        if found:
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{flag} {out}: cannot {'replace' if found else 'create'} it ({exc.strerror})") from None


def _unwritable(path: Path) -> str | None:
    """Why no file can be written in directory ``path`` (created if needed), or None."""
    if path.exists() and not path.is_dir():
        return f"{path} exists and is not a directory"
    probe = path / f".cosim-probe-{os.getpid()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"\0" * 4096)
        probe.unlink()
    except OSError as exc:
        return f"cannot write there ({exc.strerror})"
    return None


def check_writable(path: Path, what: str) -> None:
    """Create directory ``path`` if needed and write (and remove) a file in it, so that a
    read-only, full or foreign place is refused before the run starts."""
    if (why := _unwritable(path)) is not None:
        raise OutputError(f"{what} {path}: {why}")


def check_writable_file(path: Path, what: str) -> None:
    """``path`` can be created (or replaced) as a file."""
    why = f"{path} is a directory, expected a file name" if path.is_dir() else _unwritable(path.parent)
    if why is not None:
        raise OutputError(f"{what} {path}: {why}")


def write_run_dir(out: Path, sc: Scenario) -> None:
    """Record what ran: the scenario file as given and the validated values used (overrides in)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(sc.text, encoding="utf-8")
    write_json(out / "scenario.json", sc.data)


def begin(out: Path, sc: Scenario, kind: str, **extra: Any) -> None:
    """The run directory of a run starting now: scenario files and a ``running`` summary."""
    try:
        write_run_dir(out, sc)
        write_json(out / SUMMARY, {"kind": kind, "status": "running", "pid": os.getpid(), "host": socket.gethostname(),
                                   "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                                   "scenario": sc.name, "scenario_file": sc.source, "rows": 0,
                                   "steps_expected": sc.n_steps if kind == "monolithic" else sc.n_macro, **extra})
    except OSError as exc:
        raise OutputError(f"{exc.filename or out}: cannot write ({exc.strerror})") from None


def finish(out: Path, summary: dict[str, Any]) -> bool:
    """Write the final summary; if even that fails, say on stderr what it would have said."""
    summary.setdefault("incomplete", [])
    try:
        write_json(out / SUMMARY, summary)
        return True
    except OSError as exc:
        cut = "; ".join(f"{i['file']}: {i['why']}" for i in summary["incomplete"]) or "none listed"
        print(f"error: {out / SUMMARY}: cannot write ({exc.strerror}); the run ended {summary.get('status')} "
              f"({summary.get('reason', '')}) with {summary.get('rows')} rows in timeseries.npy; incomplete outputs: "
              f"{cut}", file=sys.stderr)
        return False


def storage_reason(exc: OSError) -> str:
    """One line for a write that failed during a run."""
    return f"{exc.filename or 'an output'}: cannot write ({exc.strerror}); what was written before is kept"
