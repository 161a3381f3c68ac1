"""The compliant fixture (fixture_node) and the workpiece mounted on it, against what follows from
the equations, not from the code:

- the fixture alone under a step force: the closed-form damped oscillator, the static deflection
  F / k, Newmark's second order in the micro step;
- the workpiece on the fixture in a steady cut, coupled to it by the loop below (iterated to
  convergence at every micro step: the coupled discrete equations): as the fixture grows stiffer
  it gives back the ground mount, the difference falling as 1 / k_f; with the fixture held at
  rest the mounted equations are the ground's to the bit;
- series springs: the mean (static) response to the mean cutting force is that of 1/k_w + 1/k_f.

The robot's spindle point is prescribed (x = X0 + v t at the feed speed, y = z = 0): the workpiece
participant needs no robot process for any of this.
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim import scenario, timeseries
from cosim.cli import main
from cosim.participant import port_size
from cosim.tools import monolithic
from fixture_node.model import FixtureParams
from fixture_node.participant import FixtureParticipant
from master_node import harness
from robot_node.participant import RobotParticipant
from workpiece_node.model import S_XT, S_XW
from workpiece_node.participant import WorkpieceParticipant

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
X0 = 0.02  # [m] the tool axis 20 mm into the 185 mm block: in the cut from t = 0
K_W = np.array([5658.0, 5658.0, 37259.0])  # [N/mm] the workpiece's mount (paper.toml)
TOL_N = 1e-9  # convergence of the mount force in the coupled loop
MAX_IT = 30


def _mounted(*sets: str) -> scenario.Scenario:
    return scenario.load(PAPER, ["workpiece.mount=fixture", *sets])


def _vec(values: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


# --- the fixture alone ---------------------------------------------------------------------------


def _step_response(t: float, f: np.ndarray, m: float, k: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """x(t) of m x'' + 2 zeta sqrt(k m) x' + k x = f for t > 0, from rest at 0 (underdamped)."""
    wn = np.sqrt(k / m)
    wd = wn * np.sqrt(1.0 - zeta**2)
    decay = np.exp(-zeta * wn * t)
    return f / k * (1.0 - decay * (np.cos(wd * t) + zeta / np.sqrt(1.0 - zeta**2) * np.sin(wd * t)))


FIXTURE = ["fixture.mass_kg=100.0", "fixture.stiffness_N_mm=[30000.0, 60000.0, 150000.0]",
           "fixture.damping_ratio=[0.05, 0.1, 0.02]"]
F_STEP = np.array([120.0, -250.0, 400.0])  # [N]


def _fixture_run(dt: float, duration: float, samples: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The fixture under F_STEP from t = 0: positions at ``samples`` equal intervals, the final
    state and the interface work summed over the steps."""
    sc = _mounted(*FIXTURE)
    fx = FixtureParticipant(FixtureParams.from_scenario(sc), dt)
    assert np.array_equal(fx.initial_outputs(None), np.zeros(6))
    per = round(duration / dt / samples)
    assert abs(per * samples * dt - duration) < 1e-9 * duration
    coeffs = F_STEP[None, :]  # held over every step
    xs = []
    work = 0.0
    for i in range(samples):
        out = fx.step(i * per, per, coeffs)
        work += fx.interface_work()
        xs.append(out[:3])
    return np.array(xs), out, work


def test_fixture_step_response_is_the_damped_oscillator_at_second_order() -> None:
    """Errors against the closed form over 50 ms (4.4 to 9.7 periods, each axis its own k and
    zeta) fall by 4 when the micro step halves: Newmark average acceleration's order 2."""
    m, k, zeta = 100.0, np.array([30000.0, 60000.0, 150000.0]) * 1e3, np.array([0.05, 0.1, 0.02])
    duration, samples = 0.05, 50
    t = np.arange(1, samples + 1) * duration / samples
    exact = np.array([_step_response(ti, F_STEP, m, k, zeta) for ti in t])
    errors = []
    for dt in (4e-5, 2e-5, 1e-5, 5e-6):
        xs, _, _ = _fixture_run(dt, duration, samples)
        errors.append(np.abs(xs - exact).max(axis=0) / np.abs(F_STEP / k))
    errors_a = np.array(errors)
    assert np.all(errors_a[0] < 2e-2), errors_a  # the right response, not merely a convergent one
    ratios = errors_a[:-1] / errors_a[1:]
    print("error ratios per halved step (x, y, z)", ratios)
    assert np.all((ratios > 3.95) & (ratios < 4.05)), ratios


def test_fixture_settles_on_the_static_deflection_and_its_work_is_f_dx() -> None:
    """After 2 s (at least 30 decay times e^(-zeta wn t)) the fixture rests at F / k; the work the
    held force did on it, summed from the participant's trapezoid, is F . x (exact for Newmark:
    dt (v0 + v1) / 2 is x1 - x0)."""
    k = np.array([30000.0, 60000.0, 150000.0]) * 1e3
    _, state, work = _fixture_run(1e-4, 2.0, 4)
    np.testing.assert_allclose(state[:3], F_STEP / k, rtol=1e-12, atol=0)
    assert np.all(np.abs(state[3:]) < 1e-12 * np.sqrt(k / 100.0) * np.abs(F_STEP / k))  # at rest: wn F / k the scale
    assert work == pytest.approx(float(F_STEP @ state[:3]), rel=1e-12)


def test_fixture_restore_then_repeat_is_bit_identical() -> None:
    fx = FixtureParticipant.from_scenario(_mounted(*FIXTURE))
    fx.initial_outputs(None)
    ramp = np.array([[0.0, 0.0, 0.0], [50.0, -20.0, 10.0]])
    fx.step(0, 10, ramp)
    fx.save()
    first = fx.step(10, 10, ramp + 1.0)
    fx.restore()
    other = fx.step(10, 10, ramp * 3.0)
    fx.restore()
    again = fx.step(10, 10, ramp + 1.0)
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    assert fx.step_index == 20
    with pytest.raises(RuntimeError, match="asked for micro step 10, state is at 20"):
        fx.step(10, 10, ramp)


# --- the workpiece on the fixture ----------------------------------------------------------------


class SteadyCut:
    """The workpiece participant in a steady cut from t = 0: the spindle point prescribed on
    x = X0 + v t at the feed speed, the chip history as if it had cut so before t = 0."""

    def __init__(self, sc: scenario.Scenario) -> None:
        self.wp = WorkpieceParticipant.from_scenario(sc)
        self.v = sc.feed_speed
        self.dt = sc.micro_step
        self.coeffs = np.zeros((2, port_size(self.wp.inputs)))  # linear in s over one micro step
        u0 = np.zeros(port_size(self.wp.inputs))
        u0[0], u0[3] = X0, self.v
        self.wp.initial_outputs(u0)
        self.wp.cutter.prefill(0, X0, 0.0, self.v)
        self.row = np.zeros(len(self.wp.columns))

    def robot(self, i: int) -> np.ndarray:
        c = self.coeffs
        c[0, 0] = X0 + self.v * i * self.dt
        c[1, 0] = self.v * self.dt
        c[0, 3] = self.v
        return c

    def observed(self) -> np.ndarray:
        self.wp.observe(self.row)
        return self.row.copy()  # q7..q9, tip, fcut, f, angle, torque


def _on_ground(sc: scenario.Scenario, n: int) -> np.ndarray:
    cut = SteadyCut(sc)
    rows = []
    for i in range(n):
        cut.wp.step(i, 1, cut.robot(i))
        rows.append(cut.observed())
    return np.array(rows)


def _on_fixture(sc: scenario.Scenario, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The workpiece and the fixture coupled at every micro step, iterated until the mount force
    changes by at most TOL_N: the workpiece's observed rows, the fixture's positions, and the most
    iterations a step took."""
    cut = SteadyCut(sc)
    fx = FixtureParticipant.from_scenario(sc)
    y_f = fx.initial_outputs(None)
    fm0 = np.zeros(3)  # the mount force at t = 0: the workpiece rests on the relaxed mount
    rows, fixture, worst = [], [], 0
    for i in range(n):
        c = cut.robot(i)
        fx.save()
        cut.wp.save()
        fm1 = fm0.copy()
        iterations = 0
        while True:
            iterations += 1
            y1 = fx.step(i, 1, np.vstack((fm0, fm1 - fm0)))
            c[0, 6:12] = y_f
            c[1, 6:12] = y1 - y_f
            new = cut.wp.step(i, 1, c)[3:6]
            if np.abs(new - fm1).max() <= TOL_N:
                break
            assert iterations < MAX_IT, f"step {i}: the mount force did not converge in {MAX_IT} iterations"
            fm1 = new
            fx.restore()
            cut.wp.restore()
        worst = max(worst, iterations)
        fm0, y_f = new, y1
        rows.append(cut.observed())
        fixture.append(y1[:3])
    return np.array(rows), np.array(fixture), worst


def test_mounted_on_a_fixture_at_rest_is_the_ground_mount_to_the_bit() -> None:
    """x_f = v_f = 0 held: k (0 - x) + d (0 - v) - Fc is -k x - d v - Fc in IEEE arithmetic."""
    n = 600
    ground = _on_ground(scenario.load(PAPER), n)
    cut = SteadyCut(_mounted())
    rows = []
    for i in range(n):
        out = cut.wp.step(i, 1, cut.robot(i))
        rows.append(cut.observed())
    assert np.array_equal(np.array(rows), ground)
    assert np.abs(ground[:, 6]).max() > 10.0  # in the cut
    assert np.array_equal(out[3:], cut.wp.mount_force)


N_LIMIT = 2000  # 20 ms: 7.5 tooth passes and the entry transient of the workpiece's 120 Hz mode


def test_a_stiff_fixture_gives_back_the_ground_mount_as_one_over_k() -> None:
    """k_f = 10, 100, 1000 times k_w (a light 1 kg fixture, so that even the softest one's modes,
    1.2 kHz in x, y, lie above the cut's main harmonics): the workpiece's displacement differs
    from the ground mount's by a part that falls tenfold with each tenfold stiffness, its first
    term being the fixture's own deflection (k_w / k_f of the workpiece's)."""
    ground = _on_ground(scenario.load(PAPER), N_LIMIT)
    peak = np.abs(ground[:, 0:2]).max()
    errors = []
    for factor in (10.0, 100.0, 1000.0):
        sc = _mounted("fixture.mass_kg=1.0", f"fixture.stiffness_N_mm={_vec(factor * K_W)}")
        rows, _, worst = _on_fixture(sc, N_LIMIT)
        assert worst <= 6
        errors.append(np.abs(rows[:, 0:2] - ground[:, 0:2]).max() / peak)
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    print("relative errors", errors, "ratios", ratios)
    assert errors[0] < 0.3
    assert np.all((ratios > 8.0) & (ratios < 12.5)), (errors, ratios)


def test_the_mean_response_is_that_of_the_springs_in_series() -> None:
    """A periodic steady cut (a whole number of samples per revolution, the transients damped
    out): the mean of each Newmark recursion over a period has zero acceleration and velocity, so
    k_f mean(x_f) = mean(F_m) = k_w mean(x_w - x_f) = -mean(Fc): the workpiece's mean displacement
    is -mean(Fc) (1/k_w + 1/k_f), the fixture's -mean(Fc) / k_f (the static answer of two
    springs in series under the mean force)."""
    per_rev = 533
    k_f = np.array([30000.0, 30000.0, 150000.0])
    sc = _mounted(f"scenario.micro_steps_per_revolution={per_rev}",
                  f"cosim.macro_step_s={60.0 / (11250.0 * per_rev)!r}",
                  "workpiece.damping_ratio=[0.5, 0.5, 0.5]", "fixture.damping_ratio=[0.5, 0.5, 0.5]",
                  f"fixture.stiffness_N_mm={_vec(k_f)}")
    settle, revs = 10000, 4  # 0.1 s: what is left of the transients is below 2e-6 of the means
    rows, fixture, _ = _on_fixture(sc, settle + revs * per_rev)
    window = slice(settle, settle + revs * per_rev)
    mean_fc = rows[window, 6:9].mean(axis=0)
    assert np.all(np.abs(mean_fc) > 5.0), mean_fc  # a cut with a mean force on every axis
    compliance = 1.0 / (K_W * 1e3) + 1.0 / (k_f * 1e3)
    print("relative errors of the means: workpiece", rows[window, 0:3].mean(axis=0) / (-mean_fc * compliance) - 1,
          "fixture", fixture[window].mean(axis=0) / (-mean_fc / (k_f * 1e3)) - 1)
    np.testing.assert_allclose(rows[window, 0:3].mean(axis=0), -mean_fc * compliance, rtol=1e-5)
    np.testing.assert_allclose(fixture[window].mean(axis=0), -mean_fc / (k_f * 1e3), rtol=1e-5)
    # the steady state is periodic: the last revolution's means are the window's
    last = slice(settle + (revs - 1) * per_rev, settle + revs * per_rev)
    np.testing.assert_allclose(rows[last, 0:3].mean(axis=0), rows[window, 0:3].mean(axis=0), rtol=1e-5)


def test_mounted_ports_and_the_scenario_defaults() -> None:
    sc = scenario.load(PAPER)
    assert sc["workpiece"]["mount"] == "ground"
    assert sc["fixture"] == {"mass_kg": 100.0, "stiffness_N_mm": [30000.0, 30000.0, 150000.0],
                             "damping_ratio": [0.05, 0.05, 0.05]}
    ground = WorkpieceParticipant.from_scenario(sc)
    assert [(p.name, p.unit, p.size) for p in ground.inputs] == [("position", "m", 3), ("velocity", "m/s", 3)]
    assert [(p.name, p.unit, p.size) for p in ground.outputs] == [("force", "N", 3)]
    mounted = WorkpieceParticipant.from_scenario(_mounted())
    assert [(p.name, p.unit, p.size) for p in mounted.inputs] == [
        ("position", "m", 3), ("velocity", "m/s", 3), ("mount_position", "m", 3), ("mount_velocity", "m/s", 3)]
    assert [(p.name, p.unit, p.size) for p in mounted.outputs] == [("force", "N", 3), ("mount_force", "N", 3)]
    assert WorkpieceParticipant.inputs == ground.inputs  # the class keeps the ground mount's ports
    # what a master expects of each before the model exists (Participant.ports_for)
    assert WorkpieceParticipant.ports_for(sc) == (ground.inputs, ground.outputs)
    assert WorkpieceParticipant.ports_for(_mounted()) == (mounted.inputs, mounted.outputs)
    fx = FixtureParticipant.from_scenario(sc)
    k = np.array([30000.0, 30000.0, 150000.0]) * 1e3
    np.testing.assert_allclose(fx.params.damping, 2 * 0.05 * np.sqrt(k * 100.0), rtol=1e-15)
    paper_fixture = scenario.load(ROOT / "scenarios" / "paper_fixture.toml")
    assert paper_fixture["workpiece"]["mount"] == "fixture"
    own = ("scenario", "workpiece", "fixture", "cosim", "connections")  # the rest is the paper's
    assert {s: v for s, v in paper_fixture.data.items() if s not in own} == \
        {s: v for s, v in sc.data.items() if s not in own}
    assert {**paper_fixture["cosim"], "participants": sc["cosim"]["participants"]} == sc["cosim"]
    assert paper_fixture.participants == ["robot", "fixture", "workpiece"]
    with pytest.raises(scenario.ScenarioError, match=r"workpiece.mount = 'table': expected one of 'ground', 'fixture'"):
        scenario.load(PAPER, ["workpiece.mount=table"])
    with pytest.raises(scenario.ScenarioError, match=r"fixture.stiffness_N_mm\[1\] = -1"):
        scenario.load(PAPER, ["fixture.stiffness_N_mm=[1.0, -1.0, 1.0]"])
    assert np.array_equal(mounted.initial_outputs(np.zeros(12)), np.zeros(6))
    with pytest.raises(RuntimeError, match="expected 12 input components"):
        mounted.step(0, 1, np.zeros((1, 6)))


# --- the monolithic reference with the fixture -----------------------------------------------------


def test_the_monolithic_reference_on_a_fixture_is_the_converged_three_participant_step() -> None:
    """Robot, workpiece and fixture co-simulated by hand at h = micro step, each step iterated
    until the coupling forces change by at most TOL_N: the discrete equations the monolithic
    reference solves in one loop (robot and tool tip, workpiece and fixture: two 2x2 systems per
    axis). The tool starts at rest 20 mm into the block and ramps to the feed in 5 ms."""
    sc = _mounted("trajectory.start_x_mm=20.0", "trajectory.ramp_time_s=0.005", "scenario.duration_s=0.02")
    robot, wp, fx = (RobotParticipant.from_scenario(sc), WorkpieceParticipant.from_scenario(sc),
                     FixtureParticipant.from_scenario(sc))
    y_r, y_f = robot.initial_outputs(None), fx.initial_outputs(None)
    out = wp.initial_outputs(np.concatenate((y_r, y_f)))
    mono = monolithic.Monolithic(sc)
    assert mono.mounted
    buf = np.zeros((1, monolithic.Monolithic(sc).width))
    worst = np.zeros(4)  # robot, tool tip, workpiece, fixture [m]
    peak = np.zeros(4)
    fc_peak = 0.0
    energy = 0.0  # the work each side saw at its interfaces: the workpiece's sums both
    for i in range(sc.n_steps):
        for p in (robot, wp, fx):
            p.save()
        f0, fm0 = out[:3].copy(), out[3:].copy()
        f1, fm1 = f0, fm0
        iterations = 0
        while True:
            iterations += 1
            y_r1 = robot.step(i, 1, np.vstack((f0, f1 - f0)))
            y_f1 = fx.step(i, 1, np.vstack((fm0, fm1 - fm0)))
            u0 = np.concatenate((y_r, y_f))
            out = wp.step(i, 1, np.vstack((u0, np.concatenate((y_r1, y_f1)) - u0)))
            if max(np.abs(out[:3] - f1).max(), np.abs(out[3:] - fm1).max()) <= TOL_N:
                break
            assert iterations < MAX_IT, f"step {i}: no convergence in {MAX_IT} iterations"
            f1, fm1 = out[:3].copy(), out[3:].copy()
            for p in (robot, wp, fx):
                p.restore()
        y_r, y_f = y_r1, y_f1
        energy += robot.interface_work() + fx.interface_work() - wp.interface_work()
        mono.advance(1, buf)
        ours = (robot.state[0], wp.state[S_XT], wp.state[S_XW], fx.state[0])
        theirs = (mono.rs[0], mono.ws[S_XT], mono.ws[S_XW], mono.fs[0])
        for j in range(4):
            worst[j] = max(worst[j], np.abs(ours[j] - theirs[j]).max())
            peak[j] = max(peak[j], np.abs(theirs[j] - (theirs[0] if j == 1 else 0.0)).max())
        fc_peak = max(fc_peak, float(np.abs(wp.fc[:3]).max()))
    print("largest differences [m]", worst, "peaks", peak, "peak cutting force [N]", fc_peak, "energy residual [J]",
          energy)
    assert fc_peak > 20.0 and peak[3] > 1e-7  # a cut that moves the fixture
    assert worst.max() <= 1e-14, worst
    assert abs(energy) <= 1e-12


def test_the_fixture_process_entry() -> None:
    proc = subprocess.run([sys.executable, "-m", "fixture_node", "--init-timeout", "nope"], capture_output=True,
                          text=True, timeout=60, cwd=ROOT, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error:") and "--init-timeout" in proc.stderr


def test_compare_weighs_the_fixture_only_under_a_mounted_workpiece(tmp_path: Path) -> None:
    """Two runs on fixtures of different masses are different physics; two ground-mounted runs
    whose unused [fixture] sections differ are not."""

    def cli(*argv: str) -> tuple[int, str]:
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = main(list(argv))
        return code, err.getvalue()

    def mono(name: str, path: Path, *sets: str) -> str:
        out = tmp_path / name
        args = [a for s in ("scenario.duration_s=0.01", *sets) for a in ("--set", s)]
        assert cli("mono", str(path), "--out", str(out), "--quiet", "--no-record", *args)[0] == 0
        return str(out)

    fixture = ROOT / "scenarios" / "paper_fixture.toml"
    code, err = cli("compare", mono("a", fixture), mono("b", fixture, "fixture.mass_kg=50.0"))
    assert code == 2 and "fixture.mass_kg" in err and err.count("\n") == 1, err
    assert cli("compare", mono("c", PAPER), mono("d", PAPER, "fixture.mass_kg=50.0"))[0] == 0


# --- the three-participant scenario through the framework --------------------------------------------

PAPER_FIXTURE = ROOT / "scenarios" / "paper_fixture.toml"
IN_THE_CUT = ["trajectory.start_x_mm=20.0", "trajectory.ramp_time_s=0.01", "scenario.duration_s=0.05"]


def test_paper_fixture_runs_as_four_processes_bit_identical_to_in_process(tmp_path: Path) -> None:
    """`cosim launch` (master, robot, fixture and workpiece processes) against the same algorithm
    in one process: the same bits, every column and every iteration record."""
    sets = [*IN_THE_CUT, "cosim.macro_step_s=1e-4"]
    out = tmp_path / "launch"
    cmd = [sys.executable, "-m", "cosim.cli", "launch", str(PAPER_FIXTURE), "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd + [a for kv in sets for a in ("--set", kv)], capture_output=True, text=True,
                          timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    harness.run(scenario.load(PAPER_FIXTURE, sets), tmp_path / "inproc")
    for name in ("timeseries.npy", "iterations.npy"):
        a, b = np.load(out / name), np.load(tmp_path / "inproc" / name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        for col in a.dtype.names or ():
            assert np.array_equal(a[col], b[col]), (name, col)
    ts = np.load(out / "timeseries.npy")
    assert np.abs(ts["fcut_x_N"]).max() > 20.0 and np.abs(ts["fixture_x_m"]).max() > 1e-7  # a cut, a moving fixture
    # the recording holds the same run: the series rebuilt from its records, the fixture's columns too
    from cosim.tools.runlog import read_series

    rebuilt, meta, _ = read_series(out / "run.mcap")
    assert rebuilt.dtype.names == ts.dtype.names
    for col in ts.dtype.names or ():
        assert np.array_equal(rebuilt[col], ts[col]), col
    assert meta["mean_iterations"] > 1.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["kind"] == "cosim-distributed"
    assert sorted(summary["participants"]) == ["fixture", "robot", "workpiece"]


def test_paper_fixture_converged_cosimulation_is_its_monolithic_reference(tmp_path: Path) -> None:
    """Iterative at h = micro step with tight tolerances: robot, workpiece and fixture as three
    participants solve the discrete equations `cosim mono` solves in one loop."""
    sets = [*IN_THE_CUT, "cosim.rel_tol=1e-13", "cosim.abs_tol_force_N=1e-9", "cosim.abs_tol_position_m=1e-15",
            "cosim.abs_tol_velocity_m_s=1e-12"]
    sc = scenario.load(PAPER_FIXTURE, sets)
    result = harness.run(sc, tmp_path / "cosim")
    monolithic.run(sc, tmp_path / "mono")
    cs, mono = timeseries.read(tmp_path / "cosim"), timeseries.read(tmp_path / "mono")
    assert len(cs) == len(mono) == 5001
    assert mono.dtype.names == cs.dtype.names  # mono writes the fixture's columns too
    worst = max(float(np.abs(cs[q] - mono[q]).max()) for q in (*timeseries.DOFS, "fixture_x_m", "fixture_y_m",
                                                                 "fixture_z_m"))
    print("largest dof difference [m]", worst, "mean iterations", result.mean_iterations, "energy residual [J]",
          result.energy_residual_J)
    assert worst <= 1e-12
    assert result.not_converged == 0 and abs(result.energy_residual_J) < 1e-10
    assert np.abs(mono["q7_m"]).max() > 1e-7
