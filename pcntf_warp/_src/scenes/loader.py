"""Load a USD scene through Newton and rasterise it for the kernels.

``load_scene`` checks the pcntf convention with pxr (robot prim, materials, episodes), imports the stage with
``newton.ModelBuilder.add_usd`` into a ``newton.Model`` (static shapes, friction from the physics materials, and
pcntf's per-shape custom attributes), then rasterises the shapes' footprints with the Warp kernels of
``kernels.raster`` into a :class:`~.grid.SceneGrid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SceneError, require_finite_nonnegative
from . import schema
from .authoring import Episode
from .grid import FREE, MAX_FRICTION, OBSTACLE, UNKNOWN, Material, SceneGrid, ground_property_grids
from .robot import ROBOT_ATTRIBUTES, RobotSpec

FOOTPRINT_BOX, FOOTPRINT_DISC = 0, 1


@dataclass(frozen=True)
class Footprints:
    """2-D footprints of a set of shapes, in the layout the raster kernels take (see ``kernels.raster``).

    Terrain footprints also carry their material index (their ground properties are the material's); others -1.
    """

    kind: np.ndarray  # int32 [n]: 0 box, 1 disc
    center: np.ndarray  # float32 [n, 2] [m]
    yaw: np.ndarray  # float32 [n] [rad]
    half: np.ndarray  # float32 [n, 2]: box half extents, or (radius, 0) [m]
    height: np.ndarray  # float32 [n]: top above the ground [m]
    color: np.ndarray  # float32 [n, 3]: display colour
    material: np.ndarray  # int32 [n]: index into the scene's materials, -1 if none
    labels: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.kind)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds ``(lo[2], hi[2])`` [m] of all footprints."""
        c, s = np.abs(np.cos(self.yaw)), np.abs(np.sin(self.yaw))
        disc = self.kind == FOOTPRINT_DISC
        ex = np.where(disc, self.half[:, 0], c * self.half[:, 0] + s * self.half[:, 1])
        ey = np.where(disc, self.half[:, 0], s * self.half[:, 0] + c * self.half[:, 1])
        ext = np.stack([ex, ey], axis=1)
        return (self.center - ext).min(axis=0), (self.center + ext).max(axis=0)

    @staticmethod
    def stack(rows: list[dict]) -> "Footprints":
        """Footprints from a list of per-shape dicts with the field names as keys."""
        def col(name, dtype, default, width=None):
            values = [r.get(name, default) for r in rows]
            shape = (len(rows),) if width is None else (len(rows), width)
            return np.array(values, dtype=dtype).reshape(shape)

        return Footprints(
            kind=col("kind", np.int32, 0), center=col("center", np.float32, (0, 0), 2), yaw=col("yaw", np.float32, 0),
            half=col("half", np.float32, (0, 0), 2), height=col("height", np.float32, 0),
            color=col("color", np.float32, (0.5, 0.5, 0.5), 3), material=col("material", np.int32, -1),
            labels=tuple(r.get("label", "") for r in rows),
        )


@dataclass
class Scene:
    """A loaded scene: the Newton model, its raster, the robot and the episodes."""

    path: str | None
    grid: SceneGrid
    robot: RobotSpec
    robot_pose: tuple[float, float, float]
    episodes: tuple[Episode, ...]
    model: object  # newton.Model
    obstacles: Footprints
    terrain: Footprints
    suite: str = "custom"
    seed: int = 0
    description: str = ""
    cache: dict = field(default_factory=dict, repr=False)

    @property
    def materials(self) -> tuple[Material, ...]:
        return self.grid.materials

    def robot_for(self, episode: Episode) -> RobotSpec:
        """The robot with the episode's payload, if it sets one."""
        return robot_with_payload(self.robot, episode.payload_mass)


def robot_with_payload(robot: RobotSpec, payload_mass: float | None) -> RobotSpec:
    return robot if payload_mass is None else robot.with_(payload_mass=payload_mass)


def load_scene(source, resolution: float | None = None, device: str = "cpu") -> Scene:
    """Load a scene from a USD file (or an open ``Usd.Stage``) and rasterise it at ``resolution`` [m] (default:
    the scene's ``pcntf:resolution``). Raises :class:`SceneError` naming the file, prim and attribute on bad input.
    """
    from pxr import Usd

    from ..runtime import init_warp, resolve_device

    init_warp()
    device = resolve_device(device)
    if isinstance(source, Usd.Stage):
        stage, path = source, (source.GetRootLayer().realPath or None)
    else:
        path = str(source)
        if not Path(path).is_file():
            raise SceneError("file does not exist", path=path)
        try:
            stage = Usd.Stage.Open(path)
        except Exception as exc:  # pxr raises Tf.ErrorException
            raise SceneError(f"not a readable USD file ({' '.join(str(exc).split())})", path=path) from None
        if stage is None:
            raise SceneError("not a readable USD file", path=path)

    world = stage.GetPrimAtPath(schema.WORLD)
    if not world.IsValid():
        raise SceneError("the scene has no /World prim", path=path, prim=schema.WORLD)
    from pxr import UsdGeom

    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.z:
        raise SceneError(f"the stage's upAxis is {UsdGeom.GetStageUpAxis(stage)!r}; pcntf scenes are Z up", path=path)
    if abs(UsdGeom.GetStageMetersPerUnit(stage) - 1.0) > 1e-9:
        raise SceneError(f"the stage's metersPerUnit is {UsdGeom.GetStageMetersPerUnit(stage)}; pcntf scenes are in "
                         "metres (1.0)", path=path)
    if resolution is None:
        resolution = _read_float(world, schema.ATTR_RESOLUTION, path, default=schema.DEFAULT_RESOLUTION, positive=True)
    resolution = require_finite_nonnegative(resolution, "resolution", path=path, positive=True)

    materials = _read_materials(stage, path)
    _check_transforms(stage, path)
    robot, robot_pose = _read_robot(stage, path)
    model = _newton_model(stage, materials, path)
    obstacles, terrain, unknown = _footprints(stage, model, tuple(materials.values()), path)
    if len(terrain) == 0:
        raise SceneError(f"the scene has no terrain patches under {schema.TERRAIN}", path=path, prim=schema.TERRAIN)
    grid = rasterize(obstacles, terrain, unknown, tuple(materials.values()), resolution, device, path=path)
    _check_pose(grid, robot, robot_pose[:2], path, schema.ROBOT, "xformOp:translate", "robot start")
    episodes = _read_episodes(stage, path, grid, robot)

    def world_attr(name, cast, default):
        attr = world.GetAttribute(name)
        return cast(attr.Get()) if attr and attr.HasAuthoredValue() else default

    return Scene(
        path=path, grid=grid, robot=robot, robot_pose=robot_pose, episodes=episodes, model=model,
        obstacles=obstacles, terrain=terrain, suite=world_attr(schema.ATTR_SUITE, str, "custom"),
        seed=world_attr(schema.ATTR_SEED, int, 0), description=world_attr(schema.ATTR_DESCRIPTION, str, ""),
    )


#: The largest grid :func:`rasterize` builds [cells] (about 1.6 GB of grids at 25 B/cell); a larger extent or a
#: finer resolution is refused with a :class:`SceneError` naming both, instead of exhausting memory.
MAX_GRID_CELLS = 64 * 1024 * 1024
#: Side of the square raster tiles [cells] of the binned kernels (see ``kernels.raster``).
RASTER_TILE = 8
#: Refuse footprint sets whose bounds register in more tile bins than this (heavily overlapping huge shapes).
MAX_BIN_ENTRIES = 1 << 25


def grid_shape(lo, hi, resolution: float, what: str = "the scene", path=None) -> tuple[np.ndarray, int, int]:
    """Origin ``[2]`` [m] and cell counts ``(nx, ny)`` of the grid covering ``lo..hi`` [m] at ``resolution`` [m];
    raises :class:`SceneError` when it would exceed :data:`MAX_GRID_CELLS`."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    origin = np.round(lo, 6)  # the grid starts at the lower-left corner (a map's origin, for imports)
    with np.errstate(over="ignore", invalid="ignore"):
        counts = np.maximum(1, np.ceil((hi - origin) / resolution - 1e-6))
    if not np.all(np.isfinite(counts)) or float(counts[0]) * float(counts[1]) > MAX_GRID_CELLS:
        ext = hi.astype(np.float64) - origin
        raise SceneError(f"{what} spans {ext[0]:.6g} x {ext[1]:.6g} m; at resolution {resolution:.6g} m that is "
                         f"{counts[0]:.6g} x {counts[1]:.6g} = {float(counts[0]) * float(counts[1]):.4g} cells, more "
                         f"than the limit of {MAX_GRID_CELLS} cells (MAX_GRID_CELLS): use a coarser resolution",
                         path=path)
    return origin, int(counts[0]), int(counts[1])


def rasterize(obstacles: Footprints, terrain: Footprints, unknown: Footprints, materials: tuple[Material, ...],
              resolution: float, device: str = "cpu", reference: bool = False, path=None) -> SceneGrid:
    """Rasterise footprints into a :class:`SceneGrid` whose extent covers all of them.

    A cell is an obstacle when an obstacle footprint comes within half a cell of its centre (so walls thinner than
    a cell still block), unknown when no terrain patch covers its centre or an unknown region does, else free.
    Terrain patches paint in order: the last patch covering a cell centre gives its ground coefficients.

    The binned kernels (cost linear in the cells) give the same grids as the ``reference`` kernels (cost cells x
    footprints) to the bit. Raises :class:`SceneError` (naming ``path``) when the grid would exceed
    :data:`MAX_GRID_CELLS`.
    """
    groups = [g for g in (obstacles, terrain, unknown) if len(g)]
    lo = np.min([g.bounds()[0] for g in groups], axis=0)
    hi = np.max([g.bounds()[1] for g in groups], axis=0)
    origin, nx, ny = grid_shape(lo, hi, resolution, path=path)
    raster = Raster(origin, float(resolution), nx, ny, device, reference)
    far = float(np.hypot(nx, ny) * resolution + 1.0)
    sdf = raster.sdf(obstacles, far) if len(obstacles) else np.full((ny, nx), far, np.float32)
    label = raster.paint(terrain)
    occupancy = np.full((ny, nx), FREE, np.int8)
    occupancy[label < 0] = UNKNOWN
    if len(unknown):
        occupancy[raster.sdf(unknown, far, inside_only=True) <= 0.0] = UNKNOWN
    # a footprint merely touching the cell's edge (to float round-off) does not occupy it
    occupancy[sdf < (0.5 - 1e-3) * resolution] = OBSTACLE
    return SceneGrid(
        origin=(float(origin[0]), float(origin[1])), resolution=float(resolution), occupancy=occupancy,
        sdf=sdf.astype(np.float32, copy=False), material=label.astype(np.int16), materials=materials,
        **ground_property_grids(materials, label),
    )


class Raster:
    """Runs the raster kernels of ``kernels.raster`` on one grid: ``nx`` x ``ny`` cells of ``res`` [m] from
    ``origin`` [m]. ``visits`` accumulates the footprint-cell evaluations of the binned signed-distance kernel."""

    def __init__(self, origin, res: float, nx: int, ny: int, device: str = "cpu", reference: bool = False,
                 threads: int | None = None):
        from kernels import raster as K

        from ..runtime import init_warp

        self.wp, self.K = init_warp(), K
        self.wp.load_module(K, device=device)
        self.origin, self.res, self.nx, self.ny = np.asarray(origin, np.float64), float(res), int(nx), int(ny)
        self.device, self.reference, self.threads = device, reference, threads
        self.tile = RASTER_TILE
        self.tiles_x, self.tiles_y = -(-self.nx // self.tile), -(-self.ny // self.tile)
        self.visits = 0
        self.o = self.wp.vec2(float(self.origin[0]), float(self.origin[1]))

    def _arrays(self, fp: Footprints):
        wp, dev = self.wp, self.device
        return [wp.array(fp.kind, dtype=int, device=dev), wp.array(fp.center, dtype=wp.vec2, device=dev),
                wp.array(fp.yaw, dtype=float, device=dev), wp.array(fp.half, dtype=wp.vec2, device=dev)]

    def _bins(self, fp: Footprints):
        """CSR of the tiles each footprint's bounds overlap (items ascending per tile), the padded bounds [m] and
        the first tile ``(tx, ty)`` of each footprint."""
        size = self.tile * self.res
        c, s = np.abs(np.cos(fp.yaw.astype(np.float64))), np.abs(np.sin(fp.yaw.astype(np.float64)))
        half = fp.half.astype(np.float64)
        disc = fp.kind == FOOTPRINT_DISC
        ex = np.where(disc, half[:, 0], c * half[:, 0] + s * half[:, 1])
        ey = np.where(disc, half[:, 0], s * half[:, 0] + c * half[:, 1])
        centre = fp.center.astype(np.float64)
        pad = 1e-3 * self.res + 4e-7 * (np.abs(centre) + np.abs(np.stack([ex, ey], 1))).max(axis=1, keepdims=True)
        lo = centre - np.stack([ex, ey], 1) - pad
        hi = centre + np.stack([ex, ey], 1) + pad
        tmax = np.array([self.tiles_x - 1, self.tiles_y - 1])
        b0 = np.clip(np.floor((lo - self.origin) / size), 0, tmax).astype(np.int64)
        b1 = np.clip(np.floor((hi - self.origin) / size), 0, tmax).astype(np.int64)
        w = b1[:, 0] - b0[:, 0] + 1
        counts = w * (b1[:, 1] - b0[:, 1] + 1)
        total = int(counts.sum())
        if total > MAX_BIN_ENTRIES:
            raise SceneError(f"{len(fp)} footprints overlap {total} raster tiles in all (limit {MAX_BIN_ENTRIES}): "
                             "the shapes are too large or overlap too much for this resolution")
        owner = np.repeat(np.arange(len(fp), dtype=np.int64), counts)
        local = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
        ww = w[owner]
        bins = (b0[owner, 1] + local // ww) * self.tiles_x + b0[owner, 0] + local % ww
        order = np.argsort(bins, kind="stable")
        items = owner[order].astype(np.int32)
        start = np.zeros(self.tiles_x * self.tiles_y + 1, np.int64)
        np.cumsum(np.bincount(bins, minlength=self.tiles_x * self.tiles_y), out=start[1:])
        return start.astype(np.int32), items, lo.astype(np.float32), hi.astype(np.float32), b0.astype(np.int32)

    def _sharded(self, kernel, inputs):
        from ..runtime import run_sharded

        n = self.tiles_x * self.tiles_y

        def launch(start, count):
            self.wp.launch(kernel, dim=count, inputs=[start, *inputs], device=self.device)

        run_sharded(launch, n, self.device, self.threads)

    def sdf(self, fp: Footprints, empty_value: float, inside_only: bool = False) -> np.ndarray:
        """Signed distance ``[ny, nx]`` [m] of the cell centres to the union of ``fp`` (``empty_value`` where there
        is none); with ``inside_only``, exact only where it is <= 0 (positive elsewhere)."""
        wp, K, dev = self.wp, self.K, self.device
        out = wp.empty((self.ny, self.nx), dtype=float, device=dev)
        if self.reference:
            wp.launch(K.union_sdf, dim=(self.ny, self.nx), device=dev,
                      inputs=[self.o, self.res, *self._arrays(fp), empty_value, out])
            self.visits += self.nx * self.ny * len(fp)
            return out.numpy()
        start, items, lo, hi, first = self._bins(fp)
        arrays = self._arrays(fp)
        d_start, d_items = wp.array(start, dtype=int, device=dev), wp.array(items, dtype=int, device=dev)
        n = self.tiles_x * self.tiles_y
        size = self.tile * self.res
        margin = 1e-2 * self.res + 1e-6 * float(np.abs(self.origin).max() + max(self.nx, self.ny) * self.res)
        if inside_only:
            reach = np.full(n, margin, np.float32)
        else:
            bound = wp.empty(n, dtype=float, device=dev)
            seed = wp.empty(n, dtype=int, device=dev)
            best = wp.empty(n, dtype=float, device=dev)
            wp.launch(K.tile_centre_bounds, dim=n, device=dev, inputs=[
                self.o, self.res, self.tile, self.tiles_x, *arrays, d_start, d_items, bound, seed])
            wp.launch(K.propagate_bounds, dim=1, device=dev, inputs=[
                self.tiles_x, self.tiles_y, size, bound, seed, best])
            b = best.numpy().astype(np.float64)
            # from the tile's centre to its farthest cell centre, plus round-off
            reach = np.where(b < 1e29, b * (1 + 1e-5) + (self.tile - 1) * self.res * 0.7072 + margin, 1e30)
        counts = np.diff(start)
        next_bin = np.full((self.tiles_y, self.tiles_x + 1), self.tiles_x, np.int32)
        nonempty = (counts.reshape(self.tiles_y, self.tiles_x) > 0)
        idx = np.where(nonempty, np.arange(self.tiles_x)[None, :], self.tiles_x)
        next_bin[:, :-1] = np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]
        visits = wp.empty(n, dtype=int, device=dev)
        self._sharded(K.union_sdf_binned, [
            self.o, self.res, self.tile, self.tiles_x, self.tiles_y, *arrays,
            wp.array(lo, dtype=wp.vec2, device=dev), wp.array(hi, dtype=wp.vec2, device=dev),
            wp.array(first, dtype=wp.vec2i, device=dev), d_start, d_items,
            wp.array(next_bin, dtype=int, device=dev), wp.array(reach.astype(np.float32), dtype=float, device=dev),
            float(empty_value), out, visits])
        self.visits += int(visits.numpy().astype(np.int64).sum())
        return out.numpy()

    def paint(self, terrain: Footprints) -> np.ndarray:
        """Painter's algorithm over the terrain patches: the ``[ny, nx]`` material label (-1 where none)."""
        wp, K, dev = self.wp, self.K, self.device
        label = wp.empty((self.ny, self.nx), dtype=int, device=dev)
        materials = wp.array(terrain.material, dtype=int, device=dev)
        if self.reference:
            wp.launch(K.paint_layers, dim=(self.ny, self.nx), device=dev,
                      inputs=[self.o, self.res, *self._arrays(terrain), materials, label])
        else:
            start, items, *_ = self._bins(terrain)
            self._sharded(K.paint_layers_binned, [
                self.o, self.res, self.tile, self.tiles_x, *self._arrays(terrain),
                wp.array(start, dtype=int, device=dev), wp.array(items, dtype=int, device=dev), materials, label])
        return label.numpy()


# --- reading the stage -------------------------------------------------------------------------------------------


def _read_float(prim, name: str, path, default=None, positive=False) -> float:
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        if default is not None:
            return default
        raise SceneError("required attribute is missing", path=path, prim=str(prim.GetPath()), attribute=name)
    return require_finite_nonnegative(attr.Get(), name, path=path, prim=str(prim.GetPath()), attribute=name,
                                      positive=positive)


def _read_vector(prim, name: str, path, length: int) -> tuple[float, ...]:
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        raise SceneError("required attribute is missing", path=path, prim=str(prim.GetPath()), attribute=name)
    value = attr.Get()
    try:
        values = tuple(float(v) for v in value)
    except TypeError:
        values = ()
    if len(values) != length or not all(math.isfinite(v) for v in values):
        raise SceneError(f"expected {length} finite numbers, got {value!r}", path=path, prim=str(prim.GetPath()),
                         attribute=name)
    return values


def _read_materials(stage, path) -> dict[str, Material]:
    from pxr import UsdPhysics

    root = stage.GetPrimAtPath(schema.MATERIALS)
    materials: dict[str, Material] = {}
    if not root.IsValid():
        raise SceneError("the scene has no materials", path=path, prim=schema.MATERIALS)
    for prim in root.GetChildren():
        if not prim.HasAPI(UsdPhysics.MaterialAPI):
            continue
        where = dict(path=path, prim=str(prim.GetPath()))
        friction = _read_float(prim, "physics:dynamicFriction", path)
        if friction > MAX_FRICTION:
            raise SceneError(f"friction must lie in [0, {MAX_FRICTION}], got {friction}",
                             attribute="physics:dynamicFriction", **where)
        crr = _read_float(prim, schema.ATTR_ROLLING_RESISTANCE, path)
        color_attr = prim.GetAttribute(schema.ATTR_DISPLAY_COLOR)
        authored = color_attr and color_attr.HasAuthoredValue()
        color = tuple(float(c) for c in color_attr.Get()) if authored else (0.5,) * 3
        if len(color) != 3 or not all(0.0 <= c <= 1.0 for c in color):
            raise SceneError(f"expected an RGB colour in [0, 1], got {color}", attribute=schema.ATTR_DISPLAY_COLOR,
                             **where)
        materials[str(prim.GetPath())] = Material(prim.GetName(), friction, crr, color)
    if not materials:
        raise SceneError("no prim with PhysicsMaterialAPI found", path=path, prim=schema.MATERIALS)
    return materials


#: Shape attributes whose values must be finite (Newton turns them into extents).
_SHAPE_ATTRIBUTES = ("size", "radius", "height")


def _check_transforms(stage, path) -> None:
    """Every transform op and shape extent on the stage must hold finite numbers: a NaN or infinite rotation,
    scale or translation would otherwise fail deep inside Newton or poison the raster."""
    from pxr import UsdGeom

    def finite(value) -> bool:
        if value is None:
            return True
        if isinstance(value, (int, float)):
            return math.isfinite(value)
        try:
            return all(finite(v) for v in value)
        except TypeError:
            return True  # not numeric (a token)

    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Xformable):
            continue
        for op in UsdGeom.Xformable(prim).GetOrderedXformOps():
            value = op.Get()
            if not finite(value):
                raise SceneError(f"transform op holds a non-finite value {value}", path=path, prim=str(prim.GetPath()),
                                 attribute=op.GetOpName())
        if prim.IsA(UsdGeom.Gprim):
            for name in _SHAPE_ATTRIBUTES:
                attr = prim.GetAttribute(name)
                if attr and attr.HasAuthoredValue() and not finite(attr.Get()):
                    raise SceneError(f"must be finite, got {attr.Get()}", path=path, prim=str(prim.GetPath()),
                                     attribute=name)


def _read_robot(stage, path) -> tuple[RobotSpec, tuple[float, float, float]]:
    from pxr import UsdGeom

    prim = stage.GetPrimAtPath(schema.ROBOT)
    if not prim.IsValid():
        raise SceneError("the scene has no robot prim", path=path, prim=schema.ROBOT)
    values = {}
    for field_name, attr_name in ROBOT_ATTRIBUTES.items():
        if field_name not in RobotSpec.REQUIRED and not prim.HasAttribute(attr_name):
            continue  # optional: the RobotSpec default applies
        values[field_name] = _read_float(prim, attr_name, path, positive=field_name in RobotSpec.POSITIVE)
    xf = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0.0)
    t = xf.ExtractTranslation()
    yaw = math.atan2(xf[0][1], xf[0][0])
    return RobotSpec(**values), (float(t[0]), float(t[1]), float(yaw))


def _read_episodes(stage, path, grid: SceneGrid, robot: RobotSpec) -> tuple[Episode, ...]:
    root = stage.GetPrimAtPath(schema.EPISODES)
    if not root.IsValid():
        return ()
    episodes = []
    for prim in root.GetChildren():
        start = _read_vector(prim, schema.ATTR_START, path, 3)
        goal = _read_vector(prim, schema.ATTR_GOAL, path, 2)
        payload = None
        if prim.HasAttribute(schema.ATTR_PAYLOAD):
            payload = _read_float(prim, schema.ATTR_PAYLOAD, path)
        ep_robot = robot_with_payload(robot, payload)
        _check_pose(grid, ep_robot, start[:2], path, str(prim.GetPath()), schema.ATTR_START, "episode start")
        _check_pose(grid, ep_robot, goal, path, str(prim.GetPath()), schema.ATTR_GOAL, "episode goal")
        episodes.append(Episode(prim.GetName(), start, goal, payload))
    return tuple(episodes)


def _check_pose(grid: SceneGrid, robot: RobotSpec, xy, path, prim: str, attribute: str, what: str) -> None:
    """A start or goal must lie on known free ground with the robot's footprint clear of obstacles."""
    xy = np.asarray(xy, dtype=np.float64)
    if not grid.contains(xy):
        raise SceneError(f"{what} {tuple(xy)} lies outside the scene", path=path, prim=prim, attribute=attribute)
    ix, iy = grid.cell_of(xy)
    if grid.occupancy[iy, ix] == UNKNOWN:
        raise SceneError(f"{what} {tuple(xy)} lies in unknown space", path=path, prim=prim, attribute=attribute)
    clearance = float(grid.sample("sdf", xy))
    if clearance < robot.footprint_radius:
        inside = "inside an obstacle" if clearance < 0 else "too close to an obstacle"
        raise SceneError(f"{what} {tuple(xy)} is {inside} (clearance {clearance:.3f} m < footprint radius "
                         f"{robot.footprint_radius:.3f} m)", path=path, prim=prim, attribute=attribute)


# --- Newton import -------------------------------------------------------------------------------------------------


def _newton_model(stage, materials: dict[str, Material], path):
    """Import the stage's static shapes with Newton; pcntf's ground data rides along as custom attributes."""
    import newton
    import warp as wp

    index_of = {p: i for i, p in enumerate(materials)}

    def bound_material(prim):
        from pxr import UsdShade

        mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial("physics")
        return str(mat.GetPath()) if mat else None

    def material_index(_value, ctx):
        prim = ctx["prim"]
        if not schema.is_under(str(prim.GetPath()), schema.TERRAIN):
            return None
        mat = bound_material(prim)
        if mat not in index_of:
            raise SceneError(f"terrain patch must be bound (purpose 'physics') to a material under {schema.MATERIALS}, "
                             f"found {mat!r}", path=path, prim=str(prim.GetPath()),
                             attribute="material:binding:physics")
        return index_of[mat]

    def display_color(_value, ctx):
        from pxr import UsdGeom

        gprim = UsdGeom.Gprim(ctx["prim"])
        value = gprim.GetDisplayColorAttr().Get() if gprim else None
        return wp.vec3(*value[0]) if value else None

    spec = newton.ModelBuilder.CustomAttribute
    shape = newton.Model.AttributeFrequency.SHAPE
    builder = newton.ModelBuilder()
    for name, dtype, default, fn in (("material", wp.int32, -1, material_index),
                                     ("color", wp.vec3, wp.vec3(0.5, 0.5, 0.5), display_color)):
        builder.add_custom_attribute(spec(name=name, dtype=dtype, frequency=shape, namespace="pcntf", default=default,
                                          usd_attribute_name="*", usd_value_transformer=fn))
    try:
        builder.add_usd(stage, ignore_paths=[f"^{schema.ROBOT}(/.*)?$", f"^{schema.EPISODES}(/.*)?$"])
    except SceneError:
        raise
    except Exception as exc:
        raise SceneError(f"Newton could not import the stage: {' '.join(str(exc).split())}", path=path) from None
    return builder.finalize(device="cpu")


def _check_newton_friction(mu: float, index: int, materials, path, prim: str) -> None:
    """Newton's material import and the scene's material table read the same attribute; the grid's friction comes
    from the table, so a disagreement would be a silent change of the physics."""
    want = np.float32(materials[index].friction)
    if not np.isclose(np.float32(mu), want, rtol=1e-6, atol=1e-7):
        raise SceneError(f"Newton imported friction {float(mu)} but the bound material has {float(want)}", path=path,
                         prim=prim, attribute="material:binding:physics")


def _footprints(stage, model, materials, path) -> tuple[Footprints, Footprints, Footprints]:
    """Split the model's shapes into obstacle, terrain (in painting order) and unknown footprints."""
    import newton

    order = {str(p.GetPath()): i for i, p in enumerate(stage.Traverse())}
    types = model.shape_type.numpy()
    xforms = model.shape_transform.numpy()
    scales = model.shape_scale.numpy()
    flags = model.shape_flags.numpy()
    mu = model.shape_material_mu.numpy()
    mat = model.pcntf.material.numpy()
    color = model.pcntf.color.numpy()
    groups = {"obstacle": [], "terrain": [], "unknown": []}
    for i, label in enumerate(model.shape_label):
        if schema.is_under(label, schema.TERRAIN):
            role = "terrain"
        elif schema.is_under(label, schema.UNKNOWN):
            role = "unknown"
        elif flags[i] & int(newton.ShapeFlags.COLLIDE_SHAPES):
            role = "obstacle"
        else:
            continue  # visual-only geometry outside the convention
        p, q = xforms[i, :3], xforms[i, 3:]
        if abs(q[0]) > 1e-4 or abs(q[1]) > 1e-4:
            raise SceneError("shapes must only be rotated about Z (their footprint is rasterised)", path=path,
                             prim=label, attribute="xformOp:rotateXYZ")
        yaw = 2.0 * math.atan2(q[2], q[3])
        t = int(types[i])
        if t == int(newton.GeoType.BOX):
            kind, half, top = FOOTPRINT_BOX, (scales[i, 0], scales[i, 1]), p[2] + scales[i, 2]
        elif t in (int(newton.GeoType.CYLINDER), int(newton.GeoType.CAPSULE), int(newton.GeoType.SPHERE)):
            half_height = scales[i, 0] if t == int(newton.GeoType.SPHERE) else scales[i, 1]
            kind, half, top = FOOTPRINT_DISC, (scales[i, 0], 0.0), p[2] + half_height
        else:
            raise SceneError(f"collider type {newton.GeoType(t).name} is not supported (use Cube or Cylinder)",
                             path=path, prim=label)
        groups[role].append(dict(kind=kind, center=(p[0], p[1]), yaw=yaw, half=half, height=max(top, 0.0),
                                 color=tuple(color[i]), material=mat[i], label=label))
        if role == "terrain":
            _check_newton_friction(mu[i], mat[i], materials, path, label)
    groups["terrain"].sort(key=lambda r: order.get(r["label"], 0))
    return tuple(Footprints.stack(groups[k]) for k in ("obstacle", "terrain", "unknown"))
