"""The converged reference (cosim reference) and the error split (cosim compare --converged)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim import scenario, timeseries
from cosim.rundir import write_json, write_run_dir
from cosim.tools import metrics, monolithic, reference
from master_node import harness

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
DT = 2e-5
# in the cut from 0.10 s; levels 2e-5 .. 2.5e-6 s
SETS = [f"scenario.micro_step_s={DT}", f"cosim.macro_step_s={DT}", "scenario.duration_s=0.2"]
DISPLACEMENTS = ("q1_m", "q2_m", "q3_m", "q7_m", "q8_m", "q9_m")  # q4-q6: the commanded base, exact


@pytest.fixture(scope="module")
def converged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "ref"
    sets = [x for kv in SETS for x in ("--set", kv)]
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "reference", str(SHORT), "--out", str(out), "--quiet",
                           *sets], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| q1 |" in proc.stdout and "RMSE of the reference" in proc.stdout
    return out


def _summary(path: Path) -> dict:
    return json.loads((path / "summary.json").read_text())


def test_estimate_bounds_the_difference_to_a_finer_run(converged: Path, tmp_path: Path) -> None:
    """The reference's estimated error (the change when extrapolated one level coarser) is at least
    its RMS difference from a run 4 times finer than its finest level, for every displacement."""
    s = _summary(converged)
    assert s["kind"] == metrics.CONVERGED and [lv["micro_step_s"] for lv in s["levels"]] == [DT, DT / 2, DT / 4, DT / 8]
    assert s["chip_search_misses"] == 0
    fine_dt = DT / 32
    sc = scenario.load(SHORT, SETS).with_overrides([f"scenario.micro_step_s={fine_dt!r}",
                                                    f"cosim.macro_step_s={fine_dt!r}"])
    monolithic.run(sc, tmp_path / "fine", stride=32)
    fine, ref = timeseries.read(tmp_path / "fine"), timeseries.read(converged)
    assert len(fine) == len(ref)
    for q in DISPLACEMENTS:
        actual = float(np.sqrt(np.mean((ref[q] - fine[q])[1:] ** 2)))
        assert actual <= s["estimated_error"]["rmse_m"][q], q
        # and the estimate is not vacuous: below the error of the scenario's own micro step
        assert s["estimated_error"]["rmse_m"][q] < 0.5 * s["levels"][0]["estimated_error"]["rmse_m"][q], q


def test_observed_order_of_mono_is_two(converged: Path) -> None:
    """Newmark average acceleration: order 2 in the tool deflection and the cutting force."""
    orders = _summary(converged)["observed_order_all_columns"]
    for c in ("tip_x_m", "tip_y_m", "fcut_x_N", "fcut_y_N", "f_x_N", "f_y_N"):
        assert abs(orders[c] - 2.0) < 0.3, (c, orders[c])


def test_error_split_adds_up(converged: Path, tmp_path: Path) -> None:
    """Total against the converged reference lies in the triangle of the coupling error (against
    mono at the same micro step) and the discretisation error of that mono, for every dof and
    norm; the signed eq. 2 adds up exactly."""
    run = tmp_path / "run"
    sc = scenario.load(SHORT, SETS + ["cosim.scheme=jacobi", "cosim.macro_step_s=2e-4"])
    write_run_dir(run, sc)
    write_json(run / "summary.json", harness.summary(sc, harness.run(sc, run), "cosim-inprocess"))
    mono = converged / _summary(converged)["levels"][0]["dir"]  # cosim mono at the run's micro step
    result = metrics.split(run, mono, converged)
    sp = result["split"]
    for key in ("rmse_m", "max_abs_error_m"):
        for q in timeseries.DOFS:
            c, d, t = (sp[s][key][q] for s in metrics.SPLIT)
            slack = 1e-12 * max(c, d, 1e-300)
            assert abs(c - d) - slack <= t <= c + d + slack, (key, q, c, d, t)
    c, d, t = (sp[s]["mean_total_abs_error_m"] for s in metrics.SPLIT)
    assert abs(c - d) <= t * (1 + 1e-12) and t <= (c + d) * (1 + 1e-12)
    c, d, t = (sp[s]["mean_total_error_m"] for s in metrics.SPLIT)
    assert t == pytest.approx(c + d, rel=1e-9, abs=1e-18)
    assert sp["coupling"]["rmse_m"] == result["rmse_m"]  # the coupling error is what compare always gave
    # the CLI prints the split table
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "compare", str(run), str(mono), "--converged",
                           str(converged), "--json", str(tmp_path / "c.json")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "discretisation RMSE" in proc.stdout and json.loads((tmp_path / "c.json").read_text())["split"]


def test_split_refuses_a_converged_that_is_not_one(converged: Path) -> None:
    mono = converged / _summary(converged)["levels"][0]["dir"]
    with pytest.raises(metrics.CompareError, match="not a converged reference"):
        metrics.split(mono, mono, mono)


def test_sampling_of_the_paper_step() -> None:
    sc = scenario.load(ROOT / "scenarios" / "paper.toml")
    s = reference.sampling(sc, 1e-5)
    assert s["samples_per_revolution"] == pytest.approx(533.333, rel=1e-6) and not s["whole_revolution"]
    assert s["pattern_repeat_revolutions"] == 3 and s["pattern_repeat_hz"] == pytest.approx(62.5)
    assert reference.sampling(sc, 1e-5 / 3)["whole_revolution"]
