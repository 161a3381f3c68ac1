"""Robot subsystem: a point mass on a spring/damper to the commanded base motion, per axis.

    m_r a_r = k_r (p(t) - x_r) + d_r (p'(t) - v_r) + F

``m_r`` is the robot mass plus half the tool mass; ``F`` is the force the tool applies on the robot
(the coupling input); ``x_r, v_r`` are the outputs. ``p(t)`` moves along +x with a triangular
acceleration profile (continuous acceleration, smooth velocity) up to the feed speed, cruises, and
ramps back to rest; y and z stay at 0. Pure numerics: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cosim.jit import njit
from cosim.newmark import correct, effective_mass, predict
from cosim.poly import eval_poly

if TYPE_CHECKING:
    from cosim.scenario import Scenario

# Layout of the trajectory vector.
T_X0, T_T0, T_RAMP, T_CRUISE, T_V = 0, 1, 2, 3, 4


@dataclass
class RobotParams:
    mass: np.ndarray  # [kg] per axis
    stiffness: np.ndarray  # [N/m]
    damping: np.ndarray  # [N s/m]
    trajectory: np.ndarray  # float64[5], see T_*

    @staticmethod
    def from_scenario(sc: Scenario) -> RobotParams:
        r, tr = sc["robot"], sc["trajectory"]
        m = np.full(3, r["mass_kg"] + sc.tool_tip_mass)  # the spindle's half of the tool: as much as the tip's
        k = np.asarray(r["stiffness_N_mm"], dtype=float) * 1e3
        d = 2.0 * np.asarray(r["damping_ratio"], dtype=float) * np.sqrt(k * m)
        traj = np.array([tr["start_x_mm"] * 1e-3, tr["start_time_s"], tr["ramp_time_s"], tr["cruise_time_s"],
                         sc.feed_speed])
        return RobotParams(m, k, d, traj)


@njit(cache=True)
def _ramp(s, duration, speed):
    """Distance, velocity, acceleration at time s into a ramp from rest to ``speed`` whose
    acceleration is a triangle of base ``duration`` (peak 2 speed / duration at mid-ramp)."""
    a_pk = 2.0 * speed / duration
    tau = s / duration
    if tau <= 0.5:
        return a_pk * duration * duration * tau**3 / 3.0, a_pk * duration * tau * tau, 2.0 * a_pk * tau
    u = 1.0 - tau
    x = speed * duration * (tau - 0.5) + a_pk * duration * duration * u**3 / 3.0
    return x, speed - a_pk * duration * u * u, 2.0 * a_pk * u


@njit(cache=True)
def base_motion(t, traj):
    """Commanded base position, velocity and acceleration along x at time t."""
    x0 = traj[T_X0]
    ramp = traj[T_RAMP]
    cruise = traj[T_CRUISE]
    v = traj[T_V]
    s = t - traj[T_T0]
    if s <= 0.0:
        return x0, 0.0, 0.0
    if s < ramp:
        d, vel, acc = _ramp(s, ramp, v)
        return x0 + d, vel, acc
    s -= ramp
    if s < cruise:
        return x0 + 0.5 * v * ramp + v * s, v, 0.0
    s -= cruise
    if s < ramp:
        d, vel, acc = _ramp(s, ramp, v)
        return x0 + 0.5 * v * ramp + v * cruise + v * s - d, v - vel, -acc
    return x0 + v * ramp + v * cruise, 0.0, 0.0


@njit(cache=True)
def robot_observe(out, state, t, traj):
    """The observed columns (``RobotParticipant.columns``) at time t into ``out``: the robot's
    deflection from the commanded base (q1-q3), the base (q4-q6), the velocity. One call: it runs
    after every turn of a distributed step."""
    base = base_motion(t, traj)[0]
    out[0] = state[0, 0] - base
    out[1] = state[0, 1]
    out[2] = state[0, 2]
    out[3] = base
    out[4] = 0.0
    out[5] = 0.0
    for ax in range(3):
        out[6 + ax] = state[1, ax]


def trajectory_end(traj: np.ndarray) -> float:
    """Time at which the base is back at rest."""
    return float(traj[T_T0] + 2 * traj[T_RAMP] + traj[T_CRUISE])


@njit(cache=True, inline="always")
def robot_accel(x, v, p, pd, force, m, k, d):
    return (k * (p - x) + d * (pd - v) + force) / m


@njit(cache=True)
def robot_advance(state, step, n, dt, m, k, d, traj, force_poly, work):
    """Advance ``state`` = [[x], [v]] (2x3) by n micro steps from sample ``step``; the coupling
    force over the macro step is the polynomial ``force_poly`` (ncoef x 3) in s = (t - t0)/(n dt).
    ``work[0]`` receives the work of that force on the robot over the step (trapezoidal)."""
    w = 0.0
    for i in range(n):
        t0 = (step + i) * dt
        s0 = i / n
        s1 = (i + 1) / n
        p0, pd0, _ = base_motion(t0, traj)
        p1, pd1, _ = base_motion((step + i + 1) * dt, traj)
        for ax in range(3):
            b0 = p0 if ax == 0 else 0.0
            bd0 = pd0 if ax == 0 else 0.0
            b1 = p1 if ax == 0 else 0.0
            bd1 = pd1 if ax == 0 else 0.0
            x = state[0, ax]
            v = state[1, ax]
            f0 = eval_poly(force_poly, s0, ax)
            f1 = eval_poly(force_poly, s1, ax)
            a0 = robot_accel(x, v, b0, bd0, f0, m[ax], k[ax], d[ax])
            xp, vp = predict(x, v, a0, dt)
            a1 = (k[ax] * (b1 - xp) + d[ax] * (bd1 - vp) + f1) / effective_mass(m[ax], d[ax], k[ax], dt)
            state[0, ax], state[1, ax] = correct(xp, vp, a1, dt)
            w += 0.5 * dt * (f0 * v + f1 * state[1, ax])
    work[0] = w


def initial_state(params: RobotParams) -> np.ndarray:
    """At rest on the commanded base (springs relaxed, no gravity)."""
    s = np.zeros((2, 3))
    s[0, 0] = params.trajectory[T_X0]
    return s


def commanded(t: np.ndarray, traj: np.ndarray) -> np.ndarray:
    """Vectorised base motion for plots and tests: array (len(t), 3) of x, v, a."""
    return np.array([base_motion(float(ti), traj) for ti in np.atleast_1d(t)])


__all__ = ["RobotParams", "base_motion", "robot_advance", "robot_accel", "initial_state", "commanded",
           "trajectory_end"]
