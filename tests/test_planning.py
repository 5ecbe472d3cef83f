"""The planner's parts: candidate limits, the projection's safety property, the constructed slip case, the
simulator predictor against the environment, metric definitions, and the quick closed-loop benchmark."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pcntf_warp._src.scenes.grid import UNKNOWN
from pcntf_warp.env import EnvConfig, NavVectorEnv, Regime
from pcntf_warp.errors import ArgumentError
from pcntf_warp.planning import (
    ADMITTED,
    EMERGENCY_STOP,
    SLOWED,
    TURN_ONLY,
    CommandLimits,
    GridTimeToGo,
    History,
    KinematicPredictor,
    Planner,
    PlannerConfig,
    Prediction,
    ProjectionConfig,
    SimulatorPredictor,
    arc_is_safe,
    candidate_commands,
    drop_stopped,
    episode_scores,
    ground_margin_speed,
    project,
    projection_flags,
    speed_change,
    unicycle,
    unsafe_mask,
    wilson_interval,
)


def _free_poses(grid, n, rng, clearance):
    cells = np.argwhere(grid.free & (grid.sdf > clearance))
    c = cells[rng.integers(len(cells), size=n)]
    h, o = grid.resolution, grid.origin
    return np.stack([o[0] + (c[:, 1] + rng.random(n)) * h, o[1] + (c[:, 0] + rng.random(n)) * h,
                     rng.uniform(-np.pi, np.pi, n)], 1)


def test_candidates_respect_the_limits(flat_scene, rng):
    limits = CommandLimits.for_robot(flat_scene.robot)
    poses = _free_poses(flat_scene.grid, 200, rng, 0.3)
    prev = rng.uniform([limits.v_min, -limits.w_max], [limits.v_max, limits.w_max], size=(200, 2))
    cands = candidate_commands(poses, rng.uniform(-np.pi, np.pi, 200), prev, limits)
    assert cands.shape == (200, 32, 8, 2)
    assert limits.feasible(cands.astype(np.float64), prev[:, None]).all()
    # the speeds reach their targets where the heading is right and the ramp allows
    straight = candidate_commands(np.zeros((1, 3)), np.zeros(1), np.array([[1.0, 0.0]]), limits)
    np.testing.assert_allclose(straight[0, 24, -1], [1.0, 0.0], atol=1e-6)


def _world_with_unknown(flat_scene):
    occ = flat_scene.grid.occupancy.copy()
    ny, nx = occ.shape
    occ[ny // 4 : ny // 2, nx // 8 : nx // 4] = UNKNOWN  # a patch the camera has not seen
    return replace(flat_scene.grid, occupancy=occ)


def test_projection_never_admits_into_obstacles_or_unknown_space(flat_scene):
    """Thousands of random states and commands: the arc each projected command starts (held, then braked) keeps
    the footprint off obstacles (bilinear signed distance >= radius) and off unknown cells, checked by dense
    integration independent of the projection's closed-form arcs; a robot already touching gets a full stop."""
    rng = np.random.default_rng(5)
    grid, robot = _world_with_unknown(flat_scene), flat_scene.robot
    limits = CommandLimits.for_robot(robot)
    cfg = ProjectionConfig()
    unsafe = unsafe_mask(grid, robot.footprint_radius, cfg.margin)
    n = 4000
    poses = _free_poses(grid, n, rng, robot.footprint_radius * 0.8)
    prev = rng.uniform([limits.v_min, -limits.w_max], [limits.v_max, limits.w_max], size=(n, 2))
    planned = rng.uniform([limits.v_min, -limits.w_max], [limits.v_max, limits.w_max], size=(n, 2))
    safe, flags = project(planned, prev, poses, unsafe, grid, limits, cfg)
    assert set(np.unique(flags)) >= {ADMITTED, EMERGENCY_STOP}
    moving = (np.abs(safe[:, 0]) > 0) & (flags != EMERGENCY_STOP)
    assert moving.sum() > n // 3
    v = np.abs(safe[moving, 0])
    horizon = limits.dt + cfg.reaction + v / cfg.braking_decel
    k = 400
    t = horizon[:, None] * np.linspace(0, 1, k)[None]
    dt = np.diff(t, axis=1)
    x, y, psi = (np.repeat(poses[moving, i : i + 1], k, 1) for i in range(3))
    for j in range(1, k):  # dense explicit integration of the held command
        psi[:, j] = psi[:, j - 1] + safe[moving, 1] * dt[:, j - 1]
        mid = 0.5 * (psi[:, j] + psi[:, j - 1])
        x[:, j] = x[:, j - 1] + safe[moving, 0] * dt[:, j - 1] * np.cos(mid)
        y[:, j] = y[:, j - 1] + safe[moving, 0] * dt[:, j - 1] * np.sin(mid)
    pts = np.stack([x, y], -1).reshape(-1, 2)
    assert grid.sample("sdf", pts).min() >= robot.footprint_radius
    ring = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    foot = pts[:, None] + robot.footprint_radius * np.stack([np.cos(ring), np.sin(ring)], -1)[None]
    cells = grid.cell_of(np.concatenate([pts[:, None], foot], 1).reshape(-1, 2))
    assert not (grid.occupancy[cells[:, 1], cells[:, 0]] == UNKNOWN).any()
    # admitted commands keep the acceleration limits; only safety reductions may brake harder
    adm = flags == ADMITTED
    assert (np.abs(safe[adm, 0] - prev[adm, 0]) <= limits.accel * limits.dt + 1e-5).all()
    assert (np.abs(safe[adm, 1] - prev[adm, 1]) <= limits.yaw_accel * limits.dt + 1e-5).all()
    touching = grid.sample("sdf", poses[:, :2]) < robot.footprint_radius
    assert (flags[touching] == EMERGENCY_STOP).all() and (safe[touching] == 0).all()


def test_projection_flags_are_the_projections_verdicts_on_every_candidate(flat_scene):
    """The batched verdicts the planner ranks with (``projection_flags``, ``arc_is_safe`` on ``[E, N, 2]``) are, command
    for command, the flags ``project`` gives each candidate's first command alone, on thousands of random states
    near obstacles and unknown space, with one mask for all robots and with one mask per robot (online maps)."""
    rng = np.random.default_rng(11)
    grid, robot = _world_with_unknown(flat_scene), flat_scene.robot
    limits, cfg = CommandLimits.for_robot(robot), ProjectionConfig()
    unsafe = unsafe_mask(grid, robot.footprint_radius, cfg.margin)
    e = 150
    poses = _free_poses(grid, e, rng, robot.footprint_radius * 0.8)
    prev = rng.uniform([limits.v_min, -limits.w_max], [limits.v_max, limits.w_max], size=(e, 2)).astype(np.float32)
    first = candidate_commands(poses, rng.uniform(-np.pi, np.pi, e), prev, limits)[:, :, 0]  # [E, 32, 2]
    verdict = np.stack([project(first[:, j], prev, poses, unsafe, grid, limits, cfg)[1]
                        for j in range(first.shape[1])], 1)
    assert set(np.unique(verdict)) == {ADMITTED, SLOWED, TURN_ONLY, EMERGENCY_STOP}  # every verdict occurs
    np.testing.assert_array_equal(projection_flags(first, prev, poses, unsafe, grid, limits, cfg), verdict)
    per_robot = np.broadcast_to(unsafe, (e,) + unsafe.shape)
    np.testing.assert_array_equal(projection_flags(first, prev, poses, per_robot, grid, limits, cfg), verdict)
    # one command per robot: the projection's own call, unchanged
    np.testing.assert_array_equal(arc_is_safe(unsafe, grid, poses, first[:, 0].astype(np.float64), cfg, limits.dt),
                                  np.stack([arc_is_safe(unsafe, grid, poses[i:i + 1], first[i:i + 1, 0].astype(
                                      np.float64), cfg, limits.dt)[0] for i in range(e)]))


@pytest.mark.parametrize("infeasible, flags, out", [
    # a feasible candidate moves: the others, which the projection would stop, leave the ranking
    ([[0, 0, 0, 0]], [[ADMITTED, TURN_ONLY, SLOWED, EMERGENCY_STOP]], [[0, 1, 0, 1]]),
    # none moves: the ranking is the feasibility's, the projection then stops the pick
    ([[0, 0, 1]], [[TURN_ONLY, TURN_ONLY, TURN_ONLY]], [[0, 0, 1]]),
    # the only candidate that moves is infeasible: likewise
    ([[1, 0, 0]], [[SLOWED, TURN_ONLY, TURN_ONLY]], [[1, 0, 0]]),
    # per robot
    ([[0, 0], [0, 1]], [[TURN_ONLY, ADMITTED], [TURN_ONLY, TURN_ONLY]], [[1, 0], [0, 1]]),
])
def test_drop_stopped_keeps_the_feasible_candidates_that_move_when_there_are_any(infeasible, flags, out):
    got = drop_stopped(np.array(infeasible, bool), np.array(flags))
    np.testing.assert_array_equal(got, np.array(out, bool))


class SluggishPredictor(KinematicPredictor):
    """A constructed world model of a robot on slippery ground: it covers a tenth of the commanded path."""

    def predict(self, hist, commands):
        pred = super().predict(hist, commands)
        start = pred.poses[..., :1, :]
        pred.poses = start + 0.1 * (pred.poses - start)
        pred.speed = 0.1 * pred.speed
        return pred


class _StraightField:
    """A time field blind to walls: ``T = |g - x|`` [s] at 1 m/s (so its descent runs straight at the goal)."""

    kind = "grid"

    def __init__(self, goals):
        self.goals = np.asarray(goals, np.float64)

    def query_subset(self, idx, points, grad=True, along_route=True):
        d = self.goals[np.asarray(idx)][:, None] - points
        dist = np.linalg.norm(d, axis=-1)
        return dist, -d / np.maximum(dist, 1e-9)[..., None]


def test_the_planner_picks_a_command_the_projection_lets_move(flat_scene):
    """A robot at rest facing a wall, 12 mm from the cells the projection keeps its centre out of, its goal
    straight beyond it, ranked by a predictor that sees it cover a tenth of the commanded path: the cheapest
    candidate drives straight at the wall, feasible over the horizon as predicted, but its braking arc crosses the
    margin even at a quarter of its speed. Without ``skip_stopped`` the projection then turns it into a stop that
    turns nowhere, the same every cycle (a simulator oracle stood so for the rest of an episode, README "Ranking what
    the projection lets move"); with it the robot executes a candidate that moves (here: turning away, slowed). And on
    64 random robots moving near obstacles, their goals beyond the nearest one, every one with a feasible candidate
    that moves executes one."""
    grid, robot = flat_scene.grid, flat_scene.robot
    unsafe = unsafe_mask(grid, robot.footprint_radius, ProjectionConfig().margin)
    xs = np.arange(4.0, 4.99, 0.001)
    x = xs[grid.cell_value(unsafe, np.stack([xs, np.full_like(xs, 1.2)], 1), outside=True)].min() - 0.012
    hist = History(8)
    hist.pose = np.array([[x, 1.2, 0.0]])  # facing the thin wall at x = 4.99 m
    prev = np.zeros((1, 2), np.float32)
    out = {}
    for skip in (False, True):
        planner = Planner("test", grid, robot, _StraightField([(5.5, 1.2)]), SluggishPredictor(),
                          [np.full(grid.shape, robot.max_speed, np.float32)],
                          condition=False, config=PlannerConfig(skip_stopped=skip))
        out[skip] = planner.act(hist, prev)[0], planner.flags[-1][0]
    assert out[False][1] == TURN_ONLY and np.abs(out[False][0]).max() < 1e-6  # a stop, whichever cycle
    assert out[True][1] in (ADMITTED, SLOWED) and abs(out[True][0][1]) > 0.1  # it turns away, as it planned

    rng = np.random.default_rng(3)
    margin = ProjectionConfig().margin
    cells = np.argwhere(grid.free & (grid.sdf > robot.footprint_radius + margin)
                        & (grid.sdf < robot.footprint_radius + margin + 0.15))
    c = cells[rng.integers(len(cells), size=64)]
    h, o = grid.resolution, grid.origin
    hist.pose = np.stack([o[0] + (c[:, 1] + rng.random(64)) * h, o[1] + (c[:, 0] + rng.random(64)) * h,
                          rng.uniform(-np.pi, np.pi, 64)], 1)
    prev = np.stack([rng.uniform(0.0, 0.6, 64), np.zeros(64)], 1).astype(np.float32)  # moving, slowly
    eps = np.array([[1e-3, 0.0], [0.0, 1e-3]])
    grad = np.stack([grid.sample("sdf", hist.pose[:, :2] + d) - grid.sample("sdf", hist.pose[:, :2] - d)
                     for d in eps], 1)
    goals = hist.pose[:, :2] - 2.0 * grad / np.linalg.norm(grad, axis=1, keepdims=True)  # beyond the nearest wall
    speeds = [np.full(grid.shape, robot.max_speed, np.float32)] * 64
    planner = Planner("test", grid, robot, _StraightField(goals), SluggishPredictor(), speeds, condition=False)
    planner.act(hist, prev)
    flags = projection_flags(planner.last_candidates[:, :, 0], prev, hist.pose, planner.maps.unsafe_exec(None), grid,
                             planner.limits)
    moving = (flags == ADMITTED) | (flags == SLOWED)
    can = (np.isfinite(planner.last_costs) & moving).any(1)  # a feasible candidate moves
    pick = planner.last_costs.argmin(1)
    assert can.sum() > 32 and moving[np.arange(64), pick][can].all()
    assert np.isin(planner.flags[-1][can], (ADMITTED, SLOWED)).all()
    assert ((flags == TURN_ONLY).any(1) & can).sum() >= 5  # robots that had candidates to leave out


class SlipPredictor(KinematicPredictor):
    """A constructed world model: commands above 0.6 m/s slip (the wheels spin, the robot covers 30% of the
    commanded path, the delay and slip heads say so); slower ones track perfectly."""

    def predict(self, hist, commands):
        pred = super().predict(hist, commands)
        fast = commands[..., 0].max(-1) > 0.6
        start = pred.poses[..., :1, :]
        pred.poses = np.where(fast[..., None, None], start + 0.3 * (pred.poses - start), pred.poses)
        pred.speed = np.where(fast[..., None], 0.3 * pred.speed, pred.speed)
        pred.dT = np.where(fast, 0.56, 0.0)
        pred.slip = np.where(fast, 0.7, 0.0)
        return pred


def _planner(scene, predictor, goal=(5.5, 0.8), config=PlannerConfig(), goals=None):
    from pcntf_warp.eikonal import footprint_blocked
    from pcntf_warp.fields import GeoSpeed

    g = scene.grid
    s = GeoSpeed.for_robot(scene.robot).grid(g).astype(np.float32)
    goals = np.array([goal]) if goals is None else goals
    field = GridTimeToGo(g, footprint_blocked(g, scene.robot.footprint_radius), goals, s)
    return Planner("test", g, scene.robot, field, predictor, [s] * len(goals), condition=False, config=config)


@pytest.mark.parametrize("heading, grad, turn", [
    (0.0, (-1.0, 0.0), 0.0),  # facing down the field
    (np.pi / 2, (-1.0, 0.0), np.pi / 4),  # a quarter turn at 2 rad/s
    (np.pi, (-2.0, 0.0), np.pi / 2),  # facing away; the gradient's size does not matter
    (3.0, (1.0, 0.0), (np.pi - 3.0) / 2),  # descent towards -x: the short way round, across +-pi
    (-3.0, (1.0, 0.0), (np.pi - 3.0) / 2),
    (1.0, (0.0, 0.0), 0.0),  # a flat field (the goal): no direction to face
    (1.0, (np.nan, 0.0), 0.0),
])
def test_terminal_turn_time_is_the_turn_on_the_spot_to_the_descent_direction(heading, grad, turn):
    from pcntf_warp.planning import terminal_turn_time

    got = terminal_turn_time(np.array([heading]), np.array([grad]), 2.0)
    np.testing.assert_allclose(got, [turn], atol=1e-12)
    h = torch.tensor([heading], dtype=torch.float64, requires_grad=True)
    t = terminal_turn_time(h, torch.tensor([grad], dtype=torch.float64), 2.0)
    np.testing.assert_allclose(t.detach().numpy(), [turn], atol=1e-12)
    t.sum().backward()  # differentiable in the heading (the fine-tuning loop ranks through it)
    assert torch.isfinite(h.grad).all()


class DeadbandPredictor(KinematicPredictor):
    """A constructed world model of a heavily loaded robot: no translation within the horizon, and a yaw deadband
    (the wheels' torque does not overcome the rolling resistance below 0.6 rad/s; above it the robot turns at the
    excess)."""

    def predict(self, hist, commands):
        pred = super().predict(hist, commands)
        w = commands[..., 1]
        turned = np.sign(w) * np.maximum(np.abs(w) - 0.6, 0.0) * 0.1
        heading = hist.pose[:, None, None, 2] + np.concatenate([np.zeros(w.shape[:-1] + (1,)), np.cumsum(turned, -1)],
                                                                -1)
        pred.poses = np.concatenate([np.broadcast_to(hist.pose[:, None, None, :2], heading.shape + (2,)),
                                     heading[..., None]], -1)
        pred.speed = np.zeros_like(pred.speed)
        return pred


def test_the_terminal_cost_counts_the_turn_to_the_descent_direction(flat_scene):
    """A loaded robot at rest facing away from its goal: no candidate moves it within the horizon, so by position
    alone they all cost the same whichever way they turn, and the smallest change of command decides, not where
    the robot would end up facing (on terrain, heavy-payload robots spun past the direction they wanted, or kept a
    yaw rate that did not turn them, for the rest of their episodes). With the turn in the terminal cost the robot
    starts the short way round, mirrored with the pose, by the largest step its yaw acceleration allows."""
    from pcntf_warp.planning import CostConfig

    prev = np.zeros((1, 2), np.float32)
    dw = CommandLimits.for_robot(flat_scene.robot).yaw_accel * 0.1
    picked = {}
    g = _planner(flat_scene, KinematicPredictor()).field.query_subset([0], np.array([[[1.0, 0.8]]]))[1][0, 0]
    down = np.arctan2(-g[1], -g[0])  # the field's descent direction at the robot
    for heading in (down + np.pi - 0.3, down - np.pi + 0.3):  # the short way: clockwise, then anticlockwise
        hist = History(8)
        hist.pose = np.array([[1.0, 0.8, heading]])
        blind = _planner(flat_scene, DeadbandPredictor())  # the default: the terminal cost sees the position
        aware = _planner(flat_scene, DeadbandPredictor(), config=PlannerConfig(cost=CostConfig(heading=1.0)))
        picked[heading] = blind.act(hist, prev)[0, 1], aware.act(hist, prev)[0, 1]
        change = np.square(blind.last_candidates[0, :, 0] - prev[0]).sum(-1)
        c = blind.last_costs[0] - CostConfig().smoothness * change
        np.testing.assert_allclose(c, c[0], atol=1e-9)  # position-blind: one cost whichever way they turn
        assert blind.last_costs[0].argmin() == change.argmin()  # so the smallest change of command decides
    (_, aware_cw), (_, aware_ccw) = picked.values()
    assert aware_cw == pytest.approx(-dw, abs=1e-5) and aware_ccw == pytest.approx(dw, abs=1e-5)


def test_planner_prefers_the_slower_candidate_when_slip_is_predicted(flat_scene):
    hist = History(8)
    hist.pose = np.array([[1.0, 0.8, 0.0]])
    prev = np.array([[0.6, 0.0]], np.float32)
    fast = _planner(flat_scene, KinematicPredictor()).act(hist, prev)
    slow = _planner(flat_scene, SlipPredictor()).act(hist, prev)
    assert fast[0, 0] > 0.65  # perfect tracking: accelerate towards the goal
    assert 0.0 < slow[0, 0] <= 0.6  # predicted slip: keep to a speed that tracks


class _ScriptedSpeed(KinematicPredictor):
    """A kinematic predictor whose decoded ``s_eff`` is ``scale(cycle)`` times a base grid (the physics condition
    of a constructed episode)."""

    def __init__(self, base, scales):
        super().__init__()
        self.base, self.scales, self.calls = base, list(scales), 0

    def speed_grid(self, state, grid, footprint_radius, inputs=None):
        self.calls += 1
        return (self.scales[self.calls - 1] * self.base)[None]


class _CountingNeuralField:
    """Records what the planner asks of a neural field (``solve`` per robot) and follows every speed, as a neural
    field that fine-tunes at every update does."""

    kind, sources = "neural", np.zeros((1, 2))

    def __init__(self, grid_field):
        self.inner, self.solves = grid_field, []
        self.goals, self.blockeds, self.speeds = grid_field.goals, grid_field.blockeds, list(grid_field.speeds)

    def query_subset(self, idx, points, grad=True):
        return self.inner.query_subset(idx, points, grad)

    def set_speed_subset(self, idx, speeds, steps, seed=0, solve=None):
        self.solves.append(list(solve))
        for i, sp in zip(idx, speeds):
            self.speeds[i] = np.asarray(sp, np.float32)
        return [{"steps": steps, "solved": bool(do)} for do in solve]


@pytest.mark.parametrize("threshold, solves, last_solved", [
    (0.0, [1, 2, 3, 4], 1.2), (0.05, [1, 1, 2, 3], 1.2), (0.5, [1, 1, 1, 1], 1.0)])
@pytest.mark.parametrize("kind", ["grid", "neural"])
def test_fields_are_solved_again_only_when_the_decoded_speed_moved(flat_scene, threshold, solves, last_solved, kind):
    """Decoded speeds x1, x1.02, x1.06, x1.2 over four updates: ``resolve_change`` 0.05 skips the second solve (2%
    from the solved x1) and takes the third (6%) and the fourth (13% from x1.06); 0 solves at every update, as
    before the option existed. A grid field keeps the speed it was last solved under; a neural field follows every
    decoded speed (its fine-tuning runs at every update); the speed-limit penalty uses what the field describes."""
    from pcntf_warp.eikonal import footprint_blocked
    from pcntf_warp.fields import GeoSpeed

    g = flat_scene.grid
    s = GeoSpeed.for_robot(flat_scene.robot).grid(g).astype(np.float32)
    field = GridTimeToGo(g, footprint_blocked(g, flat_scene.robot.footprint_radius), np.array([[5.5, 0.8]]), s)
    if kind == "neural":
        field = _CountingNeuralField(field)
    scales = (1.0, 1.02, 1.06, 1.2)
    planner = Planner("test", g, flat_scene.robot, field, _ScriptedSpeed(s, scales), [s.copy()], condition=True,
                      config=PlannerConfig(condition_every=2, resolve_change=threshold))
    hist = History(8)
    hist.pose = np.array([[1.0, 0.8, 0.0]])
    prev = np.zeros((1, 2), np.float32)
    seen = []
    for _ in range(8):
        planner.act(hist, prev)
        seen.append(int(planner.resolves[0]))
    assert seen[::2] == solves and seen[1::2] == solves  # updates on cycles 0, 2, 4, 6 only
    assert planner.predictor.calls == 4  # the condition is decoded at every update, solved or not
    described = (last_solved if kind == "grid" else scales[-1]) * s
    np.testing.assert_array_equal(planner.speed_grids[0], np.maximum(described, 1e-3) * g.free)
    np.testing.assert_array_equal(field.speeds[0], planner.speed_grids[0])
    if kind == "neural":
        assert field.solves == [[True]] + [[b > a] for a, b in zip(solves, solves[1:])]


def _random_grid(rng, shape=(14, 17), resolution=0.05):
    from pcntf_warp._src.scenes.grid import FREE, OBSTACLE, SceneGrid

    occ = np.where(rng.random(shape) < 0.15, OBSTACLE, FREE).astype(np.int8)
    z = np.zeros(shape, np.float32)
    return SceneGrid((0.3, -0.2), resolution, occ, rng.random(shape).astype(np.float32), z, z,
                     np.zeros(shape, np.int32))


def _slowest_nearby_by_hand(speed, grid, margin):
    """The definition of ground_margin_speed, cell by cell."""
    out = speed.copy()
    ny, nx = speed.shape
    for iy, ix in np.argwhere(grid.free):
        for jy, jx in np.argwhere(grid.free):
            near = np.hypot(jy - iy, jx - ix) * grid.resolution <= margin + 1e-9
            if near and grid.sdf[jy, jx] >= grid.sdf[iy, ix]:
                out[iy, ix] = min(out[iy, ix], speed[jy, jx])
    return out


@pytest.mark.parametrize("margin", [0.0, 0.04, 0.05, 0.12, 0.2])
def test_ground_margin_speed_is_the_slowest_speed_nearby_no_nearer_to_obstacles(margin, rng):
    """Every free cell takes the slowest speed of the free cells within ``margin`` (centre to centre) whose signed
    distance is at least its own; obstacle cells keep theirs; 0 (and any margin under a cell) changes nothing."""
    grid = _random_grid(rng)
    speed = np.where(grid.free, rng.uniform(0.05, 1.0, grid.shape), 0.0).astype(np.float32)
    out = ground_margin_speed(speed, grid, margin)
    np.testing.assert_array_equal(out, _slowest_nearby_by_hand(speed, grid, margin))
    np.testing.assert_array_equal(out[~grid.free], speed[~grid.free])
    if margin < grid.resolution:
        np.testing.assert_array_equal(out, speed)
    assert out.dtype == np.float32 and np.all(out <= speed)
    # torch, batched and differentiable: the same values, and each cell's minimum passes its gradient on whole
    s = torch.tensor(np.stack([speed, 2 * speed]), dtype=torch.float64, requires_grad=True)
    out_t = ground_margin_speed(s, grid, margin)
    np.testing.assert_allclose(out_t.detach().numpy(), np.stack([out, 2 * out]), rtol=1e-6)
    out_t.sum().backward()
    assert torch.all(s.grad >= 0) and float(s.grad.sum()) == pytest.approx(s.numel())


def test_ground_margin_leaves_a_clearance_speed_and_slows_the_edge_of_slower_ground(flat_scene):
    """The clearance speed ``s_geo`` rises with the distance to obstacles, so no cell no nearer to them is slower:
    the margin leaves it as it is (walls keep their own margin, the braking limit). A slow strip (a loaded robot on
    gravel) spreads over the free cells within the margin of it, and no further."""
    from pcntf_warp.fields import GeoSpeed

    g = flat_scene.grid
    s_geo = GeoSpeed.for_robot(flat_scene.robot).grid(g).astype(np.float32)
    np.testing.assert_array_equal(ground_margin_speed(s_geo, g, 0.25), s_geo)

    xs, ys = g.cell_centers()
    strip = (xs > 3.0) & (xs < 3.5)  # columns of slow ground
    speed = np.where(g.free, np.where(strip[None, :], 0.05, 1.0), 0.0).astype(np.float32)
    out = ground_margin_speed(speed, g, 0.15)
    gap = np.min(np.abs(xs[:, None] - xs[strip][None, :]), 1)  # [nx] distance to the nearest strip column [m]
    # a row whose nearest obstacle across the strip is the straight outer wall: its cells there share one signed
    # distance, so none is ruled out as a source (nearer the pillar, the cells nearer it would be)
    row = np.argmin(np.abs(ys - 1.0))
    cols = g.free[row] & (g.sdf[row] > 0.5)
    assert ((gap[cols] > 0) & (gap[cols] <= 0.15)).sum() >= 4 and (gap[cols] > 0.15).sum() >= 4
    np.testing.assert_array_equal(out[row, cols], np.where(gap[cols] <= 0.15 + 1e-6, 0.05, 1.0).astype(np.float32))


def test_the_physics_speeds_are_planned_with_the_ground_margin(flat_scene):
    """The decoded ``s_eff`` (a scripted decoder) and the oracle's true envelope pass through
    ``ground_margin_speed`` with ``PlannerConfig.ground_margin``; ``NavConfig`` and ``pcntf eval nav
    --ground-margin`` pass it on, checked like the planner's other distances."""
    from pcntf_warp._src.planning.evaluate import NavConfig, NavModels, plan_episodes, run_episodes
    from pcntf_warp._src.planning.methods import METHODS
    from pcntf_warp.eikonal import footprint_blocked
    from pcntf_warp.fields import GeoSpeed

    g = flat_scene.grid
    base = np.where(g.free, 1.0, 0.0).astype(np.float32)
    xs, _ = g.cell_centers()
    base[:, (xs > 3.0) & (xs < 3.5)] *= 0.1
    s = GeoSpeed.for_robot(flat_scene.robot).grid(g).astype(np.float32)
    field = GridTimeToGo(g, footprint_blocked(g, flat_scene.robot.footprint_radius), np.array([[5.5, 0.8]]), s)
    planner = Planner("test", g, flat_scene.robot, field, _ScriptedSpeed(base, [1.0]), [s.copy()], condition=True,
                      config=PlannerConfig(ground_margin=0.15))
    hist = History(8)
    hist.pose = np.array([[1.0, 0.8, 0.0]])
    planner.act(hist, np.zeros((1, 2), np.float32))
    np.testing.assert_array_equal(planner.speed_grids[0], ground_margin_speed(np.maximum(base, 1e-3) * g.free, g, 0.15))
    assert not np.array_equal(planner.speed_grids[0], np.maximum(base, 1e-3) * g.free)

    cfg = NavConfig(episodes=1, methods=("oracle",), scenes=1, quick=True, ground_margin=0.15)
    assert cfg.planner_config().ground_margin == 0.15
    eps = plan_episodes([flat_scene], 1, cfg)
    res = run_episodes(METHODS["oracle"], flat_scene, eps, NavModels(), cfg, seed=0, max_cycles=1)
    true = eps[0].regime.speed_grid(g, flat_scene.robot)
    np.testing.assert_array_equal(res["planner"].speed_grids[0], ground_margin_speed(true, g, 0.15))
    for bad in (-0.1, float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ArgumentError, match="ground_margin must be a finite distance >= 0"):
            NavConfig(ground_margin=bad)
    with pytest.raises(ArgumentError, match=r"PlannerConfig.ground_margin must be a finite distance >= 0 \[m\], got"):
        PlannerConfig(ground_margin=-1.0)


def test_truespeed_method_is_pcntf_grid_on_the_oracles_speed(flat_scene):
    """``pcntf-truespeed``, the decoder's ceiling: ELWM's rollouts and consequence heads as ``pcntf-grid`` has them,
    on the grid field of the oracle's speed (the true ``s*`` with the ground margin), which it never re-decodes."""
    from pathlib import Path

    from pcntf_warp._src.planning.evaluate import NavConfig, load_world_models, plan_episodes, run_episodes
    from pcntf_warp._src.planning.methods import METHODS
    from pcntf_warp._src.planning.predictors import WorldModelPredictor
    from pcntf_warp._src.planning.timefield import GridTimeToGo

    root = Path(__file__).resolve().parents[1] / "checkpoints"
    models = load_world_models({"elwm"}, root / "elwm.pt", None, root)
    cfg = NavConfig(episodes=2, methods=("pcntf-truespeed", "oracle"), scenes=1, quick=True)
    eps = plan_episodes([flat_scene], 2, cfg)
    runs = {n: run_episodes(METHODS[n], flat_scene, eps, models, cfg, seed=0, max_cycles=2)["planner"]
            for n in ("pcntf-truespeed", "oracle", "pcntf-grid")}
    truth = runs["oracle"].speed_grids
    for i in range(2):
        np.testing.assert_array_equal(runs["pcntf-truespeed"].speed_grids[i], truth[i])
        assert not np.array_equal(runs["pcntf-grid"].speed_grids[i], truth[i])  # decoded, not the truth
    planner = runs["pcntf-truespeed"]
    assert isinstance(planner.predictor, WorldModelPredictor) and isinstance(planner.field, GridTimeToGo)
    assert not planner.condition and planner.config.cost.heading == 0.0


def test_speed_change_is_the_mean_relative_change_over_the_free_cells():
    old = np.array([[0.0, 1.0], [2.0, 4.0]])
    assert speed_change(np.array([[9.0, 1.1], [2.0, 3.0]]), old) == pytest.approx((0.1 + 0.0 + 0.25) / 3)
    assert speed_change(old, np.zeros_like(old)) == 0.0  # no free cell to compare on


@pytest.mark.parametrize("bad, message", [
    (dict(resolve_change=-0.1), "resolve_change must be a finite relative change >= 0, got -0.1"),
    (dict(resolve_change=float("nan")), "resolve_change must be a finite"),
    (dict(condition_every=0), "condition_every must be >= 1 cycle, got 0"),
    (dict(heading=-1.0), "CostConfig.heading must be a finite weight >= 0, got -1.0"),
    (dict(smoothness=float("inf")), "CostConfig.smoothness must be a finite weight >= 0, got inf"),
    (dict(margin=float("nan")), "CostConfig.margin must be a finite weight >= 0, got nan"),
    (dict(skip_stopped="yes"), "skip_stopped must be True or False, got 'yes'"),
])
def test_planner_config_refuses_bad_condition_settings(bad, message):
    from pcntf_warp._src.planning.evaluate import NavConfig
    from pcntf_warp.planning import CostConfig

    if "skip_stopped" in bad:  # a NavConfig's switch
        with pytest.raises(ArgumentError, match=message):
            NavConfig(**bad)
        return
    with pytest.raises(ArgumentError, match=message):
        CostConfig(**bad) if message.startswith("CostConfig") else PlannerConfig(**bad)
    if "resolve_change" in bad:  # the benchmark's configuration passes it on, checked the same way
        with pytest.raises(ArgumentError, match=message):
            NavConfig(resolve_change=bad["resolve_change"])


def test_simulator_predictor_is_the_environment(flat_scene):
    """The oracle's prediction of a candidate equals what the environment then executes, step for step."""
    regime = Regime(payload_mass=30.0, actuation_delay=0.1, friction_scale=0.4)
    params = regime.params(flat_scene.robot)[None]
    env = NavVectorEnv([flat_scene], EnvConfig(render=False, history=3, terminate_on_collision=False))
    obs = env.reset([[1.0, 1.0, 0.3]], params, goals=[[5.0, 1.0]])
    hist = History(8)
    hist.push(obs, env)
    for _ in range(3):
        obs, *_ = env.step(np.array([[0.4, 0.2]], np.float32))
        hist.push(obs, env)
    cmds = candidate_commands(hist.pose, np.zeros(1), env.past[:, -1], CommandLimits.for_robot(flat_scene.robot))
    pred = SimulatorPredictor([flat_scene], params, np.zeros(1, np.int64), 3).predict(hist, cmds)
    for k in range(cmds.shape[2]):
        env.step(cmds[:, 5, k])
        np.testing.assert_array_equal(env.state[0, :3], pred.poses[0, 5, k + 1].astype(np.float32))


def test_unicycle_drives_a_circle():
    poses = unicycle(np.zeros((1, 3)), np.tile([[1.0, 1.0]], (1, 63, 1)), 0.1)
    assert np.hypot(*poses[0, -1, :2]) < 0.1  # 2 pi of turning brings it back near the start
    np.testing.assert_allclose(np.hypot(poses[0, :, 0], poses[0, :, 1] - 1.0), 1.0, atol=2e-3)


def test_metric_definitions_on_hand_made_episodes():
    success = np.array([True, True, False, True])
    time_s = np.array([10.0, 4.0, 30.0, 8.0])
    length = np.array([5.0, 3.0, 2.0, 6.0])
    t_star = np.array([5.0, 5.0, 5.0, 8.0])
    geodesic = np.array([5.0, 4.0, 5.0, 3.0])
    s = episode_scores(success, time_s, length, t_star, geodesic)
    np.testing.assert_allclose(s["spl"], [1.0, 1.0, 0.0, 0.5])  # l*/max(l, l*), 0 on failure
    np.testing.assert_allclose(s["time_spl"], [0.5, 1.0, 0.0, 1.0])  # t*/max(t, t*)
    np.testing.assert_allclose(wilson_interval(0, 10), [0.0, 0.2775], atol=1e-4)
    np.testing.assert_allclose(wilson_interval(5, 10), [0.2366, 0.7634], atol=1e-4)
    np.testing.assert_allclose(wilson_interval(10, 10), [0.7225, 1.0], atol=1e-4)


def test_regimes_are_labelled_by_their_values_overrides_included():
    from pcntf_warp._src.data.generate import DatasetConfig
    from pcntf_warp._src.planning.evaluate import REGIME_MIX, draw_regimes, regime_split

    ds = DatasetConfig()
    for split, _ in REGIME_MIX:  # every regime of a split's pool carries the split's name
        configs, surfaces = ds.regime_pools("train" if split == "in_range" else split)
        assert {regime_split(Regime.from_vector(ds.regime(c, s)), ds) for c in configs for s in surfaces} == {split}
    drawn = draw_regimes(200, np.random.default_rng(3))
    assert {s for _, s in drawn} == {name for name, _ in REGIME_MIX}
    # --payload 60 puts every episode outside the training payloads (0-32 kg), whatever was drawn
    heavy = draw_regimes(200, np.random.default_rng(3), payload=60.0)
    assert all("payload" in s.split("_", 1)[1].split("+") for _, s in heavy)
    assert any(s == "extrap_actuation+payload" for _, s in heavy)
    # --friction-scale 1.0 brings the low-friction grounds back in range; the rolling-scale ones stay outside
    for (r0, s0), (r1, s1) in zip(drawn, draw_regimes(200, np.random.default_rng(3), friction_scale=1.0)):
        assert r1 == replace(r0, friction_scale=1.0)
        if s0 == "extrap_ground":
            assert s1 == ("extrap_ground" if r0.rolling_scale > 1.8 else "in_range")
        else:
            assert s1 == s0
    assert regime_split(Regime(payload_mass=20.0, actuation_delay=0.05, motor_time_constant=0.12,
                               friction_scale=0.9, rolling_scale=1.1), ds) == "in_range"  # between table values
    assert regime_split(Regime(payload_mass=33.0, actuation_delay=0.25, friction_scale=0.3), ds) == \
        "extrap_actuation+payload+ground"


def test_cost_counts_only_the_candidates_own_delay():
    from pcntf_warp.planning import CostConfig, candidate_costs

    cands = np.zeros((1, 3, 8, 2), np.float32)
    cands[0, 0, :, 0] = 0.0  # stands still
    cands[0, 1, :, 0] = 0.5
    cands[0, 2, :, 0] = 0.5
    z = np.zeros((1, 3))
    pred = Prediction(np.zeros((1, 3, 9, 3)), np.zeros((1, 3, 9)), np.array([[0.0, 0.3, 0.5]]), z, z, z)
    c = candidate_costs(pred, np.array([[4.0, 3.8, 3.8]]), np.ones((1, 3, 9)), cands, np.zeros((1, 2)),
                        np.zeros((1, 3), bool), CostConfig(smoothness=0.0))
    # the shared lag (the median of the moving ones, 0.4 s) is not charged; the extra 0.1 s of the last one is
    np.testing.assert_allclose(c[0], [4.0, 3.8, 3.9], atol=1e-9)


@pytest.mark.parametrize("methods", ["antf-grid,oracle"])
def test_eval_nav_quick_runs_paired_episodes(tmp_path, capsys, flat_scene_path, methods):
    from pcntf_warp.cli import main

    code = main(["eval", "nav", "--scene", str(flat_scene_path), "--quick", "--methods", methods, "--out",
                 str(tmp_path / "nav"), "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 4
    assert out["config"]["field_train_steps"] is None  # --quick: the quick preset
    for name in methods.split(","):
        m = out["methods"][name]
        for key in ("success_rate", "spl", "time_spl", "collision_rate", "eikonal_residual", "latency_ms_median",
                    "latency_ms_p95", "latency_ms_max", "success_ci"):
            assert key in m
        assert m["resolves_mean"] == 0 and m["latency_resolves"] == 0  # neither method plans on a decoded speed
        assert 0.0 <= m["success_rate"] <= 1.0 and m["success_ci"][0] <= m["success_rate"] <= m["success_ci"][1]
        assert m["time_spl"] <= m["success_rate"] + 1e-9
    assert out["methods"]["oracle"]["success_rate"] >= 0.75  # a perfect model on a small room
    assert (tmp_path / "nav" / "trajectories.png").stat().st_size > 10_000
    full = json.loads((tmp_path / "nav" / "nav.json").read_text())
    assert [r["episode"] for r in full["per_episode"]["oracle"]] == [r["episode"] for r in
                                                                      full["per_episode"]["antf-grid"]]


def test_a_field_conditioned_without_gradient_steps_is_refused(flat_scene):
    """Without a landmark re-solve, a neural field is conditioned by fine-tuning alone: with no gradient steps it
    would silently plan on the clearance speed; a Fourier field has no landmarks to re-solve."""
    from pcntf_warp._src.planning.timefield import NeuralTimeToGo
    from pcntf_warp.eikonal import footprint_blocked
    from pcntf_warp.fields import FieldConfig, GeoSpeed, TimeField, scene_box

    g = flat_scene.grid
    s = GeoSpeed.for_robot(flat_scene.robot).grid(g).astype(np.float32)
    model = TimeField(FieldConfig.quick("fourier"), *scene_box(g))
    field = NeuralTimeToGo(model, g, footprint_blocked(g, flat_scene.robot.footprint_radius), np.array([[5.5, 0.8]]), s)
    with pytest.raises(ArgumentError, match="condition_steps must be >= 1, got 0"):
        Planner("pcntf", g, flat_scene.robot, field, KinematicPredictor(), [s], condition=True,
                config=PlannerConfig(condition_steps=0))
    Planner("pcntf", g, flat_scene.robot, field, KinematicPredictor(), [s], condition=True)
    with pytest.raises(ArgumentError, match="resolve_landmarks needs a landmark field, got the 'fourier'"):
        NeuralTimeToGo(model, g, field.blockeds[0], np.array([[5.5, 0.8]]), s, resolve_landmarks=True)


def test_field_cache_names_carry_the_landmark_count(flat_scene):
    """A cached field is found only by the configuration it was trained with; 32 bilinear landmarks (the defaults)
    keep the names of the caches from before the count and the interpolation could change."""
    from pcntf_warp._src.planning.evaluate import NavConfig, field_cache_name

    names = {k: field_cache_name(flat_scene, NavConfig(field_steps=300, field_landmarks=k)) for k in (32, 64)}
    assert names[32].endswith("_landmarks_s300.pt") and names[64].endswith("_landmarks64_s300.pt")
    cubic = field_cache_name(flat_scene, NavConfig(field_interp="bicubic"))
    assert cubic.endswith("_landmarks-bicubic_s300.pt") and cubic[:16] == names[32][:16]
    assert NavConfig(field_landmarks=64).field_config().landmarks == 64
    assert NavConfig(field_interp="bicubic").field_config().landmark_interp == "bicubic"
    assert NavConfig().field_config().landmark_interp == "bilinear"
    assert field_cache_name(flat_scene, NavConfig(quick=True)).endswith("_landmarks_quick.pt")
    with pytest.raises(ArgumentError, match="field_interp must be one of bicubic, bilinear, got 'cubic'"):
        NavConfig(field_interp="cubic")
    with pytest.raises(ArgumentError, match="field_landmarks"):
        NavConfig(field_landmarks=0)
    with pytest.raises(ArgumentError, match="field_steps=50 with quick"):
        NavConfig(quick=True, field_steps=50)
    assert NavConfig().field_train_steps == 300 and NavConfig(quick=True).field_train_steps is None
    assert field_cache_name(flat_scene, NavConfig()) == names[32]  # the default is the shipped 300-step field
    assert field_cache_name(flat_scene, NavConfig(field_conditions=7)).endswith("_landmarks_s300_c7.pt")
    for name in ("field_conditions", "condition_steps"):
        with pytest.raises(ArgumentError, match=name):
            NavConfig(**{name: -1})
    with pytest.raises(ArgumentError, match="field_conditions must be an integer"):
        NavConfig(field_conditions=None)
    with pytest.raises(ArgumentError, match="pcntf-noresolve"):
        NavConfig(methods=("antf", "pcntf-noresolve"), condition_steps=0)
    NavConfig(methods=("antf", "pcntf"), condition_steps=0)
    assert NavConfig(condition_steps=0).planner_config().condition_steps == 0
    assert NavConfig().planner_config().condition_steps == 8


def test_the_oracle_ranks_with_the_terminal_heading_and_the_others_by_position(flat_scene):
    """Each method's own weight of the terminal turn (``MethodSpec.heading``): 1 for the oracle, whose predicted
    heading is the one the robot will have, 0 for the rest; ``NavConfig.heading`` sets one weight for all, and
    the planner an episode batch runs with is the one its method's configuration says."""
    from pcntf_warp._src.planning.evaluate import NavConfig, NavModels, plan_episodes, run_episodes
    from pcntf_warp._src.planning.methods import METHODS

    assert {n: NavConfig().planner_config(METHODS[n]).cost.heading for n in ("oracle", "pcntf", "antf", "mpc")} == {
        "oracle": 1.0, "pcntf": 0.0, "antf": 0.0, "mpc": 0.0}
    assert NavConfig().planner_config().cost.heading == 0.0
    assert NavConfig(heading=0.5).planner_config(METHODS["oracle"]).cost.heading == 0.5
    assert NavConfig(heading=0.0).planner_config(METHODS["oracle"]).cost.heading == 0.0
    assert NavConfig(heading=2).planner_config(METHODS["antf-grid"]).cost.heading == 2.0
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ArgumentError, match="heading must be a finite weight"):
            NavConfig(heading=bad)
    cfg = NavConfig(episodes=1, methods=("oracle", "antf-grid"), scenes=1, quick=True)
    eps = plan_episodes([flat_scene], 1, cfg)
    for name, weight in (("oracle", 1.0), ("antf-grid", 0.0)):
        res = run_episodes(METHODS[name], flat_scene, eps, NavModels(), cfg, seed=0, max_cycles=2)
        assert res["planner"].config.cost.heading == weight


def test_field_conditions_are_seeded_regime_envelopes_apart_from_the_episodes(flat_scene):
    """The regimes a scene's field trains under come from their own seed: the same every time, for any episode seed,
    each the simulator's envelope of its regime for the scene's robot."""
    from pcntf_warp._src.fields.model import EffSpeed
    from pcntf_warp._src.planning.evaluate import field_conditions

    a, b = field_conditions(flat_scene, 5), field_conditions(flat_scene, 5)
    assert a == b and len(a) == 5 and all(isinstance(c, EffSpeed) for c in a)
    assert len({(c.robot["payload_mass"], c.friction_scale, c.rolling_scale) for c in a}) > 1
    assert field_conditions(flat_scene, 3) == a[:3]
    assert all(c.max_speed == flat_scene.robot.max_speed for c in a)


def test_a_field_trained_under_conditions_is_cached_apart_with_them(tmp_path, flat_scene):
    from pcntf_warp._src.fields.checkpoint import load_field, save_field
    from pcntf_warp._src.fields.model import GeoSpeed
    from pcntf_warp._src.planning.evaluate import NavConfig, field_cache_name, field_conditions, scene_field
    from pcntf_warp.errors import CheckpointError

    cfg = NavConfig(quick=True, field_conditions=2)
    model = scene_field(flat_scene, tmp_path, cfg, log=lambda *a: None)
    path = tmp_path / "fields" / field_cache_name(flat_scene, cfg)
    assert path.name.endswith("_quick_c2.pt")
    loaded, payload = load_field(path, grid=flat_scene.grid)
    assert payload["meta"]["conditions"] == [c.to_dict() for c in field_conditions(flat_scene, 2)]
    assert torch.equal(loaded.landmark_times, model.landmark_times)
    # a cached field is checked against the regimes its name stands for
    save_field(path, loaded, speed=GeoSpeed.for_robot(flat_scene.robot), grid=flat_scene.grid,
               meta={"conditions": payload["meta"]["conditions"][:1]})
    with pytest.raises(CheckpointError, match="other regimes"):
        scene_field(flat_scene, tmp_path, cfg, log=lambda *a: None)


def test_a_cached_field_of_another_training_preset_is_refused_and_an_unrecorded_one_is_kept(tmp_path, flat_scene):
    from dataclasses import replace

    from pcntf_warp._src.fields.checkpoint import load_field, save_field
    from pcntf_warp._src.fields.model import GeoSpeed
    from pcntf_warp._src.fields.train import FieldTrainConfig
    from pcntf_warp._src.planning.evaluate import (
        NavConfig,
        field_cache_name,
        scene_field,
        stale_training,
        training_record,
    )
    from pcntf_warp.errors import CheckpointError

    cfg = NavConfig(quick=True)
    scene_field(flat_scene, tmp_path, cfg, log=lambda *a: None)
    path = tmp_path / "fields" / field_cache_name(flat_scene, cfg)
    model, payload = load_field(path, grid=flat_scene.grid)
    assert payload["meta"]["train"] == training_record(FieldTrainConfig.quick())
    speed = GeoSpeed.for_robot(flat_scene.robot)
    other = training_record(replace(FieldTrainConfig.quick(), pinn_weight=1.0))
    save_field(path, model, speed=speed, grid=flat_scene.grid, meta={**payload["meta"], "train": other})
    with pytest.raises(CheckpointError, match=r"another preset.*pinn_weight=1\.0 \(this run: 0\.1\)"):
        scene_field(flat_scene, tmp_path, cfg, log=lambda *a: None)
    newer = {**training_record(FieldTrainConfig.quick())}
    newer.pop("exclude_cells")  # a field the preset gained after the cache was written is not compared
    save_field(path, model, speed=speed, grid=flat_scene.grid, meta={**payload["meta"], "train": newer})
    logged = []
    scene_field(flat_scene, tmp_path, cfg, log=logged.append)
    legacy = {k: v for k, v in payload["meta"].items() if k != "train"}  # a cache written before the preset was
    save_field(path, model, speed=speed, grid=flat_scene.grid, meta=legacy)
    reused = scene_field(flat_scene, tmp_path, cfg, log=logged.append)
    assert logged == []  # taken as it is, not retrained
    assert all(torch.equal(a, b) for a, b in zip(reused.state_dict().values(), model.state_dict().values()))
    # a record from before data_loss existed was trained with the squared loss: kept under it, refused under l1
    before = {k: v for k, v in training_record(FieldTrainConfig.quick()).items() if k != "data_loss"}
    assert stale_training(before, FieldTrainConfig.quick()) == []
    assert stale_training(before, replace(FieldTrainConfig.quick(), data_loss="l1")) == [
        "data_loss='mse' (this run: 'l1')"]


def test_a_cached_field_of_another_configuration_is_refused(tmp_path, flat_scene):
    from pcntf_warp._src.fields.checkpoint import save_field
    from pcntf_warp._src.fields.model import FieldConfig, GeoSpeed, TimeField, scene_box
    from pcntf_warp._src.planning.evaluate import NavConfig, field_cache_name, scene_field
    from pcntf_warp.errors import CheckpointError

    cfg = NavConfig(field_steps=300)
    path = tmp_path / "fields" / field_cache_name(flat_scene, cfg)
    model = TimeField(FieldConfig.quick(), *scene_box(flat_scene.grid), landmark_grid=flat_scene.grid.shape)
    save_field(path, model, speed=GeoSpeed.for_robot(flat_scene.robot), grid=flat_scene.grid)
    with pytest.raises(CheckpointError, match=path.name):
        scene_field(flat_scene, tmp_path, cfg, log=lambda *a: None)


def test_eval_nav_results_do_not_depend_on_the_workers(flat_scene, tmp_path):
    """Two scenes' batches in two worker processes give the serial run's episodes, row for row, on the neural field
    (torch), the grid field and the simulator."""
    from pcntf_warp._src.planning.evaluate import NavConfig, NavModels, evaluate_nav, scene_field

    cfg = NavConfig(episodes=4, methods=("antf", "antf-grid", "oracle"), scenes=2, quick=True, latency_cycles=3)
    field = scene_field(flat_scene, tmp_path, cfg, log=lambda msg: None)
    scenes = [flat_scene, flat_scene]
    runs = [evaluate_nav(["a.usda", "b.usda"], scenes, cfg, NavModels(fields={0: field, 1: field}),
                         log=lambda msg: None, workers=w) for w in (None, 2)]
    serial, sharded = (r["per_episode"] for r in runs)
    assert [r["episode"] for r in serial["oracle"]] == [0, 1, 2, 3]  # scene 0: episodes 0 and 1, scene 1: 2 and 3
    assert serial == sharded
    assert runs[0]["methods"]["oracle"]["success_rate"] == runs[1]["methods"]["oracle"]["success_rate"]


@pytest.mark.parametrize("masks, points, error, message", [
    (np.zeros((2, 3, 3), bool), np.zeros((2, 4, 2)), ArgumentError, r"masks of shape \(3, 3\) are not on this"),
    ("grid", np.zeros((3, 4, 2)), ValueError, "2 masks for points of 3 robots"),
])
def test_cells_hit_names_masks_that_do_not_fit(flat_scene, masks, points, error, message):
    from pcntf_warp._src.planning.projection import cells_hit

    grid = flat_scene.grid
    masks = np.zeros((2, *grid.shape), bool) if isinstance(masks, str) else masks
    with pytest.raises(error, match=message):
        cells_hit(masks, grid, points)
