"""Physics-conditioned traversal speed: the largest speed the robot can sustain, and stop from, at each cell.

``effective_speed_grid`` is the ``s_eff(x)`` of the paper's physics-conditioned Eikonal equation, computed from the
same model the simulator integrates (so it is the ground truth that learned speed decoders are compared with):

- motor limit: on ground of rolling resistance ``C_rr`` each wheel carries the load torque ``C_rr N r``; the DC-motor
  envelope then allows at most ``v_no_load (1 - C_rr N r / tau_stall)``, and the proportional servo droops by
  ``C_rr N r^2 / K`` below the commanded limit;
- braking limit: to stop before an obstacle ``d - r_footprint`` away, travelling ``v t_r`` beyond the ideal stop
  (``braking_reaction_time``: actuation delay, the loaded servo lag, the fading traction of the regularised friction
  circle, one substep) and decelerating at ``a = min(max_accel, mu g, 2 tau_stall / (r m))``:
  ``v t_r + v^2 / (2 a) <= d - r_footprint``. Tested conservative against the simulator's own braking for payloads,
  friction and rolling scales (``tests/test_speed.py``).

Heavier payloads raise ``N`` and ``m``, so gravel slows a loaded robot most and low friction shortens the safe
approach to walls. Free cells get at least ``floor`` [m/s] so the Eikonal equation stays well posed; obstacle and
unknown cells get 0.
"""

from __future__ import annotations

import numpy as np

from ..errors import ArgumentError
from ..scenes.grid import FREE
from ..scenes.robot import GRAVITY, RobotSpec
from .config import SimConfig


def effective_speed_grid(grid, robot: RobotSpec, floor: float | None = None, friction_scale: float = 1.0,
                         rolling_scale: float = 1.0, config: SimConfig = SimConfig()) -> np.ndarray:
    """``[ny, nx]`` physics-conditioned speed [m/s] for ``robot`` (with its payload) on ``grid``, with the ground's
    friction and rolling resistance multiplied by the per-rollout scales (``robot_params``' columns)."""
    floor = 0.05 * robot.max_speed if floor is None else float(floor)
    if not (0 < floor <= robot.max_speed):
        raise ArgumentError(f"floor must lie in (0, max_speed = {robot.max_speed}], got {floor}")
    for name, value in (("friction_scale", friction_scale), ("rolling_scale", rolling_scale)):
        if not (np.isfinite(value) and value >= 0):
            raise ArgumentError(f"{name} must be finite and >= 0, got {value}")
    m = robot.total_mass
    normal = 0.5 * m * GRAVITY
    crr = np.maximum(grid.rolling_resistance, 0.0) * rolling_scale
    load = crr * normal * robot.wheel_radius  # per wheel [N m]
    v_motor = robot.motor_no_load_speed * np.clip(1.0 - load / robot.max_wheel_torque, 0.0, None)
    v_servo = robot.max_speed - load * robot.wheel_radius / robot.servo_gain
    mu = braking_friction(grid, robot, friction_scale, config)
    decel = np.maximum(robot.braking_decel(mu), 1e-6)
    room = np.clip(grid.sdf - robot.footprint_radius, 0.0, None)
    v_brake = _braking_speed(room, decel, braking_reaction_time(robot, mu, config))
    speed = np.minimum(np.minimum(v_motor, v_servo), np.minimum(v_brake, robot.max_speed))
    return np.where(grid.occupancy == FREE, np.maximum(speed, floor), 0.0).astype(np.float32)


def braking_friction(grid, robot: RobotSpec, friction_scale: float = 1.0,
                     config: SimConfig = SimConfig()) -> np.ndarray:
    """``[ny, nx]`` the friction coefficient a stop from each cell brakes with: a stop may slide onto other ground, so
    the lowest friction of the free cells within the longest stopping distance (at ``max_speed`` on the scene's least
    friction). Only free cells count: a stop slides onto ground, never into an obstacle or off the map (before
    2026-12-25 the unknown cells beyond a scene's border, friction 0, put every cell within that distance of them at
    the floor speed: 4-12% of the free cells of 9 of the 12 benchmark scenes; README, "Braking friction from the ground
    alone"). Obstacle and unknown cells keep their own friction."""
    mu = np.maximum(grid.friction, 0.0) * friction_scale
    free = grid.occupancy == FREE
    a_low = max(float(robot.braking_decel(float(mu[free].min(initial=np.inf)))), 1e-6) if np.any(free) else 1.0
    reach = robot.max_speed * braking_reaction_time(robot, a_low / GRAVITY, config) + robot.max_speed**2 / (2 * a_low)
    ground = min_filter(np.where(free, mu, np.inf), int(np.ceil(reach / grid.resolution)))
    return np.where(free, ground, mu)


def braking_reaction_time(robot: RobotSpec, friction, config: SimConfig = SimConfig()):
    """Time [s] of travel at the initial speed that bounds the braking distance's linear part, beyond
    ``v^2 / (2 a)``:

    - the actuation delay, rounded up to whole substeps as the simulator applies it;
    - the servo lag of the *loaded* robot: the gain is fixed by ``motor_time_constant`` for the base mass, so the
      time constant grows as ``tau M / m`` (a first-order lag behind the braking ramp travels ``tau v`` further;
      when the torque or traction saturates first, less);
    - the friction circle's regularisation: tyre force ``mu N s / sqrt(s^2 + v_slip^2)`` fades as the slide slows,
      which lengthens a traction-limited stop by at most ``v v_slip / (mu g)``;
    - one substep for the time discretisation.
    """
    h = config.h
    delay = np.ceil(robot.actuation_delay / h - 1e-4) * h
    lag = robot.motor_time_constant * robot.total_mass / robot.mass
    # a lag that saturates at a < max_accel falls behind the ramp only until its response reaches a
    ratio = np.minimum(robot.braking_decel(friction) / robot.max_accel, 1.0)
    lag = lag * np.minimum(1.0, -np.log(np.maximum(1.0 - ratio, 1e-12)))
    fade = config.slip_velocity / (np.maximum(friction, 1e-6) * GRAVITY)
    return delay + lag + fade + h


def _braking_speed(room, decel, reaction):
    """The largest ``v`` with ``v t_r + v^2 / (2 a) <= room``."""
    return np.sqrt((decel * reaction) ** 2 + 2.0 * decel * room) - decel * reaction


def min_filter(a: np.ndarray, radius: int) -> np.ndarray:
    """Minimum of ``a`` over the ``(2 radius + 1)^2`` box around each cell (cells beyond the border ignored), by
    doubling windows: ``O(n log radius)``."""
    out = a
    for axis in (0, 1):
        out = _min_filter_1d(out, radius, axis)
    return out


def _min_filter_1d(a: np.ndarray, radius: int, axis: int) -> np.ndarray:
    if radius <= 0:
        return a
    n, length = a.shape[axis], 2 * radius + 1
    pad = [(0, 0), (0, 0)]
    pad[axis] = (radius, radius + length)
    x = np.pad(np.moveaxis(a, axis, 0), [pad[axis], (0, 0)], constant_values=np.inf)
    span = 1
    while 2 * span <= length:  # x[i] = min over [i, i + span)
        x = np.minimum(x, np.concatenate([x[span:], np.full_like(x[:span], np.inf)]))
        span *= 2
    out = np.minimum(x[:n], x[length - span:length - span + n])
    return np.moveaxis(out, 0, axis)
