"""``cosim recover RUN_DIR``: what a run whose process died without a word (kill -9, a crash, the
machine stopped) left in its directory, made readable and said in its ``summary.json``.

The writers keep ``timeseries.npy`` and ``iterations.npy`` readable at every moment
(``cosim.timeseries``); this rewrites a header that disagrees with the rows present (a file cut
mid-write, or written by an older version), cuts both files to the steps they both hold, rewrites
a cut recording's readable part beside it, and turns a ``running`` summary whose process is gone
into a ``killed`` one with the counts of what is on disk.
"""

from __future__ import annotations

import datetime
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from cosim import timeseries
from cosim.rundir import SUMMARY, write_json

ITERATIONS = "iterations.npy"
RECORDING = "run.mcap"


class SalvageError(Exception):
    """A directory that is not a run's, or a run still at work: one line."""


def _fit(path: Path, rows: int | None = None) -> tuple[int, int]:
    """Make the header of ``path`` announce the rows present (at most ``rows``) and cut what is
    beyond them; returns (rows announced before, rows now)."""
    dtype, announced, size = timeseries.read_header(path)
    present = (path.stat().st_size - size) // dtype.itemsize
    keep = present if rows is None else min(present, rows)
    if keep != announced or path.stat().st_size != size + keep * dtype.itemsize:
        with open(path, "r+b") as fh:
            head = timeseries.header(dtype, keep, size)
            if len(head) != size:  # an older header, too small for more rows: rewrite the file behind it
                data = np.fromfile(path, dtype, count=keep, offset=size)
                fh.seek(0)
                fh.write(timeseries.header(dtype, keep))
                fh.write(data.tobytes())
                fh.truncate()
            else:
                fh.write(head)
                fh.truncate(size + keep * dtype.itemsize)
    return announced, keep


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a reused pid is some other program
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return True
    return b"cosim" in cmd or b"master_node" in cmd


def _recording_complete(path: Path) -> bool:
    from cosim.tools.mcapscan import MAGIC

    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() < 2 * len(MAGIC):
            return False
        fh.seek(-len(MAGIC), os.SEEK_END)
        return fh.read() == MAGIC


def _killed_summary(run_dir: Path, old: dict[str, Any], steps: int, rows: int) -> dict[str, Any]:
    """A ``killed`` summary with what can be said from the files."""
    summary = dict(old)
    kind = old.get("kind", "cosim-distributed" if (run_dir / ITERATIONS).exists() else "monolithic")
    try:
        from cosim.scenario import Scenario, validate

        sc = Scenario(validate(json.loads((run_dir / "scenario.json").read_text()), "scenario.json"),
                      source=str(old.get("scenario_file") or run_dir / "scenario.json"))
    except Exception:  # noqa: BLE001 (no usable scenario: the counts alone are said)
        sc = None
    if sc is not None and kind != "monolithic" and (run_dir / ITERATIONS).exists():
        from cosim.tools.metrics import step_energy_residual
        from master_node import harness

        its = np.load(run_dir / ITERATIONS, mmap_mode="r")
        n = len(its)
        result = harness.RunResult(n, 0.0, float(its["iterations"].mean()) if n else 0.0,
                                   int(its["iterations"].max()) if n else 0, int((its["converged"] == 0).sum()),
                                   float(step_energy_residual(its).sum()),
                                   {str(k): v for k, v in (old.get("counters") or {}).items() if v is not None})
        summary.update(harness.summary(sc, result, kind))
        summary.pop("wall_time_s", None)  # unknown: the process left no word
    elif sc is not None:
        summary.update(scenario=sc.name, micro_step_s=sc.micro_step, duration_s=sc.duration, timeseries=timeseries.FILENAME)
    if sc is not None:
        summary.setdefault("steps_expected", sc.n_steps if kind == "monolithic" else sc.n_macro)
    pid = old.get("pid")
    summary.update(kind=kind, status="killed", rows=rows,
                   reason=f"the run's process{f' (pid {pid})' if pid else ''} ended without a summary (kill -9, a "
                          f"crash, or the machine stopped) after {steps} of {summary.get('steps_expected', '?')} "
                          f"steps; the rows written until then are kept",
                   recovered=datetime.datetime.now().astimezone().isoformat(timespec="seconds"))
    return summary


def salvage(run_dir: str | Path) -> list[str]:
    """Recover ``run_dir`` in place; returns what was done, one line each."""
    d = Path(run_dir)
    ts_path = d / timeseries.FILENAME
    if not (d / "scenario.json").exists() and not ts_path.exists():
        raise SalvageError(f"{d}: not a run directory (no scenario.json, no {timeseries.FILENAME})")
    old: dict[str, Any] = {}
    try:
        old = json.loads((d / SUMMARY).read_text())
    except (OSError, ValueError):
        old = {}
    status = old.get("status", "running")  # no summary at all: killed before the first one was written
    pid = old.get("pid")
    if status == "running" and isinstance(pid, int) and _alive(pid):
        raise SalvageError(f"{d}: the run is still at work (pid {pid}); stop it first (Ctrl-C or kill -TERM {pid})")
    done: list[str] = []
    rows = steps = 0
    try:
        if ts_path.exists():
            before, rows = _fit(ts_path)
            steps = max(rows - 1, 0)
            if (d / ITERATIONS).exists():
                _, steps = _fit(d / ITERATIONS)
                steps = min(steps, max(rows - 1, 0))
                _fit(d / ITERATIONS, steps)
                _, rows = _fit(ts_path, steps + 1)
            done.append(f"{ts_path}: {rows} rows" + (f" (the header said {before})" if before != rows else ""))
    except (OSError, ValueError) as exc:
        raise SalvageError(f"{ts_path}: unreadable ({exc})") from None
    incomplete = list(old.get("incomplete", []))
    mcap = d / RECORDING
    if mcap.exists() and not _recording_complete(mcap):
        from cosim.tools import recording

        dst = d / "run.recovered.mcap"
        try:
            r = recording.recover(mcap, dst)
            why = f"{RECORDING} is cut: its readable part ({r.count} messages) is in {dst.name}"
        except Exception as exc:  # noqa: BLE001 (a damaged file: said, not raised)
            why = f"{RECORDING} is cut and could not be rewritten ({exc})"
        done.append(why)
        if not any(i.get("file") == RECORDING for i in incomplete):
            incomplete.append({"file": RECORDING, "why": why})
    if status == "running":
        summary = _killed_summary(d, old, steps, rows)
        summary["incomplete"] = incomplete
        write_json(d / SUMMARY, summary)
        done.append(f"{d / SUMMARY}: status killed ({summary['reason']})")
    else:
        done.append(f"{d / SUMMARY}: status {status} already (the run ended with a summary); left as it is")
    return done
