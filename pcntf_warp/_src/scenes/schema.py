"""The USD scene convention of pcntf-warp: prim paths, attribute names and units.

A scene is a USD stage in metres (``metersPerUnit = 1``), Z up, with its default prim ``/World``::

    /World                       Xform; pcntf:resolution (float, [m]) default raster cell size,
                                 pcntf:suite (string), pcntf:seed (int), pcntf:description (string)
    /World/PhysicsScene          UsdPhysics.Scene (gravity -Z, 9.81 m/s^2)
    /World/Materials/<name>      UsdShade.Material with UsdPhysics.MaterialAPI (static = dynamic friction),
                                 pcntf:rollingResistance (float, [-]), pcntf:displayColor (color3f),
                                 and a UsdPreviewSurface shader so viewers show the colour
    /World/Terrain/<patch>       Cube (box) or Cylinder (disc) collider, top face at z = 0, bound to one
                                 material with purpose "physics"; later patches paint over earlier ones;
                                 ground covered by no patch is unknown space
    /World/Obstacles/<name>      Cube or Cylinder collider standing on z = 0 (walls, furniture)
    /World/Unknown/<name>        Cube, not a collider: space the map does not know (from occupancy maps)
    /World/Robot                 Xform whose translate / rotateZ is the default start pose, carrying the
                                 robot meta-information as pcntf:<field> attributes (see ROBOT_ATTRIBUTES),
                                 with a visual child Body; it is not a Newton body (the robot is simulated
                                 by pcntf's own kernels)
    /World/Episodes/<name>       Xform with pcntf:start (double3: x [m], y [m], yaw [rad]),
                                 pcntf:goal (double2: x [m], y [m]), optional pcntf:payloadMass (float, [kg])
"""

from __future__ import annotations

WORLD = "/World"
PHYSICS_SCENE = "/World/PhysicsScene"
MATERIALS = "/World/Materials"
TERRAIN = "/World/Terrain"
OBSTACLES = "/World/Obstacles"
UNKNOWN = "/World/Unknown"
ROBOT = "/World/Robot"
EPISODES = "/World/Episodes"

ATTR_RESOLUTION = "pcntf:resolution"
ATTR_SUITE = "pcntf:suite"
ATTR_SEED = "pcntf:seed"
ATTR_DESCRIPTION = "pcntf:description"
ATTR_ROLLING_RESISTANCE = "pcntf:rollingResistance"
ATTR_DISPLAY_COLOR = "pcntf:displayColor"
ATTR_START = "pcntf:start"
ATTR_GOAL = "pcntf:goal"
ATTR_PAYLOAD = "pcntf:payloadMass"

TERRAIN_THICKNESS = 0.02  # [m] thickness of terrain patch boxes below z = 0
DEFAULT_RESOLUTION = 0.05  # [m]


def is_under(prim_path: str, root: str) -> bool:
    """Whether ``prim_path`` is a descendant of ``root``."""
    return prim_path.startswith(root + "/")
