"""Master algorithms: how two participants are stepped through a macro step and coupled.

Each algorithm drives participants only through :class:`cosim.participant.Participant`; it does
not know whether they run in this process or behind Zenoh. The partition is the paper's: the
robot's outputs are the workpiece's inputs and the other way round (checked port by port).

- ``Jacobi``: both step at once, each with the other's outputs extrapolated over the step.
- ``GaussSeidel``: the first steps with extrapolated inputs, the second with the first's fresh
  outputs interpolated linearly over the step.
- ``Iterative``: Gauss-Seidel repeated from restored states until two successive iterations
  agree within per-signal tolerances (the paper's scheme), with optional acceleration.
- ``ParallelIterative``: Jacobi repeated from restored states (preCICE's parallel-implicit): both
  step at once on predicted inputs; the fixed point is on the stacked coupling vector of both,
  so an iteration costs one exchange, and IQN-ILS sees both signals.

Every decision an algorithm takes depends only on the outputs it was given, in a fixed order of
floating-point operations: two copies of it fed the same outputs take the same decisions. That is
what lets each participant process run its own copy and exchange outputs directly (cosim.node).
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from dataclasses import dataclass

import numpy as np

from cosim import acceleration
from cosim.jit import njit
from cosim.participant import Participant, Port, port_size
from cosim.scenario import Scenario


class CouplingError(RuntimeError):
    """The coupling cannot go on (ports that do not match, no convergence under ``strict``)."""


class ConvergenceWarning(UserWarning):
    pass


@dataclass(frozen=True)
class CouplingConfig:
    scheme: str
    first: str
    extrapolation: int
    acceleration: str
    relaxation: float
    max_iterations: int
    strict: bool
    iqn_reuse: int
    abs_tol: dict[str, float]  # by port unit
    rel_tol: float
    n_micro: int

    @staticmethod
    def from_scenario(sc: Scenario) -> CouplingConfig:
        c = sc["cosim"]
        return CouplingConfig(
            scheme=c["scheme"], first=c["first"], extrapolation=c["extrapolation"], acceleration=c["acceleration"],
            relaxation=c["relaxation"], max_iterations=c["max_iterations"], strict=c["strict"],
            iqn_reuse=c["iqn_reuse"],
            abs_tol={"m": c["abs_tol_position_m"], "m/s": c["abs_tol_velocity_m_s"], "N": c["abs_tol_force_N"]},
            rel_tol=c["rel_tol"], n_micro=sc.micro_per_macro,
        )


@dataclass
class StepStats:
    iterations: int
    residual: np.ndarray  # per output port of (first, second): max |change| / tolerance; <= 1 is converged
    converged: bool


def extrapolation_coeffs(history: deque[np.ndarray], order: int) -> np.ndarray:
    """Polynomial in s = (t - t_n)/h through the last ``order + 1`` macro-point values (newest
    first in ``history``); lower order while the history is short."""
    order = min(order, len(history) - 1)
    y0 = history[0]
    c = np.empty((order + 1, y0.shape[0]))
    c[0] = y0
    if order == 1:
        np.subtract(y0, history[1], out=c[1])
    elif order == 2:
        y1, y2 = history[1], history[2]
        c[1] = 1.5 * y0 - 2.0 * y1 + 0.5 * y2
        c[2] = 0.5 * y0 - y1 + 0.5 * y2
    return c


def interpolation_coeffs(y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    c = np.empty((2, y0.shape[0]))
    c[0] = y0
    np.subtract(y1, y0, out=c[1])
    return c


def _check_ports(a: Participant, b: Participant) -> None:
    def desc(ports: tuple[Port, ...]) -> str:
        return ", ".join(f"{p.name}[{p.size}] {p.unit}" for p in ports)

    for src, dst in ((a, b), (b, a)):
        if src.outputs != dst.inputs:
            raise CouplingError(f"{src.name} outputs ({desc(src.outputs)}) do not match {dst.name} inputs "
                                f"({desc(dst.inputs)})")
        if src.micro_step != dst.micro_step:
            raise CouplingError(f"{src.name} micro step {src.micro_step} differs from {dst.name} {dst.micro_step}")


@njit(cache=True, error_model="numpy")  # x / 0 gives inf or NaN, as in numpy, not an exception
def port_residuals(out: np.ndarray, offset: int, y: np.ndarray, ref: np.ndarray, tol: np.ndarray, rel: float,
                   starts: np.ndarray) -> float:  # pragma: no cover (compiled)
    """``out[offset + j]``: the largest |y - ref| / (tol + rel |y|) over the components of output
    port j (ports begin at ``starts``); returns the largest of them. A NaN anywhere gives NaN, as
    numpy's ``maximum`` does: the same numbers, in the same order of operations, as
    ``np.maximum.reduceat(np.abs(y - ref) / (tol + rel * np.abs(y)), starts)`` in one call instead
    of eight (this runs on the critical path of every iteration, in every copy of the algorithm)."""
    n = y.shape[0]
    m = starts.shape[0]
    worst = 0.0
    for j in range(m):
        lo = starts[j]
        hi = starts[j + 1] if j + 1 < m else n
        r = abs(y[lo] - ref[lo]) / (tol[lo] + rel * abs(y[lo]))
        for i in range(lo + 1, hi):
            v = abs(y[i] - ref[i]) / (tol[i] + rel * abs(y[i]))
            if r == r and (v != v or v > r):
                r = v
        out[offset + j] = r
        if worst == worst and (r != r or r > worst):
            worst = r
    return worst


def warm_up() -> None:
    """Compile (or load from the cache) the kernel before stepping: not inside a step's deadline."""
    port_residuals(np.zeros(1), 0, np.zeros(1), np.zeros(1), np.ones(1), 0.0, np.zeros(1, np.int64))


def worse(a: float, b: float) -> float:
    """The larger of two residuals, NaN if either is (Python's ``max`` would drop a NaN in front)."""
    return a if (a != a or a > b) else b


class Master:
    """Base: owns simulated time (``step``, in micro steps) and the output histories."""

    def __init__(self, robot: Participant, workpiece: Participant, cfg: CouplingConfig) -> None:
        _check_ports(robot, workpiece)
        self.cfg = cfg
        self.robot = robot
        self.workpiece = workpiece
        self.first, self.second = (robot, workpiece) if cfg.first == "robot" else (workpiece, robot)
        self.step = 0
        self.history: dict[str, deque[np.ndarray]] = {robot.name: deque(maxlen=3), workpiece.name: deque(maxlen=3)}
        self.tolerance = {p.name: self._tol_vector(p) for p in (robot, workpiece)}
        self._port_starts = {p.name: np.cumsum([0] + [port.size for port in p.outputs[:-1]]).astype(np.int64)
                             for p in (robot, workpiece)}
        self.not_converged = 0
        # what a non-iterative step reports: one pass, nothing measured (read-only)
        self._single = StepStats(1, np.zeros(len(robot.outputs) + len(workpiece.outputs)), True)

    def _tol_vector(self, p: Participant) -> np.ndarray:
        return np.concatenate([np.full(port.size, self.cfg.abs_tol[port.unit]) for port in p.outputs])

    def initialize(self) -> None:
        y_r = self.robot.initial_outputs(None)
        y_w = self.workpiece.initial_outputs(y_r)
        self.history[self.robot.name].appendleft(y_r)
        self.history[self.workpiece.name].appendleft(y_w)

    def latest(self, p: Participant) -> np.ndarray:
        return self.history[p.name][0]

    def _accept(self, outputs: dict[str, np.ndarray]) -> None:
        for name, y in outputs.items():
            if not math.isfinite(float(y.sum())):  # any NaN or inf makes the sum non-finite
                raise CouplingError(f"diverged: {name} outputs are not finite at t = "
                                    f"{(self.step + self.cfg.n_micro) * self.robot.micro_step:.6g} s")
            self.history[name].appendleft(y)
        self.step += self.cfg.n_micro

    def _inputs_extrapolated(self, p: Participant) -> np.ndarray:
        other = self.workpiece if p is self.robot else self.robot
        return extrapolation_coeffs(self.history[other.name], self.cfg.extrapolation)

    def _residual(self, out: np.ndarray, offset: int, p: Participant, y: np.ndarray, ref: np.ndarray) -> float:
        """Per output port of p, into ``out[offset:]``: max over components of |y - ref| / (abs_tol +
        rel_tol |y|) (:func:`port_residuals`); returns the largest."""
        return float(port_residuals(out, offset, y, ref, self.tolerance[p.name], self.cfg.rel_tol,
                                    self._port_starts[p.name]))

    def _not_converged(self, k: int, residual: np.ndarray) -> None:
        self.not_converged += 1
        msg = (f"macro step at t = {self.step * self.robot.micro_step:.6g} s not converged after {k} iterations "
               f"(residual / tolerance = {residual.max():.3g})")
        if self.cfg.strict:
            raise CouplingError(msg)
        warnings.warn(msg, ConvergenceWarning, stacklevel=3)

    def advance(self) -> StepStats:
        raise NotImplementedError


class Jacobi(Master):
    def advance(self) -> StepStats:
        n = self.cfg.n_micro
        c_r = self._inputs_extrapolated(self.robot)
        c_w = self._inputs_extrapolated(self.workpiece)
        self.robot.begin_step(self.step, n, c_r)
        self.workpiece.begin_step(self.step, n, c_w)
        y_r = self.robot.end_step()
        y_w = self.workpiece.end_step()
        self._accept({self.robot.name: y_r, self.workpiece.name: y_w})
        return self._single


class GaussSeidel(Master):
    def advance(self) -> StepStats:
        n = self.cfg.n_micro
        y1 = self.first.step(self.step, n, self._inputs_extrapolated(self.first))
        y2 = self.second.step(self.step, n, interpolation_coeffs(self.latest(self.first), y1))
        self._accept({self.first.name: y1, self.second.name: y2})
        return self._single


class Iterative(Master):
    """Repeat the Gauss-Seidel step from restored states until the input of the first participant
    (x, the second's output at t + h) and the first's own outputs both stop changing."""

    def __init__(self, robot: Participant, workpiece: Participant, cfg: CouplingConfig) -> None:
        super().__init__(robot, workpiece, cfg)
        scale = self.tolerance[self.second.name]
        self.acc = acceleration.make(cfg.acceleration, scale, cfg.relaxation, cfg.iqn_reuse)

    def advance(self) -> StepStats:
        cfg = self.cfg
        n = cfg.n_micro
        first, second = self.first, self.second
        first.save()
        second.save()
        self.acc.start_step()
        coeffs = self._inputs_extrapolated(first)
        x = coeffs.sum(axis=0)  # the first's input at s = 1
        start_second = self.latest(second)
        start_first = self.latest(first)
        y1_prev: np.ndarray | None = None
        n_first = len(first.outputs)
        n_ports = n_first + len(second.outputs)
        residual = np.full(n_ports, np.inf)
        converged = False
        k = 0
        while True:
            y1 = first.step(self.step, n, coeffs)
            y2 = second.step(self.step, n, interpolation_coeffs(start_first, y1))
            k += 1
            residual = np.zeros(n_ports)  # (first's ports, second's): kept in the step's stats
            worst = self._residual(residual, n_first, second, y2, x)
            if y1_prev is not None:
                worst = worse(self._residual(residual, 0, first, y1, y1_prev), worst)
            if worst <= 1.0:
                converged = True
                break
            if k >= cfg.max_iterations:
                break
            if not math.isfinite(worst):  # the largest is finite only if all are
                break
            x = self.acc.update(x, y2)
            y1_prev = y1
            first.restore()
            second.restore()
            coeffs = interpolation_coeffs(start_second, x)
        if not converged:
            self._not_converged(k, residual)
        self._accept({first.name: y1, second.name: y2})
        return StepStats(k, residual, converged)


class ParallelIterative(Master):
    """Repeat the Jacobi step from restored states until each participant's outputs match the
    inputs the other was given (the predictions at t + h) within per-signal tolerances. The
    predictions of both signals form one vector, updated by the acceleration as a whole."""

    def __init__(self, robot: Participant, workpiece: Participant, cfg: CouplingConfig) -> None:
        super().__init__(robot, workpiece, cfg)
        self.order = (self.first, self.second)
        scale = np.concatenate([self.tolerance[p.name] for p in self.order])
        self.acc = acceleration.make(cfg.acceleration, scale, cfg.relaxation, cfg.iqn_reuse)
        self.split = port_size(self.first.outputs)

    def advance(self) -> StepStats:
        cfg = self.cfg
        n = cfg.n_micro
        a, b = self.order
        a.save()
        b.save()
        self.acc.start_step()
        c_a = self._inputs_extrapolated(a)  # a's inputs: b's outputs, predicted
        c_b = self._inputs_extrapolated(b)
        x = np.concatenate([c_b.sum(axis=0), c_a.sum(axis=0)])  # predictions of (a's, b's) outputs at s = 1
        start_a, start_b = self.latest(a), self.latest(b)
        n_a = len(a.outputs)
        n_ports = n_a + len(b.outputs)
        residual = np.full(n_ports, np.inf)
        converged = False
        k = 0
        while True:
            a.begin_step(self.step, n, c_a)
            b.begin_step(self.step, n, c_b)
            y_a = a.end_step()
            y_b = b.end_step()
            k += 1
            y = np.concatenate([y_a, y_b])
            residual = np.empty(n_ports)
            worst = worse(self._residual(residual, 0, a, y_a, x[:self.split]),
                          self._residual(residual, n_a, b, y_b, x[self.split:]))
            if worst <= 1.0:
                converged = True
                break
            if k >= cfg.max_iterations or not math.isfinite(worst):
                break
            x = self.acc.update(x, y)
            a.restore()
            b.restore()
            c_a = interpolation_coeffs(start_b, x[self.split:])
            c_b = interpolation_coeffs(start_a, x[:self.split])
        if not converged:
            self._not_converged(k, residual)
        self._accept({a.name: y_a, b.name: y_b})
        return StepStats(k, residual, converged)


def make(robot: Participant, workpiece: Participant, cfg: CouplingConfig) -> Master:
    if cfg.scheme in ("iterative", "parallel-iterative"):
        warm_up()
    cls = {"jacobi": Jacobi, "gauss-seidel": GaussSeidel, "iterative": Iterative,
           "parallel-iterative": ParallelIterative}[cfg.scheme]
    return cls(robot, workpiece, cfg)


__all__ = ["CouplingConfig", "Master", "Jacobi", "GaussSeidel", "Iterative", "ParallelIterative", "StepStats", "make",
           "port_size",
           "extrapolation_coeffs", "interpolation_coeffs", "CouplingError", "ConvergenceWarning"]
