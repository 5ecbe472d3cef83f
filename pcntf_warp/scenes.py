"""Scenes: the USD convention, authoring, loading through Newton, rasterisation, suites and map import.

See :mod:`pcntf_warp._src.scenes.schema` for the convention and README.md for a walk-through.
"""

from ._src.scenes.authoring import Box, Disc, Episode, Obstacle, SceneDescription, TerrainPatch, build_stage, write_scene
from ._src.scenes.grid import FREE, OBSTACLE, UNKNOWN, Material, SceneGrid
from ._src.scenes.loader import Footprints, Scene, load_scene, rasterize
from ._src.scenes.materials import MATERIALS, material
from ._src.scenes.robot import RobotSpec

__all__ = [
    "FREE", "MATERIALS", "OBSTACLE", "UNKNOWN", "Box", "Disc", "Episode", "Footprints", "Material", "Obstacle",
    "RobotSpec", "Scene", "SceneDescription", "SceneGrid", "TerrainPatch", "build_stage", "load_scene", "material",
    "rasterize", "write_scene",
]
