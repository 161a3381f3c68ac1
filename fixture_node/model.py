"""Fixture subsystem: the fixture and table under the workpiece, a point mass on a spring and
damper to the fixed ground, per axis (SI):

    m_f a_f = -k_f x_f - d_f v_f + F_m

``F_m`` is the force the workpiece's mount applies on the fixture (the coupling input,
``k_w (x_w - x_f) + d_w (v_w - v_f)``); ``x_f, v_f`` are the outputs, the base the workpiece's
spring and damper hang on when ``workpiece.mount = "fixture"``. At rest at 0 at t = 0 (springs
relaxed, no gravity). Newmark average acceleration per micro step with the input at both ends of
the step, like every subsystem. Pure numerics: no I/O.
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


@dataclass
class FixtureParams:
    mass: np.ndarray  # [kg] per axis
    stiffness: np.ndarray  # [N/m] to the ground
    damping: np.ndarray  # [N s/m]

    @staticmethod
    def from_scenario(sc: Scenario) -> FixtureParams:
        f = sc["fixture"]
        m = np.full(3, float(f["mass_kg"]))
        k = np.asarray(f["stiffness_N_mm"], dtype=float) * 1e3
        d = 2.0 * np.asarray(f["damping_ratio"], dtype=float) * np.sqrt(k * m)
        return FixtureParams(m, k, d)


@njit(cache=True, inline="always")
def fixture_accel(x, v, force, m, k, d):
    return (-k * x - d * v + force) / m


@njit(cache=True)
def fixture_advance(state, step, n, dt, m, k, d, force_poly, work):
    """Advance ``state`` = [[x], [v]] (2x3) by n micro steps from sample ``step`` (the fixture is
    time-invariant: ``step`` only names where the state is); the mount's force over the macro step
    is the polynomial ``force_poly`` (ncoef x 3) in s = (t - t0)/(n dt). ``work[0]`` receives the
    work of that force on the fixture over the step (trapezoidal)."""
    w = 0.0
    for i in range(n):
        s0 = i / n
        s1 = (i + 1) / n
        for ax in range(3):
            x = state[0, ax]
            v = state[1, ax]
            f0 = eval_poly(force_poly, s0, ax)
            f1 = eval_poly(force_poly, s1, ax)
            a0 = fixture_accel(x, v, f0, m[ax], k[ax], d[ax])
            xp, vp = predict(x, v, a0, dt)
            a1 = (-k[ax] * xp - d[ax] * vp + f1) / effective_mass(m[ax], d[ax], k[ax], dt)
            state[0, ax], state[1, ax] = correct(xp, vp, a1, dt)
            w += 0.5 * dt * (f0 * v + f1 * state[1, ax])
    work[0] = w


def initial_state() -> np.ndarray:
    """At rest on its relaxed spring."""
    return np.zeros((2, 3))


__all__ = ["FixtureParams", "fixture_accel", "fixture_advance", "initial_state"]
