"""The robot model as a co-simulation participant (in-process; the Zenoh node wraps the same)."""

from __future__ import annotations

import numpy as np

from cosim.participant import PointMass, Port
from cosim.scenario import Scenario
from robot_node.model import RobotParams, initial_state, robot_advance, robot_observe


class RobotParticipant(PointMass):
    name = "robot"
    inputs = (Port("force", "N", 3),)
    columns = ("q1_m", "q2_m", "q3_m", "q4_m", "q5_m", "q6_m", "vr_x_m_s", "vr_y_m_s", "vr_z_m_s")

    def __init__(self, params: RobotParams, micro_step: float) -> None:
        self.params = params
        super().__init__(initial_state(params), micro_step)

    @classmethod
    def from_scenario(cls, sc: Scenario) -> RobotParticipant:
        return cls(RobotParams.from_scenario(sc), sc.micro_step)

    def _advance(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        p = self.params
        robot_advance(self.state, step, n_micro, self.micro_step, p.mass, p.stiffness, p.damping, p.trajectory, coeffs,
                      self._work)

    def observe(self, out: np.ndarray) -> None:
        robot_observe(out, self.state, self.step_index * self.micro_step, self.params.trajectory)
