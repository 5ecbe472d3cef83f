"""Active NTF: a time field kept up to date, cycle by cycle, with the geometry the robot's camera reveals.

Each planning cycle:

1. :meth:`ActiveField.observe` adds the new depth frames to the :class:`~.online.OnlineMap` and the newly known
   free cells' points to a replay buffer (a fixed-size reservoir over every frame so far, so that earlier geometry
   keeps being trained on after it left the view);
2. :meth:`ActiveField.update` takes at most ``steps_per_cycle`` gradient steps (and, when set, stops earlier once
   ``max_seconds_per_cycle`` have passed; both the steps taken and the time are reported): the NTFields Eikonal
   loss at replayed points paired with the goal and with each other, under the speed of the *current* map, plus
   a supervised ``log T`` term from the grid solver's field for the current goal on the current map (the
   solver initialises and anchors the field, as in the offline training). Each step's gradient norm is clipped at
   ``max_grad_norm``: the Eikonal term's second-order gradient spikes when a new view moves the speed under
   already-fitted points, and unclipped Adam steps at an online learning rate then throw away what earlier
   cycles learnt (measured on rooms_0, 12 cycles of 30 steps at lr 1e-2: the relative error of T at the first
   spot's points swings between 0.10 and 0.62 from cycle to cycle unclipped, and falls to 0.11-0.14 after the
   last cycle clipped at 1, over three seeds).

Unknown space, for every method alike (the convention :meth:`ActiveField.planning_grid` implements): the field
plans through it optimistically, as free ground at the clearance speed computed from the observed obstacles only,
capped at ``unknown_speed`` [m/s]; the planner's projection executes only into observed free space.

``--map known`` skips all of this and trains on the scene's own grid (:func:`~.train.train_field`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ArgumentError
from ..scenes.grid import FREE, UNKNOWN, SceneGrid
from .model import GeoSpeed, TimeField
from .online import OnlineMap
from .train import farthest_point_order, ntf_speed_loss


@dataclass(frozen=True)
class ActiveConfig:
    """Per-cycle budget and replay of :class:`ActiveField`."""

    steps_per_cycle: int = 20
    max_seconds_per_cycle: float | None = None  # optional wall-clock cap (the step count is the reproducible bound)
    batch: int = 1024
    replay: int = 50_000  # points kept over all frames (reservoir)
    points_per_frame: int = 512  # new free points drawn from the cells a frame revealed
    supervised_points: int = 1024  # grid-solver samples for the current goal per cycle
    data_weight: float = 1.0
    pinn_weight: float = 0.1
    unknown_speed: float = 0.0  # [m/s] cap in unknown space; 0 = the speed model's max_speed
    lr: float = 1e-3
    max_grad_norm: float = 1.0  # gradient-norm clip per step; 0 = none (see the module docstring)
    seed: int = 0

    def __post_init__(self):
        for name in ("steps_per_cycle", "batch", "replay", "points_per_frame", "supervised_points"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ArgumentError(f"ActiveConfig.{name} must be an integer >= 1, got {v!r}")
        if self.max_seconds_per_cycle is not None and not (math.isfinite(self.max_seconds_per_cycle)
                                                           and self.max_seconds_per_cycle > 0):
            raise ArgumentError(f"ActiveConfig.max_seconds_per_cycle must be None or > 0 [s], got "
                                f"{self.max_seconds_per_cycle!r}")
        for name in ("data_weight", "pinn_weight", "unknown_speed", "max_grad_norm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError(f"ActiveConfig.{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ArgumentError(f"ActiveConfig.lr must be > 0, got {self.lr!r}")


def optimistic_grid(grid: SceneGrid) -> SceneGrid:
    """``grid`` with its unknown cells made free (the signed distance already ignores them): what the fields
    plan on."""
    from dataclasses import replace

    occ = np.where(grid.occupancy == UNKNOWN, FREE, grid.occupancy).astype(grid.occupancy.dtype)
    return replace(grid, occupancy=occ)


class ActiveField:
    """A :class:`TimeField` updated online from an :class:`OnlineMap` (see the module docstring)."""

    def __init__(self, model: TimeField, speed: GeoSpeed, online_map: OnlineMap,
                 config: ActiveConfig = ActiveConfig()):
        self.model, self.speed, self.map, self.config = model, speed, online_map, config
        self.rng = np.random.default_rng(config.seed)
        self.gen = torch.Generator().manual_seed(config.seed + 1)
        self.opt = torch.optim.Adam(model.parameters(), lr=config.lr)
        self.replay = np.zeros((0, 2))
        self.seen = 0  # points offered to the reservoir so far
        self.cycles = 0
        self.history: list[dict] = []

    # -- geometry ---------------------------------------------------------------------------------------------
    def planning_grid(self) -> SceneGrid:
        """The current map with unknown space free (see the module docstring)."""
        return optimistic_grid(self.map.to_grid())

    @property
    def unknown_cap(self) -> float:
        """The speed [m/s] planned with in unknown space."""
        return self.config.unknown_speed or self.speed.max_speed

    def speed_at(self, grid: SceneGrid, points: np.ndarray) -> np.ndarray:
        """The planning speed [m/s] at points: ``s_geo`` of the observed obstacles, capped at ``unknown_speed`` in
        cells not yet observed."""
        s = self.speed.at(grid, points)
        ny, nx = grid.shape
        c = grid.cell_of(points)
        unknown = (self.map.occupancy == UNKNOWN)[np.clip(c[:, 1], 0, ny - 1), np.clip(c[:, 0], 0, nx - 1)]
        return np.where(unknown, np.minimum(s, self.unknown_cap), s)

    def speed_grid(self, grid: SceneGrid) -> np.ndarray:
        """The cell-constant planning speed (what the grid solver reads), capped like :meth:`speed_at`."""
        s = self.speed.grid(grid)
        return np.where(self.map.occupancy == UNKNOWN, np.minimum(s, self.unknown_cap), s).astype(np.float32)

    def observe(self, poses, depth, rgb=None) -> int:
        """Integrate frames into the map and their newly known free cells into the replay; returns the number of
        cells that became known."""
        before = self.map.occupancy != UNKNOWN
        gained = self.map.integrate(poses, depth, rgb)
        new = (self.map.occupancy == FREE) & ~before
        if new.any():
            iy, ix = np.nonzero(new)
            n = self.config.points_per_frame * max(1, len(np.asarray(poses).reshape(-1, 3)))
            k = self.rng.integers(0, len(iy), size=n)
            u = self.rng.uniform(1e-3, 1 - 1e-3, size=(n, 2))
            h, o = self.map.resolution, self.map.origin
            pts = np.stack([o[0] + (ix[k] + u[:, 0]) * h, o[1] + (iy[k] + u[:, 1]) * h], 1)
            self._reservoir(pts)
        return gained

    def _reservoir(self, pts: np.ndarray) -> None:
        """Keep a uniform sample of at most ``replay`` of every point offered so far (reservoir sampling)."""
        cap = self.config.replay
        for p in np.array_split(pts, max(1, len(pts) // 4096 + 1)):
            if len(p) == 0:
                continue
            room = max(0, cap - len(self.replay))
            take, rest = p[:room], p[room:]
            self.replay = np.concatenate([self.replay, take]) if len(take) else self.replay
            idx = self.seen + room + np.arange(len(rest))
            j = (self.rng.random(len(rest)) * (idx + 1)).astype(np.int64)
            keep = j < cap
            self.replay[j[keep]] = rest[keep]
            self.seen += len(p)

    # -- training ---------------------------------------------------------------------------------------------
    def update(self, goal) -> dict:
        """One cycle's bounded update towards ``goal`` [m]; returns what it did (steps, seconds, losses)."""
        from ..eikonal.query import sample_time
        from ..eikonal.solver import EikonalConfig, solve_eikonal

        cfg = self.config
        start = time.perf_counter()
        goal = np.asarray(goal, dtype=np.float64).reshape(2)
        rec = {"cycle": self.cycles, "steps": 0, "replay": len(self.replay)}
        if len(self.replay) < 2:
            rec["seconds"] = time.perf_counter() - start
            self.cycles += 1
            self.history.append(rec)
            return rec
        grid = self.planning_grid()
        sol = solve_eikonal(grid, tuple(goal), self.speed_grid(grid), config=EikonalConfig(order=2))
        sup = self.replay[self.rng.integers(0, len(self.replay), size=cfg.supervised_points)]
        t_sup, _ = sample_time(sol, sup)
        ok = np.isfinite(t_sup) & (t_sup > 0) & (np.linalg.norm(sup - goal, axis=1) > 2 * grid.resolution)
        dev = self.model.centre.device
        f32 = dict(dtype=torch.float32, device=dev)
        sup_x, sup_logt = torch.as_tensor(sup[ok], **f32), torch.as_tensor(np.log(t_sup[ok]), **f32)
        pool = torch.as_tensor(self.replay, **f32)
        pool_s = torch.as_tensor(self.speed_at(grid, self.replay), **f32)
        g = torch.as_tensor(goal.reshape(1, 2), **f32)
        self.model.train()
        for _ in range(cfg.steps_per_cycle):
            if cfg.max_seconds_per_cycle is not None and time.perf_counter() - start > cfg.max_seconds_per_cycle:
                break
            a = torch.randint(0, len(pool), (cfg.batch,), generator=self.gen).to(dev)
            b = torch.randint(0, len(pool), (cfg.batch,), generator=self.gen).to(dev)
            xg = torch.cat([g.expand(cfg.batch // 2, 2), pool[b[: cfg.batch - cfg.batch // 2]]])
            _, ga, gb = self.model.time_and_grad(pool[a], xg, create_graph=True)
            sb = torch.cat([pool_s.new_full((cfg.batch // 2,), float("nan")), pool_s[b[cfg.batch // 2:]]])
            eik = ntf_speed_loss(ga, pool_s[a]).mean()
            partner = torch.isfinite(sb)
            if bool(partner.any()):
                eik = 0.5 * (eik + ntf_speed_loss(gb[partner], sb[partner]).mean())
            loss = cfg.pinn_weight * eik
            if len(sup_x):
                data = (torch.log(self.model(sup_x, g).clamp_min(1e-9)) - sup_logt).pow(2).mean()
                loss = loss + cfg.data_weight * data
                rec["data"] = float(data.detach())
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.max_grad_norm)
            self.opt.step()
            rec["steps"] += 1
            rec["eikonal"] = float(eik.detach())
        self.model.eval()
        rec["seconds"] = time.perf_counter() - start
        self.cycles += 1
        self.history.append(rec)
        return rec


def empty_field(grid: SceneGrid, speed: GeoSpeed, config=None) -> TimeField:
    """An untrained field on ``grid``'s box for an online map (the first cycles train it from scratch). Never a
    landmark field: landmark times are solved once on a known map, and an online map changes every cycle."""
    from .model import FieldConfig, scene_box

    config = config or FieldConfig(encoding="fourier")
    if config.encoding == "landmarks":
        raise ArgumentError("Active NTF on an online map cannot use the 'landmarks' encoding (its landmark times "
                            "need the known map): use encoding 'fourier' or 'grid'")
    centre, half = scene_box(grid)
    return TimeField(config, centre, half, max_speed=speed.max_speed)


def tour_poses(grid: SceneGrid, spots: int, headings: int = 8, clearance: float = 0.5, seed: int = 0) -> np.ndarray:
    """An observation tour ``[spots * headings, 3]``: ``spots`` places spread over the free space (greedy
    farthest-point order from a seeded start among cells with at least ``clearance`` [m] of signed distance),
    turning on the spot through ``headings`` evenly spaced yaws at each."""
    cand = np.argwhere(grid.free & (grid.sdf >= clearance))
    if len(cand) == 0:
        raise ArgumentError(f"the scene has no free cell with {clearance} m of clearance for an observation tour")
    xs, ys = grid.cell_centers()
    pts = np.stack([xs[cand[:, 1]], ys[cand[:, 0]]], 1)
    order = farthest_point_order(pts, spots, first=np.random.default_rng(seed).integers(len(pts)))
    yaws = np.linspace(-np.pi, np.pi, headings, endpoint=False)
    return np.array([(*pts[i], a) for i in order for a in yaws])


def train_online(scene, config=None, active: ActiveConfig = ActiveConfig(), *, spots: int = 12,
                 cycles_per_spot: int = 5, speed: GeoSpeed | None = None, camera=None, progress=None):
    """Build a field from an empty map (``--map online``): an observation tour of the scene (:func:`tour_poses`),
    rendered by the robot's camera, one :meth:`ActiveField.observe` per spot and ``cycles_per_spot`` budgeted
    :meth:`ActiveField.update` cycles towards goals drawn from the observed free space. Returns the
    :class:`ActiveField` (its ``history`` holds every cycle's steps and seconds)."""
    from ..sim.sensors import CameraConfig, SceneRenderer

    speed = speed or GeoSpeed.for_robot(scene.robot)
    camera = camera or CameraConfig()
    poses = tour_poses(scene.grid, spots, seed=active.seed)
    frames = SceneRenderer([scene]).render(poses, 0, camera, seed=active.seed + 1)
    field = ActiveField(empty_field(scene.grid, speed, config), speed, OnlineMap.like(scene.grid, camera), active)
    per_spot = len(poses) // max(1, min(spots, len(poses)))
    for k in range(0, len(poses), per_spot):
        sl = slice(k, k + per_spot)
        field.observe(poses[sl], frames[sl, 3], frames[sl, :3])
        for _ in range(cycles_per_spot):
            goal = field.replay[field.rng.integers(len(field.replay))] if len(field.replay) else poses[k, :2]
            rec = field.update(goal)
            if progress is not None:
                progress(rec)
    return field
