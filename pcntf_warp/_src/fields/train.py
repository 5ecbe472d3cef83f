"""Training a :class:`~.model.TimeField` on one scene: initialised from the grid Eikonal solver, refined with the
Eikonal PINN loss (no expert paths).

1. **Grid initialisation** (the paper: "the Eikonal solver formalises the time fields initialisation"): arrival
   times of ``solve_eikonal(grid, goal, geometric_speed(grid, r), order 2)`` for ``goals`` seeded goals drawn
   uniformly over the reachable free space, sampled (bilinear ``T`` and its gradient) at ``points_per_goal``
   uniform free points each. The field regresses ``log T`` (relative error; squared, or absolute with
   ``data_loss="l1"``) and, with ``grad_weight``, the gradient of the grid field too (Sobolev term).
2. **PINN refinement**: random pairs ``(xs, xg)`` of free points with the *continuous* clearance speed ``S`` at
   both (bilinear signed distance), and the NTFields loss ``Shat/S + S/Shat - 2`` with ``Shat = 1/|grad T|`` at
   both endpoints; the supervised term stays in with weight ``data_weight``. ``T(g, g) = 0`` holds by the
   factorisation.
3. **Training conditions** (optional, landmark fields): further speed models, e.g. the simulator's envelopes ``s*``
   of regimes the planner meets. Each has its own landmark times (the same sources), goals, grid-solver targets and
   Eikonal speed, and the steps take the speeds in turn, so that the head has seen landmark times solved under
   other speeds than the clearance speed: the planner re-solves them under the decoded ``s_eff``.

Training is bounded by its step counts (never by the clock); the wall time is only recorded.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from ..errors import ArgumentError
from .model import FieldConfig, GeoSpeed, TimeField, scene_box

DATA_LOSSES = ("mse", "l1")


@dataclass(frozen=True)
class FieldTrainConfig:
    """Training preset (see the module docstring). ``quick()`` trains in a second or two (tests)."""

    goals: int = 192
    points_per_goal: int = 2048
    pool: int = 200_000
    batch: int = 4096
    sup_steps: int = 1000
    pinn_steps: int = 250
    pinn_batch: int = 2048
    lr: float = 2e-3
    lr_final: float = 5e-5
    grad_weight: float = 0.1
    data_weight: float = 1.0
    pinn_weight: float = 0.1
    exclude_cells: float = 2.0
    seed: int = 0
    threads: int | None = None
    # the supervised term on log T: "mse" (squared, the default) or "l1" (absolute: fits the typical pair's relative
    # error, not the landmark bound's loose tail; measured, not the default: README, "What training does to the
    # landmark bound")
    data_loss: str = "mse"

    def __post_init__(self):
        for name in ("goals", "points_per_goal", "pool", "batch", "pinn_batch"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ArgumentError(f"FieldTrainConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("sup_steps", "pinn_steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise ArgumentError(f"FieldTrainConfig.{name} must be an integer >= 0, got {v!r}")
        if self.sup_steps + self.pinn_steps < 1:
            raise ArgumentError("FieldTrainConfig needs at least one step")
        for name in ("lr", "lr_final"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ArgumentError(f"FieldTrainConfig.{name} must be > 0, got {v!r}")
        for name in ("grad_weight", "data_weight", "pinn_weight", "exclude_cells"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError(f"FieldTrainConfig.{name} must be >= 0, got {v!r}")
        if not 0 <= int(self.seed) < 2**32:
            raise ArgumentError(f"FieldTrainConfig.seed must be in [0, 2**32), got {self.seed!r}")
        if self.data_loss not in DATA_LOSSES:
            raise ArgumentError(f"FieldTrainConfig.data_loss must be one of {DATA_LOSSES}, got {self.data_loss!r}")

    @classmethod
    def quick(cls, **kw) -> FieldTrainConfig:
        base = dict(goals=12, points_per_goal=512, pool=8192, batch=512, sup_steps=150, pinn_steps=40,
                    pinn_batch=256, lr=5e-3, grad_weight=0.0)
        base.update(kw)
        return cls(**base)

    @property
    def steps(self) -> int:
        return self.sup_steps + self.pinn_steps

    def with_steps(self, steps: int) -> FieldTrainConfig:
        """The same preset with ``steps`` in total, split between the phases in the preset's proportion."""
        if int(steps) != steps or steps < 1:
            raise ArgumentError(f"steps must be an integer >= 1, got {steps!r}")
        pinn = int(round(steps * self.pinn_steps / self.steps))
        return FieldTrainConfig(**{**asdict(self), "sup_steps": int(steps) - pinn, "pinn_steps": pinn})

    @classmethod
    def from_dict(cls, d: dict) -> FieldTrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def reachable_mask(grid, speed: GeoSpeed) -> np.ndarray:
    """Free cells connected to the most open free cell (largest signed distance): the space goals and sample
    points are drawn from (cells cut off from it have no finite arrival time)."""
    from ..eikonal.solver import EikonalConfig, solve_eikonal

    free = grid.free
    if not free.any():
        raise ArgumentError("the scene grid has no free cell")
    sdf = np.where(free, grid.sdf, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(sdf)), sdf.shape)
    goal = (grid.origin[0] + (ix + 0.5) * grid.resolution, grid.origin[1] + (iy + 0.5) * grid.resolution)
    sol = solve_eikonal(grid, goal, speed.grid(grid), config=EikonalConfig(order=1, corner_radius=0))
    return np.isfinite(sol.T) & free


def sample_free(grid, mask: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points ``[n, 2]`` [m] uniform over the cells of ``mask`` (a thousandth of a cell inside them)."""
    iy, ix = np.nonzero(mask)
    k = rng.integers(0, iy.size, size=n)
    u = rng.uniform(1e-3, 1.0 - 1e-3, size=(n, 2))
    h = grid.resolution
    return np.stack([grid.origin[0] + (ix[k] + u[:, 0]) * h, grid.origin[1] + (iy[k] + u[:, 1]) * h], axis=1)


def fill_unreached(T: np.ndarray) -> np.ndarray:
    """``T [ny, nx]`` with its non-finite cells (obstacles, unreachable space) filled by repeatedly averaging
    their finite 4-neighbours, so that bilinear reads next to walls stay finite and continuous.

    Each round fills the unfilled cells that have a known 4-neighbour with the mean of those neighbours (summed
    up, down, left, right), all from the values before the round; a round visits only the cells that can fill."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 2:
        raise ArgumentError(f"fill_unreached needs one [ny, nx] grid, got shape {T.shape}")
    return _fill_stack(T[None])[0]


def _fill_stack(T: np.ndarray) -> np.ndarray:
    """:func:`fill_unreached` of every grid of ``T [G, ny, nx]`` that has the same unreached cells: the rounds
    (which cells fill, from which neighbours) depend on those cells only, so they are found once and applied to
    all grids together, with each grid's arithmetic that of filling it alone.

    A cell fills in the first round after one of its neighbours became known, so after the first round only the
    unknown neighbours of the cells filled in the last round are visited (each cell about once, however far the
    fill has to reach: a landmark in a small pocket fills nearly the whole grid)."""
    g, ny, nx = T.shape
    bad = ~np.isfinite(T[0])
    if bad.all():
        raise ArgumentError("an arrival-time grid without any reached cell cannot be filled")
    # flat cells plus one sentinel column that stands for every neighbour beyond the border: never known, value 0
    outside = ny * nx
    val = np.zeros((g, outside + 1))
    val[:, :-1] = T.reshape(g, -1)
    val[:, :-1][:, bad.reshape(-1)] = 0.0
    known = np.append(~bad.reshape(-1), False).astype(np.float64)  # 1 where known: a neighbour's share of a count

    def neighbours(cells):  # [len, 4]: up, down, left, right (the order the sums are taken in)
        iy, ix = np.divmod(cells, nx)
        return np.stack([np.where(iy > 0, cells - nx, outside), np.where(iy < ny - 1, cells + nx, outside),
                         np.where(ix > 0, cells - 1, outside), np.where(ix < nx - 1, cells + 1, outside)], 1)

    cells = np.flatnonzero(bad)
    while cells.size:
        nbr = neighbours(cells)
        have = known[nbr]
        cnt = ((have[:, 0] + have[:, 1]) + have[:, 2]) + have[:, 3]
        grow = cnt > 0
        new, nbr = cells[grow], nbr[grow]
        v = val[:, nbr]  # [G, cells, 4]; unknown neighbours and the sentinel hold 0
        val[:, new] = (((v[..., 0] + v[..., 1]) + v[..., 2]) + v[..., 3]) / cnt[grow]
        known[new] = 1.0
        nxt = nbr.reshape(-1)
        cells = np.unique(nxt[(known[nxt] == 0.0) & (nxt != outside)])
    return val[:, :-1].reshape(g, ny, nx)


def farthest_point_order(points: np.ndarray, count: int, first: int = 0) -> list[int]:
    """Indices of ``min(count, len(points))`` of ``points [N, 2]``, greedily farthest from those already taken,
    starting at ``first``."""
    order = [int(first)]
    dist = np.linalg.norm(points - points[order[0]], axis=1)
    for _ in range(min(count, len(points)) - 1):
        order.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[order[-1]], axis=1))
    return order


def landmark_times(grid, speed, count: int, mask: np.ndarray, seed: int) -> np.ndarray:
    """``[count, ny, nx]`` grid-solver arrival times [s] (order 2, ``speed``'s cell-constant form) from ``count``
    landmarks spread over ``mask`` (:func:`farthest_point_order` over seeded free points, each moved to its cell's
    centre so that the stored times locate it exactly: see ``TimeField.landmark_sources``), unreached cells filled
    (:func:`fill_unreached`)."""
    cand = sample_free(grid, mask, max(4096, 8 * count), np.random.default_rng(seed))
    cells = grid.cell_of(cand[farthest_point_order(cand, count)])
    xs, ys = grid.cell_centers()
    return solve_landmarks(grid, speed.grid(grid), np.stack([xs[cells[:, 0]], ys[cells[:, 1]]], 1))


def solve_landmarks(grid, speed_grid: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``[K, ny, nx]`` grid-solver arrival times [s] (order 2) under ``speed_grid [ny, nx]`` [m/s] from each of
    ``points [K, 2]`` [m], unreached cells filled (:func:`fill_unreached`, bit for bit; the landmarks that reach
    the same cells are filled together)."""
    from ..eikonal.solver import EikonalConfig, solve_eikonal

    cfg = EikonalConfig(order=2)
    times = np.stack([solve_eikonal(grid, tuple(p), speed_grid, config=cfg).T for p in points])
    out = np.empty(times.shape)
    groups: dict[bytes, list[int]] = {}  # landmarks with the same unreached cells (the same connected component)
    for k, t in enumerate(times):
        groups.setdefault(np.packbits(~np.isfinite(t)).tobytes(), []).append(k)
    for rows in groups.values():
        out[rows] = _fill_stack(times[rows])
    return out


def resolve_landmark_times(model: TimeField, grid, speed_grid: np.ndarray, sources: np.ndarray) -> None:
    """Re-solve ``model``'s landmark times from ``sources [K, 2]`` [m] under ``speed_grid [ny, nx]`` [m/s] on ``grid``
    (:func:`solve_landmarks`), read in the field's own time unit (``landmark_scale``), so that its network reads
    slower ground as longer times: how a trained field is moved to another speed (the planner's conditioning, the
    training conditions of :func:`train_field`)."""
    model.set_landmarks(solve_landmarks(grid, speed_grid, sources), grid.origin, grid.resolution,
                        scale=float(model.landmark_scale))


def grid_targets(grid, speed: GeoSpeed, goals: np.ndarray, points_per_goal: int, mask, rng, exclude: float,
                 device: str = "cpu"):
    """Supervision from the grid solver: ``(xs [K, 2], xg [K, 2], T [K], grad_xs T [K, 2])`` at
    ``points_per_goal`` random free points per goal (non-finite and near-goal samples dropped)."""
    from ..eikonal.query import sample_time
    from ..eikonal.solver import EikonalConfig, solve_eikonal

    S = speed.grid(grid)
    cfg = EikonalConfig(order=2)
    out_s, out_g, out_t, out_d = [], [], [], []
    for g in goals:
        sol = solve_eikonal(grid, tuple(g), S, config=cfg, device=device if device.startswith("cuda") else "cpu")
        pts = sample_free(grid, mask, points_per_goal, rng)
        t, d = sample_time(sol, pts)
        ok = np.isfinite(t) & np.isfinite(d).all(axis=1) & (np.linalg.norm(pts - g, axis=1) > exclude) & (t > 0)
        out_s.append(pts[ok])
        out_g.append(np.broadcast_to(g, (int(ok.sum()), 2)))
        out_t.append(t[ok])
        out_d.append(d[ok])
    return (np.concatenate(out_s), np.concatenate(out_g), np.concatenate(out_t), np.concatenate(out_d))


@dataclass
class FieldTrainResult:
    model: TimeField
    history: list
    train_s: float
    steps_run: int
    conditions: list = field(default_factory=list)  # the extra training speeds' ``to_dict()`` (see train_field)


def ntf_speed_loss(grad: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """NTFields loss ``Shat/S + S/Shat - 2`` with ``Shat = 1/|grad T|`` (zero exactly when ``S |grad T| = 1``)."""
    q = speed * torch.linalg.vector_norm(grad, dim=-1).clamp_min(1e-6)
    return q + 1.0 / q - 2.0


def initial_field(grid, config: FieldConfig, speed, mask: np.ndarray, landmark_seed: int) -> TimeField:
    """The untrained field of ``config`` on ``grid``'s box under ``speed`` (a landmark field with its landmarks
    solved over ``mask``): where :func:`train_field` starts."""
    model = TimeField(config, *scene_box(grid), max_speed=speed.max_speed, landmark_grid=grid.shape)
    if model.uses_landmarks:
        model.set_landmarks(landmark_times(grid, speed, config.landmarks, mask, landmark_seed), grid.origin,
                            grid.resolution)
    return model


def train_field(scene, config: FieldConfig | None = None, train: FieldTrainConfig | None = None, *,
                speed: GeoSpeed | None = None, conditions=(), device: str = "cpu",
                progress=None) -> FieldTrainResult:
    """Train a time field for ``scene`` (a loaded :class:`~pcntf_warp._src.scenes.loader.Scene`).

    ``conditions``: further speed models (e.g. :class:`~.model.EffSpeed` of regimes drawn from the planner's
    distribution) that a landmark field is trained under as well, so that its head has seen landmark times solved
    under other speeds than ``speed`` and the planner can re-solve them under a decoded ``s_eff`` without
    retraining. The goals are dealt out to ``speed`` and the conditions in turn; each step trains under one of
    them (in turn), with that speed's landmark times (same sources, ``speed``'s time scale) and its grid-solver
    targets and Eikonal speed. The field is returned with ``speed``'s landmark times. Without conditions the run is
    what it was before the option, bit for bit.

    ``progress(step, record)`` is called with every logged record (about 20 per run) when given.
    """
    from ..runtime import parse_device
    from .checkpoint import torch_device

    config = config or FieldConfig()
    train = train or FieldTrainConfig()
    speed = speed or GeoSpeed.for_robot(scene.robot)
    dev = torch_device(parse_device(device))
    grid = scene.grid
    if train.threads is not None:
        torch.set_num_threads(int(train.threads))
    start = time.perf_counter()
    speeds = [speed, *(conditions or ())]
    if len(speeds) > train.goals:
        raise ArgumentError(f"{len(speeds) - 1} training conditions need at least {len(speeds)} goals (one per speed, "
                            f"the field's own included), got FieldTrainConfig.goals={train.goals}")
    if len(speeds) > 1 and config.encoding != "landmarks":
        raise ArgumentError(f"training conditions need the landmark encoding (its landmark times carry the speed), "
                            f"got the {config.encoding!r} encoding")
    for k, c in enumerate(speeds[1:]):
        if not all(hasattr(c, a) for a in ("grid", "at", "max_speed", "to_dict")):
            raise ArgumentError(f"training condition {k} must be a speed model (GeoSpeed or EffSpeed), got "
                                f"{type(c).__name__}")
        if float(c.max_speed) > float(speed.max_speed):
            raise ArgumentError(f"training condition {k}: max_speed {c.max_speed} [m/s] exceeds the field's bound "
                                f"{speed.max_speed} [m/s] (the speed model's)")
    rng = np.random.default_rng(train.seed)
    mask = reachable_mask(grid, speed)
    goals = sample_free(grid, mask, train.goals, rng)
    exclude = train.exclude_cells * grid.resolution
    model = initial_field(grid, config, speed, mask, landmark_seed=train.seed + 7).to(dev)
    owner = np.arange(len(goals)) % len(speeds)  # the speed each goal's targets are solved under
    targets = [grid_targets(grid, s, goals[owner == k], train.points_per_goal, mask, rng, exclude)
               for k, s in enumerate(speeds)]
    pool = sample_free(grid, mask, train.pool, rng)

    f32 = dict(dtype=torch.float32, device=dev)
    as_t = lambda a: torch.as_tensor(a, **f32)  # noqa: E731
    data_t = [(as_t(xs), as_t(xg), as_t(np.log(t)), as_t(d)) for xs, xg, t, d in targets]
    pool_t = as_t(pool)
    pool_s_t = [as_t(s.at(grid, pool)) for s in speeds]

    landmarks = None  # the landmark-time buffer under each speed, swapped in at its steps
    if len(speeds) > 1:
        sources = model.landmark_sources(grid.free)
        landmarks = [model.landmark_times.detach().clone()]
        for s in speeds[1:]:
            resolve_landmark_times(model, grid, s.grid(grid), sources)
            landmarks.append(model.landmark_times.detach().clone())
    opt = torch.optim.Adam(model.parameters(), lr=train.lr)
    total = train.steps
    gen = torch.Generator(device="cpu").manual_seed(int(train.seed) + 1)
    history = []
    log_every = max(1, total // 20)
    for step in range(total):
        frac = step / max(1, total - 1)
        lr = train.lr_final + 0.5 * (train.lr - train.lr_final) * (1.0 + math.cos(math.pi * frac))
        for group in opt.param_groups:
            group["lr"] = lr
        pinn = step >= train.sup_steps
        k = step % len(speeds)
        if landmarks is not None:
            with torch.no_grad():
                model.landmark_times.copy_(landmarks[k])
        xs_t, xg_t, logt_t, d_t = data_t[k]
        idx = torch.randint(0, len(xs_t), (train.batch if not pinn else min(train.batch, train.pinn_batch),),
                            generator=gen).to(dev)
        rec = {"step": step, "lr": lr}
        if landmarks is not None:
            rec["condition"] = k
        # Random order of start and goal: the network is symmetric anyway, but the gradient term is per end.
        if train.grad_weight > 0 or pinn:
            tp, gs, _ = model.time_and_grad(xs_t[idx], xg_t[idx], create_graph=True)
        else:
            tp, gs = model(xs_t[idx], xg_t[idx]), None
        log_error = torch.log(tp.clamp_min(1e-9)) - logt_t[idx]
        data = log_error.abs().mean() if train.data_loss == "l1" else log_error.pow(2).mean()
        loss = data if not pinn else train.data_weight * data
        rec["data"] = float(data.detach())
        if train.grad_weight > 0:
            dd = d_t[idx]  # relative to the target's norm (1/S): walls' slow cells do not dominate
            gl = ((gs - dd).pow(2).sum(-1) / dd.pow(2).sum(-1).clamp_min(1e-6)).mean()
            loss = loss + train.grad_weight * gl
            rec["grad"] = float(gl.detach())
        if pinn:
            n = train.pinn_batch
            a = torch.randint(0, len(pool_t), (n,), generator=gen).to(dev)
            b = torch.randint(0, len(pool_t), (n,), generator=gen).to(dev)
            _, ga, gb = model.time_and_grad(pool_t[a], pool_t[b], create_graph=True)
            eik = 0.5 * (ntf_speed_loss(ga, pool_s_t[k][a]).mean() + ntf_speed_loss(gb, pool_s_t[k][b]).mean())
            loss = loss + train.pinn_weight * eik
            rec["eikonal"] = float(eik.detach())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        rec["loss"] = float(loss.detach())
        if not math.isfinite(rec["loss"]):
            raise FloatingPointError(f"time-field training diverged at step {step} (loss {rec['loss']})")
        if step % log_every == 0 or step == total - 1:
            history.append(rec)
            if progress is not None:
                progress(step, rec)
    if landmarks is not None:
        with torch.no_grad():
            model.landmark_times.copy_(landmarks[0])
    model.eval()
    return FieldTrainResult(model=model, history=history, train_s=time.perf_counter() - start, steps_run=total,
                            conditions=[c.to_dict() for c in speeds[1:]])
