"""The workpiece model (tool tip, workpiece, cutting force) as a co-simulation participant."""

from __future__ import annotations

import math

import numpy as np

from cosim.participant import Participant, Port
from cosim.scenario import Scenario
from workpiece_node.cutting import FORCE_SIZE, P_OMEGA, Cutter
from workpiece_node.model import S_VT, S_XT, S_XW, WorkpieceParams, coupling_force, initial_state, workpiece_advance


class WorkpieceParticipant(Participant):
    name = "workpiece"
    work_sign = -1.0  # the robot's side of their interface counts +
    inputs = (Port("position", "m", 3), Port("velocity", "m/s", 3))
    outputs = (Port("force", "N", 3),)
    columns = ("q7_m", "q8_m", "q9_m", "tip_x_m", "tip_y_m", "tip_z_m", "fcut_x_N", "fcut_y_N", "fcut_z_N",
               "f_x_N", "f_y_N", "f_z_N", "spindle_angle_rad", "torque_N_m")

    def __init__(self, params: WorkpieceParams, cutter: Cutter, micro_step: float, max_block: int) -> None:
        self.params = params
        self.cutter = cutter
        self.micro_step = micro_step
        self.max_block = max_block
        self.state = np.zeros((5, 3))
        self.step_index = 0
        self.fc = np.zeros(FORCE_SIZE)
        self.force = np.zeros(3)
        self.last_input = np.zeros(6)  # x_r, v_r at the end of the last step
        self._work = np.zeros(1)
        self._misses = np.zeros(1)  # chip-search misses over the accepted steps (restored with the state)
        self._coeffs: np.ndarray | None = None
        self._args: tuple = ()
        self._saved: tuple[np.ndarray, int, np.ndarray, np.ndarray, np.ndarray, float] | None = None

    @classmethod
    def from_scenario(cls, sc: Scenario) -> WorkpieceParticipant:
        dt = sc.micro_step
        return cls(WorkpieceParams.from_scenario(sc), Cutter.from_scenario(sc, dt, sc.micro_per_macro), dt,
                   sc.micro_per_macro)

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        """The tool tip starts on the robot's spindle point (``u0``: x_r, v_r at t = 0), at rest
        relative to it; the spindle has been turning there before t = 0."""
        if u0 is None:
            raise ValueError("workpiece: needs the robot's initial position and velocity")
        self.state = initial_state(u0[:3])
        self.state[S_VT] = u0[3:]
        self.last_input[:] = u0
        self.cutter.prefill(0, self.state[S_XT, 0] - self.state[S_XW, 0], self.state[S_XT, 1] - self.state[S_XW, 1])
        p = self.params
        self.force = coupling_force(self.state[S_XT], self.state[S_VT], u0[:3], u0[3:], p.tool_stiffness,
                                    p.tool_damping)
        return self.force.copy()

    def save(self) -> None:
        # The tip-trajectory rings need no copy: a repeated step rewrites exactly the samples the
        # abandoned attempt wrote, and the ring holds the history plus one macro step.
        if self._coeffs is not None:
            self.last_input[:] = self._coeffs.sum(axis=0)
            self._coeffs = None
        self._saved = (self.state.copy(), self.step_index, self.fc.copy(), self.force.copy(),
                       self.last_input.copy(), float(self._misses[0]))

    def restore(self) -> None:
        assert self._saved is not None, "restore before save"
        state, self.step_index, fc, force, last, self._misses[0] = self._saved
        self._coeffs = None
        self.state[:] = state
        self.fc[:] = fc
        self.force[:] = force
        self.last_input[:] = last

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        if step != self.step_index:
            raise RuntimeError(f"workpiece: asked for micro step {step}, state is at {self.step_index}")
        if n_micro > self.max_block:
            raise RuntimeError(f"workpiece: macro step of {n_micro} micro steps exceeds the {self.max_block} "
                               "the geometry ring was sized for")
        if not self._args:
            c = self.cutter
            self._args = (*self.params.args(), c.params, c.psi, c.lagcs, c.lags, c.tipx, c.tipy, c.offs)
        coeffs = np.ascontiguousarray(coeffs, dtype=np.float64)
        workpiece_advance(self.state, step, n_micro, self.micro_step, *self._args, coeffs, self.force, self.fc,
                          self._work, self._misses)
        self._coeffs = coeffs  # the input at s = 1 (their sum) is needed only by observe
        self.step_index = step + n_micro

    def end_step(self) -> np.ndarray:
        return self.force.copy()

    def counters(self) -> dict[str, int]:
        return {"chip_search_misses": int(self._misses[0])}

    def interface_work(self) -> float:
        return float(self._work[0])

    def observe(self, out: np.ndarray) -> None:
        if self._coeffs is not None:
            self.last_input[:] = self._coeffs.sum(axis=0)
            self._coeffs = None
        out[:3] = self.state[S_XW]
        out[3:6] = self.state[S_XT] - self.last_input[:3]
        out[6:9] = self.fc[:3]
        out[9:12] = self.force
        out[12] = (self.cutter.params[P_OMEGA] * self.step_index * self.micro_step) % (2.0 * math.pi)
        out[13] = self.fc[3]
