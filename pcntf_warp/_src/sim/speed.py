"""Physics-conditioned traversal speed: the largest speed the robot can sustain, and stop from, at each cell.

``effective_speed_grid`` is the ``s_eff(x)`` of the paper's physics-conditioned Eikonal equation, computed from the
same model the simulator integrates (so it is the ground truth that learned speed decoders are compared with):

- motor limit: on ground of rolling resistance ``C_rr`` each wheel carries the load torque ``C_rr N r``; the DC-motor
  envelope then allows at most ``v_no_load (1 - C_rr N r / tau_stall)``, and the proportional servo droops by
  ``C_rr N r^2 / K`` below the commanded limit;
- braking limit: to stop before an obstacle ``d - r_footprint`` away, reacting after ``t_r`` (actuation delay plus
  motor time constant) and then decelerating at ``a = min(max_accel, mu g, 2 tau_stall / (r m))``:
  ``v t_r + v^2 / (2 a) <= d - r_footprint``.

Heavier payloads raise ``N`` and ``m``, so gravel slows a loaded robot most and low friction shortens the safe
approach to walls. Free cells get at least ``floor`` [m/s] so the Eikonal equation stays well posed; obstacle and
unknown cells get 0.
"""

from __future__ import annotations

import numpy as np

from ..errors import ArgumentError
from ..scenes.grid import FREE
from ..scenes.robot import GRAVITY, RobotSpec  # noqa: F401  (GRAVITY: units of the docstring)


def effective_speed_grid(grid, robot: RobotSpec, floor: float | None = None) -> np.ndarray:
    """``[ny, nx]`` physics-conditioned speed [m/s] for ``robot`` (with its payload) on ``grid``."""
    floor = 0.05 * robot.max_speed if floor is None else float(floor)
    if not (0 < floor <= robot.max_speed):
        raise ArgumentError(f"floor must lie in (0, max_speed = {robot.max_speed}], got {floor}")
    m = robot.total_mass
    normal = 0.5 * m * GRAVITY
    load = np.maximum(grid.rolling_resistance, 0.0) * normal * robot.wheel_radius  # per wheel [N m]
    v_motor = robot.motor_no_load_speed * np.clip(1.0 - load / robot.max_wheel_torque, 0.0, None)
    v_servo = robot.max_speed - load * robot.wheel_radius / robot.servo_gain
    decel = robot.braking_decel(grid.friction)
    room, t_r = np.clip(grid.sdf - robot.footprint_radius, 0.0, None), robot.reaction_time
    v_brake = np.sqrt((decel * t_r) ** 2 + 2.0 * decel * room) - decel * t_r
    speed = np.minimum(np.minimum(v_motor, v_servo), np.minimum(v_brake, robot.max_speed))
    return np.where(grid.occupancy == FREE, np.maximum(speed, floor), 0.0).astype(np.float32)
