"""The fixture model as a co-simulation participant (in-process; the Zenoh node wraps the same)."""

from __future__ import annotations

import numpy as np

from cosim.participant import PointMass, Port
from cosim.scenario import Scenario
from fixture_node.model import FixtureParams, fixture_advance, initial_state


class FixtureParticipant(PointMass):
    name = "fixture"
    inputs = (Port("force", "N", 3),)
    columns = ("fixture_x_m", "fixture_y_m", "fixture_z_m", "fixture_vx_m_s", "fixture_vy_m_s", "fixture_vz_m_s")

    def __init__(self, params: FixtureParams, micro_step: float) -> None:
        self.params = params
        super().__init__(initial_state(), micro_step)

    @classmethod
    def from_scenario(cls, sc: Scenario) -> FixtureParticipant:
        return cls(FixtureParams.from_scenario(sc), sc.micro_step)

    def _advance(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        p = self.params
        fixture_advance(self.state, step, n_micro, self.micro_step, p.mass, p.stiffness, p.damping, coeffs, self._work)

    def observe(self, out: np.ndarray) -> None:
        out[:3] = self.state[0]
        out[3:6] = self.state[1]
