"""USD scene convention: authoring, loading through Newton, rasterisation, suites and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from pcntf_warp._src.errors import ArgumentError, SceneError
from pcntf_warp.scenes import (
    FREE,
    MATERIALS,
    OBSTACLE,
    UNKNOWN,
    Box,
    RobotSpec,
    SceneDescription,
    load_scene,
    write_scene,
)


def test_usd_round_trip(flat_description, flat_scene):
    s = flat_scene
    assert s.robot == flat_description.robot
    assert [e.name for e in s.episodes] == [e.name for e in flat_description.episodes]
    assert s.episodes[1].payload_mass == 20.0 and s.episodes[0].payload_mass is None
    np.testing.assert_allclose(s.episodes[0].start, flat_description.episodes[0].start)
    assert len(s.obstacles) == len(flat_description.obstacles)
    assert {m.name for m in s.materials} == {"tile", "gravel", "wet_tile"}
    assert s.suite == "test" and s.seed == 7 and s.description == "unit-test room"
    np.testing.assert_allclose(s.robot_pose, (0.8, 0.8, 0.0), atol=1e-6)


def test_newton_model_carries_the_shapes_and_friction(flat_scene):
    model = flat_scene.model
    labels = list(model.shape_label)
    assert "/World/Obstacles/thin_wall" in labels and "/World/Terrain/gravel" in labels
    mu = model.shape_material_mu.numpy()[labels.index("/World/Terrain/gravel")]
    assert mu == pytest.approx(MATERIALS["gravel"].friction)


def test_raster_reflects_materials_obstacles_and_distances(flat_scene):
    g = flat_scene.grid
    assert g.resolution == pytest.approx(0.05)
    assert g.sample("friction", [1.5, 3.0]) == pytest.approx(MATERIALS["gravel"].friction, abs=1e-6)
    assert g.sample("rolling_resistance", [1.5, 3.0]) == pytest.approx(MATERIALS["gravel"].rolling_resistance)
    assert g.sample("friction", [4.5, 3.0]) == pytest.approx(MATERIALS["wet_tile"].friction)  # painted last
    assert g.sample("friction", [3.0, 1.0]) == pytest.approx(MATERIALS["tile"].friction)
    # a 2 cm wall thinner than a cell still occupies the cells it crosses
    ix, iy = g.cell_of([5.0, 1.2])
    assert g.occupancy[iy, ix] == OBSTACLE
    # the signed distance is exact at cell centres: 1 m from the thin wall's face
    assert g.sample("sdf", [3.99, 1.2]) == pytest.approx(1.0, abs=0.03)
    assert g.sample("sdf", [3.0, 3.2]) < 0  # inside the pillar
    assert 0.6 < np.mean(g.occupancy == FREE) < 0.97


def test_write_is_atomic_and_bad_descriptions_leave_no_file(tmp_path, flat_description):
    import copy

    bad = copy.deepcopy(flat_description)
    bad.add_obstacle("tall", Box((1.0, 1.0), (0.2, 0.2)), height=-1.0)
    out = tmp_path / "bad.usda"
    with pytest.raises(SceneError, match="height"):
        write_scene(bad, out)
    assert not out.exists() and not list(tmp_path.iterdir())


def _edit(src, dst, old, new):
    text = src.read_text()
    assert old in text, old
    dst.write_text(text.replace(old, new, 1))
    return dst


@pytest.mark.parametrize("old, new, match", [
    ("double pcntf:mass = 20", "double pcntf:massX = 20", "attribute 'pcntf:mass': required attribute is missing"),
    ("double pcntf:mass = 20", "double pcntf:mass = -20", "pcntf:mass must be > 0"),
    ("double pcntf:wheelRadius = 0.08", "double pcntf:wheelRadius = nan", "must be finite"),
    ("float physics:dynamicFriction = 0.55", "float physics:dynamicFriction = -0.5", "/World/Materials/gravel"),
    ('def Xform "Robot"', 'def Xform "Robbie"', "prim '/World/Robot': the scene has no robot prim"),
    ("double3 pcntf:start = (0.8, 0.8, 0)", "double3 pcntf:start = (3, 3.2, 0)", "inside an obstacle"),
    ("double3 pcntf:start = (0.8, 0.8, 0)", "double3 pcntf:start = (30, 3, 0)", "outside the scene"),
    ("double2 pcntf:goal = (4, 0.8)", "double2 pcntf:goal = (4.9, 1.2)", "episode goal"),
])
def test_bad_scene_files_name_file_prim_and_attribute(tmp_path, flat_scene_path, old, new, match):
    bad = _edit(flat_scene_path, tmp_path / "bad.usda", old, new)
    with pytest.raises(SceneError, match=match) as info:
        load_scene(bad)
    assert str(bad) in str(info.value)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        load_scene(tmp_path / "nope.usda")
    junk = tmp_path / "junk.usda"
    junk.write_text("this is not usd")
    with pytest.raises(SceneError, match="not a readable USD file"):
        load_scene(junk)


def test_unbound_terrain_patch_is_rejected(tmp_path, flat_scene_path):
    from pxr import Usd, UsdShade

    stage = Usd.Stage.Open(str(flat_scene_path))
    UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/World/Terrain/gravel")).UnbindAllBindings()
    bad = tmp_path / "unbound.usda"
    stage.GetRootLayer().Export(str(bad))
    with pytest.raises(SceneError, match="prim '/World/Terrain/gravel'.*bound"):
        load_scene(bad)


def test_description_checks():
    with pytest.raises(ArgumentError, match="material"):
        from pcntf_warp.scenes import TerrainPatch

        d = SceneDescription()
        d.terrain.append(TerrainPatch("ground", Box((0, 0), (1, 1)), "lava"))
        write_scene(d, "/nonexistent/never.usda")
    with pytest.raises(SceneError, match="RobotSpec.payload_mass"):
        RobotSpec(payload_mass=-1.0)


# --- suites ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suite", ["rooms", "heldout", "terrain"])
def test_generators_are_deterministic_by_seed(tmp_path, suite):
    from pcntf_warp._src.scenes.suites import generate

    a, b, c = tmp_path / "a.usda", tmp_path / "b.usda", tmp_path / "c.usda"
    write_scene(generate(suite, 3), a)
    write_scene(generate(suite, 3), b)
    write_scene(generate(suite, 4), c)
    assert a.read_text() == b.read_text()
    assert a.read_text() != c.read_text()
    scene = load_scene(a)
    assert len(scene.episodes) == 8
    assert len(scene.obstacles) >= 4


def test_heldout_suite_spans_several_topologies():
    from pcntf_warp._src.scenes.suites import generate

    kinds = {generate("heldout", seed).description.split()[0] for seed in range(12)}
    assert kinds == {"corridor", "loop", "open"}


def test_terrain_suite_puts_physically_slow_ground_on_the_short_route(tmp_path):
    """In each terrain scene the straight line of some episode crosses high rolling resistance or low friction,
    and some episodes carry heavy payloads."""
    from pcntf_warp._src.scenes.suites import generate

    for seed in range(3):
        path = tmp_path / f"t{seed}.usda"
        write_scene(generate("terrain", seed), path)
        scene = load_scene(path)
        g = scene.grid
        hazards = 0
        for ep in scene.episodes:
            line = np.linspace(ep.start[:2], ep.goal, 200)
            inside = g.contains(line)
            crr = g.sample("rolling_resistance", line[inside])
            mu = g.sample("friction", line[inside])
            hazards += bool((crr >= 0.09).mean() > 0.2 or (mu <= 0.2).any())
        assert hazards >= 2
        assert max(e.payload_mass or 0 for e in scene.episodes) >= 15


def test_unknown_space_is_not_an_obstacle_but_is_marked(tmp_path):
    d = SceneDescription()
    d.add_terrain("ground", Box((2, 2), (4, 4)), MATERIALS["tile"])
    d.unknown.append(Box((3.5, 3.5), (1.0, 1.0)))
    d.robot_pose = (1.0, 1.0, 0.0)
    write_scene(d, tmp_path / "u.usda")
    g = load_scene(tmp_path / "u.usda").grid
    ix, iy = g.cell_of([3.5, 3.5])
    assert g.occupancy[iy, ix] == UNKNOWN
    assert g.sample("sdf", [3.5, 3.5]) > 1.0  # no obstacle distance from unknown space


def test_optional_robot_attributes_take_their_defaults(tmp_path, flat_description, monkeypatch):
    """A robot field outside RobotSpec.REQUIRED (as any field added later is) may be missing from a scene."""
    from pxr import Usd

    from pcntf_warp._src.errors import SceneError
    from pcntf_warp.scenes import RobotSpec, load_scene, write_scene

    path = tmp_path / "old.usda"
    write_scene(flat_description, path)
    stage = Usd.Stage.Open(str(path))
    stage.GetPrimAtPath("/World/Robot").RemoveProperty("pcntf:actuationDelay")
    stage.GetRootLayer().Save()
    with pytest.raises(SceneError, match="actuationDelay"):
        load_scene(path)
    monkeypatch.setattr(RobotSpec, "REQUIRED", tuple(f for f in RobotSpec.REQUIRED if f != "actuation_delay"))
    assert load_scene(path).robot.actuation_delay == RobotSpec().actuation_delay


def test_cell_value_reads_the_containing_cell_and_marks_points_off_the_grid(flat_scene):
    grid = flat_scene.grid
    ny, nx = grid.shape
    h, (ox, oy) = grid.resolution, grid.origin
    index = np.arange(ny * nx, dtype=np.float64).reshape(ny, nx)
    # a cell's interior, its lower-left corner (the cell's own: [ix, ix + 1)), the last cell, and four points just
    # off each side of the grid
    pts = np.array([[ox + 2.5 * h, oy + 3.5 * h], [ox + 2 * h, oy + 3 * h], [ox + (nx - 0.5) * h, oy + (ny - 0.5) * h],
                    [ox - 1e-6, oy + h], [ox + nx * h, oy + h], [ox + h, oy - 1e-6], [ox + h, oy + ny * h]])
    got = grid.cell_value(index, pts, outside=-1.0)
    np.testing.assert_array_equal(got, [3 * nx + 2, 3 * nx + 2, ny * nx - 1, -1, -1, -1, -1])
    assert grid.cell_value(index, pts.reshape(7, 1, 2), outside=-1.0).shape == (7, 1)
    mask = np.zeros(grid.shape, bool)
    mask[3, 2] = True
    np.testing.assert_array_equal(grid.cell_value(mask, pts, outside=True), [1, 1, 0, 1, 1, 1, 1])
    with pytest.raises(ArgumentError, match=r"cell_value: array of shape \(2, 2\)"):
        grid.cell_value(np.zeros((2, 2)), pts, outside=0.0)
