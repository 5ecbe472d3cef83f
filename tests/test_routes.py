"""Routes through a time field (pcntf_warp._src.fields.route) and the planner's route following."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pcntf_warp._src.eikonal.speed import footprint_blocked
from pcntf_warp._src.fields.route import (
    Route,
    RouteConfig,
    advance,
    choose_route,
    descend_cells,
    descend_routes,
    landmark_route,
    remove_loops,
    resample_polyline,
    route_along,
    route_time,
    segment_times,
    waypoints,
)
from pcntf_warp._src.fields.train import landmark_times, reachable_mask, sample_free
from pcntf_warp._src.planning.projection import cells_hit
from pcntf_warp._src.planning.timefield import NeuralTimeToGo
from pcntf_warp.errors import ArgumentError
from pcntf_warp.fields import FieldConfig, GeoSpeed, TimeField, scene_box


@pytest.fixture(scope="module")
def bound_field(flat_scene):
    """An untrained landmark field: its head is zero, so ``T`` is the landmark bound, minima at the landmarks."""
    grid = flat_scene.grid
    speed = GeoSpeed.for_robot(flat_scene.robot)
    config = FieldConfig.quick("landmarks")
    m = TimeField(config, *scene_box(grid), max_speed=speed.max_speed, landmark_grid=grid.shape)
    mask = reachable_mask(grid, speed)
    m.set_landmarks(landmark_times(grid, speed, config.landmarks, mask, 3), grid.origin, grid.resolution)
    return m.eval(), speed, mask


def _pairs(grid, mask, blocked, n, seed):
    """``n`` start-goal pairs [m] in free space the footprint allows, at least 2 m apart."""
    rng = np.random.default_rng(seed)
    pts = sample_free(grid, mask & ~blocked, 40 * n, rng)
    a, b = pts[: 20 * n], pts[20 * n:]
    keep = np.nonzero(np.linalg.norm(a - b, axis=1) >= 2.0)[0][:n]
    return a[keep], b[keep]


def _setup(scene, bound_field, n, seed):
    """``(model, mask, grid, blocked, s_geo, starts, goals)``: the bound field on ``scene``, its footprint band, its
    clearance speed and ``n`` seeded pairs outside the band (:func:`_pairs`)."""
    model, speed, mask = bound_field
    grid = scene.grid
    blocked = footprint_blocked(grid, scene.robot.footprint_radius)
    starts, goals = _pairs(grid, mask, blocked, n, seed=seed)
    return model, mask, grid, blocked, speed.grid(grid).astype(np.float32), starts, goals


def test_remove_loops_cuts_an_oscillation_and_keeps_a_straight_line():
    line = np.stack([np.linspace(0, 2, 21), np.zeros(21)], 1)
    np.testing.assert_array_equal(remove_loops(line, 0.05), line)
    # a stall: forth and back about x = 1 for a while, then on
    stall = np.array([[1.0, 0.0], [1.1, 0.0]] * 5)
    path = np.concatenate([line[:10], stall, line[12:]])
    out = remove_loops(path, 0.15)
    assert len(out) < len(path)
    assert np.all(np.diff(out[:, 0]) > 0)  # monotone again
    np.testing.assert_array_equal(out[[0, -1]], path[[0, -1]])


def test_resample_polyline_keeps_the_ends_and_the_length():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.5]])
    out = resample_polyline(pts, 0.1)
    np.testing.assert_allclose(out[[0, -1]], pts[[0, -1]])
    seg = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert seg.max() <= 0.1 + 1e-12
    assert math.isclose(seg.sum(), 3.5, rel_tol=1e-9)
    np.testing.assert_array_equal(resample_polyline(pts[:1], 0.1), pts[:1])


def test_route_remaining_time_is_length_over_speed_on_constant_speed(open_grid):
    speed = np.full(open_grid.shape, 0.5)
    poly = np.array([[2.0, 2.0], [5.0, 2.0], [5.0, 6.0]])
    r = route_along(poly, open_grid, speed, 0.1, met=True)
    assert r.remaining[-1] == 0.0
    assert math.isclose(r.remaining[0], 7.0 / 0.5, rel_tol=1e-9)
    assert np.all(np.diff(r.remaining) < 0)


def test_segment_times_are_length_over_speed_and_walls_block(flat_scene, open_grid):
    speed = np.full(open_grid.shape, 0.8)
    a = np.array([[1.0, 1.0], [3.0, 4.0]])
    b = np.array([[4.0, 5.0], [1.0, 1.0]])
    t = segment_times(a, b, open_grid, speed, np.zeros(open_grid.shape, bool), 0.05)
    np.testing.assert_allclose(t, np.linalg.norm(a[:, None] - b[None], axis=-1) / 0.8, rtol=1e-9)
    # the flat scene's thin wall at x = 5 between y = 0.2 and 2.2 blocks a segment across it
    grid = flat_scene.grid
    blocked = footprint_blocked(grid, flat_scene.robot.footprint_radius)
    hit = blocked
    s = GeoSpeed.for_robot(flat_scene.robot).grid(grid)
    across = segment_times(np.array([[4.0, 1.0]]), np.array([[5.8, 1.0]]), grid, s, hit, 0.025, 0.3)
    beside = segment_times(np.array([[4.0, 3.2]]), np.array([[5.8, 3.2]]), grid, s, hit, 0.025, 0.3)
    assert np.isinf(across).all() and np.isfinite(beside).all()
    # a start inside the footprint's band next to the wall may leave it, within the allowance only
    start = np.array([[4.85, 1.2]])
    assert cells_hit(blocked, grid, start).all()
    away = np.array([[3.5, 1.2]])
    assert np.isinf(segment_times(start, away, grid, s, hit, 0.025, 0.0)).all()
    assert np.isfinite(segment_times(start, away, grid, s, hit, 0.025, 0.3)).all()
    # but not on through the wall, whose cells are never excused: not even from one band to the other, each band's
    # run within the allowance
    assert np.isinf(segment_times(start, np.array([[5.8, 1.2]]), grid, s, hit, 0.025, 0.3)).all()
    far_band = np.array([[5.15, 1.2]])
    assert cells_hit(blocked, grid, far_band).all()
    assert np.isinf(segment_times(start, far_band, grid, s, hit, 0.025, 0.3)).all()
    assert np.isfinite(segment_times(start, np.array([[4.75, 1.4]]), grid, s, hit, 0.025, 0.3)).all()


def test_waypoints_window_stride_and_goal():
    pts = np.stack([np.arange(0, 5.01, 0.1), np.zeros(51)], 1)
    r = Route(points=pts, remaining=5.0 - pts[:, 0], met=True)
    cfg = RouteConfig(window=1.0, stride=3, spacing=0.1)
    wp, rem = waypoints(r, cfg)
    np.testing.assert_allclose(wp[:, 0], [0.3, 0.6, 0.9])
    np.testing.assert_allclose(rem, 5.0 - wp[:, 0])
    r.progress = 47  # near the end: the goal is offered
    wp, _ = waypoints(r, cfg)
    np.testing.assert_allclose(wp[-1], pts[-1])
    r.progress = 50
    wp, _ = waypoints(r, cfg)
    np.testing.assert_allclose(wp, pts[-1:])


def test_advance_moves_forward_only():
    pts = np.stack([np.arange(0, 5.01, 0.1), np.zeros(51)], 1)
    r = Route(points=pts, remaining=5.0 - pts[:, 0], met=True)
    cfg = RouteConfig(window=1.0, spacing=0.1)
    assert math.isclose(advance(r, np.array([0.52, 0.3]), cfg), math.hypot(0.02, 0.3), rel_tol=1e-9)
    assert r.progress == 5
    advance(r, np.array([0.0, 0.0]), cfg)  # behind: progress stays
    assert r.progress == 5
    advance(r, np.array([3.0, 0.0]), cfg)  # beyond the window: to the window's end
    assert r.progress == 15


def test_descend_routes_join_start_and_goal_outside_blocked_space(flat_scene, bound_field):
    model, speed, mask = bound_field
    grid = flat_scene.grid
    blocked = footprint_blocked(grid, flat_scene.robot.footprint_radius)
    a, b = _pairs(grid, mask, blocked, 6, seed=4)
    routes, met = descend_routes(model, a, b, 0.05, 400, blocked=lambda p: cells_hit(blocked, grid, p))
    assert met.all()
    for r, s, g in zip(routes, a, b):
        np.testing.assert_array_equal(r[0], s)
        np.testing.assert_array_equal(r[-1], g)
        assert np.linalg.norm(np.diff(r, axis=0), axis=1).max() <= 0.1 + 1e-9  # steps, and the meeting gap
        assert not cells_hit(blocked | ~grid.free, grid, r).any()  # neither the footprint's band nor a wall


def test_route_following_reaches_goals_where_the_field_descent_stalls(flat_scene, bound_field):
    """The landmark bound's minima stop descent from the start; the route through the same field does not."""
    torch.set_num_threads(1)
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 8, 5)
    reached = {}
    for mode in ("field", "route"):
        f = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig() if mode == "route" else None)
        p = starts.copy()
        done = np.zeros(len(p), bool)
        for _ in range(400):
            live = np.nonzero(~done)[0]
            if not live.size:
                break
            if mode == "route":
                f.follow(live, p[live])
            _, g = f.query_subset(live, p[live][:, None])
            p[live] += 0.025 * -g[:, 0] / np.maximum(np.linalg.norm(g[:, 0], axis=1, keepdims=True), 1e-9)
            done[live] = np.linalg.norm(p[live] - goals[live], axis=1) <= 0.1
        reached[mode] = done
    assert not reached["field"].all()  # the premise: some start stalls at a landmark
    assert reached["route"].all()


def test_a_changed_field_is_descended_again(flat_scene, bound_field):
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 1, 6)
    f = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig())
    with pytest.raises(ArgumentError, match="no route yet"):
        f.query_subset([0], starts[:, None])
    f.follow([0], starts)
    f.follow([0], starts)
    assert f.descents[0] == 1
    t0, _ = f.query_subset([0], starts[:, None], grad=False)
    f.condition(0, 0.5 * s_geo, steps=1)  # the field moves: its route with it
    with pytest.raises(ArgumentError, match="no route yet on its new speed"):
        f.query_subset([0], starts[:, None])
    points = f.routes[0].points
    f.follow([0], starts)
    assert f.descents[0] == 2
    # the same corridor, so the robot keeps its route, timed under the new speed: twice as long
    assert f.kept[0] == 1 and f.routes[0].points is points
    t1, _ = f.query_subset([0], starts[:, None], grad=False)
    np.testing.assert_allclose(t1, 2.0 * t0, rtol=1e-6)
    f.follow([0], starts + np.array([[0.0, 2.0]]))  # strayed: descended again from the new pose
    assert f.descents[0] == 3 and f.kept[0] == 1
    # a new map after a change of speed: the route is descended on it, nothing kept
    f.condition(0, s_geo, steps=1)
    f.set_geometry(0, grid, blocked)
    f.follow([0], starts)
    assert f.descents[0] == 4 and f.kept[0] == 1 and f.routes[0].points is not points


def test_a_quicker_route_on_the_changed_field_replaces_the_robot_s(flat_scene, bound_field):
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 1, 6)
    f = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig())
    f.follow([0], starts)
    # the robot's route replaced by one through the free point farthest from the start and the goal
    far = sample_free(grid, mask & ~blocked, 2000, np.random.default_rng(0))
    via = far[np.argmax(np.linalg.norm(far - starts[0], axis=1) + np.linalg.norm(far - goals[0], axis=1))]
    f.routes[0] = route_along(np.array([starts[0], via, goals[0]]), grid, s_geo, 0.1, met=True)
    slow = f.routes[0].remaining[0]
    assert slow > 1.5 * f.query_subset([0], starts[:, None], grad=False, along_route=False)[0][0, 0]
    f.condition(0, s_geo, steps=1)
    f.follow([0], starts)
    assert f.kept[0] == 0 and f.descents[0] == 2
    assert f.routes[0].remaining[0] < slow


@pytest.mark.parametrize("kw, message", [
    (dict(step=0.0), "step"), (dict(window=-1.0), "window"), (dict(spacing=float("nan")), "spacing"),
    (dict(stride=0), "stride"), (dict(stride=1.5), "stride"), (dict(stray=0), "stray"),
    (dict(end_allowance=float("inf")), "end_allowance"), (dict(max_length=0), "max_length"),
    (dict(step=True), "step"), (dict(retry=0), "retry"), (dict(retry=2.0), "retry"),
    (dict(keep_margin=-0.1), "keep_margin"), (dict(keep_margin=float("nan")), "keep_margin"),
    (dict(landmark_fallback="yes"), "landmark_fallback must be True or False"),
    (dict(landmark_fallback=1), "landmark_fallback must be True or False"),
    (dict(keep_margin="0.1"), "keep_margin"),
])
def test_bad_route_configs_are_named(kw, message):
    with pytest.raises(ArgumentError, match=message):
        RouteConfig(**kw)


def test_bad_route_descents_are_named(bound_field, open_grid):
    model = bound_field[0]
    with pytest.raises(ArgumentError, match="as many starts as goals"):
        descend_routes(model, np.zeros((2, 2)), np.zeros((3, 2)), 0.1, 10)
    with pytest.raises(ArgumentError, match="step > 0"):
        descend_routes(model, np.zeros((1, 2)), np.ones((1, 2)), 0.0, 10)
    with pytest.raises(ArgumentError, match="integer max_steps"):
        descend_routes(model, np.zeros((1, 2)), np.ones((1, 2)), 0.1, 10.0)
    with pytest.raises(ArgumentError, match=r"shape \[N, 2\]"):
        descend_routes(model, np.zeros(2), np.ones(2), 0.1, 10)
    with pytest.raises(ArgumentError, match="spacing > 0"):
        resample_polyline(np.zeros((3, 2)), 0.0)
    speed, blocked = np.ones(open_grid.shape), np.zeros(open_grid.shape, bool)
    with pytest.raises(ArgumentError, match="spacing > 0"):
        segment_times(np.zeros((1, 2)), np.ones((1, 2)), open_grid, speed, blocked, -1.0)
    with pytest.raises(ArgumentError, match="blocked mask of the grid's shape"):
        segment_times(np.zeros((1, 2)), np.ones((1, 2)), open_grid, speed, blocked[:-1], 0.1)


def test_eval_field_route_paths_reach_where_forward_descent_stalls(flat_scene, bound_field):
    """``pcntf eval field``'s ``path_success_route``: the same pairs as the forward variant of ``follow_paths``."""
    from pcntf_warp._src.fields.evaluate import follow_paths, follow_route_paths

    model, speed, mask = bound_field
    grid = flat_scene.grid
    starts, goals = _pairs(grid, mask, ~mask, 8, seed=5)
    fwd, _, _ = follow_paths(model, grid, starts, goals, bidirectional=False, max_steps=600)
    reached, collided, steps, descents = follow_route_paths(model, grid, speed.grid(grid), ~mask, starts, goals,
                                                            max_steps=600)
    assert not fwd.all()
    assert reached.all() and not collided.any()
    assert (descents >= 1).all() and (steps > 0).all()


def test_the_field_itself_stays_queryable_under_route_following(flat_scene, bound_field):
    """The episode's Eikonal residual measures the field, not the route's time to go."""
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 2, 7)
    routed = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig())
    plain = NeuralTimeToGo(model, grid, blocked, goals, s_geo)
    routed.follow([0, 1], starts)
    pts = sample_free(grid, mask, 16, np.random.default_rng(0)).reshape(2, 8, 2)
    t_field, g_field = routed.query_subset([0, 1], pts, along_route=False)
    t_plain, g_plain = plain.query_subset([0, 1], pts)
    np.testing.assert_array_equal(t_field, t_plain)
    np.testing.assert_array_equal(g_field, g_plain)
    t_route, _ = routed.query_subset([0, 1], pts)
    assert not np.array_equal(t_route, t_plain)


def test_the_benchmark_follows_routes_by_default_and_says_so():
    from pcntf_warp._src.cli import build_parser
    from pcntf_warp._src.planning.evaluate import NavConfig

    assert NavConfig().planner_config().route == RouteConfig()
    assert NavConfig(route=False).planner_config().route is None
    with pytest.raises(ArgumentError, match="route must be True or False"):
        NavConfig(route="yes")
    parser = build_parser()
    assert parser.parse_args(["eval", "nav", "--scene", "x.usda"]).route is True
    assert parser.parse_args(["eval", "nav", "--scene", "x.usda", "--no-route"]).route is False


def test_a_route_whose_ends_did_not_meet_falls_back_to_the_field(flat_scene, bound_field):
    """Its ends are joined by a straight segment that may cross a wall: the robot plans on T(x, g) instead."""
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 1, 8)
    routed = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig())
    routed.follow([0], starts)
    assert routed.routes[0].met and routed.unmet[0] == 0
    routed.routes[0].met = False  # as if the descent had run out of steps
    pts = sample_free(grid, mask, 8, np.random.default_rng(1))[None]
    t, g = routed.query_subset([0], pts)
    t_plain, g_plain = NeuralTimeToGo(model, grid, blocked, goals, s_geo).query_subset([0], pts)
    np.testing.assert_array_equal(t, t_plain)
    np.testing.assert_array_equal(g, g_plain)


def test_descend_cells_walks_a_grid_solution_down_to_its_source(flat_scene, bound_field):
    """Every step goes to a lower time through passable cells, a diagonal one only between two passable cells, and
    the walk ends at the landmark's source, from every start tried."""
    model, speed, mask = bound_field
    grid = flat_scene.grid
    times = landmark_times(grid, speed, 2, mask, 3)[1]
    passable = grid.free & ~footprint_blocked(grid, flat_scene.robot.footprint_radius)
    source = np.unravel_index(np.argmin(np.where(passable, times, np.inf)), times.shape)
    starts = np.argwhere(passable)[np.random.default_rng(0).choice(int(passable.sum()), 12, replace=False)]
    for cell in starts:
        path = descend_cells(times, cell, passable)
        assert path[0] == tuple(cell) and path[-1] == tuple(source)
        steps = np.diff(np.array(path), axis=0)
        assert (np.abs(steps).max(1) == 1).all()
        assert (np.diff([times[c] for c in path]) < 0).all()
        assert all(passable[c] for c in path)
        for (y, x), (dy, dx) in zip(path[:-1], steps):
            if dy and dx:
                assert passable[y + dy, x] and passable[y, x + dx]


def _unmet_descent(model, starts, goals, *args, **kwargs):
    """A descent whose two ends never meet (a straight segment joins them), as :func:`descend_routes` returns it."""
    return [np.stack([starts[0], goals[0]])], np.array([False])


@pytest.mark.parametrize("fallback", [True, False])
def test_an_unmet_descent_is_replaced_by_a_landmark_route(flat_scene, bound_field, monkeypatch, fallback):
    """With the fallback the robot follows the route through the landmark of least ``L_k(x) + L_k(g)``: met, from
    its pose to its goal, outside walls and the footprint's band, and no quicker than the grid solver's way nor
    slower than the landmark bound allows (both under the field's speed); without it, the unmet descent."""
    import pcntf_warp._src.fields.route as route_module
    from pcntf_warp._src.eikonal.query import sample_time
    from pcntf_warp._src.eikonal.solver import EikonalConfig, solve_eikonal

    monkeypatch.setattr(route_module, "descend_routes", _unmet_descent)
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 4, 11)
    f = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig(landmark_fallback=fallback))
    f.follow(np.arange(len(goals)), starts)
    assert (f.unmet == 1).all() and (f.landmark_routes == int(fallback)).all()
    for i, r in enumerate(f.routes):
        if not fallback:
            assert not r.met and r.via is None
            continue
        assert r.met and r.via is not None
        np.testing.assert_allclose(r.points[0], starts[i], atol=1e-9)
        np.testing.assert_allclose(r.points[-1], goals[i], atol=1e-9)
        assert not cells_hit(~grid.free, grid, r.points).any()
        assert not cells_hit(blocked, grid, r.points[2:-2]).any()  # its ends may lie in the band, not its way
        exact = sample_time(solve_eikonal(grid, tuple(goals[i]), s_geo, config=EikonalConfig(order=2)),
                            starts[i][None])[0][0]
        times = (model.landmark_times * model.landmark_scale).numpy()[r.via]
        bound = grid.sample(times, starts[i][None])[0] + grid.sample(times, goals[i][None])[0]
        assert 0.95 * exact <= r.remaining[0] <= 1.25 * bound


def test_a_landmark_route_leaves_the_footprint_s_band(flat_scene, bound_field):
    """A robot pressed against a wall (its centre inside the footprint's band, where every neighbour may be in the
    band too) still gets a landmark route: its walk steps on free cells until it is out of the band, never into a
    wall, and the route reaches the goal."""
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 10, 12)
    band = np.argwhere(grid.free & blocked & mask)
    cells = band[np.random.default_rng(2).choice(len(band), len(goals), replace=False)]
    xs, ys = grid.cell_centers()
    for (y, x), goal in zip(cells, goals):
        start = np.array([xs[x], ys[y]])
        r = landmark_route(model, grid, s_geo, blocked, start, goal, RouteConfig())
        assert r is not None and r.met
        np.testing.assert_allclose(r.points[[0, -1]], [start, goal], atol=1e-9)
        assert not cells_hit(~grid.free, grid, r.points).any()


def test_a_field_without_landmarks_has_no_landmark_route(flat_scene):
    grid = flat_scene.grid
    m = TimeField(FieldConfig.quick("fourier"), *scene_box(grid), max_speed=1.0).eval()
    speed = np.ones(grid.shape, np.float32)
    assert landmark_route(m, grid, speed, np.zeros(grid.shape, bool), (1.0, 1.0), (4.0, 3.0), RouteConfig()) is None


def test_route_time_and_its_gradient_on_constant_speed(open_grid):
    """``T_route`` is the best waypoint's straight time plus its remaining time; its gradient matches finite
    differences of that term."""
    speed = np.full(open_grid.shape, 0.5)
    blocked = np.zeros(open_grid.shape, bool)
    pts = np.stack([np.arange(2.0, 8.01, 0.1), np.full(61, 5.0)], 1)
    route = route_along(pts, open_grid, speed, 0.1, met=True)
    cfg = RouteConfig(window=2.0)
    x = np.array([[2.3, 5.6], [3.0, 4.2]])
    t, g = route_time(route, x, open_grid, speed, blocked, cfg)
    wp, rem = waypoints(route, cfg)
    expect = (np.linalg.norm(x[:, None] - wp[None], axis=-1) / 0.5 + rem[None]).min(1)
    np.testing.assert_allclose(t, expect, rtol=1e-9)
    eps = 1e-5
    for k in range(2):
        dx = np.zeros(2)
        dx[k] = eps
        tp, _ = route_time(route, x + dx, open_grid, speed, blocked, cfg, grad=False)
        tm, _ = route_time(route, x - dx, open_grid, speed, blocked, cfg, grad=False)
        np.testing.assert_allclose(g[:, k], (tp - tm) / (2 * eps), rtol=1e-5, atol=1e-7)


def test_descend_routes_without_steps_do_not_meet(bound_field):
    model = bound_field[0]
    a, b = np.array([[1.0, 1.0]]), np.array([[4.0, 3.0]])
    routes, met = descend_routes(model, a, b, 0.1, 0)
    assert not met[0]
    np.testing.assert_array_equal(routes[0], np.concatenate([a, b]))


def test_a_route_out_of_reach_from_the_pose_is_descended_again(flat_scene, bound_field):
    """If every waypoint is out of reach from the robot (the robot would stop), the route is descended anew."""
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 1, 6)
    f = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig())
    f.follow([0], starts)
    route = f.routes[0]
    route.remaining[:] = np.inf  # no waypoint in reach any more
    f.follow([0], starts)
    assert f.descents[0] == 2 and f.routes[0] is not route
    assert np.isfinite(f.query_subset([0], starts[:, None], grad=False)[0]).all()


def test_an_unmet_route_is_retried(flat_scene, bound_field):
    model, mask, grid, blocked, s_geo, starts, goals = _setup(flat_scene, bound_field, 1, 6)
    f = NeuralTimeToGo(model, grid, blocked, goals, s_geo, route=RouteConfig(retry=3))
    f.follow([0], starts)
    f.routes[0].met = False
    for _ in range(2):
        f.follow([0], starts)
    assert f.descents[0] == 1  # kept twice
    f.follow([0], starts)
    assert f.descents[0] == 2  # the third time it is descended again


def test_a_planner_and_its_field_agree_on_route_following(flat_scene, bound_field):
    from pcntf_warp._src.planning.planner import Planner, PlannerConfig
    from pcntf_warp._src.planning.predictors import KinematicPredictor

    model, speed, mask = bound_field
    grid = flat_scene.grid
    blocked = footprint_blocked(grid, flat_scene.robot.footprint_radius)
    s = speed.grid(grid).astype(np.float32)
    field = NeuralTimeToGo(model, grid, blocked, np.array([[5.5, 0.8]]), s)
    with pytest.raises(ArgumentError, match="PlannerConfig.route"):
        Planner("antf", grid, flat_scene.robot, field, KinematicPredictor(), [s], condition=False,
                config=PlannerConfig(route=RouteConfig()), speed_model=lambda i, g: s)
    with pytest.raises(ArgumentError, match="route must be a RouteConfig"):
        NeuralTimeToGo(model, grid, blocked, np.array([[5.5, 0.8]]), s, route=True)
    with pytest.raises(ArgumentError, match="speed grid"):
        NeuralTimeToGo(model, grid, blocked, np.array([[5.5, 0.8]]), None, route=RouteConfig())
    with pytest.raises(ArgumentError, match="PlannerConfig.route must be"):
        PlannerConfig(route="on")
    with pytest.raises(ArgumentError, match="one pose per robot"):
        f = NeuralTimeToGo(model, grid, blocked, np.array([[5.5, 0.8]]), s, route=RouteConfig())
        f.follow([0], np.zeros((2, 3)))


def test_eval_nav_on_a_neural_field_follows_routes(tmp_path, capsys, flat_scene_path):
    import json

    from pcntf_warp.cli import main

    code = main(["eval", "nav", "--scene", str(flat_scene_path), "--quick", "--methods", "antf", "--out",
                 str(tmp_path / "nav"), "--fields", str(tmp_path / "fields"), "--json"])
    assert code == 0
    m = json.loads(capsys.readouterr().out)["methods"]["antf"]
    assert m["route_descents_mean"] >= 1 and m["route_unmet_mean"] <= m["route_descents_mean"]
    assert 0 <= m["route_kept_mean"] <= m["route_descents_mean"]
    assert "route" in m["stages_ms_median"]
    assert m["eikonal_residual"] < 1.0  # the field's own residual, not the route's


def _line(*corners, met=True, grid=None, speed=None):
    return route_along(np.array(corners, np.float64), grid, speed, 0.1, met=met)


@pytest.mark.parametrize("current, descended, kw, keeps", [
    # the robot's straight route against a detour through (5, 5): kept, whatever the margin
    ("straight", "detour", {}, True), ("straight", "detour", dict(keep_margin=0.0), True),
    # a detour against the straight route: 41% slower, so the new one
    ("detour", "straight", {}, False),
    # a bump 4% longer than the straight route: kept within the margin of 10%, not within 0
    ("bump", "straight", {}, True), ("bump", "straight", dict(keep_margin=0.0), False),
    # no hysteresis: the new route even where the robot's own is quicker
    ("straight", "detour", dict(keep_margin=None), False),
    # a route whose ends did not meet never stays; a new one that did not meet never replaces a met one
    ("straight_unmet", "detour", {}, False), ("detour", "straight_unmet", {}, True),
])
def test_after_a_speed_change_the_robot_keeps_its_route_unless_the_new_one_is_quicker(open_grid, current, descended,
                                                                                      kw, keeps):
    old_speed, slow = np.full(open_grid.shape, 0.5), np.full(open_grid.shape, 0.25)
    routes = dict(straight=[(2.0, 2.0), (8.0, 2.0)], detour=[(2.0, 2.0), (5.0, 5.0), (8.0, 2.0)],
                  bump=[(2.0, 2.0), (5.0, 2.85), (8.0, 2.0)], straight_unmet=[(2.0, 2.0), (8.0, 2.0)])
    def make(name, speed):
        return _line(*routes[name], met=not name.endswith("unmet"), grid=open_grid, speed=speed)

    # the robot's route was timed under the old speed (choose_route times it again), the new one under the new
    cur, new = make(current, old_speed), make(descended, slow)
    blocked = np.zeros(open_grid.shape, bool)
    got = choose_route(cur, new, np.array([2.0, 2.0]), open_grid, slow, blocked, RouteConfig(**kw))
    if not keeps:
        assert got is new
        return
    assert got is not cur and got is not new
    np.testing.assert_array_equal(got.points, cur.points)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cur.points, axis=0), axis=1))])
    np.testing.assert_allclose(got.remaining, (arc[-1] - arc) / 0.25, rtol=1e-12, atol=1e-12)  # at the new speed


def test_a_route_left_behind_or_blocked_is_not_kept(open_grid):
    speed = np.full(open_grid.shape, 0.5)
    blocked = np.zeros(open_grid.shape, bool)
    straight = _line((2.0, 2.0), (8.0, 2.0), grid=open_grid, speed=speed)
    detour = _line((2.0, 2.0), (5.0, 5.0), (8.0, 2.0), grid=open_grid, speed=speed)
    config = RouteConfig()
    assert choose_route(None, detour, np.array([2.0, 2.0]), open_grid, speed, blocked, config) is detour
    # the robot strayed 1 m from its route
    assert choose_route(straight, detour, np.array([2.0, 3.0]), open_grid, speed, blocked, config) is detour
    # 0.7 m beside its route (within config.stray) with a band of blocked space between: no waypoint in reach, so
    # even a new route that did not meet (which never replaces one in reach) replaces it
    unmet = _line((2.0, 2.0), (5.0, 5.0), (8.0, 2.0), met=False, grid=open_grid, speed=speed)
    blocked[open_grid.cell_of(np.array([0.0, 2.15]))[1]:open_grid.cell_of(np.array([0.0, 2.55]))[1] + 1] = True
    beside = np.array([2.0, 2.7])
    assert choose_route(straight, unmet, beside, open_grid, speed, blocked, config) is unmet
    blocked[:] = False
    assert choose_route(straight, unmet, beside, open_grid, speed, blocked, config).points is straight.points


def test_a_route_is_kept_from_where_the_robot_is_along_it(open_grid):
    """Part-way along its route, beyond the window from its start: the kept route keeps the robot's progress."""
    speed = np.full(open_grid.shape, 0.5)
    blocked = np.zeros(open_grid.shape, bool)
    straight = _line((2.0, 2.0), (8.0, 2.0), grid=open_grid, speed=speed)
    straight.progress = 40  # at (6, 2)
    detour = _line((6.0, 2.0), (7.0, 3.0), (8.0, 2.0), grid=open_grid, speed=speed)
    got = choose_route(straight, detour, np.array([6.0, 2.0]), open_grid, speed, blocked, RouteConfig())
    assert got.points is straight.points and got.progress == 40
