"""cosim sweep: one run per h against one reference; failures and divergence are recorded, not
dropped and not fatal."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIGHT = ROOT / "scenarios" / "light_spindle.toml"


def sweep(out: Path, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "sweep", str(LIGHT), "--out", str(out), *args],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "sweep.json").read_text())


def test_a_diverging_and_a_failing_run_are_recorded(tmp_path: Path) -> None:
    # at 1.6e-4 s every step converges yet the run blows up (see the scenario's header)
    result = sweep(tmp_path / "a", "--h", "8e-5,1.6e-4", "--scheme", "iterative")
    status = {r["h"]: r["status"] for r in result["runs"]}
    assert status == {8e-5: "ok", 1.6e-4: "diverged"}
    ok = next(r for r in result["runs"] if r["h"] == 8e-5)
    assert ok["metrics"]["n_inc"] == 750 and abs(ok["metrics"]["mean_total_error_m"]) < 1e-6
    # strict convergence that cannot be met: the run fails, the sweep goes on and says why
    result = sweep(tmp_path / "b", "--h", "8e-5", "--scheme", "iterative,jacobi", "--set", "cosim.strict=true",
                   "--set", "cosim.max_iterations=3")
    by_scheme = {r["scheme"]: r for r in result["runs"]}
    assert by_scheme["iterative"]["status"] == "failed" and "not converged" in by_scheme["iterative"]["reason"]
    # and the other case of the same sweep still ran (Jacobi blows up on this strongly coupled case)
    assert by_scheme["jacobi"]["status"] == "diverged" and "metrics" in by_scheme["jacobi"]


def test_bad_sweep_arguments_exit_2(tmp_path: Path) -> None:
    for args in (["--h", "1e-5,abc"], ["--h", "1.5e-5"], ["--h", "1e-5", "--scheme", "leapfrog"]):
        proc = subprocess.run([sys.executable, "-m", "cosim.cli", "sweep", str(LIGHT), "--out", str(tmp_path / "x"),
                               *args], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1, (args, proc.stderr)
