"""Closed-form average milling forces of the Altintas model (Manufacturing Automation, ch. 2).

Rigid tool, straight flutes or any helix averaged over whole revolutions, chip ``h = c sin(phi)``,
N equally loaded flutes, immersion from ``phi_st`` to ``phi_ex`` (clockwise from +y). Forces are
those on the tool. Used to print a comparison beside simulated forces and as a test reference.
"""

from __future__ import annotations

import math


def immersion(mode: str, radial_depth: float, diameter: float) -> tuple[float, float]:
    """Entry and exit angles [rad] of side milling with radial depth ae on tool diameter D."""
    swept = math.acos(1.0 - 2.0 * radial_depth / diameter)
    return (0.0, swept) if mode == "up" else (math.pi - swept, math.pi)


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


def scenario_average_forces(sc) -> tuple[float, float, float]:
    tool, cut = sc["tool"], sc["cutting"]
    st, ex = immersion(cut["mode"], cut["radial_depth_mm"], tool["diameter_mm"])
    return average_forces(tool["flutes"], cut["axial_depth_mm"] * 1e-3, cut["feed_per_tooth_mm"] * 1e-3,
                          cut["Ktc_MPa"] * 1e6, cut["Krc_MPa"] * 1e6, cut["Kac_MPa"] * 1e6, cut["Kte_N_mm"] * 1e3,
                          cut["Kre_N_mm"] * 1e3, cut["Kae_N_mm"] * 1e3, st, ex)
