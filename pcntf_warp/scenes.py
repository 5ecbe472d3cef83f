"""Scenes: the USD convention, authoring, loading through Newton, rasterisation, suites and map import.

See :mod:`pcntf_warp._src.scenes.schema` for the convention and README.md for a walk-through.
"""

from ._src.scenes.authoring import (
    Box,
    Disc,
    Episode,
    Obstacle,
    SceneDescription,
    TerrainPatch,
    build_stage,
    write_scene,
)
from ._src.scenes.grid import FREE, OBSTACLE, UNKNOWN, Material, SceneGrid
from ._src.scenes.loader import Footprints, Scene, load_scene, rasterize
from ._src.scenes.materials import MATERIALS, material
from ._src.scenes.robot import RobotSpec
from ._src.scenes.rosmap import OccupancyMap, map_to_description, read_rosmap
from ._src.scenes.suites import SUITES, description_grid, generate

__all__ = [
    "FREE",
    "MATERIALS",
    "OBSTACLE",
    "SUITES",
    "UNKNOWN",
    "Box",
    "Disc",
    "Episode",
    "Footprints",
    "Material",
    "Obstacle",
    "OccupancyMap",
    "RobotSpec",
    "Scene",
    "SceneDescription",
    "SceneGrid",
    "TerrainPatch",
    "build_stage",
    "description_grid",
    "generate",
    "load_scene",
    "map_to_description",
    "material",
    "rasterize",
    "read_rosmap",
    "write_scene",
]
