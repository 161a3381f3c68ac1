"""The workpiece model (tool tip, workpiece, cutting force) as a co-simulation participant."""

from __future__ import annotations

import numpy as np

from cosim.participant import Participant, Port
from cosim.poly import at_one
from cosim.scenario import Scenario, Sections
from workpiece_node.cutting import FORCE_SIZE, P_OMEGA, Cutter
from workpiece_node.model import (
    S_VT,
    S_VW,
    S_XT,
    S_XW,
    WorkpieceParams,
    coupling_force,
    initial_state,
    workpiece_advance,
    workpiece_observe,
)

# With workpiece.mount = "fixture": the fixture's motion in, the force on it out (after the robot's).
MOUNT_INPUTS = (Port("mount_position", "m", 3), Port("mount_velocity", "m/s", 3))
MOUNT_OUTPUTS = (Port("mount_force", "N", 3),)


class WorkpieceParticipant(Participant):
    name = "workpiece"
    work_sign = -1.0  # the robot's side of their interface counts + (and the fixture's of theirs)
    inputs: tuple[Port, ...] = (Port("position", "m", 3), Port("velocity", "m/s", 3))
    outputs: tuple[Port, ...] = (Port("force", "N", 3),)
    columns = ("q7_m", "q8_m", "q9_m", "tip_x_m", "tip_y_m", "tip_z_m", "fcut_x_N", "fcut_y_N", "fcut_z_N",
               "f_x_N", "f_y_N", "f_z_N", "spindle_angle_rad", "torque_N_m")

    def __init__(self, params: WorkpieceParams, cutter: Cutter, micro_step: float, max_block: int,
                 mounted: bool = False) -> None:
        self.params = params
        self.mounted = mounted
        if mounted:  # the ports of this instance (ports_for); the class's are the ground mount's
            self.inputs = WorkpieceParticipant.inputs + MOUNT_INPUTS
            self.outputs = WorkpieceParticipant.outputs + MOUNT_OUTPUTS
        self.cutter = cutter
        self.micro_step = micro_step
        self.max_block = max_block
        self.state = np.zeros((5, 3))
        self.step_index = 0
        self.fc = np.zeros(FORCE_SIZE)
        self.force = np.zeros(3)
        self.mount_force = np.zeros(3)  # on the fixture (mounted only)
        self.last_input = np.zeros(12 if mounted else 6)  # the inputs at the end of the last step
        self._work = np.zeros(1)
        self._misses = np.zeros(1)  # chip-search misses over the accepted steps (restored with the state)
        self._coeffs: np.ndarray | None = None
        self._no_coeffs = np.zeros((1, len(self.last_input)))  # what observe is given without them (one signature)
        self._args: tuple = ()
        self._saved: tuple[np.ndarray, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None = None

    @classmethod
    def ports_for(cls, sc: Sections) -> tuple[tuple[Port, ...], tuple[Port, ...]]:
        if sc["workpiece"]["mount"] == "fixture":
            return cls.inputs + MOUNT_INPUTS, cls.outputs + MOUNT_OUTPUTS
        return cls.inputs, cls.outputs

    @classmethod
    def from_scenario(cls, sc: Scenario) -> WorkpieceParticipant:
        dt = sc.micro_step
        return cls(WorkpieceParams.from_scenario(sc), Cutter.from_scenario(sc, dt, sc.micro_per_macro), dt,
                   sc.micro_per_macro, sc["workpiece"]["mount"] == "fixture")

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        """The tool tip starts on the robot's spindle point (``u0``: x_r, v_r at t = 0), at rest
        relative to it; the spindle has been turning there before t = 0. Mounted, the workpiece
        starts at rest at 0 on the fixture's ``x_f, v_f`` (``u0[6:12]``)."""
        if u0 is None:
            raise ValueError("workpiece: needs the robot's initial position and velocity")
        if self.mounted and len(u0) != len(self.last_input):
            raise ValueError(f"workpiece: mounted on the fixture, needs {len(self.last_input)} initial inputs (robot, "
                             f"then fixture), got {len(u0)}")
        self.state = initial_state(u0[:3])
        self.state[S_VT] = u0[3:6]
        self.last_input[:] = u0
        self.cutter.prefill(0, self.state[S_XT, 0] - self.state[S_XW, 0], self.state[S_XT, 1] - self.state[S_XW, 1])
        p = self.params
        self.force = coupling_force(self.state[S_XT], self.state[S_VT], u0[:3], u0[3:6], p.tool_stiffness,
                                    p.tool_damping)
        if self.mounted:
            self.mount_force = coupling_force(self.state[S_XW], self.state[S_VW], u0[6:9], u0[9:12], p.stiffness,
                                              p.damping)
        return self._outputs()

    def _outputs(self) -> np.ndarray:
        return np.concatenate((self.force, self.mount_force)) if self.mounted else self.force.copy()

    def save(self) -> None:
        # The tip-trajectory rings need no copy: a repeated step rewrites exactly the samples the
        # abandoned attempt wrote, and the ring holds the history plus one macro step.
        if self._coeffs is not None:
            self.last_input[:] = at_one(self._coeffs)
            self._coeffs = None
        self._saved = (self.state.copy(), self.step_index, self.fc.copy(), self.force.copy(),
                       self.mount_force.copy(), self.last_input.copy(), float(self._misses[0]))

    def restore(self) -> None:
        assert self._saved is not None, "restore before save"
        state, self.step_index, fc, force, mount, last, self._misses[0] = self._saved
        self._coeffs = None
        self.state[:] = state
        self.fc[:] = fc
        self.force[:] = force
        self.mount_force[:] = mount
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
        if self.mounted and coeffs.shape[1] != len(self.last_input):  # the kernel reads columns 6..11 unchecked
            raise RuntimeError(f"workpiece: mounted on the fixture, expected {len(self.last_input)} input "
                               f"components (robot, then fixture), got {coeffs.shape[1]}")
        workpiece_advance(self.state, step, n_micro, self.micro_step, *self._args, coeffs, self.force, self.fc,
                          self._work, self._misses, self.mounted, self.mount_force)
        self._coeffs = coeffs  # the input at s = 1 (their sum) is needed only by observe
        self.step_index = step + n_micro

    def end_step(self) -> np.ndarray:
        return self._outputs()

    def counters(self) -> dict[str, int]:
        return {"chip_search_misses": int(self._misses[0])}

    def interface_work(self) -> float:
        return float(self._work[0])

    def observe(self, out: np.ndarray) -> None:
        coeffs, self._coeffs = self._coeffs, None
        workpiece_observe(out, self.state, self.last_input, self._no_coeffs if coeffs is None else coeffs,
                          coeffs is not None, self.fc, self.force, self.cutter.params[P_OMEGA], self.step_index,
                          self.micro_step)
