"""The one closed loop of the project: :class:`NavVectorEnv`, a batch of robots stepped on the Warp simulator.

Every closed-loop episode (the demo, the world-model dataset generator, the navigation benchmark) runs through this
class. It is a vector environment with *explicit* resets (no autoreset), so the episodes of a batch stay paired
across methods: a robot that terminates keeps its final state (its later commands are replaced by a stop) until the
whole batch is reset.

Observations (``dict`` of arrays with a leading batch axis), as the robot senses them at the step, before its command:

- ``rgb`` ``uint8 [B, 3, H, W]`` and ``depth`` ``float32 [B, H, W]`` [m] (0 = no return) of the forward camera,
  quantised as the world-model datasets store them (``camera=None`` turns rendering off);
- ``imu`` ``float32 [B, 5]``: specific force ``a_x, a_y`` [m/s^2], yaw rate [rad/s], wheel odometry ``v`` [m/s] and
  ``omega`` [rad/s] (``IMU_FIELDS``; the ``proprio`` channels of the datasets without the previous command);
- ``prev_command`` ``float32 [B, 2]``: the command of the previous step (``(v, omega)`` [m/s, rad/s]);
- ``pose`` ``float32 [B, 3]`` (x, y, yaw) [m, m, rad]: localisation on the known map, assumed, as in the paper;
- ``goal`` ``float32 [B, 2]`` [m].

``step(commands)`` returns ``(obs, reward, terminated, truncated, info)``: ``reward`` is ``-dt`` per step while
running (the return is minus the elapsed time), ``terminated`` is set from the step a robot reaches the goal
(``goal_radius``) or touches an obstacle (when ``terminate_on_collision``), ``truncated`` from the step it runs out
of ``max_steps``; both stay set. ``info`` holds the ground truth of the step: ``state [B, 10]``
(``STATE_FIELDS``), ``substates [B, S, 10]``, ``energy [B, S, 4]`` (``ENERGY_FIELDS``, per substep [J]),
``contact [B, S]``, ``goal_reached``, ``collision``, ``done_step`` (-1 while running) and ``elapsed`` [s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError


@dataclass(frozen=True)
class Regime:
    """A physical regime: the robot's configuration (payload [kg], actuation delay [s], motor time constant [s])
    and the ground modifier (scales of every material's friction and rolling resistance)."""

    payload_mass: float = 0.0
    actuation_delay: float = 0.0
    motor_time_constant: float = 0.1
    friction_scale: float = 1.0
    rolling_scale: float = 1.0

    def __post_init__(self):
        for name in ("payload_mass", "actuation_delay"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError(f"Regime.{name} must be finite and >= 0, got {v!r}")
        for name in ("motor_time_constant", "friction_scale", "rolling_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ArgumentError(f"Regime.{name} must be finite and > 0, got {v!r}")

    @classmethod
    def from_vector(cls, values) -> "Regime":
        """From a row of the datasets' ``regime`` array (``REGIME_FIELDS`` order)."""
        return cls(*(float(v) for v in values))

    def vector(self) -> list[float]:
        """The ``REGIME_FIELDS`` row."""
        return [self.payload_mass, self.actuation_delay, self.motor_time_constant, self.friction_scale,
                self.rolling_scale]

    def robot(self, base):
        """``base`` (a :class:`~pcntf_warp._src.scenes.robot.RobotSpec`) under this regime's configuration."""
        return base.with_(payload_mass=self.payload_mass, actuation_delay=self.actuation_delay,
                          motor_time_constant=self.motor_time_constant)

    def params(self, base) -> np.ndarray:
        """The simulator's parameter row ``[P]`` of ``base`` under this regime."""
        from ..sim.params import robot_params

        return robot_params(self.robot(base), friction_scale=self.friction_scale, rolling_scale=self.rolling_scale)

    def speed_grid(self, grid, base) -> np.ndarray:
        """``[ny, nx]`` the simulator's physics-speed envelope ``s*`` [m/s] of ``base`` on ``grid`` under this regime
        (:func:`~pcntf_warp._src.sim.speed.effective_speed_grid`)."""
        from ..sim.speed import effective_speed_grid

        return effective_speed_grid(grid, self.robot(base), friction_scale=self.friction_scale,
                                    rolling_scale=self.rolling_scale)


@dataclass(frozen=True)
class EnvConfig:
    """What the environment simulates and senses.

    ``history``: the command history the simulator keeps, in steps (an actuation delay reaches back
    ``ceil(delay / dt)`` steps; at least that many are needed for every regime of a batch).
    """

    max_steps: int = 300
    goal_radius: float = 0.3  # [m]
    terminate_on_collision: bool = True
    history: int = 3
    camera: object = field(default=None)  # a CameraConfig, or None for no rendering
    imu: object = field(default=None)  # an ImuConfig (None: the default noise)
    render: bool = True

    def __post_init__(self):
        if self.max_steps < 1 or self.history < 1:
            raise ArgumentError(f"EnvConfig needs max_steps and history >= 1, got {self.max_steps}, {self.history}")
        if not self.goal_radius > 0:
            raise ArgumentError(f"EnvConfig.goal_radius must be > 0 [m], got {self.goal_radius}")

    def camera_config(self):
        from ..sim.sensors import CameraConfig

        return self.camera if self.camera is not None else CameraConfig()

    def imu_config(self):
        from ..sim.sensors import ImuConfig

        return self.imu if self.imu is not None else ImuConfig()


def history_for(delays, dt: float) -> int:
    """The command-history length [steps] a set of actuation delays [s] needs."""
    return max(1, math.ceil(max(delays, default=0.0) / dt - 1e-9))


class NavVectorEnv:
    """A batch of robots in one or more scenes (world index = position in ``scenes``); see the module docstring.

    ``reset(starts, params, world=0, goals=None, seed=0)`` places the batch; ``goals=None`` means no goal (the
    dataset generator's exploration) and no goal termination.
    """

    def __init__(self, scenes, config: EnvConfig = EnvConfig(), sim=None, device: str = "cpu"):
        from ..sim.config import SimConfig
        from ..sim.worlds import WorldStack

        self.scenes = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
        if not self.scenes:
            raise ArgumentError("NavVectorEnv needs at least one scene")
        self.config, self.sim = config, sim or SimConfig()
        self.device = device
        self.worlds = WorldStack([s.grid for s in self.scenes], device=device)
        self._renderer = None
        self._engine = None
        self.batch = 0

    # -- episode control --------------------------------------------------------------------------------------
    def reset(self, starts, params, world=0, goals=None, seed: int = 0, max_steps=None) -> dict:
        """Start a batch: poses ``starts [B, 3]`` (x, y, yaw), parameter rows ``params [B, P]``
        (:meth:`Regime.params`), worlds ``[B]`` or one index, goals ``[B, 2]`` or None, sensor-noise ``seed``,
        per-robot step limits ``max_steps [B]`` (default ``config.max_steps``). Returns the first observation."""
        from ..sim.params import initial_state
        from ..sim.rollout import RolloutEngine

        starts = np.asarray(starts, np.float64)
        if starts.ndim != 2 or starts.shape[1] != 3 or not np.isfinite(starts).all():
            raise ArgumentError(f"starts must be finite [B, 3] poses (x, y, yaw), got shape {list(starts.shape)}")
        b = len(starts)
        params = np.broadcast_to(np.asarray(params, np.float32), (b, np.shape(params)[-1])).copy()
        world = np.broadcast_to(np.asarray(world, np.int64), (b,)).copy()
        if world.min() < 0 or world.max() >= len(self.scenes):
            raise ArgumentError(f"world indices must lie in [0, {len(self.scenes) - 1}], got {world.tolist()}")
        if goals is not None:
            goals = np.asarray(goals, np.float64)
            if goals.shape != (b, 2) or not np.isfinite(goals).all():
                raise ArgumentError(f"goals must be finite [B={b}, 2] points, got shape {list(goals.shape)}")
        limit = np.broadcast_to(np.asarray(self.config.max_steps if max_steps is None else max_steps), (b,))
        if (limit < 1).any():
            raise ArgumentError(f"max_steps must be >= 1, got {limit.tolist()}")
        if self._engine is None or self._engine.batch != b:
            self._engine = RolloutEngine(self.worlds, b, 1, self.sim, history=self.config.history)
        self.batch, self.world, self.params, self.goals, self.seed = b, world, params, goals, int(seed)
        self.max_steps = limit.astype(np.int64)
        self.state = np.stack([initial_state(*s) for s in starts])
        self.past = np.zeros((b, self.config.history, 2), np.float32)
        self.t = 0
        self.done_step = np.full(b, -1, np.int64)
        self.goal_reached = np.zeros(b, bool)
        self.collision = np.zeros(b, bool)
        self.truncated = np.zeros(b, bool)
        return self._observe(self.state[:, None])

    @property
    def done(self) -> np.ndarray:
        return self.done_step >= 0

    def step(self, commands):
        """Apply ``commands [B, 2]`` ((v, omega) [m/s, rad/s], held for ``dt``) for one control step."""
        if self._engine is None or self.batch == 0:
            raise ArgumentError("NavVectorEnv.step before reset")
        cmd = np.asarray(commands, np.float32)
        if cmd.shape != (self.batch, 2) or not np.isfinite(cmd).all():
            raise ArgumentError(f"commands must be finite [B={self.batch}, 2] (v, omega), got {list(cmd.shape)}")
        done = self.done
        if done.any():
            cmd = np.where(done[:, None], np.float32(0.0), cmd)
        eng = self._engine
        eng.set_inputs(world=self.world, params=self.params, commands=cmd[:, None], prev_command=self.past,
                       state0=self.state)
        eng.forward()
        r = eng.result
        sub = r.substates
        substates, energy, contact = sub[:, 1:].copy(), r.energy.copy(), r.contact.copy()
        if done.any():  # a finished robot stays where it ended
            substates[done] = self.state[done, None]
            energy[done] = 0.0
            contact[done] = 0.0
        prev_state = self.state
        self.state = substates[:, -1].copy()
        self.past = np.concatenate([self.past[:, 1:], cmd[:, None]], axis=1)
        self.t += 1
        running = ~done
        hit = running & (contact.max(axis=1) > 0)
        self.collision |= hit
        reached = np.zeros(self.batch, bool)
        if self.goals is not None:
            reached = running & (np.linalg.norm(self.state[:, :2] - self.goals, axis=1) < self.config.goal_radius)
        self.goal_reached |= reached
        term = reached | (hit & self.config.terminate_on_collision)
        trunc = running & ~term & (self.t >= self.max_steps)
        self.truncated |= trunc
        self.done_step[running & (term | trunc)] = self.t
        reward = np.where(running, -self.sim.dt, 0.0)
        obs = self._observe(np.concatenate([prev_state[:, None], substates], axis=1))
        info = dict(state=self.state.copy(), substates=substates, energy=energy, contact=contact,
                    goal_reached=self.goal_reached.copy(), collision=self.collision.copy(),
                    done_step=self.done_step.copy(), elapsed=self.t * self.sim.dt)
        terminated = self.goal_reached | (self.collision & self.config.terminate_on_collision)
        return obs, reward, terminated, self.truncated.copy(), info

    # -- sensing ----------------------------------------------------------------------------------------------
    def _observe(self, subs: np.ndarray) -> dict:
        """The observation after the substates ``subs [B, n, 10]`` (n = 1 at reset, S + 1 after a step)."""
        obs = dict(imu=self._imu(subs), prev_command=self.past[:, -1].copy(),
                   pose=self.state[:, :3].astype(np.float32),
                   goal=(self.goals if self.goals is not None else np.full((self.batch, 2), np.nan)).astype(np.float32))
        if self.config.render:
            rgbd = self.render(self.state[:, :3])
            obs["rgb"] = np.clip(np.round(rgbd[:, :3] * 255), 0, 255).astype(np.uint8)
            obs["depth"] = rgbd[:, 3].astype(np.float16).astype(np.float32)
        return obs

    def _imu(self, subs: np.ndarray) -> np.ndarray:
        from ..sim.result import Rollout
        from ..sim.sensors import imu_odometry

        roll = Rollout(subs, None, None, self.sim.substeps, self.params, self.sim.dt)
        seed = int(np.random.default_rng([self.seed, 3, self.t]).integers(2**31))
        return imu_odometry(roll, self.config.imu_config(), seed=seed, device=self.device)[:, -1].astype(np.float32)

    def render(self, poses) -> np.ndarray:
        """``[B, 4, H, W]`` RGB-D frames at ``poses [B, 3]`` in the batch's worlds (noise keyed by seed and step)."""
        from ..sim.sensors import SceneRenderer

        if self._renderer is None:
            self._renderer = SceneRenderer(self.scenes, device=self.device)
        cam = self.config.camera_config()
        return self._renderer.render(poses, self.world, cam, seed=self.seed + 1, frame_offset=self.t * self.batch)
