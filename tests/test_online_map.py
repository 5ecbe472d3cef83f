"""The online occupancy map of Active NTF, built from rendered depth frames of a committed scene."""

from __future__ import annotations

import numpy as np
import pytest

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.fields.online import OnlineMap, OnlineMapConfig, truncated_sdf
from pcntf_warp._src.scenes.grid import FREE, OBSTACLE, UNKNOWN


@pytest.fixture(scope="module")
def views(rooms_scene, render_views):
    """24 random views of rooms_0."""
    g = rooms_scene.grid
    rng = np.random.default_rng(0)
    free = np.argwhere(g.sdf > 0.4)
    idx = free[rng.choice(len(free), 24, replace=False)]
    xs, ys = g.cell_centers()
    poses = np.stack([xs[idx[:, 1]], ys[idx[:, 0]], rng.uniform(-np.pi, np.pi, len(idx))], 1)
    return rooms_scene, poses, render_views(rooms_scene, poses, seed=1)


def test_observed_free_and_obstacle_cells_agree_with_the_scene(views):
    scene, poses, frames = views
    g = scene.grid
    m = OnlineMap.like(g)
    assert m.known_fraction() == 0.0 and (m.occupancy == UNKNOWN).all()
    gained = m.integrate(poses[:12], frames[:12, 3], frames[:12, :3])
    first = m.known_fraction()
    assert gained == int((m.occupancy != UNKNOWN).sum()) and first > 0.3
    assert m.integrate(poses[12:], frames[12:, 3], frames[12:, :3]) > 0 and m.known_fraction() > first
    occ = m.occupancy
    # measured: 99.3% of the cells seen free are free, the rest are boundary cells within one cell of an obstacle
    free = occ == FREE
    assert (g.occupancy[free] == FREE).mean() > 0.98 and g.sdf[free].min() > -1.0 * g.resolution
    obstacle = occ == OBSTACLE
    assert obstacle.sum() > 50 and (g.sdf[obstacle] < 1.5 * g.resolution).mean() > 0.98
    # ground colours name the material (measured 95.6%; the misses sit on material borders, from depth noise)
    seen = m.material >= 0
    assert seen.sum() > 1000 and (m.material[seen] == g.material[seen]).mean() > 0.9


def test_rays_that_climb_do_not_clear_the_ground_under_them(views):
    """A ray above the camera's height passes over low boxes: only rays at most ``free_height`` up mark free."""
    scene, poses, frames = views
    g = scene.grid
    strict = OnlineMap.like(g)
    strict.integrate(poses, frames[:, 3])
    loose = OnlineMap.like(g, config=OnlineMapConfig(free_height=10.0))
    loose.integrate(poses, frames[:, 3])
    false_free = lambda m: ((m.occupancy == FREE) & (g.sdf < -1.5 * g.resolution)).sum()  # noqa: E731
    assert false_free(strict) == 0 < false_free(loose)


def test_no_return_marks_nothing_and_the_robot_disc_is_free(views):
    scene, poses, _ = views
    m = OnlineMap.like(scene.grid, config=OnlineMapConfig(robot_radius=0.2))
    cam = m.camera
    assert m.integrate(poses[:1], np.zeros((1, cam.height, cam.width))) > 0 and m.revision == 1
    assert m.integrate(poses[:1], np.zeros((1, cam.height, cam.width))) == 0 and m.revision == 1  # nothing new
    ix, iy = scene.grid.cell_of(poses[0, :2])
    assert m.occupancy[iy, ix] == FREE
    assert (m.occupancy != UNKNOWN).sum() <= np.pi * (0.2 / scene.grid.resolution + 1) ** 2


def test_to_grid_gives_a_scene_grid_with_an_optimistic_signed_distance(views):
    scene, poses, frames = views
    m = OnlineMap.like(scene.grid)
    m.integrate(poses, frames[:, 3], frames[:, :3])
    grid = m.to_grid()
    assert grid.shape == scene.grid.shape and grid.materials == scene.grid.materials
    assert np.array_equal(grid.occupancy, m.occupancy)
    assert (grid.sdf[grid.occupancy == OBSTACLE] < 0).all() and (grid.sdf[grid.occupancy != OBSTACLE] > 0).all()
    assert grid.sdf.max() <= m.config.sdf_range


def test_truncated_sdf_matches_the_brute_force_distance():
    rng = np.random.default_rng(3)
    obstacle = rng.random((30, 40)) < 0.03
    res, cap = 0.05, 0.6
    sdf = truncated_sdf(obstacle, res, cap)
    cells = np.argwhere(obstacle)
    for iy, ix in np.argwhere(~obstacle)[::17]:
        d = np.hypot(*(cells - [iy, ix]).T).min() * res - 0.5 * res
        assert sdf[iy, ix] == pytest.approx(min(d, cap), abs=1e-6)
    for iy, ix in cells[:20]:
        free = np.argwhere(~obstacle)
        d = np.hypot(*(free - [iy, ix]).T).min() * res - 0.5 * res
        assert sdf[iy, ix] == pytest.approx(-min(d, cap), abs=1e-6)
    assert (truncated_sdf(np.zeros((4, 4), bool), res, cap) == np.float32(cap)).all()


@pytest.mark.parametrize("kwargs, names", [
    (dict(obstacle_height=0.0), "obstacle_height"),
    (dict(sdf_range=float("nan")), "sdf_range"),
    (dict(step=-1.0), "step"),
    (dict(robot_radius=float("inf")), "robot_radius"),
])
def test_bad_configs_name_the_field(kwargs, names):
    with pytest.raises(ArgumentError, match=names):
        OnlineMapConfig(**kwargs)


def test_bad_frames_name_the_argument(views):
    scene, poses, frames = views
    m = OnlineMap.like(scene.grid)
    with pytest.raises(ArgumentError, match="depth must be"):
        m.integrate(poses[:2], frames[:3, 3])
    bad = frames[:1, 3].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ArgumentError, match="finite"):
        m.integrate(poses[:1], bad)
    with pytest.raises(ArgumentError, match="resolution"):
        OnlineMap((0, 0), 0.0, (4, 4))
