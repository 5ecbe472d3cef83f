"""Import ROS ``map_server`` occupancy maps (image + YAML) as pcntf scenes.

The YAML gives ``image`` (path relative to the YAML), ``resolution`` [m/cell], ``origin`` ``[x, y, yaw]`` of the
image's lower-left pixel, ``negate``, ``occupied_thresh`` and ``free_thresh``, and optionally ``mode`` (only
``trinary``, the default, is supported). A pixel value ``p`` gives occupancy probability ``(255 - p) / 255`` (or
``p / 255`` when ``negate``); above ``occupied_thresh`` the cell is an obstacle, below ``free_thresh`` it is free,
in between it is unknown and stays unknown in the scene. Image row 0 is the top of the map (largest y).
16-bit images (PGM with a maxval above 255, 16-bit greyscale PNG) are read at 16 bits and thresholded against
their full scale (map_server's ``p / maxval``; Pillow rescales any PGM maxval to the full 8- or 16-bit range).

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
#: The most shapes (obstacle rectangles + unknown regions) an imported map may merge into. Every shape is a USD
#: prim that Newton imports at roughly 1.6 k shapes/s, so a noisy map is refused in seconds instead of spending
#: hours authoring and importing millions of one-cell boxes; clean the map (e.g. a morphological opening) first.
MAX_MAP_SHAPES = 50_000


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
    pixels, transparent, full = _read_image(image_path)
    occ = pixels / full if negate else (full - pixels) / full
    del pixels
    cells = np.full(occ.shape, UNKNOWN, np.int8)
    cells[occ > occ_t] = OBSTACLE
    cells[occ < free_t] = FREE
    cells[transparent] = UNKNOWN  # map_server: fully transparent pixels are unknown whatever their value
    return OccupancyMap(cells=cells[::-1].copy(), resolution=resolution, origin=(origin[0], origin[1]),
                        source=str(path))


def _read_image(image_path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """Grey values ``[H, W]`` (the mean of the colour channels, as map_server takes them), the mask of fully
    transparent pixels and the full-scale value (255, or 65535 for 16-bit images)."""
    from PIL import Image, UnidentifiedImageError

    from .loader import MAX_GRID_CELLS

    if not image_path.is_file():
        raise MapError(f"{str(image_path)!r}: map image does not exist")
    try:
        with Image.open(image_path) as img:
            w, h = img.size
            if w * h > MAX_GRID_CELLS:
                raise MapError(f"{str(image_path)!r}: map image has {w} x {h} = {w * h} cells, more than the limit of "
                               f"{MAX_GRID_CELLS} cells (MAX_GRID_CELLS); downsample the map")
            if img.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):  # 16-bit greyscale (PGM maxval > 255, PNG)
                grey = np.asarray(img).astype(np.float64)
                if grey.size and (grey.min() < 0 or grey.max() > 65535):
                    raise MapError(f"{str(image_path)!r}: {img.mode} map image holds values outside 0..65535; only 8- "
                                   "and 16-bit greyscale or colour images are supported")
                return grey, np.zeros(grey.shape, bool), 65535.0
            if img.mode == "F" or img.mode.startswith("I;"):
                raise MapError(f"{str(image_path)!r}: map image mode {img.mode!r} is not supported (use 8- or 16-bit "
                               "greyscale or 8-bit colour)")
            if img.mode == "L" and "transparency" not in img.info:
                grey = np.asarray(img).astype(np.float64)
                return grey, np.zeros(grey.shape, bool), 255.0
            has_alpha = img.mode in ("LA", "RGBA", "PA") or "transparency" in img.info
            rgba = np.asarray(img.convert("RGBA"))
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise MapError(f"{str(image_path)!r}: unreadable map image ({' '.join(str(exc).split())})") from None
    if rgba.size == 0:
        raise MapError(f"{str(image_path)!r}: map image is empty")
    transparent = (rgba[..., 3] == 0) if has_alpha else np.zeros(rgba.shape[:2], bool)
    return rgba[..., :3].astype(np.float64).mean(axis=2), transparent, 255.0


def merge_rectangles(mask: np.ndarray, limit: int | None = None) -> list[tuple[int, int, int, int]]:
    """Cover the True cells of ``mask[ny, nx]`` exactly with disjoint rectangles ``(ix0, iy0, ix1, iy1)``
    (half-open), greedily: maximal runs per row, extended upwards while the rows below repeat the run
    (``kernels.raster.merge_rectangles``, linear in the cells). With ``limit``, returns ``None`` as soon as more
    than ``limit`` rectangles are needed."""
    from kernels import raster as K

    from ..runtime import init_warp

    wp = init_warp()
    mask = np.ascontiguousarray(mask, dtype=bool)
    if mask.size == 0 or not mask.any():
        return []
    d_mask = wp.array(mask.view(np.uint8), dtype=wp.uint8, device="cpu")
    count = wp.zeros(1, dtype=int, device="cpu")
    stop = mask.size if limit is None else int(limit)

    def run(capacity):
        used = wp.zeros(mask.shape, dtype=wp.uint8, device="cpu")
        rects = wp.empty(max(capacity, 1), dtype=wp.vec4i, device="cpu")
        wp.load_module(K, device="cpu")
        wp.launch(K.merge_rectangles, dim=1, inputs=[d_mask, used, capacity, stop, rects, count], device="cpu")
        return rects, int(count.numpy()[0])

    _, n = run(0)  # count first, then fill an array of the right size
    if n > stop:
        return None
    rects, n = run(n)
    return [tuple(int(v) for v in r) for r in rects.numpy()[:n]]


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

    obstacles = merge_rectangles(occ.cells == OBSTACLE, limit=MAX_MAP_SHAPES)
    unknown = None if obstacles is None else merge_rectangles(occ.cells == UNKNOWN, MAX_MAP_SHAPES - len(obstacles))
    if unknown is None:
        raise MapError(f"{occ.source!r}: the map's occupied and unknown cells need more than {MAX_MAP_SHAPES} "
                       f"rectangles (MAX_MAP_SHAPES; {nx} x {ny} cells, {int((occ.cells == OBSTACLE).sum())} "
                       "occupied): the map is too fragmented (noisy) to import as boxes; clean or downsample it")
    for i, r in enumerate(obstacles):
        desc.add_obstacle(f"occupied_{i:04d}", box(r), OBSTACLE_HEIGHT, MAP_WALL_COLOR)
    desc.unknown.extend(box(r) for r in unknown)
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
    """Put the robot's default pose at the free cell with the largest clearance (the signed distance to the
    obstacle boxes on the map's own grid: the grid the loader rebuilds, without painting or unknown regions)."""
    from .loader import Footprints, Raster, grid_shape

    ny, nx = occ.cells.shape
    res = occ.resolution
    free = occ.cells == FREE
    origin, _, _ = grid_shape(occ.origin, occ.origin, res)
    if desc.obstacles:
        fp = Footprints.stack([dict(kind=0, center=o.shape.center, half=(o.shape.size[0] / 2, o.shape.size[1] / 2))
                               for o in desc.obstacles])
        sdf = Raster(origin, res, nx, ny).sdf(fp, float(np.hypot(nx, ny) * res + 1.0))
    else:
        sdf = np.full((ny, nx), np.hypot(nx, ny) * res + 1.0, np.float32)
    sdf = np.where(free, sdf, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(sdf)), sdf.shape)
    if sdf[iy, ix] < desc.robot.footprint_radius:
        raise MapError(f"{occ.source!r}: no free cell leaves room for the robot footprint "
                       f"({desc.robot.footprint_radius} m)")
    desc.robot_pose = (float(origin[0] + (ix + 0.5) * res), float(origin[1] + (iy + 0.5) * res), 0.0)
