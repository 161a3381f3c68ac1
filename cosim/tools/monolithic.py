"""The monolithic reference: robot, tool tip and workpiece (and the fixture under it, with
``workpiece.mount = "fixture"``) in one integrator, no exchange.

A tool, not framework: the one module that composes the models (it imports ``robot_node``,
``workpiece_node`` and ``fixture_node``), because a reference must integrate the subsystems'
equations together.

Per micro step it uses the subsystems' own code (accelerations, coupling force, Newmark helpers,
cutting force and geometry) and solves the coupled robot/tool Newmark step exactly, a 2x2 linear
system per axis: the discrete equations a co-simulation converges to when it iterates each macro
step (h = micro step) to convergence. The workpiece mass is coupled only through the cutting force,
which both harnesses evaluate the same way (see ``workpiece_node.model``); on a fixture, workpiece
and fixture are solved together the same way, a second 2x2 system per axis.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim import interrupts, timeseries
from cosim.jit import njit
from cosim.newmark import correct, effective_mass, predict
from cosim.scenario import Scenario
from cosim.timeseries import NAMES, TimeSeriesWriter
from fixture_node.model import FixtureParams, fixture_accel
from fixture_node.model import initial_state as fixture_initial
from fixture_node.participant import FixtureParticipant
from robot_node.model import RobotParams, base_motion, robot_accel
from robot_node.model import initial_state as robot_initial
from workpiece_node.cutting import FORCE_SIZE, P_OMEGA, P_SEARCH, Cutter, commit_tips, cutting_force
from workpiece_node.model import (
    S_FC,
    S_VT,
    S_VW,
    S_XT,
    S_XW,
    WorkpieceParams,
    coupling_force,
    mounted_accel,
    taylor,
    tool_accel,
    workpiece_accel,
)
from workpiece_node.model import initial_state as workpiece_initial

NCOLS = len(NAMES)


@njit(cache=True)
def record_row(out, row, t, rs, ws, p, fc, theta, kc, dc, mounted, fs):
    """One time-series row (column order of ``cosim.timeseries.COLUMNS``, then, mounted, the
    fixture's columns as its participant observes them: position, velocity)."""
    out[row, 0] = t
    for ax in range(3):
        base = p if ax == 0 else 0.0
        out[row, 1 + ax] = rs[0, ax] - base
        out[row, 4 + ax] = base
        out[row, 7 + ax] = ws[S_XW, ax]
        out[row, 10 + ax] = ws[S_XT, ax] - rs[0, ax]
        out[row, 13 + ax] = rs[1, ax]
        out[row, 16 + ax] = fc[ax]
        out[row, 19 + ax] = coupling_force(ws[S_XT, ax], ws[S_VT, ax], rs[0, ax], rs[1, ax], kc[ax], dc[ax])
    out[row, 22] = theta % (2.0 * math.pi)
    out[row, 23] = fc[3]
    if mounted:
        for ax in range(3):
            out[row, NCOLS + ax] = fs[0, ax]
            out[row, NCOLS + 3 + ax] = fs[1, ax]


@njit(cache=True, nogil=True)
def monolithic_advance(rs, ws, step, n, dt, mr, kr, dr, traj, mt, kc, dc, mw, kw, dw, cp, psi, lagcs, lags, tipx,
                       tipy, offs, fc, misses, out, mounted, fs, mf, kf, df):
    """Advance robot state ``rs`` (2x3) and workpiece state ``ws`` (5x3) n micro steps from sample
    ``step``, writing one row per step to ``out``; ``misses[0]`` accumulates chip-search misses.
    ``mounted``: the workpiece hangs on the fixture, state ``fs`` (2x3: x, v), parameters
    ``mf, kf, df``; else ``fs`` is untouched."""
    for i in range(n):
        t0 = (step + i) * dt
        p0, pd0, _ = base_motion(t0, traj)
        p1, pd1, _ = base_motion((step + i + 1) * dt, traj)
        # cutting force at the end of the step, from the predicted relative position
        cx = 0.0
        cy = 0.0
        for ax in range(2):
            at0 = tool_accel(ws[S_XT, ax], ws[S_VT, ax], rs[0, ax], rs[1, ax], ws[S_FC, ax], mt[ax], kc[ax], dc[ax])
            if mounted:
                aw0 = mounted_accel(ws[S_XW, ax], ws[S_VW, ax], fs[0, ax], fs[1, ax], ws[S_FC, ax], mw[ax], kw[ax],
                                    dw[ax])
            else:
                aw0 = workpiece_accel(ws[S_XW, ax], ws[S_VW, ax], ws[S_FC, ax], mw[ax], kw[ax], dw[ax])
            rel = taylor(ws[S_XT, ax], ws[S_VT, ax], at0, dt) - taylor(ws[S_XW, ax], ws[S_VW, ax], aw0, dt)
            if ax == 0:
                cx = rel
            else:
                cy = rel
        cutting_force(cx, cy, step + i, dt, cp, psi, lagcs, lags, tipx, tipy, offs, fc)
        misses[0] += fc[4]
        for ax in range(3):
            b0 = p0 if ax == 0 else 0.0
            bd0 = pd0 if ax == 0 else 0.0
            b1 = p1 if ax == 0 else 0.0
            bd1 = pd1 if ax == 0 else 0.0
            xr, vr = rs[0, ax], rs[1, ax]
            xt, vt = ws[S_XT, ax], ws[S_VT, ax]
            xw, vw = ws[S_XW, ax], ws[S_VW, ax]
            fc0 = ws[S_FC, ax]
            fc1 = fc[ax]
            f0 = coupling_force(xt, vt, xr, vr, kc[ax], dc[ax])
            ar0 = robot_accel(xr, vr, b0, bd0, f0, mr[ax], kr[ax], dr[ax])
            at0 = tool_accel(xt, vt, xr, vr, fc0, mt[ax], kc[ax], dc[ax])
            xrp, vrp = predict(xr, vr, ar0, dt)
            xtp, vtp = predict(xt, vt, at0, dt)
            spring = kc[ax] * (xtp - xrp) + dc[ax] * (vtp - vrp)
            link = effective_mass(0.0, dc[ax], kc[ax], dt)
            a11 = effective_mass(mr[ax], dr[ax] + dc[ax], kr[ax] + kc[ax], dt)
            a22 = effective_mass(mt[ax], dc[ax], kc[ax], dt)
            r1 = kr[ax] * (b1 - xrp) + dr[ax] * (bd1 - vrp) + spring
            r2 = fc1 - spring
            det = a11 * a22 - link * link
            ar1 = (a22 * r1 + link * r2) / det
            at1 = (link * r1 + a11 * r2) / det
            rs[0, ax], rs[1, ax] = correct(xrp, vrp, ar1, dt)
            ws[S_XT, ax], ws[S_VT, ax] = correct(xtp, vtp, at1, dt)
            if mounted:
                # workpiece and fixture: the coupled step, as robot and tool tip above
                xf, vf = fs[0, ax], fs[1, ax]
                aw0 = mounted_accel(xw, vw, xf, vf, fc0, mw[ax], kw[ax], dw[ax])
                af0 = fixture_accel(xf, vf, coupling_force(xw, vw, xf, vf, kw[ax], dw[ax]), mf[ax], kf[ax], df[ax])
                xwp, vwp = predict(xw, vw, aw0, dt)
                xfp, vfp = predict(xf, vf, af0, dt)
                mount = coupling_force(xwp, vwp, xfp, vfp, kw[ax], dw[ax])
                link = effective_mass(0.0, dw[ax], kw[ax], dt)
                a11 = effective_mass(mw[ax], dw[ax], kw[ax], dt)
                a22 = effective_mass(mf[ax], df[ax] + dw[ax], kf[ax] + kw[ax], dt)
                r1 = -mount - fc1
                r2 = mount - kf[ax] * xfp - df[ax] * vfp
                det = a11 * a22 - link * link
                aw1 = (a22 * r1 + link * r2) / det
                af1 = (link * r1 + a11 * r2) / det
                ws[S_XW, ax], ws[S_VW, ax] = correct(xwp, vwp, aw1, dt)
                fs[0, ax], fs[1, ax] = correct(xfp, vfp, af1, dt)
            else:
                aw0 = workpiece_accel(xw, vw, fc0, mw[ax], kw[ax], dw[ax])
                xwp, vwp = predict(xw, vw, aw0, dt)
                aw1 = (-kw[ax] * xwp - dw[ax] * vwp - fc1) / effective_mass(mw[ax], dw[ax], kw[ax], dt)
                ws[S_XW, ax], ws[S_VW, ax] = correct(xwp, vwp, aw1, dt)
            ws[S_FC, ax] = fc1
        commit_tips(ws[S_XT, 0] - ws[S_XW, 0], ws[S_XT, 1] - ws[S_XW, 1], step + i, tipx, tipy, offs)
        record_row(out, i, (step + i + 1) * dt, rs, ws, p1, fc, cp[P_OMEGA] * (step + i + 1) * dt, kc, dc, mounted, fs)


@dataclass
class MonoResult:
    rows: int
    wall_s: float
    compute_s: float  # in the kernel: the stepping cost without the output's
    peaks: dict[str, float]
    search_misses: int


@dataclass
class MonoTally:
    """What the run has written so far: its result whenever and however it ends."""

    rows: int = 0
    start: float = 0.0
    compute_s: float = 0.0
    misses: int = 0
    peaks: np.ndarray = field(default_factory=lambda: np.zeros(NCOLS))
    names: tuple[str, ...] = NAMES  # of the columns, in order

    def result(self) -> MonoResult:
        wall = time.perf_counter() - self.start if self.start else 0.0
        peak = {name: float(self.peaks[i]) for i, name in enumerate(self.names) if name != "t_s"}
        return MonoResult(self.rows, wall, self.compute_s, peak, self.misses)


class Monolithic:
    """The reference run of one scenario, advanced in blocks so that output streams to disk."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.dt = sc.micro_step
        self.robot = RobotParams.from_scenario(sc)
        self.wp = WorkpieceParams.from_scenario(sc)
        self.mounted = sc["workpiece"]["mount"] == "fixture"
        self.fixture = FixtureParams.from_scenario(sc)
        self.fs = fixture_initial()  # at rest at 0 (read only when mounted)
        # the row: the paper's columns, and the fixture's after them when there is one
        self.dtype = timeseries.dtype_with(list(FixtureParticipant.columns)) if self.mounted else timeseries.DTYPE
        self.width = len(self.dtype.names or ())
        self.cutter = Cutter.from_scenario(sc, self.dt)
        self.rs = robot_initial(self.robot)
        self.ws = workpiece_initial(self.rs[0])
        self.fc = np.zeros(FORCE_SIZE)
        self.misses = np.zeros(1)
        self.step = 0
        self.cutter.prefill(0, self.ws[S_XT, 0] - self.ws[S_XW, 0], self.ws[S_XT, 1] - self.ws[S_XW, 1])

    def initial_row(self) -> np.ndarray:
        out = np.zeros((1, self.width))
        p0, _, _ = base_motion(0.0, self.robot.trajectory)
        record_row(out, 0, 0.0, self.rs, self.ws, p0, self.fc, 0.0, self.wp.tool_stiffness, self.wp.tool_damping,
                   self.mounted, self.fs)
        return out

    def advance(self, n: int, out: np.ndarray) -> None:
        r, w, c, f = self.robot, self.wp, self.cutter, self.fixture
        monolithic_advance(self.rs, self.ws, self.step, n, self.dt, r.mass, r.stiffness, r.damping, r.trajectory,
                           *w.args(), c.params, c.psi, c.lagcs, c.lags, c.tipx, c.tipy, c.offs, self.fc, self.misses, out,
                           self.mounted, self.fs, f.mass, f.stiffness, f.damping)
        self.step += n


def search_misses(sc: Scenario, window: int | None = None, chunk: int = 8192) -> int:
    """The chip-crossing misses of the whole scenario, stepped without output; ``window``: the
    search window in samples instead of the one sized from the geometry (to show what a window misses)."""
    mono = Monolithic(sc)
    if window is not None:
        mono.cutter.params[P_SEARCH] = window
    out = np.zeros((chunk, mono.width))
    done = 0
    while done < sc.n_steps:
        n = min(chunk, sc.n_steps - done)
        mono.advance(n, out)
        done += n
    return int(mono.misses[0])


def run(sc: Scenario, out_dir: str | Path, chunk: int = 8192,
        progress: Callable[[int, int], None] | None = None,
        sink: Callable[[np.ndarray], None] | None = None, tally: MonoTally | None = None,
        stride: int = 1) -> MonoResult:
    """Run the whole scenario, streaming ``timeseries.npy`` into ``out_dir`` (and every block of
    rows, in order, to ``sink``: the MCAP recording). A block is computed and written as one (a
    signal meanwhile is raised after it); whatever stops the run, ``tally`` holds what is on disk.
    ``stride``: keep every stride-th row (a fine level of ``cosim reference`` on a coarser grid);
    the peaks are over every step."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tally = tally if tally is not None else MonoTally()
    mono = Monolithic(sc)
    total = sc.n_steps
    if total % stride:
        raise ValueError(f"{total} micro steps are not a whole number of strides of {stride}")
    chunk = -(-chunk // stride) * stride
    buf = np.zeros((chunk, mono.width))
    if len(tally.peaks) != mono.width:
        tally.peaks, tally.names = np.zeros(mono.width), tuple(mono.dtype.names or ())
    tally.start = time.perf_counter()

    def put(block: np.ndarray, kept: np.ndarray) -> None:
        writer.write(kept)
        tally.rows += len(kept)
        if sink is not None:
            sink(block)
        np.maximum(tally.peaks, np.abs(block).max(axis=0), out=tally.peaks)

    with TimeSeriesWriter(out_dir / "timeseries.npy", total // stride + 1, mono.dtype) as writer:
        with interrupts.deferred():
            first = mono.initial_row()
            put(first, first)
        done = 0
        while done < total:
            n = min(chunk, total - done)
            with interrupts.deferred():
                t0 = time.perf_counter()
                mono.advance(n, buf)
                tally.compute_s += time.perf_counter() - t0
                tally.misses = int(mono.misses[0])
                block = buf[:n]
                put(block, block[stride - 1::stride] if stride > 1 else block)
            done += n
            if progress is not None:
                progress(done, total)
    return tally.result()


__all__ = ["Monolithic", "run", "MonoResult", "record_row"]
