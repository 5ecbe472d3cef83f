"""Speed models for the Eikonal equation ``S(x) |grad T(x)| = 1``, and the checks every speed grid must pass.

A speed grid is a float array ``[ny, nx]`` in m/s on the scene grid (same indexing as :class:`SceneGrid`).
Only *passable* cells matter to the solver: free cells (occupancy ``FREE``) that no ``blocked`` mask
excludes. Obstacle and unknown cells are never entered, whatever speed they carry.
"""

from __future__ import annotations

import numpy as np

from ..errors import ArgumentError
from ..scenes.grid import FREE, SceneGrid


def unit_speed(grid: SceneGrid) -> np.ndarray:
    """1 m/s in every free cell, 0 elsewhere: ``T`` is then the plain geodesic distance [m] (times 1 s/m)."""
    return np.where(grid.occupancy == FREE, 1.0, 0.0).astype(np.float32)


def geometric_speed(
    grid: SceneGrid,
    footprint_radius: float,
    *,
    margin: float = 0.5,
    offset: float = 0.05,
    max_speed: float = 1.0,
) -> np.ndarray:
    """Clearance speed ``s_geo`` [m/s] as neural time fields use it.

    With ``d = sdf - footprint_radius`` the clearance [m] between the robot's footprint (a disc centred on the
    cell) and the nearest obstacle, ``s_geo = max_speed * clip(d, offset, margin) / margin``: full speed once
    the footprint is ``margin`` away from everything, slowing linearly closer in, and never below
    ``max_speed * offset / margin`` so that every free cell stays reachable (the planner's constraint layer,
    not the speed field, forbids collisions). 0 in obstacle and unknown cells.

    Args:
        grid: the scene grid (its ``sdf`` [m] gives the distance to obstacles).
        footprint_radius: radius [m] of the disc that bounds the robot's footprint, >= 0.
        margin: clearance [m] at which full speed is reached, > offset.
        offset: clearance [m] below which the speed stays at its floor, > 0.
        max_speed: speed [m/s] far from obstacles, > 0.
    """
    if not (np.isfinite(footprint_radius) and footprint_radius >= 0.0):
        raise ArgumentError(f"footprint_radius must be a finite number >= 0 [m], got {footprint_radius}")
    if not (np.isfinite(offset) and np.isfinite(margin) and 0.0 < offset < margin):
        raise ArgumentError(f"geometric_speed needs 0 < offset < margin [m], got offset={offset}, margin={margin}")
    if not (np.isfinite(max_speed) and max_speed > 0.0):
        raise ArgumentError(f"max_speed must be > 0 [m/s], got {max_speed}")
    clearance = np.asarray(grid.sdf, dtype=np.float64) - footprint_radius
    speed = max_speed * np.clip(clearance, offset, margin) / margin
    return np.where(grid.occupancy == FREE, speed, 0.0).astype(np.float32)


def footprint_blocked(grid: SceneGrid, footprint_radius: float) -> np.ndarray:
    """Boolean mask of free cells where a disc footprint of ``footprint_radius`` [m] would overlap an obstacle
    (``sdf < footprint_radius``): pass it as ``blocked`` to plan for the robot's centre with inflated obstacles."""
    if not (np.isfinite(footprint_radius) and footprint_radius >= 0.0):
        raise ArgumentError(f"footprint_radius must be a finite number >= 0 [m], got {footprint_radius}")
    return (grid.occupancy == FREE) & (np.asarray(grid.sdf) < footprint_radius)


def passable_mask(grid: SceneGrid, blocked=None) -> np.ndarray:
    """Cells the solver may enter: free and not in ``blocked`` (a boolean ``[ny, nx]`` mask, optional)."""
    passable = grid.occupancy == FREE
    if blocked is not None:
        blocked = np.asarray(blocked)
        if blocked.shape != grid.shape:
            raise ArgumentError(f"blocked mask has shape {blocked.shape}, expected the grid's shape {grid.shape}")
        passable = passable & ~blocked.astype(bool)
    return passable


def check_speed(grid: SceneGrid, speed, passable: np.ndarray) -> np.ndarray:
    """Return ``speed`` as float32 ``[ny, nx]`` after checking its shape and that it is finite and > 0 in every
    passable cell; raise :class:`ArgumentError` naming the first offending cell otherwise."""
    speed = np.asarray(speed)
    if speed.shape != grid.shape:
        raise ArgumentError(f"speed grid has shape {speed.shape}, expected the scene grid's shape {grid.shape} "
                            "[ny, nx]")
    if not np.issubdtype(speed.dtype, np.number) or np.iscomplexobj(speed):
        raise ArgumentError(f"speed grid must hold real numbers [m/s], got dtype {speed.dtype}")
    speed = speed.astype(np.float32)
    bad = passable & ~(np.isfinite(speed) & (speed > 0.0))
    if bad.any():
        iy, ix = np.argwhere(bad)[0]
        raise ArgumentError(
            f"speed must be finite and > 0 m/s in free space; {int(bad.sum())} free cell(s) are not, "
            f"e.g. cell [iy={iy}, ix={ix}] holds {speed[iy, ix]}"
        )
    return speed
