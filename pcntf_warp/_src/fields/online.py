"""An occupancy map built online from the robot's depth camera: the geometry Active NTF learns from.

Every pixel of a depth frame is back-projected through the camera model the renderer uses
(:class:`~pcntf_warp._src.sim.sensors.CameraConfig`: pinhole, mounted ``mount_forward`` ahead of the axle and
``mount_height`` up, pitched down by ``pitch_deg``; depth along the optical axis, 0 = no return):

- a return higher than ``obstacle_height`` above the ground is an obstacle hit: its cell counts one *hit*;
- a return at ground level is a ground hit: its cell is seen free, and its colour (nearest material colour of the
  scene's material table) gives the cell's material class, what the physics decoder reads;
- the ground cells under the ray before its return (sampled every ``step``) are seen free, one *pass* each, where
  the ray runs no higher than ``free_height`` above them (default: the camera's mounting height, so rays that
  climb do not certify the ground under them: the ray certifies only that no obstacle at least as tall as its
  height stands there, and the scenes' obstacles are extruded at least that tall);
- a pixel without a return marks nothing (the ray may have passed over a low obstacle).

A cell is ``OBSTACLE`` once its hits reach its passes (hits are rarer and more certain), ``FREE`` once it has been
passed or seen as ground, ``UNKNOWN`` until then; the disc of ``robot_radius`` under the robot is assumed free (it
stands there), a mark kept apart from the camera's passes so that the first hit of an obstacle seen later wins.
:meth:`OnlineMap.to_grid` turns the map into a :class:`~pcntf_warp._src.scenes.grid.SceneGrid` for the speed
models and the solvers: signed distance from the observed obstacles only, truncated at ``sdf_range`` (unknown
space counts as free for the distance, the optimistic convention every method shares), material and coefficients
from the observed ground class, the default material where the ground was not seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError
from ..scenes.grid import FREE, OBSTACLE, UNKNOWN, SceneGrid


@dataclass(frozen=True)
class OnlineMapConfig:
    """How depth returns become occupancy (lengths [m])."""

    obstacle_height: float = 0.05  # returns above this height are obstacle hits
    free_height: float = 0.0  # a ray marks ground free only where it runs this low; 0 = the camera's mount height
    step: float = 0.0  # spacing of the free-space samples along a ray; 0 = half the map resolution
    sdf_range: float = 1.0  # the signed distance is exact up to this distance, clipped beyond it
    robot_radius: float = 0.0  # the disc marked free under the robot at each frame (0: nothing)

    def __post_init__(self):
        for name in ("obstacle_height", "sdf_range"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ArgumentError(f"OnlineMapConfig.{name} must be a finite number > 0 [m], got {v!r}")
        for name in ("step", "robot_radius", "free_height"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError(f"OnlineMapConfig.{name} must be a finite number >= 0 [m], got {v!r}")


class OnlineMap:
    """Occupancy, observation counts and material classes on a fixed grid (origin, resolution, shape)."""

    def __init__(self, origin, resolution: float, shape, camera=None, materials=(), config=OnlineMapConfig()):
        from ..sim.sensors import CameraConfig

        if not (math.isfinite(resolution) and resolution > 0):
            raise ArgumentError(f"OnlineMap resolution must be > 0 [m], got {resolution!r}")
        ny, nx = (int(v) for v in shape)
        if ny < 1 or nx < 1:
            raise ArgumentError(f"OnlineMap shape must be positive (ny, nx), got {tuple(shape)}")
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)
        self.camera = camera if camera is not None else CameraConfig()
        self.materials = tuple(materials)
        self.config = config
        self.hits = np.zeros((ny, nx), np.int32)
        self.passes = np.zeros((ny, nx), np.int32)
        self.ground_votes = np.zeros((max(1, len(self.materials)), ny, nx), np.int32)
        self.assumed = np.zeros((ny, nx), bool)  # the disc under the robot (no camera pass)
        self.frames = 0
        self.revision = 0  # moves when a frame changes the occupancy or a ground class

    @classmethod
    def like(cls, grid: SceneGrid, camera=None, config=OnlineMapConfig()) -> "OnlineMap":
        """An empty map on the grid of ``grid`` with its material table (nothing of its occupancy is used)."""
        return cls(grid.origin, grid.resolution, grid.shape, camera, grid.materials, config)

    @property
    def shape(self) -> tuple[int, int]:
        return self.hits.shape

    @property
    def occupancy(self) -> np.ndarray:
        """``[ny, nx]`` int8: ``FREE``, ``OBSTACLE`` or ``UNKNOWN`` (see the module docstring)."""
        occ = np.full(self.shape, UNKNOWN, np.int8)
        occ[(self.passes > 0) | self.assumed] = FREE
        occ[(self.hits > 0) & (self.hits >= self.passes)] = OBSTACLE
        return occ

    @property
    def material(self) -> np.ndarray:
        """``[ny, nx]`` int16 index of the most often seen ground material, -1 where the ground was not seen."""
        seen = self.ground_votes.sum(0) > 0
        return np.where(seen, self.ground_votes.argmax(0), -1).astype(np.int16)

    def known_fraction(self) -> float:
        return float((self.occupancy != UNKNOWN).mean())

    def integrate(self, poses, depth, rgb=None) -> int:
        """Add frames taken at robot poses ``poses [F, 3]`` (x, y [m], yaw [rad]): ``depth [F, H, W]`` [m] and
        optionally ``rgb [F, 3, H, W]`` in [0, 1] (material classes). Returns how many cells became known."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        depth = np.asarray(depth, dtype=np.float64)
        cam = self.camera
        if depth.ndim == 2:
            depth = depth[None]
        if depth.shape != (len(poses), cam.height, cam.width):
            raise ArgumentError(f"OnlineMap.integrate: depth must be [F, {cam.height}, {cam.width}] for {len(poses)} "
                                f"poses, got {list(depth.shape)}")
        if not (np.isfinite(poses).all() and np.isfinite(depth).all()) or (depth < 0).any():
            raise ArgumentError("OnlineMap.integrate: poses and depth must be finite and depth >= 0")
        if rgb is not None:
            rgb = np.asarray(rgb, dtype=np.float64).reshape(len(poses), 3, cam.height, cam.width)
        occ_before, material_before = self.occupancy, self.material
        origin, rays, axis_dot = self._rays(poses)  # [F, 3], [F, P, 3], [F, P]
        d = depth.reshape(len(poses), -1)
        ret = d > 0
        t = np.where(ret, d / axis_dot, 0.0)  # distance along the ray
        pts = origin[:, None] + rays * t[..., None]  # [F, P, 3]
        obstacle = ret & (pts[..., 2] > self.config.obstacle_height)
        ground = ret & ~obstacle
        # free space under each returning ray, from the camera's ground point to just before the return
        start = origin[:, None, :2]
        end = pts[..., :2]
        length = np.linalg.norm(end - start, axis=-1)
        step = self.config.step or 0.5 * self.resolution
        n = int(np.ceil(length[ret].max() / step)) + 1 if ret.any() else 0
        if n > 0:
            frac = np.arange(n) * step  # [S] metres along the ray
            stop = np.where(obstacle, length - self.resolution, length)  # never the hit cell itself
            inside = ret[..., None] & (frac[None, None] <= stop[..., None])
            # the ray's height over each sample, linear in the horizontal distance
            z0, z1 = origin[:, None, 2:3], pts[..., 2:3]
            height = z0 + (z1 - z0) * frac[None, None] / np.maximum(length, 1e-12)[..., None]
            inside &= height <= (self.config.free_height or cam.mount_height) + 1e-9
            direction = (end - start) / np.maximum(length, 1e-12)[..., None]
            samples = start[..., None, :] + direction[..., None, :] * frac[:, None]  # [F, P, S, 2]
            self._count(self.passes, samples[inside])
        self._count(self.passes, pts[ground][:, :2])
        self._count(self.hits, pts[obstacle][:, :2])
        if rgb is not None and self.materials:
            colors = np.moveaxis(rgb.reshape(len(poses), 3, -1), 1, -1)[ground]  # [G, 3]
            table = np.asarray([m.color for m in self.materials])
            label = np.argmin(((colors[:, None] - table[None]) ** 2).sum(-1), axis=1)
            cells = self._cells(pts[ground][:, :2])
            ok = cells[:, 0] >= 0
            np.add.at(self.ground_votes, (label[ok], cells[ok, 1], cells[ok, 0]), 1)
        if self.config.robot_radius > 0:
            self._mark_disc(poses[:, :2], self.config.robot_radius)
        self.frames += len(poses)
        occ = self.occupancy
        if not (np.array_equal(occ, occ_before) and np.array_equal(self.material, material_before)):
            self.revision += 1
        return int(((occ != UNKNOWN) & (occ_before == UNKNOWN)).sum())

    def to_grid(self) -> SceneGrid:
        """The map as a :class:`SceneGrid` (see the module docstring for how unknown space is filled)."""
        from ..scenes.materials import MATERIALS

        occ = self.occupancy
        materials = self.materials or (MATERIALS["tile"],)
        label = self.material
        label = np.where(label >= 0, label, 0).astype(np.int16)  # unseen ground: the first (default) material
        friction = np.asarray([m.friction for m in materials], np.float32)[label]
        rolling = np.asarray([m.rolling_resistance for m in materials], np.float32)[label]
        sdf = truncated_sdf(occ == OBSTACLE, self.resolution, self.config.sdf_range)
        return SceneGrid(self.origin, self.resolution, occ, sdf, friction, rolling, label, materials)

    # -- internals -------------------------------------------------------------------------------------------
    def _rays(self, poses):
        """Camera origins ``[F, 3]``, unit rays ``[F, P, 3]`` (pixel order v-major) and ``ray . axis`` ``[F, P]``,
        the geometry of ``kernels.sensors.render_rgbd``."""
        cam = self.camera
        focal = 0.5 * cam.width / math.tan(math.radians(cam.hfov_deg) / 2)
        v, u = np.meshgrid(np.arange(cam.height), np.arange(cam.width), indexing="ij")
        px = ((u + 0.5 - 0.5 * cam.width) / focal).reshape(-1)
        py = ((0.5 * cam.height - v - 0.5) / focal).reshape(-1)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        zeros = np.zeros_like(c)
        fwd = np.stack([c, s, zeros], -1)
        left = np.stack([-s, c, zeros], -1)
        up = np.array([0.0, 0.0, 1.0])
        cp, sp = math.cos(math.radians(cam.pitch_deg)), math.sin(math.radians(cam.pitch_deg))
        axis = fwd * cp - up * sp
        cam_up = fwd * sp + up * cp
        origin = np.stack([poses[:, 0], poses[:, 1], zeros], -1) + fwd * cam.mount_forward + up * cam.mount_height
        rays = axis[:, None] - left[:, None] * px[None, :, None] + cam_up[:, None] * py[None, :, None]
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return origin, rays, np.maximum((rays * axis[:, None]).sum(-1), 1e-3)

    def _cells(self, xy) -> np.ndarray:
        """Integer ``(ix, iy)`` of world points ``[N, 2]``; ``(-1, -1)`` outside the map."""
        c = np.floor((np.asarray(xy) - np.asarray(self.origin)) / self.resolution).astype(np.int64)
        ny, nx = self.shape
        out = (c[:, 0] < 0) | (c[:, 0] >= nx) | (c[:, 1] < 0) | (c[:, 1] >= ny)
        c[out] = -1
        return c

    def _count(self, counts: np.ndarray, xy) -> None:
        c = self._cells(np.asarray(xy).reshape(-1, 2))
        c = c[c[:, 0] >= 0]
        np.add.at(counts, (c[:, 1], c[:, 0]), 1)

    def _mark_disc(self, centers, radius: float) -> None:
        """Assume free the cells whose centres lie within ``radius`` [m] of each centre's cell centre (integer
        offsets from that cell, so the disc has no holes wherever the robot stands in its cell)."""
        r = int(math.ceil(radius / self.resolution))
        offsets = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
        offsets = offsets[np.hypot(*offsets.T) * self.resolution <= radius]
        ny, nx = self.shape
        for c in self._cells(np.asarray(centers).reshape(-1, 2)):
            if c[0] < 0:
                continue
            cells = c[None] + offsets
            cells = cells[(cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny)]
            self.assumed[cells[:, 1], cells[:, 0]] = True


def truncated_sdf(obstacle: np.ndarray, resolution: float, max_distance: float) -> np.ndarray:
    """Signed distance [m] of every cell centre to the nearest cell of the other class (positive in free space,
    negative in obstacles), minus half a cell so that it measures to the cell boundary, exact up to
    ``max_distance`` and clipped there. Squared distances are separable: a windowed minimum along rows, then along
    columns (``2 (2R + 1)`` shifted array operations for ``R = max_distance / resolution`` cells)."""
    def one_sided(source: np.ndarray) -> np.ndarray:
        r = int(math.ceil(max_distance / resolution))
        big = float((2 * r + 2) ** 2)
        ny, nx = source.shape
        row = np.full(source.shape, big)
        for dx in range(-min(r, nx - 1), min(r, nx - 1) + 1):  # a shift past the edge brings nothing in
            shifted = np.full(source.shape, False)
            if dx >= 0:
                shifted[:, : nx - dx] = source[:, dx:]
            else:
                shifted[:, -dx:] = source[:, : nx + dx]
            row = np.where(shifted, np.minimum(row, dx * dx), row)
        out = np.full(source.shape, big)
        for dy in range(-min(r, ny - 1), min(r, ny - 1) + 1):
            shifted = np.full(source.shape, big)
            if dy >= 0:
                shifted[: ny - dy] = row[dy:]
            else:
                shifted[-dy:] = row[: ny + dy]
            out = np.minimum(out, shifted + dy * dy)
        return np.minimum(np.sqrt(out) * resolution - 0.5 * resolution, max_distance)

    if not obstacle.any():
        return np.full(obstacle.shape, max_distance, np.float32)
    # Only the box around the obstacle cells, widened by the range and a cell, can differ from max_distance: an
    # online map's obstacles cover a small part of it (the same values as the whole grid, tested).
    r = int(math.ceil(max_distance / resolution)) + 1
    iy, ix = np.nonzero(obstacle)
    box = (slice(max(0, iy.min() - r), iy.max() + r + 1), slice(max(0, ix.min() - r), ix.max() + r + 1))
    crop = obstacle[box]
    outside = one_sided(crop)
    inside = one_sided(~crop) if (~crop).any() else np.full(crop.shape, max_distance)
    out = np.full(obstacle.shape, max_distance, np.float32)
    out[box] = np.where(crop, -inside, outside)
    return out
