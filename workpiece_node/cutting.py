"""Mechanistic milling force on a 2.5D layered workpiece (Altintas's linear model, as in Dystamill).

Geometry. The workpiece is a block ``x in [0, L]``, ``y`` on one side of the face the tool
engages, cut into ``slices`` axial layers. Each layer keeps the surface its material boundary has
after the teeth that already passed: the trajectory of every tooth tip in that layer, in workpiece
coordinates, over the last two revolutions (a ring buffer per layer and flute). Everything inside
a tooth's swept radius has been removed, so along a ray from the spindle axis through the current
tooth tip, material starts at the farthest of (a) the block face and (b) every previous pass of
every tooth across that ray. The chip thickness is the depth of material along that ray:

    h = min(r_tip, r_block_out) - max(r_block_in, r_pass_1, r_pass_2, ...)   (0 if negative)

Entry, exit, vibration marks, run-out, variable pitch and tooth skipping are not special cases: they
are what this depth is for the tip positions that actually occurred.

Angles: ``phi`` is measured clockwise from +y (the tool turns clockwise seen from +z), a tip sits at
``c + r (sin phi, cos phi)``. Forces are those the material applies to the tool:
``Fx = -Ft cos(phi) - Fr sin(phi)``, ``Fy = Ft sin(phi) - Fr cos(phi)``, ``Fz = Fa``.

Everything here is numba-compiled numerics over flat arrays; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cosim.jit import njit

if TYPE_CHECKING:
    from cosim.scenario import Sections

# Layout of the float parameter vector handed to the kernels.
P_R, P_RHO, P_LAM, P_HELIX, P_DZ, P_OMEGA = 0, 1, 2, 3, 4, 5
P_KTC, P_KRC, P_KAC, P_KTE, P_KRE, P_KAE = 6, 7, 8, 9, 10, 11
P_BX0, P_BX1, P_BY0, P_BY1 = 12, 13, 14, 15
P_SEARCH = 16  # samples a crossing may lie from where the spindle angle puts it (search_window)
N_PARAMS = 17

FORCE_SIZE = 5  # Fx, Fy, Fz, torque, misses
# How far the tool axis may move relative to the workpiece between a pass and now, in multiples
# of the feed over that time: the feed, plus as much again for the vibration of robot, tool and
# workpiece (their relative speed peaks at 1.19 times the feed and the tool tip's deflection at
# 0.11 mm in scenarios/short.toml, which needs a reach of 1.36-1.54 times the feed travel at 1e-5
# and 1.25e-6 s: `python bench/bench_accuracy.py --only-search`). A larger motion is counted as a miss.
REACH_PER_FEED = 2.0


def search_window(radius: float, omega: float, dt: float, back_s: float, feed_speed: float, runout: float) -> int:
    """Samples to search either side of where the spindle angle puts a pass from ``back_s`` ago.

    The pass is a circle of the tool radius about where the axis was then; the ray from where it is
    now crosses it at an angle that differs from the spindle angle's by at most
    asin(reach / radius), reach being how far the axis may have moved since
    (``REACH_PER_FEED`` times the feed travel) plus twice the run-out (the pass may be another
    flute's). One sample is added for the rounding of the lag and one for the sign test."""
    reach = REACH_PER_FEED * feed_speed * back_s + 2.0 * runout
    angle = math.asin(min(1.0, reach / radius))
    return int(math.ceil(angle / (omega * dt))) + 2


@dataclass(frozen=True)
class CutParams:
    """Tool, cut and workpiece block of a scenario in SI: the one place their unit factors are
    applied. The cutter, the rigid-tool prediction, the closed-form averages, the report's time
    scales and the live view's block all read them from here."""

    radius: float  # tool [m]
    flutes: int
    slices: int  # axial layers
    pitch: np.ndarray  # angle from each flute to the next [rad]
    helix: float  # [rad]
    runout_offset: float  # [m]
    runout_angle: float  # [rad]
    axial_depth: float  # ap [m]
    radial_depth: float  # ae [m]
    feed_per_tooth: float  # [m]
    omega: float  # spindle [rad/s]
    tooth_period: float  # [s]
    coefficients: tuple[float, float, float, float, float, float]  # Ktc, Krc, Kac [Pa]; Kte, Kre, Kae [N/m]
    mode: str  # "up" or "down"
    immersion: tuple[float, float]  # entry and exit angle [rad], clockwise from +y (analytic.immersion)
    block_length: float  # [m] along x, from x = 0
    block_width: float  # [m] along y

    @staticmethod
    def from_scenario(sc: Sections) -> CutParams:
        tool, cut, wp = sc["tool"], sc["cutting"], sc["workpiece"]
        swept = math.acos(1.0 - 2.0 * cut["radial_depth_mm"] / tool["diameter_mm"])
        return CutParams(
            radius=tool["diameter_mm"] * 0.5e-3, flutes=int(tool["flutes"]), slices=int(tool["slices"]),
            pitch=np.radians(np.asarray(tool["pitch_deg"], dtype=float)), helix=math.radians(tool["helix_deg"]),
            runout_offset=tool["runout_offset_um"] * 1e-6, runout_angle=math.radians(tool["runout_angle_deg"]),
            axial_depth=cut["axial_depth_mm"] * 1e-3, radial_depth=cut["radial_depth_mm"] * 1e-3,
            feed_per_tooth=cut["feed_per_tooth_mm"] * 1e-3, omega=cut["spindle_speed_rpm"] * 2 * math.pi / 60.0,
            tooth_period=60.0 / (cut["spindle_speed_rpm"] * tool["flutes"]),
            coefficients=(cut["Ktc_MPa"] * 1e6, cut["Krc_MPa"] * 1e6, cut["Kac_MPa"] * 1e6,
                          cut["Kte_N_mm"] * 1e3, cut["Kre_N_mm"] * 1e3, cut["Kae_N_mm"] * 1e3),
            mode=str(cut["mode"]), immersion=(0.0, swept) if cut["mode"] == "up" else (math.pi - swept, math.pi),
            block_length=wp["length_mm"] * 1e-3, block_width=wp["width_mm"] * 1e-3)

    @property
    def block_y(self) -> tuple[float, float]:
        """The block's y extent. The tool path runs along y = 0; the block face sits at radius - ae
        on the side that gives the requested mode for a clockwise tool: material at +y is up
        milling, at -y down milling."""
        face = self.radius - self.radial_depth
        return (face, face + self.block_width) if self.mode == "up" else (-face - self.block_width, -face)


@dataclass
class Cutter:
    """Tool, coefficients and workpiece block of one scenario, in SI, plus the layered geometry."""

    params: np.ndarray  # float64[N_PARAMS]
    psi: np.ndarray  # angular offset of each flute from flute 1 [rad]
    z: np.ndarray  # height of each layer above the tool tip [m]
    lagcs: np.ndarray  # cos and sin of each layer's helix lag angle z tan(helix) / R
    lags: np.ndarray  # int64[flutes, passes, 2]: (flute k, samples back) of each earlier pass
    tipx: np.ndarray  # float64[layers, flutes, ring]: tip trajectory, workpiece frame [m]
    tipy: np.ndarray
    offs: np.ndarray  # scratch: tip offsets from the spindle axis at the last evaluation
    dt: float

    @property
    def search(self) -> int:
        """Samples the chip search walks from where the spindle angle puts a pass (search_window)."""
        return int(self.params[P_SEARCH])

    @property
    def history(self) -> int:
        """Samples of trajectory the chip search reads behind the newest one."""
        return int(self.lags[:, :, 1].max()) + self.search + 2

    @staticmethod
    def from_scenario(sc: Sections, dt: float, max_block: int = 1) -> Cutter:
        """``max_block``: most micro steps one call may advance before a restore (the macro step)."""
        c = CutParams.from_scenario(sc)
        radius, n, layers, ap, omega = c.radius, c.flutes, c.slices, c.axial_depth, c.omega
        p = np.zeros(N_PARAMS)
        p[P_R] = radius
        p[P_RHO] = c.runout_offset
        p[P_LAM] = c.runout_angle
        p[P_HELIX] = math.tan(c.helix) / radius
        p[P_DZ] = ap / layers
        p[P_OMEGA] = omega
        p[P_KTC], p[P_KRC], p[P_KAC], p[P_KTE], p[P_KRE], p[P_KAE] = c.coefficients
        p[P_BX0], p[P_BX1] = 0.0, c.block_length
        p[P_BY0], p[P_BY1] = c.block_y
        psi = np.concatenate([[0.0], np.cumsum(c.pitch)[:-1]])
        z = (np.arange(layers) + 0.5) * ap / layers
        rev = 2 * math.pi / (omega * dt)  # samples per revolution
        lags = np.zeros((n, 2 * n, 2), dtype=np.int64)
        for j in range(n):
            passes = []
            for k in range(n):
                # flute k stood where flute j stands now when the spindle was psi_k - psi_j back
                ang = (psi[k] - psi[j]) % (2 * math.pi)
                first = ang / (omega * dt) if ang > 1e-12 else rev
                passes += [(int(round(back)), k) for back in (first, first + rev)]
            # most recent pass first: it usually bounds the material, so the search stops early
            for col, (back, k) in enumerate(sorted(passes)):
                lags[j, col] = (k, back)
        feed = c.feed_per_tooth * n * omega / (2 * math.pi)
        back = int(lags[:, :, 1].max())
        p[P_SEARCH] = search_window(radius, omega, dt, back * dt, feed, p[P_RHO])
        hist = back + int(p[P_SEARCH]) + 2
        ring = 1 << int(math.ceil(math.log2(hist + max_block + 2)))
        return Cutter(
            params=p,
            psi=psi,
            z=z,
            lagcs=np.column_stack([np.cos(z * p[P_HELIX]), np.sin(z * p[P_HELIX])]),
            lags=lags,
            tipx=np.zeros((layers, n, ring)),
            tipy=np.zeros((layers, n, ring)),
            offs=np.zeros((layers, n, 2)),
            dt=dt,
        )

    def prefill(self, step: int, cx: float, cy: float, vx: float = 0.0) -> None:
        """Fill the history behind ``step`` as if the spindle had been turning with the centre
        moving at ``vx`` along x through ``(cx, cy)`` at ``step`` (``vx = 0``: tool at rest)."""
        prefill_history(self.tipx, self.tipy, self.offs, self.params, self.psi, self.lagcs, self.dt, step,
                        self.history, cx, cy, vx)

    def force(self, step: int, cx: float, cy: float) -> tuple[float, float, float, float]:
        """Force on the tool at sample ``step + 1`` with the centre at (cx, cy); no commit."""
        out = np.zeros(FORCE_SIZE)
        cutting_force(cx, cy, step, self.dt, self.params, self.psi, self.lagcs, self.lags, self.tipx,
                      self.tipy, self.offs, out)
        return float(out[0]), float(out[1]), float(out[2]), float(out[3])

    def commit(self, step: int, cx: float, cy: float) -> None:
        commit_tips(cx, cy, step, self.tipx, self.tipy, self.offs)


@njit(cache=True)
def _tip_offsets(theta, p, psi, lagcs, offs):
    """Tip of each flute in each layer relative to the spindle axis, at spindle angle theta.
    The helix lag of a layer is a fixed rotation, so only one sine/cosine pair per flute is needed."""
    rho = p[P_RHO]
    ox0 = rho * math.sin(theta + p[P_LAM])
    oy0 = rho * math.cos(theta + p[P_LAM])
    radius = p[P_R]
    for j in range(psi.shape[0]):
        sj = radius * math.sin(theta + psi[j])
        cj = radius * math.cos(theta + psi[j])
        for layer in range(lagcs.shape[0]):
            cl = lagcs[layer, 0]
            sl = lagcs[layer, 1]
            # sin(a - lag), cos(a - lag)
            offs[layer, j, 0] = ox0 + sj * cl - cj * sl
            offs[layer, j, 1] = oy0 + cj * cl + sj * sl


@njit(cache=True)
def _block_interval(cx, cy, ux, uy, p):
    """Distances along the ray (c, u) where it enters and leaves the block; (1, 0) if it misses."""
    lo = 0.0
    hi = 1e30
    for axis in range(2):
        c = cx if axis == 0 else cy
        u = ux if axis == 0 else uy
        b0 = p[P_BX0] if axis == 0 else p[P_BY0]
        b1 = p[P_BX1] if axis == 0 else p[P_BY1]
        if abs(u) < 1e-300:
            if c < b0 or c > b1:
                return 1.0, 0.0
            continue
        t0 = (b0 - c) / u
        t1 = (b1 - c) / u
        if t0 > t1:
            t0, t1 = t1, t0
        if t0 > lo:
            lo = t0
        if t1 < hi:
            hi = t1
    return lo, hi


@njit(cache=True)
def _pass_radius(tipx, tipy, layer, k, m0, m_lo, m_hi, search, cx, cy, ux, uy):
    """Distance from c along u at which tooth k's recorded trajectory crosses the ray, searched
    from sample m0 (where the spindle angle says it is) up to ``search`` samples either way; -1
    if no crossing there."""
    mask = tipx.shape[2] - 1
    m = min(max(m0, m_lo), m_hi - 1)
    i = m & mask
    s = ux * (tipy[layer, k, i] - cy) - uy * (tipx[layer, k, i] - cx)
    i1 = i
    s1 = s
    found = False
    # Teeth turn clockwise: the signed distance to the ray falls through zero as time advances.
    if s > 0.0:
        for _ in range(search):
            if m + 1 > m_hi:
                break
            i1 = (m + 1) & mask
            s1 = ux * (tipy[layer, k, i1] - cy) - uy * (tipx[layer, k, i1] - cx)
            if s1 <= 0.0:
                found = True
                break
            m += 1
            i = i1
            s = s1
    else:
        for _ in range(search):
            if m - 1 < m_lo:
                break
            i0 = (m - 1) & mask
            s0 = ux * (tipy[layer, k, i0] - cy) - uy * (tipx[layer, k, i0] - cx)
            if s0 > 0.0:
                i1 = i
                s1 = s
                i = i0
                s = s0
                found = True
                break
            m -= 1
            i = i0
            s = s0
    if not found:
        return -1.0
    lam = s / (s - s1)
    dx = tipx[layer, k, i1] - tipx[layer, k, i]
    dy = tipy[layer, k, i1] - tipy[layer, k, i]
    r = ux * (tipx[layer, k, i] + lam * dx - cx) + uy * (tipy[layer, k, i] + lam * dy - cy)
    if r <= 0.0:
        return -1.0
    # Between samples a tip moves on an arc, not on the chord: add the arc's bulge at lam
    # (sagitta lam (1 - lam) L^2 / 2r), without which the surface sits ~0.06 um too close.
    return r + lam * (1.0 - lam) * (dx * dx + dy * dy) / (2.0 * r)


@njit(cache=True)
def cutting_force(cx, cy, step, dt, p, psi, lagcs, lags, tipx, tipy, offs, out):
    """Force on the tool [Fx, Fy, Fz, torque, misses] at sample ``step + 1`` with the spindle axis
    at (cx, cy) in the workpiece frame. ``misses`` counts earlier passes whose crossing with a ray
    was not found within ``p[P_SEARCH]`` samples of where the spindle angle puts it (0 unless the
    tool moved further than :func:`search_window` allows for; the material there is then wrong).
    Reads the trajectory up to sample ``step``; fills ``offs`` with the tip offsets so that
    :func:`commit_tips` can store this sample without recomputing."""
    theta = p[P_OMEGA] * (step + 1) * dt
    _tip_offsets(theta, p, psi, lagcs, offs)
    fx = 0.0
    fy = 0.0
    fz = 0.0
    torque = 0.0
    misses = 0
    dz = p[P_DZ]
    ring = tipx.shape[2]
    n_layers = lagcs.shape[0]
    n_teeth = psi.shape[0]
    m_hi = step
    hist = 0
    for j in range(n_teeth):
        for q in range(lags.shape[1]):
            if lags[j, q, 1] > hist:
                hist = lags[j, q, 1]
    search = int(p[P_SEARCH])
    m_lo = step - min(hist + search, ring - 2)
    for layer in range(n_layers):
        for j in range(n_teeth):
            ox = offs[layer, j, 0]
            oy = offs[layer, j, 1]
            r_tip = math.sqrt(ox * ox + oy * oy)
            ux = ox / r_tip
            uy = oy / r_tip
            r_in, r_out = _block_interval(cx, cy, ux, uy, p)
            top = min(r_tip, r_out)
            if r_in >= top:
                continue
            r_mat = r_in
            for q in range(lags.shape[1]):
                r = _pass_radius(tipx, tipy, layer, lags[j, q, 0], step + 1 - lags[j, q, 1], m_lo, m_hi,
                                 search, cx, cy, ux, uy)
                if r < 0.0:
                    misses += 1
                elif r > r_mat:
                    r_mat = r
                    if r_mat >= top:
                        break
            h = top - r_mat
            if h <= 0.0:
                continue
            dft = (p[P_KTC] * h + p[P_KTE]) * dz
            dfr = (p[P_KRC] * h + p[P_KRE]) * dz
            dfa = (p[P_KAC] * h + p[P_KAE]) * dz
            # ux = sin(phi), uy = cos(phi) for the ray through this tip
            fx += -dft * uy - dfr * ux
            fy += dft * ux - dfr * uy
            fz += dfa
            torque += dft * r_tip
    out[0] = fx
    out[1] = fy
    out[2] = fz
    out[3] = torque
    out[4] = misses


@njit(cache=True)
def commit_tips(cx, cy, step, tipx, tipy, offs):
    """Store sample ``step + 1`` of every tip trajectory: the centre (cx, cy) plus the offsets of
    the last :func:`cutting_force` call."""
    i = (step + 1) & (tipx.shape[2] - 1)
    for layer in range(tipx.shape[0]):
        for j in range(tipx.shape[1]):
            tipx[layer, j, i] = cx + offs[layer, j, 0]
            tipy[layer, j, i] = cy + offs[layer, j, 1]


@njit(cache=True)
def prefill_history(tipx, tipy, offs, p, psi, lagcs, dt, step, count, cx, cy, vx):
    """Trajectory samples ``step - count .. step`` of a spindle turning with its axis moving at
    ``vx`` along x and passing (cx, cy) at ``step``."""
    for m in range(step - count, step + 1):
        theta = p[P_OMEGA] * m * dt
        _tip_offsets(theta, p, psi, lagcs, offs)
        x = cx + vx * (m - step) * dt
        i = m & (tipx.shape[2] - 1)
        for layer in range(tipx.shape[0]):
            for j in range(tipx.shape[1]):
                tipx[layer, j, i] = x + offs[layer, j, 0]
                tipy[layer, j, i] = cy + offs[layer, j, 1]
