"""Batched, differentiable differential-drive rollouts (the Warp kernel of ``kernels.rollout``).

- :class:`SimConfig`: step sizes and regularisations shared by a batch.
- :class:`WorldStack`: one or more scene grids packed for the kernel (rollouts pick a world by index).
- :func:`robot_params`: the per-rollout parameter row from a :class:`RobotSpec` (NumPy or torch, so that payload
  mass can carry gradients into mass and inertia).
- :func:`simulate`: forward rollouts from NumPy or torch inputs to a :class:`Rollout`.
- :func:`rollout_torch`: the same as a ``torch.autograd.Function``; gradients flow to commands, initial state and
  physical parameters through Warp's adjoint kernels, sharded over CPU threads.

See ``kernels/rollout.py`` for the model and its energy bookkeeping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError
from ..runtime import init_warp, resolve_device, run_sharded
from ..scenes.grid import SceneGrid
from ..scenes.robot import GRAVITY, RobotSpec

STATE_FIELDS = ("x", "y", "psi", "vx", "vy", "omega", "w_left", "w_right", "ref_left", "ref_right")
PARAM_FIELDS = ("mass", "yaw_inertia", "wheel_base", "wheel_radius", "footprint_radius", "max_speed", "max_yaw_rate",
                "max_accel", "max_wheel_torque", "motor_no_load_speed", "servo_gain", "wheel_inertia",
                "actuation_delay", "friction_scale", "rolling_scale")
#: Parameter columns that may be zero; all others must be strictly positive.
NONNEGATIVE_PARAMS = ("actuation_delay", "friction_scale", "rolling_scale")
ENERGY_FIELDS = ("actuator_work", "slip_dissipation", "rolling_dissipation", "contact_dissipation")
STATE_DIM, PARAM_DIM = len(STATE_FIELDS), len(PARAM_FIELDS)


@dataclass(frozen=True)
class SimConfig:
    """Shared simulation settings.

    Attributes:
        dt: control period [s]; one command per period.
        substeps: physics substeps per control period.
        gravity: [m/s^2].
        slip_velocity: regularisation of the friction circle [m/s]; traction reaches 71% of its bound at this slip.
        rolling_velocity: regularisation of the rolling-resistance sign [m/s].
        clamp_sharpness: the speed / yaw-rate / slew / torque clamps are C1: the identity up to
            ``limit (1 - 1/sharpness)``, a quadratic blend, and constant from ``limit (1 + 1/sharpness)``.
    """

    dt: float = 0.1
    substeps: int = 4
    gravity: float = GRAVITY
    slip_velocity: float = 0.05
    rolling_velocity: float = 0.05
    clamp_sharpness: float = 20.0

    def __post_init__(self):
        for name in ("dt", "gravity", "slip_velocity", "rolling_velocity", "clamp_sharpness"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ArgumentError(f"SimConfig.{name} must be finite and > 0, got {v}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ArgumentError(f"SimConfig.substeps must be an integer >= 1, got {self.substeps}")

    @property
    def h(self) -> float:
        """Substep length [s]."""
        return self.dt / self.substeps

    def settings(self, steps: int):
        from kernels import rollout as k

        s = k.SimSettings()
        s.dt, s.substeps, s.steps, s.gravity = float(self.dt), int(self.substeps), int(steps), float(self.gravity)
        s.slip_velocity, s.rolling_velocity = float(self.slip_velocity), float(self.rolling_velocity)
        s.clamp_sharpness = float(self.clamp_sharpness)
        return s


class WorldStack:
    """Scene grids packed into flat device arrays: ground fields ``(sdf, mu, C_rr)`` per cell and per-world
    origin, resolution, shape and offset."""

    def __init__(self, grids: list[SceneGrid] | SceneGrid, device: str = "cpu"):
        wp = init_warp()
        grids = [grids] if isinstance(grids, SceneGrid) else list(grids)
        if not grids:
            raise ArgumentError("WorldStack needs at least one SceneGrid")
        self.grids, self.device = grids, resolve_device(device)
        fields = [np.stack([g.sdf, g.friction, g.rolling_resistance], axis=-1).reshape(-1, 3) for g in grids]
        offsets = np.cumsum([0] + [len(f) for f in fields[:-1]])
        self.ground = wp.array(np.concatenate(fields).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.origin = wp.array(np.array([g.origin for g in grids], np.float32), dtype=wp.vec2, device=self.device)
        self.res = wp.array(np.array([g.resolution for g in grids], np.float32), dtype=float, device=self.device)
        self.nx = wp.array(np.array([g.shape[1] for g in grids], np.int32), dtype=int, device=self.device)
        self.ny = wp.array(np.array([g.shape[0] for g in grids], np.int32), dtype=int, device=self.device)
        self.offset = wp.array(offsets.astype(np.int32), dtype=int, device=self.device)

    def __len__(self) -> int:
        return len(self.grids)

    def kernel_args(self) -> list:
        return [self.origin, self.res, self.nx, self.ny, self.offset, self.ground]


def robot_params(robot: RobotSpec, payload_mass=None, friction_scale=1.0, rolling_scale=1.0, actuation_delay=None,
                 xp=np):
    """Parameter row ``[P]`` (see ``PARAM_FIELDS``) for one robot. ``payload_mass``, the ground scales and the delay
    override the spec and may be torch tensors (``xp=torch``), so that gradients reach the payload through mass and
    inertia."""
    payload = robot.payload_mass if payload_mass is None else payload_mass
    mass = robot.mass + payload
    inertia = 0.5 * robot.mass * robot.footprint_radius**2 + payload * robot.payload_gyration_radius**2
    delay = robot.actuation_delay if actuation_delay is None else actuation_delay
    row = [mass, inertia, robot.wheel_base, robot.wheel_radius, robot.footprint_radius, robot.max_speed,
           robot.max_yaw_rate, robot.max_accel, robot.max_wheel_torque, robot.motor_no_load_speed, robot.servo_gain,
           robot.wheel_inertia, delay, friction_scale, rolling_scale]
    if xp is np:
        return np.array([float(v) for v in row], dtype=np.float32)
    ref = next((v for v in row if hasattr(v, "dtype")), None)
    kw = dict(dtype=ref.dtype if ref is not None else xp.float32, device=ref.device if ref is not None else "cpu")
    return xp.stack([v if hasattr(v, "dtype") else xp.tensor(float(v), **kw) for v in row])


def initial_state(x=0.0, y=0.0, psi=0.0, v=0.0, omega=0.0, robot: RobotSpec | None = None) -> np.ndarray:
    """A state row ``[10]`` at pose ``(x, y, psi)`` moving forward at ``v`` [m/s] and turning at ``omega`` [rad/s],
    with the wheels rolling without slip at their servo references (needs ``robot`` when moving)."""
    wl = wr = 0.0
    if v or omega:
        if robot is None:
            raise ArgumentError("initial_state needs the robot to set wheel speeds for a moving start")
        wl = (v - 0.5 * robot.wheel_base * omega) / robot.wheel_radius
        wr = (v + 0.5 * robot.wheel_base * omega) / robot.wheel_radius
    return np.array([x, y, psi, v * math.cos(psi), v * math.sin(psi), omega, wl, wr, wl, wr], dtype=np.float32)


@dataclass
class Rollout:
    """Result of a batch of rollouts (NumPy arrays, or torch tensors from :func:`rollout_torch`).

    Attributes:
        substates: ``[B, T*S+1, 10]`` state after every substep (``STATE_FIELDS``).
        energy: ``[B, T*S, 4]`` energy flows per substep [J] (``ENERGY_FIELDS``).
        contact: ``[B, T*S]`` 1 where the footprint touched an obstacle during the substep.
        substeps: ``S``.
    """

    substates: object
    energy: object
    contact: object
    substeps: int
    params: object = None

    @property
    def states(self):
        """``[B, T+1, 10]`` state at each control step."""
        return self.substates[:, :: self.substeps]

    @property
    def steps(self) -> int:
        return (self.substates.shape[1] - 1) // self.substeps

    def per_step(self, values):
        """Sum ``[B, T*S, ...]`` substep values into ``[B, T, ...]`` control-step values."""
        b, n = values.shape[:2]
        return values.reshape(b, n // self.substeps, self.substeps, *values.shape[2:]).sum(axis=2)

    @property
    def step_energy(self):
        """``[B, T, 4]`` energy flows per control step [J]."""
        return self.per_step(self.energy)

    @property
    def step_contact(self):
        """``[B, T]`` 1 where the robot touched an obstacle during the control step."""
        c = self.per_step(self.contact)
        return (c > 0) * 1.0

    def kinetic_energy(self):
        """``[B, T*S+1]`` kinetic energy [J] of body and wheels after every substep."""
        s, p = self.substates, self.params
        mass, inertia, j_w = (p[:, PARAM_FIELDS.index(n)][:, None] for n in ("mass", "yaw_inertia", "wheel_inertia"))
        return 0.5 * (mass * (s[..., 3] ** 2 + s[..., 4] ** 2) + inertia * s[..., 5] ** 2
                      + j_w * (s[..., 6] ** 2 + s[..., 7] ** 2))

    def energy_residual(self):
        """``[B, T*S]`` kinetic-energy change minus (work - dissipation) per substep [J]: zero to round-off."""
        ke = self.kinetic_energy()
        e = self.energy
        return (ke[:, 1:] - ke[:, :-1]) - (e[..., 0] - e[..., 1] - e[..., 2] - e[..., 3])


def _check_inputs(worlds: WorldStack, world, params, commands, prev_command, state0):
    b = commands.shape[0]
    expect = {"world": (b,), "params": (b, PARAM_DIM), "prev_command": (b, 2), "state0": (b, STATE_DIM)}
    got = {"world": tuple(world.shape), "params": tuple(params.shape), "prev_command": tuple(prev_command.shape),
           "state0": tuple(state0.shape)}
    if commands.ndim != 3 or commands.shape[2] != 2 or commands.shape[1] < 1:
        raise ArgumentError(f"commands must have shape [B, T, 2] with T >= 1, got {tuple(commands.shape)}")
    for name, shape in expect.items():
        if got[name] != shape:
            raise ArgumentError(f"{name} must have shape {list(shape)}, got {list(got[name])}")
    w = np.asarray(world.cpu() if hasattr(world, "cpu") else world)
    if w.size and (w.min() < 0 or w.max() >= len(worlds)):
        raise ArgumentError(f"world indices must lie in [0, {len(worlds) - 1}], got range [{w.min()}, {w.max()}]")
    p = np.asarray(params.detach().cpu() if hasattr(params, "detach") else params)
    if not np.all(np.isfinite(p)):
        raise ArgumentError("params must be finite")
    positive = [i for i, f in enumerate(PARAM_FIELDS) if f not in NONNEGATIVE_PARAMS]
    if np.any(p[:, positive] <= 0) or np.any(p < 0):
        bad = sorted({PARAM_FIELDS[j] for j in np.argwhere((p <= 0) & np.isin(np.arange(PARAM_DIM), positive)
                                                            | (p < 0))[:, 1]})
        raise ArgumentError(f"params must be positive (delay and scales may be zero); bad columns: {bad}")


def _launch(worlds: WorldStack, config: SimConfig, world, params, commands, prev_command, state0, out, adj=None,
            threads=None):
    """Forward (``adj is None``) or adjoint launch of the rollout kernel, sharded over CPU threads."""
    wp = init_warp()
    from kernels import rollout as k

    b, steps = commands.shape[0], commands.shape[1]
    settings = config.settings(steps)
    wp.load_module(k, device=worlds.device)
    states, energy, contact = out

    def launch(first: int, count: int):
        inputs = [settings, world, *worlds.kernel_args(), params, commands, prev_command, state0, first,
                  states, energy, contact]
        if adj is None:
            wp.launch(k.rollout, dim=count, inputs=inputs, device=worlds.device, record_tape=False)
        else:
            wp.launch(k.rollout, dim=count, inputs=inputs, adj_inputs=adj, device=worlds.device, adjoint=True,
                      record_tape=False)

    run_sharded(launch, b, worlds.device, threads)


def _max_step_check(config: SimConfig, params: np.ndarray) -> None:
    # The contact projection cannot tunnel if one substep moves the centre less than the footprint radius.
    reach = 1.5 * params[:, 5] * config.h
    if np.any(reach >= params[:, 4]):
        raise ArgumentError(f"substep too long: 1.5 * max_speed * h = {reach.max():.3f} m reaches the footprint "
                            f"radius {params[:, 4].min():.3f} m; raise SimConfig.substeps")


def simulate(worlds: WorldStack, world, params, commands, prev_command=None, state0=None,
             config: SimConfig = SimConfig(), threads: int | None = None) -> Rollout:
    """Forward rollouts (NumPy in, NumPy out).

    Args:
        worlds: the scene grids.
        world: ``[B]`` world index of each rollout.
        params: ``[B, P]`` parameter rows (:func:`robot_params`), or ``[P]`` broadcast to all.
        commands: ``[B, T, 2]`` commands (v [m/s], omega [rad/s]) per control step.
        prev_command: ``[B, 2]`` command in force before t = 0 (zeros by default).
        state0: ``[B, 8]`` initial states (:func:`initial_state`), or ``[8]`` broadcast to all.
    """
    wp = init_warp()
    commands = np.ascontiguousarray(commands, dtype=np.float32)
    b, steps = commands.shape[0], commands.shape[1] if commands.ndim == 3 else 0
    world = np.broadcast_to(np.asarray(world, dtype=np.int32), (b,)).copy()
    params = np.ascontiguousarray(np.broadcast_to(np.asarray(params, np.float32), (b, PARAM_DIM)))
    prev_command = np.zeros((b, 2), np.float32) if prev_command is None else np.asarray(prev_command, np.float32)
    state0 = np.zeros((b, STATE_DIM), np.float32) if state0 is None else np.asarray(state0, np.float32)
    state0 = np.ascontiguousarray(np.broadcast_to(state0, (b, STATE_DIM)))
    _check_inputs(worlds, world, params, commands, prev_command, state0)
    _max_step_check(config, params)
    dev = worlds.device
    n = steps * config.substeps
    out = (wp.empty((b, n + 1, STATE_DIM), dtype=float, device=dev), wp.empty((b, n, 4), dtype=float, device=dev),
           wp.empty((b, n), dtype=float, device=dev))
    args = (wp.array(world, dtype=int, device=dev), wp.array(params, dtype=float, device=dev),
            wp.array(commands, dtype=wp.vec2, device=dev), wp.array(prev_command, dtype=wp.vec2, device=dev),
            wp.array(state0, dtype=float, device=dev))
    _launch(worlds, config, *args, out=out, threads=threads)
    return Rollout(out[0].numpy(), out[1].numpy(), out[2].numpy(), config.substeps, params)


class RolloutFunction:
    """Namespace for the torch autograd bridge (built lazily so that importing this module needs no torch)."""

    _fn = None

    @classmethod
    def get(cls):
        if cls._fn is None:
            cls._fn = _make_autograd_function()
        return cls._fn


def _make_autograd_function():
    import torch

    wp = init_warp()

    class _Rollout(torch.autograd.Function):
        @staticmethod
        def forward(ctx, params, commands, prev_command, state0, worlds, world, config, threads):
            dev = worlds.device
            b, steps = commands.shape[:2]
            n = steps * config.substeps
            tdev = params.device
            inputs = [t.detach().contiguous().float() for t in (params, commands, prev_command, state0)]
            states = torch.empty((b, n + 1, STATE_DIM), dtype=torch.float32, device=tdev)
            energy = torch.empty((b, n, 4), dtype=torch.float32, device=tdev)
            contact = torch.empty((b, n), dtype=torch.float32, device=tdev)
            wa = _warp_views(wp, inputs, world, (states, energy, contact))
            _launch(worlds, config, *wa["inputs"], out=wa["outputs"], threads=threads)
            ctx.save_for_backward(*inputs, states, energy, contact)
            ctx.worlds, ctx.world, ctx.config, ctx.threads = worlds, world, config, threads
            ctx.mark_non_differentiable(contact)
            return states, energy, contact

        @staticmethod
        def backward(ctx, g_states, g_energy, _g_contact):
            params, commands, prev_command, state0, states, energy, contact = ctx.saved_tensors
            grads_in = [torch.zeros_like(t) for t in (params, commands, prev_command, state0)]
            g_states = torch.zeros_like(states) if g_states is None else g_states.contiguous().clone()
            g_energy = torch.zeros_like(energy) if g_energy is None else g_energy.contiguous().clone()
            fwd = _warp_views(wp, [params, commands, prev_command, state0], ctx.world, (states, energy, contact))
            adj = _warp_views(wp, grads_in, None, (g_states, g_energy, torch.zeros_like(contact)))
            from kernels import rollout as k

            # Only params, commands, prev_command, state0 and the outputs carry adjoints; the rest are constants.
            adj_inputs = [k.SimSettings(), None, None, None, None, None, None, None, *adj["inputs"], 0,
                          *adj["outputs"]]
            _launch(ctx.worlds, ctx.config, *fwd["inputs"], out=fwd["outputs"], adj=adj_inputs, threads=ctx.threads)
            return (*grads_in, None, None, None, None)

    return _Rollout


def _warp_views(wp, inputs, world, outputs):
    """Zero-copy Warp views of torch tensors in the kernel's dtypes."""
    params, commands, prev_command, state0 = inputs
    views = [wp.from_torch(params, dtype=wp.float32), wp.from_torch(commands, dtype=wp.vec2),
             wp.from_torch(prev_command, dtype=wp.vec2), wp.from_torch(state0, dtype=wp.float32)]
    w = None if world is None else world
    outs = (wp.from_torch(outputs[0], dtype=wp.float32), wp.from_torch(outputs[1], dtype=wp.float32),
            wp.from_torch(outputs[2], dtype=wp.float32))
    return {"inputs": [w, *views], "outputs": outs} if world is not None else {"inputs": views, "outputs": outs}


def rollout_torch(worlds: WorldStack, world, params, commands, prev_command=None, state0=None,
                  config: SimConfig = SimConfig(), threads: int | None = None) -> Rollout:
    """Differentiable rollouts on torch tensors: gradients of the returned ``substates`` and ``energy`` flow to
    ``params [B, P]``, ``commands [B, T, 2]``, ``prev_command [B, 2]`` and ``state0 [B, 8]``."""
    import torch

    wp = init_warp()
    b = commands.shape[0]
    dev = commands.device
    if prev_command is None:
        prev_command = torch.zeros((b, 2), device=dev)
    if state0 is None:
        state0 = torch.zeros((b, STATE_DIM), device=dev)
    params = params.expand(b, PARAM_DIM) if params.ndim == 1 else params
    state0 = state0.expand(b, STATE_DIM) if state0.ndim == 1 else state0
    world_np = np.broadcast_to(np.asarray(world.cpu() if hasattr(world, "cpu") else world, np.int32), (b,)).copy()
    _check_inputs(worlds, world_np, params, commands, prev_command, state0)
    _max_step_check(config, params.detach().cpu().numpy())
    world_wp = wp.array(world_np, dtype=int, device=worlds.device)
    states, energy, contact = RolloutFunction.get().apply(params, commands, prev_command, state0, worlds, world_wp,
                                                          config, threads)
    return Rollout(states, energy, contact, config.substeps, params)
