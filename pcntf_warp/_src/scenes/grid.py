"""The rasterised scene: the 2-D grids that the Warp kernels read.

Conventions (shared by the simulator, the Eikonal solver, the neural time fields and the planner):

- Arrays are indexed ``[iy, ix]`` (row = y, column = x), float32 unless stated.
- Cell ``[iy, ix]`` covers ``origin + [ix, ix+1) x [iy, iy+1) * resolution``; its centre is
  ``origin + (ix + 0.5, iy + 0.5) * resolution``. Distances are in metres, world axes are Z-up, X-Y planar.
- ``occupancy`` is ``FREE`` (0), ``OBSTACLE`` (1) or ``UNKNOWN`` (-1). Unknown cells are not obstacles for the
  robot (they do not collide) but planners must not enter them.
- ``sdf`` is the signed distance [m] from the cell centre to the boundary of the nearest obstacle (negative
  inside obstacles). Unknown space does not count as an obstacle here.
- ``friction`` (Coulomb coefficient, [-]), ``rolling_resistance`` (coefficient, [-]) and ``material`` (index into
  ``materials``) describe the ground under each cell.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError

FREE = 0
OBSTACLE = 1
UNKNOWN = -1


#: The largest ground friction coefficient accepted (after any per-rollout scale): the simulator is tested stable
#: on [0, MAX_FRICTION]; real wheel-ground pairs stay below about 1.5.
MAX_FRICTION = 3.0


#: The ground properties a :class:`Material` carries and a :class:`SceneGrid` holds per cell (``[-]``), declared
#: once: the raster paints material labels and every property follows from the label's material.
GROUND_PROPERTIES = ("friction", "rolling_resistance")


@dataclass(frozen=True)
class Material:
    """A ground material: what a terrain patch is made of.

    Attributes:
        name: identifier, e.g. ``"carpet"``.
        friction: Coulomb friction coefficient between wheel and ground [-].
        rolling_resistance: rolling-resistance coefficient [-] (force = coefficient * normal load).
        color: display colour, linear RGB in [0, 1]; it is what the RGB-D camera sees.
    """

    name: str
    friction: float
    rolling_resistance: float
    color: tuple[float, float, float]


@dataclass(frozen=True)
class SceneGrid:
    """Rasterised scene at one resolution (see the module docstring for conventions)."""

    origin: tuple[float, float]
    resolution: float
    occupancy: np.ndarray
    sdf: np.ndarray
    friction: np.ndarray
    rolling_resistance: np.ndarray
    material: np.ndarray
    materials: tuple[Material, ...] = field(default=())

    def __post_init__(self):
        shape = self.occupancy.shape
        if len(shape) != 2:
            raise ArgumentError(f"SceneGrid.occupancy must be 2-D [ny, nx], got shape {shape}")
        for name in ("sdf", "friction", "rolling_resistance", "material"):
            if getattr(self, name).shape != shape:
                raise ArgumentError(f"SceneGrid.{name} has shape {getattr(self, name).shape}, expected {shape}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ArgumentError(f"SceneGrid.resolution must be > 0, got {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return self.occupancy.shape

    @property
    def size(self) -> tuple[float, float]:
        """Extent ``(width_x, height_y)`` [m]."""
        ny, nx = self.shape
        return nx * self.resolution, ny * self.resolution

    @property
    def free(self) -> np.ndarray:
        """Boolean mask of free cells."""
        return self.occupancy == FREE

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates ``(x[nx], y[ny])`` [m] of the cell centres along each axis."""
        ny, nx = self.shape
        x = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        y = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        return x, y

    def world_to_cell(self, xy) -> np.ndarray:
        """Continuous cell coordinates ``(ix, iy)`` of world points ``xy[..., 2]``; integer part = containing cell."""
        xy = np.asarray(xy, dtype=np.float64)
        return (xy - np.asarray(self.origin)) / self.resolution

    def cell_of(self, xy) -> np.ndarray:
        """Integer ``(ix, iy)`` of the cell containing each world point ``xy[..., 2]`` (may be out of range)."""
        return np.floor(self.world_to_cell(xy)).astype(np.int64)

    def cell_value(self, array, xy, outside) -> np.ndarray:
        """``array [ny, nx]`` (on this grid) in the cell containing each world point ``xy [..., 2]``; ``outside`` for
        points off the grid (not the border cell's value: off the grid is not free)."""
        a = np.asarray(array)
        if a.shape != self.shape:
            raise ArgumentError(f"SceneGrid.cell_value: array of shape {a.shape} is not on this {self.shape} grid")
        c = self.cell_of(xy)
        ny, nx = self.shape
        inside = (c[..., 0] >= 0) & (c[..., 0] < nx) & (c[..., 1] >= 0) & (c[..., 1] < ny)
        return np.where(inside, a[np.clip(c[..., 1], 0, ny - 1), np.clip(c[..., 0], 0, nx - 1)], outside)

    def contains(self, xy) -> np.ndarray:
        """Whether world points ``xy[..., 2]`` lie inside the grid's extent."""
        c = self.cell_of(xy)
        ny, nx = self.shape
        return (c[..., 0] >= 0) & (c[..., 0] < nx) & (c[..., 1] >= 0) & (c[..., 1] < ny)

    def sample(self, name, xy) -> np.ndarray:
        """Bilinearly interpolate grid ``name`` (``"sdf"``, ``"friction"``, ..., or any ``[ny, nx]`` array on this
        grid) at world points ``xy[..., 2]``, clamping to the border cells outside the grid."""
        arr = getattr(self, name) if isinstance(name, str) else np.asarray(name)  # widened per gathered cell below
        if arr.shape != self.shape:
            raise ArgumentError(f"SceneGrid.sample: array of shape {arr.shape} is not on this {self.shape} grid")
        c = self.world_to_cell(xy) - 0.5
        ny, nx = arr.shape
        fx = np.clip(c[..., 0], 0.0, nx - 1.0)
        fy = np.clip(c[..., 1], 0.0, ny - 1.0)
        x0 = np.minimum(np.floor(fx).astype(np.int64), nx - 2 if nx > 1 else 0)
        y0 = np.minimum(np.floor(fy).astype(np.int64), ny - 2 if ny > 1 else 0)
        x1, y1 = np.minimum(x0 + 1, nx - 1), np.minimum(y0 + 1, ny - 1)
        tx, ty = fx - x0, fy - y0
        def at(iy, ix):
            return np.asarray(arr[iy, ix], dtype=np.float64)

        return (
            at(y0, x0) * (1 - tx) * (1 - ty)
            + at(y0, x1) * tx * (1 - ty)
            + at(y1, x0) * (1 - tx) * ty
            + at(y1, x1) * tx * ty
        )

    def to_json(self) -> dict:
        """How grid indices map to world coordinates, for machine-readable outputs."""
        ny, nx = self.shape
        return {
            "origin": [float(self.origin[0]), float(self.origin[1])],
            "resolution": float(self.resolution),
            "shape": [int(ny), int(nx)],
            "axis_order": "[iy, ix]: row index is y, column index is x",
            "cell_center": "origin + (index + 0.5) * resolution",
        }


#: What unknown ground looks like to the camera and in renders (linear RGB).
UNKNOWN_COLOR = (0.05, 0.05, 0.05)


def ground_colors(grid) -> np.ndarray:
    """``[ny, nx, 3]`` display colour of the ground material of each cell (dark where unknown)."""
    table = np.array([m.color for m in grid.materials] + [UNKNOWN_COLOR], np.float32)
    idx = np.where(grid.material >= 0, grid.material, len(grid.materials)).astype(np.int64)
    colors = table[idx]
    colors[grid.occupancy == UNKNOWN] = UNKNOWN_COLOR
    return colors


def ground_property_grids(materials, label: np.ndarray) -> dict[str, np.ndarray]:
    """``{property: [ny, nx] float32}`` for every name in :data:`GROUND_PROPERTIES`, from the material label of
    each cell (an index into ``materials``; 0 where a cell has no material)."""
    index = np.where(label >= 0, label, len(materials)).astype(np.int64)
    return {name: np.array([getattr(m, name) for m in materials] + [0.0], np.float32)[index]
            for name in GROUND_PROPERTIES}
