"""Run directories: what every run writes besides its time series, and where it may write it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from cosim.scenario import Scenario
from cosim.usage import UserError

# what a run leaves in its directory: one of these there means the directory holds a run
RUN_FILES = ("scenario.toml", "scenario.json", "timeseries.npy", "iterations.npy", "summary.json", "run.mcap",
             "compare.json")
SWEEP_FILES = ("sweep.json", "mono")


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


def write_run_dir(out: Path, sc: Scenario) -> None:
    """Record what ran: the scenario file as given and the validated values used (overrides in)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(sc.text, encoding="utf-8")
    write_json(out / "scenario.json", sc.data)
