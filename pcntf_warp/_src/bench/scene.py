"""``pcntf bench scene``: importing and loading warehouse-sized maps, against the quadratic reference rasteriser.

The map is a synthetic office floor (:func:`office_map`), a ROS ``map_server`` PGM at 0.05 m/cell of ``n x n``
cells: a building of rooms (walls 0.15 m thick on a jittered 5-8 m grid, one 0.9 m door per wall segment, some
walls left out for open-plan areas), desks and shelves, a few round tables (staircased in the image, as in real
maps), unknown space around the building and in a few closed rooms. It is a pure function of ``n`` and the seed.
``--map arena`` instead tiles the real map ``shared/maps/lse_arena`` (80 x 60 cells) over ``n x n`` cells: about
five times more boxes per area than the office, which is what Newton's per-shape import cost (about 1 ms) feels.

Per size the benchmark times, each as the median of ``repeats`` runs in this process (Warp kernels compiled once
beforehand):

- ``import_s``: what ``pcntf scene import-rosmap MAP.yaml --out S.usda`` does: read and threshold the map, merge
  cells into rectangles, pick the robot pose, author and write the USD, then load it (the command's summary);
- ``load_s``: ``load_scene(S.usda)``: validate with pxr, import with Newton, rasterise (``load_stages_s`` splits
  it: ``newton_s`` is Newton's ``add_usd`` plus ``finalize``, ``raster_s`` the rasteriser);
- at the sizes up to ``--reference-max`` also the reference rasteriser (every cell against every footprint) on
  the same footprints: ``reference_raster_s``, the ``raster_speedup``, whether every grid (occupancy, signed
  distance, friction, rolling resistance, material) is identical, and the largest signed-distance error [m and
  cells] against the reference's exact values.

``exponents`` are the least-squares slopes of log(time) against log(cells) over the sizes (1 = linear).
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

#: Map resolution [m/cell].
RESOLUTION = 0.05
FREE_PIXEL, OCCUPIED_PIXEL, UNKNOWN_PIXEL = 254, 0, 205


def add_arguments(parser) -> None:
    """Options of ``pcntf bench scene``."""
    from ..cli.args import positive_int, seed

    parser.add_argument("--sizes", type=positive_int, nargs="+", default=[500, 1000, 2000, 4000],
                        help="map sizes n (n x n cells at 0.05 m; default: 500 1000 2000 4000)")
    parser.add_argument("--repeats", type=positive_int, default=1,
                        help="timed runs per size (median reported; default 1)")
    parser.add_argument("--reference-max", type=int, default=1000,
                        help="largest n at which the quadratic reference rasteriser also runs (default 1000)")
    parser.add_argument("--seed", type=seed, default=0, help="seed of the office generator")
    parser.add_argument("--map", choices=["office", "arena"], default="office",
                        help="synthetic office (default) or the real lse_arena map tiled")
    parser.add_argument("--threads", type=positive_int, default=None, help="CPU threads (default: all cores)")


def office_map(n: int, seed: int = 0) -> np.ndarray:
    """Pixels ``[n, n]`` (uint8, map_server trinary: 254 free, 0 occupied, 205 unknown) of a synthetic office."""
    rng = np.random.default_rng(seed)
    px = np.full((n, n), UNKNOWN_PIXEL, np.uint8)
    margin = max(4, n // 50)
    a, b = margin, n - margin  # the building [a, b) in both axes
    px[a:b, a:b] = FREE_PIXEL
    wall = 3  # cells (0.15 m)
    door = 18  # cells (0.9 m)

    def lines():
        out, x = [a], a
        while True:
            x += int(rng.integers(100, 161))
            if x > b - 80:
                break
            out.append(x)
        return out + [b - wall]

    xs, ys = lines(), lines()
    px[a:a + wall, a:b] = OCCUPIED_PIXEL
    px[b - wall:b, a:b] = OCCUPIED_PIXEL
    px[a:b, a:a + wall] = OCCUPIED_PIXEL
    px[a:b, b - wall:b] = OCCUPIED_PIXEL
    for horizontal in (True, False):
        fixed, along = (ys, xs) if horizontal else (xs, ys)
        for f in fixed[1:-1]:
            for s0, s1 in zip(along[:-1], along[1:]):
                if rng.random() < 0.12:
                    continue  # open plan: no wall here
                seg = np.s_[f:f + wall, s0:s1 + wall] if horizontal else np.s_[s0:s1 + wall, f:f + wall]
                px[seg] = OCCUPIED_PIXEL
                if s1 - s0 > door + 2 * wall + 4:
                    d = int(rng.integers(s0 + wall + 2, s1 - door - 1))
                    gap = np.s_[f:f + wall, d:d + door] if horizontal else np.s_[d:d + door, f:f + wall]
                    px[gap] = FREE_PIXEL
    yy, xx = np.mgrid[0:n, 0:n]
    for y0, y1 in zip(ys[:-1], ys[1:]):
        for x0, x1 in zip(xs[:-1], xs[1:]):
            ix0, iy0, ix1, iy1 = x0 + wall + 6, y0 + wall + 6, x1 - 6, y1 - 6
            if ix1 - ix0 < 50 or iy1 - iy0 < 50:
                continue
            if rng.random() < 0.03:  # a room nobody mapped
                px[y0 + wall:y1, x0 + wall:x1] = UNKNOWN_PIXEL
                continue
            for _ in range(int(rng.integers(0, 4))):
                w, h = (32, 16) if rng.random() < 0.6 else (8, 40)
                if rng.random() < 0.5:
                    w, h = h, w
                if ix1 - ix0 <= w or iy1 - iy0 <= h:
                    continue
                fx, fy = int(rng.integers(ix0, ix1 - w)), int(rng.integers(iy0, iy1 - h))
                px[fy:fy + h, fx:fx + w] = OCCUPIED_PIXEL
            if rng.random() < 0.1:  # a round table, 0.6 m radius
                cx, cy = (ix0 + ix1) / 2, (iy0 + iy1) / 2
                r = 12
                sl = np.s_[int(cy) - r - 1:int(cy) + r + 2, int(cx) - r - 1:int(cx) + r + 2]
                disc = (xx[sl] + 0.5 - cx) ** 2 + (yy[sl] + 0.5 - cy) ** 2 <= r * r
                px[sl][disc] = OCCUPIED_PIXEL
    return px


#: The real map that ``--map arena`` tiles.
ARENA = Path(__file__).resolve().parents[3].parent / "shared" / "maps" / "lse_arena.pgm"


def arena_map(n: int) -> np.ndarray:
    """Pixels ``[n, n]`` of the real map ``lse_arena`` tiled (and cropped) over ``n x n`` cells."""
    from PIL import Image

    from ..errors import ArgumentError

    if not ARENA.is_file():
        raise ArgumentError(f"--map arena needs the real map {str(ARENA)!r}, which is not present")
    with Image.open(ARENA) as img:
        tile = np.asarray(img.convert("L"))
    reps = (-(-n // tile.shape[0]), -(-n // tile.shape[1]))
    return np.ascontiguousarray(np.tile(tile, reps)[:n, :n])


def write_office_map(folder, n: int, seed: int = 0, kind: str = "office") -> Path:
    """Write :func:`office_map` (or, with ``kind="arena"``, :func:`arena_map`) as ``<kind>_<n>.pgm`` +
    ``<kind>_<n>.yaml`` into ``folder``; return the YAML."""
    from PIL import Image

    folder = Path(folder)
    Image.fromarray(office_map(n, seed) if kind == "office" else arena_map(n)).save(folder / f"{kind}_{n}.pgm")
    yaml = folder / f"{kind}_{n}.yaml"
    yaml.write_text(f"image: {kind}_{n}.pgm\nresolution: {RESOLUTION}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return yaml


def _import(yaml: Path, out: Path):
    """What ``pcntf scene import-rosmap`` does (its summary included)."""
    from ..scenes.authoring import write_scene
    from ..scenes.info import scene_info
    from ..scenes.loader import load_scene
    from ..scenes.rosmap import map_to_description, read_rosmap

    desc = map_to_description(read_rosmap(yaml))
    write_scene(desc, out)
    scene_info(load_scene(out))
    return desc


def _slope(sizes, times) -> float | None:
    """Least-squares slope of log(time) against log(cells)."""
    pts = [(np.log(float(n) ** 2), np.log(t)) for n, t in zip(sizes, times) if t and t > 0]
    if len(pts) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def _median(fn, repeats: int) -> tuple[float, object]:
    samples, result = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        result = fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples), result


def run_benchmark(args) -> dict:
    """Time import and load at each size; compare the rasteriser with the reference where affordable."""
    from ..runtime import default_threads, init_warp
    from ..scenes import loader
    from ..scenes.loader import load_scene, rasterize

    if args.threads is not None:
        os.environ["PCNTF_THREADS"] = str(args.threads)
    threads = default_threads()
    init_warp()
    described = "synthetic office (office_map)" if args.map == "office" else "lse_arena tiled (arena_map)"
    report: dict = {"machine": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
                    "threads": threads, "resolution_m": RESOLUTION, "map": described,
                    "repeats": args.repeats, "sizes": {}}
    with tempfile.TemporaryDirectory(prefix="pcntf-bench-scene-") as tmp:
        tmp = Path(tmp)
        warm = write_office_map(tmp, 300, args.seed)  # compiles every kernel once, outside the timings
        _import(warm, tmp / "warm.usda")
        for n in args.sizes:
            yaml = write_office_map(tmp, n, args.seed, args.map)
            usda = tmp / f"{args.map}_{n}.usda"
            import_s, desc = _median(lambda: _import(yaml, usda), args.repeats)
            load_s, scene = _median(lambda: load_scene(usda), args.repeats)
            row: dict = {"cells": n * n, "size_m": n * RESOLUTION, "obstacle_boxes": len(desc.obstacles),
                         "unknown_regions": len(desc.unknown), "usd_mb": usda.stat().st_size / 2**20,
                         "import_s": import_s, "load_s": load_s}
            ob, te, un = scene.obstacles, scene.terrain, _unknown_footprints(scene)
            mats = scene.grid.materials
            raster_s, grid = _median(lambda: rasterize(ob, te, un, mats, scene.grid.resolution), args.repeats)
            newton_s, _ = _median(lambda: _newton_only(usda), 1)
            row["load_stages_s"] = {"newton_s": newton_s, "raster_s": raster_s}
            visits = loader.Raster(np.asarray(grid.origin), grid.resolution, grid.shape[1], grid.shape[0])
            visits.sdf(ob, 1e6)
            row["sdf_shape_cell_visits"] = visits.visits
            row["sdf_shape_cell_visits_reference"] = grid.occupancy.size * len(ob)
            if n <= args.reference_max:
                ref_s, ref = _median(lambda: rasterize(ob, te, un, mats, scene.grid.resolution, reference=True), 1)
                err = float(np.abs(grid.sdf.astype(np.float64) - ref.sdf).max())
                row["reference"] = {
                    "reference_raster_s": ref_s, "raster_speedup": ref_s / raster_s,
                    "identical_grids": all(np.array_equal(getattr(grid, k), getattr(ref, k)) for k in (
                        "occupancy", "sdf", "friction", "rolling_resistance", "material")),
                    "occupancy_identical": bool(np.array_equal(grid.occupancy, ref.occupancy)),
                    "sdf_max_error_m": err, "sdf_max_error_cells": err / grid.resolution,
                }
            report["sizes"][str(n)] = row
    sizes = [int(k) for k in report["sizes"]]
    rows = list(report["sizes"].values())
    report["exponents"] = {
        "import": _slope(sizes, [r["import_s"] for r in rows]),
        "load": _slope(sizes, [r["load_s"] for r in rows]),
        "raster": _slope(sizes, [r["load_stages_s"]["raster_s"] for r in rows]),
        "newton": _slope(sizes, [r["load_stages_s"]["newton_s"] for r in rows]),
        "reference_raster": _slope([n for n, r in zip(sizes, rows) if "reference" in r],
                                   [r["reference"]["reference_raster_s"] for r in rows if "reference" in r]),
    }
    big = report["sizes"].get("4000")
    report["targets"] = {
        "import_4000_s<=15": None if big is None else big["import_s"] <= 15.0,
        "load_4000_s<=15": None if big is None else big["load_s"] <= 15.0,
        "reference_grids_identical": all(r["reference"]["identical_grids"] for r in rows if "reference" in r),
    }
    return report


def _unknown_footprints(scene):
    """The unknown regions of a loaded scene (the loader keeps them only in the grid)."""
    from pxr import Usd

    from ..scenes import loader

    stage = Usd.Stage.Open(scene.path)
    return loader._footprints(stage, scene.model, scene.grid.materials, scene.path)[2]


def _newton_only(usda: Path):
    from pxr import Usd

    from ..scenes import loader

    stage = Usd.Stage.Open(str(usda))
    return loader._newton_model(stage, loader._read_materials(stage, str(usda)), str(usda))
