"""Active NTF: a time field updated cycle by cycle from the online map, within its per-cycle budget."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.fields.active import ActiveConfig, ActiveField, empty_field, optimistic_grid
from pcntf_warp._src.fields.model import FieldConfig, GeoSpeed
from pcntf_warp._src.fields.online import OnlineMap
from pcntf_warp._src.scenes.grid import FREE, UNKNOWN


@pytest.fixture(scope="module")
def tour(rooms_scene, render_views):
    """Frames of a robot turning on the spot at three places of rooms_0 (8 headings each)."""
    from pcntf_warp._src.fields.active import tour_poses

    poses = tour_poses(rooms_scene.grid, 3, seed=1)
    return rooms_scene, poses, render_views(rooms_scene, poses, seed=2)


def _relative_error(active, goal, pts):
    from pcntf_warp._src.eikonal.query import sample_time
    from pcntf_warp._src.eikonal.solver import EikonalConfig, solve_eikonal

    grid = active.planning_grid()
    speed = active.speed.grid(grid)
    sol = solve_eikonal(grid, tuple(goal), speed, config=EikonalConfig(order=2))
    t_ref, _ = sample_time(sol, pts)
    with torch.no_grad():
        t = active.model(torch.as_tensor(pts, dtype=torch.float32),
                         torch.as_tensor(np.reshape(goal, (1, 2)), dtype=torch.float32)).numpy()
    ok = np.isfinite(t_ref) & (t_ref > 0.3)
    return float(np.median(np.abs(t[ok] - t_ref[ok]) / t_ref[ok]))


def test_cycles_stay_within_budget_replay_and_learn_the_revealed_geometry(tour):
    scene, poses, frames = tour
    speed = GeoSpeed.for_robot(scene.robot)
    torch.manual_seed(0)
    field = empty_field(scene.grid, speed, FieldConfig.quick("fourier"))
    active = ActiveField(field, speed, OnlineMap.like(scene.grid),
                         ActiveConfig(steps_per_cycle=30, batch=256, replay=3000, points_per_frame=256,
                                      supervised_points=512, lr=1e-2))
    goal = poses[0, :2] + 0.0
    assert active.update(goal)["steps"] == 0  # nothing observed yet: nothing to train on
    active.observe(poses[:8], frames[:8, 3], frames[:8, :3])
    probe = active.replay[:400].copy()
    before = _relative_error(active, goal, probe)
    recs = []
    for k in range(3):
        sl = slice(8 * k, 8 * (k + 1))
        if k:
            active.observe(poses[sl], frames[sl, 3], frames[sl, :3])
        for _ in range(4):
            recs.append(active.update(goal))
    assert all(r["steps"] == 30 and r["seconds"] > 0 for r in recs)
    assert len(active.replay) == 3000 and active.seen > 3000  # capped reservoir over every frame
    assert active.history[-1]["cycle"] == len(recs)
    after = _relative_error(active, goal, probe)  # the first spot's points, replayed after leaving it
    assert after < 0.65 * before  # measured: 0.11 against 0.49 untrained (unclipped: 0.41, swinging 0.12-0.62)


def test_wall_time_cap_ends_a_cycle_early_and_says_so(tour):
    scene, poses, frames = tour
    speed = GeoSpeed.for_robot(scene.robot)
    field = empty_field(scene.grid, speed, FieldConfig.quick("fourier"))
    active = ActiveField(field, speed, OnlineMap.like(scene.grid),
                         ActiveConfig(steps_per_cycle=10_000, max_seconds_per_cycle=0.05, batch=64))
    active.observe(poses[:4], frames[:4, 3])
    rec = active.update(poses[0, :2])
    assert 0 < rec["steps"] < 10_000 and rec["seconds"] < 5.0


def test_unknown_space_is_planned_through_optimistically(tour):
    scene, poses, frames = tour
    m = OnlineMap.like(scene.grid)
    m.integrate(poses[:8], frames[:8, 3])
    grid = optimistic_grid(m.to_grid())
    assert (m.occupancy == UNKNOWN).any() and not (grid.occupancy == UNKNOWN).any()
    assert (grid.occupancy[m.occupancy == UNKNOWN] == FREE).all()
    speed = GeoSpeed.for_robot(scene.robot)
    active = ActiveField(empty_field(scene.grid, speed), speed, m, ActiveConfig(unknown_speed=0.3))
    iy, ix = np.argwhere(m.occupancy == UNKNOWN)[0]
    xs, ys = scene.grid.cell_centers()
    assert active.speed_at(grid, np.array([[xs[ix], ys[iy]]]))[0] <= 0.3


@pytest.mark.parametrize("kwargs, name", [
    (dict(steps_per_cycle=0), "steps_per_cycle"), (dict(max_seconds_per_cycle=0.0), "max_seconds_per_cycle"),
    (dict(replay=-1), "replay"), (dict(unknown_speed=float("nan")), "unknown_speed"), (dict(lr=0.0), "lr"),
])
def test_bad_active_configs_name_the_field(kwargs, name):
    with pytest.raises(ArgumentError, match=name):
        ActiveConfig(**kwargs)
