"""The per-rollout parameter row (``kernels.layout.PARAM_FIELDS``) from a :class:`RobotSpec`, and initial states.

``COLUMN_SOURCES`` says how each declared column derives from the robot and the per-rollout overrides (payload,
actuation delay, ground scales); its keys must be the declared columns, in any order.
"""

from __future__ import annotations

import math

import numpy as np

from kernels.layout import PARAM_FIELDS

from ..errors import ArgumentError
from ..scenes.robot import RobotSpec


def _yaw_inertia(robot: RobotSpec, given: dict):
    # the base as a uniform disc of the footprint radius, the payload as a ring of its gyration radius
    return 0.5 * robot.mass * robot.footprint_radius**2 + given["payload"] * robot.payload_gyration_radius**2


def _spec(field: str):
    return lambda robot, given: getattr(robot, field)


#: How each parameter column derives from ``(robot, overrides)``.
COLUMN_SOURCES = {
    "mass": lambda robot, given: robot.mass + given["payload"],
    "yaw_inertia": _yaw_inertia,
    **{name: _spec(name) for name in ("wheel_base", "wheel_radius", "footprint_radius", "max_speed", "max_yaw_rate",
                                      "max_accel", "max_wheel_torque", "motor_no_load_speed", "servo_gain")},
    "actuation_delay": lambda robot, given: given["delay"],
    "friction_scale": lambda robot, given: given["friction_scale"],
    "rolling_scale": lambda robot, given: given["rolling_scale"],
}
if set(COLUMN_SOURCES) != set(PARAM_FIELDS):  # pragma: no cover - a declaration error, caught at import
    raise ImportError(f"COLUMN_SOURCES {sorted(COLUMN_SOURCES)} do not match PARAM_FIELDS {sorted(PARAM_FIELDS)}")


def robot_params(robot: RobotSpec, payload_mass=None, friction_scale=1.0, rolling_scale=1.0, actuation_delay=None,
                 xp=np):
    """Parameter row ``[P]`` (see ``PARAM_FIELDS``) for one robot. ``payload_mass``, the ground scales and the delay
    override the spec and may be torch tensors (``xp=torch``), so that gradients reach the payload through mass and
    inertia."""
    payload = robot.payload_mass if payload_mass is None else payload_mass
    given = dict(payload=payload, delay=robot.actuation_delay if actuation_delay is None else actuation_delay,
                 friction_scale=friction_scale, rolling_scale=rolling_scale)
    row = [COLUMN_SOURCES[name](robot, given) for name in PARAM_FIELDS]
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
