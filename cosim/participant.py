"""The participant interface: what a subsystem implements to be co-simulated.

Call sequence (the master drives it; a participant never calls the master)::

    p = Model.from_scenario(scenario)        # read its own sections, build its state at t = 0
    p.inputs, p.outputs                      # declared ports: name, unit, size (fixed for the run)
    p.initial_outputs(u0)                    # outputs at t = 0, given the inputs at t = 0 if it
                                             # has direct feedthrough (else u0 may be None)
    repeat for each macro step n (t = n h):
        p.save()                             # once per macro step, before its first attempt
        p.begin_step(step, n_micro, coeffs)  # start integrating from t to t + h ...
        y = p.end_step()                     # ... and return the outputs at t + h
        p.restore()                          # only to repeat the same macro step (iterations)
        p.observe(row)                       # after the master accepted the step: values for
                                             # the time-series columns this participant owns
    p.close()

Inputs over a step are a polynomial in normalised time ``s = (t - t_n) / h``:
``coeffs[i, j]`` multiplies ``s**i`` for input component ``j`` (components in port order). The
master builds it: held (one row), extrapolated (order 0, 1, 2) or interpolated (two rows).
``begin_step``/``end_step`` are split so a master can start several participants before waiting
for any (Jacobi); an in-process participant may do all its work in either.

Failure contract: a participant that raises from any call is broken and the run is aborted;
there is no recoverable error. Results must be deterministic: the same state and inputs give
bit-identical outputs, which is what makes ``restore`` + repeat and remote == local testable.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Self

import numpy as np

if TYPE_CHECKING:
    from cosim.scenario import Scenario, Sections


@dataclass(frozen=True)
class Port:
    name: str
    unit: str
    size: int


def port_size(ports: tuple[Port, ...]) -> int:
    return sum(p.size for p in ports)


class Participant(ABC):
    """Base class; see the module docstring for the call sequence and the failure contract."""

    name: str = "participant"
    inputs: tuple[Port, ...] = ()
    outputs: tuple[Port, ...] = ()
    columns: tuple[str, ...] = ()  # time-series columns filled by ``observe``
    micro_step: float = 0.0
    # +1 or -1: the two sides of an interface report its work (``interface_work``) under opposite
    # signs here, so that a run's energy residual is the signed sum over its participants
    work_sign: float = 1.0
    # False for a participant stepped elsewhere (cosim.dataplane.Peer): the algorithm then skips
    # building its inputs, which no decision of the algorithm reads, and hands it an empty array
    takes_inputs: bool = True

    @classmethod
    def from_scenario(cls, sc: Scenario) -> Self:
        """The participant at t = 0, from its sections of a validated scenario: how the harness,
        a participant process and a redrive build every participant a scenario names. The
        participants that stand for one in another process (the data plane's peers, the master's
        checked records) are built from the run instead and keep this default."""
        raise NotImplementedError(f"{cls.__name__} is not built from a scenario")

    @classmethod
    def ports_for(cls, sc: Sections) -> tuple[tuple[Port, ...], tuple[Port, ...]]:
        """The (inputs, outputs) the model built from ``sc`` has: what a master expects of a
        participant process before its model exists (its announcement carries the class's). A
        model whose ports depend on its sections (a workpiece on a fixture) says so here."""
        return cls.inputs, cls.outputs

    @abstractmethod
    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray: ...

    @abstractmethod
    def save(self) -> None: ...

    @abstractmethod
    def restore(self) -> None: ...

    @abstractmethod
    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None: ...

    @abstractmethod
    def end_step(self) -> np.ndarray: ...

    def step(self, step: int, n_micro: int, coeffs: np.ndarray) -> np.ndarray:
        self.begin_step(step, n_micro, coeffs)
        return self.end_step()

    def observe(self, out: np.ndarray) -> None:
        """Write the values of ``columns`` (in that order) into ``out``."""
        return None

    def interface_work(self) -> float:
        """Work [J] the coupling force did at the interface over the last step, as this
        participant saw it (its own force or velocity, and the other side's as received)."""
        return 0.0

    def counters(self) -> dict[str, int]:
        """Model events over the accepted steps (abandoned iterations do not count) that make its
        results suspect, by name, e.g. the workpiece's ``chip_search_misses``; every run's
        ``summary.json`` reports them."""
        return {}

    def close(self) -> None:
        """Release resources."""
        return None


class PointMass(Participant):
    """A participant whose state is one position and velocity per axis (``state``: 2 x 3) and
    whose outputs are those (the robot, the fixture): the bookkeeping both share. A subclass
    names its inputs and columns and integrates a macro step in ``_advance`` (its kernel), which
    writes the interface work of the step to ``self._work[0]``."""

    outputs = (Port("position", "m", 3), Port("velocity", "m/s", 3))

    def __init__(self, state: np.ndarray, micro_step: float) -> None:
        self.micro_step = micro_step
        self.state = state
        self.step_index = 0
        self._saved = (self.state.copy(), 0)
        self._work = np.zeros(1)

    @abstractmethod
    def _advance(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        """Integrate ``state`` over n_micro micro steps from ``step``; ``coeffs`` contiguous float64."""

    def _outputs(self) -> np.ndarray:
        return self.state.flatten()  # position then velocity: a fresh copy in one call (every turn)

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        return self._outputs()

    def save(self) -> None:
        self._saved[0][:] = self.state
        self._saved = (self._saved[0], self.step_index)

    def restore(self) -> None:
        self.state[:] = self._saved[0]
        self.step_index = self._saved[1]

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        if step != self.step_index:
            raise RuntimeError(f"{self.name}: asked for micro step {step}, state is at {self.step_index}")
        self._advance(step, n_micro, np.ascontiguousarray(coeffs, dtype=np.float64))
        self.step_index = step + n_micro

    def end_step(self) -> np.ndarray:
        return self._outputs()

    def interface_work(self) -> float:
        return float(self._work[0])
