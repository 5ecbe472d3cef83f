"""Robot meta-information: the differential-drive robot a scene carries.

All quantities in SI units. ``payload_mass`` adds to the base mass and, placed as a ring of radius
``payload_gyration_radius`` about the centre, to the yaw inertia.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from ..errors import require_finite_nonnegative

GRAVITY = 9.81  # [m/s^2]


@dataclass(frozen=True)
class RobotSpec:
    """Differential-drive robot parameters (the paper's ``mu_r`` plus what the simulator needs).

    Attributes:
        mass: base mass without payload [kg].
        payload_mass: carried payload [kg].
        payload_gyration_radius: radius of gyration of the payload about the yaw axis [m].
        wheel_base: distance between the two drive wheels [m].
        wheel_radius: drive-wheel radius [m].
        footprint_radius: radius of the disc that must stay clear of obstacles [m].
        max_speed: forward speed limit [m/s].
        max_yaw_rate: yaw-rate limit [rad/s].
        max_accel: wheel-rim acceleration limit [m/s^2].
        max_wheel_torque: stall torque of each drive motor at the wheel [N m].
        motor_no_load_speed: rim speed at which a motor's driving torque falls to zero [m/s] (the linear
            torque-speed curve of a DC motor: available torque ``max_wheel_torque * (1 - |r w| / no_load)``).
        motor_time_constant: time constant of the wheel-speed servo for the unloaded robot on good ground [s];
            the servo gain is set from it, so a payload makes the response slower.
        actuation_delay: dead time between a command and its effect on the wheel targets [s].
    """

    mass: float = 20.0
    payload_mass: float = 0.0
    payload_gyration_radius: float = 0.15
    wheel_base: float = 0.40
    wheel_radius: float = 0.08
    footprint_radius: float = 0.25
    max_speed: float = 1.0
    max_yaw_rate: float = 2.0
    max_accel: float = 1.5
    max_wheel_torque: float = 3.0
    motor_no_load_speed: float = 1.5
    motor_time_constant: float = 0.15
    actuation_delay: float = 0.05

    #: Fields every scene must author. A field added later is optional: scenes without it take its default here,
    #: so committed scenes and datasets keep loading.
    REQUIRED = ("mass", "payload_mass", "payload_gyration_radius", "wheel_base", "wheel_radius", "footprint_radius",
                "max_speed", "max_yaw_rate", "max_accel", "max_wheel_torque", "motor_no_load_speed",
                "motor_time_constant", "actuation_delay")

    #: Fields that must be strictly positive (the rest must be >= 0).
    POSITIVE = ("mass", "wheel_base", "wheel_radius", "footprint_radius", "max_speed", "max_yaw_rate", "max_accel",
                "max_wheel_torque", "motor_no_load_speed", "motor_time_constant")

    def __post_init__(self):
        for f in fields(self):
            require_finite_nonnegative(getattr(self, f.name), f"RobotSpec.{f.name}", positive=f.name in self.POSITIVE)

    @property
    def total_mass(self) -> float:
        """Base plus payload [kg]."""
        return self.mass + self.payload_mass

    @property
    def yaw_inertia(self) -> float:
        """Yaw inertia [kg m^2]: the base as a uniform disc of the footprint radius, plus the payload ring."""
        return 0.5 * self.mass * self.footprint_radius**2 + self.payload_mass * self.payload_gyration_radius**2

    @property
    def servo_gain(self) -> float:
        """Wheel-speed servo gain [N m s/rad] giving ``motor_time_constant`` for the unloaded robot (the wheels are
        massless, so each servo drives half the body mass through its wheel)."""
        return 0.5 * self.mass * self.wheel_radius**2 / self.motor_time_constant

    @property
    def traction_limited_accel(self) -> float:
        """Largest forward acceleration the two motors can give the loaded robot on perfect ground [m/s^2]."""
        return min(self.max_accel, 2.0 * self.max_wheel_torque / (self.wheel_radius * self.total_mass))

    def with_(self, **changes) -> "RobotSpec":
        """Copy with some fields changed (validated)."""
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def reaction_time(self) -> float:
        """Time [s] before a braking command takes hold: actuation delay plus motor time constant."""
        return self.actuation_delay + self.motor_time_constant

    def braking_decel(self, friction):
        """Deceleration [m/s^2] the robot can brake with on ground of the given friction coefficient (a float or
        a NumPy array)."""
        import numpy as np

        return np.minimum(self.traction_limited_accel, np.maximum(friction, 0.0) * GRAVITY)


def usd_attribute_name(field_name: str) -> str:
    """USD attribute on the robot prim that stores a :class:`RobotSpec` field: ``pcntf:<camelCase>``."""
    head, *rest = field_name.split("_")
    return "pcntf:" + head + "".join(w.capitalize() for w in rest)


ROBOT_ATTRIBUTES = {f.name: usd_attribute_name(f.name) for f in fields(RobotSpec)}
