"""Closed-form average milling forces of the Altintas model (Manufacturing Automation, ch. 2).

Rigid tool, straight flutes or any helix averaged over whole revolutions, chip ``h = c sin(phi)``,
N equally loaded flutes, immersion from ``phi_st`` to ``phi_ex`` (clockwise from +y). Forces are
those on the tool. Used to print a comparison beside simulated forces and as a test reference.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from workpiece_node.cutting import CutParams

if TYPE_CHECKING:
    from cosim.scenario import Sections


def average_forces(flutes: int, ap: float, c: float, ktc: float, krc: float, kac: float, kte: float, kre: float,
                   kae: float, phi_st: float, phi_ex: float) -> tuple[float, float, float]:
    """Mean (Fx, Fy, Fz) [N] over a revolution; SI inputs (coefficients in Pa and N/m)."""

    def fx(p: float) -> float:
        return c / 4 * (ktc * math.cos(2 * p) - krc * (2 * p - math.sin(2 * p))) + (-kte * math.sin(p) + kre * math.cos(p))

    def fy(p: float) -> float:
        return c / 4 * (ktc * (2 * p - math.sin(2 * p)) + krc * math.cos(2 * p)) - (kte * math.cos(p) + kre * math.sin(p))

    def fz(p: float) -> float:
        return -kac * c * math.cos(p) + kae * p

    k = flutes * ap / (2 * math.pi)
    return (k * (fx(phi_ex) - fx(phi_st)), k * (fy(phi_ex) - fy(phi_st)), k * (fz(phi_ex) - fz(phi_st)))


def scenario_average_forces(sc: Sections) -> tuple[float, float, float]:
    c = CutParams.from_scenario(sc)
    return average_forces(c.flutes, c.axial_depth, c.feed_per_tooth, *c.coefficients, *c.immersion)
