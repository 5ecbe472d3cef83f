"""Grid Eikonal solver: ``S(x) |grad T(x)| = 1`` with ``T = 0`` at the goal(s), on a scene grid.

Scheme (kernels in :mod:`kernels.eikonal`): the Godunov upwind discretisation of fast marching, first or
second order, solved by *tiled fast sweeping*. The grid is cut into square tiles; a tile is swept with
Gauss-Seidel in the four alternating orders until it is at the scheme's fixed point given its neighbours, and a
tile becomes pending again only when a neighbour changed a cell it reads. Pending tiles are processed one
checkerboard colour at a time (tiles of one colour share no stencil), split over CPU threads; the solve stops
when no tile is pending. This is the block variant of the fast iterative method with sweeping inside blocks:
only the tiles the front is passing through cost work, so obstacles that bend the characteristics many times
(mazes) need extra visits of the tiles involved rather than extra sweeps of the whole grid.

Near each goal, cells within a few cells (and closer to the goal than to any blocked cell) are set to the
exact straight-line time ``|x - g| (1/S(x) + 1/S(g)) / 2`` and frozen, so the first ring of cells is not
where the largest error is made.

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
        init_radius: radius [cells] of the disc around each goal set to the exact straight-line time.
        threads: CPU threads (``None``: :func:`default_threads`); ignored on CUDA.
        max_rounds: cap on scheduling rounds (``None``: generous, proportional to the tile count); a solve
            that hits it warns and reports ``converged = False``.
    """

    order: int = 2
    tol: float = 1e-3
    tile: int = 32
    max_sweeps: int = 8
    init_radius: float = 4.0
    threads: int | None = None
    max_rounds: int | None = None

    def __post_init__(self):
        if self.order not in (1, 2):
            raise ArgumentError(f"EikonalConfig.order must be 1 or 2, got {self.order!r}")
        if not (math.isfinite(self.tol) and self.tol >= 0.0):
            raise ArgumentError(f"EikonalConfig.tol must be >= 0, got {self.tol!r}")
        if int(self.tile) != self.tile or self.tile < 4:
            raise ArgumentError(f"EikonalConfig.tile must be an integer >= 4 cells, got {self.tile!r}")
        if int(self.max_sweeps) != self.max_sweeps or self.max_sweeps < 1:
            raise ArgumentError(f"EikonalConfig.max_sweeps must be an integer >= 1, got {self.max_sweeps!r}")
        if not (math.isfinite(self.init_radius) and self.init_radius >= 0.0):
            raise ArgumentError(f"EikonalConfig.init_radius must be >= 0 cells, got {self.init_radius!r}")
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

    def pad(self, array: np.ndarray, fill: float) -> np.ndarray:
        """``array [ny, nx]`` embedded in a padded ``[ny + 2 PAD, nx + 2 PAD]`` float32 array filled with ``fill``."""
        out = np.full(self.padded_shape, fill, dtype=np.float32)
        out[PAD:-PAD, PAD:-PAD] = array
        return out

    def flat_index(self, iy, ix):
        """Padded flat index of cells ``[iy, ix]``."""
        return (np.asarray(iy) + PAD) * self.stride + np.asarray(ix) + PAD


@dataclass
class SolveStats:
    """What a solve cost: wall time [ms], scheduling rounds, tile visits, and whether it converged."""

    ms: float = 0.0
    rounds: int = 0
    tile_visits: int = 0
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
    frozen_cells: np.ndarray  # [m] padded flat indices of the exactly initialised cells
    frozen_goal_cells: np.ndarray  # [m] padded flat index of the goal cell each frozen cell was set from
    stats: SolveStats = field(default_factory=SolveStats)

    @property
    def T(self) -> np.ndarray:
        """Arrival time [s], float32 ``[ny, nx]``, ``inf`` in unreachable cells."""
        return np.ascontiguousarray(self.t_dev.numpy().reshape(self.layout.padded_shape)[PAD:-PAD, PAD:-PAD])

    @property
    def reachable(self) -> np.ndarray:
        """Boolean ``[ny, nx]`` mask of cells with finite ``T``."""
        return np.isfinite(self.T)


def as_goals(grid: SceneGrid, goal) -> np.ndarray:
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
                f"x in [{x0:.3f}, {x0 + nx * grid.resolution:.3f}) and y in [{y0:.3f}, {y0 + ny * grid.resolution:.3f}) m"
            )
        if not passable[iy, ix]:
            what = {1: "an obstacle", -1: "unknown space"}.get(int(grid.occupancy[iy, ix]), "a blocked cell")
            raise ArgumentError(f"goal ({g[0]:.3f}, {g[1]:.3f}) m lies in {what} (cell [iy={iy}, ix={ix}]); "
                                "it must be in free space")
    return cells


def _exact_initialisation(grid: SceneGrid, goals, cells, speed, passable, radius_cells: float):
    """Frozen cells near the goals with their straight-line arrival times.

    Around each goal, a cell is initialised when its centre is within ``radius_cells`` cells of the goal *and*
    within the goal's clearance (the distance to the nearest non-passable cell or the grid border), so that the
    straight segment to the goal is free; the goal's own cell always is. The time along the segment uses the
    trapezoid rule on slowness, ``|x - g| (1/S(x) + 1/S(g)) / 2``. Where discs overlap the earliest goal wins.

    Returns ``(iy, ix, T, goal_iy, goal_ix)`` arrays over the frozen cells.
    """
    ny, nx = grid.shape
    h = grid.resolution
    best: dict[tuple[int, int], tuple[float, int, int]] = {}
    reach = int(math.ceil(radius_cells)) + 1
    for g, (gx, gy) in zip(goals, cells):
        lo_x, hi_x = max(gx - reach, 0), min(gx + reach + 1, nx)
        lo_y, hi_y = max(gy - reach, 0), min(gy + reach + 1, ny)
        iy, ix = np.mgrid[lo_y:hi_y, lo_x:hi_x]
        x0 = grid.origin[0] + ix * h
        y0 = grid.origin[1] + iy * h
        # Distance from the goal to each cell's square (0 inside it).
        dx = np.maximum(np.maximum(x0 - g[0], g[0] - (x0 + h)), 0.0)
        dy = np.maximum(np.maximum(y0 - g[1], g[1] - (y0 + h)), 0.0)
        box_dist = np.hypot(dx, dy)
        blocked = ~passable[lo_y:hi_y, lo_x:hi_x]
        clearance = box_dist[blocked].min() if blocked.any() else np.inf
        # The grid border is a wall too.
        border = min(g[0] - grid.origin[0], grid.origin[0] + nx * h - g[0],
                     g[1] - grid.origin[1], grid.origin[1] + ny * h - g[1])
        radius = min(radius_cells * h, clearance, border)
        cx = grid.origin[0] + (ix + 0.5) * h
        cy = grid.origin[1] + (iy + 0.5) * h
        dist = np.hypot(cx - g[0], cy - g[1])
        take = ((dist <= radius) & ~blocked) | ((iy == gy) & (ix == gx))
        s_goal = float(speed[gy, gx])
        for jy, jx, d in zip(iy[take], ix[take], dist[take]):
            t = d * 0.5 * (1.0 / float(speed[jy, jx]) + 1.0 / s_goal)
            key = (int(jy), int(jx))
            if key not in best or t < best[key][0]:
                best[key] = (t, int(gy), int(gx))
    keys = list(best)
    return (
        np.array([k[0] for k in keys], dtype=np.int64),
        np.array([k[1] for k in keys], dtype=np.int64),
        np.array([best[k][0] for k in keys], dtype=np.float32),
        np.array([best[k][1] for k in keys], dtype=np.int64),
        np.array([best[k][2] for k in keys], dtype=np.int64),
    )


def _load_kernels(device: str):
    """Import the kernel module and compile it for ``device`` (before any threads launch from it)."""
    wp = init_warp()
    from kernels import eikonal as K

    wp.load_module(K, device=device)
    return K


class _TileScheduler:
    """Runs :func:`kernels.eikonal.sweep_tiles` over pending tiles, one checkerboard colour at a time."""

    def __init__(self, K, layout: GridLayout, t_dev, cost_dev, config: EikonalConfig, device: str, threads: int):
        wp = init_warp()
        self.wp, self.K, self.layout, self.device = wp, K, layout, device
        self.threads = threads
        n_tiles = layout.tiles_x * layout.tiles_y
        ty, tx = np.divmod(np.arange(n_tiles, dtype=np.int32), layout.tiles_x)
        colour = (tx + ty) % 2
        self.by_colour = [np.flatnonzero(colour == c).astype(np.int32) for c in (0, 1)]
        # Why each tile is pending (kernels.eikonal.sweep_tiles); a row of 8 bytes reads as one uint64.
        self.wake = wp.zeros((n_tiles, 8), dtype=wp.uint8, device=device)
        self.tile_list = wp.zeros(n_tiles, dtype=wp.int32, device=device)
        self.args = [
            t_dev, cost_dev, self.tile_list, 0, self.wake, layout.nx, layout.ny, layout.stride, layout.tile,
            layout.tiles_x, layout.tiles_y, int(config.order), float(config.tol), int(config.max_sweeps),
        ]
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

    def wake_tiles(self, tile_ids: np.ndarray):
        """Make ``tile_ids`` pending (as if they had woken themselves)."""
        view = self.wake.numpy()
        view[tile_ids, 0] = 1
        if not self.on_cpu:
            self.wake.assign(view)

    def run(self, max_rounds: int) -> tuple[int, int, bool]:
        """Process pending tiles until none is left; return ``(rounds, tile_visits, converged)``."""
        rounds = visits = idle = 0
        colour = 0
        while rounds < max_rounds:
            pending = self.wake.numpy().view(np.uint64)[:, 0]  # a view on CPU, a copy on CUDA
            candidates = self.by_colour[colour]
            ids = candidates[pending[candidates] != 0]
            colour ^= 1
            if ids.size == 0:
                idle += 1
                if idle == 2:  # neither colour has work: converged
                    return rounds, visits, True
                continue
            idle = 0
            if self.on_cpu:
                self.tile_list.numpy()[: ids.size] = ids
            else:
                self.tile_list.assign(np.concatenate([ids, np.zeros(self.tile_list.shape[0] - ids.size, np.int32)]))
            run_sharded(self._launch, int(ids.size), self.device, self.threads)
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
    goals = as_goals(grid, goal)
    cells = _check_goals(grid, goals, passable)
    start = time.perf_counter()

    ny, nx = grid.shape
    h = float(grid.resolution)
    layout = GridLayout(nx=nx, ny=ny, tile=int(config.tile))
    cost = np.full(grid.shape, np.inf, dtype=np.float32)
    np.divide(h, speed, out=cost, where=passable)
    t0 = np.full(grid.shape, np.inf, dtype=np.float32)

    fy, fx, ft, gy, gx = _exact_initialisation(grid, goals, cells, speed, passable, config.init_radius)
    t0[fy, fx] = ft
    cost[fy, fx] = -cost[fy, fx]  # negative crossing time marks a frozen cell

    wp = init_warp()
    K = _load_kernels(device)
    t_dev = wp.array(layout.pad(t0, np.inf).ravel(), dtype=wp.float32, device=device)
    cost_dev = wp.array(layout.pad(cost, np.inf).ravel(), dtype=wp.float32, device=device)

    threads = 1 if device != "cpu" else int(config.threads or default_threads())
    scheduler = _TileScheduler(K, layout, t_dev, cost_dev, config, device, threads)
    # The tiles holding the frozen cells, and their neighbours, which read them.
    t_of = (fy // layout.tile) * layout.tiles_x + fx // layout.tile
    tyy, txx = np.divmod(np.unique(t_of), layout.tiles_x)
    seeds = [np.unique(t_of)]
    for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        ok = (tyy + dy >= 0) & (tyy + dy < layout.tiles_y) & (txx + dx >= 0) & (txx + dx < layout.tiles_x)
        seeds.append((tyy[ok] + dy) * layout.tiles_x + txx[ok] + dx)
    scheduler.wake_tiles(np.concatenate(seeds))

    n_tiles = layout.tiles_x * layout.tiles_y
    max_rounds = config.max_rounds or 64 * n_tiles + 1000
    rounds, visits, converged = scheduler.run(max_rounds)
    wp.synchronize_device(device)
    if not converged:
        warnings.warn(f"Eikonal solve stopped after {rounds} rounds without converging (EikonalConfig.max_rounds)",
                      RuntimeWarning, stacklevel=2)
    stats = SolveStats(ms=(time.perf_counter() - start) * 1e3, rounds=rounds, tile_visits=visits,
                       converged=converged, threads=threads)
    return EikonalSolution(
        grid=grid, goals=goals, speed=speed, passable=passable, config=config, device=device, layout=layout,
        t_dev=t_dev, cost_dev=cost_dev,
        frozen_cells=layout.flat_index(fy, fx), frozen_goal_cells=layout.flat_index(gy, gx), stats=stats,
    )
