"""Authoring scenes: a plain-Python description of a test world and its writer to USD.

Build a :class:`SceneDescription` (materials, terrain patches, obstacles, unknown regions, robot, episodes) and
call :func:`write_scene` to get a ``.usda`` that follows the convention of :mod:`.schema` and opens in any USD
viewer. Generators and importers produce descriptions; :func:`~.loader.load_scene` reads the USD back.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import lru_cache

from ..errors import ArgumentError
from . import schema
from .grid import Material
from .robot import ROBOT_ATTRIBUTES, RobotSpec


@dataclass(frozen=True)
class Box:
    """Rectangle footprint: centre ``(x, y)`` [m], full size ``(sx, sy)`` [m], yaw [rad]."""

    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class Disc:
    """Circular footprint: centre ``(x, y)`` [m] and radius [m]."""

    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class TerrainPatch:
    name: str
    shape: Box | Disc
    material: str


@dataclass(frozen=True)
class Obstacle:
    name: str
    shape: Box | Disc
    height: float = 1.0  # [m]
    color: tuple[float, float, float] = (0.35, 0.35, 0.40)


@dataclass(frozen=True)
class Episode:
    """A navigation query: start pose ``(x, y, yaw)`` [m, m, rad] and goal ``(x, y)`` [m]; an optional payload
    [kg] replaces the robot's for this episode."""

    name: str
    start: tuple[float, float, float]
    goal: tuple[float, float]
    payload_mass: float | None = None


@dataclass
class SceneDescription:
    """Everything a scene holds, in SI units, before it is written to USD."""

    materials: dict[str, Material] = field(default_factory=dict)
    terrain: list[TerrainPatch] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)
    unknown: list[Box] = field(default_factory=list)
    robot: RobotSpec = field(default_factory=RobotSpec)
    robot_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    episodes: list[Episode] = field(default_factory=list)
    resolution: float = schema.DEFAULT_RESOLUTION
    suite: str = "custom"
    seed: int = 0
    description: str = ""

    def add_material(self, m: Material) -> str:
        self.materials.setdefault(m.name, m)
        return m.name

    def add_terrain(self, name: str, shape: Box | Disc, material: Material) -> None:
        self.terrain.append(TerrainPatch(prim_name(name), shape, self.add_material(material)))

    def add_obstacle(self, name: str, shape: Box | Disc, height: float = 1.0, color=(0.35, 0.35, 0.40)) -> None:
        self.obstacles.append(Obstacle(prim_name(name), shape, height, tuple(color)))

    def add_episode(self, start, goal, payload_mass: float | None = None, name: str | None = None) -> None:
        name = name or f"ep_{len(self.episodes):03d}"
        self.episodes.append(Episode(prim_name(name), tuple(map(float, start)), tuple(map(float, goal)), payload_mass))


def prim_name(name: str) -> str:
    """A valid USD prim name from an arbitrary label."""
    clean = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return clean if clean and not clean[0].isdigit() else f"_{clean}"


def build_stage(desc: SceneDescription):
    """Author ``desc`` into a new in-memory USD stage and return it."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade

    _check_description(desc)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, schema.WORLD).GetPrim()
    stage.SetDefaultPrim(world)
    world.CreateAttribute(schema.ATTR_RESOLUTION, Sdf.ValueTypeNames.Float).Set(float(desc.resolution))
    world.CreateAttribute(schema.ATTR_SUITE, Sdf.ValueTypeNames.String).Set(desc.suite)
    world.CreateAttribute(schema.ATTR_SEED, Sdf.ValueTypeNames.Int).Set(int(desc.seed))
    world.CreateAttribute(schema.ATTR_DESCRIPTION, Sdf.ValueTypeNames.String).Set(desc.description)
    phys = UsdPhysics.Scene.Define(stage, schema.PHYSICS_SCENE)
    phys.CreateGravityDirectionAttr(Gf.Vec3f(0.0, 0.0, -1.0))
    phys.CreateGravityMagnitudeAttr(9.81)

    UsdGeom.Scope.Define(stage, schema.MATERIALS)
    materials = {}
    for m in desc.materials.values():
        mat = UsdShade.Material.Define(stage, f"{schema.MATERIALS}/{prim_name(m.name)}")
        api = UsdPhysics.MaterialAPI.Apply(mat.GetPrim())
        api.CreateStaticFrictionAttr(float(m.friction))
        api.CreateDynamicFrictionAttr(float(m.friction))
        api.CreateRestitutionAttr(0.0)
        mat.GetPrim().CreateAttribute(schema.ATTR_ROLLING_RESISTANCE, Sdf.ValueTypeNames.Float).Set(
            float(m.rolling_resistance))
        mat.GetPrim().CreateAttribute(schema.ATTR_DISPLAY_COLOR, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m.color))
        shader = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("Surface"))
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m.color))
        shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.8)
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        materials[m.name] = mat

    UsdGeom.Scope.Define(stage, schema.TERRAIN)
    UsdGeom.Scope.Define(stage, schema.OBSTACLES)
    if desc.unknown:
        UsdGeom.Scope.Define(stage, schema.UNKNOWN)
    layer = stage.GetRootLayer()
    # Thousands of prims (imported maps): author them as specs in one change block, not one Define at a time.
    with Sdf.ChangeBlock():
        for patch in desc.terrain:
            spec = _shape_spec(layer, f"{schema.TERRAIN}/{patch.name}", patch.shape, -schema.TERRAIN_THICKNESS, 0.0,
                               desc.materials[patch.material].color, ["PhysicsCollisionAPI", "MaterialBindingAPI"])
            target = materials[patch.material].GetPath()
            rel = Sdf.RelationshipSpec(spec, "material:binding", False)
            rel.targetPathList.explicitItems = [target]
            rel = Sdf.RelationshipSpec(spec, "material:binding:physics", False)
            rel.targetPathList.explicitItems = [target]
            rel.SetInfo("bindMaterialAs", UsdShade.Tokens.weakerThanDescendants)
        for ob in desc.obstacles:
            _shape_spec(layer, f"{schema.OBSTACLES}/{ob.name}", ob.shape, 0.0, ob.height, ob.color,
                        ["PhysicsCollisionAPI"])
        for i, box in enumerate(desc.unknown):
            _shape_spec(layer, f"{schema.UNKNOWN}/u_{i:04d}", box, -schema.TERRAIN_THICKNESS, 0.0, (0.1, 0.1, 0.1), [])

    robot = UsdGeom.Xform.Define(stage, schema.ROBOT)
    x, y, yaw = desc.robot_pose
    api = UsdGeom.XformCommonAPI(robot)
    api.SetTranslate(Gf.Vec3d(x, y, 0.0))
    api.SetRotate(Gf.Vec3f(0.0, 0.0, math.degrees(yaw)))
    for fname, attr in ROBOT_ATTRIBUTES.items():
        robot.GetPrim().CreateAttribute(attr, Sdf.ValueTypeNames.Double).Set(float(getattr(desc.robot, fname)))
    body = UsdGeom.Cylinder.Define(stage, f"{schema.ROBOT}/Body")
    body.CreateRadiusAttr(desc.robot.footprint_radius)
    body.CreateHeightAttr(0.3)
    body.CreateAxisAttr(UsdGeom.Tokens.z)
    UsdGeom.XformCommonAPI(body).SetTranslate(Gf.Vec3d(0.0, 0.0, 0.15))
    body.CreateDisplayColorAttr([Gf.Vec3f(0.95, 0.6, 0.1)])

    UsdGeom.Scope.Define(stage, schema.EPISODES)
    for ep in desc.episodes:
        prim = UsdGeom.Xform.Define(stage, f"{schema.EPISODES}/{ep.name}").GetPrim()
        prim.CreateAttribute(schema.ATTR_START, Sdf.ValueTypeNames.Double3).Set(Gf.Vec3d(*ep.start))
        prim.CreateAttribute(schema.ATTR_GOAL, Sdf.ValueTypeNames.Double2).Set(Gf.Vec2d(*ep.goal))
        if ep.payload_mass is not None:
            prim.CreateAttribute(schema.ATTR_PAYLOAD, Sdf.ValueTypeNames.Float).Set(float(ep.payload_mass))
    return stage


def write_scene(desc: SceneDescription, path) -> None:
    """Write ``desc`` as a USD file (``.usda`` text or ``.usd``/``.usdc`` binary) without leaving a partial file."""
    from ..io import atomic_path

    stage = build_stage(desc)
    with atomic_path(path) as tmp:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise ArgumentError(f"USD could not export the scene to {str(path)!r}")


@lru_cache(maxsize=1)
def _pxr():
    from pxr import Gf, Sdf, Vt

    return Gf, Sdf, Vt


def _shape_spec(layer, path: str, shape: Box | Disc, z0: float, z1: float, color, schemas: list[str]):
    """Author (as an Sdf prim spec) a Cube (box) or Cylinder (disc) spanning ``z0..z1`` [m] over the footprint,
    with the same attributes and values that ``UsdGeom`` and ``XformCommonAPI`` would write."""
    Gf, Sdf, Vt = _pxr()
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    if schemas:
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=schemas))
    names = Sdf.ValueTypeNames

    def attr(name, type_name, value, uniform=False):
        a = Sdf.AttributeSpec(spec, name, type_name, Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
        a.default = value

    if isinstance(shape, Box):
        spec.typeName = "Cube"
        attr("size", names.Double, 1.0)
        attr("xformOp:translate", names.Double3, Gf.Vec3d(shape.center[0], shape.center[1], 0.5 * (z0 + z1)))
        attr("xformOp:rotateXYZ", names.Float3, Gf.Vec3f(0.0, 0.0, math.degrees(shape.yaw)))
        attr("xformOp:scale", names.Float3, Gf.Vec3f(shape.size[0], shape.size[1], z1 - z0))
        order = ["xformOp:translate", "xformOp:rotateXYZ", "xformOp:scale"]
    else:
        spec.typeName = "Cylinder"
        attr("radius", names.Double, float(shape.radius))
        attr("height", names.Double, float(z1 - z0))
        attr("axis", names.Token, "Z", uniform=True)
        attr("xformOp:translate", names.Double3, Gf.Vec3d(shape.center[0], shape.center[1], 0.5 * (z0 + z1)))
        order = ["xformOp:translate"]
    attr("xformOpOrder", names.TokenArray, Vt.TokenArray(order), uniform=True)
    attr("primvars:displayColor", names.Color3fArray, Vt.Vec3fArray([Gf.Vec3f(*color)]))
    return spec


def _check_description(desc: SceneDescription) -> None:
    from ..errors import require_finite_nonnegative

    require_finite_nonnegative(desc.resolution, "SceneDescription.resolution", positive=True)
    names = set()
    for group in (desc.terrain, desc.obstacles):
        for item in group:
            if item.name in names:
                raise ArgumentError(f"duplicate prim name {item.name!r} in the scene description")
            names.add(item.name)
            _check_shape(item.shape, item.name)
    for patch in desc.terrain:
        if patch.material not in desc.materials:
            raise ArgumentError(f"terrain patch {patch.name!r} uses material {patch.material!r} not in the scene")
    for ob in desc.obstacles:
        require_finite_nonnegative(ob.height, f"height of obstacle {ob.name!r}", positive=True)


def _check_shape(shape: Box | Disc, name: str) -> None:
    from ..errors import require_finite_nonnegative

    if isinstance(shape, Box):
        for v in shape.size:
            require_finite_nonnegative(v, f"size of {name!r}", positive=True)
    else:
        require_finite_nonnegative(shape.radius, f"radius of {name!r}", positive=True)
