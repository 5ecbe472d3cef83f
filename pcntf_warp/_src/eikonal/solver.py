"""Grid Eikonal solver: ``S(x) |grad T(x)| = 1`` with ``T = 0`` at the goal(s), on a scene grid.

Scheme (kernels in :mod:`kernels.eikonal`): the Godunov upwind discretisation of fast marching, first or
second order, plus a straight-path candidate from nearby convex obstacle corners (:mod:`.corners`), solved by
*tiled fast sweeping*. The grid is cut into square tiles; a tile is swept with Gauss-Seidel in alternating
orders until it is at the scheme's fixed point given its neighbours, and becomes pending again only when a
neighbour changed a cell it reads. Pending tiles are processed in windows of arrival time (delta-stepping at
tile granularity, so tiles are swept roughly when the front reaches them), one colour of a 2 x 2 tile
colouring at a time (tiles of one colour share no stencil), split over CPU threads; the solve stops when no
tile is pending. Only the tiles the front is passing through cost work, so obstacles that bend the
characteristics many times (mazes) cost extra visits of the tiles involved rather than extra sweeps of the
whole grid. Results do not depend on the thread count.

Near each goal, cells within a few cells (and closer to the goal than to any blocked cell) are set to the
straight-ray time (slowness integrated along the segment to the goal) and frozen, so the first rings of cells
are not where the largest error is made.

Unreachable cells (obstacles, unknown space, blocked cells, free cells cut off from every goal) hold ``inf``.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError
from ..runtime import default_threads, init_warp, resolve_device, run_sharded
from ..scenes.grid import SceneGrid
from .corners import corner_fans
from .speed import check_speed, passable_mask, unit_speed

#: Ghost cells on each side of the padded device grids (must match ``kernels.eikonal.PAD``).
PAD = 2


@dataclass(frozen=True)
class EikonalConfig:
    """Settings of :func:`solve_eikonal`.

    Attributes:
        order: 1 (first-order upwind) or 2 (second-order one-sided differences where the upwind data allow,
            as in second-order fast marching; several times more accurate at the same cost, see the benchmark).
        tol: a cell counts as changed when it moves by more than ``tol`` times its own crossing time ``h / S``;
            changes below that neither keep a tile pending nor wake its neighbours.
        tile: tile edge [cells]; tiles are the unit of scheduling and of thread parallelism.
        max_sweeps: Gauss-Seidel sweeps per tile visit before the tile is left pending.
        init_radius: radius [cells] of the disc around each goal set to the exact straight-ray time.
        corner_radius: radius [cells] of the fans around convex obstacle corners whose cells may also take
            the straight path from the corner (:mod:`.corners`): about five times lower error around
            obstacles; 0 turns it off, which is faster in dense clutter (a noisy occupancy map has corners
            everywhere: up to ~3x the solve time there).
        window: tiles are processed in windows of arrival time this many tiles' crossing time (at the
            highest speed) wide; smaller windows waste fewer tile visits on provisional values, larger ones
            give the threads more tiles at once.
        threads: CPU threads (``None``: :func:`default_threads`); ignored on CUDA.
        max_rounds: cap on scheduling rounds (``None``: generous, proportional to the tile count); a solve
            that hits it warns and reports ``converged = False``.
    """

    order: int = 2
    tol: float = 1e-3
    tile: int = 32
    max_sweeps: int = 8
    init_radius: float = 8.0
    corner_radius: float = 3.0
    window: float = 2.0
    threads: int | None = None
    max_rounds: int | None = None

    def __post_init__(self):
        if self.order not in (1, 2):
            raise ArgumentError(f"EikonalConfig.order must be 1 or 2, got {self.order!r}")
        if not (math.isfinite(self.tol) and self.tol >= 0.0):
            raise ArgumentError(f"EikonalConfig.tol must be >= 0, got {self.tol!r}")
        if not (math.isfinite(self.corner_radius) and self.corner_radius >= 0.0):
            raise ArgumentError(f"EikonalConfig.corner_radius must be >= 0 cells, got {self.corner_radius!r}")
        # Tiles must be larger than any stencil (second order, corner fans) so only neighbouring tiles interact.
        min_tile = max(4, int(math.ceil(self.corner_radius)) + 3)
        if int(self.tile) != self.tile or self.tile < min_tile:
            raise ArgumentError(f"EikonalConfig.tile must be an integer >= {min_tile} cells "
                                f"(4, and corner_radius + 3), got {self.tile!r}")
        if int(self.max_sweeps) != self.max_sweeps or self.max_sweeps < 1:
            raise ArgumentError(f"EikonalConfig.max_sweeps must be an integer >= 1, got {self.max_sweeps!r}")
        if not (math.isfinite(self.init_radius) and self.init_radius >= 0.0):
            raise ArgumentError(f"EikonalConfig.init_radius must be >= 0 cells, got {self.init_radius!r}")
        if not (math.isfinite(self.window) and self.window > 0.0):
            raise ArgumentError(f"EikonalConfig.window must be > 0 tiles, got {self.window!r}")
        if self.threads is not None and (int(self.threads) != self.threads or self.threads < 1):
            raise ArgumentError(f"EikonalConfig.threads must be an integer >= 1 or None, got {self.threads!r}")


@dataclass(frozen=True)
class GridLayout:
    """How a ``[ny, nx]`` scene grid maps to the padded flat device arrays and to tiles."""

    nx: int
    ny: int
    tile: int

    @property
    def stride(self) -> int:
        return self.nx + 2 * PAD

    @property
    def padded_shape(self) -> tuple[int, int]:
        return self.ny + 2 * PAD, self.nx + 2 * PAD

    @property
    def tiles_x(self) -> int:
        return -(-self.nx // self.tile)

    @property
    def tiles_y(self) -> int:
        return -(-self.ny // self.tile)

    def flat_index(self, iy, ix):
        """Padded flat index of cells ``[iy, ix]``."""
        return (np.asarray(iy) + PAD) * self.stride + np.asarray(ix) + PAD


@dataclass
class SolveStats:
    """What a solve cost: wall time [ms], scheduling rounds, tile visits, cell updates (sweeps times tile cells,
    an upper bound), and whether it converged."""

    ms: float = 0.0
    rounds: int = 0
    tile_visits: int = 0
    cell_updates: int = 0
    converged: bool = True
    threads: int = 1


@dataclass
class EikonalSolution:
    """A solved arrival-time field and what it was solved from.

    ``T`` [s] is float32 ``[ny, nx]`` (``inf`` where unreachable); ``speed`` [m/s] the speed grid used;
    ``goals`` [m] the ``[k, 2]`` goal points. The padded device arrays ``t_dev`` and ``cost_dev`` back the
    queries (:mod:`.query`) and the adjoint (:mod:`.adjoint`).
    """

    grid: SceneGrid
    goals: np.ndarray
    speed: np.ndarray
    passable: np.ndarray
    config: EikonalConfig
    device: str
    layout: GridLayout
    t_dev: object
    cost_dev: object
    fans_dev: object  # kernels.eikonal.CornerFans on the device
    exact: ExactStart
    stats: SolveStats = field(default_factory=SolveStats)

    @property
    def T(self) -> np.ndarray:
        """Arrival time [s], float32 ``[ny, nx]``, ``inf`` in unreachable cells."""
        return np.ascontiguousarray(self.t_dev.numpy().reshape(self.layout.padded_shape)[PAD:-PAD, PAD:-PAD])

    @property
    def reachable(self) -> np.ndarray:
        """Boolean ``[ny, nx]`` mask of cells with finite ``T``."""
        return np.isfinite(self.T)


def as_goals(goal) -> np.ndarray:
    """Goal point(s) as a float64 ``[k, 2]`` array of world coordinates [m]; raise on a malformed value."""
    try:
        goals = np.asarray(goal, dtype=np.float64)
    except (TypeError, ValueError):
        raise ArgumentError(f"goal must be a point (x, y) [m] or an array of points [k, 2], got {goal!r}") from None
    if goals.ndim == 1:
        goals = goals[None, :]
    if goals.ndim != 2 or goals.shape[1] != 2 or goals.shape[0] == 0:
        raise ArgumentError(f"goal must be a point (x, y) [m] or an array of points [k, 2], got shape {goals.shape}")
    if not np.isfinite(goals).all():
        raise ArgumentError(f"goal coordinates must be finite, got {goals.tolist()}")
    return goals


def _check_goals(grid: SceneGrid, goals: np.ndarray, passable: np.ndarray) -> np.ndarray:
    """Cells ``[k, 2] (ix, iy)`` of the goals, which must lie inside the grid in passable cells."""
    cells = grid.cell_of(goals)
    ny, nx = grid.shape
    for g, (ix, iy) in zip(goals, cells):
        x0, y0 = grid.origin
        if not (0 <= ix < nx and 0 <= iy < ny):
            raise ArgumentError(
                f"goal ({g[0]:.3f}, {g[1]:.3f}) m lies outside the grid, which spans "
                f"x in [{x0:.3f}, {x0 + nx * grid.resolution:.3f}) and "
                f"y in [{y0:.3f}, {y0 + ny * grid.resolution:.3f}) m"
            )
        if not passable[iy, ix]:
            what = {1: "an obstacle", -1: "unknown space"}.get(int(grid.occupancy[iy, ix]), "a blocked cell")
            raise ArgumentError(f"goal ({g[0]:.3f}, {g[1]:.3f}) m lies in {what} (cell [iy={iy}, ix={ix}]); "
                                "it must be in free space")
    return cells


@dataclass(frozen=True)
class ExactStart:
    """The frozen cells near the goals and how their times depend on the speed grid.

    ``T[i] = sum_j weight[j] / S[ray_cell[j]]`` over the entries ``j`` with ``ray_owner[j] == i``: the travel
    time along the straight segment from the goal, integrated over the cells it crosses (sampled every quarter
    cell or finer). Cells are given as padded flat indices (see :class:`GridLayout`).
    """

    cells: np.ndarray  # [m] frozen cells
    times: np.ndarray  # [m] their times [s]
    ray_owner: np.ndarray  # [E] index into cells
    ray_cell: np.ndarray  # [E] cell a ray sample falls in
    ray_weight: np.ndarray  # [E] length [m] the sample stands for


def _exact_start(grid: SceneGrid, goals, cells, speed, passable, radius_cells: float, layout: GridLayout) -> ExactStart:
    """Frozen cells near the goals with their straight-ray arrival times.

    Around each goal, a cell is initialised when its centre is within ``radius_cells`` cells of the goal *and*
    closer to it than the nearest non-passable cell and the grid border, so that the straight segment to the
    goal is free; the goal's own cell always is. The time is the integral of slowness along that segment over
    the solver's own piecewise-constant speed model (midpoint samples, at most a quarter cell apart): exact
    where the speed is uniform, and still continuous and differentiable in the speed grid when it is not
    (the disc depends on the geometry only). Where discs overlap the earliest goal wins.
    """
    ny, nx = grid.shape
    h = grid.resolution
    reach = int(math.ceil(radius_cells)) + 1
    samples = max(2, int(math.ceil(4.0 * max(radius_cells, 1.0))))
    t_mid = (np.arange(samples) + 0.5) / samples
    found = []  # per goal: (flat cells, times, sample cells [n, samples], segment lengths)
    for g, (gx, gy) in zip(goals, cells):
        lo_x, hi_x = max(gx - reach, 0), min(gx + reach + 1, nx)
        lo_y, hi_y = max(gy - reach, 0), min(gy + reach + 1, ny)
        iy, ix = np.mgrid[lo_y:hi_y, lo_x:hi_x]
        x0 = grid.origin[0] + ix * h
        y0 = grid.origin[1] + iy * h
        # Distance from the goal to each cell's square (0 inside it).
        dx = np.maximum(np.maximum(x0 - g[0], g[0] - (x0 + h)), 0.0)
        dy = np.maximum(np.maximum(y0 - g[1], g[1] - (y0 + h)), 0.0)
        blocked = ~passable[lo_y:hi_y, lo_x:hi_x]
        clearance = np.hypot(dx, dy)[blocked].min() if blocked.any() else np.inf
        border = min(g[0] - grid.origin[0], grid.origin[0] + nx * h - g[0],  # the grid border is a wall too
                     g[1] - grid.origin[1], grid.origin[1] + ny * h - g[1])
        radius = min(radius_cells * h, clearance, border)
        cx = grid.origin[0] + (ix + 0.5) * h
        cy = grid.origin[1] + (iy + 0.5) * h
        dist = np.hypot(cx - g[0], cy - g[1])
        take = ((dist <= radius) & ~blocked) | ((iy == gy) & (ix == gx))
        iy, ix, cx, cy, dist = iy[take], ix[take], cx[take], cy[take], dist[take]
        px = g[0] + t_mid[None, :] * (cx - g[0])[:, None]
        py = g[1] + t_mid[None, :] * (cy - g[1])[:, None]
        sx = np.clip(np.floor((px - grid.origin[0]) / h).astype(np.int64), 0, nx - 1)
        sy = np.clip(np.floor((py - grid.origin[1]) / h).astype(np.int64), 0, ny - 1)
        times = (dist / samples) * (1.0 / speed[sy, sx].astype(np.float64)).sum(axis=1)
        found.append((layout.flat_index(iy, ix), times, layout.flat_index(sy, sx), dist / samples))
    flat = np.concatenate([f[0] for f in found])
    times = np.concatenate([f[1] for f in found])
    ray_cells = np.concatenate([f[2] for f in found])
    seg = np.concatenate([f[3] for f in found])
    order = np.lexsort((times, flat))  # per cell, earliest first
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]
    return ExactStart(
        cells=flat[first], times=times[first].astype(np.float32),
        ray_owner=np.repeat(np.arange(first.size), samples), ray_cell=ray_cells[first].ravel(),
        ray_weight=np.repeat(seg[first], samples),
    )


def _load_kernels(device: str):
    """Import the kernel module and compile it for ``device`` (before any threads launch from it)."""
    wp = init_warp()
    from kernels import eikonal as K

    wp.load_module(K, device=device)
    return K


class _TileScheduler:
    """Runs :func:`kernels.eikonal.sweep_tiles` over the pending tiles in rough arrival-time order.

    Each step takes the tiles of one colour of a 2 x 2 tile colouring (same-colour tiles are two tiles apart
    and share no stencil) whose wake time is within ``window`` of the earliest pending wake time, and splits
    them over the threads. Processing tiles in time windows (delta-stepping over tiles) keeps a tile from
    being swept before the front that feeds it has arrived, which would push provisional, too-late values
    ahead of the front and cost a second pass over everything downstream.
    """

    COLOURS = 4

    def __init__(self, K, layout: GridLayout, fields: list, config: EikonalConfig, device: str, threads: int,
                 window: float):
        wp = init_warp()
        self.wp, self.K, self.layout, self.device = wp, K, layout, device
        self.threads, self.window = threads, window
        n_tiles = layout.tiles_x * layout.tiles_y
        ty, tx = np.divmod(np.arange(n_tiles, dtype=np.int32), layout.tiles_x)
        colour = (tx % 2) + 2 * (ty % 2)
        self.by_colour = [np.flatnonzero(colour == c).astype(np.int32) for c in range(self.COLOURS)]
        # Why and from when each tile is pending ([kernels.eikonal.WAKE_SLOTS, tiles], inf = not pending).
        self.wake = wp.full((9, n_tiles), np.inf, dtype=wp.float32, device=device)
        self.tile_list = wp.zeros(n_tiles, dtype=wp.int32, device=device)
        self.sweeps = wp.zeros(n_tiles, dtype=wp.int32, device=device)
        sweep = K.TileSweep()
        sweep.nx, sweep.ny, sweep.stride, sweep.tile = layout.nx, layout.ny, layout.stride, layout.tile
        sweep.tiles_x, sweep.tiles_y = layout.tiles_x, layout.tiles_y
        sweep.order, sweep.tol, sweep.max_sweeps = int(config.order), float(config.tol), int(config.max_sweeps)
        self.args = [*fields, self.tile_list, 0, self.wake, self.sweeps, sweep]
        self.on_cpu = device == "cpu"
        self._local = threading.local()

    def _launch(self, start: int, count: int):
        # One recorded launch per thread: re-setting two parameters is much cheaper than wp.launch.
        cmd = getattr(self._local, "cmd", None)
        if cmd is None:
            cmd = self.wp.launch(self.K.sweep_tiles, dim=max(count, 1), inputs=self.args, device=self.device,
                                 record_cmd=True)
            self._local.cmd = cmd
        cmd.set_param_by_name("offset", start)
        cmd.set_dim(count)
        cmd.launch()

    def wake_tiles(self, tile_ids: np.ndarray, times: np.ndarray):
        """Make ``tile_ids`` pending from ``times`` [s] (as if they had woken themselves)."""
        view = self.wake.numpy()
        np.minimum.at(view[0], tile_ids, times)
        if not self.on_cpu:
            self.wake.assign(view)

    def run(self, max_rounds: int) -> tuple[int, int, bool]:
        """Process pending tiles until none is left; return ``(rounds, tile_visits, converged)``."""
        rounds = visits = 0
        colour = 0
        while rounds < max_rounds:
            due = np.minimum.reduce(self.wake.numpy(), axis=0)  # a view on CPU, a copy on CUDA
            first = due.min()
            if first == np.inf:
                return rounds, visits, True
            candidates = self.by_colour[colour]
            ids = candidates[due[candidates] <= first + self.window]
            colour = (colour + 1) % self.COLOURS
            if ids.size == 0:
                continue
            if self.on_cpu:
                self.tile_list.numpy()[: ids.size] = ids
            else:
                self.tile_list.assign(np.concatenate([ids, np.zeros(self.tile_list.shape[0] - ids.size, np.int32)]))
            # A thread hand-off costs about as much as sweeping a tile: split only rounds with work for all.
            threads = self.threads if ids.size >= 2 * self.threads else 1
            run_sharded(self._launch, int(ids.size), self.device, threads)
            rounds += 1
            visits += int(ids.size)
        return rounds, visits, False


def solve_eikonal(
    grid: SceneGrid,
    goal,
    speed=None,
    *,
    blocked=None,
    config: EikonalConfig | None = None,
    device="cpu",
) -> EikonalSolution:
    """Solve ``S(x) |grad T(x)| = 1``, ``T(goal) = 0`` on the scene grid.

    Args:
        grid: the scene grid; obstacle and unknown cells are never entered.
        goal: goal point ``(x, y)`` [m] or ``[k, 2]`` goal points (``T`` is the time to the nearest one).
        speed: speed grid [m/s] ``[ny, nx]`` (e.g. :func:`geometric_speed` or a physics-conditioned
            ``s_eff``), finite and > 0 in every passable cell; ``None`` means :func:`unit_speed`.
        blocked: optional boolean ``[ny, nx]`` mask of free cells to exclude too (e.g.
            :func:`footprint_blocked` for inflated obstacles).
        config: solver settings (:class:`EikonalConfig`).
        device: ``"cpu"`` or ``"cuda:N"``.

    Returns:
        The :class:`EikonalSolution`; its ``T`` [s] is ``inf`` in every unreachable cell.

    Raises:
        ArgumentError: on a goal outside the grid or not in free space, a speed grid of the wrong shape, or a
            speed that is not finite and > 0 somewhere in free space.
    """
    config = config or EikonalConfig()
    device = resolve_device(device)
    passable = passable_mask(grid, blocked)
    speed = check_speed(grid, unit_speed(grid) if speed is None else speed, passable)
    goals = as_goals(goal)
    cells = _check_goals(grid, goals, passable)
    start = time.perf_counter()

    ny, nx = grid.shape
    h = float(grid.resolution)
    layout = GridLayout(nx=nx, ny=ny, tile=int(config.tile))
    # Padded host arrays, filled in place (ghost cells: inf).
    cost_pad = np.full(layout.padded_shape, np.inf, dtype=np.float32)
    t_pad = np.full(layout.padded_shape, np.inf, dtype=np.float32)
    np.divide(h, speed, out=cost_pad[PAD:-PAD, PAD:-PAD], where=passable)

    exact = _exact_start(grid, goals, cells, speed, passable, config.init_radius, layout)
    t_pad.ravel()[exact.cells] = exact.times
    cost_pad.ravel()[exact.cells] *= -1.0  # a negative crossing time marks a frozen cell

    wp = init_warp()
    K = _load_kernels(device)
    fans = corner_fans(passable, float(config.corner_radius), layout.tile, PAD)
    # On the CPU, Warp can use the host arrays in place; read-only ones may be shared with the fan cache.
    copy = device != "cpu"
    t_dev = wp.array(t_pad.ravel(), dtype=wp.float32, device=device, copy=copy)
    cost_dev = wp.array(cost_pad.ravel(), dtype=wp.float32, device=device, copy=copy)
    fans_dev = K.CornerFans()  # the host's CornerFans on the device
    fans_dev.fan = wp.array(fans.fan, dtype=wp.int32, device=device, copy=copy)
    fans_dev.fan_corner = wp.array(fans.fan_corner, dtype=wp.int32, device=device, copy=copy)
    fans_dev.fan_dist = wp.array(fans.fan_dist, dtype=wp.float32, device=device, copy=copy)
    fans_dev.corners = wp.array(fans.corners, dtype=wp.int32, device=device, copy=copy)
    fans_dev.corner_wake = wp.array(fans.corner_wake, dtype=wp.uint8, device=device, copy=copy)

    threads = 1 if device != "cpu" else int(config.threads or default_threads())
    # The scheduling window: the time to cross config.window tiles at the highest speed.
    window = float(config.window * layout.tile * h / speed[passable].max())
    scheduler = _TileScheduler(K, layout, [t_dev, cost_dev, fans_dev], config, device, threads,
                               window)
    # The tiles holding the frozen cells, and their eight neighbours, which may read them.
    fy, fx = np.divmod(exact.cells, layout.stride)
    fy, fx = fy - PAD, fx - PAD
    t_of = (fy // layout.tile) * layout.tiles_x + fx // layout.tile
    tyy, txx = np.divmod(np.unique(t_of), layout.tiles_x)
    seeds = [np.unique(t_of)]
    for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)):
        ok = (tyy + dy >= 0) & (tyy + dy < layout.tiles_y) & (txx + dx >= 0) & (txx + dx < layout.tiles_x)
        seeds.append((tyy[ok] + dy) * layout.tiles_x + txx[ok] + dx)
    seeds = np.concatenate(seeds)
    scheduler.wake_tiles(seeds, np.zeros(seeds.size))

    n_tiles = layout.tiles_x * layout.tiles_y
    max_rounds = config.max_rounds or 64 * n_tiles + 1000
    rounds, visits, converged = scheduler.run(max_rounds)
    wp.synchronize_device(device)
    if not converged:
        warnings.warn(f"Eikonal solve stopped after {rounds} rounds without converging (EikonalConfig.max_rounds)",
                      RuntimeWarning, stacklevel=2)
    stats = SolveStats(ms=(time.perf_counter() - start) * 1e3, rounds=rounds, tile_visits=visits,
                       cell_updates=int(scheduler.sweeps.numpy().astype(np.int64).sum()) * layout.tile**2,
                       converged=converged, threads=threads)
    return EikonalSolution(
        grid=grid, goals=goals, speed=speed, passable=passable, config=config, device=device, layout=layout,
        t_dev=t_dev, cost_dev=cost_dev, fans_dev=fans_dev,
        exact=exact, stats=stats,
    )
