"""Cutting-force model against things it did not produce: the Altintas closed form, an independent
exact-kinematics integral, and the geometric facts of entry, exit, run-out, pitch and regeneration."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cosim import scenario
from workpiece_node import analytic
from workpiece_node.cutting import Cutter
from workpiece_node.forces import RigidCut

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def paper(*overrides: str) -> scenario.Scenario:
    return scenario.load(PAPER, list(overrides))


def steady_mean(sc: scenario.Scenario, revolutions: int = 30) -> np.ndarray:
    cut = RigidCut.from_scenario(sc)
    n = int(round(revolutions * cut.samples_per_revolution))
    assert abs(n - revolutions * cut.samples_per_revolution) < 1e-6, "whole revolutions only"
    return cut.advance(n)[:, 1:4].mean(axis=0)


def test_closed_form_gives_the_issue_numbers() -> None:
    up = analytic.scenario_average_forces(paper())
    down = analytic.scenario_average_forces(paper("cutting.mode=down"))
    assert up[0] == pytest.approx(-46.0, abs=0.05) and up[1] == pytest.approx(21.9, abs=0.05)
    assert abs(up[2]) == pytest.approx(8.5, abs=0.05)
    assert down[0] == pytest.approx(12.3, abs=0.05) and down[1] == pytest.approx(49.4, abs=0.05)


EDGES = ("cutting.Kte_N_mm=24.0", "cutting.Kre_N_mm=43.0", "cutting.Kae_N_mm=5.0")


@pytest.mark.parametrize("mode", ["up", "down"])
@pytest.mark.parametrize("edges", [(), EDGES], ids=["no-edge", "edge"])
def test_mean_forces_match_closed_form(mode: str, edges: tuple[str, ...]) -> None:
    """The closed form assumes h = c sin(phi); the geometry is exact kinematics, which differs by
    O(c/R). At a feed where c/R is small (0.013 mm on R = 5 mm) the two must agree within 1 %."""
    sc = paper(f"cutting.mode={mode}", "cutting.feed_per_tooth_mm=0.013", *edges)
    sim = steady_mean(sc)
    ref = np.array(analytic.scenario_average_forces(sc))
    np.testing.assert_allclose(sim, ref, rtol=0.01)


def _exact_kinematics_mean(sc: scenario.Scenario) -> np.ndarray:
    """Mean force of a rigid steady cut with the exact trochoidal chip, computed independently of
    the layered geometry: Newton's method for where the ray of each flute meets the path of the
    flute before it, integrated over the immersion angle (helix and slicing do not change the mean
    over whole revolutions)."""
    tool, cut = sc["tool"], sc["cutting"]
    radius = tool["diameter_mm"] * 0.5e-3
    ap = cut["axial_depth_mm"] * 1e-3
    ae = cut["radial_depth_mm"] * 1e-3
    pitch = np.radians(tool["pitch_deg"])
    fz = cut["feed_per_tooth_mm"] * 1e-3
    n_fl = tool["flutes"]
    kt, kr, ka = (cut[k] * 1e6 for k in ("Ktc_MPa", "Krc_MPa", "Kac_MPa"))
    face = radius - ae
    total = np.zeros(3)
    phis = np.linspace(-np.pi, np.pi, 40001)[:-1]
    for j in range(n_fl):
        gap = pitch[j - 1]  # angle from the flute ahead of flute j to flute j
        shift = fz * n_fl * gap / (2 * np.pi)  # feed travelled while the spindle turns by gap
        fx = fy = fa = 0.0
        for phi in phis:
            ux, uy = math.sin(phi), math.cos(phi)
            a = phi
            for _ in range(30):
                px = radius * math.sin(a) - shift + shift * (a - phi) / gap
                py = radius * math.cos(a)
                dpx = radius * math.cos(a) + shift / gap
                dpy = -radius * math.sin(a)
                s = ux * py - uy * px
                a -= s / (ux * dpy - uy * dpx)
            r_prev = ux * (radius * math.sin(a) - shift + shift * (a - phi) / gap) + uy * radius * math.cos(a)
            toward = uy if cut["mode"] == "up" else -uy
            if toward <= 0:
                continue
            r_face = face / toward
            h = radius - max(r_prev, r_face)
            if h <= 0:
                continue
            ft, fr = kt * h * ap, kr * h * ap
            fx += -ft * uy - fr * ux
            fy += ft * ux - fr * uy
            fa += ka * h * ap
        total += np.array([fx, fy, fa]) / len(phis)
    return total


@pytest.mark.parametrize("mode", ["up", "down"])
def test_mean_forces_table1_against_exact_kinematics(mode: str) -> None:
    sc = paper(f"cutting.mode={mode}")
    sim = steady_mean(sc)
    ref = _exact_kinematics_mean(sc)
    np.testing.assert_allclose(sim, ref, rtol=0.005)
    # and how far the closed form's h = c sin(phi) is from exact kinematics at this feed
    closed = np.array(analytic.scenario_average_forces(sc))
    assert np.all(np.abs(sim - closed) / np.abs(closed) < 0.05)


def test_zero_force_before_entry_and_after_exit_with_ramps() -> None:
    sc = paper("workpiece.length_mm=20.0")
    cut = RigidCut.from_scenario(sc, start_x=-0.012)
    rev = 1600 // 3
    out = cut.advance(int(round(135 * cut.samples_per_revolution)))  # from x = -12 mm to 23 mm
    t = out[:, 0]
    x = -0.012 + sc.feed_speed * t
    f = np.hypot(out[:, 1], out[:, 2])
    radius, ae, length = 5e-3, 4e-3, 0.020
    first_contact = -math.sqrt(radius**2 - (radius - ae) ** 2)
    assert np.all(out[x < first_contact - 1e-6, 1:4] == 0.0)
    assert np.all(out[x > length + 0.2e-3, 1:4] == 0.0)
    engaged = x[f > 0]
    assert first_contact - 1e-6 <= engaged[0] < first_contact + 0.3e-3
    assert length - 0.3e-3 < engaged[-1] <= length + 0.2e-3
    # ramps: mean force per revolution grows over the entry and falls over the exit
    per_rev = f[: len(f) // rev * rev].reshape(-1, rev).mean(axis=1)
    x_rev = x[: len(x) // rev * rev].reshape(-1, rev).mean(axis=1)
    entry = per_rev[(x_rev > first_contact + 0.3e-3) & (x_rev < -0.3e-3)]
    leave = per_rev[(x_rev > length - radius + 0.6e-3) & (x_rev < length - 0.3e-3)]
    assert len(entry) >= 10 and np.all(np.diff(entry) > 0)
    assert len(leave) >= 10 and np.all(np.diff(leave) < 0)
    steady = per_rev[(x_rev > 2e-3) & (x_rev < length - radius - 1e-3)]
    assert entry.max() < steady.mean() and leave.min() < steady.mean()


def _flute_windows(out: np.ndarray, lead_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples in which only flute 1, respectively only the flute ``lead_deg`` ahead, can cut
    (up milling, immersion 0..78.5 deg plus 13.2 deg of helix lag)."""
    theta = np.degrees(out[:, 4])
    w1 = theta % 360 < 95
    w2 = (theta + lead_deg) % 360 < 95
    return w1, w2


def test_runout_makes_one_flute_skip_and_the_other_cut_twice_the_feed() -> None:
    base = ("tool.pitch_deg=[180.0, 180.0]",)
    ref = RigidCut.from_scenario(paper(*base)).advance(16000)
    run = RigidCut.from_scenario(paper(*base, "tool.runout_offset_um=100.0")).advance(16000)
    w1, w2 = _flute_windows(run, 180.0)
    f_ref = np.hypot(ref[:, 1], ref[:, 2])
    f_run = np.hypot(run[:, 1], run[:, 2])
    assert f_run[w2].max() == 0.0  # flute 2 (radius R - 0.1 mm) never reaches material
    # flute 1 removes both flutes' chips: twice the feed, so twice the force integral per pass
    assert f_run[w1].sum() / f_ref[w1].sum() == pytest.approx(2.0, rel=0.03)
    # and the material removed per revolution is unchanged: same mean force
    assert run[:, 1:3].mean(axis=0) == pytest.approx(ref[:, 1:3].mean(axis=0), rel=0.02)


def test_variable_pitch_gives_chip_loads_in_the_pitch_ratio() -> None:
    run = RigidCut.from_scenario(paper()).advance(16000)  # pitch 170/190
    w1, w2 = _flute_windows(run, 170.0)
    f = np.hypot(run[:, 1], run[:, 2])
    loads = sorted([f[w1].sum(), f[w2].sum()])
    assert loads[0] / loads[1] == pytest.approx(170.0 / 190.0, rel=0.01)


def _tangential_chip(sc: scenario.Scenario, shift: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """One straight flute, one slice: chip thickness (from Ft) and immersion angle over the pass
    after the centre has been moved by ``shift`` between two passes."""
    dt = sc.micro_step
    cutter = Cutter.from_scenario(sc, dt)
    v = sc.feed_speed
    x0 = 0.09
    cutter.prefill(0, x0, 0.0, v)
    rev = int(round(2 * math.pi / (cutter.params[5] * dt)))
    n = 3 * rev
    h = np.zeros(n)
    phi = np.zeros(n)
    ktc_ap = sc["cutting"]["Ktc_MPa"] * 1e6 * sc["cutting"]["axial_depth_mm"] * 1e-3
    for m in range(n):
        dx, dy = shift if m >= 2 * rev - rev // 4 else (0.0, 0.0)  # moved a quarter turn before the pass
        cx = x0 + v * (m + 1) * dt + dx
        fx, fy, _, _ = cutter.force(m, cx, dy)
        cutter.commit(m, cx, dy)
        ang = cutter.params[5] * (m + 1) * dt
        phi[m] = ang % (2 * math.pi)
        h[m] = (-fx * math.cos(ang) + fy * math.sin(ang)) / ktc_ap
    sel = slice(2 * rev, 3 * rev)
    return h[sel], phi[sel]


@pytest.mark.parametrize("direction", ["x", "y"])
def test_regenerative_sign_moving_into_the_material_thickens_the_next_chip(direction: str) -> None:
    sc = paper("tool.flutes=1", "tool.pitch_deg=[360.0]", "tool.helix_deg=0.0", "tool.slices=1")
    delta = 5e-6
    shift = (delta, 0.0) if direction == "x" else (0.0, delta)
    h0, phi = _tangential_chip(sc, (0.0, 0.0))
    h1, _ = _tangential_chip(sc, shift)
    inside = (h0 > 0) & (phi > math.radians(15)) & (phi < math.radians(70))
    expected = delta * (np.sin(phi) if direction == "x" else np.cos(phi))
    np.testing.assert_allclose(h1[inside] - h0[inside], expected[inside], rtol=0.02, atol=0.02 * delta)
