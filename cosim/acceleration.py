"""Iteration acceleration for the fixed point x = H(x) of one macro step.

``x`` is the coupling input of the participant that steps first, at the end of the step;
``H(x)`` is what the second participant returns for it. Each method maps (x_k, H(x_k)) to
x_{k+1}. Residuals are scaled per component (by the absolute tolerance of its signal) so that
forces, positions and velocities weigh alike.
"""

from __future__ import annotations

import numpy as np


class Acceleration:
    name = "none"

    def __init__(self, scale: np.ndarray, omega: float = 1.0) -> None:
        self.scale = scale
        self.omega = omega

    def start_step(self) -> None:
        """Called before the first iteration of every macro step."""

    def update(self, x: np.ndarray, hx: np.ndarray) -> np.ndarray:
        return hx


class ConstantRelaxation(Acceleration):
    name = "constant"

    def update(self, x: np.ndarray, hx: np.ndarray) -> np.ndarray:
        return x + self.omega * (hx - x)


class Aitken(Acceleration):
    """Dynamic relaxation (Irons and Tuck): omega_k = -omega_{k-1} r_{k-1}.(r_k - r_{k-1}) / |r_k - r_{k-1}|^2,
    restarted at the initial factor every macro step."""

    name = "aitken"

    def start_step(self) -> None:
        self._prev: np.ndarray | None = None
        self._w = self.omega

    def update(self, x: np.ndarray, hx: np.ndarray) -> np.ndarray:
        r = (hx - x) / self.scale
        if self._prev is not None:
            dr = r - self._prev
            den = float(dr @ dr)
            if den > 0.0:
                self._w = -self._w * float(self._prev @ dr) / den
        self._prev = r
        return x + self._w * (hx - x)


class IQNILS(Acceleration):
    """Interface quasi-Newton with an inverse Jacobian from least squares (Degroote et al. 2009),
    as preCICE implements it, for a lumped vector: x_{k+1} = H(x_k) + W alpha with
    alpha = argmin |V alpha + r_k|, V and W the differences of residuals and of H over the
    iterations of this step and of the ``reuse`` previous steps. First iteration: relaxation."""

    name = "iqn-ils"

    def __init__(self, scale: np.ndarray, omega: float = 0.5, reuse: int = 0) -> None:
        super().__init__(scale, omega)
        self.reuse = reuse
        self._old: list[tuple[np.ndarray, np.ndarray]] = []  # (V, W) of previous steps

    def start_step(self) -> None:
        if getattr(self, "_v", None) and self.reuse > 0:
            self._old.append((np.column_stack(self._v), np.column_stack(self._w)))
            self._old = self._old[-self.reuse :]
        self._v: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def update(self, x: np.ndarray, hx: np.ndarray) -> np.ndarray:
        r = (hx - x) / self.scale
        hs = hx / self.scale
        if self._prev is not None:
            self._v.append(r - self._prev[0])
            self._w.append(hs - self._prev[1])
        self._prev = (r, hs)
        cols_v = list(self._v)
        cols_w = list(self._w)
        for v_old, w_old in reversed(self._old):
            cols_v += list(v_old.T)
            cols_w += list(w_old.T)
        if not cols_v:
            return x + self.omega * (hx - x)
        v = np.column_stack(cols_v)
        w = np.column_stack(cols_w)
        alpha, *_ = np.linalg.lstsq(v, -r, rcond=1e-12)
        return hx + (w @ alpha) * self.scale


def make(name: str, scale: np.ndarray, omega: float, reuse: int) -> Acceleration:
    if name == "none":
        return Acceleration(scale)
    if name == "constant":
        return ConstantRelaxation(scale, omega)
    if name == "aitken":
        return Aitken(scale, omega)
    if name == "iqn-ils":
        return IQNILS(scale, omega, reuse)
    raise ValueError(f"cosim.acceleration = {name!r}: expected none, constant, aitken or iqn-ils")
