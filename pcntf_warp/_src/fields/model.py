"""The neural time field ``T(xs, xg) = |xg - xs| / tau(xs, xg)`` (NTFields structure), and its speed model.

- Coordinates are normalised to the scene box (the grid's extent mapped onto ``[-1, 1]`` along its longer side,
  aspect kept), encoded with fixed Fourier features ``[p, sin(2 pi B p), cos(2 pi B p)]`` (``B`` Gaussian with
  ``fourier_scale`` cycles per unit, seeded) and embedded by a Softplus MLP into ``e(p)``.
- ``encoding="landmarks"`` (the default) adds what the grid solver knows: the arrival times ``L_k(p)`` from
  ``landmarks`` seeded, farthest-point-spread free points (solved once per scene under the training speed, stored
  in the field, read with bilinear weights) join the embedding's input, and ``tau`` is the landmark (ALT) bound
  corrected by the head: ``tau = max_speed * sigmoid(logit(rho) + y)`` with ``rho = |xg - xs| / (max_speed *
  U)``, ``U = softmin_k (L_k(xs) + L_k(xg))`` (the triangle-inequality upper bound on ``T``) and the head's last
  layer initialised to zero, so that training starts from the bound. The head also reads the lower bound
  ``softmax_k |L_k(xs) - L_k(xg)|``. Bilinear weights keep ``|grad L_k| = 1 / S`` inside every cell (smoothstep
  weights, C1 across cells, make the gradient vanish at every cell border: measured on terrain_0, residual 0.30
  against 0.11 bilinear).
- ``encoding="grid"`` replaces the Fourier features by learned multi-resolution feature grids (``grid_levels``
  levels from ``grid_base`` to ``grid_finest`` cells across the box, ``grid_features`` channels each),
  interpolated with smoothstep weights so that ``e(p)`` and hence ``grad T`` are continuous.
- Start and goal embeddings are combined symmetrically, ``[max(e_s, e_g), min(e_s, e_g)]`` (elementwise), and a
  second Softplus MLP gives ``y``; without landmarks ``tau = max_speed * r / (1 + r)`` with ``r = softplus(y)``
  (a sigmoid-like squashing that does not saturate exponentially). Either way ``tau`` lies in
  ``(0, max_speed)``, so ``T >= |xg - xs| / max_speed`` (no path beats the straight line at full speed).
  ``T(xs, xg) == T(xg, xs)`` holds exactly (max/min and the bounds commute, ``|a - b| == |b - a|`` in floating
  point) and ``T(g, g) == 0``.
- One network per scene, conditioned on any goal in it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from torch import nn

from ..errors import ArgumentError

ENCODINGS = ("landmarks", "fourier", "grid")


@dataclass(frozen=True)
class FieldConfig:
    """Architecture of :class:`TimeField`.

    Attributes:
        fourier_features: number of Fourier frequencies (the encoding has ``2 + 2 * fourier_features`` channels).
        fourier_scale: standard deviation of the frequencies [cycles per normalised unit; the box is 2 wide].
        width: hidden width of both MLPs.
        embed_layers: hidden layers of the point embedding ``e(p)``.
        head_layers: hidden layers of the head on ``[max, min]``.
        embed_dim: size of ``e(p)``.
        seed: seed of the Fourier matrix and the initial weights.
    """

    fourier_features: int = 64
    fourier_scale: float = 3.0
    width: int = 128
    embed_layers: int = 2
    head_layers: int = 2
    embed_dim: int = 128
    seed: int = 0
    encoding: str = "landmarks"  # or "fourier" (no landmarks), "grid" (learned multi-resolution feature grids)
    landmarks: int = 32  # landmark arrival-time fields of the "landmarks" encoding
    landmark_sharpness: float = 1000.0  # of the soft min / max over landmarks [1 / normalised time]
    grid_levels: int = 4
    grid_base: int = 16
    grid_finest: int = 128
    grid_features: int = 8

    def __post_init__(self):
        if self.encoding not in ENCODINGS:
            raise ArgumentError(f"FieldConfig.encoding must be one of {ENCODINGS}, got {self.encoding!r}")
        if not (isinstance(self.landmark_sharpness, (int, float)) and math.isfinite(self.landmark_sharpness)
                and self.landmark_sharpness > 0):
            raise ArgumentError(f"FieldConfig.landmark_sharpness must be a finite number > 0, got "
                                f"{self.landmark_sharpness!r}")
        for name in ("grid_levels", "grid_base", "grid_finest", "grid_features", "landmarks"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ArgumentError(f"FieldConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("fourier_features", "width", "embed_layers", "head_layers", "embed_dim"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ArgumentError(f"FieldConfig.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.fourier_scale, (int, float)) and math.isfinite(self.fourier_scale)
                and self.fourier_scale > 0):
            raise ArgumentError(f"FieldConfig.fourier_scale must be a finite number > 0, got {self.fourier_scale!r}")
        if not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**32:
            raise ArgumentError(f"FieldConfig.seed must be an integer in [0, 2**32), got {self.seed!r}")

    @classmethod
    def quick(cls, encoding: str = "landmarks") -> FieldConfig:
        """A small network that trains in a second or two (tests, ``--quick``)."""
        return cls(fourier_features=16, fourier_scale=1.0, width=48, embed_layers=2, head_layers=1, embed_dim=32,
                   encoding=encoding, landmarks=8)

    @classmethod
    def from_dict(cls, d: dict) -> FieldConfig:
        names = {f.name for f in fields(cls)}
        if not isinstance(d, dict) or set(d) - names:
            got = sorted(d) if isinstance(d, dict) else d
            raise ArgumentError(f"FieldConfig takes the keys {sorted(names)}, got {got!r}")
        return cls(**d)


@dataclass(frozen=True)
class GeoSpeed:
    """The clearance speed ``s_geo = max_speed * clip(d - r, offset, margin) / margin`` of
    :func:`~pcntf_warp._src.eikonal.speed.geometric_speed`; :meth:`grid` is its cell-constant form (what the
    grid solver uses), :meth:`at` the continuous one (bilinear signed distance at the point)."""

    footprint_radius: float
    margin: float = 0.5
    offset: float = 0.05
    max_speed: float = 1.0
    kind: str = "geo"

    def __post_init__(self):
        if self.kind != "geo":
            raise ArgumentError(f"speed model kind must be 'geo', got {self.kind!r}")
        if not (math.isfinite(self.footprint_radius) and self.footprint_radius >= 0):
            raise ArgumentError(f"footprint_radius must be >= 0 [m], got {self.footprint_radius!r}")
        if not (math.isfinite(self.offset) and math.isfinite(self.margin) and 0 < self.offset < self.margin):
            raise ArgumentError(f"speed model needs 0 < offset < margin [m], got {self.offset}, {self.margin}")
        if not (math.isfinite(self.max_speed) and self.max_speed > 0):
            raise ArgumentError(f"max_speed must be > 0 [m/s], got {self.max_speed!r}")

    @classmethod
    def for_robot(cls, robot) -> GeoSpeed:
        return cls(footprint_radius=float(robot.footprint_radius), max_speed=float(robot.max_speed))

    def grid(self, grid) -> np.ndarray:
        from ..eikonal.speed import geometric_speed

        return geometric_speed(grid, self.footprint_radius, margin=self.margin, offset=self.offset,
                               max_speed=self.max_speed)

    def at(self, grid, points) -> np.ndarray:
        """Continuous speed [m/s] at world points ``[N, 2]`` (bilinear signed distance)."""
        d = grid.sample("sdf", np.asarray(points, dtype=np.float64)) - self.footprint_radius
        return self.max_speed * np.clip(d, self.offset, self.margin) / self.margin

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EffSpeed:
    """The physics-conditioned speed ``s_eff`` of one regime: the simulator's envelope
    :func:`~pcntf_warp._src.sim.speed.effective_speed_grid` for ``robot`` (a :class:`RobotSpec` as a dict, its
    payload, delay and motor lag included) with the ground's friction and rolling resistance scaled.
    :meth:`grid` is the cell-constant speed the grid solver uses, :meth:`at` its bilinear interpolant (the
    continuous speed the field trains on and the residual is measured against)."""

    robot: dict
    friction_scale: float = 1.0
    rolling_scale: float = 1.0
    kind: str = "eff"

    def __post_init__(self):
        if self.kind != "eff":
            raise ArgumentError(f"speed model kind must be 'eff', got {self.kind!r}")
        for name in ("friction_scale", "rolling_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ArgumentError(f"{name} must be a finite number > 0, got {v!r}")
        self.spec()  # a bad robot dict fails here

    @classmethod
    def for_robot(cls, robot, payload: float | None = None, friction_scale: float = 1.0,
                  rolling_scale: float = 1.0) -> "EffSpeed":
        if payload is not None:
            robot = robot.with_(payload_mass=float(payload))
        return cls(robot=asdict(robot), friction_scale=float(friction_scale), rolling_scale=float(rolling_scale))

    def spec(self):
        from ..scenes.robot import RobotSpec

        try:
            return RobotSpec(**self.robot)
        except TypeError as exc:
            raise ArgumentError(f"EffSpeed.robot is not a RobotSpec: {exc}") from None

    @property
    def max_speed(self) -> float:
        return float(self.spec().max_speed)

    @property
    def footprint_radius(self) -> float:
        return float(self.spec().footprint_radius)

    def grid(self, grid) -> np.ndarray:
        from ..sim.speed import effective_speed_grid

        return effective_speed_grid(grid, self.spec(), friction_scale=self.friction_scale,
                                    rolling_scale=self.rolling_scale)

    def at(self, grid, points) -> np.ndarray:
        """Continuous speed [m/s] at world points ``[N, 2]``: the bilinear interpolant of :meth:`grid`, floored at
        the envelope's floor so that free space next to a wall never reads a zero speed."""
        g = self.grid(grid)
        floor = float(g[g > 0].min()) if (g > 0).any() else 1e-3
        return np.maximum(grid.sample(g, np.asarray(points, dtype=np.float64)), floor)

    def to_dict(self) -> dict:
        return asdict(self)


def speed_from_dict(d: dict):
    """The speed model a checkpoint recorded (``kind`` ``geo`` or ``eff``)."""
    if not isinstance(d, dict):
        raise ArgumentError(f"a speed model is a dict, got {type(d).__name__}")
    kind = d.get("kind", "geo")
    if kind == "geo":
        return GeoSpeed(**d)
    if kind == "eff":
        return EffSpeed(**d)
    raise ArgumentError(f"unknown speed model kind {kind!r} (geo or eff)")


def scene_hash(grid) -> str:
    """SHA-256 of the scene grid: origin, resolution and the occupancy, signed-distance, friction, rolling-
    resistance and material arrays (dtype, shape and bytes)."""
    h = hashlib.sha256()
    h.update(np.asarray(grid.origin, np.float64).tobytes())
    h.update(np.float64(grid.resolution).tobytes())
    for name in ("occupancy", "sdf", "friction", "rolling_resistance", "material"):
        a = np.ascontiguousarray(getattr(grid, name))
        h.update(f"\0{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def scene_box(grid) -> tuple[tuple[float, float], float]:
    """``(centre [m], half extent [m])`` of the normalisation box of a grid (the longer side maps to [-1, 1])."""
    w, hgt = grid.size
    centre = (float(grid.origin[0] + 0.5 * w), float(grid.origin[1] + 0.5 * hgt))
    return centre, float(0.5 * max(w, hgt))


def _mlp(n_in: int, width: int, layers: int, n_out: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = n_in
    for _ in range(layers):
        mods += [nn.Linear(d, width), nn.Softplus(beta=1.0)]
        d = width
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


def _smooth_lookup(grid: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Features ``[N, C]`` of a ``[C, R + 1, R + 1]`` node grid spanning ``[-1, 1]^2`` at points ``p [N, 2]``
    (clamped to the box), interpolated with smoothstep weights (C1 in ``p``)."""
    r = grid.shape[-1] - 1
    u = ((p.clamp(-1.0, 1.0) + 1.0) * 0.5 * r)
    i0 = u.detach().floor().clamp(0, r - 1)
    f = u - i0
    w = f * f * (3.0 - 2.0 * f)
    return _blend_corners(grid, i0, w)


def _blend_corners(grid: torch.Tensor, i0: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``[N, C]``: the values of a ``[C, ny, nx]`` grid at the four nodes ``(ix, iy) .. (ix + 1, iy + 1)`` of
    ``i0 [N, 2]`` (x, y), blended with the per-axis weights ``w [N, 2]`` of the upper nodes."""
    nx = grid.shape[-1]
    ix, iy = i0[:, 0].long(), i0[:, 1].long()
    flat = grid.reshape(grid.shape[0], -1)
    def at(jy, jx):
        return flat[:, jy * nx + jx].T

    wx, wy = w[:, :1], w[:, 1:]
    return ((1 - wx) * (1 - wy) * at(iy, ix) + wx * (1 - wy) * at(iy, ix + 1) + (1 - wx) * wy * at(iy + 1, ix)
            + wx * wy * at(iy + 1, ix + 1))


class TimeField(nn.Module):
    """Goal-conditioned arrival time ``T(xs, xg)`` [s] over one scene (see the module docstring).

    Args:
        config: the architecture.
        centre: centre of the scene box [m].
        half_extent: half of the box's longer side [m].
        max_speed: the speed bound [m/s] of ``tau``.
        landmark_grid: ``(ny, nx)`` of the scene grid (the ``"landmarks"`` encoding only: the landmark times are
            stored at its cells; :meth:`set_landmarks` fills them, a loaded state_dict restores them).
    """

    def __init__(self, config: FieldConfig, centre=(0.0, 0.0), half_extent: float = 1.0, max_speed: float = 1.0,
                 landmark_grid: tuple[int, int] | None = None):
        super().__init__()
        if not (math.isfinite(half_extent) and half_extent > 0):
            raise ArgumentError(f"half_extent must be > 0 [m], got {half_extent!r}")
        self.uses_landmarks = config.encoding == "landmarks"
        if self.uses_landmarks:
            shape = tuple(int(v) for v in landmark_grid) if landmark_grid is not None else ()
            if len(shape) != 2 or min(shape) < 2:
                raise ArgumentError(f"a landmark field needs the scene grid's (ny, nx) >= (2, 2), got "
                                    f"{landmark_grid!r}")
            self.register_buffer("landmark_times", torch.zeros(config.landmarks, *shape))  # normalised by scale
            self.register_buffer("landmark_origin", torch.zeros(2))  # [m], the grid's lower-left corner
            self.register_buffer("landmark_resolution", torch.ones(()))  # [m] per cell
            self.register_buffer("landmark_scale", torch.ones(()))  # [s] per normalised time unit
        self.config = config
        gen = torch.Generator().manual_seed(int(config.seed))
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32).reshape(2))
        self.register_buffer("half_extent", torch.tensor(float(half_extent), dtype=torch.float32))
        self.register_buffer("max_speed", torch.tensor(float(max_speed), dtype=torch.float32))
        self.register_buffer("freqs", torch.randn(2, config.fourier_features, generator=gen) * config.fourier_scale)
        n_in = 2 + 2 * config.fourier_features
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(config.seed))
            self.grids = None
            if config.encoding == "grid":
                sizes = np.geomspace(config.grid_base, config.grid_finest, config.grid_levels).round().astype(int)
                self.grids = nn.ParameterList(
                    nn.Parameter(1e-2 * torch.randn(config.grid_features, int(r) + 1, int(r) + 1)) for r in sizes)
                n_in = 2 + config.grid_features * config.grid_levels
            if self.uses_landmarks:
                n_in += config.landmarks
            self.embed = _mlp(n_in, config.width, config.embed_layers, config.embed_dim)
            self.head = _mlp(2 * config.embed_dim + (2 if self.uses_landmarks else 0), config.width,
                             config.head_layers, 1)
            if self.uses_landmarks:  # start from the landmark bound
                nn.init.zeros_(self.head[-1].weight)
                nn.init.zeros_(self.head[-1].bias)

    def set_landmarks(self, times: np.ndarray, origin, resolution: float, scale: float | None = None) -> None:
        """Store landmark arrival times ``[K, ny, nx]`` [s] (finite everywhere: see
        :func:`~.train.landmark_times`) on the grid with lower-left corner ``origin`` [m] and ``resolution`` [m].

        ``scale`` [s] is the time unit the network reads them in: by default their 95th percentile; a trained field
        whose landmarks are re-solved under another speed keeps its own (``float(field.landmark_scale)``), so that
        its embedding reads slower ground as longer times, not as the same times in a new unit."""
        times = np.asarray(times, dtype=np.float64)
        if not self.uses_landmarks:
            raise ArgumentError(f"a field with the {self.config.encoding!r} encoding has no landmark times (shape "
                                f"{times.shape} given)")
        if times.shape != tuple(self.landmark_times.shape):
            raise ArgumentError(f"landmark times of shape {tuple(self.landmark_times.shape)} expected, got "
                                f"{times.shape}")
        if not np.isfinite(times).all() or (times < 0).any():
            raise ArgumentError("landmark times must be finite and >= 0 [s] everywhere (fill unreached cells first)")
        if scale is None:
            scale = max(float(np.percentile(times, 95)), 1e-6)
        elif not (math.isfinite(scale) and scale > 0):
            raise ArgumentError(f"landmark time scale must be a finite number > 0 [s], got {scale!r}")
        with torch.no_grad():
            self.landmark_times.copy_(torch.as_tensor(times / scale, dtype=torch.float32))
            self.landmark_origin.copy_(torch.as_tensor(np.asarray(origin, np.float64).reshape(2), dtype=torch.float32))
            self.landmark_resolution.fill_(float(resolution))
            self.landmark_scale.fill_(scale)

    def landmark_sources(self, passable: np.ndarray) -> np.ndarray:
        """``[K, 2]`` world points [m]: the centre of the ``passable [ny, nx]`` cell (the grid's free cells) where each
        landmark's stored arrival time is least: its source, as :func:`~.train.landmark_times` puts landmarks at cell
        centres (a checkpoint stores the times, not the points; the filled obstacle cells beside a source can tie
        with it, hence the mask). Fields trained before that rounding get the nearest cell centre, to which a
        re-solve under a new speed moves their landmarks (``U`` stays a true bound: the triangle inequality holds
        for any source)."""
        if not self.uses_landmarks:
            raise ArgumentError(f"a field with the {self.config.encoding!r} encoding has no landmarks")
        g = self.landmark_times.detach().cpu().numpy()
        passable = np.asarray(passable, bool)
        if passable.shape != g.shape[1:] or not passable.any():
            raise ArgumentError(f"landmark_sources needs a passable mask of shape {g.shape[1:]} with a passable "
                                f"cell, got shape {passable.shape}")
        flat = np.where(passable, g, np.inf).reshape(len(g), -1).argmin(axis=1)
        iy, ix = np.unravel_index(flat, g.shape[1:])
        h = float(self.landmark_resolution)
        o = self.landmark_origin.detach().cpu().numpy().astype(np.float64)
        return np.stack([o[0] + (ix + 0.5) * h, o[1] + (iy + 0.5) * h], axis=1)

    def landmark_features(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised landmark times ``[N, K]`` at world points ``x [N, 2]`` [m] (bilinear between cell centres,
        clamped to the grid)."""
        g = self.landmark_times
        ny, nx = g.shape[1:]
        u = (x - self.landmark_origin) / self.landmark_resolution - 0.5
        i0 = torch.stack([u[:, 0].detach().floor().clamp(0, nx - 2), u[:, 1].detach().floor().clamp(0, ny - 2)], 1)
        return _blend_corners(g, i0, (u - i0).clamp(0.0, 1.0))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.centre) / self.half_extent

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        return self._encode(x)[0]

    def _encode(self, x: torch.Tensor):
        """``(e(p), landmark features or None)``."""
        p = self.normalise(x)
        if self.grids is not None:
            return self.embed(torch.cat([p, *(_smooth_lookup(g, p) for g in self.grids)], dim=-1)), None
        a = (2.0 * math.pi) * (p @ self.freqs)
        f = self.landmark_features(x) if self.uses_landmarks else None
        parts = [p, torch.sin(a), torch.cos(a)] + ([f] if f is not None else [])
        return self.embed(torch.cat(parts, dim=-1)), f

    def tau(self, xs: torch.Tensor, xg: torch.Tensor) -> torch.Tensor:
        """The bounded factor ``tau`` in ``(0, max_speed)`` [m/s]. Landmark fields: the landmark bound's
        ``max_speed * sigmoid(logit(rho) + y)`` (see the module docstring). Otherwise ``max_speed * r / (1 + r)``,
        ``r = softplus(y)``: a sigmoid-like squashing whose approach to ``max_speed`` is polynomial (``1 - 1/y``), not
        exponential, so a large ``y`` never saturates to exactly ``max_speed`` in float32 with a zero gradient (a
        plain sigmoid did, over open space, and then could not learn the slow band along obstacles)."""
        (es, fs), (eg, fg) = self._encode(xs), self._encode(xg)
        sym = [torch.maximum(es, eg), torch.minimum(es, eg)]
        if not self.uses_landmarks:
            y = self.head(torch.cat(sym, dim=-1)).squeeze(-1)
            r = nn.functional.softplus(y)
            return self.max_speed * r / (1.0 + r)
        k = self.config.landmark_sharpness
        # soft min_k (L_k(xs) + L_k(xg)) and soft max_k |L_k(xs) - L_k(xg)|
        upper = -torch.logsumexp(-k * (fs + fg), -1) / k
        lower = (torch.logsumexp(k * (fs - fg).abs(), -1) - math.log(fs.shape[-1])) / k
        reach = torch.linalg.vector_norm(xg - xs, dim=-1) / (self.max_speed * self.landmark_scale)
        log_ru = torch.log(reach.clamp_min(1e-9)) - torch.log(upper.clamp_min(1e-9))
        log_rl = torch.log(reach.clamp_min(1e-9)) - torch.log(lower.clamp_min(1e-9))
        y = self.head(torch.cat(sym + [log_ru.unsqueeze(-1), log_rl.unsqueeze(-1)], dim=-1)).squeeze(-1)
        rho = torch.exp(log_ru).clamp(1e-4, 1.0 - 1e-4)
        return self.max_speed * torch.sigmoid(torch.log(rho) - torch.log1p(-rho) + y)

    def forward(self, xs: torch.Tensor, xg: torch.Tensor) -> torch.Tensor:
        """``T [N]`` [s] for starts ``xs [N, 2]`` and goals ``xg [N, 2]`` [m]; a single goal ``[2]`` or ``[1, 2]``
        broadcasts (and is embedded once)."""
        xg = xg.reshape(-1, 2)
        dist = torch.linalg.vector_norm(xg - xs, dim=-1)
        return dist / self.tau(xs, xg)

    def time_and_grad(self, xs: torch.Tensor, xg: torch.Tensor, create_graph: bool = False,
                      goal_grad: bool = True):
        """``T [N]`` and ``(grad_xs T, grad_xg T)`` [s/m] by autograd (``grad_xg T`` is ``None`` when
        ``goal_grad`` is false: a single goal is then embedded once, the planner's query)."""
        with torch.enable_grad():
            xs = xs.detach().requires_grad_(True)
            if goal_grad:
                xg = torch.broadcast_to(xg.reshape(-1, 2), xs.shape).detach().requires_grad_(True)
                t = self.forward(xs, xg)
                gs, gg = torch.autograd.grad(t.sum(), (xs, xg), create_graph=create_graph)
            else:
                t = self.forward(xs, xg.detach())
                (gs,) = torch.autograd.grad(t.sum(), xs, create_graph=create_graph)
                gg = None
        return t, gs, gg

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
