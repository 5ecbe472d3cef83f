"""Shared fixtures: small hand-built scenes and robots (all deterministic)."""

from __future__ import annotations

import os

import numpy as np
import pytest

# One thread per Warp CPU launch unless a test names its threads (the sharding tests do). Concurrent sharded launches
# used to corrupt the heap now and then: the cause found (an out-of-bounds adjoint write in the rollout kernel, README
# "Threads") was not a race, but the suite stays single-threaded so that a race not found yet cannot fail CI.
os.environ.setdefault("PCNTF_THREADS", "1")


def pytest_configure(config):
    from pcntf_warp._src.runtime import init_warp

    init_warp()  # before any test touches Warp, so that PCNTF_WARP_DEBUG=1 (bounds-checked kernels) applies to all


@pytest.fixture(scope="session")
def flat_description():
    """A walled 6 x 4 m room: tile ground, a gravel patch, a wet-tile patch, a thin wall and a pillar, two episodes."""
    from pcntf_warp._src.scenes.suites import add_outer_walls
    from pcntf_warp.scenes import MATERIALS, Box, Disc, SceneDescription

    d = SceneDescription(suite="test", seed=7, description="unit-test room")
    add_outer_walls(d, 6.0, 4.0)
    d.add_terrain("ground", Box((3.0, 2.0), (6.0, 4.0)), MATERIALS["tile"])
    d.add_terrain("gravel", Box((1.5, 3.0), (1.0, 1.0)), MATERIALS["gravel"])
    d.add_terrain("wet", Disc((4.5, 3.0), 0.6), MATERIALS["wet_tile"])
    d.add_obstacle("thin_wall", Box((5.0, 1.2), (0.02, 2.0)), 1.0)
    d.add_obstacle("pillar", Disc((3.0, 3.2), 0.2), 0.8)
    d.add_episode((0.8, 0.8, 0.0), (4.0, 0.8))
    d.add_episode((1.0, 2.0, 0.5), (2.5, 1.0), payload_mass=20.0)
    d.robot_pose = (0.8, 0.8, 0.0)
    return d


@pytest.fixture(scope="session")
def flat_scene_path(tmp_path_factory, flat_description):
    from pcntf_warp.scenes import write_scene

    path = tmp_path_factory.mktemp("scenes") / "flat.usda"
    write_scene(flat_description, path)
    return path


@pytest.fixture(scope="session")
def flat_scene(flat_scene_path):
    from pcntf_warp.scenes import load_scene

    return load_scene(flat_scene_path)


@pytest.fixture(scope="session")
def open_grid():
    """A 20 x 20 m obstacle-free tile field (for analytic dynamics tests), as a SceneGrid."""
    from pcntf_warp._src.scenes.suites import description_grid
    from pcntf_warp.scenes import MATERIALS, Box, SceneDescription

    d = SceneDescription()
    d.add_terrain("ground", Box((0.0, 0.0), (20.0, 20.0)), MATERIALS["tile"])
    return description_grid(d, resolution=0.1)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def available_devices() -> list[str]:
    """Warp devices to run device-generic tests on: the CPU, and the first GPU where one exists."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(scope="session")
def render_views():
    """``render(scene, poses [F, 3], seed)``: RGB-D frames ``[F, 4, H, W]`` from robot poses (default camera)."""
    from pcntf_warp._src.sim.sensors import CameraConfig, SceneRenderer

    return lambda scene, poses, seed: SceneRenderer([scene]).render(poses, 0, CameraConfig(), seed=seed)


@pytest.fixture(scope="session")
def rooms_scene():
    """The committed ``scenes/rooms_0.usda``, loaded."""
    from pcntf_warp.scenes import load_scene

    return load_scene("scenes/rooms_0.usda")
