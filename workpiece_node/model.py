"""Workpiece subsystem: tool tip and workpiece masses, and the cutting force between them.

Per axis (SI):

    m_t a_t = k_c (x_r - x_t) + d_c (v_r - v_t) + Fc        tool tip, hung on the robot's spindle
    m_w a_w = -k_w x_w - d_w v_w - Fc                       workpiece on the fixed ground
    F       = k_c (x_t - x_r) + d_c (v_t - v_r)             returned to the robot (coupling output)

``Fc`` is the force the material applies to the tool (``workpiece_node.cutting``), evaluated on the
tool axis position relative to the workpiece ``x_t - x_w`` (x, y). Inputs: the robot's ``x_r, v_r``.

Mounted on a compliant fixture (``workpiece.mount = "fixture"``) the workpiece's spring and damper
hang on the fixture's ``x_f, v_f`` (two more inputs) instead of the ground, and the force they apply
on the fixture is a second output:

    m_w a_w = k_w (x_f - x_w) + d_w (v_f - v_w) - Fc
    F_m     = k_w (x_w - x_f) + d_w (v_w - v_f)             returned to the fixture

With the fixture at rest at 0 these are the ground mount's equations to the bit (IEEE: 0 - x = -x,
k (-x) = -(k x)); the ground path keeps its own expressions all the same.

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
def mounted_accel(xw, vw, xf, vf, fc, m, k, d):
    """Workpiece on a moving base (the fixture): the robot's form, ``k (p - x) + d (p' - v)``."""
    return (k * (xf - xw) + d * (vf - vw) - fc) / m


@njit(cache=True, inline="always")
def coupling_force(xt, vt, xr, vr, k, d):
    """Force a spring and damper from a mass at ``xt, vt`` to its base at ``xr, vr`` apply on the
    base: the tool's on the robot, the mounted workpiece's on the fixture."""
    return k * (xt - xr) + d * (vt - vr)


@njit(cache=True, inline="always")
def taylor(x, v, a, dt):
    """Second-order prediction of a position one step ahead, from the start-of-step state only."""
    return x + dt * v + 0.5 * dt * dt * a


@njit(cache=True)
def workpiece_advance(state, step, n, dt, mt, kc, dc, mw, kw, dw, cp, psi, lagcs, lags, tipx, tipy, offs, u_poly,
                      force_out, fc_buf, work, misses, mounted, mount_out):
    """Advance ``state`` (5x3, rows S_*) by n micro steps from sample ``step``; the robot's
    position and velocity over the macro step are ``u_poly`` (ncoef x 6: x_r then v_r, in
    s = (t - t0)/(n dt)). Writes the coupling force at the end of the step to ``force_out``, the
    last cutting force to ``fc_buf`` and the work of the coupling force along the robot's velocity
    as received (trapezoidal) to ``work[0]``; ``misses[0]`` accumulates chip-search misses.

    ``mounted``: the workpiece hangs on the fixture, whose position and velocity are columns 6..11
    of ``u_poly`` (ncoef x 12); the force on the fixture at the end of the step goes to
    ``mount_out`` and its work along the fixture's velocity as received is added to ``work[0]``
    (the work at both interfaces, as this side saw it). Not mounted: ``mount_out`` is untouched."""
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
            if mounted:
                aw0 = mounted_accel(state[S_XW, ax], state[S_VW, ax], eval_poly(u_poly, s0, 6 + ax),
                                    eval_poly(u_poly, s0, 9 + ax), state[S_FC, ax], mw[ax], kw[ax], dw[ax])
            else:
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
            if mounted:
                # m_w a1 = k_w (x_f1 - x1) + d_w (v_f1 - v1) - Fc1 with x1, v1 written through a1:
                # the base's end-of-step values on the right-hand side, the ground's effective mass
                xf0 = eval_poly(u_poly, s0, 6 + ax)
                vf0 = eval_poly(u_poly, s0, 9 + ax)
                xf1 = eval_poly(u_poly, s1, 6 + ax)
                vf1 = eval_poly(u_poly, s1, 9 + ax)
                fm0 = coupling_force(xw, vw, xf0, vf0, kw[ax], dw[ax])
                aw0 = mounted_accel(xw, vw, xf0, vf0, fc0, mw[ax], kw[ax], dw[ax])
                xp, vp = predict(xw, vw, aw0, dt)
                aw1 = (kw[ax] * (xf1 - xp) + dw[ax] * (vf1 - vp) - fc1) / effective_mass(mw[ax], dw[ax], kw[ax], dt)
                state[S_XW, ax], state[S_VW, ax] = correct(xp, vp, aw1, dt)
                fm1 = coupling_force(state[S_XW, ax], state[S_VW, ax], xf1, vf1, kw[ax], dw[ax])
                w += 0.5 * dt * (fm0 * vf0 + fm1 * vf1)
                if i == n - 1:
                    mount_out[ax] = fm1
            else:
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


@njit(cache=True)
def workpiece_observe(out, state, last_input, coeffs, take_coeffs, fc, force, omega, step_index, dt):
    """The observed columns (``WorkpieceParticipant.columns``, in that order) into ``out``. With
    ``take_coeffs``, the inputs at the end of the step just taken (its input polynomial at s = 1:
    the coefficients summed, row after row as numpy's ``sum(axis=0)`` adds them) go to
    ``last_input`` first. One call instead of seven numpy ones: it runs after every turn of the
    participant that is the critical path of a distributed step (bench/turn_profile.py)."""
    if take_coeffs:
        for j in range(last_input.shape[0]):
            v = coeffs[0, j]
            for i in range(1, coeffs.shape[0]):
                v += coeffs[i, j]
            last_input[j] = v
    for ax in range(3):
        out[ax] = state[S_XW, ax]
        out[3 + ax] = state[S_XT, ax] - last_input[ax]
        out[6 + ax] = fc[ax]
        out[9 + ax] = force[ax]
    out[12] = (omega * step_index * dt) % (2.0 * np.pi)
    out[13] = fc[3]


def initial_state(robot_position: np.ndarray) -> np.ndarray:
    """Tool tip at the robot's spindle point (spring relaxed), workpiece at rest, no force."""
    s = np.zeros((5, 3))
    s[S_XT] = robot_position
    return s


__all__ = ["WorkpieceParams", "workpiece_advance", "initial_state", "tool_accel", "workpiece_accel",
           "mounted_accel", "coupling_force", "taylor"]
