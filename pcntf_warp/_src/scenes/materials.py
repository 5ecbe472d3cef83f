"""The library of ground materials that scene suites draw from.

Coefficients are typical values for a small indoor wheeled robot (rubber wheels): friction is the Coulomb
coefficient of the wheel-ground pair, rolling resistance the dimensionless coefficient ``C_rr`` (resisting force
``C_rr * N`` per wheel). Colours are what the RGB-D camera sees, so the ground ahead reveals its material.
"""

from __future__ import annotations

from .grid import Material

MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("tile", friction=0.65, rolling_resistance=0.012, color=(0.80, 0.80, 0.78)),
        Material("wood", friction=0.70, rolling_resistance=0.015, color=(0.62, 0.45, 0.28)),
        Material("carpet", friction=0.90, rolling_resistance=0.050, color=(0.55, 0.18, 0.20)),
        Material("gravel", friction=0.55, rolling_resistance=0.150, color=(0.45, 0.43, 0.40)),
        Material("grass", friction=0.50, rolling_resistance=0.100, color=(0.25, 0.55, 0.22)),
        Material("wet_tile", friction=0.12, rolling_resistance=0.010, color=(0.55, 0.75, 0.90)),
    )
}


def material(name: str) -> Material:
    """Look up a library material by name, with an error listing the known names."""
    from ..errors import ArgumentError

    try:
        return MATERIALS[name]
    except KeyError:
        raise ArgumentError(f"unknown material {name!r}; known: {sorted(MATERIALS)}") from None
