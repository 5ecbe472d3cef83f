"""The binned rasteriser against the quadratic reference kernels, and its linear cost (counted, not timed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pcntf_warp._src.scenes.grid import Material
from pcntf_warp._src.scenes.loader import Footprints, Raster, rasterize

GRIDS = ("occupancy", "sdf", "friction", "rolling_resistance", "material")
MATS = (Material("a", 0.5, 0.01, (1.0, 1.0, 1.0)), Material("b", 0.8, 0.02, (0.0, 0.0, 0.0)))


def _both(obstacles, terrain, unknown, materials, res):
    return (rasterize(obstacles, terrain, unknown, materials, res),
            rasterize(obstacles, terrain, unknown, materials, res, reference=True))


def _assert_same(new, ref):
    assert new.shape == ref.shape and new.origin == ref.origin
    np.testing.assert_array_equal(new.occupancy, ref.occupancy)
    # exact at every cell centre (the reference's own floats); the contract is half a cell
    assert np.abs(new.sdf.astype(np.float64) - ref.sdf).max() <= 0.5 * ref.resolution
    for name in GRIDS:
        np.testing.assert_array_equal(getattr(new, name), getattr(ref, name), err_msg=name)


def _random_footprints(rng, n, extent, size, materials=False):
    rows = []
    for _ in range(n):
        if rng.random() < 0.3:
            rows.append(dict(kind=1, center=tuple(rng.uniform(0, extent, 2)), half=(rng.uniform(0.01, size), 0.0)))
        else:
            rows.append(dict(kind=0, center=tuple(rng.uniform(0, extent, 2)), yaw=rng.uniform(-3.2, 3.2),
                             half=tuple(rng.uniform(0.005, size, 2))))
        if materials:
            rows[-1].update(material=int(rng.integers(0, 2)))
    return Footprints.stack(rows)


@pytest.mark.parametrize("suite, seed", [("rooms", 3), ("heldout", 1), ("terrain", 2)])
def test_generated_suites_match_the_reference(suite, seed):
    from pcntf_warp._src.scenes import suites

    desc = suites.generate(suite, seed, episodes=0)
    calls = []
    real = suites.rasterize

    def both(*args, **kw):
        calls.append(args)
        return real(*args, **kw)

    suites.rasterize = both
    try:
        suites.description_grid(desc, resolution=0.043)
    finally:
        suites.rasterize = real
    obstacles, terrain, unknown, materials, res = calls[0][:5]
    _assert_same(*_both(obstacles, terrain, unknown, materials, res))


@pytest.mark.parametrize("seed", range(4))
def test_random_rotated_boxes_and_discs_match_the_reference(seed):
    rng = np.random.default_rng(seed)
    extent = rng.uniform(2.0, 8.0)
    obstacles = _random_footprints(rng, int(rng.integers(1, 150)), extent, rng.uniform(0.03, 1.5))
    terrain = _random_footprints(rng, int(rng.integers(1, 20)), extent, 3.0, materials=True)
    unknown = _random_footprints(rng, int(rng.integers(0, 6)), extent, 1.0)
    _assert_same(*_both(obstacles, terrain, unknown, MATS, rng.uniform(0.02, 0.08)))


def test_far_cells_of_a_sparse_hall_are_exact():
    """Few shapes far apart: most cells are metres from the nearest one and still get the exact distance."""
    boxes = Footprints.stack([dict(kind=0, center=(0.1, 0.1), half=(0.1, 0.1)),
                              dict(kind=1, center=(9.0, 3.0), half=(0.05, 0.0)),
                              dict(kind=0, center=(4.0, 9.8), yaw=0.3, half=(2.0, 0.05))])
    ground = Footprints.stack([dict(kind=0, center=(5.0, 5.0), half=(5.0, 5.0), material=0)])
    new, ref = _both(boxes, ground, Footprints.stack([]), MATS[:1], 0.05)
    assert ref.sdf.max() > 4.0
    _assert_same(new, ref)


def _office_footprints(n: int, tiles: int = 1):
    """Obstacle boxes of the benchmark's office map (``n`` cells a side), tiled ``tiles`` x ``tiles``."""
    from pcntf_warp._src.bench.scene import office_map
    from pcntf_warp._src.scenes.rosmap import merge_rectangles

    occupied = np.tile(office_map(n, seed=1) == 0, (tiles, tiles))
    rects = np.array(merge_rectangles(occupied), dtype=np.float64) * 0.05
    return Footprints.stack([dict(kind=0, center=((x0 + x1) / 2, (y0 + y1) / 2), half=((x1 - x0) / 2, (y1 - y0) / 2))
                             for x0, y0, x1, y1 in rects]), occupied.shape


def test_cost_grows_linearly_with_the_cells():
    """Shape-cell evaluations per cell stay flat when the same office is tiled 2 x 2 (4x the cells and shapes),
    where the reference's grow 4x per cell (16x in all)."""
    per_cell = []
    for tiles in (1, 2):
        fp, (ny, nx) = _office_footprints(240, tiles)
        raster = Raster((0.0, 0.0), 0.05, nx, ny)
        raster.sdf(fp, 1e3)
        per_cell.append(raster.visits / (nx * ny))
        if tiles == 1:
            shapes = len(fp)
    assert per_cell[1] < 1.25 * per_cell[0]
    assert per_cell[0] < 0.25 * shapes  # far fewer than every shape at every cell


def test_office_map_matches_the_reference_and_imports_cell_for_cell(tmp_path):
    from pcntf_warp._src.bench.scene import write_office_map
    from pcntf_warp._src.scenes.rosmap import map_to_description, read_rosmap
    from pcntf_warp._src.scenes.suites import description_grid
    from pcntf_warp.scenes import FREE, load_scene, write_scene

    occ = read_rosmap(write_office_map(tmp_path, 200, seed=2))
    desc = map_to_description(occ)
    write_scene(desc, tmp_path / "office.usda")
    scene = load_scene(tmp_path / "office.usda")
    np.testing.assert_array_equal(scene.grid.occupancy, occ.cells)
    fp = Footprints.stack([dict(kind=0, center=o.shape.center, half=(o.shape.size[0] / 2, o.shape.size[1] / 2))
                           for o in desc.obstacles])
    ground = scene.terrain
    _assert_same(*_both(fp, ground, Footprints.stack([]), scene.grid.materials, 0.05))
    # the robot's default pose is the free cell of largest clearance, as a full rasterisation finds it
    grid = description_grid(desc)
    sdf = np.where(grid.occupancy == FREE, grid.sdf, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(sdf)), sdf.shape)
    xs, ys = grid.cell_centers()
    np.testing.assert_allclose(desc.robot_pose[:2], (xs[ix], ys[iy]), atol=1e-6)


def test_merge_rectangles_stops_at_the_limit(rng):
    from pcntf_warp._src.scenes.rosmap import merge_rectangles

    mask = rng.random((200, 200)) < 0.5
    assert merge_rectangles(mask, limit=100) is None
    rects = merge_rectangles(mask)
    assert merge_rectangles(mask, limit=len(rects)) == rects
    covered = np.zeros(mask.shape, int)
    for x0, y0, x1, y1 in rects:
        covered[y0:y1, x0:x1] += 1
    np.testing.assert_array_equal(covered, mask.astype(int))


@pytest.mark.parametrize("name", ["rooms_0", "heldout_0", "terrain_0", "lse_arena"])
def test_committed_scenes_load_as_the_reference_rasterises_them(name):
    from pxr import Usd

    from pcntf_warp._src.scenes import loader

    path = str(Path(__file__).resolve().parents[1] / "scenes" / f"{name}.usda")
    scene = loader.load_scene(path)
    obstacles, terrain, unknown = loader._footprints(Usd.Stage.Open(path), scene.model, scene.grid.materials, path)
    _assert_same(scene.grid, rasterize(obstacles, terrain, unknown, scene.grid.materials, scene.grid.resolution,
                                       reference=True))
