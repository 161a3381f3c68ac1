"""Storage faults (issue 12, section 3): a full disk, a read-only output, an unwritable recording
and a recorder killed give one line naming the path and the cause, keep what fit on disk
readable, and never let a run report ``ok`` while an output is missing or cut.

The full and read-only disks are real file systems: a small tmpfs mounted for the test (root
only; skipped with the reason where mounting is not allowed), always unmounted afterwards.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from cosim import timeseries

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PY = sys.executable
ENOSPC = os.strerror(28)  # "No space left on device"


@contextmanager
def tmpfs(path: Path, size: str, read_only: bool = False) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if read_only else "")
    try:
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True,
                                 text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs for the test ({exc})")
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs for the test (needs root: {mounted.stderr.strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


def cosim(*args: str, timeout_s: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PY, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=timeout_s)


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error: ")]


def assert_kept(out: Path, stderr: str, cosim_run: bool) -> dict | None:
    """What fit is readable and agrees with the summary (or, if even that did not fit, stderr
    says what it would have said)."""
    ts = np.load(out / timeseries.FILENAME)
    assert len(ts) >= 1 and np.all(np.diff(ts["t_s"]) > 0)
    if cosim_run:
        assert len(np.load(out / "iterations.npy")) == len(ts) - 1
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        assert "summary.json: cannot write" in stderr and "incomplete outputs" in stderr, stderr
        return None
    assert summary["status"] == "aborted" and ENOSPC in summary["reason"], summary
    assert summary["rows"] == len(ts)
    return summary


def test_full_disk_mono(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "disk", "5m") as disk:
        out = disk / "run"
        r = cosim("mono", str(SHORT), "--out", str(out), "--quiet")  # 8.6 MB of rows, and the recording
        assert r.returncode == 1, r.stderr
        assert "Traceback" not in r.stderr and len(error_lines(r.stderr)) == 1, r.stderr
        assert ENOSPC in r.stderr and str(out) in r.stderr
        summary = assert_kept(out, r.stderr, cosim_run=False)
        if summary is not None and not _complete_mcap(out / "run.mcap"):
            assert [i["file"] for i in summary["incomplete"]] == ["run.mcap"] or "run.mcap" in summary["reason"]


def test_full_disk_launch(tmp_path: Path) -> None:
    """The recorder and the master each say which file filled the disk, in one line; the master
    keeps every row that fit and says the recording is cut."""
    with tmpfs(tmp_path / "disk", "2m") as disk:
        out = disk / "run"
        r = cosim("launch", str(SHORT), "--out", str(out), "--quiet")
        assert r.returncode == 1, r.stderr[-2000:]
        assert "Traceback" not in r.stderr, r.stderr[-3000:]
        assert any(ENOSPC in line for line in error_lines(r.stderr)), r.stderr[-2000:]
        summary = assert_kept(out, r.stderr, cosim_run=True)
        if summary is not None:
            assert all(i["file"] == "run.mcap" for i in summary["incomplete"]), summary
            if not _complete_mcap(out / "run.mcap"):  # a cut recording is never passed over in silence
                assert summary["incomplete"], summary


def _complete_mcap(path: Path) -> bool:
    from cosim.tools.mcapscan import MAGIC

    return path.exists() and path.read_bytes().endswith(MAGIC)


@pytest.mark.parametrize("command", ["launch", "mono", "run", "master"])
def test_read_only_output_is_refused_before_the_run(command: str, tmp_path: Path) -> None:
    with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
        out = ro / "run"
        args = ["-m", "master_node"] if command == "master" else ["-m", "cosim.cli", command]
        r = subprocess.run([PY, *args, str(SHORT), "--out", str(out), "--quiet"], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()  # made by prepare_out (cli) or probed by check_writable (master)
        assert lines in ([f"error: --out {out}: cannot create it (Read-only file system)"],
                         [f"error: --out {out}: cannot write there (Read-only file system)"]), lines
        assert not out.exists()


def test_unwritable_record_is_refused_before_the_run(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    where = tmp_path / "a-file" / "run.mcap"  # its directory is a file: nothing can be made there
    r = subprocess.run([PY, "-m", "master_node", str(SHORT), "--out", str(tmp_path / "out"), "--record", str(where),
                        "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [f"error: --record {where}: {where.parent} exists and is not a directory"]


def test_a_killed_recorder_means_the_run_is_not_ok(tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "out"
    log = open(tmp_path / "launch.stderr", "wb")  # noqa: SIM115 (closed below)
    launch = subprocess.Popen([PY, "-m", "cosim.cli", "launch", str(SHORT), "--out", str(out), "--quiet", "--set",
                               "scenario.duration_s=0.1"], stdout=subprocess.DEVNULL, stderr=log,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while timeseries.count(out / timeseries.FILENAME) < 2:
            assert launch.poll() is None and time.monotonic() < deadline, "the run did not step"
            time.sleep(0.02)
        recorder = next(p for p in psutil.Process(launch.pid).children(recursive=True) if "record" in p.cmdline())
        recorder.send_signal(signal.SIGKILL)
        assert launch.wait(timeout=120) == 1
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGKILL)
        launch.wait(timeout=10)
        log.close()
    stderr = (tmp_path / "launch.stderr").read_text()
    assert "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "incomplete" and "SIGKILL" in summary["reason"], summary
    assert [i["file"] for i in summary["incomplete"]] == ["run.mcap"]
    assert summary["rows"] == len(np.load(out / timeseries.FILENAME)) == 10001  # every step computed
    assert error_lines(stderr)[-1].startswith("error: run complete, but the recorder was killed by SIGKILL")
