"""Grid Eikonal solver: accuracy against analytic solutions and scikit-fmm, adjoint, queries, errors, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.scenes.grid import OBSTACLE, UNKNOWN, SceneGrid
from pcntf_warp.eikonal import (
    EikonalConfig,
    eikonal_residual,
    eikonal_time_at_points,
    extract_path,
    extract_paths,
    field_residual,
    footprint_blocked,
    geodesic_length,
    geometric_speed,
    grid_residual,
    point_speed_gradient,
    residual_points,
    sample_time,
    solve_eikonal,
    speed_at,
    unit_speed,
)


def make_grid(n: int, size: float = 1.0, obstacle=None, unknown=None, ny: int | None = None, sdf=None) -> SceneGrid:
    """``n x ny`` grid over ``[0, size] x [0, size * ny / n]``; ``obstacle(x, y) -> bool`` marks obstacle cells by
    their centre. ``sdf(x, y)`` gives the signed distance, else a brute-force distance to the obstacle cell
    centres is used (small grids only)."""
    ny = n if ny is None else ny
    h = size / n
    x = (np.arange(n) + 0.5) * h
    y = (np.arange(ny) + 0.5) * h
    X, Y = np.meshgrid(x, y)
    occ = np.zeros((ny, n), np.int8)
    if obstacle is not None:
        occ[obstacle(X, Y)] = OBSTACLE
    if unknown is not None:
        occ[unknown(X, Y)] = UNKNOWN
    if sdf is not None:
        sdf = np.asarray(sdf(X, Y), np.float32)
    elif (occ == OBSTACLE).any():
        assert n * ny <= 128 * 128, "pass sdf= for large grids"
        oy, ox = np.nonzero(occ == OBSTACLE)
        pts = np.stack([x[ox], y[oy]], 1)
        d = np.sqrt(((np.stack([X.ravel(), Y.ravel()], 1)[:, None, :] - pts[None]) ** 2).sum(-1)).min(1)
        sdf = np.where(occ == OBSTACLE, -h / 2, d.reshape(ny, n) - h / 2).astype(np.float32)
    else:
        sdf = np.full((ny, n), 10.0 * size, np.float32)
    z = np.zeros((ny, n), np.float32)
    return SceneGrid(origin=(0.0, 0.0), resolution=h, occupancy=occ, sdf=sdf, friction=z + 0.8,
                     rolling_resistance=z + 0.02, material=np.zeros((ny, n), np.int32))


def centres(grid):
    x, y = grid.cell_centers()
    return np.meshgrid(x, y)


def disc_geodesic(p, g, c, R):
    """Exact shortest path length from ``g`` to points ``p [N, 2]`` around the disc (centre ``c``, radius ``R``):
    straight where visible, else tangent segment + arc + tangent segment."""
    p, g, c = np.asarray(p, float), np.asarray(g, float), np.asarray(c, float)
    d = p - g
    t = np.clip(((c - g) @ d.T) / np.maximum((d * d).sum(1), 1e-300), 0, 1)
    closest = g + t[:, None] * d
    visible = np.linalg.norm(closest - c, axis=1) >= R
    dg, dp = np.linalg.norm(g - c), np.linalg.norm(p - c, axis=1)
    u, v = (g - c) / dg, (p - c) / dp[:, None]
    phi = np.arccos(np.clip(v @ u, -1, 1))
    wrapped = np.sqrt(dg**2 - R**2) + np.sqrt(dp**2 - R**2) + R * (phi - np.arccos(R / dg) - np.arccos(R / dp))
    return np.where(visible, np.linalg.norm(d, axis=1), wrapped)


# ----------------------------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("order, bound", [(1, 1e-2), (2, 1e-3)])
def test_point_source_constant_speed_512(order, bound):
    grid = make_grid(512, size=2.0)
    goal = (1.0031, 0.9987)
    sol = solve_eikonal(grid, goal, np.full(grid.shape, 2.0), config=EikonalConfig(order=order))
    X, Y = centres(grid)
    r = np.hypot(X - goal[0], Y - goal[1])
    far = r > 5 * grid.resolution  # outside the source's immediate neighbourhood
    rel = np.abs(sol.T - r / 2.0)[far] / (r[far] / 2.0)
    assert sol.stats.converged
    assert rel.mean() <= bound
    assert np.all(np.isfinite(sol.T))


@pytest.mark.parametrize("s1, s2", [(1.0, 2.0), (2.0, 1.0)])
def test_two_media_refraction(s1, s2):
    n = 256
    grid = make_grid(n, size=1.0)
    x0 = 0.5  # interface on a cell boundary
    X, Y = centres(grid)
    speed = np.where(X < x0, s1, s2)
    goal = (0.2013, 0.3021)
    sol = solve_eikonal(grid, goal, speed)
    # Cells in the second medium, off the interface: Fermat's principle with one crossing at (x0, y).
    rng = np.random.default_rng(0)
    iy, ix = np.nonzero(X > x0 + 3 * grid.resolution)
    pick = rng.choice(len(iy), 1500, replace=False)
    p = np.stack([X[iy[pick], ix[pick]], Y[iy[pick], ix[pick]]], 1)
    ys = np.linspace(0.0, 1.0, 4001)
    cost = (np.hypot(x0 - goal[0], ys - goal[1])[None, :] / s1
            + np.hypot(p[:, :1] - x0, p[:, 1:] - ys[None, :]) / s2)
    exact = cost.min(axis=1)
    rel = np.abs(sol.T[iy[pick], ix[pick]] - exact) / exact
    assert rel.mean() < 5e-3


def test_linear_speed_analytic():
    # S = 1 + a x: rays are circular arcs and T = arccosh(1 + a^2 |x - g|^2 / (2 S(x) S(g))) / a.
    a = 3.0
    grid = make_grid(256)
    X, Y = centres(grid)
    goal = (0.3017, 0.4983)
    s_goal = 1.0 + a * goal[0]
    exact = np.arccosh(1 + a**2 * ((X - goal[0]) ** 2 + (Y - goal[1]) ** 2) / (2 * (1 + a * X) * s_goal)) / a
    far = np.hypot(X - goal[0], Y - goal[1]) > 5 * grid.resolution
    for order, bound in ((1, 8e-3), (2, 8e-4)):
        T = solve_eikonal(grid, goal, 1.0 + a * X, config=EikonalConfig(order=order)).T
        assert np.mean(np.abs(T[far] - exact[far]) / exact[far]) < bound


def test_disc_obstacle_geodesic():
    n = 256
    c, R = (0.5, 0.5), 0.15
    disc = lambda X, Y: np.hypot(X - c[0], Y - c[1]) - R  # noqa: E731
    grid = make_grid(n, obstacle=lambda X, Y: disc(X, Y) < 0, sdf=disc)
    goal = (0.1507, 0.5013)
    sol = solve_eikonal(grid, goal)
    X, Y = centres(grid)
    free = grid.free & (np.hypot(X - goal[0], Y - goal[1]) > 5 * grid.resolution)
    p = np.stack([X[free], Y[free]], 1)
    exact = disc_geodesic(p, goal, c, R)
    rel = np.abs(sol.T[free] - exact) / exact
    assert rel.mean() < 5e-3
    behind = p[:, 0] > 0.7  # the shadow region, where the path wraps the disc
    assert rel[behind].mean() < 1e-2
    assert np.all(np.isinf(sol.T[~grid.free]))


def test_agrees_with_scikit_fmm():
    skfmm = pytest.importorskip("skfmm")
    from pcntf_warp._src.bench.eikonal import MAZE_RECTS, exact_geodesic, make_case

    case = make_case("maze", 256, EikonalConfig().init_radius, samples=3000)
    grid, h = case.grid, case.grid.resolution
    r0 = EikonalConfig().init_radius * h
    X, Y = centres(grid)
    phi = np.ma.MaskedArray(np.hypot(X - case.goal[0], Y - case.goal[1]) - r0, mask=~grid.free)
    for order in (1, 2):
        theirs = np.ma.filled(skfmm.travel_time(phi, np.ones(grid.shape), dx=h, order=order), np.inf)[case.cells] + r0
        err_theirs = np.mean(np.abs(theirs - case.reference) / case.reference)
        # Without the corner correction the discretisation is fast marching's: both agree far better than
        # either agrees with the exact geodesic.
        plain = solve_eikonal(grid, case.goal, config=EikonalConfig(order=order, corner_radius=0.0)).T[case.cells]
        err_plain = np.mean(np.abs(plain - case.reference) / case.reference)
        assert np.mean(np.abs(plain - theirs) / case.reference) < 0.25 * max(err_plain, err_theirs)
        # With it (the default), within the discretisation error of both, and more accurate.
        ours = solve_eikonal(grid, case.goal, config=EikonalConfig(order=order)).T[case.cells]
        err_ours = np.mean(np.abs(ours - case.reference) / case.reference)
        assert np.mean(np.abs(ours - theirs) / case.reference) < max(err_ours, err_theirs)
        assert err_ours < 0.8 * err_theirs
    assert len(MAZE_RECTS) and exact_geodesic  # the reference helpers are importable


def test_corner_fans_keep_connectivity_and_only_shortcut():
    # Random clutter, full of convex corners and diagonal pinches that no path can squeeze through.
    rng = np.random.default_rng(4)
    occ = rng.random((96, 96)) < 0.3
    occ[40:56, 40:56] = False
    grid = make_grid(96, obstacle=lambda X, Y: occ, sdf=lambda X, Y: X * 0 + 1.0)
    for order in (1, 2):
        with_fans = solve_eikonal(grid, (0.5, 0.5), config=EikonalConfig(order=order))
        without = solve_eikonal(grid, (0.5, 0.5), config=EikonalConfig(order=order, corner_radius=0.0))
        np.testing.assert_array_equal(with_fans.reachable, without.reachable)  # same cells reachable
    # First order is monotone: an extra candidate path can only make arrivals earlier.
    ok = with_fans.reachable
    with_fans = solve_eikonal(grid, (0.5, 0.5), config=EikonalConfig(order=1, tol=0.0))
    without = solve_eikonal(grid, (0.5, 0.5), config=EikonalConfig(order=1, tol=0.0, corner_radius=0.0))
    assert np.all(with_fans.T[ok] <= without.T[ok] + 1e-6)
    assert np.mean(without.T[ok] - with_fans.T[ok]) > 0.1 * grid.resolution


def test_threads_and_tiles_do_not_change_the_result():
    grid = make_grid(96, obstacle=lambda X, Y: (np.abs(X - 0.5) < 0.05) & (Y < 0.7), sdf=lambda X, Y: X * 0 + 1.0)
    X, Y = centres(grid)
    speed = 1.0 + 0.5 * np.sin(7 * X) * np.cos(5 * Y)
    ref = solve_eikonal(grid, (0.2, 0.2), speed, config=EikonalConfig(threads=1)).T
    for cfg in (EikonalConfig(threads=2), EikonalConfig(threads=2, tile=8), EikonalConfig(threads=1, tile=16)):
        T = solve_eikonal(grid, (0.2, 0.2), speed, config=cfg).T
        np.testing.assert_allclose(T, ref, rtol=2e-3, atol=1e-6)
    # Same tiles, different thread counts: bit-identical (tiles of one colour never share a stencil).
    np.testing.assert_array_equal(solve_eikonal(grid, (0.2, 0.2), speed, config=EikonalConfig(threads=2)).T, ref)


def test_unreachable_cells_are_inf_and_goal_sets():
    # A closed box: its inside cannot be reached from outside.
    box = lambda X, Y: (np.maximum(np.abs(X - 0.7), np.abs(Y - 0.7)) < 0.15) & (  # noqa: E731
        np.maximum(np.abs(X - 0.7), np.abs(Y - 0.7)) > 0.1)
    grid = make_grid(64, obstacle=box, unknown=lambda X, Y: X < 0.05)
    sol = solve_eikonal(grid, (0.2, 0.2))
    X, Y = centres(grid)
    inside = np.maximum(np.abs(X - 0.7), np.abs(Y - 0.7)) < 0.1
    assert np.all(np.isinf(sol.T[inside])) and np.all(np.isinf(sol.T[grid.occupancy != 0]))
    assert np.all(np.isfinite(sol.T[grid.free & ~inside]))
    # Goal set: T is (up to the meeting line) the minimum over the goals.
    a, b = (0.2, 0.2), (0.3, 0.85)
    both = solve_eikonal(grid, [a, b]).T
    single = np.minimum(solve_eikonal(grid, a).T, solve_eikonal(grid, b).T)
    ok = np.isfinite(single)
    assert np.max(np.abs(both[ok] - single[ok]) / np.maximum(single[ok], 1e-3)) < 1e-2
    assert np.mean(np.abs(both[ok] - single[ok])) < 1e-3


# ------------------------------------------------------------------------------------------- speed models


def test_speed_models():
    grid = make_grid(64, obstacle=lambda X, Y: X > 0.8)
    u = unit_speed(grid)
    assert np.all(u[grid.free] == 1.0) and np.all(u[~grid.free] == 0.0)
    s = geometric_speed(grid, footprint_radius=0.05, margin=0.3, offset=0.02, max_speed=1.5)
    assert np.all(s[~grid.free] == 0.0)
    assert np.isclose(s[grid.free].max(), 1.5) and np.isclose(s[grid.free].min(), 1.5 * 0.02 / 0.3)
    X, _ = centres(grid)
    row = s[32][grid.free[32]]
    assert np.all(np.diff(row) <= 1e-6)  # slower towards the wall at x = 0.8
    # A larger footprint can only slow the robot down.
    assert np.all(geometric_speed(grid, 0.1, margin=0.3, offset=0.02) <= geometric_speed(grid, 0.0, margin=0.3,
                                                                                           offset=0.02) + 1e-7)
    blocked = footprint_blocked(grid, 0.1)
    assert blocked[grid.free].any() and not blocked[~grid.free].any()
    sol = solve_eikonal(grid, (0.2, 0.5), s)  # geometric speed is positive in all free cells
    assert np.all(np.isfinite(sol.T[grid.free]))


# ---------------------------------------------------------------------------------------------- queries


def test_sampling_round_trip_and_gradient():
    grid = make_grid(48, size=2.4, ny=40, obstacle=lambda X, Y: np.hypot(X - 1.5, Y - 1.0) < 0.3)
    sol = solve_eikonal(grid, (0.5, 0.7))
    X, Y = centres(grid)
    free = grid.free
    t, _ = sample_time(sol, np.stack([X[free], Y[free]], 1))
    np.testing.assert_allclose(t, sol.T[free], rtol=1e-5, atol=1e-6)  # exact at cell centres
    t_bad, g_bad = sample_time(sol, [[1.5, 1.0], [-0.1, 0.5], [0.5, 5.0]])  # in the obstacle, outside the grid
    assert np.all(np.isinf(t_bad)) and np.all(g_bad == 0.0)

    # A linear field is reproduced exactly by the interpolant, with its exact gradient (inject one into T).
    lin = 0.3 + 0.7 * X - 0.4 * Y
    view = sol.t_dev.numpy().reshape(sol.layout.padded_shape)
    view[2:-2, 2:-2] = np.where(free, lin, np.inf)
    rng = np.random.default_rng(3)
    q = rng.uniform([0.0, 0.0], [2.4, 2.0], size=(4000, 2))
    q = q[grid.free[grid.cell_of(q)[:, 1], grid.cell_of(q)[:, 0]]]
    t, g = sample_time(sol, q)
    # Corners in blocked cells are extrapolated linearly, so this holds up to the obstacle and the border,
    # except in notches of the rasterised disc (both neighbours of a corner blocked: the corner is copied).
    exact = np.abs(t - (0.3 + 0.7 * q[:, 0] - 0.4 * q[:, 1])) < 2e-5
    assert exact.mean() > 0.99
    np.testing.assert_allclose(g[exact], np.tile([0.7, -0.4], (exact.sum(), 1)), atol=2e-4)
    np.testing.assert_allclose(t, 0.3 + 0.7 * q[:, 0] - 0.4 * q[:, 1], atol=1e-2)


def test_gradient_is_derivative_of_interpolant():
    grid = make_grid(64)
    X, Y = centres(grid)
    sol = solve_eikonal(grid, (0.3, 0.4), 1.0 + 0.5 * X)
    rng = np.random.default_rng(5)
    q = rng.uniform(0.55, 0.95, size=(100, 2))
    _, g = sample_time(sol, q)
    d = 1e-3 * grid.resolution
    for axis in (0, 1):
        e = np.zeros(2)
        e[axis] = d
        fd = (sample_time(sol, q + e)[0] - sample_time(sol, q - e)[0]) / (2 * d)
        np.testing.assert_allclose(fd, g[:, axis], rtol=2e-2, atol=2e-2)


def test_path_extraction_reaches_goal_around_disc():
    c, R = (0.5, 0.5), 0.15
    disc = lambda X, Y: np.hypot(X - c[0], Y - c[1]) - R  # noqa: E731
    grid = make_grid(128, obstacle=lambda X, Y: disc(X, Y) < 0, sdf=disc)
    goal, start = (0.15, 0.5), (0.85, 0.52)
    sol = solve_eikonal(grid, goal)
    path = extract_path(sol, start)
    assert path.reached
    np.testing.assert_allclose(path.points[-1], goal)
    np.testing.assert_allclose(path.points[0], start)
    exact = disc_geodesic(np.array([start]), goal, c, R)[0]
    assert abs(path.length - exact) / exact < 0.02
    # The path stays out of the disc (up to one cell of rasterisation).
    assert np.min(np.hypot(path.points[:, 0] - c[0], path.points[:, 1] - c[1])) > R - grid.resolution
    # Batched, and a start that cannot reach the goal.
    paths = extract_paths(sol, [start, (0.2, 0.8), (0.5, 0.5)])
    assert paths[0].reached and paths[1].reached and not paths[2].reached


def test_geodesic_length_vs_analytic():
    c, R = (0.5, 0.5), 0.2
    disc = lambda X, Y: np.hypot(X - c[0], Y - c[1]) - R  # noqa: E731
    grid = make_grid(200, obstacle=lambda X, Y: disc(X, Y) < 0, sdf=disc)
    goal = (0.1, 0.45)
    starts = np.array([[0.9, 0.55], [0.9, 0.9], [0.5, 0.05], [0.3, 0.45]])
    lengths = geodesic_length(grid, starts, goal)
    exact = disc_geodesic(starts, goal, c, R)
    np.testing.assert_allclose(lengths, exact, rtol=1e-2)
    assert isinstance(geodesic_length(grid, (0.9, 0.55), goal), float)
    # A footprint inflates the disc: the way around gets longer.
    assert geodesic_length(grid, (0.9, 0.55), goal, footprint_radius=0.05) > lengths[0]


# ---------------------------------------------------------------------------------------------- residual


def test_residual_metric():
    grid = make_grid(128, obstacle=lambda X, Y: (np.abs(X - 0.6) < 0.05) & (Y < 0.6), sdf=lambda X, Y: X * 0 + 1.0)
    goal = (0.3, 0.3)
    pts = residual_points(grid, 4000, goal=goal, seed=1)
    assert pts.shape == (4000, 2) and np.all(grid.free[grid.cell_of(pts)[:, 1], grid.cell_of(pts)[:, 0]])
    assert np.min(np.hypot(pts[:, 0] - goal[0], pts[:, 1] - goal[1])) > 2 * grid.resolution
    np.testing.assert_array_equal(pts, residual_points(grid, 4000, goal=goal, seed=1))  # deterministic
    # Exact gradient of the exact field: zero residual.
    X, Y = pts[:, 0], pts[:, 1]
    s = speed_at(grid, np.full(grid.shape, 2.0), pts)
    g_exact = np.stack([X - goal[0], Y - goal[1]], 1) / np.hypot(X - goal[0], Y - goal[1])[:, None] / 2.0
    assert eikonal_residual(g_exact, s) < 1e-12
    assert eikonal_residual(2 * g_exact, s) == pytest.approx(1.0)
    # The solved grid field satisfies the equation up to discretisation.
    sol = solve_eikonal(grid, goal, np.full(grid.shape, 2.0))
    assert grid_residual(sol, pts) < 0.05
    # The same metric on a differentiable (torch) field.
    torch = pytest.importorskip("torch")
    g_t = torch.tensor(goal, dtype=torch.float64)
    res = field_residual(lambda p: torch.linalg.vector_norm(p - g_t, dim=1) / 2.0,
                         torch.tensor(pts), torch.tensor(s))
    assert float(res.detach()) < 1e-6
    scale = torch.tensor(1.5, dtype=torch.float64, requires_grad=True)
    res = field_residual(lambda p: scale * torch.linalg.vector_norm(p - g_t, dim=1) / 2.0,
                         torch.tensor(pts), torch.tensor(s))
    res.backward()
    assert float(res.detach()) == pytest.approx(0.5) and float(scale.grad) == pytest.approx(1.0)


# ----------------------------------------------------------------------------------------------- adjoint


def _fd_check(grid, goal, speed, pts, config, eps, seed=0):
    rng = np.random.default_rng(seed)
    sol = solve_eikonal(grid, goal, speed, config=config)
    t, _ = sample_time(sol, pts)
    w = np.where(np.isfinite(t), rng.uniform(0.5, 1.5, size=len(pts)), 0.0)  # same sign: no cancellation
    grad = point_speed_gradient(sol, pts, w)
    assert np.all(grad[~sol.passable] == 0.0)
    v = rng.normal(size=speed.shape) * sol.passable
    tp, _ = sample_time(solve_eikonal(grid, goal, speed + eps * v, config=config), pts)
    tm, _ = sample_time(solve_eikonal(grid, goal, speed - eps * v, config=config), pts)
    ok = np.isfinite(t)
    fd = np.sum(w[ok] * (tp[ok] - tm[ok])) / (2 * eps)
    return fd, np.sum(grad * v)


def test_adjoint_matches_finite_differences_first_order():
    grid = make_grid(24, size=2.4, obstacle=lambda X, Y: (np.abs(X - 1.2) < 0.15) & (np.abs(Y - 1.1) < 0.3))
    X, Y = centres(grid)
    speed = 1.0 + 0.3 * np.sin(3 * X) * np.cos(2 * Y)
    pts = np.random.default_rng(1).uniform(0.1, 2.3, size=(30, 2))
    fd, adj = _fd_check(grid, (0.53, 0.61), speed, pts, EikonalConfig(order=1, tol=0.0), eps=2e-3)
    assert adj == pytest.approx(fd, rel=5e-3)


def test_adjoint_through_corner_fans():
    # Points in the shadow of a wall's end get their time from the corner (kernels.eikonal.local_update).
    wall = lambda X, Y: (np.abs(X - 1.0) < 0.1) & (Y < 1.5)  # noqa: E731
    grid = make_grid(20, size=2.0, obstacle=wall)
    X, Y = centres(grid)
    speed = 1.0 + 0.2 * np.cos(2 * X + Y)
    pts = np.array([[1.15, 0.35], [1.25, 0.85], [1.45, 1.25], [1.85, 0.15], [1.6, 0.6]])
    goal = (0.45, 0.55)
    cfg = EikonalConfig(order=1, tol=0.0, tile=8)
    with_fans = sample_time(solve_eikonal(grid, goal, speed, config=cfg), pts)[0]
    without = sample_time(solve_eikonal(grid, goal, speed, config=EikonalConfig(order=1, corner_radius=0.0)), pts)[0]
    assert np.all(with_fans < without - 1e-3)  # the corner paths are in use
    fd, adj = _fd_check(grid, goal, speed, pts, cfg, eps=2e-3)
    assert adj == pytest.approx(fd, rel=5e-3)


def test_adjoint_matches_finite_differences_second_order_strip():
    # A one-row strip: every cell uses the second-order stencil along x, no stencil switches.
    grid = make_grid(40, size=4.0, ny=1)
    X, _ = centres(grid)
    speed = 1.0 + 0.3 * np.sin(2 * X)
    pts = np.array([[1.73, 0.05], [2.51, 0.05], [3.95, 0.05]])
    fd, adj = _fd_check(grid, (0.31, 0.05), speed, pts, EikonalConfig(order=2, tol=0.0), eps=1e-3)
    assert adj == pytest.approx(fd, rel=2e-3)


def test_torch_autograd_function():
    torch = pytest.importorskip("torch")
    grid = make_grid(32, obstacle=lambda X, Y: np.hypot(X - 0.6, Y - 0.5) < 0.12)
    X, Y = centres(grid)
    speed_np = 1.0 + 0.2 * X
    goal = (0.2, 0.5)
    cfg = EikonalConfig(order=1, tol=0.0)
    speed = torch.tensor(speed_np, dtype=torch.float64, requires_grad=True)
    pts = torch.tensor([[0.9, 0.5], [0.7, 0.9], [0.4, 0.2]], dtype=torch.float64, requires_grad=True)
    t = eikonal_time_at_points(speed, grid, goal, pts, config=cfg)
    assert t.shape == (3,) and t.dtype == torch.float64
    (t * torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64)).sum().backward()
    sol = solve_eikonal(grid, goal, speed_np, config=cfg)
    expected = point_speed_gradient(sol, pts.detach().numpy(), [1.0, 2.0, -1.0])
    np.testing.assert_allclose(speed.grad.numpy(), expected, rtol=1e-6, atol=1e-9)
    _, g = sample_time(sol, pts.detach().numpy())
    np.testing.assert_allclose(pts.grad.numpy(), g * np.array([[1.0], [2.0], [-1.0]]), rtol=1e-6)
    # First order is monotone: faster anywhere means earlier arrival everywhere.
    speed.grad = None
    eikonal_time_at_points(speed, grid, goal, pts.detach(), config=cfg).sum().backward()
    assert np.all(speed.grad.numpy() <= 1e-12) and speed.grad.abs().sum() > 0


# ------------------------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_clear_errors():
    grid = make_grid(32, obstacle=lambda X, Y: np.hypot(X - 0.5, Y - 0.5) < 0.1,
                     unknown=lambda X, Y: (X > 0.85) & (Y > 0.85))
    with pytest.raises(ArgumentError, match="obstacle"):
        solve_eikonal(grid, (0.5, 0.5))
    with pytest.raises(ArgumentError, match="unknown"):
        solve_eikonal(grid, (0.95, 0.95))
    with pytest.raises(ArgumentError, match="outside the grid"):
        solve_eikonal(grid, (1.5, 0.5))
    with pytest.raises(ArgumentError, match="goal"):
        solve_eikonal(grid, (0.1, 0.2, 0.3))
    bad = np.ones(grid.shape)
    bad[3, 4] = 0.0
    with pytest.raises(ArgumentError, match=r"speed must be finite and > 0.*\[iy=3, ix=4\]"):
        solve_eikonal(grid, (0.1, 0.1), bad)
    bad[3, 4] = np.nan
    with pytest.raises(ArgumentError, match="finite"):
        solve_eikonal(grid, (0.1, 0.1), bad)
    ok = unit_speed(grid)
    ok[~grid.free] = -5.0  # whatever obstacle cells hold is ignored
    solve_eikonal(grid, (0.1, 0.1), ok)
    with pytest.raises(ArgumentError, match="shape"):
        solve_eikonal(grid, (0.1, 0.1), np.ones((31, 32)))
    with pytest.raises(ArgumentError, match="blocked mask has shape"):
        solve_eikonal(grid, (0.1, 0.1), blocked=np.zeros((2, 2), bool))
    with pytest.raises(ArgumentError, match="order"):
        EikonalConfig(order=3)
    with pytest.raises(ArgumentError, match="device"):
        solve_eikonal(grid, (0.1, 0.1), device="tpu")
    with pytest.raises(ArgumentError, match="footprint_radius"):
        geometric_speed(grid, -1.0)
    sol = solve_eikonal(grid, (0.1, 0.1))
    with pytest.raises(ArgumentError, match="points"):
        sample_time(sol, np.zeros((3, 3)))


# --------------------------------------------------------------------------------------- CLI and bench


def test_cli_eikonal(flat_scene_path, tmp_path, capsys):
    import argparse

    from pcntf_warp._src.cli import eikonal as cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    out, png = tmp_path / "T.npy", tmp_path / "T.png"
    args = parser.parse_args(["eikonal", str(flat_scene_path), "--goal", "4.0", "0.8", "--out", str(out),
                              "--png", str(png), "--json", "--query", "0.8", "0.8", "4.0", "0.8", "3.0", "3.2"])
    assert args.func(args) == 0
    out_text = capsys.readouterr().out
    # Parse from the JSON object on: a library initialising Warp first may have printed its banner.
    report = json.loads(out_text[out_text.index("{\n"):])
    T = np.load(out)
    assert png.stat().st_size > 0
    grid = report["grid"]
    assert T.shape == tuple(grid["shape"]) and T.dtype == np.float32
    assert set(grid) >= {"origin", "resolution", "axis_order"}
    q = report["query"]
    assert [p["x"] for p in q] == [0.8, 4.0, 3.0]
    assert q[1]["T"] < 0.05 and q[2]["T"] is None  # at the goal; inside the pillar
    # Unit speed: T is the geodesic distance; here the straight line is free.
    assert q[0]["T"] == pytest.approx(3.2, rel=2e-2)
    # Query values agree with the saved grid (same cell-centre convention).
    ox, oy = grid["origin"]
    h = grid["resolution"]
    ix, iy = int((0.8 - ox) // h), int((0.8 - oy) // h)
    assert T[iy, ix] == pytest.approx(q[0]["T"], abs=1.5 * h)

    args = parser.parse_args(["eikonal", str(flat_scene_path), "--goal", "3.0", "3.2", "--out", str(out)])
    with pytest.raises(ArgumentError, match="obstacle"):
        args.func(args)
    args = parser.parse_args(["eikonal", str(flat_scene_path), "--goal", "4.0", "0.8", "--speed", "geo",
                              "--out", str(out), "--query", "1.0"])
    with pytest.raises(ArgumentError, match="pairs"):
        args.func(args)


@pytest.mark.parametrize("speed", ["geo", "eff"])
def test_cli_eikonal_speed_models(flat_scene_path, tmp_path, capsys, speed):
    import argparse

    from pcntf_warp._src.cli import eikonal as cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    out = tmp_path / f"T_{speed}.npy"
    args = parser.parse_args(["eikonal", str(flat_scene_path), "--goal", "4.0", "0.8", "--speed", speed,
                              "--out", str(out), "--json", "--query", "0.8", "0.8"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    report = json.loads(text[text.index("{\n"):])
    T = np.load(out)
    # Never faster than the robot's top speed along the straight line (3.2 m).
    assert report["query"][0]["T"] >= 3.2 / 1.0 - 0.05
    assert np.isfinite(T).sum() == report["reachable_cells"]


def test_bench_small():
    pytest.importorskip("skfmm")
    import argparse

    from pcntf_warp._src.bench import eikonal as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    report = bench.run_benchmark(parser.parse_args(["--sizes", "128", "--repeats", "1", "--samples", "2000"]))
    assert {"rows", "speedup_vs_skfmm", "mean_rel_error", "skfmm_mean_rel_error"} <= set(report)
    assert report["speedup_vs_skfmm"] is None  # the headline case is 1024^2, not run here
    rows = report["rows"]
    assert {(r["case"], r["solver"], r["order"]) for r in rows} == {
        (c, s, o) for c in ("open", "maze") for s in ("pcntf-warp", "scikit-fmm") for o in (1, 2)}
    for r in rows:
        assert r["ms"] > 0 and r["mcells_per_s"] > 0 and r["mean_rel_error"] < 0.05
    json.dumps(report)
