"""The dataset's field tables, declared once: the shard arrays (dtype, shape, meaning), the robot meta vector
``mu_r`` and the proprioceptive channels. The manifest's field table, the shard checks, the meta vector the
generator writes and the world models' input layout are all views of these tuples. Torch-free.

Shape entries are ints or the names ``E`` (episodes), ``T`` (steps), ``H``/``W`` (camera), ``P`` (proprio
channels), ``M`` (meta entries), ``F`` (energy flows) and ``R`` (regime values).
"""

from __future__ import annotations

from dataclasses import dataclass

from kernels.layout import ENERGY_FIELDS


@dataclass(frozen=True)
class ShardField:
    name: str
    dtype: str
    shape: tuple  # of ints and dimension names
    meaning: str

    def describe(self) -> str:
        return f"{self.dtype} [{', '.join(str(d) for d in self.shape)}] {self.meaning}"


#: (name, unit, RobotSpec attribute) of each entry of the meta vector: what the robot knows about itself.
#: Ground properties, actuation delay and motor lag are deliberately absent: models must infer them.
META_COLUMNS = (
    ("mass_total", "kg", "total_mass"),
    ("payload_mass", "kg", "payload_mass"),
    ("wheel_base", "m", "wheel_base"),
    ("wheel_radius", "m", "wheel_radius"),
    ("footprint_radius", "m", "footprint_radius"),
    ("max_speed", "m/s", "max_speed"),
    ("max_yaw_rate", "rad/s", "max_yaw_rate"),
    ("max_accel", "m/s^2", "max_accel"),
)
META_FIELDS = tuple(c[0] for c in META_COLUMNS)

#: (name, unit) of each proprioceptive channel.
PROPRIO_COLUMNS = (
    ("imu_ax", "m/s^2"), ("imu_ay", "m/s^2"), ("imu_yaw_rate", "rad/s"), ("odom_v", "m/s"), ("odom_omega", "rad/s"),
    ("prev_cmd_v", "m/s"), ("prev_cmd_omega", "rad/s"),
)
PROPRIO_FIELDS = tuple(c[0] for c in PROPRIO_COLUMNS)

#: (name, unit) of the per-episode regime vector (the ``regime`` array): simulator ground truth for the reference
#: rows, the probes and the losses' bookkeeping, never a world-model input.
REGIME_COLUMNS = (("payload_mass", "kg"), ("actuation_delay", "s"), ("motor_time_constant", "s"),
                  ("friction_scale", "-"), ("rolling_scale", "-"))
REGIME_FIELDS = tuple(c[0] for c in REGIME_COLUMNS)

SHARD_FIELDS = (
    ShardField("rgb", "uint8", ("E", "T", 3, "H", "W"), "camera colour (x 1/255 for [0, 1])"),
    ShardField("depth", "float16", ("E", "T", "H", "W"), "camera depth along the optical axis [m], 0 = no return"),
    ShardField("proprio", "float32", ("E", "T", "P"), "IMU ax, ay [m/s^2], yaw rate [rad/s]; odometry v [m/s], "
               "omega [rad/s]; previous command v, omega (PROPRIO_FIELDS)"),
    ShardField("actions", "float32", ("E", "T", 2), "command issued at the step (held for dt)"),
    ShardField("meta", "float32", ("E", "M"), "robot meta-information (META_FIELDS)"),
    ShardField("pose", "float32", ("E", "T", 3), "ground-truth x, y [m], yaw [rad] (unwrapped)"),
    ShardField("twist", "float32", ("E", "T", 2), "ground-truth body speed [m/s] and yaw rate [rad/s]"),
    ShardField("progress", "float32", ("E", "T"), "path length [m] of the step ending at the index"),
    ShardField("energy", "float32", ("E", "T", "F"), "actuator work, slip, rolling, contact dissipation [J] during "
               "the step starting at the index (future information: not an input)"),
    ShardField("kinetic", "float32", ("E", "T"), "kinetic energy of the body [J] at the index (before its step)"),
    ShardField("contact", "uint8", ("E", "T"), "1 where the robot touched an obstacle during the step starting at "
               "the index"),
    ShardField("scene_id", "int64", ("E",), "index into config.scenes"),
    ShardField("surface_id", "int64", ("E",), "index into config.surfaces (training ground modifiers, then extrapolation ones)"),
    ShardField("config_id", "int64", ("E",), "index into config.configs"),
    ShardField("episode_seed", "int64", ("E",), "the episode's seed"),
    ShardField("episode_id", "int64", ("E",), "the episode's index in its split"),
    ShardField("regime", "float32", ("E", "R"), "the episode's regime values (REGIME_FIELDS; ground truth, not an "
               "input)"),
)


def meta_vector(robot) -> list[float]:
    """The meta vector of a :class:`RobotSpec` (``META_COLUMNS`` order)."""
    return [float(getattr(robot, attr)) for _name, _unit, attr in META_COLUMNS]


def shard_shape(field: ShardField, episodes: int, steps: int, height: int, width: int) -> tuple[int, ...]:
    sizes = {"E": episodes, "T": steps, "H": height, "W": width, "P": len(PROPRIO_FIELDS), "M": len(META_FIELDS),
             "F": len(ENERGY_FIELDS), "R": len(REGIME_FIELDS)}
    return tuple(sizes[d] if isinstance(d, str) else d for d in field.shape)
