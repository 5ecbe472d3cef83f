"""Routes through a time field: NTFields' bidirectional descent, and the time-to-go along a route.

A landmark field cannot be descended from one end: its bound ``U(x, g) = min_k (L_k(x) + L_k(g))`` is exact at every
landmark and rises away from it, so ``-grad T`` from a start stops at a landmark (README, "Forward descent"). Once
one end sits at a landmark ``l``, though, ``T(l, .)`` is that landmark's exact arrival time, which the other end
descends to the end. So both ends descend towards each other (the NTFields planner's rule) and meet: that is
:func:`descend_routes`. A robot then ranks where it could be by the time to go *along the route*,
``T_route(x) = min_j (t(x, p_j) + R_j)`` over the route's points ``p_j`` a window ahead, with ``R_j`` the route's own
remaining time from ``p_j`` and ``t(x, p_j)`` the time along the straight segment to it (:func:`segment_times`; inf
through blocked space), both under the field's speed. Why not ``T(x, p_j)`` of the field: it has the same minima at
the landmarks for a near goal ``p_j`` as for a far one (measured: its gradient 2 m from a waypoint pointed away from
it). The route's points lie on its every geodesic, which is what a time-to-go without minima away from the goal
needs: moving along the route towards a point in sight, that point's term falls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ArgumentError


def descend_routes(model, starts: np.ndarray, goals: np.ndarray, step: float, max_steps: int, blocked=None,
                   walls=None):
    """Bidirectional descent of ``-grad T`` of ``model`` (a :class:`~.model.TimeField`) from ``starts [N, 2]`` and
    ``goals [N, 2]`` [m], ``step`` [m] per iteration at each end, until the ends come within two steps of each other
    or ``max_steps`` iterations, or neither end can move. An end whose next position ``blocked(points [n, 2]) -> [n]
    bool`` flags stays put for that iteration (the other end goes on, which turns the first one's gradient), unless
    it is in blocked space already (a start beside a wall may leave the footprint's band); ``walls`` (the same kind
    of callable) flags space no end ever enters, from wherever it is. Returns ``(routes, met)``: one polyline ``[J,
    2]`` [m] per pair, start first, goal last (the start's path, then the goal's reversed; ends that did not meet are
    joined by a straight segment), and ``[N]`` bool, whether the ends met.

    Both ends are one batched query with one goal per row: ``grad_b T(a, b) = grad_x T(x, a)`` at ``x = b`` by
    the field's exact symmetry, so the planner's fast start-gradient path serves both."""
    a = np.array(starts, np.float64)
    b = np.array(goals, np.float64)
    if a.ndim != 2 or a.shape[1:] != (2,) or b.ndim != 2 or b.shape[1:] != (2,):
        raise ArgumentError(f"descend_routes needs starts and goals of shape [N, 2], got {a.shape} and {b.shape}")
    if a.shape != b.shape:
        raise ArgumentError(f"descend_routes needs as many starts as goals, got {len(a)} and {len(b)}")
    if not (isinstance(step, (int, float, np.floating)) and math.isfinite(step) and step > 0):
        raise ArgumentError(f"descend_routes needs step > 0 [m], got {step!r}")
    if not isinstance(max_steps, (int, np.integer)) or isinstance(max_steps, bool) or max_steps < 0:
        raise ArgumentError(f"descend_routes needs an integer max_steps >= 0, got {max_steps!r}")
    n = len(a)
    paths_a, paths_b = [[p.copy()] for p in a], [[p.copy()] for p in b]
    met = np.linalg.norm(a - b, axis=1) <= 2.0 * step
    stalled = np.zeros(n, bool)  # neither end could move in the last iteration
    dev = model.centre.device
    for _ in range(max_steps):
        live = np.nonzero(~met & ~stalled)[0]
        if live.size == 0:
            break
        x = torch.as_tensor(np.concatenate([a[live], b[live]]), dtype=torch.float32, device=dev)
        y = torch.as_tensor(np.concatenate([b[live], a[live]]), dtype=torch.float32, device=dev)
        _, g, _ = model.time_and_grad(x, y, goal_grad=False)
        g = g.detach().cpu().numpy().astype(np.float64)
        d = -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
        moved = np.zeros(len(live), bool)
        for end, pts, paths in ((0, a, paths_a), (1, b, paths_b)):
            nxt = pts[live] + step * d[end * len(live):(end + 1) * len(live)]
            # an end may not enter blocked space, but one that starts in it (a start beside a wall) may leave; no
            # end enters a wall
            ok = ~blocked(nxt) | blocked(pts[live]) if blocked is not None else np.ones(len(live), bool)
            if walls is not None:
                ok &= ~walls(nxt)
            moved |= ok
            for r, p in zip(live[ok], nxt[ok]):
                pts[r] = p
                paths[r].append(p.copy())
        stalled[live] = ~moved
        met[live] = np.linalg.norm(a[live] - b[live], axis=1) <= 2.0 * step
    routes = [np.concatenate([np.array(pa), np.array(pb[::-1])]) for pa, pb in zip(paths_a, paths_b)]
    return routes, met


def remove_loops(points: np.ndarray, radius: float) -> np.ndarray:
    """``points [J, 2]`` with every stretch that comes back within ``radius`` [m] of an earlier point cut out (from
    each kept point, on to the last later point within ``radius`` of it). An end of :func:`descend_routes` that
    stalls at a landmark oscillates about it, one step each way, until the other end arrives: this removes that."""
    points = np.asarray(points, np.float64)
    keep, i = [0], 0
    while i < len(points) - 1:
        near = np.nonzero(np.linalg.norm(points[i + 1:] - points[i], axis=1) <= radius)[0]
        i = i + 1 + (int(near[-1]) if near.size else 0)
        keep.append(i)
    return points[keep]


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """``points [J, 2]`` resampled at ``spacing`` [m] of arc length (first and last points kept)."""
    if not (isinstance(spacing, (int, float, np.floating)) and math.isfinite(spacing) and spacing > 0):
        raise ArgumentError(f"resample_polyline needs spacing > 0 [m], got {spacing!r}")
    points = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return points[:1].copy()
    at = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(at, s, points[:, 0]), np.interp(at, s, points[:, 1])], 1)


@dataclass
class Route:
    """One robot's route: ``points [J, 2]`` [m] from near the robot to its goal, ``remaining [J]`` [s] the route's
    time from each point to the goal under the field's speed, ``progress`` the index of the point the robot has
    reached, ``met`` whether the descent's two ends met (a landmark route's always do), ``age`` how many times
    :func:`follow_route` has kept it, ``via`` the landmark of a :func:`landmark_route`."""

    points: np.ndarray
    remaining: np.ndarray
    met: bool
    progress: int = 0
    age: int = 0  # follows since it was descended
    via: int | None = None  # the landmark of a landmark route (landmark_route), None for a descended one


_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))  # (dy, dx)


def descend_cells(times: np.ndarray, cell, passable: np.ndarray, free: np.ndarray | None = None
                  ) -> list[tuple[int, int]]:
    """Steepest descent of ``times [ny, nx]`` over 8-connected ``passable`` cells from ``cell`` ``(iy, ix)`` until no
    neighbour is lower: the cells ``[(iy, ix), ...]``. A walk that starts off ``passable`` (a robot beside a wall, in
    the footprint's band) may step on any lower ``free`` cell (default ``passable``) until it reaches a passable one,
    as :func:`descend_routes` lets an end leave blocked space. A diagonal step needs both cells beside it in the
    same mask (no corner is cut). On a grid solver's arrival times it ends at the source or, where the source lies
    off ``passable``, at a lowest passable cell next to it."""
    ny, nx = times.shape
    free = passable if free is None else free
    path = [(int(cell[0]), int(cell[1]))]
    for _ in range(ny * nx):
        y, x = path[-1]
        allowed = passable if passable[y, x] else free
        best, here = None, times[y, x]
        for dy, dx in _NEIGHBOURS:
            v, u = y + dy, x + dx
            if not (0 <= v < ny and 0 <= u < nx and allowed[v, u]):
                continue
            if dy and dx and not (allowed[y + dy, x] and allowed[y, x + dx]):
                continue
            if times[v, u] < here:
                best, here = (v, u), times[v, u]
        if best is None:
            return path
        path.append(best)
    return path


def landmark_route(model, grid, speed: np.ndarray, blocked: np.ndarray, start, goal, config: "RouteConfig",
                   tries: int = 4) -> Route | None:
    """A route from ``start`` to ``goal`` [m] through one of a landmark field's landmarks: the steepest descent
    (:func:`descend_cells`, kept out of the walls and ``blocked``) of the landmark's stored arrival times from both
    ends, which meet at its source (or in two neighbouring cells beside a source in the footprint's band), the
    start's half then the goal's reversed. The landmark is the one of least ``L_k(start) + L_k(goal)`` (the field's
    own bound ``U``) whose two descents end in the same or neighbouring cells, of the ``tries`` least; None if none
    does, or the field has no landmarks. Its remaining times are under ``speed``.

    Why: where the bidirectional descent's ends do not meet (a goal behind a wall whose door the network does not
    show), a robot planning on ``T(x, g)`` stood at the wall until its time ran out (terrain, 48-64 kg: README,
    "Landmark routes"); the landmark times are grid solutions (under ``s_eff`` where the planner re-solves them), so
    their descents always lead somewhere, and the route is an upper bound of the way, a detour at worst."""
    if not getattr(model, "uses_landmarks", False):
        return None
    times = (model.landmark_times * model.landmark_scale).detach().cpu().numpy().astype(np.float64)
    if times.shape[1:] != grid.shape:
        return None
    passable = grid.free & ~np.asarray(blocked, bool)
    ends = np.stack([np.asarray(start, np.float64)[:2], np.asarray(goal, np.float64)[:2]])
    cells = grid.cell_of(ends)[:, ::-1]  # (iy, ix)
    if ((cells < 0) | (cells >= np.array(grid.shape))).any():
        return None
    bound = times[:, cells[0, 0], cells[0, 1]] + times[:, cells[1, 0], cells[1, 1]]
    xs, ys = grid.cell_centers()
    for k in np.argsort(bound, kind="stable")[:tries]:
        half_a, half_b = (descend_cells(times[k], c, passable, grid.free) for c in cells)
        (ya, xa), (yb, xb) = half_a[-1], half_b[-1]
        if max(abs(ya - yb), abs(xa - xb)) > 1 or (ya != yb and xa != xb and not (grid.free[ya, xb]
                                                                                  or grid.free[yb, xa])):
            continue  # the walks end apart (or diagonally across a wall corner): not this landmark
        path = half_a + half_b[::-1][(ya, xa) == (yb, xb):]
        centres = np.array([(xs[x], ys[y]) for y, x in path])
        polyline = np.concatenate([ends[:1], centres, ends[1:]])
        route = route_along(polyline, grid, speed, config.spacing, met=True)
        route.via = int(k)
        return route
    return None


def route_along(polyline: np.ndarray, grid, speed: np.ndarray, spacing: float, met: bool) -> Route:
    """The :class:`Route` of ``polyline`` without its loops (:func:`remove_loops` within ``spacing``) resampled at
    ``spacing`` [m], its remaining times summed from the goal
    over the segments at ``speed [ny, nx]`` [m/s] (bilinear, at each segment's midpoint; floored at 1e-3 m/s)."""
    pts = resample_polyline(remove_loops(polyline, spacing), spacing)
    return Route(points=pts, remaining=remaining_times(pts, grid, speed), met=bool(met))


def remaining_times(points: np.ndarray, grid, speed: np.ndarray) -> np.ndarray:
    """``[J]`` [s]: the time along the polyline ``points [J, 2]`` [m] from each point to the last, over its segments
    at ``speed [ny, nx]`` [m/s] (bilinear, at each segment's midpoint; floored at 1e-3 m/s)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    mid = 0.5 * (points[1:] + points[:-1])
    s = np.maximum(grid.sample(np.asarray(speed, np.float64), mid), 1e-3) if len(mid) else np.zeros(0)
    return np.concatenate([np.cumsum((seg / s)[::-1])[::-1], [0.0]])


@dataclass(frozen=True)
class RouteConfig:
    """How a planner follows a field's route (see the module docstring).

    Attributes:
        step: descent step of each end [m].
        max_length: the descent's iterations, as the path one end could walk in them: a multiple of the start-goal
            distance plus 10 m [-] (``max_steps = ceil((max_length * distance + 10 m) / step)``; both ends walk).
        spacing: spacing of the route's points [m].
        window: how far ahead of the robot's progress the route's points are offered [m].
        stride: every how many route points one is offered as a waypoint.
        stray: distance from the route [m] beyond which it is descended again from the robot.
        end_allowance: how far a segment may run through blocked space from either end [m] (the planner's robot
            beside a wall, a goal in the footprint's band: :func:`segment_times`).
        retry: follows after which a route whose ends did not meet is descended again [-].
        keep_margin: ``m`` [-]: after a change of the field's speed, a robot keeps the route it follows (timed
            under the new speed) while its time to go ``t_kept <= (1 + m) t_new``, ``t_new`` that of the route
            descended on the new field (:func:`choose_route`, which has the other conditions; 0: the quicker of the
            two; None: always the new one).
        landmark_fallback: where the descent's ends do not meet, follow a landmark field's :func:`landmark_route`
            instead of the unmet descent (and ``T(x, g)``).
    """

    step: float = 0.1
    max_length: float = 3.0
    spacing: float = 0.1
    window: float = 3.0
    stride: int = 3
    stray: float = 0.75
    end_allowance: float = 0.3
    retry: int = 10
    keep_margin: float | None = 0.1
    landmark_fallback: bool = True

    def __post_init__(self):
        for name in ("step", "max_length", "spacing", "window", "stray", "end_allowance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
                    and v > 0):
                raise ArgumentError(f"RouteConfig.{name} must be a finite number > 0, got {v!r}")
        v = self.keep_margin
        if v is not None and not (isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
                                  and math.isfinite(v) and v >= 0):
            raise ArgumentError(f"RouteConfig.keep_margin must be a finite number >= 0 or None, got {v!r}")
        if not isinstance(self.landmark_fallback, (bool, np.bool_)):
            raise ArgumentError(f"RouteConfig.landmark_fallback must be True or False, got {self.landmark_fallback!r}")
        for name in ("stride", "retry"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ArgumentError(f"RouteConfig.{name} must be an integer >= 1, got {v!r}")

    def max_steps(self, start, goal) -> int:
        dist = float(np.linalg.norm(np.asarray(goal, np.float64) - np.asarray(start, np.float64)))
        return int(math.ceil((self.max_length * dist + 10.0) / self.step))


def window_end(route: Route, config: RouteConfig) -> int:
    """The index after the last route point within ``config.window`` [m] ahead of the robot's progress."""
    return min(len(route.points), route.progress + int(math.ceil(config.window / config.spacing)) + 1)


def advance(route: Route, position: np.ndarray, config: RouteConfig) -> float:
    """Move ``route.progress`` to the route point nearest ``position [2]`` [m] within the window ahead (never back);
    returns the distance [m] from ``position`` to the route's points from the old progress to the window's end."""
    j0, j1 = route.progress, window_end(route, config)
    d = np.linalg.norm(route.points[j0:j1] - np.asarray(position, np.float64)[:2], axis=1)
    route.progress = j0 + int(np.argmin(d))
    return float(d.min())


def segment_times(starts: np.ndarray, ends: np.ndarray, grid, speed: np.ndarray, blocked: np.ndarray,
                  spacing: float, end_allowance: float = 0.0) -> np.ndarray:
    """``[M, W]`` [s]: the time along the straight segment from each of ``starts [M, 2]`` to each of ``ends [W, 2]``
    [m] at the cell-constant ``speed [ny, nx]`` [m/s] (``int ds / s`` by the midpoint rule at about ``spacing``
    [m], the speed floored at 1e-3 m/s); ``inf`` where a sample lies in a non-free cell of ``grid``, off the grid,
    or in a ``blocked [ny, nx]`` cell, except, for ``blocked`` cells only, in a run of them from either end no longer
    than ``end_allowance`` [m] (a robot beside a wall, inside the band its footprint keeps its centre out of, may
    leave it; a longer run would cross the wall).
    One cell lookup serves the speed and the blocked test (the planner's cost stage runs this for every candidate
    and waypoint)."""
    if not (isinstance(spacing, (int, float, np.floating)) and math.isfinite(spacing) and spacing > 0):
        raise ArgumentError(f"segment_times needs spacing > 0 [m], got {spacing!r}")
    blocked = np.asarray(blocked, bool)
    if blocked.shape != tuple(grid.shape):
        raise ArgumentError(f"segment_times needs a blocked mask of the grid's shape {tuple(grid.shape)}, got "
                            f"{blocked.shape}")
    starts, ends = np.asarray(starts, np.float64), np.asarray(ends, np.float64)
    diff = ends[None] - starts[:, None]  # [M, W, 2]
    length = np.linalg.norm(diff, axis=-1)
    n = max(1, int(math.ceil(float(length.max(initial=0.0)) / spacing)))
    frac = (np.arange(n) + 0.5) / n
    ny, nx = blocked.shape
    o, h = np.asarray(grid.origin, np.float64), float(grid.resolution)
    u = (starts - o) / h  # cell coordinates, then per sample
    du = diff / h
    ix = np.floor(u[:, None, None, 0] + frac[None, None, :] * du[:, :, None, 0]).astype(np.int64)
    iy = np.floor(u[:, None, None, 1] + frac[None, None, :] * du[:, :, None, 1]).astype(np.int64)
    off = (ix < 0) | (ix >= nx) | (iy < 0) | (iy >= ny)
    flat = np.clip(iy, 0, ny - 1) * nx + np.clip(ix, 0, nx - 1)
    wall = off | ~grid.free.reshape(-1)[flat]
    band = blocked.reshape(-1)[flat] & ~wall
    t = length * (1.0 / np.maximum(np.asarray(speed, np.float64).reshape(-1)[flat], 1e-3)).mean(-1)
    if end_allowance > 0:
        within = frac[None, None] * length[..., None]  # [m] from the segment's start to each sample
        lead = np.logical_and.accumulate(band, axis=-1) & (within <= end_allowance)
        trail = np.logical_and.accumulate(band[..., ::-1], axis=-1)[..., ::-1] & (length[..., None] - within
                                                                                   <= end_allowance)
        band = band & ~lead & ~trail
    t[(wall | band).any(-1)] = np.inf
    return t


def waypoints(route: Route, config: RouteConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(points [W, 2] [m], remaining [W] [s])``: the route points a window ahead of its progress, every
    ``stride``-th, the route's last point (the goal) among them when it lies in the window."""
    j0, j1 = route.progress, window_end(route, config)
    idx = np.arange(j0 + config.stride, j1, config.stride)
    if j1 == len(route.points) and (idx.size == 0 or idx[-1] != j1 - 1):
        idx = np.append(idx, j1 - 1)
    if idx.size == 0:
        idx = np.array([j1 - 1])
    return route.points[idx], route.remaining[idx]


def route_time(route: Route, points: np.ndarray, grid, speed: np.ndarray, blocked: np.ndarray, config: RouteConfig,
               grad: bool = True):
    """``(T_route [M] [s], its gradient [M, 2] [s/m] or None)`` at ``points [M, 2]`` [m]: ``min_j t(x, p_j) + R_j``
    over the route's :func:`waypoints`, ``t`` the straight segment's time (:func:`segment_times` at the grid's
    resolution, under ``speed [ny, nx]`` [m/s], kept out of ``blocked [ny, nx]``). The gradient is that of the
    chosen segment's time at its mean speed (towards the waypoint; 0 where ``T_route`` is inf)."""
    wp, rem = waypoints(route, config)
    seg = segment_times(points, wp, grid, speed, blocked, grid.resolution, config.end_allowance)
    total = seg + rem[None]
    best = np.argmin(total, axis=1)
    rows = np.arange(len(points))
    t = total[rows, best]
    if not grad:
        return t, None
    diff = wp[best] - points
    dist = np.linalg.norm(diff, axis=1)
    ok = np.isfinite(t) & (dist > 0)
    g = np.zeros((len(points), 2))
    # d t / d x of |x - p| / v at the mean speed v = dist / t_seg: -(unit towards p) t_seg / dist
    g[ok] = -diff[ok] / dist[ok, None] * (seg[rows, best][ok] / dist[ok])[:, None]
    return t, g


def follow_route(model, grid, speed: np.ndarray, blocked: np.ndarray, start, goal, config: RouteConfig,
                 route: Route | None = None) -> Route:
    """``route`` advanced to ``start [2]`` [m], or a new route descended from ``start`` to ``goal`` [m] through
    ``model`` (:func:`descend_routes`: ends kept out of ``blocked [ny, nx]`` and out of the grid's non-free cells)
    with its remaining times under ``speed``: where there is none yet, ``start`` is more than ``config.stray`` from
    it, its time to go is inf from ``start`` (every waypoint out of reach: the robot would stop), or its ends did not
    meet and it has been kept ``config.retry`` times."""
    start = np.asarray(start, np.float64)[:2]
    if route is not None and advance(route, start, config) <= config.stray:
        route.age += 1
        if (route.met or route.age < config.retry) and np.isfinite(
                route_time(route, start[None], grid, speed, blocked, config, grad=False)[0][0]):
            return route
    walls = ~grid.free
    kept_out = walls | np.asarray(blocked, bool)
    lines, met = descend_routes(model, start[None], np.asarray(goal, np.float64)[None], config.step,
                                config.max_steps(start, goal),
                                blocked=lambda p: grid.cell_value(kept_out, p, outside=True),
                                walls=lambda p: grid.cell_value(walls, p, outside=True))
    if not met[0] and config.landmark_fallback:
        fallback = landmark_route(model, grid, speed, blocked, start, goal, config)
        if fallback is not None:
            return fallback
    return route_along(lines[0], grid, speed, config.spacing, met[0])


def choose_route(current: Route | None, descended: Route, position, grid, speed: np.ndarray, blocked: np.ndarray,
                 config: RouteConfig) -> Route:
    """The route a robot at ``position [2]`` [m] follows after its field moved to ``speed [ny, nx]`` [m/s]:
    ``current`` (its points as they were, their remaining times under ``speed``, advanced to ``position``) where its
    ends met, the robot is within ``config.stray`` of it, its time to go from ``position`` is finite, and either
    ``descended`` (the route descended on the new field) did not meet or ``current``'s time to go is at most ``1 +
    config.keep_margin`` times ``descended``'s; ``descended`` in every other case (and always where
    ``config.keep_margin`` is None). Why: from one update of the field to the next, the descent lands in one
    corridor or another, and a robot that turned with each stayed where it was (README, "Route hysteresis")."""
    if current is None or not current.met or config.keep_margin is None:
        return descended
    kept = Route(points=current.points, remaining=remaining_times(current.points, grid, speed), met=True,
                 progress=current.progress, via=current.via)
    position = np.asarray(position, np.float64)[:2]
    if advance(kept, position, config) > config.stray:
        return descended
    t_kept = route_time(kept, position[None], grid, speed, blocked, config, grad=False)[0][0]
    if not np.isfinite(t_kept):
        return descended
    if not descended.met:
        return kept
    t_new = route_time(descended, position[None], grid, speed, blocked, config, grad=False)[0][0]
    return kept if t_kept <= (1.0 + config.keep_margin) * t_new else descended
