"""The fixture model as a co-simulation participant (in-process; the Zenoh node wraps the same)."""

from __future__ import annotations

import numpy as np

from cosim.participant import Participant, Port
from cosim.scenario import Scenario
from fixture_node.model import FixtureParams, fixture_advance, initial_state


class FixtureParticipant(Participant):
    name = "fixture"
    inputs = (Port("force", "N", 3),)
    outputs = (Port("position", "m", 3), Port("velocity", "m/s", 3))
    columns = ("fixture_x_m", "fixture_y_m", "fixture_z_m", "fixture_vx_m_s", "fixture_vy_m_s", "fixture_vz_m_s")

    def __init__(self, params: FixtureParams, micro_step: float) -> None:
        self.params = params
        self.micro_step = micro_step
        self.state = initial_state()
        self.step_index = 0
        self._saved = (self.state.copy(), 0)
        self._out = np.empty(6)
        self._work = np.zeros(1)

    @classmethod
    def from_scenario(cls, sc: Scenario) -> FixtureParticipant:
        return cls(FixtureParams.from_scenario(sc), sc.micro_step)

    def _outputs(self) -> np.ndarray:
        self._out[:3] = self.state[0]
        self._out[3:] = self.state[1]
        return self._out.copy()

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
            raise RuntimeError(f"fixture: asked for micro step {step}, state is at {self.step_index}")
        p = self.params
        fixture_advance(self.state, step, n_micro, self.micro_step, p.mass, p.stiffness, p.damping,
                        np.ascontiguousarray(coeffs, dtype=np.float64), self._work)
        self.step_index = step + n_micro

    def end_step(self) -> np.ndarray:
        return self._outputs()

    def interface_work(self) -> float:
        return float(self._work[0])

    def observe(self, out: np.ndarray) -> None:
        out[:3] = self.state[0]
        out[3:6] = self.state[1]
