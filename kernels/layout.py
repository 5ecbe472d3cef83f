"""Array layouts shared by the kernels and the library: each is declared once, here.

- ``STATE_FIELDS``: the columns of a rollout state row.
- ``PARAM_FIELDS``: the columns of the per-rollout parameter row ``params[B, P]`` (the kernels read them through
  the ``P_*`` constants of ``kernels.rollout``, generated from this tuple; ``pcntf_warp.sim.robot_params`` fills
  them from a ``RobotSpec``). A ``[B, P]`` array rather than a struct, so that torch can carry gradients for it.
- ``ENERGY_FIELDS``: the energy flows recorded per substep.
- ``GROUND_FIELDS``: the per-cell ground fields the rollout samples (``GroundSample`` vectors of that length).
- :class:`Grids`: how several worlds' ``[ny, nx]`` grids are packed into flat arrays (rollout and rendering alike).

Adding a parameter: append it to ``PARAM_FIELDS`` (with its unit), give it a ``P_*`` constant where a kernel reads
it, and say how ``robot_params`` derives it (``pcntf_warp/_src/sim/params.py``); tests check the three agree.
"""

import warp as wp

#: (name, unit, meaning) of each state column.
STATE_COLUMNS = (
    ("x", "m", "position"), ("y", "m", "position"), ("psi", "rad", "heading"),
    ("vx", "m/s", "world-frame velocity"), ("vy", "m/s", "world-frame velocity"), ("omega", "rad/s", "yaw rate"),
    ("w_left", "rad/s", "left wheel speed of the last substep"), ("w_right", "rad/s", "right wheel speed"),
    ("ref_left", "rad/s", "left servo reference"), ("ref_right", "rad/s", "right servo reference"),
)

#: (name, unit, meaning) of each parameter column.
PARAM_COLUMNS = (
    ("mass", "kg", "total mass, payload included"),
    ("yaw_inertia", "kg m^2", "yaw inertia, payload included"),
    ("wheel_base", "m", "distance between the drive wheels"),
    ("wheel_radius", "m", "drive-wheel radius"),
    ("footprint_radius", "m", "radius of the disc kept clear of obstacles"),
    ("max_speed", "m/s", "forward speed limit"),
    ("max_yaw_rate", "rad/s", "yaw-rate limit"),
    ("max_accel", "m/s^2", "wheel-rim acceleration limit"),
    ("max_wheel_torque", "N m", "stall torque per motor"),
    ("motor_no_load_speed", "m/s", "rim speed of zero driving torque"),
    ("servo_gain", "N m s/rad", "wheel-speed servo gain"),
    ("actuation_delay", "s", "dead time of commands"),
    ("friction_scale", "-", "multiplies the ground friction"),
    ("rolling_scale", "-", "multiplies the ground rolling resistance"),
)

#: Parameter columns that may be zero; all others must be strictly positive.
NONNEGATIVE_PARAMS = ("actuation_delay", "friction_scale", "rolling_scale")

ENERGY_FIELDS = ("actuator_work", "slip_dissipation", "rolling_dissipation", "contact_dissipation")
GROUND_FIELDS = ("sdf", "friction", "rolling_resistance")  # [m], [-], [-]

STATE_FIELDS = tuple(c[0] for c in STATE_COLUMNS)
PARAM_FIELDS = tuple(c[0] for c in PARAM_COLUMNS)
STATE_DIM = wp.constant(len(STATE_FIELDS))
PARAM_DIM = wp.constant(len(PARAM_FIELDS))
ENERGY_DIM = wp.constant(len(ENERGY_FIELDS))

#: One cell's ground fields, in ``GROUND_FIELDS`` order.
GroundSample = wp.types.vector(length=len(GROUND_FIELDS), dtype=wp.float32)
G_SDF = wp.constant(GROUND_FIELDS.index("sdf"))
G_FRICTION = wp.constant(GROUND_FIELDS.index("friction"))
G_ROLLING = wp.constant(GROUND_FIELDS.index("rolling_resistance"))


def param_index(name: str):
    """The ``P_*`` constant of parameter column ``name`` (fails at import if the column is not declared)."""
    return wp.constant(PARAM_FIELDS.index(name))


@wp.struct
class Grids:
    """The grids of several worlds, packed flat: cell ``(ix, iy)`` of world ``w`` is element
    ``offset[w] + iy * nx[w] + ix`` of a per-cell array; cell centres at ``origin + (index + 0.5) * resolution``."""

    origin: wp.array[wp.vec2]  # [m]
    resolution: wp.array[float]  # [m]
    nx: wp.array[int]
    ny: wp.array[int]
    offset: wp.array[int]


@wp.func
def cell_of(grids: Grids, w: int, p: wp.vec2):
    """Flat index of the cell of world ``w`` that holds point ``p`` [m], or -1 outside the grid."""
    res = grids.resolution[w]
    origin = grids.origin[w]
    ix = int(wp.floor((p[0] - origin[0]) / res))
    iy = int(wp.floor((p[1] - origin[1]) / res))
    index = int(-1)
    if ix >= 0 and ix < grids.nx[w] and iy >= 0 and iy < grids.ny[w]:
        index = grids.offset[w] + iy * grids.nx[w] + ix
    return index
