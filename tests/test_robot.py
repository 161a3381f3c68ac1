"""Robot subsystem: trajectory consistency, and the deflection before the cut against scipy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cosim import scenario, timeseries
from cosim.tools import monolithic
from robot_node.model import RobotParams, base_motion, commanded, trajectory_end

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def test_trajectory_is_consistent_and_continuous() -> None:
    sc = scenario.load(PAPER)
    traj = RobotParams.from_scenario(sc).trajectory
    vf = sc.feed_speed
    ramp, cruise = sc["trajectory"]["ramp_time_s"], sc["trajectory"]["cruise_time_s"]
    dt = 1e-5
    t = np.arange(0.0, trajectory_end(traj) + 0.05, dt)
    xva = commanded(t, traj)
    x, v, a = xva.T
    # derivatives agree with the values (central differences)
    np.testing.assert_allclose(np.gradient(x, dt)[1:-1], v[1:-1], atol=1e-9)
    np.testing.assert_allclose(np.gradient(v, dt)[1:-1], a[1:-1], atol=2 * vf / ramp * 1e-3)
    # continuity: no jump in position, velocity or acceleration larger than one step's worth
    a_pk = 2 * vf / ramp
    assert np.abs(np.diff(x)).max() <= vf * dt * 1.0001
    assert np.abs(np.diff(v)).max() <= a_pk * dt * 1.0001
    assert np.abs(np.diff(a)).max() <= 2 * a_pk / ramp * dt * 1.0001
    # triangular acceleration: peak 2 vf / T at mid-ramp, cruise at vf, rest at both ends
    assert a.max() == pytest.approx(a_pk, rel=1e-6) and a.min() == pytest.approx(-a_pk, rel=1e-6)
    assert v.max() == pytest.approx(vf, rel=1e-12)
    assert v[0] == 0 and v[-1] == 0 and a[-1] == 0
    assert x[-1] - x[0] == pytest.approx(vf * (ramp + cruise), rel=1e-12)
    mid = base_motion(ramp / 2, traj)
    assert mid[2] == pytest.approx(a_pk) and mid[1] == pytest.approx(vf / 2)


def test_deflection_before_the_cut_matches_solve_ivp(tmp_path: Path) -> None:
    """Before the tool reaches the workpiece (entry near 0.5 s) the robot and tool tip are a linear
    2-dof system driven by the base; scipy at tight tolerance is the independent solution."""
    sc = scenario.load(PAPER, ["scenario.duration_s=0.45"])
    monolithic.run(sc, tmp_path)
    ts = timeseries.read(tmp_path)
    assert np.all(ts["fcut_x_N"] == 0.0) and np.all(ts["q7_m"] == 0.0)
    r, tool = sc["robot"], sc["tool"]
    mr = r["mass_kg"] + 0.5 * tool["mass_kg"]
    mt = 0.5 * tool["mass_kg"]
    params = RobotParams.from_scenario(sc)
    for ax, name in enumerate(("q1_m", "q2_m", "q3_m")):
        kr = r["stiffness_N_mm"][ax] * 1e3
        dr = 2 * r["damping_ratio"][ax] * np.sqrt(kr * mr)
        kc = tool["stiffness_N_mm"][ax] * 1e3
        dc = 2 * tool["damping_ratio"][ax] * np.sqrt(kc * mt)

        def rhs(t: float, y: np.ndarray, ax: int = ax, kr: float = kr, dr: float = dr, kc: float = kc,
                dc: float = dc) -> list[float]:
            p, pd, _ = base_motion(t, params.trajectory)
            if ax:
                p = pd = 0.0
            xr, vr, xt, vt = y
            f = kc * (xt - xr) + dc * (vt - vr)
            return [vr, (kr * (p - xr) + dr * (pd - vr) + f) / mr, vt, -f / mt]

        x0 = params.trajectory[0] if ax == 0 else 0.0
        sol = solve_ivp(rhs, (0.0, 0.4501), [x0, 0.0, x0, 0.0], method="DOP853", t_eval=ts["t_s"][::50],
                        rtol=1e-11, atol=1e-15, max_step=1e-3)
        base = np.array([base_motion(t, params.trajectory)[0] for t in sol.t]) if ax == 0 else 0.0
        ours = ts[name][::50]
        ref = sol.y[0] - base
        if ax == 0:
            assert np.abs(ref).max() > 1e-4  # the ramp really deflects the robot
            assert np.abs(ours - ref).max() <= 1e-3 * np.abs(ref).max()
        else:
            assert np.all(ours == 0.0) and np.abs(ref).max() == 0.0
