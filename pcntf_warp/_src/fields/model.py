"""The neural time field ``T(xs, xg) = |xg - xs| / tau(xs, xg)`` (NTFields structure), and its speed model.

- Coordinates are normalised to the scene box (the grid's extent mapped onto ``[-1, 1]`` along its longer side,
  aspect kept), encoded with fixed Fourier features ``[p, sin(2 pi B p), cos(2 pi B p)]`` (``B`` Gaussian with
  ``fourier_scale`` cycles per unit, seeded) and embedded by a Softplus MLP into ``e(p)``.
- ``encoding="landmarks"`` (the default) adds what the grid solver knows: the arrival times ``L_k(p)`` from
  ``landmarks`` seeded, farthest-point-spread free points (solved once per scene under the training speed, stored
  in the field, read with bilinear or Catmull-Rom bicubic weights) join the embedding's input, and ``tau`` is the
  landmark (ALT) bound corrected by the head: ``tau = max_speed * sigmoid(logit(rho) + y)`` with ``rho = |xg - xs|
  / (max_speed * U)``, ``U = softmin_k (L_k(xs) + L_k(xg))`` (the triangle-inequality upper bound on ``T``) and the
  head's last layer initialised to zero, so that training starts from the bound. The head also reads the lower
  bound ``softmax_k |L_k(xs) - L_k(xg)|``. ``landmark_interp="bicubic"``: its gradient is second-order accurate and
  C1 across cells, so ``|grad L_k|`` follows the continuous speed inside a cell (the grid solver's own field scores
  a residual of 0.030 / 0.021 / 0.015 on rooms_0 / terrain_0 / heldout_0 read bicubically, 0.049 / 0.037 / 0.027
  bilinearly, README); ``"bilinear"`` (the default) keeps ``|grad L_k|`` constant along each axis within a cell.
  Smoothstep weights (C1 but flat at the nodes) make the gradient vanish at every cell border (measured on
  terrain_0: residual 0.30 against 0.11 bilinear).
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
LANDMARK_INTERPOLATIONS = ("bicubic", "bilinear")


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
        landmark_interp: how the landmark times are read between cell centres: ``"bicubic"`` (Catmull-Rom, C1, its
            gradient second-order accurate) or ``"bilinear"`` (its gradient constant along each axis within a cell).
    """

    fourier_features: int = 64
    fourier_scale: float = 3.0
    width: int = 128
    embed_layers: int = 2
    head_layers: int = 2
    embed_dim: int = 128
    seed: int = 0
    encoding: str = "landmarks"  # or "fourier" (no landmarks), "grid" (learned multi-resolution feature grids)
    landmarks: int = 32  # landmark arrival-time fields of the "landmarks" encoding (README: 32 against 64)
    landmark_sharpness: float = 1000.0  # of the soft min / max over landmarks [1 / normalised time]
    landmark_interp: str = "bilinear"  # or "bicubic" (measured, not the default: README, "What training does to the
    # landmark bound")
    grid_levels: int = 4
    grid_base: int = 16
    grid_finest: int = 128
    grid_features: int = 8

    def __post_init__(self):
        if self.encoding not in ENCODINGS:
            raise ArgumentError(f"FieldConfig.encoding must be one of {ENCODINGS}, got {self.encoding!r}")
        if self.landmark_interp not in LANDMARK_INTERPOLATIONS:
            raise ArgumentError(f"FieldConfig.landmark_interp must be one of {LANDMARK_INTERPOLATIONS}, got "
                                f"{self.landmark_interp!r}")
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
        # a configuration saved before the option existed read its landmark times bilinearly (the default)
        return cls(**{"landmark_interp": "bilinear", **d})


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
    return _blend_corners(_corners(grid.reshape(grid.shape[0], -1).T, grid.shape[-1], i0), w)


def _corners(table: torch.Tensor, nx: int, i0: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The rows of a ``[ny * nx, C]`` node table (row-major nodes) at the four nodes ``(ix, iy) .. (ix + 1, iy +
    1)`` of ``i0 [N, 2]`` (x, y): ``(v00, v01, v10, v11)``, each ``[N, C]`` (``v01`` is ``x + 1``), gathered in one
    call."""
    ix, iy = i0[:, 0].long(), i0[:, 1].long()
    base = iy * nx + ix
    rows = table[torch.cat([base, base + 1, base + nx, base + nx + 1])]
    return rows.chunk(4)


def _blend_corners(corners, w: torch.Tensor) -> torch.Tensor:
    """``[N, C]``: the corner values ``(v00, v01, v10, v11)`` of :func:`_corners` blended with the per-axis weights
    ``w [N, 2]`` of the upper nodes."""
    v00, v01, v10, v11 = corners
    wx, wy = w[:, :1], w[:, 1:]
    return (1 - wx) * (1 - wy) * v00 + wx * (1 - wy) * v01 + (1 - wx) * wy * v10 + wx * wy * v11


def _catmull_rom(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Catmull-Rom weights ``[N, 4]`` of the nodes ``-1, 0, 1, 2`` at fractions ``t [N, 1]`` in ``[0, 1]``, and their
    derivatives in ``t``: an interpolant through the nodes, C1 across them, exact for quadratics."""
    t2 = t * t
    t3 = t2 * t
    w = torch.cat([0.5 * (-t3 + 2.0 * t2 - t), 0.5 * (3.0 * t3 - 5.0 * t2) + 1.0,
                   0.5 * (-3.0 * t3 + 4.0 * t2 + t), 0.5 * (t3 - t2)], dim=1)
    dw = torch.cat([0.5 * (-3.0 * t2 + 4.0 * t - 1.0), 0.5 * (9.0 * t2 - 10.0 * t),
                    0.5 * (-9.0 * t2 + 8.0 * t + 1.0), 0.5 * (3.0 * t2 - 2.0 * t)], dim=1)
    return w, dw


def _stencil_rows(table: torch.Tensor, nx: int, ny: int, i0: torch.Tensor) -> torch.Tensor:
    """The rows ``[N, 4, 4, C]`` (y, x) of a ``[ny * nx, C]`` node table at the 4 x 4 nodes ``i0 - 1 .. i0 + 2`` around
    the lower corners ``i0 [N, 2]`` (x, y), indices clamped to the grid (its border nodes repeat), in one gather."""
    offsets = torch.arange(-1, 3, device=i0.device)
    ix = (i0[:, :1].long() + offsets).clamp(0, nx - 1)
    iy = (i0[:, 1:].long() + offsets).clamp(0, ny - 1)
    rows = table[(iy[:, :, None] * nx + ix[:, None, :]).reshape(-1)]
    return rows.reshape(len(i0), 4, 4, table.shape[1])


def _mlp_and_input_vjp(mlp: nn.Sequential, x: torch.Tensor):
    """The output of a Linear / Softplus stack (:func:`_mlp`) at ``x`` and the map from a cotangent of its output to
    that of its input (the reverse pass without autograd: one product per layer). The cotangent may cover only the
    first rows of ``x`` (the rows the gradient is wanted for)."""
    linears, acts, pre = [], [], []
    h = x
    for mod in mlp:
        if isinstance(mod, nn.Linear):
            linears.append(mod)
            h = torch.addmm(mod.bias, h, mod.weight.t())
        else:
            acts.append(mod)
            pre.append(h)
            h = mod(h)

    def vjp(g: torch.Tensor) -> torch.Tensor:
        for i in range(len(linears) - 1, -1, -1):
            g = g @ linears[i].weight
            if i > 0:
                g = g * _softplus_slope(pre[i - 1][:len(g)], acts[i - 1].beta, acts[i - 1].threshold)
        return g

    return h, vjp


def _softplus_slope(z: torch.Tensor, beta: float = 1.0, threshold: float = 20.0) -> torch.Tensor:
    """``d softplus / dz`` at the pre-activation ``z`` as torch's backward has it: exactly 1 where softplus is linear
    (``beta z > threshold``), ``sigmoid(beta z)`` elsewhere (the defaults are ``nn.functional.softplus``'s)."""
    bz = z * beta if beta != 1 else z
    return torch.sigmoid(bz).masked_fill_(bz > threshold, 1.0)


def _logsumexp(a: torch.Tensor, softmax: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(log sum exp a, softmax a or None)`` over the last axis (the softmax only when asked: the reverse pass's),
    with the arguments floored at 80 below the largest: a term
    below ``e^-80`` of the largest lies below the sum's precision in float32 and float64, and unfloored it would
    put ``exp`` on its underflow path, 60x slower on the CPU (measured: 158 against 2.5 us for 288 x 32
    arguments; the landmark soft min / max, with sharpness 1000, have most of their arguments there)."""
    m = a.detach().amax(-1, keepdim=True)
    e = torch.exp((a - m).clamp_min(-80.0))
    total = e.sum(-1, keepdim=True)
    return (m + torch.log(total)).squeeze(-1), e / total if softmax else None


_LOG_FLOOR = 1e-9  # floor of the reach and the landmark bounds under their logarithms
_RHO_MIN = 1e-4  # rho = reach / U is kept in [_RHO_MIN, 1 - _RHO_MIN] under the logit


def _landmark_bounds(fs: torch.Tensor, fg: torch.Tensor, reach: torch.Tensor, sharpness: float,
                     for_vjp: bool = False):
    """``(log(reach / U), log(reach / L), saved)`` from the normalised landmark times of starts ``fs`` and goals
    ``fg`` ``[N, K]`` and the normalised straight-line reach ``[N]``: ``U = softmin_k (fs + fg)`` the upper and
    ``L = softmax_k |fs - fg|`` the lower bound on the normalised time; ``saved`` is what
    :func:`_landmark_bounds_vjp` needs (``for_vjp``; None otherwise)."""
    lse_up, soft_up = _logsumexp(-sharpness * (fs + fg), softmax=for_vjp)
    upper = -lse_up / sharpness
    d = fs - fg
    lse_lo, soft_lo = _logsumexp(sharpness * d.abs(), softmax=for_vjp)
    lower = (lse_lo - math.log(fs.shape[-1])) / sharpness
    floored = [v.clamp_min(_LOG_FLOOR) for v in (reach, upper, lower)]
    log_r = torch.log(floored[0])
    saved = ((reach, upper, lower), floored, soft_up, soft_lo, d) if for_vjp else None
    return log_r - torch.log(floored[1]), log_r - torch.log(floored[2]), saved


def _landmark_bounds_vjp(saved, g_log_ru: torch.Tensor, g_log_rl: torch.Tensor):
    """Cotangents ``(of reach [N], of fs [N, K])`` from those of :func:`_landmark_bounds`' two logarithms."""
    raw, (rc, uc, lc), soft_up, soft_lo, d = saved
    passes = [(v >= _LOG_FLOOR).to(v.dtype) for v in raw]  # clamp_min's gradient mask
    g_reach = (g_log_ru + g_log_rl) / rc * passes[0]
    g_upper = -g_log_ru / uc * passes[1]
    g_lower = -g_log_rl / lc * passes[2]
    return g_reach, g_upper.unsqueeze(-1) * soft_up + g_lower.unsqueeze(-1) * soft_lo * torch.sign(d)


def _bounded_sigmoid(log_ru: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``s = sigmoid(z)``, ``z = logit(rho) + y``, with ``rho = exp(log_ru)`` kept off 0 and 1 (``tau / max_speed``
    of a landmark field; ``ds / dz = s (1 - s)``)."""
    rho = torch.exp(log_ru).clamp(_RHO_MIN, 1.0 - _RHO_MIN)
    return torch.sigmoid(torch.log(rho) - torch.log1p(-rho) + y)


def _bounded_logit_slope(log_ru: torch.Tensor) -> torch.Tensor:
    """``dz / d log_ru`` of :func:`_bounded_sigmoid`: ``rho / (rho (1 - rho))`` inside the clamp, 0 outside."""
    rho_raw = torch.exp(log_ru)
    rho = rho_raw.clamp(_RHO_MIN, 1.0 - _RHO_MIN)
    inside = ((rho_raw >= _RHO_MIN) & (rho_raw <= 1.0 - _RHO_MIN)).to(rho.dtype)
    return inside * rho_raw / (rho * (1.0 - rho))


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
        with torch.no_grad():  # in the buffers' own dtype: a float64 field keeps float64 landmark times
            self.landmark_times.copy_(torch.as_tensor(times / scale, dtype=self.landmark_times.dtype))
            self.landmark_origin.copy_(torch.as_tensor(np.asarray(origin, np.float64).reshape(2),
                                                       dtype=self.landmark_origin.dtype))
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
        """Normalised landmark times ``[N, K]`` at world points ``x [N, 2]`` [m], interpolated between cell centres
        as ``config.landmark_interp`` says, clamped to the grid."""
        return self._landmark_lookup(x)[0]

    def _landmark_lookup(self, x: torch.Tensor):
        """``(L(x) [N, K], saved)``: the landmark features at world points ``x`` and what :meth:`_landmark_lookup_vjp`
        needs."""
        ny, nx = self.landmark_times.shape[1:]
        u = (x - self.landmark_origin) / self.landmark_resolution - 0.5  # in cell-centre units
        i0 = torch.stack([u[:, 0].detach().floor().clamp(0, nx - 2), u[:, 1].detach().floor().clamp(0, ny - 2)], 1)
        frac = (u - i0).clamp(0.0, 1.0)
        if self.config.landmark_interp == "bilinear":
            corners = _corners(self._landmark_table(), nx, i0)
            return _blend_corners(corners, frac), ("bilinear", u, i0, frac, corners)
        rows = _stencil_rows(self._landmark_table(), nx, ny, i0)
        (wx, dwx), (wy, dwy) = _catmull_rom(frac[:, :1]), _catmull_rom(frac[:, 1:])
        along_x = (rows * wx[:, None, :, None]).sum(2)  # [N, 4 (y), K]
        f = (along_x * wy[:, :, None]).sum(1)
        return f, ("bicubic", u, i0, frac, (rows, along_x, wy, dwx, dwy))

    def _landmark_lookup_vjp(self, g_f: torch.Tensor, saved) -> torch.Tensor:
        """``[n, 2]`` [1/m x cotangent]: the cotangent of the first ``n = len(g_f)`` points of
        :meth:`_landmark_lookup` from that of its features ``g_f [n, K]``."""
        kind, u, i0, frac, parts = saved
        n = len(g_f)
        if kind == "bilinear":
            v00, v01, v10, v11 = (v[:n] for v in parts)
            wx, wy = frac[:n, :1], frac[:n, 1:]
            d_fx = (1 - wy) * (v01 - v00) + wy * (v11 - v10)
            d_fy = (1 - wx) * (v10 - v00) + wx * (v11 - v01)
        else:
            rows, along_x, wy, dwx, dwy = parts
            d_fx = ((rows[:n] * dwx[:n, None, :, None]).sum(2) * wy[:n, :, None]).sum(1)
            d_fy = (along_x[:n] * dwy[:n, :, None]).sum(1)
        raw = u[:n] - i0[:n]
        inside = ((raw >= 0.0) & (raw <= 1.0)).to(g_f.dtype) / self.landmark_resolution  # the clamp's gradient mask
        return torch.stack([(g_f * d_fx).sum(-1), (g_f * d_fy).sum(-1)], -1) * inside

    def _landmark_table(self) -> torch.Tensor:
        """The landmark times as a ``[ny * nx, K]`` table, so that a point's corners are four contiguous rows (the
        ``[K, ny, nx]`` buffer would need a strided gather per landmark). Cached for the buffer object and its
        version counter: replacing the buffer (``.to``, ``load_state_dict(assign=True)``) or writing it in place
        (``set_landmarks``, ``load_state_dict``) rebuilds it; a write that bypasses the version counter (through
        ``.data`` or ``.numpy()``) is not seen."""
        g = self.landmark_times
        cached = self.__dict__.get("_table_cache")
        if cached is None or cached[0] is not g or cached[1] != g._version:
            cached = (g, g._version, g.detach().reshape(g.shape[0], -1).T.contiguous())
            self.__dict__["_table_cache"] = cached
        return cached[2]

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.centre) / self.half_extent

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        return self._encode(x)[0]

    def _encode(self, x: torch.Tensor):
        """``(e(p), landmark features or None)``."""
        if self.grids is not None:
            p = self.normalise(x)
            return self.embed(torch.cat([p, *(_smooth_lookup(g, p) for g in self.grids)], dim=-1)), None
        parts, f, _ = self._inputs(x)
        return self.embed(torch.cat(parts, dim=-1)), f

    def _encode_pair(self, xs: torch.Tensor, xg: torch.Tensor):
        """``(es, fs), (eg, fg)``: :meth:`_encode` of starts and goals, in one batch."""
        e, f = self._encode(torch.cat([xs, xg]))
        n = len(xs)
        return (e[:n], None if f is None else f[:n]), (e[n:], None if f is None else f[n:])

    def _inputs(self, x: torch.Tensor):
        """``(parts, L(x), saved)``: the embedding's inputs ``[p, sin a, cos a(, L(x))]`` at world points ``x`` [m],
        the landmark features ``L(x)`` (None without landmarks) and what :meth:`_inputs_vjp` needs: ``(sin a, cos a,
        lookup)``, ``lookup`` what :meth:`_landmark_lookup_vjp` needs (or None)."""
        p = self.normalise(x)
        a = (2.0 * math.pi) * (p @ self.freqs)
        sin_a, cos_a = torch.sin(a), torch.cos(a)
        if not self.uses_landmarks:
            return [p, sin_a, cos_a], None, (sin_a, cos_a, None)
        f, lookup = self._landmark_lookup(x)
        return [p, sin_a, cos_a, f], f, (sin_a, cos_a, lookup)

    def tau(self, xs: torch.Tensor, xg: torch.Tensor) -> torch.Tensor:
        """The bounded factor ``tau`` in ``(0, max_speed)`` [m/s]. Landmark fields: the landmark bound's
        ``max_speed * sigmoid(logit(rho) + y)`` (see the module docstring). Otherwise ``max_speed * r / (1 + r)``,
        ``r = softplus(y)``: a sigmoid-like squashing whose approach to ``max_speed`` is polynomial (``1 - 1/y``), not
        exponential, so a large ``y`` never saturates to exactly ``max_speed`` in float32 with a zero gradient (a
        plain sigmoid did, over open space, and then could not learn the slow band along obstacles)."""
        (es, fs), (eg, fg) = self._encode_pair(xs, xg)
        sym = [torch.maximum(es, eg), torch.minimum(es, eg)]
        if not self.uses_landmarks:
            y = self.head(torch.cat(sym, dim=-1)).squeeze(-1)
            r = nn.functional.softplus(y)
            return self.max_speed * r / (1.0 + r)
        reach = torch.linalg.vector_norm(xg - xs, dim=-1) / (self.max_speed * self.landmark_scale)
        log_ru, log_rl, _ = _landmark_bounds(fs, fg, reach, self.config.landmark_sharpness)
        y = self.head(torch.cat(sym + [log_ru.unsqueeze(-1), log_rl.unsqueeze(-1)], dim=-1)).squeeze(-1)
        return self.max_speed * _bounded_sigmoid(log_ru, y)

    def forward(self, xs: torch.Tensor, xg: torch.Tensor) -> torch.Tensor:
        """``T [N]`` [s] for starts ``xs [N, 2]`` and goals ``xg [N, 2]`` [m]; a single goal ``[2]`` or ``[1, 2]``
        broadcasts (and is embedded once)."""
        xg = xg.reshape(-1, 2)
        dist = torch.linalg.vector_norm(xg - xs, dim=-1)
        return dist / self.tau(xs, xg)

    def time_and_grad(self, xs: torch.Tensor, xg: torch.Tensor, create_graph: bool = False,
                      goal_grad: bool = True):
        """``T [N]`` and ``(grad_xs T, grad_xg T)`` [s/m]. ``grad_xg T`` is ``None`` when ``goal_grad`` is false (a
        single goal is then embedded once: the planner's query); that query, without ``create_graph``, runs the
        reverse pass by hand (:meth:`_time_and_start_grad`: ``T`` and the gradient carry no autograd graph; faster
        on the CPU, ``pcntf bench field``; equal to autograd to rounding), except for the ``"grid"`` encoding.
        Everything else is autograd."""
        one_goal_per_row = len(xg.reshape(-1, 2)) in (1, len(xs))  # not one start broadcast to several goals
        if not (create_graph or goal_grad or self.grids is not None) and one_goal_per_row:
            return (*self._time_and_start_grad(xs, xg), None)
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

    @torch.no_grad()
    def _time_and_start_grad(self, xs: torch.Tensor, xg: torch.Tensor):
        """``(T [N] [s], grad_xs T [N, 2] [s/m])`` of :meth:`forward` by the chain rule written out (see
        :meth:`time_and_grad`); the same arithmetic as the forward pass, so ``T`` is bit-identical to it."""
        xg = xg.reshape(-1, 2)
        dim, n = self.config.embed_dim, len(xs)
        parts, f, saved_inputs = self._inputs(torch.cat([xs, xg]))
        e, embed_vjp = _mlp_and_input_vjp(self.embed, torch.cat(parts, dim=-1))
        es, eg = e[:n], e[n:]
        diff = xg - xs
        dist = torch.linalg.vector_norm(diff, dim=-1)
        sym = [torch.maximum(es, eg), torch.minimum(es, eg)]
        ms = self.max_speed
        g_fs = None
        if self.uses_landmarks:
            fs, fg = f[:n], f[n:]
            unit_time = ms * self.landmark_scale
            log_ru, log_rl, saved = _landmark_bounds(fs, fg, dist / unit_time, self.config.landmark_sharpness,
                                                     for_vjp=True)
            y, head_vjp = _mlp_and_input_vjp(self.head, torch.cat(sym + [log_ru.unsqueeze(-1),
                                                                        log_rl.unsqueeze(-1)], dim=-1))
            sig = _bounded_sigmoid(log_ru, y.squeeze(-1))
            tau = ms * sig
            t = dist / tau
            g_z = -dist / (tau * tau) * ms * sig * (1.0 - sig)  # T = dist / tau, tau = ms sigmoid(z)
            g_hin = head_vjp(g_z.unsqueeze(-1))  # the head reads [max, min, log_ru, log_rl]
            g_log_ru = g_z * _bounded_logit_slope(log_ru) + g_hin[:, 2 * dim]
            g_reach, g_fs = _landmark_bounds_vjp(saved, g_log_ru, g_hin[:, 2 * dim + 1])
            g_dist = 1.0 / tau + g_reach / unit_time
        else:
            y, head_vjp = _mlp_and_input_vjp(self.head, torch.cat(sym, dim=-1))
            y = y.squeeze(-1)
            r = nn.functional.softplus(y)
            tau = ms * r / (1.0 + r)
            t = dist / tau
            g_r = -dist / (tau * tau) * ms / ((1.0 + r) * (1.0 + r))  # T = dist / tau, tau = ms r / (1 + r)
            g_hin = head_vjp((g_r * _softplus_slope(y)).unsqueeze(-1))
            g_dist = 1.0 / tau
        # d max(es, eg) goes to es where it is the larger, d min(es, eg) elsewhere; at a tie of a channel (measure
        # zero) autograd would split it in half
        g_in = embed_vjp(torch.where(es >= eg, g_hin[:, :dim], g_hin[:, dim:2 * dim]))
        g_x = self._inputs_vjp(g_in, g_fs, saved_inputs)
        unit = torch.where(dist.unsqueeze(-1) > 0, diff / dist.clamp_min(1e-30).unsqueeze(-1), 0.0)
        return t, g_x - g_dist.unsqueeze(-1) * unit

    def _inputs_vjp(self, g_in: torch.Tensor, g_f_extra, saved) -> torch.Tensor:
        """``[n, 2]`` [s/m]: the cotangent of the first ``n = len(g_in)`` points of :meth:`_inputs` from that of the
        embedding's input ``g_in [n, C]`` (and, for landmark fields, ``g_f_extra [n, K]`` of the landmark
        features used outside the embedding: the bounds)."""
        n, nf = len(g_in), self.config.fourier_features
        sin_a, cos_a, lookup = saved
        two_pi_f = (2.0 * math.pi) * self.freqs
        g_p = g_in[:, :2] + (g_in[:, 2:2 + nf] * cos_a[:n] - g_in[:, 2 + nf:2 + 2 * nf] * sin_a[:n]) @ two_pi_f.T
        g_x = g_p / self.half_extent
        if lookup is None:
            return g_x
        return g_x + self._landmark_lookup_vjp(g_in[:, 2 + 2 * nf:] + g_f_extra, lookup)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
