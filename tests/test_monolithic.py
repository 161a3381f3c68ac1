"""Monolithic reference: convergence in the micro step, output files, memory-safe streaming."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from cosim import scenario, timeseries
from cosim.tools import monolithic

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"


def _run(tmp_path: Path, dt: float) -> np.ndarray:
    sc = scenario.load(SHORT, [f"scenario.micro_step_s={dt}", f"cosim.macro_step_s={dt}"])
    out = tmp_path / f"dt{dt:g}"
    result = monolithic.run(sc, out)
    assert result.search_misses == 0
    return np.array(timeseries.read(out))


def test_second_order_convergence_in_the_micro_step(tmp_path: Path) -> None:
    """Three micro steps, compared on the coarsest grid: the change from halving the step falls by
    about 4 (observed orders: q1 2.4, q2 2.0, q7 1.9, q8 1.7; the chip ends abruptly at each tooth
    exit, which costs a little of the second order), and at the
    default 1e-5 s it is below 0.5 % of each dof's peak."""
    runs = {dt: _run(tmp_path, dt) for dt in (2e-5, 1e-5, 5e-6)}
    coarse = {dt: r[:: int(round(2e-5 / dt))] for dt, r in runs.items()}
    for name in ("q1_m", "q2_m", "q7_m", "q8_m"):
        d1 = np.abs(coarse[2e-5][name] - coarse[1e-5][name]).max()
        d2 = np.abs(coarse[1e-5][name] - coarse[5e-6][name]).max()
        order = math.log2(d1 / d2)
        assert order > 1.5, f"{name}: observed order {order:.2f}"
        assert d2 < 5e-3 * np.abs(coarse[5e-6][name]).max()


def test_mono_command_writes_documented_outputs(tmp_path: Path) -> None:
    out = tmp_path / "mono"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "mono", str(SHORT), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    ts = timeseries.read(out)
    sc = scenario.load(SHORT)
    assert ts.dtype.names == timeseries.NAMES
    assert len(ts) == sc.n_steps + 1
    np.testing.assert_allclose(ts["t_s"], np.arange(sc.n_steps + 1) * sc.micro_step, rtol=0, atol=1e-12)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"] == len(ts) and summary["wall_time_s"] > 0
    assert summary["chip_search_misses"] == 0
    for name in timeseries.DOFS:
        assert summary["peak_abs"][name] == np.abs(ts[name]).max()
    assert (out / "scenario.toml").read_text() == SHORT.read_text()
    # the cut happened, and both ends of it are inside the run
    engaged = np.nonzero(ts["fcut_y_N"])[0]
    assert engaged[0] > 0 and engaged[-1] < len(ts) - 1


def test_forces_command_writes_csv_with_units(tmp_path: Path) -> None:
    csv = tmp_path / "f.csv"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "forces", str(SHORT), "--revolutions", "3", "--csv",
                           str(csv), "--quiet"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = csv.read_text().splitlines()
    assert lines[0] == "t_s,Fx_N,Fy_N,Fz_N,spindle_angle_rad,torque_N_m"
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape == (1600, 6)
    assert "Altintas closed form" in proc.stdout
