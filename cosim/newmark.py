"""Newmark average-acceleration (implicit trapezoidal) step, shared by every harness.

For ``m a + d v + k x = f`` with ``beta = 1/4``, ``gamma = 1/2``:

    x1 = x0 + dt v0 + dt^2/4 (a0 + a1),   v1 = v0 + dt/2 (a0 + a1)

A-stable and second order. Every subsystem and the monolithic reference use these same helpers,
with the coupling values taken at both ends of the step, so that a converged co-simulation at
h = micro step solves exactly the discrete equations the monolithic reference solves.
"""

from cosim.jit import njit

BETA = 0.25
GAMMA = 0.5


@njit(cache=True, inline="always")
def predict(x0, v0, a0, dt):
    """The parts of x1, v1 that do not depend on a1."""
    return x0 + dt * v0 + BETA * dt * dt * a0, v0 + GAMMA * dt * a0


@njit(cache=True, inline="always")
def correct(xp, vp, a1, dt):
    return xp + BETA * dt * dt * a1, vp + GAMMA * dt * a1


@njit(cache=True, inline="always")
def effective_mass(m, d, k, dt):
    """Coefficient of a1 once x1 and v1 are written through it."""
    return m + GAMMA * dt * d + BETA * dt * dt * k
