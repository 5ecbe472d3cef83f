"""Measuring a time field against the grid solver on its scene.

- **Residual** (:mod:`pcntf_warp._src.eikonal.residual` semantics): the mean (and median) of
  ``|S(x) |grad_x T(x, g)| - 1|`` over :func:`~pcntf_warp._src.eikonal.residual.residual_points` (10,000 uniform
  reachable free points, none within two cells of the goal) for each of a fixed seeded set of 16 goals, with
  ``S`` the *continuous* clearance speed at the point (bilinear signed distance), for the neural field (autograd
  gradient) and, on the same points, for the grid solver's own field (gradient of its bilinear interpolant:
  the floor a grid field reaches).
- **Relative time error**: median of ``|T - T_grid| / T_grid`` over the first 1,000 points of each goal.
- **Path success**: random pairs (starts per goal with a geodesic >= 2 m); both ends follow ``-grad T``
  (bidirectional, steps of half a cell) until they meet, never entering a non-free cell; the from-the-start
  variant (goal fixed) is reported too, and the route variant the planner's ``--route`` follows
  (:func:`follow_route_paths`: from the start along the time to go on the field's bidirectional route).
- **Query time**: one query of 32 x 9 starts towards one goal with gradients (median of repeats) [ms].
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..eikonal.query import sample_time
from ..eikonal.residual import residual_points
from ..eikonal.solver import EikonalConfig, solve_eikonal
from .model import GeoSpeed, TimeField
from .train import reachable_mask, sample_free

EVAL_SEED = 20260
EVAL_GOALS = 16
EVAL_POINTS = 10_000


def _nn_time_grad(model: TimeField, pts: np.ndarray, goal, chunk: int = 8192):
    dev = model.centre.device
    ts, gs = [], []
    g = torch.as_tensor(np.asarray(goal, np.float64).reshape(1, 2), dtype=torch.float32, device=dev)
    for i in range(0, len(pts), chunk):
        x = torch.as_tensor(pts[i:i + chunk], dtype=torch.float32, device=dev)
        t, gx, _ = model.time_and_grad(x, g, goal_grad=False)
        ts.append(t.detach().cpu().numpy())
        gs.append(gx.detach().cpu().numpy())
    return np.concatenate(ts).astype(np.float64), np.concatenate(gs).astype(np.float64)


def eval_goals(grid, mask, n: int = EVAL_GOALS, seed: int = EVAL_SEED) -> np.ndarray:
    return sample_free(grid, mask, n, np.random.default_rng(seed))


def follow_paths(model: TimeField, grid, starts, goals, *, bidirectional: bool = True, step: float | None = None,
                 max_steps: int = 2000):
    """Follow ``-grad T`` from ``starts [N, 2]`` (and, bidirectionally, from ``goals``) until the ends meet.
    Returns ``(reached [N] bool, collided [N] bool, steps [N])``."""
    dev = model.centre.device
    h = grid.resolution
    step = 0.5 * h if step is None else float(step)
    a = torch.as_tensor(starts, dtype=torch.float32, device=dev).clone()
    b = torch.as_tensor(goals, dtype=torch.float32, device=dev).clone()
    n = len(a)
    active = np.ones(n, bool)
    reached = np.zeros(n, bool)
    collided = np.zeros(n, bool)
    steps = np.zeros(n, np.int64)
    wall = ~grid.free

    def blocked(p: np.ndarray) -> np.ndarray:
        return grid.cell_value(wall, p, outside=True)

    for k in range(max_steps):
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            break
        ia = torch.as_tensor(idx, device=dev)
        _, ga, gb = model.time_and_grad(a[ia], b[ia])
        da = ga / torch.linalg.vector_norm(ga, dim=-1, keepdim=True).clamp_min(1e-9)
        a[ia] = (a[ia] - step * da).detach()
        if bidirectional:
            db = gb / torch.linalg.vector_norm(gb, dim=-1, keepdim=True).clamp_min(1e-9)
            b[ia] = (b[ia] - step * db).detach()
        pa = a[ia].cpu().numpy().astype(np.float64)
        pb = b[ia].cpu().numpy().astype(np.float64)
        hit = blocked(pa) | (blocked(pb) if bidirectional else False)
        met = np.linalg.norm(pa - pb, axis=1) <= (2.0 if bidirectional else 1.0) * step
        steps[idx] = k + 1
        collided[idx[hit]] = True
        reached[idx[met & ~hit]] = True
        active[idx[hit | met]] = False
    return reached, collided, steps


def follow_route_paths(model: TimeField, grid, speed_grid: np.ndarray, blocked: np.ndarray, starts, goals, *,
                       config=None, step: float | None = None, max_steps: int = 2000):
    """Follow ``-grad T_route`` from ``starts [N, 2]`` to the fixed ``goals [N, 2]`` [m] (the planner's route
    following: :func:`~.route.follow_route` and :func:`~.route.route_time`, routes kept out of ``blocked [ny, nx]``,
    times under ``speed_grid [ny, nx]`` [m/s]) in steps of ``step`` [m] (half a cell) until within a step of the
    goal. An unmet descent is replaced by a landmark route as in the planner (``RouteConfig.landmark_fallback``);
    unlike the planner, one left unmet is followed as it is (no fallback to ``T(x, g)``), and ``blocked`` is
    what the evaluation keeps paths out of (the cells outside the reachable free space), not the footprint's band.
    Returns ``(reached [N] bool, collided [N] bool (a non-free cell entered), steps [N], descents [N])``."""
    from .route import RouteConfig, follow_route, route_time

    config = RouteConfig() if config is None else config
    step = 0.5 * grid.resolution if step is None else float(step)
    p = np.array(starts, np.float64).reshape(-1, 2)
    goals = np.asarray(goals, np.float64).reshape(-1, 2)
    n = len(p)
    reached, collided = np.zeros(n, bool), np.zeros(n, bool)
    steps, descents = np.zeros(n, np.int64), np.zeros(n, np.int64)
    wall = ~grid.free
    for i in range(n):
        route = None
        for k in range(max_steps):
            new = follow_route(model, grid, speed_grid, blocked, p[i], goals[i], config, route)
            descents[i] += new is not route
            route = new
            if np.linalg.norm(p[i] - goals[i]) <= step:
                reached[i] = True
                break
            _, g = route_time(route, p[i][None], grid, speed_grid, blocked, config)
            norm = float(np.linalg.norm(g[0]))
            if norm == 0.0:  # nowhere to go: the route's every waypoint is out of reach
                break
            p[i] = p[i] - step * g[0] / norm
            steps[i] = k + 1
            if grid.cell_value(wall, p[i], outside=True):
                collided[i] = True
                break
        else:
            reached[i] = np.linalg.norm(p[i] - goals[i]) <= step
    return reached, collided, steps, descents


def query_ms(model: TimeField, grid, mask, repeats: int = 50, seed: int = EVAL_SEED) -> float:
    """Median time [ms] of one query of 32 x 9 starts towards one goal, with gradients."""
    rng = np.random.default_rng(seed + 7)
    dev = model.centre.device
    xs = torch.as_tensor(sample_free(grid, mask, 32 * 9, rng), dtype=torch.float32, device=dev)
    xg = torch.as_tensor(sample_free(grid, mask, 1, rng), dtype=torch.float32, device=dev)
    times = []
    for i in range(repeats + 5):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        t, gs, _ = model.time_and_grad(xs, xg, goal_grad=False)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        if i >= 5:
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def residual_stats(model: TimeField, grid, speed: GeoSpeed, goals, *, points: int = EVAL_POINTS,
                   seed: int = EVAL_SEED, mask=None) -> dict:
    """Residual (neural and grid, continuous speed) and relative time error over ``points`` residual points for
    each goal of ``goals [k, 2]`` (see the module docstring)."""
    mask = reachable_mask(grid, speed) if mask is None else mask
    blocked = grid.free & ~mask
    S_grid = speed.grid(grid)
    cfg = EikonalConfig(order=2)
    r_nn, r_gr, rel, all_pts = [], [], [], []
    sols = []
    for i, g in enumerate(np.asarray(goals, np.float64).reshape(-1, 2)):
        sol = solve_eikonal(grid, tuple(g), S_grid, config=cfg)
        sols.append(sol)
        pts = residual_points(grid, points, goal=g, blocked=blocked, seed=seed + 1 + i)
        s = speed.at(grid, pts)
        tg, dg = sample_time(sol, pts)
        tn, dn = _nn_time_grad(model, pts, g)
        ok = np.isfinite(tg) & np.isfinite(dg).all(axis=1)
        r_gr.append(np.abs(s[ok] * np.linalg.norm(dg[ok], axis=1) - 1.0))
        rn = np.abs(s * np.linalg.norm(dn, axis=1) - 1.0)
        r_nn.append(rn[ok & np.isfinite(rn)])
        all_pts.append(np.column_stack([pts[ok], rn[ok]]))
        sub = ok[:1000] & (tg[:1000] > 0)
        rel.append(np.abs(tn[:1000][sub] - tg[:1000][sub]) / tg[:1000][sub])
    r_nn, r_gr, rel = np.concatenate(r_nn), np.concatenate(r_gr), np.concatenate(rel)
    return {
        "residual": float(r_nn.mean()),
        "residual_median": float(np.median(r_nn)),
        "grid_residual": float(r_gr.mean()),
        "grid_residual_median": float(np.median(r_gr)),
        "time_rel_error_median": float(np.median(rel)),
        "time_rel_error_mean": float(rel.mean()),
        "_maps": {"points": np.concatenate(all_pts), "goal": np.asarray(goals).reshape(-1, 2)[0], "solution": sols[0],
                  "mask": mask},
    }


def evaluate_field(model: TimeField, scene, speed: GeoSpeed, *, goals: int = EVAL_GOALS,
                   points: int = EVAL_POINTS, pairs: int = 208, seed: int = EVAL_SEED, keep_fields: bool = True):
    """The figures of the module docstring as a dict (plus, with ``keep_fields``, ``"_maps"``: what the plots
    need)."""
    grid = scene.grid
    mask = reachable_mask(grid, speed)
    blocked = grid.free & ~mask
    G = eval_goals(grid, mask, goals, seed)
    stats = residual_stats(model, grid, speed, G, points=points, seed=seed, mask=mask)
    cfg = EikonalConfig(order=2)
    # Path success on pairs with a geodesic >= 2 m.
    rng = np.random.default_rng(seed + 99)
    per_goal = int(math.ceil(pairs / len(G)))
    starts, ends, geo = [], [], []
    for g in G:
        unit = solve_eikonal(grid, tuple(g), None, blocked=blocked, config=cfg)
        cand = sample_free(grid, mask, 40 * per_goal, rng)
        L, _ = sample_time(unit, cand)
        keep = np.nonzero(np.isfinite(L) & (L >= 2.0))[0][:per_goal]
        starts.append(cand[keep])
        ends.append(np.broadcast_to(g, (len(keep), 2)))
        geo.append(L[keep])
    starts, ends, geo = np.concatenate(starts), np.concatenate(ends), np.concatenate(geo)
    h = grid.resolution
    max_steps = int(math.ceil(3.0 * float(geo.max()) / (0.5 * h))) + 50
    ok_b, col_b, _ = follow_paths(model, grid, starts, ends, bidirectional=True, max_steps=max_steps)
    ok_f, col_f, _ = follow_paths(model, grid, starts, ends, bidirectional=False, max_steps=max_steps)
    ok_r, col_r, _, desc_r = follow_route_paths(model, grid, speed.grid(grid), ~mask, starts, ends,
                                                max_steps=max_steps)

    maps = stats.pop("_maps")
    out = {
        **stats,
        "path_success": float(ok_b.mean()),
        "path_success_forward": float(ok_f.mean()),
        "path_success_route": float(ok_r.mean()),
        "path_collisions_route": float(col_r.mean()),
        "route_descents_mean": float(desc_r.mean()),
        "path_collisions": float(col_b.mean()),
        "path_pairs": int(len(starts)),
        "query_ms": query_ms(model, grid, mask, seed=seed),
        "residual_goals": int(len(G)),
        "residual_points_per_goal": int(points),
        "residual_speed": ("continuous s_geo at the point (bilinear signed distance)" if speed.kind == "geo" else
                           "continuous s_eff at the point (bilinear interpolant of the regime's envelope)"),
    }
    if keep_fields:
        out["_maps"] = maps
    return out


def save_plots(model: TimeField, scene, speed: GeoSpeed, maps: dict, folder) -> list[str]:
    """``residual_map.png`` (where the neural residual concentrates, binned per cell, beside the points' density)
    and ``time_field.png`` (T and |grad T| of the neural field beside the grid solver's, for one goal)."""
    from pathlib import Path

    from ..io import new_figure, save_figure

    folder = Path(folder)
    grid = scene.grid
    ny, nx = grid.shape
    h = grid.resolution
    ext = (grid.origin[0], grid.origin[0] + nx * h, grid.origin[1], grid.origin[1] + ny * h)
    pts = maps["points"]
    c = grid.cell_of(pts[:, :2])
    ssum = np.zeros(grid.shape)
    cnt = np.zeros(grid.shape)
    np.add.at(ssum, (c[:, 1], c[:, 0]), pts[:, 2])
    np.add.at(cnt, (c[:, 1], c[:, 0]), 1)
    img = np.where(cnt > 0, ssum / np.maximum(cnt, 1), np.nan)
    fig, ax = new_figure(1, 1, figsize=(7, 6))
    ax.imshow(np.where(grid.free, np.nan, 1.0), origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1.5)
    vmax = max(0.05, float(np.nanpercentile(img, 99)))
    im = ax.imshow(img, origin="lower", extent=ext, cmap="magma", vmin=0.0, vmax=vmax)
    fig.colorbar(im, ax=ax, label="mean |S |grad T| - 1| per cell (16 goals)")
    ax.set_title("neural time field: where the Eikonal residual concentrates")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    save_figure(fig, folder / "residual_map.png")

    sol, goal, mask = maps["solution"], maps["goal"], maps["mask"]
    xc, yc = grid.cell_centers()
    X, Y = np.meshgrid(xc, yc)
    P = np.column_stack([X.ravel(), Y.ravel()])
    sel = mask.ravel()
    tn = np.full(P.shape[0], np.nan)
    gn = np.full(P.shape[0], np.nan)
    t, g = _nn_time_grad(model, P[sel], goal)
    tn[sel], gn[sel] = t, np.linalg.norm(g, axis=1)
    tg, dg = sample_time(sol, P)
    tg = np.where(np.isfinite(tg) & sel, tg, np.nan)
    gg = np.where(np.isfinite(tg), np.linalg.norm(dg, axis=1), np.nan)
    fig, axes = new_figure(2, 2, figsize=(12, 10))
    tmax = float(np.nanmax(tg))
    gmax = float(np.nanpercentile(gg, 99))
    for ax, arr, title, vmax, cmap in (
        (axes[0, 0], tn, "neural T [s]", tmax, "viridis"), (axes[0, 1], tg, "grid solver T [s]", tmax, "viridis"),
        (axes[1, 0], gn, "neural |grad T| [s/m]", gmax, "plasma"),
        (axes[1, 1], gg, "grid solver |grad T| [s/m]", gmax, "plasma")):
        im = ax.imshow(arr.reshape(grid.shape), origin="lower", extent=ext, cmap=cmap, vmin=0, vmax=vmax)
        ax.imshow(np.where(grid.free, np.nan, 1.0), origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1.5)
        ax.plot([goal[0]], [goal[1]], "r*", ms=12)
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
    save_figure(fig, folder / "time_field.png")
    return [str(folder / "residual_map.png"), str(folder / "time_field.png")]
