"""Force prediction with a rigid tool: the centre moves at the nominal feed through the block.

What a user compares with a dynamometer. The geometry history behind the start is filled as if
the tool had been moving at the feed all along, so a start inside the block is a steady cut.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from cosim.jit import njit
from workpiece_node.cutting import FORCE_SIZE, P_BX1, P_OMEGA, Cutter, commit_tips, cutting_force

if TYPE_CHECKING:
    from cosim.scenario import Scenario

COLUMNS = ("t_s", "Fx_N", "Fy_N", "Fz_N", "spindle_angle_rad", "torque_N_m")


@njit(cache=True, nogil=True)
def rigid_cut(x0, y0, vx, step, n, dt, cp, psi, lagcs, lags, tipx, tipy, offs, fc, misses, out):
    """n samples from ``step``: the centre is at (x0 + vx t, y0) at t = (sample) dt."""
    for i in range(n):
        m = step + i
        cx = x0 + vx * (m + 1) * dt
        cutting_force(cx, y0, m, dt, cp, psi, lagcs, lags, tipx, tipy, offs, fc)
        commit_tips(cx, y0, m, tipx, tipy, offs)
        out[i, 0] = (m + 1) * dt
        out[i, 1] = fc[0]
        out[i, 2] = fc[1]
        out[i, 3] = fc[2]
        out[i, 4] = (cp[P_OMEGA] * (m + 1) * dt) % (2.0 * math.pi)
        out[i, 5] = fc[3]
        misses[0] += fc[4]


@dataclass
class RigidCut:
    cutter: Cutter
    x0: float
    feed_speed: float
    step: int = 0
    misses: np.ndarray = field(default_factory=lambda: np.zeros(1))

    @staticmethod
    def from_scenario(sc: Scenario, start_x: float | None = None) -> RigidCut:
        """``start_x`` [m]: tool centre at t = 0; default mid-block (a steady cut)."""
        dt = sc.micro_step
        cutter = Cutter.from_scenario(sc, dt)
        x0 = 0.5 * float(cutter.params[P_BX1]) if start_x is None else start_x
        cutter.prefill(0, x0, 0.0, sc.feed_speed)
        return RigidCut(cutter, x0, sc.feed_speed)

    @property
    def samples_per_revolution(self) -> float:
        return 2 * math.pi / (self.cutter.params[P_OMEGA] * self.cutter.dt)

    def advance(self, n: int) -> np.ndarray:
        c = self.cutter
        out = np.empty((n, len(COLUMNS)))
        fc = np.zeros(FORCE_SIZE)
        rigid_cut(self.x0, 0.0, self.feed_speed, self.step, n, c.dt, c.params, c.psi, c.lagcs, c.lags, c.tipx, c.tipy,
                  c.offs, fc, self.misses, out)
        self.step += n
        return out
