"""Navigation on maps built online (``pcntf eval nav --map online``): the per-robot maps, the masks the planner
reads from them, the fields re-solved on them, and the closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.fields.online import OnlineMap, OnlineMapConfig, truncated_sdf
from pcntf_warp._src.planning.projection import cells_hit, unsafe_mask
from pcntf_warp._src.scenes.grid import FREE, OBSTACLE, UNKNOWN


def _brute_sdf(obstacle, res, cap):
    out = np.empty(obstacle.shape)
    src, other = np.argwhere(obstacle), np.argwhere(~obstacle)
    for (iy, ix) in np.ndindex(*obstacle.shape):
        cells, sign = (other, -1.0) if obstacle[iy, ix] else (src, 1.0)
        d = np.hypot(*(cells - [iy, ix]).T).min() * res - 0.5 * res if len(cells) else np.inf
        out[iy, ix] = sign * min(d, cap)
    return out


@pytest.mark.parametrize("shape, cap", [((30, 40), 0.6), ((6, 9), 1.0), ((3, 50), 0.3), ((25, 25), 0.05)])
def test_truncated_sdf_is_the_brute_force_distance_on_any_grid(shape, cap):
    """Every cell, against the brute-force distance: grids smaller than the range (a shift past the edge used to
    fail) and obstacles in one corner (the computation covers only the box around them)."""
    rng = np.random.default_rng(11)
    res = 0.05
    for corner in (False, True):
        obstacle = rng.random(shape) < 0.04
        if corner:
            obstacle[:] = False
            obstacle[: max(1, shape[0] // 4), : max(1, shape[1] // 4)] = True
        np.testing.assert_allclose(truncated_sdf(obstacle, res, cap), _brute_sdf(obstacle, res, cap), atol=1e-6)


def _box_grid(open_grid, known_radius=None, center=(0.05, 0.05)):
    """``open_grid`` with everything unknown except a disc of ``known_radius`` [m] around ``center``."""
    from dataclasses import replace

    xs, ys = open_grid.cell_centers()
    d = np.hypot(xs[None, :] - center[0], ys[:, None] - center[1])
    occ = np.where(d <= known_radius, FREE, UNKNOWN).astype(open_grid.occupancy.dtype)
    return replace(open_grid, occupancy=occ)


def test_unknown_space_is_kept_off_the_footprint_as_a_disc(open_grid):
    """A robot on an observed disc of footprint + margin + a cell may stand (the box around the disc kept it
    stopped forever); on a disc smaller than footprint + margin it may not."""
    radius, margin, h = 0.25, 0.05, open_grid.resolution
    centre = np.array([[0.05, 0.05]])
    wide = _box_grid(open_grid, radius + margin + 2 * h)
    narrow = _box_grid(open_grid, radius + margin - 2 * h)
    assert not cells_hit(unsafe_mask(wide, radius, margin), wide, centre)[0]
    assert cells_hit(unsafe_mask(narrow, radius, margin), narrow, centre)[0]
    # every cell the mask admits has no unknown cell under the footprint (+ margin)
    m = unsafe_mask(wide, radius, margin)
    ok = np.argwhere(~m)
    unknown = np.argwhere(wide.occupancy == UNKNOWN)
    d = np.min(np.hypot(*(unknown[None] - ok[:, None]).transpose(2, 0, 1)), axis=1) * h - 0.5 * h
    assert d.min() >= radius + margin - 1e-9


def test_cells_hit_with_a_mask_per_robot_is_each_robots_own(open_grid, rng):
    g = open_grid
    masks = rng.random((3, *g.shape)) < 0.3
    pts = rng.uniform(-1.0, 21.0, size=(3, 7, 5, 2))
    both = cells_hit(masks, g, pts)
    for e in range(3):
        np.testing.assert_array_equal(both[e], cells_hit(masks[e], g, pts[e]))
    with pytest.raises(ValueError, match="2 masks for points of 3 robots"):
        cells_hit(masks[:2], g, pts)


def test_the_disc_under_the_robot_has_no_holes_and_yields_to_obstacles_seen_later(rooms_scene):
    """The assumed-free disc around the robot's cell is whole wherever the robot stands in its cell (offsets in
    metres left holes on cell borders), and an obstacle the camera sees there later is one at its first hit,
    however many frames assumed it free."""
    g = rooms_scene.grid
    h = g.resolution
    xs, ys = g.cell_centers()
    for dx in (-0.5 * h, -0.499 * h, 0.0, 0.25 * h, 0.4999 * h):
        m = OnlineMap.like(g, config=OnlineMapConfig(robot_radius=0.4))
        m._mark_disc(np.array([[xs[40] + dx, ys[40]]]), 0.4)
        known = np.argwhere(m.occupancy == FREE)
        c = g.cell_of(np.array([xs[40] + dx, ys[40]]))
        assert len(known) == len(np.argwhere(np.hypot(*np.mgrid[-8:9, -8:9]) * h <= 0.4))
        assert np.hypot(known[:, 0] - c[1], known[:, 1] - c[0]).max() * h <= 0.4 + 1e-9
    m = OnlineMap.like(g, config=OnlineMapConfig(robot_radius=0.4))
    for _ in range(20):
        m._mark_disc(np.array([[xs[40], ys[40]]]), 0.4)
    assert m.occupancy[40, 44] == FREE
    m.hits[40, 44] = 1  # the camera's first return from an obstacle 4 cells away
    assert m.occupancy[40, 44] == OBSTACLE and m.occupancy[40, 43] == FREE


def test_landmarks_seen_inside_obstacles_move_to_the_nearest_free_cell(flat_scene):
    from pcntf_warp._src.planning.timefield import sources_on

    g = flat_scene.grid
    xs, ys = g.cell_centers()
    iy, ix = np.argwhere(g.occupancy == OBSTACLE)[len(np.argwhere(g.occupancy == OBSTACLE)) // 2]
    free_pt = np.argwhere(g.free)[100]
    pts = np.array([[xs[ix], ys[iy]], [xs[free_pt[1]], ys[free_pt[0]]]])
    moved = sources_on(g, pts)
    np.testing.assert_array_equal(moved[1], pts[1])  # a free source stays
    c = g.cell_of(moved[:1])[0]
    assert g.free[c[1], c[0]]
    free = np.argwhere(g.free)
    assert np.hypot(c[1] - iy, c[0] - ix) == pytest.approx(np.hypot(*(free - [iy, ix]).T).min())


def test_online_maps_start_empty_and_learn_only_what_the_camera_shows(flat_scene):
    """Two robots, a few cycles of the planner's map stage: each map holds its own frames only, the goal's cell
    is never blocked, every robot may stand where it starts, and what it marks free is free."""
    from pcntf_warp._src.env.vector import EnvConfig, NavVectorEnv, Regime
    from pcntf_warp._src.planning.maps import OnlineMaps
    from pcntf_warp._src.planning.predictors import History

    g, robot = flat_scene.grid, flat_scene.robot
    starts = [(0.8, 0.8, 0.0), (1.0, 2.0, np.pi)]
    goals = np.array([[4.0, 0.8], [2.5, 1.0]])
    env = NavVectorEnv([flat_scene], EnvConfig(history=3))
    params = np.stack([Regime().params(robot)] * 2)
    obs = env.reset(starts, params, 0, goals, seed=0)
    maps = OnlineMaps(g, robot, goals, EnvConfig().camera_config(), 0.0, 0.05)
    assert (maps.maps[0].occupancy == UNKNOWN).all() and maps.known_fraction(0) == 0.0
    hist = History(3)
    hist.push(obs, env)
    for _ in range(3):
        maps.observe(np.arange(2), hist.pose, hist.rgbd[:, -1])
        hist.push(env.step(np.zeros((2, 2), np.float32))[0], env)
    for i in range(2):
        occ = maps.maps[i].occupancy
        assert 0.0 < maps.known_fraction(i) < 0.5
        assert (g.occupancy[occ == FREE] == FREE).mean() > 0.98
        ix, iy = g.cell_of(goals[i])
        assert not maps.blocked(i)[iy, ix] and maps.planning_grid(i).occupancy[iy, ix] == FREE
        sx, sy = g.cell_of(np.array(starts[i][:2]))
        assert not maps.unsafe_exec([i])[0][sy, sx]
    assert not np.array_equal(maps.maps[0].occupancy, maps.maps[1].occupancy)  # facing opposite ways
    assert maps.version.min() >= 2


def test_nav_config_names_a_bad_map():
    from pcntf_warp._src.planning.evaluate import NavConfig

    with pytest.raises(ArgumentError, match="map must be one of known, online, got 'sketch'"):
        NavConfig(map="sketch")


def test_online_fields_start_untrained_on_the_scene_box_without_obstacles(flat_scene, tmp_path):
    """The online field knows nothing of the scene: its landmarks spread over the obstacle-free box, ``T`` the
    landmark bound (never below the straight-line time, symmetric), nothing trained or cached."""
    import torch

    from pcntf_warp._src.planning.evaluate import NavConfig, blank_scene, scene_field

    blank = blank_scene(flat_scene)
    assert blank.grid.shape == flat_scene.grid.shape and blank.grid.free.all()
    assert (flat_scene.grid.occupancy == OBSTACLE).any()  # the scene itself is untouched
    model = scene_field(flat_scene, tmp_path, NavConfig(quick=True, map="online"))
    assert not (tmp_path / "fields").exists()
    assert len(model.landmark_sources(blank.grid.free)) == model.config.landmarks
    rng = np.random.default_rng(2)
    a = torch.as_tensor(rng.uniform([0.2, 0.2], [5.8, 3.8], (64, 2)), dtype=torch.float32)
    b = torch.as_tensor(rng.uniform([0.2, 0.2], [5.8, 3.8], (64, 2)), dtype=torch.float32)
    with torch.no_grad():
        t_ab, t_ba = model(a, b), model(b, a)
    assert torch.equal(t_ab, t_ba)
    assert (t_ab >= torch.linalg.vector_norm(a - b, dim=-1) / model.max_speed * (1 - 1e-5)).all()


def test_eval_nav_online_runs_paired_and_reproducible_episodes(tmp_path, capsys, flat_scene_path):
    """``--map online`` on the unit-test room, with a neural field (its landmarks re-solved on each robot's map),
    grid fields and the simulator: the same results twice, every robot's map partial, the map stage timed, the
    episodes those of ``--map known`` (paired), no collision, and no field trained for the online runs."""
    from pcntf_warp.cli import main

    runs = []
    for k, kind in enumerate(("online", "online", "known")):
        code = main(["eval", "nav", "--scene", str(flat_scene_path), "--quick", "--methods", "antf,antf-grid,oracle",
                     "--episodes", "2", "--latency-cycles", "3", "--map", kind, "--fields", str(tmp_path / "f"),
                     "--out", str(tmp_path / f"nav{k}"), "--json"])
        assert code == 0
        capsys.readouterr()
        runs.append(json.loads((tmp_path / f"nav{k}" / "nav.json").read_text()))
    online, again, known = runs
    assert online["config"]["map"] == "online" and known["config"]["map"] == "known"
    assert online["per_episode"] == again["per_episode"]
    assert online["episode_table"] == known["episode_table"]
    for name in ("antf", "antf-grid", "oracle"):
        m = online["methods"][name]
        assert 0.0 < m["map_known_mean"] < 1.0 and known["methods"][name]["map_known_mean"] == 1.0
        assert m["stages_ms_median"]["map"] > 0.0 and known["methods"][name]["stages_ms_median"]["map"] == 0.0
        assert m["stages_ms_median"]["rollout"] > 0.0  # the kinematic prediction is timed too (not before 12-24)
        assert m["resolves_mean"] >= 1  # re-solved on new geometry, although the speed model is fixed
        assert m["collision_rate"] == 0.0
    cached = sorted(p.name for p in (tmp_path / "f" / "fields").iterdir())
    assert len(cached) == 1  # the scene's own field (known); online starts untrained, nothing to cache


def test_the_planner_does_not_reverse_on_an_online_map(flat_scene):
    """Behind the robot lies space its forward camera has not observed: command sequences that reverse (the
    sampling MPC's can; the shared candidates never do) are infeasible, and no command backs up; on the known map
    the same sequences stay feasible."""
    from pcntf_warp._src.eikonal.speed import footprint_blocked
    from pcntf_warp._src.env.vector import EnvConfig, NavVectorEnv, Regime
    from pcntf_warp._src.fields.model import GeoSpeed
    from pcntf_warp._src.planning.maps import OnlineMaps
    from pcntf_warp._src.planning.planner import STAGES, Planner, _SubHistory
    from pcntf_warp._src.planning.predictors import History, KinematicPredictor
    from pcntf_warp._src.planning.timefield import GridTimeToGo

    g, robot = flat_scene.grid, flat_scene.robot
    goals = np.array([[0.8, 3.0]])
    env = NavVectorEnv([flat_scene], EnvConfig(history=3))
    obs = env.reset([(2.0, 2.2, 0.0)], np.stack([Regime().params(robot)]), 0, goals, seed=0)
    hist = History(3)
    hist.push(obs, env)
    geo = lambda i, grid: GeoSpeed.for_robot(robot).grid(grid).astype(np.float32)  # noqa: E731
    seqs = np.zeros((1, 4, 8, 2), np.float32)
    seqs[0, :, :, 0] = np.array([0.1, 0.05, -0.05, -0.1])[:, None]  # two forward, two backing up slowly
    feasible = {}
    for kind in ("known", "online"):
        maps = OnlineMaps(g, robot, goals, EnvConfig().camera_config(), 0.0, 0.05) if kind == "online" else None
        grid0 = maps.planning_grid(0) if maps else g
        blocked0 = maps.blocked(0) if maps else footprint_blocked(g, robot.footprint_radius)
        s = geo(0, grid0)
        p = Planner(kind, g, robot, GridTimeToGo(grid0, blocked0, goals, s), KinematicPredictor(), [s],
                    condition=False, maps=maps, speed_model=geo)
        assert p.act(hist, np.zeros((1, 2), np.float32))[0, 0] >= 0.0
        cost = p._evaluate(_SubHistory(hist, np.arange(1)), np.arange(1), seqs, np.zeros((1, 2)), None,
                           dict.fromkeys(STAGES, 0.0), p.maps.unsafe_exec(np.arange(1)))
        feasible[kind] = np.isfinite(cost[0])
    assert feasible["known"].all()
    np.testing.assert_array_equal(feasible["online"], [True, True, False, False])


def test_eval_nav_online_decodes_the_speed_on_each_robots_map(tmp_path, capsys, flat_scene_path):
    """``pcntf-grid`` online on the shipped ELWM and decoders: ``s_eff`` is decoded on each robot's own map (one
    robot at a time) and its grid field re-solved there."""
    from pathlib import Path

    from pcntf_warp.cli import main

    root = Path(__file__).resolve().parents[1] / "checkpoints"
    code = main(["eval", "nav", "--scene", str(flat_scene_path), "--quick", "--methods", "pcntf-grid", "--episodes",
                 "2", "--latency-cycles", "2", "--map", "online", "--elwm", str(root / "elwm.pt"), "--physics",
                 str(root), "--fields", str(tmp_path / "f"), "--out", str(tmp_path / "nav"), "--json"])
    assert code == 0
    m = json.loads(capsys.readouterr().out)["methods"]["pcntf-grid"]
    assert m["resolves_mean"] >= 1 and 0.0 < m["map_known_mean"] < 1.0
    assert m["stages_ms_median"]["map"] > 0.0 and m["stages_ms_median"]["rollout"] > 0.0
    assert m["collision_rate"] == 0.0

