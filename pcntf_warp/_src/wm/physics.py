"""The planner-facing physics decoders of a frozen world model: the physics-conditioned speed ``s_eff(x)``, the
traversal delay ``dT_WM >= 0`` and the consequence summary ``rho`` (tracking error, slip fraction, contact).

**Speed** (the paper's physics latent decoder). ``s_eff(x; zeta_t, mu_r)`` from the world model's context
``[M, mu_r]`` at ``t`` and what the robot observes at ``x`` on its map: the material class of the ground there
(one-hot), the material classes present within ``NEARBY`` [m] (a stop may slide onto them) and the clearance to
the nearest obstacle. Never the ground-truth friction, rolling resistance, delay or lag. Supervised with a Huber
loss on the simulator's physics-speed envelope ``s*`` (:func:`~pcntf_warp._src.sim.speed.effective_speed_grid`
under the episode's regime: payload, delay, motor time constant, friction and rolling scales) at random free cells
of the episode's scene. Two heads (``PhysicsDecoderConfig.speed_head``):

- ``"envelope"`` (beyond the paper; the default since 2026-12-24, see the README's "The envelope speed head" and
  "The rolling coefficient from the map"): the networks estimate what the robot cannot observe, the ground's
  rolling-resistance coefficient at ``x`` (from the materials at and around ``x`` and the robot's meta vector, its
  mass held: ``M`` adds nothing to it in distribution and carries the payload, which it would read as rolling
  resistance under payloads outside training; ``rolling_reads_latent`` restores ``M`` as an input), the friction a
  stop from ``x`` brakes with (from the context and the materials), and the actuation delay and motor time constant
  (from the context alone), with the context's mass and payload columns held at their training means;
  the simulator's own closed-form envelope
  (:func:`envelope_speed`, the formulas of ``effective_speed_grid``) turns them into ``s_eff`` with the robot's
  known mass, payload included, read from the context's meta part. So the payload acts through the physics (normal
  load, inertia, braking), not through a network reading it out of its training range (the latent ``M`` may still
  carry it). The estimates are also supervised with the simulator's values (:func:`estimate_loss`,
  ``estimate_weight``): training labels, never inputs.
- ``"mlp"`` (the default before): one network from all inputs, bounded to ``(0, max_speed]`` by a sigmoid.

**Consequences of a candidate** (from the latent rollout of its ``K`` commands): ``dT_WM`` [s], the extra time the
executed progress costs against the commanded progress, ``K dt max(0, 1 - P_exec / P_cmd)`` with ``P_cmd`` the
commanded path length ``sum |v_cmd| dt`` and ``P_exec`` the executed one; ``tracking`` [m/s], the RMS of the body
speed minus the commanded speed; ``slip`` in [0, 1], slip dissipation over actuator work; ``contact``, the
probability that the robot touches an obstacle within the horizon (logistic).

The world model stays frozen (its latents are computed once); only the decoders train. The same decoders on the
generic world model's latents are the comparison the benchmark issue asks for.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..errors import ArgumentError
from ..scenes.robot import GRAVITY
from .encoder import mlp

#: Radius [m] within which the materials present are an input of the speed decoder.
NEARBY = 1.0


def material_classes(grid) -> np.ndarray:
    """``[ny, nx]`` the class of each cell's ground in the library's material table (``MATERIALS`` order, the same
    class in every scene), ``len(MATERIALS)`` for a material the library does not know, -1 for no ground."""
    from ..scenes.materials import MATERIALS

    names = list(MATERIALS)
    table = np.array([names.index(m.name) if m.name in names else len(names) for m in grid.materials] + [-1])
    return table[np.where(grid.material >= 0, grid.material, len(grid.materials))]


def _n_material_classes() -> int:
    from ..scenes.materials import MATERIALS

    return len(MATERIALS) + 1


#: Material classes the speed decoder distinguishes: the library's, plus one for any other material.
N_MATERIAL_CLASSES = _n_material_classes()


def speed_inputs(grid, footprint_radius: float, cells=None):
    """What the speed decoder observes at the free cells of ``grid`` (a scene's or the online map's): ``(cell
    indices [F, 2] (iy, ix), material one-hot [F, m], nearby multi-hot [F, m], clearance [F] [m])``; ``cells``
    (``[F, 2]``) picks the cells, default all free ones."""
    from ..sim.speed import min_filter

    classes = material_classes(grid)
    free = np.argwhere(grid.free) if cells is None else np.asarray(cells)
    m = N_MATERIAL_CLASSES
    mat = np.eye(m, dtype=np.float32)[np.clip(classes[free[:, 0], free[:, 1]], 0, None)]
    r = int(np.ceil(NEARBY / grid.resolution))
    near = np.stack([-min_filter(-(classes == k).astype(np.float32), r) for k in range(m)], -1)[free[:, 0], free[:, 1]]
    clearance = np.clip(grid.sdf[free[:, 0], free[:, 1]] - footprint_radius, 0.0, None)
    return free, mat, near.astype(np.float32), clearance.astype(np.float32)


SPEED_HEADS = ("envelope", "mlp")


@dataclass
class PhysicsDecoderConfig:
    hidden: int = 128
    steps: int = 2000
    batch_windows: int = 128
    cells_per_window: int = 16
    lr: float = 2e-3
    huber_delta: float = 0.05  # [m/s]
    seed: int = 0
    speed_head: str = "envelope"  # or "mlp" (see the module docstring)
    # the envelope head's estimates supervised with the simulator's values (estimate_loss; training labels only)
    estimate_weight: float = 1.0
    # whether the envelope head's rolling coefficient reads the latent context M (False: the materials and the
    # robot's meta vector only; envelope checkpoints written before this option read it, and load with True)
    rolling_reads_latent: bool = False

    def __post_init__(self):
        if self.speed_head not in SPEED_HEADS:
            raise ArgumentError(f"PhysicsDecoderConfig.speed_head must be one of {SPEED_HEADS}, got "
                                f"{self.speed_head!r}")
        if not isinstance(self.rolling_reads_latent, bool):
            raise ArgumentError(f"PhysicsDecoderConfig.rolling_reads_latent must be a bool, got "
                                f"{self.rolling_reads_latent!r}")
        if self.rolling_reads_latent and self.speed_head != "envelope":
            raise ArgumentError("PhysicsDecoderConfig.rolling_reads_latent applies to the envelope head only, got "
                                f"speed_head={self.speed_head!r}")
        if not (isinstance(self.estimate_weight, (int, float)) and np.isfinite(self.estimate_weight)
                and self.estimate_weight >= 0):
            raise ArgumentError(f"PhysicsDecoderConfig.estimate_weight must be a finite number >= 0, got "
                                f"{self.estimate_weight!r}")


#: Columns of the meta vector (``data.fields.META_COLUMNS``) the envelope head reads.
META_MASS, META_PAYLOAD, META_WHEEL_RADIUS, META_MAX_SPEED, META_MAX_ACCEL = 0, 1, 3, 5, 7
#: Ranges [s.i.] of the envelope head's estimates (sigmoids) and their initial values.
ROLLING_RANGE, FRICTION_RANGE, DELAY_RANGE, TIME_CONSTANT_RANGE = 1.0, 1.5, 0.5, 1.0
ROLLING_INIT, FRICTION_INIT, DELAY_INIT, TIME_CONSTANT_INIT = 0.05, 0.6, 0.05, 0.12


@dataclass(frozen=True)
class EnvelopeConstants:
    """What the envelope head knows besides its estimates: the world model's meta statistics (to read the robot's
    meta vector back from the context ``[M, meta_n]``), the robot's motor constants (not in the meta vector) and the
    simulator's substep and friction regularisation."""

    meta_mean: tuple[float, ...]
    meta_std: tuple[float, ...]
    max_wheel_torque: float  # [N m]
    motor_no_load_speed: float  # [m/s]
    substep: float  # [s]
    slip_velocity: float  # [m/s]

    @classmethod
    def for_model(cls, model, robot, sim=None) -> "EnvelopeConstants":
        """For a world model (its ``norm``) driving ``robot`` (a ``RobotSpec``) in the simulator ``sim``."""
        from ..sim.config import SimConfig

        if getattr(model.cfg, "payload_affine", False):
            raise ArgumentError("the envelope speed head reads the robot's total mass from the context, which a "
                                "payload_affine world model does not carry: use speed_head='mlp'")
        sim = sim or SimConfig()
        return cls(tuple(model.norm.meta_mean.tolist()), tuple(model.norm.meta_std.tolist()),
                   float(robot.max_wheel_torque), float(robot.motor_no_load_speed), float(sim.h),
                   float(sim.slip_velocity))


def envelope_speed(mass, payload, wheel_radius, max_speed, max_accel, c_roll, friction, delay, time_constant, room,
                   c: EnvelopeConstants):
    """``s_eff`` [m/s] of :func:`~pcntf_warp._src.sim.speed.effective_speed_grid` in torch, per cell: total
    ``mass`` and ``payload`` [kg], the rolling-resistance coefficient ``c_roll`` at the cell, the ``friction`` a stop
    from it brakes with, the actuation ``delay`` [s] (the simulator rounds it up to whole substeps), the base robot's
    motor ``time_constant`` [s] and the ``room`` to the nearest obstacle [m] (clearance less the footprint), all
    broadcastable tensors; floored at 5% of ``max_speed``."""
    base = mass - payload
    normal = 0.5 * mass * GRAVITY
    load = c_roll * normal * wheel_radius  # per wheel [N m]
    v_motor = c.motor_no_load_speed * torch.relu(1.0 - load / c.max_wheel_torque)
    # the proportional servo's droop, load r / K with K = 0.5 m_base r^2 / time_constant (RobotSpec.servo_gain)
    v_servo = max_speed - load * time_constant / (0.5 * base * wheel_radius)
    decel = torch.minimum(torch.clamp(2.0 * c.max_wheel_torque / (wheel_radius * mass), max=max_accel),
                          friction * GRAVITY).clamp_min(1e-6)
    ratio = torch.clamp(decel / max_accel, max=1.0)
    lag = time_constant * mass / base * torch.clamp(-torch.log(torch.clamp(1.0 - ratio, min=1e-12)), max=1.0)
    reaction = delay + lag + c.slip_velocity / (friction.clamp_min(1e-6) * GRAVITY) + c.substep
    v_brake = torch.sqrt((decel * reaction) ** 2 + 2.0 * decel * room) - decel * reaction
    speed = torch.minimum(torch.minimum(v_motor, v_servo), torch.minimum(v_brake, max_speed))
    return torch.maximum(speed, 0.05 * max_speed)


def distinct_rows(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(distinct [U, k], inverse [F])`` of ``rows [F, k]``: ``distinct[inverse] == rows`` exactly. Rows of 0s and
    1s (the speed decoder's one-hots and multi-hots) are packed into one integer each, a 1-D unique that takes about
    1 ms for 40,000 rows against about 50 ms for the row-wise sort that any other rows take."""
    k = rows.shape[-1]
    if k <= 62 and bool(((rows == 0) | (rows == 1)).all()):
        bits = torch.ones(k, dtype=torch.int64, device=rows.device) << torch.arange(k, device=rows.device)
        keys, inverse = torch.unique((rows.to(torch.int64) * bits).sum(-1), return_inverse=True)
        distinct = rows.new_zeros(len(keys), k).index_copy(0, inverse, rows)  # rows of one key are equal
        return distinct, inverse
    return torch.unique(rows, dim=0, return_inverse=True)


def _bounded(raw: torch.Tensor, limit: float) -> torch.Tensor:
    return limit * torch.sigmoid(raw)


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def consequence_targets(batch, horizon: int) -> dict:
    """Ground truth of the consequence heads for the ``horizon`` steps after each window's history (tensors
    ``[N]``): ``dT`` [s], ``tracking`` [m/s], ``slip`` [-], ``contact`` in {0, 1}."""
    L, dt = batch.history, batch.dt
    cmd_v = batch.actions[:, L - 1 : L - 1 + horizon, 0]
    p_cmd = cmd_v.abs().sum(1) * dt
    p_exec = batch.progress[:, L : L + horizon].sum(1)
    d_t = horizon * dt * torch.clamp(1.0 - p_exec / p_cmd.clamp_min(1e-3), min=0.0)
    d_t = torch.where(p_cmd > 1e-3, d_t, torch.zeros_like(d_t))
    v = batch.twist[:, L : L + horizon, 0]
    tracking = (v - cmd_v).square().mean(1).sqrt()
    e = batch.energy[:, L - 1 : L - 1 + horizon]
    slip = e[..., 1].sum(1) / e[..., 0].sum(1).clamp_min(1e-3)
    contact = (batch.contact[:, L - 1 : L - 1 + horizon].amax(1) > 0).float()
    return {"dT": d_t, "tracking": tracking, "slip": slip.clamp(0.0, 1.0), "contact": contact}


class PhysicsDecoders(nn.Module):
    """``s_eff`` and the consequence heads on a frozen world model's latents (see the module docstring)."""

    def __init__(self, ctx_dim: int, latent_dim: int, n_materials: int, max_speed: float,
                 cfg: PhysicsDecoderConfig = PhysicsDecoderConfig(), envelope: EnvelopeConstants | None = None):
        super().__init__()
        self.cfg, self.n_materials = cfg, n_materials
        self.ctx_dim, self.latent_dim = int(ctx_dim), int(latent_dim)
        if cfg.speed_head == "mlp" and envelope is not None:
            raise ArgumentError("the mlp speed head takes no EnvelopeConstants (they belong to the envelope head)")
        self.envelope = envelope
        self.register_buffer("max_speed", torch.tensor(float(max_speed)))
        # drawn for either head, so that the consequence heads start from the same weights whichever speed head
        speed_mlp = mlp([ctx_dim + 2 * n_materials + 1, cfg.hidden, cfg.hidden, 1])
        if cfg.speed_head == "mlp":
            self.speed_net = speed_mlp
        # the consequence heads read the context, the latent at t and at t+K, and the mean commanded speed
        self.consequence_net = mlp([ctx_dim + 2 * latent_dim + 2, cfg.hidden, cfg.hidden, 4])
        if cfg.speed_head == "mlp":
            return
        if envelope is None:
            raise ArgumentError("the envelope speed head (the default) needs EnvelopeConstants: pass "
                                "EnvelopeConstants.for_model(world_model, robot), or PhysicsDecoderConfig("
                                "speed_head='mlp')")
        if len(envelope.meta_mean) > ctx_dim or len(envelope.meta_std) != len(envelope.meta_mean):
            raise ArgumentError(f"EnvelopeConstants hold meta statistics of {len(envelope.meta_mean)} / "
                                f"{len(envelope.meta_std)} columns for a context of {ctx_dim}")
        self.register_buffer("meta_mean", torch.tensor(envelope.meta_mean, dtype=torch.float32))
        self.register_buffer("meta_std", torch.tensor(envelope.meta_std, dtype=torch.float32))
        # the ground at x (braking friction, and the rolling coefficient when it reads the latent) and the actuation
        # (delay, time constant); the rolling coefficient from the map and the robot otherwise (rolling_net)
        ground = [_logit(FRICTION_INIT / FRICTION_RANGE)]
        if cfg.rolling_reads_latent:
            ground.insert(0, _logit(ROLLING_INIT / ROLLING_RANGE))
        self.ground_net = mlp([ctx_dim + 2 * n_materials, cfg.hidden, cfg.hidden, len(ground)])
        self.actuation_net = mlp([ctx_dim, cfg.hidden, 2])
        if not cfg.rolling_reads_latent:
            self.rolling_net = mlp([len(envelope.meta_mean) + 2 * n_materials, cfg.hidden, cfg.hidden, 1])
        with torch.no_grad():  # start from typical values
            self.ground_net[-1].bias.copy_(torch.tensor(ground))
            self.actuation_net[-1].bias.copy_(torch.tensor([_logit(DELAY_INIT / DELAY_RANGE),
                                                            _logit(TIME_CONSTANT_INIT / TIME_CONSTANT_RANGE)]))
            if not cfg.rolling_reads_latent:
                self.rolling_net[-1].bias.fill_(_logit(ROLLING_INIT / ROLLING_RANGE))

    def speed(self, ctx: torch.Tensor, material: torch.Tensor, nearby: torch.Tensor,
              clearance: torch.Tensor) -> torch.Tensor:
        """``s_eff [N]`` [m/s] for contexts ``ctx [N, c]``, material one-hots ``[N, m]``, nearby multi-hots
        ``[N, m]`` and clearances ``[N]`` [m] (the mlp head reads them clipped at 2 m)."""
        return self.speed_and_estimates(ctx, material, nearby, clearance)[0]

    def speed_and_estimates(self, ctx: torch.Tensor, material: torch.Tensor, nearby: torch.Tensor,
                            clearance: torch.Tensor):
        """``(s_eff [N], estimates)``: :meth:`speed` and, for the envelope head, the :meth:`physical_estimates` it
        was computed from (``None`` for the mlp head), so that training evaluates the networks once."""
        if self.cfg.speed_head == "mlp":
            x = torch.cat([ctx, material, nearby, clearance.clamp(0.0, 2.0).unsqueeze(-1)], -1)
            return self.max_speed * torch.sigmoid(self.speed_net(x).squeeze(-1)), None
        est = self.physical_estimates(ctx, material, nearby)
        return self._envelope_speed(self._meta_part(ctx), est, clearance), est

    def speed_at_cells(self, ctx: torch.Tensor, material: torch.Tensor, nearby: torch.Tensor,
                       clearance: torch.Tensor) -> torch.Tensor:
        """``s_eff [E, F]`` [m/s] of each of ``E`` contexts ``ctx [E, c]`` at the same ``F`` cells (``material``,
        ``nearby`` ``[F, m]``, ``clearance [F]`` [m]): the planner's speed grid, :meth:`speed` of every (context,
        cell) pair to float rounding. The envelope head's networks read a cell only through its material and
        nearby classes, of which a map holds a handful of distinct pairs, so they run once per pair and context
        instead of once per cell (a 40,000-cell grid: about 130 ms a context on one core otherwise); the mlp head
        reads the clearance too and runs per cell."""
        e, f = len(ctx), len(material)
        if self.cfg.speed_head == "mlp":
            return torch.stack([self.speed(ctx[i : i + 1].expand(f, -1), material, nearby, clearance)
                                for i in range(e)])
        pairs, inverse = distinct_rows(torch.cat([material, nearby], -1))
        u, m = len(pairs), material.shape[-1]
        est = self.physical_estimates(ctx.repeat_interleave(u, 0), pairs[:, :m].repeat(e, 1),
                                      pairs[:, m:].repeat(e, 1))
        est = {k: v.view(e, u)[:, inverse] for k, v in est.items()}
        return self._envelope_speed(self._meta_part(ctx).unsqueeze(1), est, clearance.unsqueeze(0))

    def _envelope_speed(self, meta: torch.Tensor, est: dict, clearance: torch.Tensor) -> torch.Tensor:
        """:func:`envelope_speed` of the normalised meta vectors ``meta [..., meta_n]`` (broadcast against the
        estimates and ``clearance`` [m])."""
        meta = meta * self.meta_std + self.meta_mean
        col = lambda k: meta[..., k]  # noqa: E731
        return envelope_speed(col(META_MASS), col(META_PAYLOAD), col(META_WHEEL_RADIUS), col(META_MAX_SPEED),
                              col(META_MAX_ACCEL), est["rolling"], est["friction"], est["delay"],
                              est["time_constant"], clearance.clamp_min(0.0), self.envelope)

    def reads_meta_of(self, model) -> bool:
        """Whether this decoder reads the meta vector of ``model``'s contexts right: always for the mlp head; for
        the envelope head, when it was built with ``model``'s meta statistics."""
        if self.cfg.speed_head == "mlp":
            return True
        norm = model.norm
        return (tuple(norm.meta_mean.shape) == tuple(self.meta_mean.shape)
                and torch.allclose(norm.meta_mean.float(), self.meta_mean.float(), rtol=1e-6, atol=1e-6)
                and torch.allclose(norm.meta_std.float(), self.meta_std.float(), rtol=1e-6, atol=1e-6))

    def _meta_part(self, ctx: torch.Tensor) -> torch.Tensor:
        """The normalised meta vector at the end of the context ``[M, meta_n]``."""
        return ctx[:, -len(self.meta_mean):]

    def _without_mass(self, ctx: torch.Tensor) -> torch.Tensor:
        """The context with the total mass and payload at their training means (0 once normalised): the ground
        and the actuation do not depend on the payload, which reaches ``s_eff`` through the envelope alone."""
        keep = torch.ones(ctx.shape[-1], dtype=ctx.dtype, device=ctx.device)
        first = ctx.shape[-1] - len(self.meta_mean)
        keep[first + META_MASS] = 0.0
        keep[first + META_PAYLOAD] = 0.0
        return ctx * keep

    def physical_estimates(self, ctx: torch.Tensor, material: torch.Tensor, nearby: torch.Tensor) -> dict:
        """The envelope head's estimates ``[N]`` each: ``rolling`` (coefficient at x), ``friction`` (braking),
        ``delay`` [s] and ``time_constant`` [s]."""
        ctx = self._without_mass(ctx)
        g = self.ground_net(torch.cat([ctx, material, nearby], -1))
        a = self.actuation_net(ctx)
        if self.cfg.rolling_reads_latent:
            rolling = g[:, 0]
        else:  # the meta part of the context: the robot's known configuration, its mass held as above
            rolling = self.rolling_net(torch.cat([self._meta_part(ctx), material, nearby], -1))[:, 0]
        return {"rolling": _bounded(rolling, ROLLING_RANGE), "friction": _bounded(g[:, -1], FRICTION_RANGE),
                "delay": _bounded(a[:, 0], DELAY_RANGE), "time_constant": _bounded(a[:, 1], TIME_CONSTANT_RANGE)}

    def consequences(self, ctx, z0, z1, cmd) -> dict:
        """Heads for rollouts from ``z0 [N, d]`` to ``z1 [N, d]`` under commands ``cmd [N, K, 2]``."""
        x = torch.cat([ctx, z0, z1, cmd[..., 0].abs().mean(1, keepdim=True), cmd[..., 1].abs().mean(1, keepdim=True)],
                      -1)
        out = self.consequence_net(x)
        return {"dT": F.softplus(out[:, 0]), "tracking": F.softplus(out[:, 1]), "slip": torch.sigmoid(out[:, 2]),
                "contact_logit": out[:, 3]}


class SceneSpeeds:
    """The per-cell inputs and the ``s*`` targets of the speed decoder for the scenes of a dataset, cached per
    (scene, config, surface)."""

    def __init__(self, root, manifest: dict):
        from ..data.store import load_dataset_scenes

        self.cfg = manifest["config"]
        self.scenes = load_dataset_scenes(root, manifest)
        self.n_materials = N_MATERIAL_CLASSES
        self._targets: dict = {}
        self._inputs: dict = {}

    def robot(self):
        """The first scene's robot, checked to share its motor constants (the envelope head's, not in the meta
        vector) with every other scene's."""
        motors = {(s.robot.max_wheel_torque, s.robot.motor_no_load_speed) for s in self.scenes}
        if len(motors) != 1:
            raise ArgumentError(f"the dataset's scenes carry {len(motors)} different motors (stall torque, no-load "
                                "speed); the envelope speed head takes one robot's")
        return self.scenes[0].robot

    def inputs(self, scene_id: int):
        """``(free cell indices [F, 2] (iy, ix), material one-hot [F, m], nearby multi-hot [F, m], clearance [F])``."""
        if scene_id not in self._inputs:
            scene = self.scenes[scene_id]
            self._inputs[scene_id] = speed_inputs(scene.grid, scene.robot.footprint_radius)
        return self._inputs[scene_id]

    def targets(self, scene_id: int, config_id: int, surface_id: int) -> np.ndarray:
        """``s*`` at the free cells of :meth:`inputs` under the regime."""
        return self._labels(scene_id, config_id, surface_id)[0]

    def estimate_targets(self, scene_id: int, config_id: int, surface_id: int) -> np.ndarray:
        """``[F, 4]`` what the envelope head estimates, as the simulator has it at the free cells of :meth:`inputs`
        under the regime: rolling-resistance coefficient, braking friction, actuation delay [s], motor time constant
        [s] (training labels only, never inputs). The braking friction is the least within the loaded robot's
        stopping reach (:func:`~pcntf_warp._src.sim.speed.braking_friction`), so unlike the others it depends on the
        payload and the actuation: a longer reach takes in more ground."""
        return self._labels(scene_id, config_id, surface_id)[1]

    def _labels(self, scene_id: int, config_id: int, surface_id: int):
        key = (scene_id, config_id, surface_id)
        if key not in self._targets:
            from ..sim.speed import braking_friction, effective_speed_grid

            scene = self.scenes[scene_id]
            payload, delay, tau = self.cfg["configs"][config_id]
            mu, crr = self.cfg["surfaces"][surface_id]
            robot = scene.robot.with_(payload_mass=payload, actuation_delay=delay, motor_time_constant=tau)
            s = effective_speed_grid(scene.grid, robot, friction_scale=mu, rolling_scale=crr)
            iy, ix = self.inputs(scene_id)[0].T
            rolling = np.maximum(scene.grid.rolling_resistance[iy, ix], 0.0) * crr
            est = np.stack([rolling, braking_friction(scene.grid, robot, mu)[iy, ix], np.full_like(rolling, delay),
                            np.full_like(rolling, tau)], -1).astype(np.float32)
            self._targets[key] = (s[iy, ix], est)
        return self._targets[key]


@torch.no_grad()
def window_latents(model, windows, batch_size: int = 128) -> dict:
    """The frozen model's ``ctx = [M, mu_r]``, ``z_t``, ``z_{t+K}`` (a rollout of the window's commands) and the
    commands, plus the labels, for every window of a source."""
    from .windows import as_windows

    windows = as_windows(windows)
    model.eval()
    out = {k: [] for k in ("ctx", "z0", "z1", "cmd", "scene_id", "config_id", "surface_id", "regime")}
    targets = []
    K = model.cfg.horizon
    for s in range(0, len(windows), batch_size):
        b = windows.batch(np.arange(s, min(len(windows), s + batch_size)))
        L = b.history
        state = model.encode(b.rgbd[:, :L], b.proprio[:, :L], b.meta)
        cmd = b.actions[:, L - 1 : L - 1 + K]
        roll = model.rollout(state, cmd)
        out["ctx"].append(state.ctx)
        out["z0"].append(state.z)
        out["z1"].append(roll.z[:, -1])
        out["cmd"].append(cmd)
        for k in ("scene_id", "config_id", "surface_id", "regime"):
            out[k].append(getattr(b, k))
        targets.append(consequence_targets(b, K))
    res = {k: torch.cat(v) for k, v in out.items()}
    res.update({k: torch.cat([t[k] for t in targets]) for k in targets[0]})
    return res


def _speed_batch(lat: dict, speeds: SceneSpeeds, idx: np.ndarray, cells: int, rng: np.random.Generator,
                 estimates: bool = False):
    """``(inputs of PhysicsDecoders.speed, s* [N], estimate targets [N, 4] or None)`` at ``cells`` random free cells
    of each window's scene (the estimate targets with ``estimates``)."""
    ctx, mat, near, clear, tgt, est = [], [], [], [], [], []
    for i in idx:
        sid, cid, gid = (int(lat[k][i]) for k in ("scene_id", "config_id", "surface_id"))
        free, m, n, c = speeds.inputs(sid)
        s = speeds.targets(sid, cid, gid)
        j = rng.integers(0, len(free), size=cells)
        ctx.append(lat["ctx"][i].expand(cells, -1))
        mat.append(torch.from_numpy(m[j]))
        near.append(torch.from_numpy(n[j]))
        clear.append(torch.from_numpy(c[j]))
        tgt.append(torch.from_numpy(s[j]))
        if estimates:
            est.append(torch.from_numpy(speeds.estimate_targets(sid, cid, gid)[j]))
    return ((torch.cat(ctx), torch.cat(mat), torch.cat(near), torch.cat(clear)), torch.cat(tgt),
            torch.cat(est) if estimates else None)


def estimate_loss(est: dict, target: torch.Tensor) -> torch.Tensor:
    """Huber loss of the envelope head's estimates against the simulator's values ``[N, 4]``: the rolling
    coefficient and the braking friction in log (relative errors, floored at ``1e-4``: ground without rolling
    resistance or friction), delay and time constant in units of 0.05 s."""
    log = lambda x: torch.log(x.clamp_min(1e-4))  # noqa: E731
    parts = torch.stack([log(est["rolling"]) - log(target[:, 0]), log(est["friction"]) - log(target[:, 1]),
                         (est["delay"] - target[:, 2]) / 0.05, (est["time_constant"] - target[:, 3]) / 0.05], -1)
    return F.huber_loss(parts, torch.zeros_like(parts))


def train_physics_decoders(lat: dict, speeds: SceneSpeeds, max_speed: float,
                           cfg: PhysicsDecoderConfig = PhysicsDecoderConfig(),
                           envelope: EnvelopeConstants | None = None) -> PhysicsDecoders:
    """Fit :class:`PhysicsDecoders` on the latents of :func:`window_latents` (training windows); the envelope head
    needs ``envelope`` (:meth:`EnvelopeConstants.for_model` of the world model and the dataset's robot)."""
    if len(lat["ctx"]) < 2:
        raise ArgumentError("physics decoders need at least two training windows")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        dec = PhysicsDecoders(lat["ctx"].shape[1], lat["z0"].shape[1], speeds.n_materials, max_speed, cfg, envelope)
    opt = torch.optim.AdamW(dec.parameters(), lr=cfg.lr, weight_decay=1e-4)
    rng = np.random.default_rng(cfg.seed)
    scale = {k: lat[k].std().clamp_min(1e-3) for k in ("dT", "tracking")}
    n = len(lat["ctx"])
    for step in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * step / cfg.steps)))
        idx = rng.integers(0, n, size=min(cfg.batch_windows, n))
        supervise_estimates = cfg.speed_head == "envelope" and cfg.estimate_weight > 0
        x, target, est_target = _speed_batch(lat, speeds, idx, cfg.cells_per_window, rng, supervise_estimates)
        speed, est = dec.speed_and_estimates(*x)
        loss = F.huber_loss(speed, target, delta=cfg.huber_delta) / cfg.huber_delta
        if supervise_estimates:
            loss = loss + cfg.estimate_weight * estimate_loss(est, est_target)
        it = torch.as_tensor(idx)
        c = dec.consequences(lat["ctx"][it], lat["z0"][it], lat["z1"][it], lat["cmd"][it])
        loss = loss + F.huber_loss(c["dT"] / scale["dT"], lat["dT"][it] / scale["dT"])
        loss = loss + F.huber_loss(c["tracking"] / scale["tracking"], lat["tracking"][it] / scale["tracking"])
        loss = loss + F.mse_loss(c["slip"], lat["slip"][it]) * 100.0
        loss = loss + F.binary_cross_entropy_with_logits(c["contact_logit"], lat["contact"][it])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return dec.eval()


@torch.no_grad()
def evaluate_physics_decoders(dec: PhysicsDecoders, lat: dict, speeds: SceneSpeeds, cells: int = 64,
                              seed: int = 1) -> dict:
    """``s_eff`` against ``s*`` (MAE [m/s], median relative error, over ``cells`` random free cells per window)
    and the consequence heads' errors, plus the decoded and true mean speed per payload and per friction scale
    (how the decoded speed moves with the regime)."""
    rng = np.random.default_rng(seed)
    idx = np.arange(len(lat["ctx"]))
    pred, true, payload, friction = [], [], [], []
    for s in range(0, len(idx), 64):
        chunk = idx[s : s + 64]
        x, t, _ = _speed_batch(lat, speeds, chunk, cells, rng)
        pred.append(dec.speed(*x))
        true.append(t)
        payload.append(lat["regime"][chunk, 0].repeat_interleave(cells))
        friction.append(lat["regime"][chunk, 3].repeat_interleave(cells))
    p, t = torch.cat(pred).double(), torch.cat(true).double()
    pay, fr = torch.cat(payload), torch.cat(friction)
    c = dec.consequences(lat["ctx"], lat["z0"], lat["z1"], lat["cmd"])
    out = {
        "s_eff_mae": (p - t).abs().mean().item(),
        "s_eff_rel_error_median": ((p - t).abs() / t.clamp_min(1e-3)).median().item(),
        "s_eff_bias": (p - t).mean().item(),
        "dT_mae": (c["dT"] - lat["dT"]).abs().mean().item(),
        "dT_mean": lat["dT"].mean().item(),
        "tracking_mae": (c["tracking"] - lat["tracking"]).abs().mean().item(),
        "slip_mae": (c["slip"] - lat["slip"]).abs().mean().item(),
        "contact_brier": (torch.sigmoid(c["contact_logit"]) - lat["contact"]).square().mean().item(),
        "contact_rate": lat["contact"].mean().item(),
        "by_payload": {f"{v:g}": {"decoded": p[pay == v].mean().item(), "true": t[pay == v].mean().item()}
                       for v in sorted(set(pay.tolist()))},
        "by_friction_scale": {f"{v:g}": {"decoded": p[fr == v].mean().item(), "true": t[fr == v].mean().item()}
                              for v in sorted(set(fr.tolist()))},
        "windows": len(idx),
    }
    return out


def save_physics_decoders(path, dec: PhysicsDecoders, world_model: str, meta: dict | None = None) -> None:
    """Write the decoders (state_dict, configuration, dimensions, the world model they read, and ``meta``: e.g. what
    they were fine-tuned from) atomically."""
    from ..io import atomic_path

    dims = dict(ctx_dim=dec.ctx_dim, latent_dim=dec.latent_dim, n_materials=dec.n_materials,
                max_speed=float(dec.max_speed), envelope=None if dec.envelope is None else asdict(dec.envelope))
    with atomic_path(path) as tmp:
        torch.save({"kind": "physics_decoders", "config": asdict(dec.cfg), "dims": dims,
                    "state_dict": dec.state_dict(), "world_model": str(world_model), "meta": dict(meta or {})}, tmp)


def load_physics_decoders(path, label: str = "--physics") -> PhysicsDecoders:
    """Read decoders written by :func:`save_physics_decoders` (``label`` names the option in errors)."""
    from pathlib import Path

    from ..errors import CheckpointError

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{label}: no physics-decoder checkpoint at {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"{label}: {path} is not a readable torch checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("kind") != "physics_decoders" or "dims" not in ck:
        raise CheckpointError(f"{label}: {path} is not a physics-decoder checkpoint (written by "
                              "train/train_physics_decoders.py)")
    d = ck["dims"]
    try:  # decoders written before the envelope head have the mlp head and no "speed_head" entry; envelope heads
        # written before rolling_reads_latent read the latent for the rolling coefficient
        written = {"speed_head": "mlp", **ck["config"]}
        cfg = PhysicsDecoderConfig(**{"rolling_reads_latent": written["speed_head"] == "envelope", **written})
        envelope = EnvelopeConstants(**d["envelope"]) if d.get("envelope") is not None else None
        dec = PhysicsDecoders(d["ctx_dim"], d["latent_dim"], d["n_materials"], d["max_speed"], cfg, envelope)
    except (TypeError, ValueError, ArgumentError) as exc:
        raise CheckpointError(f"{label}: {path} holds a bad decoder configuration ({exc})") from None
    try:
        dec.load_state_dict(ck["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"{label}: {path} does not match the decoder architecture ({exc})") from None
    return dec.eval()


def decoder_config_dict(cfg: PhysicsDecoderConfig) -> dict:
    return asdict(cfg)
