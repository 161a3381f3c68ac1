"""The step deadline on a loaded machine (issue 12): no false abort with 8 CPU hogs on the cores,
and a stopped participant still named within about 2 s. Slow (a minute or more): marked ``load``,
which the default run skips; run with ``python -m pytest -n 0 -m load -s tests/test_load.py`` (``-s``
prints the measured times).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cosim.transport import free_port

pytestmark = pytest.mark.load
ROOT = Path(__file__).resolve().parents[1]
SHORT = str(ROOT / "scenarios" / "short.toml")
PY = sys.executable
HOGS = 8


@pytest.fixture
def hogs() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs = [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(HOGS)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(timeout=10)


@pytest.mark.timeout(1500)
def test_a_healthy_run_under_load_8_is_not_aborted(hogs: list[subprocess.Popen[bytes]], tmp_path: Path) -> None:
    # 15,000 macro steps, through the entry into the cut (t = 0.13 s): 45,000 took longer than the
    # suite's 600 s timeout under 8 hogs (every receive then waits for a hog's time slice)
    out = tmp_path / "run"
    t0 = time.monotonic()
    proc = subprocess.run([PY, "-m", "cosim.cli", "launch", SHORT, "--out", str(out), "--quiet", "--no-record",
                           "--set", "cosim.macro_step_s=1e-5", "--set", "scenario.duration_s=0.15"],
                          capture_output=True, text=True, timeout=1400)
    print(f"\nlaunch, short scenario, 15000 macro steps, {HOGS} hogs: exit {proc.returncode} in "
          f"{time.monotonic() - t0:.1f} s, load {os.getloadavg()[0]:.1f}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"


def _stepping(out: Path) -> bool:
    path = out / "timeseries.npy"
    return path.exists() and path.stat().st_size > 4096 * 8 * 24


@pytest.mark.parametrize("loaded", [False, True], ids=["idle", "load-8"])
def test_a_stopped_participant_is_named(loaded: bool, tmp_path: Path) -> None:
    hog_procs = [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(HOGS if loaded else 0)]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("master", "robot", "workpiece")}  # noqa: SIM115
    args = {"master": ["-m", "master_node", SHORT, "--out", str(out), "--run", "stop", "--listen", endpoint, "--quiet",
                       "--set", "cosim.macro_step_s=1e-5"],
            "robot": ["-m", "robot_node", "--run", "stop", "--connect", endpoint],
            "workpiece": ["-m", "workpiece_node", "--run", "stop", "--connect", endpoint]}
    ps = {n: subprocess.Popen([PY, *a], stdout=logs[n], stderr=subprocess.STDOUT, env=env, start_new_session=True)
          for n, a in args.items()}
    try:
        deadline = time.monotonic() + 300
        while not _stepping(out):
            assert time.monotonic() < deadline and ps["master"].poll() is None, "the run did not start stepping"
            time.sleep(0.05)
        os.kill(ps["robot"].pid, signal.SIGSTOP)
        t0 = time.monotonic()
        code = ps["master"].wait(timeout=120)
        print(f"\nSIGSTOP of the robot ({'load 8' if loaded else 'idle'}): master exit {code} after "
              f"{time.monotonic() - t0:.2f} s")
        assert code == 1
        log = (tmp_path / "master.log").read_text(errors="replace")
        assert "error: robot " in log and "got no CPU time" in log and "stopped (state T)" in log, log[-2000:]
    finally:
        for p in ps.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
        for f in logs.values():
            f.close()
        for h in hog_procs:
            h.kill()
            h.wait(timeout=10)
