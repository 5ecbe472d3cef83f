"""Queries on a solved field: ``T`` and ``grad T`` at arbitrary points, paths down ``-grad T``, geodesic lengths.

The grid field is read as one continuous function: the bilinear interpolant of the four surrounding cell
centres, where a corner in a blocked or unreached cell takes the value linearly extrapolated from its reached
neighbours (so the slope holds up to a wall), and ``inf`` at points outside the grid or inside a cell that is
blocked or unreachable. ``grad T`` is the exact derivative of that interpolant, so queries, path following and
the residual metric all see the same function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError
from ..runtime import init_warp
from ..scenes.grid import SceneGrid
from .solver import EikonalConfig, EikonalSolution, _load_kernels, solve_eikonal
from .speed import footprint_blocked


def as_points(points, what: str = "points") -> np.ndarray:
    """World points as a float64 ``[N, 2]`` array (a single ``(x, y)`` becomes ``[1, 2]``)."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ArgumentError(f"{what} must be an array of world points [N, 2] in metres, got {points!r}") from None
    if pts.ndim == 1 and pts.shape[0] == 2:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ArgumentError(f"{what} must be an array of world points [N, 2] in metres, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ArgumentError(f"{what} must be finite")
    return pts


def _field_args(solution: EikonalSolution):
    """The grid arguments of the query kernels. Points go to the device relative to the grid origin
    (:func:`_device_points`), so the kernels see origin (0, 0) and float32 keeps its precision far from 0."""
    wp = init_warp()
    layout = solution.layout
    return [solution.t_dev, wp.vec2(0.0, 0.0), float(solution.grid.resolution), layout.nx, layout.ny, layout.stride]


def _device_points(solution: EikonalSolution, pts: np.ndarray):
    wp = init_warp()
    rel = (pts - np.asarray(solution.grid.origin, dtype=np.float64)).astype(np.float32)
    return wp.array(rel, dtype=wp.vec2, device=solution.device)


def sample_time(solution: EikonalSolution, points) -> tuple[np.ndarray, np.ndarray]:
    """``T`` [s] and ``grad T`` [s/m] at world points ``[N, 2]`` [m], as float64 ``[N]`` and ``[N, 2]``.

    ``T`` is ``inf`` (and ``grad T`` zero) outside the grid and in blocked or unreachable cells.
    """
    wp = init_warp()
    pts = as_points(points)
    n = len(pts)
    if n == 0:
        return np.zeros(0), np.zeros((0, 2))
    K = _load_kernels(solution.device)
    p_dev = _device_points(solution, pts)
    t_out = wp.empty(n, dtype=wp.float32, device=solution.device)
    g_out = wp.empty(n, dtype=wp.vec2, device=solution.device)
    t_dev, origin, h, nx, ny, stride = _field_args(solution)
    sink = wp.zeros(1, dtype=wp.float64, device=solution.device)
    wp.launch(K.sample_points, dim=n, inputs=[t_dev, p_dev, origin, h, nx, ny, stride, sink, t_out, g_out],
              device=solution.device)
    return t_out.numpy().astype(np.float64), g_out.numpy().astype(np.float64)


def splat_time_weights(solution: EikonalSolution, points, weights) -> np.ndarray:
    """``dJ/dT`` on the grid (float64 ``[ny, nx]``) for ``J = sum_i weights[i] T(points[i])``: the transpose
    of :func:`sample_time`'s interpolation (points outside the reached region contribute nothing)."""
    wp = init_warp()
    pts = as_points(points)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != len(pts):
        raise ArgumentError(f"weights has {w.shape[0]} entries, expected one per point ({len(pts)})")
    layout = solution.layout
    out = wp.zeros(layout.padded_shape[0] * layout.padded_shape[1], dtype=wp.float64, device=solution.device)
    if len(pts):
        K = _load_kernels(solution.device)
        p_dev = _device_points(solution, pts)
        w_dev = wp.array(w, dtype=wp.float64, device=solution.device)
        t_dev, origin, h, nx, ny, stride = _field_args(solution)
        wp.launch(K.splat_points, dim=len(pts), inputs=[t_dev, p_dev, w_dev, origin, h, nx, ny, stride, out],
                  device=solution.device)
    pad = (layout.padded_shape[0] - layout.ny) // 2
    return out.numpy().reshape(layout.padded_shape)[pad:-pad, pad:-pad].copy()


@dataclass
class Path:
    """A path from ``points[0]`` (the start) down ``-grad T``; ``points[-1]`` is the goal when ``reached``.

    Attributes:
        points: ``[M, 2]`` world points [m].
        reached: whether the walk got within one step of a goal.
        length: polyline length [m].
    """

    points: np.ndarray
    reached: bool

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum()) if len(self.points) > 1 else 0.0


def extract_paths(solution: EikonalSolution, starts, *, step: float | None = None,
                  max_steps: int | None = None) -> list[Path]:
    """Follow ``-grad T`` from each start ``[N, 2]`` [m] to the nearest goal, one path per start.

    Args:
        solution: the solved field.
        starts: start points [m].
        step: step length [m] (default: half a cell).
        max_steps: walk length cap (default: three times the longest start's geodesic bound
            ``T(start) * max speed`` in steps, plus a few).
    """
    wp = init_warp()
    pts = as_points(starts, "starts")
    h = solution.grid.resolution
    step = 0.5 * h if step is None else float(step)
    if not (np.isfinite(step) and step > 0.0):
        raise ArgumentError(f"step must be > 0 [m], got {step}")
    if len(pts) == 0:
        return []
    if max_steps is None:
        t_start, _ = sample_time(solution, pts)
        t_start = t_start[np.isfinite(t_start)]
        reach = float(t_start.max()) * float(solution.speed[solution.passable].max()) if t_start.size else 0.0
        max_steps = int(np.ceil(3.0 * reach / step)) + 16
    if int(max_steps) != max_steps or max_steps < 1:
        raise ArgumentError(f"max_steps must be a positive integer, got {max_steps!r}")
    K = _load_kernels(solution.device)
    device = solution.device
    s_dev = _device_points(solution, pts)
    g_dev = _device_points(solution, solution.goals)
    out = wp.empty((len(pts), max_steps + 1), dtype=wp.vec2, device=device)
    count = wp.empty(len(pts), dtype=wp.int32, device=device)
    reached = wp.empty(len(pts), dtype=wp.int32, device=device)
    t_dev, origin, hh, nx, ny, stride = _field_args(solution)
    wp.launch(K.trace_paths, dim=len(pts),
              inputs=[t_dev, s_dev, g_dev, origin, hh, nx, ny, stride, float(step), int(max_steps),
                      wp.zeros(1, dtype=wp.float64, device=device), out, count, reached],
              device=device)
    out, count, reached = out.numpy(), count.numpy(), reached.numpy()
    origin = np.asarray(solution.grid.origin, dtype=np.float64)
    paths = [Path(points=out[i, : count[i]].astype(np.float64) + origin, reached=bool(reached[i]))
             for i in range(len(pts))]
    for p, start in zip(paths, pts):
        p.points[0] = start  # exactly the given start
    for p in paths:
        if p.reached:  # and exactly the goal it reached
            p.points[-1] = solution.goals[np.argmin(np.linalg.norm(solution.goals - p.points[-1], axis=1))]
    return paths


def extract_path(solution: EikonalSolution, start, **kwargs) -> Path:
    """:func:`extract_paths` for a single start point."""
    return extract_paths(solution, as_points(start, "start")[:1], **kwargs)[0]


def geodesic_length(grid: SceneGrid, start, goal, *, footprint_radius: float = 0.0,
                    config: EikonalConfig | None = None, device="cpu"):
    """Shortest collision-free path length [m] from ``start`` to ``goal`` through free space (the denominator
    of SPL), from a unit-speed solve.

    Args:
        grid: the scene grid.
        start: a point ``(x, y)`` [m] (returns a float) or ``[N, 2]`` points (returns ``[N]``).
        goal: the goal point [m].
        footprint_radius: inflate obstacles by this radius [m] (plan for the robot's centre); 0 = none.
        config: solver settings.
        device: Warp device.

    Returns:
        Length(s) [m]; ``inf`` where the start is blocked or cut off from the goal.
    """
    blocked = footprint_blocked(grid, footprint_radius) if footprint_radius > 0.0 else None
    solution = solve_eikonal(grid, goal, None, blocked=blocked, config=config, device=device)
    single = np.asarray(start).ndim == 1
    t, _ = sample_time(solution, start)
    return float(t[0]) if single else t
