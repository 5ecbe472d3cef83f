"""``pcntf bench eikonal``: the grid Eikonal solver against scikit-fmm, timed and checked in the same run.

Two cases at each grid size, unit speed (``T`` is the geodesic distance [m]) on a 20.48 m square:

- ``open``: no obstacles, a point goal near the centre; reference: the exact ``|x - g|`` at every free cell.
- ``maze``: four long walls that force a serpentine route plus six pillars, all axis-aligned rectangles whose
  edges fall on cell boundaries at every size; reference: the *exact* geodesic distance of that polygonal
  domain (visibility graph over the rectangles' corners + Dijkstra, then the best visible corner per point),
  evaluated at a fixed random sample of free cells.

Each solver runs once to warm up (Warp compiles its kernels on first use), then ``repeats`` times, the two
solvers taking turns; the reported time is the median [ms] of the full call (for this solver: checks, set-up,
solve; for scikit-fmm: ``travel_time``). Errors are relative, ``|T - T_ref| / T_ref``, over free cells farther than
``init_radius + 2`` cells from the goal. Both solvers get the same exact start: this solver's exact disc of
``init_radius`` cells, scikit-fmm the zero contour ``phi = |x - g| - r0`` with ``r0`` the same radius (its
travel time plus ``r0`` is then the distance to the goal).
"""

from __future__ import annotations

import heapq
import os
import platform
import statistics
import time
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError

#: Side of the square domain [m].
DOMAIN = 20.48
#: Rectangles ``(x0, y0, x1, y1)`` of the maze in units of DOMAIN / 64, so edges are on cell boundaries for
#: every grid size that is a multiple of 64.
MAZE_RECTS = (
    (0, 12, 50, 14), (14, 26, 64, 28), (0, 40, 50, 42), (14, 52, 64, 54),  # serpentine walls
    (20, 4, 24, 8), (40, 17, 44, 21), (28, 32, 32, 36), (8, 45, 12, 49), (36, 57, 40, 61), (54, 3, 58, 7),
)
#: Goals in units of DOMAIN / 64 (off the cell centres on purpose).
OPEN_GOAL = (32.21, 31.87)
MAZE_GOAL = (5.37, 5.13)


def add_arguments(parser) -> None:
    """Options of ``pcntf bench eikonal``."""
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048],
                        help="grid sizes n (n x n cells, multiples of 64; default: 512 1024 2048)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per solver and case (median reported)")
    parser.add_argument("--threads", type=int, default=None,
                        help="CPU threads for the Warp solver (default: all cores)")
    parser.add_argument("--orders", type=int, nargs="+", default=[1, 2], choices=[1, 2],
                        help="upwind orders to run, for both solvers (default: 1 2)")
    parser.add_argument("--samples", type=int, default=20000,
                        help="free cells sampled for the maze's exact reference (default: 20000)")
    parser.add_argument("--init-radius", type=float, default=None,
                        help="exact start disc [cells] for both solvers (default: EikonalConfig's)")
    parser.add_argument("--device", default="cpu", help="Warp device (default: cpu)")


@dataclass
class Case:
    """One benchmark problem: grid, goal, and the exact reference at the cells where errors are measured."""

    name: str
    n: int
    grid: object
    goal: tuple[float, float]
    cells: tuple[np.ndarray, np.ndarray]  # (iy, ix) of the cells where errors are measured
    reference: np.ndarray  # exact geodesic distance [m] there


def _rect_grid(n: int, rects_units) -> "SceneGrid":  # noqa: F821 - built lazily
    """Scene grid of ``n x n`` cells over the domain with the given rectangles as obstacles."""
    from ..scenes.grid import OBSTACLE, SceneGrid

    h = DOMAIN / n
    u = n // 64
    occ = np.zeros((n, n), np.int8)
    x = (np.arange(n) + 0.5) * h
    sdf = np.full((n, n), np.inf, np.float32)
    for x0, y0, x1, y1 in rects_units:
        occ[y0 * u:y1 * u, x0 * u:x1 * u] = OBSTACLE
        # Exact distance to the rectangle outside it; inside, minus the distance to its boundary.
        lo_x, hi_x, lo_y, hi_y = (v * DOMAIN / 64 for v in (x0, x1, y0, y1))
        dx = np.maximum(np.maximum(lo_x - x, x - hi_x), 0.0)
        dy = np.maximum(np.maximum(lo_y - x, x - hi_y), 0.0)
        outside = np.hypot(dx[None, :], dy[:, None])
        inside = np.minimum(np.minimum(x - lo_x, hi_x - x)[None, :], np.minimum(x - lo_y, hi_y - x)[:, None])
        d = np.where(outside > 0.0, outside, -inside).astype(np.float32)
        sdf = np.minimum(sdf, d)
    zeros = np.zeros((n, n), np.float32)
    return SceneGrid(origin=(0.0, 0.0), resolution=h, occupancy=occ, sdf=sdf, friction=zeros + 0.8,
                     rolling_resistance=zeros + 0.02, material=np.zeros((n, n), np.int32))


def _blocked(p: np.ndarray, q: np.ndarray, rect, eps: float) -> np.ndarray:
    """Whether segments ``p -> q`` (``[..., 2]``) cross the interior of ``rect`` (Liang-Barsky clipping against
    the rectangle shrunk by ``eps``, so that touching a corner or running along an edge is allowed)."""
    lo = np.array([rect[0] + eps, rect[1] + eps])
    hi = np.array([rect[2] - eps, rect[3] - eps])
    d = q - p
    t_in = np.zeros(np.broadcast_shapes(p.shape, q.shape)[:-1])
    t_out = np.ones_like(t_in)
    for a in (0, 1):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[a] - p[..., a]) / d[..., a]
            t2 = (hi[a] - p[..., a]) / d[..., a]
        parallel = d[..., a] == 0.0
        inside = (p[..., a] > lo[a]) & (p[..., a] < hi[a])
        t_lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        t_hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        t_in = np.maximum(t_in, t_lo)
        t_out = np.minimum(t_out, t_hi)
    return t_in < t_out


def exact_geodesic(rects: list[tuple[float, float, float, float]], goal, points: np.ndarray) -> np.ndarray:
    """Exact shortest-path length [m] from ``points [N, 2]`` to ``goal`` around axis-aligned rectangles.

    Shortest paths among polygons bend only at convex corners, so the distance is
    ``min_v |p - v| + D(v)`` over corners ``v`` visible from ``p`` (and the goal itself), with ``D`` the
    Dijkstra distances on the visibility graph of the corners. ``inf`` where no corner is visible.
    """
    eps = 1e-9 * DOMAIN
    corners = []
    for x0, y0, x1, y1 in rects:
        for c in ((x0, y0), (x1, y0), (x0, y1), (x1, y1)):
            inside_other = any(r[0] < c[0] < r[2] and r[1] < c[1] < r[3] for r in rects)
            on_border = c[0] in (0.0, DOMAIN) or c[1] in (0.0, DOMAIN)
            if not inside_other and not on_border:
                corners.append(c)
    verts = np.array([tuple(goal)] + corners, dtype=np.float64)

    def visible(p, q):
        ok = np.ones(np.broadcast_shapes(p.shape, q.shape)[:-1], dtype=bool)
        for r in rects:
            ok &= ~_blocked(p, q, r, eps)
        return ok

    vis = visible(verts[:, None, :], verts[None, :, :])
    length = np.linalg.norm(verts[:, None, :] - verts[None, :, :], axis=-1)
    dist = np.full(len(verts), np.inf)
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, v = heapq.heappop(heap)
        if d > dist[v]:
            continue
        for w in np.flatnonzero(vis[v]):
            nd = d + length[v, w]
            if nd < dist[w]:
                dist[w] = nd
                heapq.heappush(heap, (nd, w))

    out = np.full(len(points), np.inf)
    for start in range(0, len(points), 4096):
        p = points[start:start + 4096]
        seen = visible(p[:, None, :], verts[None, :, :])
        cand = np.linalg.norm(p[:, None, :] - verts[None, :, :], axis=-1) + dist[None, :]
        out[start:start + 4096] = np.where(seen, cand, np.inf).min(axis=1)
    return out


def make_case(name: str, n: int, init_radius: float, samples: int, seed: int = 0) -> Case:
    """Build the ``open`` or ``maze`` case at ``n x n`` cells with its exact reference."""
    if n % 64 or n < 64:
        raise ArgumentError(f"benchmark grid sizes must be multiples of 64, got {n}")
    unit = DOMAIN / 64
    rects = MAZE_RECTS if name == "maze" else ()
    goal = tuple(v * unit for v in (MAZE_GOAL if name == "maze" else OPEN_GOAL))
    grid = _rect_grid(n, rects)
    h = grid.resolution
    iy, ix = np.nonzero(grid.free)
    centres = np.stack([(ix + 0.5) * h, (iy + 0.5) * h], axis=1)
    far = np.hypot(centres[:, 0] - goal[0], centres[:, 1] - goal[1]) > (init_radius + 2.0) * h
    iy, ix, centres = iy[far], ix[far], centres[far]
    if name == "open":
        reference = np.hypot(centres[:, 0] - goal[0], centres[:, 1] - goal[1])
    else:
        pick = np.sort(np.random.default_rng(seed).choice(len(iy), size=min(samples, len(iy)), replace=False))
        iy, ix, centres = iy[pick], ix[pick], centres[pick]
        reference = exact_geodesic([tuple(v * unit for v in r) for r in rects], goal, centres)
    return Case(name=name, n=n, grid=grid, goal=goal, cells=(iy, ix), reference=reference)


def _errors(case: Case, T: np.ndarray) -> dict:
    t = np.asarray(T, dtype=np.float64)[case.cells]
    ok = np.isfinite(case.reference)
    rel = np.abs(t[ok] - case.reference[ok]) / case.reference[ok]
    return {"mean_rel_error": float(np.mean(rel)), "p99_rel_error": float(np.quantile(rel, 0.99)),
            "max_rel_error": float(np.max(rel)), "error_cells": int(ok.sum())}


def _interleaved_ms(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Median wall time [ms] of each ``fns[name]()`` over ``repeats`` runs after one warm-up run each (which
    also compiles the Warp kernels), and each function's last result. The solvers take turns within every
    repeat, so a machine whose load changes during the run slows them alike."""
    results = {name: fn() for name, fn in fns.items()}
    times: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            results[name] = fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}, results


def _skfmm_inputs(case: Case, r0: float):
    """scikit-fmm's ``(phi, speed)``: zero contour on the circle of radius ``r0`` [m] around the goal, obstacle
    cells masked out."""
    x, y = case.grid.cell_centers()
    phi = np.hypot(x[None, :] - case.goal[0], y[:, None] - case.goal[1]) - r0
    return np.ma.MaskedArray(phi, mask=~case.grid.free), np.ones(case.grid.shape)


def run_benchmark(args) -> dict:
    """Run the benchmark described in the module docstring; return a JSON-able dict with all rows and the
    headline figures for the 1024^2 maze: ``speedup_vs_skfmm``, ``mean_rel_error``, ``skfmm_mean_rel_error``."""
    from ..eikonal.solver import EikonalConfig, solve_eikonal
    from ..runtime import default_threads

    sizes = list(getattr(args, "sizes", None) or [512, 1024, 2048])
    repeats = int(getattr(args, "repeats", 5))
    orders = list(getattr(args, "orders", None) or [1, 2])
    samples = int(getattr(args, "samples", 20000))
    device = getattr(args, "device", "cpu") or "cpu"
    threads = getattr(args, "threads", None) or default_threads()
    init_radius = getattr(args, "init_radius", None)
    init_radius = EikonalConfig().init_radius if init_radius is None else float(init_radius)
    if repeats < 1:
        raise ArgumentError(f"--repeats must be >= 1, got {repeats}")
    try:
        import skfmm
    except ImportError:  # pragma: no cover - scikit-fmm is in the test and bench extras
        raise ArgumentError("pcntf bench eikonal compares against scikit-fmm, which is not installed: "
                            "pip install 'pcntf-warp[bench]' (or .venv/bin/pip install scikit-fmm)") from None

    rows = []
    for n in sizes:
        for name in ("open", "maze"):
            case = make_case(name, n, init_radius, samples)
            h = case.grid.resolution
            r0 = init_radius * h
            phi, speed = _skfmm_inputs(case, r0)
            for order in orders:
                config = EikonalConfig(order=order, threads=threads, init_radius=init_radius)
                fns = {"pcntf-warp": lambda: solve_eikonal(case.grid, case.goal, config=config, device=device),
                       "scikit-fmm": lambda: skfmm.travel_time(phi, speed, dx=h, order=order)}
                ms, out = _interleaved_ms(fns, repeats)
                sol = out["pcntf-warp"]
                rows.append({
                    "case": name, "n": n, "cells": n * n, "solver": "pcntf-warp", "order": order,
                    "ms": ms["pcntf-warp"], "mcells_per_s": n * n / ms["pcntf-warp"] / 1e3,
                    "threads": sol.stats.threads, "rounds": sol.stats.rounds, "tile_visits": sol.stats.tile_visits,
                    "converged": sol.stats.converged, **_errors(case, sol.T),
                })
                T = np.ma.filled(out["scikit-fmm"], np.inf) + r0  # the reference, in the same run
                rows.append({
                    "case": name, "n": n, "cells": n * n, "solver": "scikit-fmm", "order": order,
                    "ms": ms["scikit-fmm"], "mcells_per_s": n * n / ms["scikit-fmm"] / 1e3, "threads": 1,
                    **_errors(case, T),
                })

    def find(solver, case="maze", n=1024, order=2):
        return next((r for r in rows if (r["solver"], r["case"], r["n"], r["order"]) == (solver, case, n, order)), None)

    ours, theirs = find("pcntf-warp"), find("scikit-fmm")
    versions = {"python": platform.python_version()}
    try:
        import warp

        versions["warp"] = warp.__version__
    except ImportError:  # pragma: no cover
        pass
    if skfmm is not None:
        versions["scikit-fmm"] = getattr(skfmm, "__version__", "?")
    return {
        "benchmark": "eikonal",
        "speedup_vs_skfmm": (theirs["ms"] / ours["ms"]) if ours and theirs else None,
        "mean_rel_error": ours["mean_rel_error"] if ours else None,
        "skfmm_mean_rel_error": theirs["mean_rel_error"] if theirs else None,
        "headline_case": "maze, 1024^2, order 2 (both solvers)",
        "threads": threads,
        "cpu_count": os.cpu_count(),
        "repeats": repeats,
        "device": device,
        "versions": versions,
        "config": {**{k: getattr(EikonalConfig(), k) for k in ("tile", "tol", "corner_radius", "window", "max_sweeps")},
                   "init_radius": init_radius},
        "reference": "open: exact |x - g| at all free cells; maze: exact polygon geodesic (visibility graph) at "
                     f"{samples} random free cells; cells within init_radius + 2 cells of the goal excluded",
        "rows": rows,
    }
