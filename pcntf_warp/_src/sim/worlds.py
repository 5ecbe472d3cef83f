"""Scene grids packed for the kernels: the ``kernels.layout.Grids`` struct, shared by rollouts and rendering."""

from __future__ import annotations

import numpy as np

from kernels import layout
from kernels.layout import GROUND_FIELDS

from ..errors import ArgumentError
from ..runtime import init_warp, resolve_device
from ..scenes.grid import MAX_FRICTION, SceneGrid


def pack_grids(grids: list[SceneGrid], device: str):
    """The ``Grids`` struct (origin, resolution, shape, flat offset of each world) of ``grids`` on ``device``."""
    wp = init_warp()
    packed = layout.Grids()
    packed.origin = wp.array(np.array([g.origin for g in grids], np.float32), dtype=wp.vec2, device=device)
    packed.resolution = wp.array(np.array([g.resolution for g in grids], np.float32), dtype=float, device=device)
    packed.nx = wp.array(np.array([g.shape[1] for g in grids], np.int32), dtype=int, device=device)
    packed.ny = wp.array(np.array([g.shape[0] for g in grids], np.int32), dtype=int, device=device)
    offsets = np.cumsum([0] + [g.shape[0] * g.shape[1] for g in grids[:-1]])
    packed.offset = wp.array(offsets.astype(np.int32), dtype=int, device=device)
    return packed


def pack_cells(grids: list[SceneGrid], values, dtype, device: str):
    """One flat device array of ``values(grid)`` (``[ny, nx, ...]`` per grid) in the ``Grids`` cell order."""
    wp = init_warp()
    flat = [np.asarray(values(g), np.float32).reshape(g.shape[0] * g.shape[1], -1) for g in grids]
    return wp.array(np.concatenate(flat), dtype=dtype, device=device)


class WorldStack:
    """Scene grids packed for the rollout kernel (``kernels.layout.Grids``) with their ground fields
    (``GROUND_FIELDS``) per cell; rollouts pick a world by index."""

    def __init__(self, grids: list[SceneGrid] | SceneGrid, device: str = "cpu"):
        grids = [grids] if isinstance(grids, SceneGrid) else list(grids)
        if not grids:
            raise ArgumentError("WorldStack needs at least one SceneGrid")
        self.grids, self.device = grids, resolve_device(device)
        #: ``[W]`` the largest ground friction of each world [-]
        self.max_friction = np.array([float(np.max(g.friction, initial=0.0)) for g in grids])
        for i, mu in enumerate(self.max_friction):
            if not (np.isfinite(mu) and mu <= MAX_FRICTION):
                raise ArgumentError(f"grid {i}: ground friction must lie in [0, {MAX_FRICTION}], got {mu}")
        self.packed = pack_grids(grids, self.device)
        self.ground = pack_cells(grids, lambda g: np.stack([getattr(g, f) for f in GROUND_FIELDS], axis=-1),
                                 layout.GroundSample, self.device)

    def __len__(self) -> int:
        return len(self.grids)

    def kernel_args(self) -> list:
        """The kernels' ``grids`` and ``ground`` arguments."""
        return [self.packed, self.ground]
