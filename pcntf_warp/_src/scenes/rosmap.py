"""Import ROS ``map_server`` occupancy maps (image + YAML) as pcntf scenes.

The YAML gives ``image`` (path relative to the YAML), ``resolution`` [m/cell], ``origin`` ``[x, y, yaw]`` of the
image's lower-left pixel, ``negate``, ``occupied_thresh`` and ``free_thresh``, and optionally ``mode`` (only
``trinary``, the default, is supported). A pixel value ``p`` gives occupancy probability ``(255 - p) / 255`` (or
``p / 255`` when ``negate``); above ``occupied_thresh`` the cell is an obstacle, below ``free_thresh`` it is free,
in between it is unknown and stays unknown in the scene. Image row 0 is the top of the map (largest y).

Occupied and unknown cells are merged into axis-aligned rectangles (obstacle boxes and unknown regions), and one
ground patch of a chosen material covers the map, so that loading the scene at the map's resolution reproduces the
map cell for cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MapError
from .authoring import Box, SceneDescription
from .grid import FREE, OBSTACLE, UNKNOWN
from .materials import MATERIALS
from .robot import RobotSpec

OBSTACLE_HEIGHT = 1.0  # [m] walls of imported maps
MAP_WALL_COLOR = (0.55, 0.55, 0.6)


@dataclass(frozen=True)
class OccupancyMap:
    """A decoded occupancy map: ``cells[ny, nx]`` in FREE / OBSTACLE / UNKNOWN, row 0 at the bottom (y up)."""

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float]
    source: str


def read_rosmap(yaml_path) -> OccupancyMap:
    """Read and decode a map_server YAML and its image, raising :class:`MapError` naming the file and key."""
    import yaml

    path = Path(yaml_path)
    if not path.is_file():
        raise MapError(f"{str(path)!r}: map YAML does not exist")
    try:
        meta = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise MapError(f"{str(path)!r}: not valid YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(meta, dict):
        raise MapError(f"{str(path)!r}: expected a mapping of map_server keys, got {type(meta).__name__}")

    def key(name, cast, default=None):
        if name not in meta:
            if default is not None:
                return default
            raise MapError(f"{str(path)!r}: required key {name!r} is missing")
        try:
            return cast(meta[name])
        except (TypeError, ValueError):
            raise MapError(f"{str(path)!r}: key {name!r} has invalid value {meta[name]!r}") from None

    resolution = key("resolution", float)
    if not (math.isfinite(resolution) and resolution > 0):
        raise MapError(f"{str(path)!r}: key 'resolution' must be > 0, got {resolution}")
    origin = key("origin", lambda v: [float(x) for x in v])
    if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
        raise MapError(f"{str(path)!r}: key 'origin' must be [x, y, yaw], got {meta['origin']!r}")
    if abs(origin[2]) > 1e-9:
        raise MapError(f"{str(path)!r}: key 'origin' has yaw {origin[2]}; only unrotated maps (yaw 0) are supported")
    negate = key("negate", int, 0)
    occ_t, free_t = key("occupied_thresh", float), key("free_thresh", float)
    if not (0.0 <= free_t < occ_t <= 1.0):
        raise MapError(f"{str(path)!r}: need 0 <= free_thresh < occupied_thresh <= 1, got {free_t}, {occ_t}")
    mode = key("mode", str, "trinary")
    if mode != "trinary":
        raise MapError(f"{str(path)!r}: key 'mode' is {mode!r}; only 'trinary' is supported")
    image_path = path.parent / key("image", str)
    pixels, transparent = _read_image(image_path)
    occ = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
    cells = np.full(occ.shape, UNKNOWN, np.int8)
    cells[occ > occ_t] = OBSTACLE
    cells[occ < free_t] = FREE
    cells[transparent] = UNKNOWN  # map_server: fully transparent pixels are unknown whatever their value
    return OccupancyMap(cells=cells[::-1].copy(), resolution=resolution, origin=(origin[0], origin[1]),
                        source=str(path))


def _read_image(image_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Grey values ``[H, W]`` (the mean of the colour channels, as map_server takes them) and the mask of fully
    transparent pixels."""
    from PIL import Image, UnidentifiedImageError

    if not image_path.is_file():
        raise MapError(f"{str(image_path)!r}: map image does not exist")
    try:
        with Image.open(image_path) as img:
            has_alpha = img.mode in ("LA", "RGBA", "PA") or "transparency" in img.info
            rgba = np.asarray(img.convert("RGBA"), dtype=np.float64)
    except (UnidentifiedImageError, OSError) as exc:
        raise MapError(f"{str(image_path)!r}: unreadable map image ({exc})") from None
    if rgba.size == 0:
        raise MapError(f"{str(image_path)!r}: map image is empty")
    transparent = (rgba[..., 3] == 0) if has_alpha else np.zeros(rgba.shape[:2], bool)
    return rgba[..., :3].mean(axis=2), transparent


def merge_rectangles(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the True cells of ``mask[ny, nx]`` exactly with disjoint rectangles ``(ix0, iy0, ix1, iy1)``
    (half-open), greedily: maximal runs per row, extended upwards while the rows below repeat the run."""
    ny, nx = mask.shape
    used = np.zeros_like(mask, dtype=bool)
    rects = []
    for iy in range(ny):
        ix = 0
        while ix < nx:
            if not mask[iy, ix] or used[iy, ix]:
                ix += 1
                continue
            ix1 = ix
            while ix1 < nx and mask[iy, ix1] and not used[iy, ix1]:
                ix1 += 1
            iy1 = iy + 1
            while iy1 < ny and mask[iy1, ix:ix1].all() and not used[iy1, ix:ix1].any():
                iy1 += 1
            used[iy:iy1, ix:ix1] = True
            rects.append((ix, iy, ix1, iy1))
            ix = ix1
    return rects


def map_to_description(occ: OccupancyMap, ground: str = "tile", robot: RobotSpec | None = None,
                       episodes: int = 0, seed: int = 0) -> SceneDescription:
    """A scene description of an occupancy map: obstacle boxes, unknown regions, one ground patch."""
    from ..errors import ArgumentError

    if ground not in MATERIALS:
        raise ArgumentError(f"unknown ground material {ground!r}; known: {sorted(MATERIALS)}")
    res, (ox, oy) = occ.resolution, occ.origin
    ny, nx = occ.cells.shape
    desc = SceneDescription(robot=robot or RobotSpec(), resolution=res, suite="rosmap", seed=seed,
                            description=f"imported from {Path(occ.source).name}")
    desc.add_terrain("ground", Box((ox + nx * res / 2, oy + ny * res / 2), (nx * res, ny * res)), MATERIALS[ground])

    def box(r):
        ix0, iy0, ix1, iy1 = r
        return Box((ox + (ix0 + ix1) * res / 2, oy + (iy0 + iy1) * res / 2), ((ix1 - ix0) * res, (iy1 - iy0) * res))

    for i, r in enumerate(merge_rectangles(occ.cells == OBSTACLE)):
        desc.add_obstacle(f"occupied_{i:04d}", box(r), OBSTACLE_HEIGHT, MAP_WALL_COLOR)
    desc.unknown.extend(box(r) for r in merge_rectangles(occ.cells == UNKNOWN))
    if episodes:
        from .suites import sample_episodes

        size = min(nx, ny) * res
        try:
            sample_episodes(desc, np.random.default_rng(seed), episodes, min_distance=0.4 * size)
        except ArgumentError as exc:
            raise MapError(f"{occ.source!r}: cannot place {episodes} episodes ({exc})") from None
        desc.robot_pose = desc.episodes[0].start
    else:
        _free_robot_pose(desc, occ)
    return desc


def _free_robot_pose(desc: SceneDescription, occ: OccupancyMap) -> None:
    """Put the robot's default pose at the free cell with the largest clearance."""
    from .suites import description_grid

    grid = description_grid(desc)
    sdf = np.where(grid.occupancy == FREE, grid.sdf, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(sdf)), sdf.shape)
    xs, ys = grid.cell_centers()
    if sdf[iy, ix] < desc.robot.footprint_radius:
        raise MapError(f"{occ.source!r}: no free cell leaves room for the robot footprint "
                       f"({desc.robot.footprint_radius} m)")
    desc.robot_pose = (float(xs[ix]), float(ys[iy]), 0.0)
