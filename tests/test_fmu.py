"""FMU participants (cosim.fmu) with real FMUs: our robot model packaged by pythonfmu
(tests/fmu_robot.py), built once per session (0.2 s each), run under fmpy in the robot's place, in
process and as its own OS process over Zenoh."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from fmu_robot import UNITS, build  # noqa: E402
from test_distributed import Procs, wait_all  # noqa: E402

from cosim import scenario  # noqa: E402
from cosim.fmu import FmuError, FmuParticipant  # noqa: E402
from cosim.transport import free_port  # noqa: E402
from master_node import harness  # noqa: E402
from robot_node.participant import RobotParticipant  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PY = sys.executable
# 0.2 s of the short scenario at h = 1e-4 s: the ramp and the entry into the cut near 0.10 s
RUN = ("scenario.duration_s=0.2", "cosim.macro_step_s=1e-4")


@pytest.fixture(scope="session")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("fmus")
    return {"robot": build(base / "state", "--handle-state"),  # canGetAndSetFMUstate
            "stateless": build(base / "stateless"),  # pythonfmu's default: no state get/set
            "mm": build(base / "mm", "--handle-state", units=dict(UNITS, position="mm"))}


def _run(tmp: Path, name: str, *sets: str, robot: object = None) -> tuple[np.ndarray, np.ndarray]:
    sc = scenario.load(SHORT, [*RUN, *sets])
    out = tmp / name
    harness.run(sc, out, participants=None if robot is None else (robot, harness.load_participant("workpiece", sc)))
    return np.load(out / "timeseries.npy"), np.load(out / "iterations.npy")


def _same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> None:
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape
        for name in x.dtype.names or ():
            assert np.array_equal(x[name], y[name]), name


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PY, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=180)


def test_held_inputs_give_the_native_robot_bit_for_bit(fmus: dict[str, Path], tmp_path: Path) -> None:
    """With the force held over each step (extrapolation order 0, the robot stepping on
    extrapolated inputs: jacobi, gauss-seidel robot first) the FMU integrates exactly what the
    native robot does: the same kernel and the same inputs, so the same bits, interface work
    included. (An iterative scheme hands the robot the workpiece's outputs interpolated over the
    step, a linear force: next test.)"""
    for scheme in ("jacobi", "gauss-seidel"):
        sets = (f"cosim.scheme={scheme}", "cosim.extrapolation=0")
        native = _run(tmp_path, f"native-{scheme}", *sets)
        fmu = _run(tmp_path, f"fmu-{scheme}", *sets, f"robot.fmu={fmus['robot']}")
        _same(native, fmu)
        assert np.abs(native[0]["fcut_y_N"]).max() > 50.0  # the run reaches the cut


def test_restore_through_fmu_states_repeats_a_step_bit_for_bit(fmus: dict[str, Path]) -> None:
    """save (getFMUstate), a first attempt, restore (setFMUstate), the attempt again: the FMU
    and the native robot agree bit for bit after each of several restores of one save."""
    sc = scenario.load(SHORT, [*RUN, "cosim.scheme=iterative"])
    native, fmu = RobotParticipant.from_scenario(sc), FmuParticipant(fmus["robot"], sc, RobotParticipant)
    try:
        assert np.array_equal(native.initial_outputs(None), fmu.initial_outputs(None))
        rng = np.random.default_rng(1)
        for k in range(50):
            held = rng.normal(size=(1, 3)) * 200.0
            native.save()
            fmu.save()
            for attempt in range(3):
                native.restore()
                fmu.restore()
                y = native.step(10 * k, 10, held + attempt), fmu.step(10 * k, 10, held + attempt)
                assert np.array_equal(*y) and native.interface_work() == fmu.interface_work()
    finally:
        fmu.close()


def test_an_fmi3_fmu_is_the_same_participant_as_its_fmi2_twin(fmus: dict[str, Path], tmp_path: Path) -> None:
    """The same model built as FMI 3.0 (pythonfmu3; fmpy's FMU3Slave: getFloat64, fmi3DoStep,
    fmi3GetFMUState) and as FMI 2.0: the same bits through the iterative scheme (states saved and
    set again every step) and jacobi."""
    pytest.importorskip("pythonfmu3")
    fmi3 = build(tmp_path / "fmi3", "--handle-state", fmi=3)
    assert b'fmiVersion="3.0"' in zipfile.ZipFile(fmi3).read("modelDescription.xml")
    for scheme in ("iterative", "jacobi"):
        two = _run(tmp_path, f"fmi2-{scheme}", f"cosim.scheme={scheme}", f"robot.fmu={fmus['robot']}")
        three = _run(tmp_path, f"fmi3-{scheme}", f"cosim.scheme={scheme}", f"robot.fmu={fmi3}")
        _same(two, three)
        assert np.abs(three[0]["fcut_y_N"]).max() > 50.0  # into the cut
        if scheme == "iterative":
            assert three[1]["iterations"].max() >= 2  # states set again


def test_fmu_robot_agrees_with_the_native_one_within_its_input_hold_error(fmus: dict[str, Path],
                                                                         tmp_path: Path) -> None:
    """Extrapolated (order 1) inputs: the native robot integrates a force linear over the step,
    the FMU holds the step's mean (cosim.fmu). The force error within a step is c1 (s - 1/2),
    zero mean; on the robot mass m it shifts the position by -c1 h^2 / (12 m) per step without
    accumulating: |dx| <~ max|dF| h^2 / (12 m) with dF the force's change over one step. The
    difference is measured against that bound, and against an FMU with a 1 % stiffer y axis (a
    wrong model must differ far more than the bound)."""
    dx = {}
    for h in (1e-4, 2e-4):
        sets = ("cosim.scheme=gauss-seidel", "cosim.extrapolation=1", f"cosim.macro_step_s={h}")
        native = _run(tmp_path, f"native-{h}", *sets)
        fmu = _run(tmp_path, f"fmu-{h}", *sets, f"robot.fmu={fmus['robot']}")
        sc = scenario.load(SHORT, [*RUN, *sets])
        m = sc["robot"]["mass_kg"] + 0.5 * sc["tool"]["mass_kg"]
        force = np.stack([native[0][f"f_{a}_N"] for a in "xyz"], axis=1)
        bound = np.abs(np.diff(force, axis=0)).max() * h**2 / (12 * m)
        dx[h] = max(np.abs(fmu[0][q] - native[0][q]).max() for q in ("q1_m", "q2_m", "q3_m"))
        # measured: 3.2e-10 m against a bound of 2.3e-10 m at h = 1e-4 s (the workpiece's
        # reaction to the changed force adds to the robot's own error)
        assert 0 < dx[h] < 3 * bound, (h, dx[h], bound)
    assert 3.5 < dx[2e-4] / dx[1e-4] < 4.5, dx  # second order in h, as derived (measured 4.03)
    sets = ("cosim.scheme=gauss-seidel", "cosim.extrapolation=1")
    native = _run(tmp_path, "native", *sets)
    wrong = scenario.load(SHORT, [*RUN, *sets, "robot.stiffness_N_mm=[301.0, 1951.32, 1652.0]"])
    bad = _run(tmp_path, "wrong", *sets, robot=FmuParticipant(fmus["robot"], wrong, RobotParticipant))
    dx_wrong = np.abs(bad[0]["q2_m"] - native[0]["q2_m"]).max()
    assert dx_wrong > 100 * dx[1e-4], (dx_wrong, dx)  # measured: 1.9e-7 m, 580 times the hold's


def test_fmu_robot_as_its_own_process_is_bit_identical_to_in_process(fmus: dict[str, Path], tmp_path: Path) -> None:
    """cosim launch with [robot] fmu: the robot node builds the FMU from the master's scenario
    (master, robot, workpiece: three processes over Zenoh on loopback)."""
    sets = (*RUN, "cosim.scheme=iterative", f"robot.fmu={fmus['robot']}")
    out = tmp_path / "launch"
    proc = _cli("launch", str(SHORT), "--out", str(out), "--quiet", "--no-record",
                *(x for kv in sets for x in ("--set", kv)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    inproc = _run(tmp_path, "inproc", "cosim.scheme=iterative", f"robot.fmu={fmus['robot']}")
    _same((np.load(out / "timeseries.npy"), np.load(out / "iterations.npy")), inproc)
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"


def test_cosim_fmu_serves_the_fmu_as_a_participant_process(fmus: dict[str, Path], tmp_path: Path) -> None:
    """master, ``cosim fmu FILE --run R`` and the workpiece node, started by hand and wired as
    launch wires them: the FMU file on the command line, the scenario (no fmu key) from the master."""
    procs = Procs(tmp_path)
    sets = [x for kv in (*RUN, "cosim.scheme=parallel-iterative", "cosim.acceleration=iqn-ils")
            for x in ("--set", kv)]
    master, own = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    try:
        ps = {"master": procs.start("master", "-m", "master_node", str(SHORT), "--out", str(out), "--run", "fmu-r",
                                    "--listen", master, "--quiet", *sets),
              "robot": procs.start("robot", "-m", "cosim.cli", "fmu", str(fmus["robot"]), "--run", "fmu-r",
                                   "--connect", master, "--listen", own),
              "workpiece": procs.start("workpiece", "-m", "workpiece_node", "--run", "fmu-r", "--connect", master,
                                       "--connect", own)}
        codes = wait_all(ps, 180)
        assert codes == {"master": 0, "robot": 0, "workpiece": 0}, procs.log("master")[-2000:] + procs.log("robot")
    finally:
        procs.cleanup()
    sc = scenario.load(SHORT, [*RUN, "cosim.scheme=parallel-iterative", "cosim.acceleration=iqn-ils"])
    inproc = _run(tmp_path, "inproc", "cosim.scheme=parallel-iterative", "cosim.acceleration=iqn-ils",
                  robot=FmuParticipant(fmus["robot"], sc, RobotParticipant))
    _same((np.load(out / "timeseries.npy"), np.load(out / "iterations.npy")), inproc)


def test_bad_fmus_are_one_line_and_exit_2(fmus: dict[str, Path], tmp_path: Path) -> None:
    text = tmp_path / "robot.fmu"
    text.write_text("not an fmu")
    empty = tmp_path / "empty.fmu"
    with zipfile.ZipFile(empty, "w") as z:
        z.writestr("readme.txt", "no model description")
    with zipfile.ZipFile(fmus["robot"]) as z:
        members = {name: z.read(name) for name in z.namelist()}
    xml = members["modelDescription.xml"]
    variants = {  # our FMU with its co-simulation element made model exchange: valid, and invalid
        "exchange": re.sub(rb"<CoSimulation [^>]*/>", b'<ModelExchange modelIdentifier="CosimRobot"/>', xml),
        "broken": xml.replace(b"<CoSimulation ", b"<ModelExchange "),  # co-simulation attributes left on it
    }
    for variant, description in variants.items():
        with zipfile.ZipFile(tmp_path / f"{variant}.fmu", "w") as z:
            for name, data in members.items():
                z.writestr(name, description if name == "modelDescription.xml" else data)
    exchange, broken = tmp_path / "exchange.fmu", tmp_path / "broken.fmu"
    cases = {
        str(text): "not an FMU (not a zip archive)",
        str(broken): "not an FMU (Failed to validate modelDescription.xml: ERROR (line 3",
        str(exchange): "no co-simulation interface (a model-exchange FMU)",
        str(empty): "not an FMU",
        str(fmus["mm"]): "output port position[1..3] in mm: the robot role expects position[1..3] in m",
        str(tmp_path / "missing.fmu"): "robot.fmu = ",
    }
    for path, expected in cases.items():
        proc = _cli("run", str(SHORT), "--out", str(tmp_path / "out"), "--quiet", "--set", f"robot.fmu={path}")
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()
    # the FMU's own process: the same line before it joins any run
    proc = _cli("fmu", str(fmus["mm"]), "--run", "r")
    assert proc.returncode == 2 and "position[1..3] in mm" in proc.stderr and len(proc.stderr.splitlines()) == 1


def test_an_iterative_scheme_is_refused_for_an_fmu_without_states(fmus: dict[str, Path], tmp_path: Path) -> None:
    """pythonfmu 0.7.0 declares canGetAndSetFMUstate only when built with --handle-state."""
    proc = _cli("run", str(SHORT), "--out", str(tmp_path / "out"), "--quiet", "--set", f"robot.fmu={fmus['stateless']}",
                "--scheme", "iterative")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"error: robot.fmu: {fmus['stateless']}: the iterative scheme restores states, and this FMU cannot "
        f"(canGetAndSetFMUstate is false): use jacobi or gauss-seidel"]
    with pytest.raises(FmuError, match="parallel-iterative scheme restores states"):
        FmuParticipant(fmus["stateless"], scenario.load(SHORT, ["cosim.scheme=parallel-iterative"]), RobotParticipant)
    # the non-iterative schemes run it (a node's warm-up restore to t = 0 re-instantiates it)
    p = FmuParticipant(fmus["stateless"], scenario.load(SHORT, ["cosim.scheme=jacobi"]), RobotParticipant)
    try:
        y0 = p.initial_outputs(None)
        p.save()
        p.step(0, 10, np.full((1, 3), 100.0))
        p.restore()
        assert np.array_equal(p.initial_outputs(None), y0)
        p.step(0, 10, np.full((1, 3), 100.0))
        p.save()
        with pytest.raises(RuntimeError, match="cannot restore the state of step 10"):
            p.restore()
    finally:
        p.close()
