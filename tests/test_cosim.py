"""Co-simulation engine: exactness against the monolithic reference, order in h, acceleration,
restore, and the one-line errors of bad coupling settings."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from cosim import algorithms, scenario, timeseries
from cosim.cli import main
from cosim.participant import Port
from cosim.tools import monolithic
from master_node import harness

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SHORT = ROOT / "scenarios" / "short.toml"
LIGHT = ROOT / "scenarios" / "light_spindle.toml"
TIGHT = ["cosim.rel_tol=1e-13", "cosim.abs_tol_force_N=1e-9", "cosim.abs_tol_position_m=1e-15",
         "cosim.abs_tol_velocity_m_s=1e-12"]


@pytest.fixture(scope="module")
def short_mono(tmp_path_factory: pytest.TempPathFactory) -> np.ndarray:
    out = tmp_path_factory.mktemp("mono")
    monolithic.run(scenario.load(SHORT), out)
    return np.array(timeseries.read(out))


def test_converged_iterative_equals_monolithic_over_the_paper_run(tmp_path: Path) -> None:
    """Iterative scheme, h = micro step, tight tolerances: the paper run through its entry into the
    block (0.51 s) and 1.5 s of the cut within 1e-9 m of the monolithic reference on every dof (both
    solve the same discrete coupled step). 2 s of the 5: the default suite's time budget."""
    sc = scenario.load(PAPER, ["cosim.scheme=iterative", "cosim.macro_step_s=1e-5", "scenario.duration_s=2", *TIGHT])
    monolithic.run(sc, tmp_path / "mono")
    result = harness.run(sc, tmp_path / "cosim")
    mono = timeseries.read(tmp_path / "mono")
    cs = timeseries.read(tmp_path / "cosim")
    assert len(cs) == len(mono) == 200001
    worst = max(float(np.abs(cs[q] - mono[q]).max()) for q in timeseries.DOFS)
    assert worst <= 1e-9, f"largest dof difference {worst:.3e} m"
    assert result.not_converged == 0
    # the paper scenario is weakly coupled: two or three iterations per step
    assert 1.5 <= result.mean_iterations <= 3.5
    assert abs(result.energy_residual_J) < 1e-9


CASES = [("jacobi", 0, 1.0), ("jacobi", 1, 2.0), ("jacobi", 2, 3.0), ("gauss-seidel", 0, 1.0),
         ("gauss-seidel", 1, 2.0), ("iterative", 0, 2.0)]


@pytest.mark.parametrize(("scheme", "order", "slope"), CASES, ids=[f"{s}-p{p}" for s, p, _ in CASES])
def test_error_falls_with_h_at_the_order_of_the_extrapolation(scheme: str, order: int, slope: float,
                                                             short_mono: np.ndarray, tmp_path: Path) -> None:
    """RMSE of robot and workpiece x/y against h = 2e-5, 4e-5, 8e-5 s. Measured slopes (q1, q2, q7, q8;
    short scenario): jacobi p0 1.0, p1 2.0, p2 3.0 (workpiece); gauss-seidel p0 1.0, p1 1.8-2.1;
    iterative 2.1 (the second participant, and every iteration, sees linear interpolation: second
    order). Above 1e-4 s the tooth-passing content of the force (375 Hz) leaves the asymptotic
    range for p = 2."""
    hs = [2e-5, 4e-5, 8e-5]
    errors = []
    for h in hs:
        sc = scenario.load(SHORT, [f"cosim.scheme={scheme}", f"cosim.extrapolation={order}", f"cosim.macro_step_s={h}"])
        harness.run(sc, tmp_path / f"h{h:g}")
        cs = timeseries.read(tmp_path / f"h{h:g}")
        ref = short_mono[:: sc.micro_per_macro][: len(cs)]
        errors.append([np.sqrt(np.mean((cs[q] - ref[q]) ** 2)) for q in ("q1_m", "q2_m", "q7_m", "q8_m")])
    e = np.array(errors)
    fitted = [np.polyfit(np.log(hs), np.log(e[:, i]), 1)[0] for i in range(e.shape[1])]
    # workpiece dofs at the predicted order; the heavy robot, which integrates its input twice,
    # at least at that order (it runs ahead of it at small h: 3.5-4.4 for p = 2)
    assert all(f > slope - 0.35 for f in fitted), f"fitted slopes q1 q2 q7 q8 {np.round(fitted, 2)}"
    assert all(abs(f - slope) < 0.35 for f in fitted[2:]), f"fitted slopes q1 q2 q7 q8 {np.round(fitted, 2)}"


def test_accelerators_on_the_strongly_coupled_scenario(tmp_path: Path) -> None:
    means = {}
    for acc in ("none", "constant", "aitken", "iqn-ils"):
        sc = scenario.load(LIGHT, [f"cosim.acceleration={acc}"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", algorithms.ConvergenceWarning)
            result = harness.run(sc, tmp_path / acc)
        assert result.not_converged == 0, acc
        means[acc] = result.mean_iterations
    # plain fixed point is slow here (measured 9.1 per step, 2.4 on the paper scenario); the
    # accelerators rank as expected (measured: constant 16.9, aitken 5.7, iqn-ils 5.2)
    assert means["none"] > 6
    assert means["aitken"] < means["constant"]
    assert means["iqn-ils"] <= means["aitken"]
    # every variant converged to the same, bounded solution
    ref = timeseries.read(tmp_path / "none")
    monolithic.run(scenario.load(LIGHT), tmp_path / "mono")
    mono = timeseries.read(tmp_path / "mono")
    assert np.abs(ref["q1_m"]).max() < 2 * np.abs(mono["q1_m"]).max()
    for acc in ("constant", "aitken", "iqn-ils"):
        other = timeseries.read(tmp_path / acc)
        assert max(np.abs(other[q] - ref[q]).max() for q in timeseries.DOFS) < 1e-9


def test_parallel_iterative_converges_to_the_monolithic_step(tmp_path: Path) -> None:
    """Parallel-implicit (both step at once, fixed point on the stacked coupling vector), h = micro
    step, tight tolerances: the short run within 1e-12 m of the monolithic reference (measured
    1.3e-16 m, 3.75 iterations per step against 2.46 for the serial scheme: a parallel fixed point
    contracts by the product of both couplings per two iterations)."""
    sc = scenario.load(SHORT, ["cosim.scheme=parallel-iterative", "cosim.macro_step_s=1e-5", *TIGHT])
    monolithic.run(sc, tmp_path / "mono")
    result = harness.run(sc, tmp_path / "cosim")
    mono, cs = timeseries.read(tmp_path / "mono"), timeseries.read(tmp_path / "cosim")
    worst = max(float(np.abs(cs[q] - mono[q]).max()) for q in timeseries.DOFS)
    assert worst <= 1e-12, f"largest dof difference {worst:.3e} m"
    assert result.not_converged == 0 and 2.5 <= result.mean_iterations <= 5


def test_iqn_ils_on_the_stacked_vector_of_the_parallel_scheme(tmp_path: Path) -> None:
    """On the strongly coupled scenario the parallel fixed point needs ~2x the serial iterations
    (measured 17.8 against 9.1); IQN-ILS on both signals at once brings it to 7.7 (preCICE's
    recommendation for parallel coupling), to the serial scheme's solution within 1e-9 m."""
    means = {}
    for acc in ("none", "iqn-ils"):
        sc = scenario.load(LIGHT, ["cosim.scheme=parallel-iterative", f"cosim.acceleration={acc}"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", algorithms.ConvergenceWarning)
            result = harness.run(sc, tmp_path / acc)
        assert result.not_converged == 0, acc
        means[acc] = result.mean_iterations
    assert means["iqn-ils"] < 0.6 * means["none"], means
    harness.run(scenario.load(LIGHT), tmp_path / "serial")
    serial, parallel = timeseries.read(tmp_path / "serial"), timeseries.read(tmp_path / "iqn-ils")
    assert max(np.abs(parallel[q] - serial[q]).max() for q in timeseries.DOFS) < 1e-9


def test_restore_then_repeat_is_bit_identical() -> None:
    sc = scenario.load(SHORT, ["cosim.macro_step_s=1e-4"])
    robot = harness.load_participant("robot", sc)
    wp = harness.load_participant("workpiece", sc)
    master = algorithms.make([robot, wp], algorithms.CouplingConfig.from_scenario(sc))
    master.initialize()
    for _ in range(1400):  # into the cut (entry near 0.13 s)
        master.advance()
    assert np.abs(master.latest(wp)).max() > 1.0
    rng = np.random.default_rng(1)
    c_r = algorithms.extrapolation_coeffs(master.history["workpiece"], 2) + rng.normal(0, 1, (3, 3))
    c_w = algorithms.extrapolation_coeffs(master.history["robot"], 1)
    for p in (robot, wp):
        p.save()
    first = (robot.step(master.step, 10, c_r), wp.step(master.step, 10, c_w), wp.state.copy(), robot.state.copy())
    for _ in range(3):
        for p in (robot, wp):
            p.restore()
        again = (robot.step(master.step, 10, c_r), wp.step(master.step, 10, c_w), wp.state.copy(), robot.state.copy())
        for a, b in zip(first, again, strict=True):
            assert np.array_equal(a, b)


def test_port_mismatch_is_refused() -> None:
    sc = scenario.load(SHORT)
    robot = harness.load_participant("robot", sc)
    wp = harness.load_participant("workpiece", sc)
    cfg = algorithms.CouplingConfig.from_scenario(sc)
    wp.inputs = (Port("position", "mm", 3), wp.inputs[1])
    with pytest.raises(algorithms.CouplingError, match=r"robot.position -> workpiece.position: robot.position is "
                                                       r"3 x m, workpiece.position expects 3 x mm"):
        algorithms.make([robot, wp], cfg)
    wp.inputs = (Port("place", "m", 3), wp.inputs[1])
    with pytest.raises(algorithms.CouplingError, match=r"workpiece.place: no other participant has an output of that "
                                                       r"name; declare the participants' \[\[connections\]\]"):
        algorithms.make([robot, wp], cfg)


@pytest.mark.parametrize(("args", "needle"), [
    (["--h", "1.5e-5"], "cosim.macro_step_s = 1.5e-05"),
    (["--scheme", "leapfrog"], "cosim.scheme = 'leapfrog'"),
    (["--extrapolation", "3"], "cosim.extrapolation = 3"),
    (["--acceleration", "magic"], "cosim.acceleration = 'magic'"),
    (["--set", "cosim.rel_tol=0"], "cosim.rel_tol = 0"),
    (["--set", "cosim.abs_tol_force_N=-1e-6"], "cosim.abs_tol_force_N = -1e-06"),
    (["--set", "cosim.max_iterations=0"], "cosim.max_iterations = 0"),
    (["--set", "cosim.relaxation=1.5"], "cosim.relaxation = 1.5"),
])
def test_bad_coupling_settings_exit_2_with_one_line(args: list[str], needle: str, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["run", str(SHORT), "--out", str(tmp_path / "out"), *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and needle in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_run_and_compare_commands(tmp_path: Path) -> None:
    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=300)

    mono, run = tmp_path / "mono", tmp_path / "run"
    assert cli("mono", str(SHORT), "--out", str(mono), "--quiet").returncode == 0
    proc = cli("run", str(SHORT), "--out", str(run), "--scheme", "jacobi", "--h", "1e-4", "--quiet")
    assert proc.returncode == 0, proc.stderr
    its = np.load(run / "iterations.npy")
    assert len(its) == 4500 and np.all(its["iterations"] == 1)
    assert "residual_robot_position" in its.dtype.names and "work_robot_J" in its.dtype.names
    proc = cli("compare", str(run), str(mono))
    assert proc.returncode == 0, proc.stderr
    assert "| q7 |" in proc.stdout and "mean total error, signed (eq. 2)" in proc.stdout
    result = json.loads((run / "compare.json").read_text())
    assert result["n_inc"] == 4500
    assert result["energy_residual_J"] != 0.0  # Jacobi does not conserve interface energy
    # refusals: a different scenario, a grid that does not fit
    other = tmp_path / "other"
    assert cli("mono", str(SHORT), "--out", str(other), "--quiet", "--set", "robot.mass_kg=900").returncode == 0
    proc = cli("compare", str(run), str(other))
    assert proc.returncode == 2 and "robot.mass_kg" in proc.stderr and proc.stderr.count("\n") == 1
    odd = tmp_path / "odd"
    assert cli("run", str(SHORT), "--out", str(odd), "--h", "3e-5", "--scheme", "jacobi", "--quiet").returncode == 0
    proc = cli("compare", str(run), str(odd))
    assert proc.returncode == 2 and "time grids do not match" in proc.stderr
