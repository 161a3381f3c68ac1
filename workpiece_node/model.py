"""Workpiece subsystem: tool tip and workpiece masses, and the cutting force between them.

Per axis (SI):

    m_t a_t = k_c (x_r - x_t) + d_c (v_r - v_t) + Fc        tool tip, hung on the robot's spindle
    m_w a_w = -k_w x_w - d_w v_w - Fc                       workpiece on the fixed ground
    F       = k_c (x_t - x_r) + d_c (v_t - v_r)             returned to the robot (coupling output)

``Fc`` is the force the material applies to the tool (``workpiece_node.cutting``), evaluated on the
tool axis position relative to the workpiece ``x_t - x_w`` (x, y). Inputs: the robot's ``x_r, v_r``.

Time stepping: Newmark average acceleration for the linear part with ``Fc`` at both ends of the
step; ``Fc`` at the end of the step is evaluated once, at the second-order Taylor prediction of the
relative position (``x + dt v + dt^2/2 a``), which depends only on the state at the start of the
step. Both harnesses (monolithic and co-simulated) do exactly this, so they solve the same
discrete equations. Pure numerics: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cosim.jit import njit
from cosim.newmark import correct, effective_mass, predict
from cosim.poly import eval_poly
from workpiece_node.cutting import commit_tips, cutting_force

if TYPE_CHECKING:
    from cosim.scenario import Scenario

# Rows of the workpiece state (5 x 3).
S_XT, S_VT, S_XW, S_VW, S_FC = 0, 1, 2, 3, 4


@dataclass
class WorkpieceParams:
    tool_mass: np.ndarray  # tool tip: half the tool mass [kg]
    tool_stiffness: np.ndarray
    tool_damping: np.ndarray
    mass: np.ndarray  # workpiece [kg]
    stiffness: np.ndarray
    damping: np.ndarray

    @staticmethod
    def from_scenario(sc: Scenario) -> WorkpieceParams:
        tool, wp = sc["tool"], sc["workpiece"]
        mt = np.full(3, sc.tool_tip_mass)
        kc = np.asarray(tool["stiffness_N_mm"], dtype=float) * 1e3
        dc = 2.0 * np.asarray(tool["damping_ratio"], dtype=float) * np.sqrt(kc * mt)
        mw = np.full(3, float(wp["mass_kg"]))
        kw = np.asarray(wp["stiffness_N_mm"], dtype=float) * 1e3
        dw = 2.0 * np.asarray(wp["damping_ratio"], dtype=float) * np.sqrt(kw * mw)
        return WorkpieceParams(mt, kc, dc, mw, kw, dw)

    def args(self) -> tuple[np.ndarray, ...]:
        return (self.tool_mass, self.tool_stiffness, self.tool_damping, self.mass, self.stiffness, self.damping)


@njit(cache=True, inline="always")
def tool_accel(xt, vt, xr, vr, fc, m, k, d):
    return (k * (xr - xt) + d * (vr - vt) + fc) / m


@njit(cache=True, inline="always")
def workpiece_accel(xw, vw, fc, m, k, d):
    return (-k * xw - d * vw - fc) / m


@njit(cache=True, inline="always")
def coupling_force(xt, vt, xr, vr, k, d):
    """Force the tool applies on the robot."""
    return k * (xt - xr) + d * (vt - vr)


@njit(cache=True, inline="always")
def taylor(x, v, a, dt):
    """Second-order prediction of a position one step ahead, from the start-of-step state only."""
    return x + dt * v + 0.5 * dt * dt * a


@njit(cache=True)
def workpiece_advance(state, step, n, dt, mt, kc, dc, mw, kw, dw, cp, psi, lagcs, lags, tipx, tipy, offs, u_poly,
                      force_out, fc_buf, work, misses):
    """Advance ``state`` (5x3, rows S_*) by n micro steps from sample ``step``; the robot's
    position and velocity over the macro step are ``u_poly`` (ncoef x 6: x_r then v_r, in
    s = (t - t0)/(n dt)). Writes the coupling force at the end of the step to ``force_out``, the
    last cutting force to ``fc_buf`` and the work of the coupling force along the robot's velocity
    as received (trapezoidal) to ``work[0]``; ``misses[0]`` accumulates chip-search misses."""
    w = 0.0
    for i in range(n):
        s0 = i / n
        s1 = (i + 1) / n
        cx = 0.0
        cy = 0.0
        for ax in range(2):
            xr0 = eval_poly(u_poly, s0, ax)
            vr0 = eval_poly(u_poly, s0, 3 + ax)
            at0 = tool_accel(state[S_XT, ax], state[S_VT, ax], xr0, vr0, state[S_FC, ax], mt[ax], kc[ax], dc[ax])
            aw0 = workpiece_accel(state[S_XW, ax], state[S_VW, ax], state[S_FC, ax], mw[ax], kw[ax], dw[ax])
            rel = taylor(state[S_XT, ax], state[S_VT, ax], at0, dt) - taylor(state[S_XW, ax], state[S_VW, ax], aw0, dt)
            if ax == 0:
                cx = rel
            else:
                cy = rel
        cutting_force(cx, cy, step + i, dt, cp, psi, lagcs, lags, tipx, tipy, offs, fc_buf)
        misses[0] += fc_buf[4]
        for ax in range(3):
            xr0 = eval_poly(u_poly, s0, ax)
            vr0 = eval_poly(u_poly, s0, 3 + ax)
            xr1 = eval_poly(u_poly, s1, ax)
            vr1 = eval_poly(u_poly, s1, 3 + ax)
            fc0 = state[S_FC, ax]
            fc1 = fc_buf[ax]
            xt, vt = state[S_XT, ax], state[S_VT, ax]
            f0 = coupling_force(xt, vt, xr0, vr0, kc[ax], dc[ax])
            at0 = tool_accel(xt, vt, xr0, vr0, fc0, mt[ax], kc[ax], dc[ax])
            xp, vp = predict(xt, vt, at0, dt)
            at1 = (kc[ax] * (xr1 - xp) + dc[ax] * (vr1 - vp) + fc1) / effective_mass(mt[ax], dc[ax], kc[ax], dt)
            state[S_XT, ax], state[S_VT, ax] = correct(xp, vp, at1, dt)
            xw, vw = state[S_XW, ax], state[S_VW, ax]
            aw0 = workpiece_accel(xw, vw, fc0, mw[ax], kw[ax], dw[ax])
            xp, vp = predict(xw, vw, aw0, dt)
            aw1 = (-kw[ax] * xp - dw[ax] * vp - fc1) / effective_mass(mw[ax], dw[ax], kw[ax], dt)
            state[S_XW, ax], state[S_VW, ax] = correct(xp, vp, aw1, dt)
            state[S_FC, ax] = fc1
            f1 = coupling_force(state[S_XT, ax], state[S_VT, ax], xr1, vr1, kc[ax], dc[ax])
            w += 0.5 * dt * (f0 * vr0 + f1 * vr1)
            if i == n - 1:
                force_out[ax] = f1
        commit_tips(state[S_XT, 0] - state[S_XW, 0], state[S_XT, 1] - state[S_XW, 1], step + i, tipx, tipy, offs)
    work[0] = w


def initial_state(robot_position: np.ndarray) -> np.ndarray:
    """Tool tip at the robot's spindle point (spring relaxed), workpiece at rest, no force."""
    s = np.zeros((5, 3))
    s[S_XT] = robot_position
    return s


__all__ = ["WorkpieceParams", "workpiece_advance", "initial_state", "tool_accel", "workpiece_accel",
           "coupling_force", "taylor"]
