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
from ..scenes.grid import MAX_FRICTION, SceneGrid
from ..scenes.robot import GRAVITY, RobotSpec

STATE_FIELDS = ("x", "y", "psi", "vx", "vy", "omega", "w_left", "w_right", "ref_left", "ref_right")
PARAM_FIELDS = ("mass", "yaw_inertia", "wheel_base", "wheel_radius", "footprint_radius", "max_speed", "max_yaw_rate",
                "max_accel", "max_wheel_torque", "motor_no_load_speed", "servo_gain", "actuation_delay", "friction_scale", "rolling_scale")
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
        #: ``[W]`` the largest ground friction of each world [-]
        self.max_friction = np.array([float(np.max(g.friction, initial=0.0)) for g in grids])
        for i, mu in enumerate(self.max_friction):
            if not (np.isfinite(mu) and mu <= MAX_FRICTION):
                raise ArgumentError(f"grid {i}: ground friction must lie in [0, {MAX_FRICTION}], got {mu}")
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
           delay, friction_scale, rolling_scale]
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
        params: ``[B, P]`` the parameter rows used.
        dt: control period [s].
    """

    substates: object
    energy: object
    contact: object
    substeps: int
    params: object = None
    dt: float = 0.1  # control period [s]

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
        """``[B, T*S+1]`` kinetic energy [J] of the body after every substep (the wheels are massless)."""
        s, p = self.substates, self.params
        mass, inertia = (p[:, PARAM_FIELDS.index(n)][:, None] for n in ("mass", "yaw_inertia"))
        return 0.5 * (mass * (s[..., 3] ** 2 + s[..., 4] ** 2) + inertia * s[..., 5] ** 2)

    def energy_residual(self):
        """``[B, T*S]`` kinetic-energy change minus (work - dissipation) per substep [J]: zero to round-off."""
        ke = self.kinetic_energy()
        e = self.energy
        return (ke[:, 1:] - ke[:, :-1]) - (e[..., 0] - e[..., 1] - e[..., 2] - e[..., 3])


def _check_inputs(worlds: WorldStack, world, params, commands, prev_command, state0):
    b = commands.shape[0]
    history = prev_command.shape[1] if prev_command.ndim == 3 else -1
    expect = {"world": (b,), "params": (b, PARAM_DIM), "prev_command": (b, max(history, 1), 2),
              "state0": (b, STATE_DIM)}
    got = {"world": tuple(world.shape), "params": tuple(params.shape), "prev_command": tuple(prev_command.shape),
           "state0": tuple(state0.shape)}
    if commands.ndim != 3 or commands.shape[2] != 2 or commands.shape[1] < 1:
        raise ArgumentError(f"commands must have shape [B, T, 2] with T >= 1, got {tuple(commands.shape)}")
    for name, shape in expect.items():
        if got[name] != shape:
            raise ArgumentError(f"{name} must have shape {list(shape)}, got {list(got[name])}")
    w = np.broadcast_to(_numpy(world), (b,))
    if w.size and (w.min() < 0 or w.max() >= len(worlds)):
        raise ArgumentError(f"world indices must lie in [0, {len(worlds) - 1}], got range [{w.min()}, {w.max()}]")
    for name, value in (("params", params), ("commands", commands), ("prev_command", prev_command),
                        ("state0", state0)):
        a = _numpy(value)
        finite = np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
        if not finite.all():
            bad = np.flatnonzero(~finite)
            raise ArgumentError(f"{name} must be finite; non-finite values in rollout(s) {bad[:8].tolist()}"
                                f"{' ...' if len(bad) > 8 else ''}")
    p = _numpy(params)
    friction = p[:, PARAM_FIELDS.index("friction_scale")] * worlds.max_friction[w.astype(np.int64)]
    if np.any(friction > MAX_FRICTION):
        bad = np.flatnonzero(friction > MAX_FRICTION)
        raise ArgumentError(f"friction_scale times the ground's largest friction must be <= {MAX_FRICTION}, got "
                            f"{friction[bad[0]]:.3g} in rollout {int(bad[0])}")
    positive = [i for i, f in enumerate(PARAM_FIELDS) if f not in NONNEGATIVE_PARAMS]
    if np.any(p[:, positive] <= 0) or np.any(p < 0):
        bad = sorted({PARAM_FIELDS[j] for j in np.argwhere((p <= 0) & np.isin(np.arange(PARAM_DIM), positive)
                                                            | (p < 0))[:, 1]})
        raise ArgumentError(f"params must be positive (delay and scales may be zero); bad columns: {bad}")


def _numpy(a) -> np.ndarray:
    return np.asarray(a.detach().cpu() if hasattr(a, "detach") else a)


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
    speed, radius = params[:, PARAM_FIELDS.index("max_speed")], params[:, PARAM_FIELDS.index("footprint_radius")]
    reach = 1.5 * speed * config.h
    if np.any(reach >= radius):
        raise ArgumentError(f"substep too long: 1.5 * max_speed * h = {reach.max():.3f} m reaches the footprint "
                            f"radius {radius.min():.3f} m; raise SimConfig.substeps")


class RolloutEngine:
    """Preallocated buffers and launches for repeated rollouts of one batch shape (a planner's inner loop).

    ``set_inputs`` copies inputs into the device buffers, ``forward`` launches the rollout kernel, ``backward``
    the adjoint kernel with the given output gradients; results are read from ``states``, ``energy`` and
    ``contact`` (NumPy views on CPU, so copy them if they must outlive the next call). With ``capture=True`` on a
    single thread, the launches are recorded once in a Warp graph and replayed, which removes the per-launch
    Python overhead.
    """

    def __init__(self, worlds: WorldStack, batch: int, steps: int, config: SimConfig = SimConfig(),
                 threads: int | None = None, requires_grad: bool = False, capture: bool = False, history: int = 1):
        wp = init_warp()
        from kernels import rollout as k

        if batch < 1 or steps < 1 or history < 1:
            raise ArgumentError(f"RolloutEngine needs batch, steps and history >= 1, got {batch}, {steps}, {history}")
        self.worlds, self.batch, self.steps, self.config, self.threads = worlds, batch, steps, config, threads
        self.history = history
        dev = worlds.device
        n = steps * config.substeps
        self._in = dict(world=wp.zeros(batch, dtype=int, device=dev),
                        params=wp.zeros((batch, PARAM_DIM), dtype=float, device=dev),
                        commands=wp.zeros((batch, steps), dtype=wp.vec2, device=dev),
                        prev_command=wp.zeros((batch, history), dtype=wp.vec2, device=dev),
                        state0=wp.zeros((batch, STATE_DIM), dtype=float, device=dev))
        self._out = (wp.zeros((batch, n + 1, STATE_DIM), dtype=float, device=dev),
                     wp.zeros((batch, n, 4), dtype=float, device=dev), wp.zeros((batch, n), dtype=float, device=dev))
        self._adj = None
        if requires_grad:
            self._adj_in = {name: wp.zeros_like(a) for name, a in self._in.items() if name != "world"}
            self._adj_out = tuple(wp.zeros_like(a) for a in self._out)
            self._adj = [k.SimSettings(), None, None, None, None, None, None, None, self._adj_in["params"],
                         self._adj_in["commands"], self._adj_in["prev_command"], self._adj_in["state0"], 0,
                         *self._adj_out]
        wp.load_module(k, device=dev)
        self._graphs = {}
        self._capture = capture and (threads == 1 or not dev.startswith("cpu"))

    def set_inputs(self, world=None, params=None, commands=None, prev_command=None, state0=None) -> None:
        """Copy the given inputs (NumPy, broadcast to the batch) into the device buffers; others keep their value.

        ``prev_command`` is the command history ``[B, H, 2]`` before t = 0, oldest first (``H = history``); a single
        command ``[2]`` or ``[B, 2]`` fills the whole history (the robot had been commanded it for a while).
        """
        shapes = {"world": (self.batch,), "params": (self.batch, PARAM_DIM), "commands": (self.batch, self.steps, 2),
                  "prev_command": (self.batch, self.history, 2), "state0": (self.batch, STATE_DIM)}
        given = dict(world=world, params=params, commands=commands, prev_command=prev_command, state0=state0)
        for name, value in given.items():
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.int32 if name == "world" else np.float32)
            if name == "prev_command" and arr.ndim == 2:
                arr = arr[:, None]
            try:
                arr = np.broadcast_to(arr, shapes[name])
            except ValueError:
                raise ArgumentError(f"{name} must broadcast to shape {list(shapes[name])}, got {list(arr.shape)}") from None
            self._in[name].assign(np.ascontiguousarray(arr))
        _check_inputs(self.worlds, self._in["world"].numpy(), self._in["params"].numpy(),
                      self._in["commands"].numpy(), self._in["prev_command"].numpy(), self._in["state0"].numpy())
        _max_step_check(self.config, self._in["params"].numpy())

    @property
    def inputs(self) -> dict:
        """Writable NumPy views of the CPU input buffers, for hot loops that refill commands without validation."""
        if not self.worlds.device.startswith("cpu"):
            raise ArgumentError("RolloutEngine.inputs views exist on CPU only; use set_inputs on CUDA")
        return {name: a.numpy() for name, a in self._in.items()}

    def _args(self):
        i = self._in
        return i["world"], i["params"], i["commands"], i["prev_command"], i["state0"]

    def _run(self, kind: str) -> None:
        wp = init_warp()
        adj = None if kind == "forward" else self._adj
        if not self._capture:
            _launch(self.worlds, self.config, *self._args(), out=self._out, adj=adj, threads=self.threads)
            return
        graph = self._graphs.get(kind)
        if graph is None:
            with wp.ScopedCapture(device=self.worlds.device) as cap:
                _launch(self.worlds, self.config, *self._args(), out=self._out, adj=adj, threads=1)
            graph = self._graphs[kind] = cap.graph
        wp.capture_launch(graph)

    def forward(self) -> None:
        """Run the rollouts on the current inputs."""
        self._run("forward")

    def backward(self, grad_states=None, grad_energy=None):
        """Back-propagate output gradients (``[B, T*S+1, 10]`` and ``[B, T*S, 4]``, zeros if ``None``) through the
        last forward; return ``(d params, d commands, d prev_command, d state0)`` as NumPy arrays."""
        if self._adj is None:
            raise ArgumentError("this RolloutEngine was built with requires_grad=False")
        for a in self._adj_in.values():
            a.zero_()
        for a, g in zip(self._adj_out[:2], (grad_states, grad_energy)):
            if g is None:
                a.zero_()
            else:
                a.assign(np.ascontiguousarray(g, dtype=np.float32))
        self._run("backward")
        return tuple(self._adj_in[n].numpy().reshape(self._adj_in[n].shape + (() if n in ("params", "state0") else (
            2,))) for n in ("params", "commands", "prev_command", "state0"))

    @property
    def result(self) -> Rollout:
        """The last forward's outputs as a :class:`Rollout` of NumPy views."""
        return Rollout(self._out[0].numpy(), self._out[1].numpy(), self._out[2].numpy(), self.config.substeps,
                       self._in["params"].numpy(), self.config.dt)


def simulate(worlds: WorldStack, world, params, commands, prev_command=None, state0=None,
             config: SimConfig = SimConfig(), threads: int | None = None) -> Rollout:
    """Forward rollouts (NumPy in, NumPy out).

    Args:
        worlds: the scene grids.
        world: ``[B]`` world index of each rollout (or one index for all).
        params: ``[B, P]`` parameter rows (:func:`robot_params`), or ``[P]`` broadcast to all.
        commands: ``[B, T, 2]`` commands (v [m/s], omega [rad/s]) per control step.
        prev_command: ``[B, H, 2]`` commands of the H control steps before t = 0, oldest first (what a delay
            reaches back to), or ``[B, 2]`` / ``[2]`` for a constant past; zeros by default.
        state0: ``[B, 10]`` initial states (:func:`initial_state`), or ``[10]`` broadcast to all.
    """
    commands = np.asarray(commands, dtype=np.float32)
    if commands.ndim != 3 or commands.shape[2] != 2 or commands.shape[1] < 1 or commands.shape[0] < 1:
        raise ArgumentError(f"commands must have shape [B, T, 2] with B, T >= 1, got {list(commands.shape)}")
    history = np.asarray(prev_command).shape[1] if prev_command is not None and np.ndim(prev_command) == 3 else 1
    engine = RolloutEngine(worlds, commands.shape[0], commands.shape[1], config, threads, history=history)
    engine.set_inputs(world=world, params=params, commands=commands,
                      prev_command=np.zeros(2, np.float32) if prev_command is None else prev_command,
                      state0=np.zeros(STATE_DIM, np.float32) if state0 is None else state0)
    engine.forward()
    r = engine.result
    return Rollout(r.substates.copy(), r.energy.copy(), r.contact.copy(), r.substeps, r.params.copy(), config.dt)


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
    """Zero-copy Warp views of torch tensors in the kernel's dtypes (gradients are handled by hand, so the views
    carry none)."""
    def view(t, dtype):
        return wp.from_torch(t, dtype=dtype, requires_grad=False)

    params, commands, prev_command, state0 = inputs
    views = [view(params, wp.float32), view(commands, wp.vec2), view(prev_command, wp.vec2), view(state0, wp.float32)]
    outs = tuple(view(o, wp.float32) for o in outputs)
    return {"inputs": [world, *views], "outputs": outs} if world is not None else {"inputs": views, "outputs": outs}


def rollout_torch(worlds: WorldStack, world, params, commands, prev_command=None, state0=None,
                  config: SimConfig = SimConfig(), threads: int | None = None) -> Rollout:
    """Differentiable rollouts on torch tensors: gradients of the returned ``substates`` and ``energy`` flow to
    ``params [B, P]``, ``commands [B, T, 2]``, ``prev_command [B, H, 2]`` (or ``[B, 2]``: one step of history)
    and ``state0 [B, 10]``."""
    import torch

    wp = init_warp()
    b = commands.shape[0]
    dev = commands.device
    if prev_command is None:
        prev_command = torch.zeros((b, 1, 2), device=dev)
    elif prev_command.ndim == 2:
        prev_command = prev_command[:, None]
    if state0 is None:
        state0 = torch.zeros((b, STATE_DIM), device=dev)
    params = params.expand(b, PARAM_DIM) if params.ndim == 1 else params
    state0 = state0.expand(b, STATE_DIM) if state0.ndim == 1 else state0
    if str(dev) != worlds.device and not (str(dev) == "cuda" and worlds.device == "cuda:0"):
        raise ArgumentError(f"the tensors are on {dev} but the worlds on {worlds.device}; build the WorldStack with "
                            f"device={str(dev)!r}")
    world_np = np.broadcast_to(np.asarray(world.cpu() if hasattr(world, "cpu") else world, np.int32), (b,)).copy()
    _check_inputs(worlds, world_np, params, commands, prev_command, state0)
    _max_step_check(config, params.detach().cpu().numpy())
    world_wp = wp.array(world_np, dtype=int, device=worlds.device)
    states, energy, contact = RolloutFunction.get().apply(params, commands, prev_command, state0, worlds, world_wp,
                                                          config, threads)
    return Rollout(states, energy, contact, config.substeps, params, config.dt)
