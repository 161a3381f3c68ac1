"""Master algorithms: how the participants are stepped through a macro step and coupled.

Each algorithm drives participants only through :class:`cosim.participant.Participant`; it does
not know whether they run in this process or behind Zenoh. Who feeds whom is a
:class:`cosim.coupling.Wiring` (the paper's partition by default: the robot's outputs are the
workpiece's inputs and the other way round); any number of participants, any connection graph.

- ``Jacobi``: all step at once, each with its sources' outputs extrapolated over the step.
- ``GaussSeidel``: one after the other in the declared order (``cosim.order``); an input from a
  participant that already stepped is its fresh output interpolated linearly over the step, one
  from a participant still to come is extrapolated.
- ``Iterative``: Gauss-Seidel repeated from restored states until the predicted inputs (the
  outputs of the participants that feed someone before them in the order, stacked: the paper's
  case, the workpiece's force) and every other output agree between iterations within
  per-signal tolerances (the paper's scheme), with optional acceleration on the predictions.
- ``ParallelIterative``: Jacobi repeated from restored states (preCICE's parallel-implicit): all
  step at once on predicted inputs; the fixed point is on the stacked outputs of every
  participant that feeds another, so an iteration costs one exchange, and IQN-ILS sees them all.

Every decision an algorithm takes depends only on the outputs it was given, in a fixed order of
floating-point operations: two copies of it fed the same outputs take the same decisions. That is
what lets each participant process run its own copy and exchange outputs directly (cosim.node).
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from cosim import acceleration
from cosim.coupling import Wiring, WiringError
from cosim.jit import njit
from cosim.participant import Participant, port_size
from cosim.poly import at_one
from cosim.scenario import Scenario


class CouplingError(RuntimeError):
    """The coupling cannot go on (ports that do not match, no convergence under ``strict``)."""


class ConvergenceWarning(UserWarning):
    pass


@dataclass(frozen=True)
class CouplingConfig:
    scheme: str
    order: tuple[str, ...]  # who steps first, second ... (gauss-seidel, iterative)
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
            scheme=c["scheme"], order=tuple(sc.order), extrapolation=c["extrapolation"], acceleration=c["acceleration"],
            relaxation=c["relaxation"], max_iterations=c["max_iterations"], strict=c["strict"],
            iqn_reuse=c["iqn_reuse"],
            abs_tol={"m": c["abs_tol_position_m"], "m/s": c["abs_tol_velocity_m_s"], "N": c["abs_tol_force_N"]},
            rel_tol=c["rel_tol"], n_micro=sc.micro_per_macro,
        )


@dataclass
class StepStats:
    iterations: int
    residual: np.ndarray  # per output port of each participant in the order: max |change| / tolerance; <= 1 is converged
    converged: bool


NO_INPUTS = np.zeros((1, 0))  # what a participant that does not take inputs is handed (read-only)
NO_INPUTS.flags.writeable = False


def extrapolation_coeffs(history: deque[np.ndarray], order: int) -> np.ndarray:
    """Polynomial in s = (t - t_n)/h through the last ``order + 1`` macro-point values (newest
    first in ``history``); lower order while the history is short."""
    order = min(order, len(history) - 1)
    y0 = history[0]
    if order == 0:
        return y0[None, :].copy()
    c = np.empty((order + 1, y0.shape[0]))  # filled in place: a returned array costs numba ~0.5 us to box
    _extrapolate(y0, history[1], history[order], order, c)
    return c


@njit(cache=True)
def _extrapolate(y0: np.ndarray, y1: np.ndarray, y2: np.ndarray, order: int, c: np.ndarray) -> None:  # pragma: no cover
    """:func:`extrapolation_coeffs` of order 1 (``y2`` unused) or 2 into ``c`` in one call (every
    copy of the algorithm makes one per source and step), each value in numpy's order of
    operations: ``y0 - y1``; ``1.5 y0 - 2 y1 + 0.5 y2`` and ``0.5 y0 - y1 + 0.5 y2`` from the left."""
    for j in range(y0.shape[0]):
        c[0, j] = y0[j]
        if order == 1:
            c[1, j] = y0[j] - y1[j]
        else:
            c[1, j] = 1.5 * y0[j] - 2.0 * y1[j] + 0.5 * y2[j]
            c[2, j] = 0.5 * y0[j] - y1[j] + 0.5 * y2[j]


def interpolation_coeffs(y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """The line from ``y0`` (s = 0) to ``y1`` (s = 1): rows ``y0`` and ``y1 - y0``."""
    c = np.empty((2, y0.shape[0]))
    _interpolate(y0, y1, c)  # one compiled call: 0.8 us against 1.7 for numpy's three
    return c


@njit(cache=True)
def _interpolate(y0: np.ndarray, y1: np.ndarray, c: np.ndarray) -> None:  # pragma: no cover
    for j in range(y0.shape[0]):
        c[0, j] = y0[j]
        c[1, j] = y1[j] - y0[j]


def _check_steps(participants: Sequence[Participant]) -> None:
    first = participants[0]
    for p in participants[1:]:
        if p.micro_step != first.micro_step:
            raise CouplingError(f"{p.name} micro step {p.micro_step} differs from {first.name} {first.micro_step}")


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
    """Compile (or load from the cache) the kernels before stepping: not inside a step's deadline."""
    port_residuals(np.zeros(1), 0, np.zeros(1), np.zeros(1), np.ones(1), 0.0, np.zeros(1, np.int64))
    _extrapolate(np.zeros(1), np.zeros(1), np.zeros(1), 1, np.zeros((2, 1)))
    _interpolate(np.zeros(1), np.zeros(1), np.zeros((2, 1)))


def worse(a: float, b: float) -> float:
    """The larger of two residuals, NaN if either is (Python's ``max`` would drop a NaN in front)."""
    return a if (a != a or a > b) else b


class Master:
    """Base: owns simulated time (``step``, in micro steps) and the output histories."""

    def __init__(self, participants: Sequence[Participant], cfg: CouplingConfig, wiring: Wiring | None = None) -> None:
        self.participants = tuple(participants)
        _check_steps(self.participants)
        try:
            self.wiring = wiring if wiring is not None else Wiring(self.participants)
        except WiringError as exc:
            raise CouplingError(str(exc)) from None
        self.cfg = cfg
        by = {p.name: p for p in self.participants}
        order = [n for n in cfg.order if n in by]
        order += [p.name for p in self.participants if p.name not in order]
        self.order = tuple(by[n] for n in order)  # who steps first, second ... (gauss-seidel, iterative)
        self.micro_step = self.participants[0].micro_step
        self.step = 0
        self.history: dict[str, deque[np.ndarray]] = {p.name: deque(maxlen=3) for p in self.participants}
        self.tolerance = {p.name: self._tol_vector(p) for p in self.participants}
        self._port_starts = {p.name: np.cumsum([0] + [port.size for port in p.outputs[:-1]]).astype(np.int64)
                             for p in self.participants}
        self.n_ports = sum(len(p.outputs) for p in self.order)
        self.offsets = dict(zip([p.name for p in self.order],
                                np.cumsum([0] + [len(p.outputs) for p in self.order[:-1]]).tolist(), strict=True))
        # (participant, name, the one source that feeds all its inputs in order or None), declared
        # and stepping order: the paper's pair takes the short way, no assembly of inputs
        self._plan = [(p, p.name, self.wiring.whole[p.name], p.takes_inputs) for p in self.participants]
        # the sources whose extrapolation some participant here takes (a jacobi step makes no other)
        self._taken = tuple(s for s in self.wiring.feeding
                            if any(p.takes_inputs and s in self.wiring.sources[p.name] for p in self.participants))
        # a sweep in the order begins each participant as soon as the ones before it that feed it
        # have ended, not all the ones before it: two that do not feed each other step at once
        # (a hop less per sweep on the data plane); the values are the same either way
        at = {p.name: i for i, p in enumerate(self.order)}
        self._sweep_plan = [(p, p.name, self.wiring.whole[p.name],
                             [q for q in self.order if at[q.name] < at[p.name] and q.name in self.wiring.sources[p.name]],
                             p.takes_inputs)
                            for p in self.order]
        ends: list[str] = []
        for _, _, _, needs, _ in self._sweep_plan:
            ends += [q.name for q in needs if q.name not in ends]
        ends += [p.name for p in self.order if p.name not in ends]
        self._reorder = ends != [p.name for p in self.order]  # the outputs come in another order than the order
        self.not_converged = 0
        # what a non-iterative step reports: one pass, nothing measured (read-only)
        self._single = StepStats(1, np.zeros(self.n_ports), True)

    def _tol_vector(self, p: Participant) -> np.ndarray:
        tol = self.wiring.tolerance
        return np.concatenate([np.full(port.size, tol.get((p.name, port.name), self.cfg.abs_tol.get(port.unit, math.nan)))
                               for port in p.outputs]) if p.outputs else np.zeros(0)

    def _need_tolerances(self, names: Sequence[str]) -> None:
        for name in names:
            p = next(q for q in self.participants if q.name == name)
            for port, lo in zip(p.outputs, self._port_starts[name], strict=True):
                if math.isnan(self.tolerance[name][lo]):
                    raise CouplingError(f"{name}.{port.name} [{port.unit}]: no convergence tolerance for this unit; "
                                        f"give its connection an abs_tol")

    def initialize(self) -> None:
        """Outputs at t = 0 in the declared order, each given its inputs if its sources have theirs."""
        known: dict[str, np.ndarray] = {}
        for p in self.participants:
            known[p.name] = p.initial_outputs(self.wiring.initial(p.name, known))
        for p in self.participants:
            self.history[p.name].appendleft(known[p.name])

    def latest(self, p: Participant) -> np.ndarray:
        return self.history[p.name][0]

    def _accept(self, outputs: dict[str, np.ndarray]) -> None:
        for name, y in outputs.items():
            if not all(map(math.isfinite, y.tolist())):  # 0.2 us against 0.8 for y.sum(): every copy, every step
                raise CouplingError(f"diverged: {name} outputs are not finite at t = "
                                    f"{(self.step + self.cfg.n_micro) * self.micro_step:.6g} s")
            self.history[name].appendleft(y)
        self.step += self.cfg.n_micro

    def _extrapolated(self, source: str) -> np.ndarray:
        return extrapolation_coeffs(self.history[source], self.cfg.extrapolation)

    def _residual(self, out: np.ndarray, offset: int, p: Participant, y: np.ndarray, ref: np.ndarray) -> float:
        """Per output port of p, into ``out[offset:]``: max over components of |y - ref| / (abs_tol +
        rel_tol |y|) (:func:`port_residuals`); returns the largest."""
        return float(port_residuals(out, offset, y, ref, self.tolerance[p.name], self.cfg.rel_tol,
                                    self._port_starts[p.name]))

    def _not_converged(self, k: int, residual: np.ndarray) -> None:
        self.not_converged += 1
        msg = (f"macro step at t = {self.step * self.micro_step:.6g} s not converged after {k} iterations "
               f"(residual / tolerance = {residual.max():.3g})")
        if self.cfg.strict:
            raise CouplingError(msg)
        warnings.warn(msg, ConvergenceWarning, stacklevel=3)

    def advance(self) -> StepStats:
        raise NotImplementedError

    def _sweep(self, step: int, n: int, fresh: dict[str, np.ndarray],
               coeffs: Callable[[str, str | None], np.ndarray]) -> None:
        """One Gauss-Seidel pass in the order, into ``fresh`` (name -> outputs): a participant's
        inputs from one before it are that one's fresh outputs (``coeffs`` reads ``fresh``)."""
        for p, name, whole, needs, takes in self._sweep_plan:
            for q in needs:
                if q.name not in fresh:
                    fresh[q.name] = q.end_step()
            p.begin_step(step, n, coeffs(name, whole) if takes else NO_INPUTS)
        for p in self.order:
            if p.name not in fresh:
                fresh[p.name] = p.end_step()

    def _ordered(self, fresh: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {p.name: fresh[p.name] for p in self.order} if self._reorder else fresh


def _stack(parts: list[np.ndarray]) -> np.ndarray:
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


class Jacobi(Master):
    def advance(self) -> StepStats:
        n = self.cfg.n_micro
        made = {s: self._extrapolated(s) for s in self._taken}
        coeffs = [NO_INPUTS if not takes else made[whole] if whole is not None else
                  self.wiring.inputs(name, made.__getitem__) for _, name, whole, takes in self._plan]
        step = self.step
        for p, c in zip(self.participants, coeffs, strict=True):
            p.begin_step(step, n, c)
        self._accept({p.name: p.end_step() for p in self.participants})
        return self._single


class GaussSeidel(Master):
    def advance(self) -> StepStats:
        n = self.cfg.n_micro
        fresh: dict[str, np.ndarray] = {}

        def of(source: str) -> np.ndarray:
            if source in fresh:
                return interpolation_coeffs(self.history[source][0], fresh[source])
            return self._extrapolated(source)

        step, inputs = self.step, self.wiring.inputs
        self._sweep(step, n, fresh, lambda name, whole: of(whole) if whole is not None else inputs(name, of))
        self._accept(self._ordered(fresh))
        return self._single


class Iterative(Master):
    """Repeat the Gauss-Seidel step from restored states until the predicted inputs (the outputs,
    at t + h, of every participant that feeds one before it in the order: in the paper's case the
    second's, the first's input) and all other outputs stop changing."""

    def __init__(self, participants: Sequence[Participant], cfg: CouplingConfig, wiring: Wiring | None = None) -> None:
        super().__init__(participants, cfg, wiring)
        at = {p.name: i for i, p in enumerate(self.order)}
        lagged = {s for p in self.order for s in self.wiring.sources[p.name] if at[s] >= at[p.name]}
        self.lagged = tuple(p for p in self.order if p.name in lagged)  # their outputs are predicted
        self._need_tolerances([p.name for p in self.participants])
        scale = _stack([self.tolerance[p.name] for p in self.lagged]) if self.lagged else np.zeros(0)
        self.acc = acceleration.make(cfg.acceleration, scale, cfg.relaxation, cfg.iqn_reuse)
        bounds = np.cumsum([0] + [port_size(p.outputs) for p in self.lagged]).tolist()
        self._slices = {p.name: slice(a, b) for p, a, b in zip(self.lagged, bounds[:-1], bounds[1:], strict=True)}
        # the convergence test per participant in the order: against the prediction (its slice of
        # x) if its outputs are predicted, else against the previous iteration's
        self._checks = [(p.name, self.offsets[p.name], self._slices.get(p.name), self.tolerance[p.name],
                         self._port_starts[p.name]) for p in self.order]

    def _part(self, x: np.ndarray, name: str) -> np.ndarray:
        return x if len(self.lagged) == 1 else x[self._slices[name]]

    def advance(self) -> StepStats:
        cfg = self.cfg
        n = cfg.n_micro
        order, lagged = self.order, self.lagged
        for p in order:
            p.save()
        self.acc.start_step()
        predicted = {p.name: self._extrapolated(p.name) for p in lagged}
        x = _stack([at_one(predicted[p.name]) for p in lagged]) if lagged else np.zeros(0)  # at s = 1
        start = {p.name: self.latest(p) for p in order}
        fresh: dict[str, np.ndarray] = {}

        def of(source: str) -> np.ndarray:
            if source in fresh:
                return interpolation_coeffs(start[source], fresh[source])
            return predicted[source]

        previous: dict[str, np.ndarray] | None = None
        converged = False
        k = 0
        single = len(lagged) == 1
        rel = cfg.rel_tol
        inputs = self.wiring.inputs
        step = self.step

        def coeffs(name: str, whole: str | None) -> np.ndarray:
            if whole is None:
                return inputs(name, of)
            if whole in fresh:
                return interpolation_coeffs(start[whole], fresh[whole])
            return predicted[whole]

        while True:
            fresh = {}
            self._sweep(step, n, fresh, coeffs)
            fresh = self._ordered(fresh)
            k += 1
            residual = np.zeros(self.n_ports)  # per output port, in the order: kept in the step's stats
            worst = -math.inf
            for name, offset, part, tol, starts in self._checks:  # Master._residual, unrolled
                if part is not None:
                    ref = x if single else x[part]
                elif previous is not None:
                    ref = previous[name]
                else:
                    continue
                worst = worse(float(port_residuals(residual, offset, fresh[name], ref, tol, rel, starts)), worst)
            if worst <= 1.0:
                converged = True
                break
            if k >= cfg.max_iterations:
                break
            if not math.isfinite(worst):  # the largest is finite only if all are
                break
            x = self.acc.update(x, _stack([fresh[p.name] for p in lagged]))
            previous = fresh
            for p in order:
                p.restore()
            predicted = {p.name: interpolation_coeffs(start[p.name], self._part(x, p.name)) for p in lagged}
        if not converged:
            self._not_converged(k, residual)
        self._accept(fresh)
        return StepStats(k, residual, converged)


class ParallelIterative(Master):
    """Repeat the Jacobi step from restored states until each participant's outputs match the
    predictions its targets were given (at t + h) within per-signal tolerances. The predictions
    of all signals form one vector, updated by the acceleration as a whole."""

    def __init__(self, participants: Sequence[Participant], cfg: CouplingConfig, wiring: Wiring | None = None) -> None:
        super().__init__(participants, cfg, wiring)
        feeding = set(self.wiring.feeding)
        self.stacked = tuple(p for p in self.order if p.name in feeding)
        self._need_tolerances([p.name for p in self.stacked])
        self.acc = acceleration.make(cfg.acceleration, _stack([self.tolerance[p.name] for p in self.stacked]),
                                     cfg.relaxation, cfg.iqn_reuse)
        bounds = np.cumsum([0] + [port_size(p.outputs) for p in self.stacked]).tolist()
        self._slices = {p.name: slice(a, b) for p, a, b in zip(self.stacked, bounds[:-1], bounds[1:], strict=True)}

    def advance(self) -> StepStats:
        cfg = self.cfg
        n = cfg.n_micro
        order, stacked = self.order, self.stacked
        for p in order:
            p.save()
        self.acc.start_step()
        predicted = {p.name: self._extrapolated(p.name) for p in stacked}
        x = np.concatenate([at_one(predicted[p.name]) for p in stacked])  # predictions at s = 1
        start = {p.name: self.latest(p) for p in order}
        converged = False
        k = 0
        while True:
            for p in order:
                p.begin_step(self.step, n, self.wiring.inputs(p.name, predicted.__getitem__) if p.takes_inputs
                             else NO_INPUTS)
            fresh = {p.name: p.end_step() for p in order}
            k += 1
            y = np.concatenate([fresh[p.name] for p in stacked])
            residual = np.zeros(self.n_ports)
            worst = -math.inf
            for p in stacked:
                worst = worse(self._residual(residual, self.offsets[p.name], p, fresh[p.name], x[self._slices[p.name]]),
                              worst)
            if worst <= 1.0:
                converged = True
                break
            if k >= cfg.max_iterations or not math.isfinite(worst):
                break
            x = self.acc.update(x, y)
            for p in order:
                p.restore()
            predicted = {p.name: interpolation_coeffs(start[p.name], x[self._slices[p.name]]) for p in stacked}
        if not converged:
            self._not_converged(k, residual)
        self._accept(fresh)
        return StepStats(k, residual, converged)


def make(participants: Sequence[Participant], cfg: CouplingConfig, wiring: Wiring | None = None) -> Master:
    warm_up()
    cls = {"jacobi": Jacobi, "gauss-seidel": GaussSeidel, "iterative": Iterative,
           "parallel-iterative": ParallelIterative}[cfg.scheme]
    return cls(participants, cfg, wiring)


__all__ = ["CouplingConfig", "Master", "Jacobi", "GaussSeidel", "Iterative", "ParallelIterative", "StepStats", "make",
           "port_size",
           "extrapolation_coeffs", "interpolation_coeffs", "CouplingError", "ConvergenceWarning"]
