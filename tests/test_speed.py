"""The physics-conditioned speed ``s_eff`` is the planner's ground truth: braking from it towards the nearest
obstacle must stop clear in the simulator, for every payload, friction and rolling scale."""

from __future__ import annotations

import numpy as np
import pytest

from pcntf_warp._src.scenes.grid import FREE
from pcntf_warp._src.sim.speed import min_filter
from pcntf_warp.sim import WorldStack, effective_speed_grid, initial_state, robot_params, simulate

REGIMES = [  # (payload [kg], friction scale, rolling scale, actuation delay [s], motor time constant [s])
    (0.0, 1.0, 1.0, None, None), (16.0, 1.0, 1.0, None, None), (32.0, 1.0, 0.5, None, None),
    (50.0, 1.5, 0.5, None, None), (80.0, 1.0, 1.0, None, None), (0.0, 0.2, 1.0, None, None),
    (50.0, 0.3, 2.5, None, None), (20.0, 1.0, 1.0, 0.3, 0.5), (60.0, 0.5, 1.0, 0.25, 0.35),
]


def brake_towards_nearest_obstacle(scene, robot, friction_scale, rolling_scale, cells: int, seed: int):
    """Start at sampled free cells moving at ``s_eff`` straight at the nearest obstacle, command a stop; return
    the per-rollout contact flag, the distance travelled and the room there was."""
    grid = scene.grid
    speed = effective_speed_grid(grid, robot, friction_scale=friction_scale, rolling_scale=rolling_scale)
    room = grid.sdf - robot.footprint_radius
    floor = 0.05 * robot.max_speed
    candidates = np.argwhere((grid.occupancy == FREE) & (speed > 1.01 * floor) & (room > 0.02) & (room < 1.2))
    rng = np.random.default_rng(seed)
    idx = candidates[rng.choice(len(candidates), size=min(cells, len(candidates)), replace=False)]
    gy, gx = np.gradient(grid.sdf, grid.resolution)
    state0 = np.zeros((len(idx), 10), np.float32)
    past = np.zeros((len(idx), 4, 2), np.float32)
    for b, (iy, ix) in enumerate(idx):
        x, y = (np.array(grid.origin) + (np.array([ix, iy]) + 0.5) * grid.resolution)
        psi = np.arctan2(-gy[iy, ix], -gx[iy, ix])
        state0[b] = initial_state(x, y, psi, float(speed[iy, ix]), 0.0, robot)
        past[b, :, 0] = speed[iy, ix]
    r = simulate(WorldStack(grid), 0, robot_params(robot, friction_scale=friction_scale, rolling_scale=rolling_scale),
                 np.zeros((len(idx), 40, 2), np.float32), prev_command=past, state0=state0)
    travelled = np.hypot(*(r.substates[:, -1, :2] - r.substates[:, 0, :2]).T)
    return r.contact.max(axis=1) > 0, travelled, room[idx[:, 0], idx[:, 1]], r.substates[:, -1, 3:5]


@pytest.mark.parametrize("scene_name", ["rooms_0", "terrain_0"])
def test_braking_from_s_eff_stops_clear_of_the_nearest_obstacle(scene_name, request):
    from pcntf_warp.scenes import load_scene

    scene = load_scene(request.config.rootpath / "scenes" / f"{scene_name}.usda")
    for i, (payload, fs, rs, delay, tau) in enumerate(REGIMES):
        changes = {"payload_mass": payload}
        if delay is not None:
            changes.update(actuation_delay=delay, motor_time_constant=tau)
        robot = scene.robot.with_(**changes)
        hit, travelled, room, final_velocity = brake_towards_nearest_obstacle(scene, robot, fs, rs, 120, seed=i)
        regime = f"payload {payload}, friction x{fs}, rolling x{rs}, delay {delay}, tau {tau}"
        assert not hit.any(), f"{regime}: {hit.sum()} of {len(hit)} stops touched the obstacle"
        assert np.all(travelled <= room), regime
        assert np.abs(final_velocity).max() < 0.01, regime  # it did stop
        assert np.median(travelled / room) > 0.25, regime  # and s_eff is not uselessly conservative


def test_s_eff_takes_the_rollout_scales_and_payload(flat_scene):
    robot = flat_scene.robot
    base = effective_speed_grid(flat_scene.grid, robot)
    free = flat_scene.grid.occupancy == FREE
    slick = effective_speed_grid(flat_scene.grid, robot, friction_scale=0.3)
    rough = effective_speed_grid(flat_scene.grid, robot, rolling_scale=3.0)
    heavy = effective_speed_grid(flat_scene.grid, robot.with_(payload_mass=40.0))
    for other in (slick, rough, heavy):
        assert np.all(other[free] <= base[free] + 1e-6) and np.any(other[free] < base[free] - 0.05)
    assert np.all(base[~free] == 0)
    with pytest.raises(Exception, match="friction_scale must be finite"):
        effective_speed_grid(flat_scene.grid, robot, friction_scale=float("nan"))


@pytest.mark.parametrize("radius", [0, 1, 2, 3, 7])
def test_min_filter_matches_brute_force(radius):
    a = np.random.default_rng(radius).random((11, 16))
    want = np.array([[a[max(0, i - radius):i + radius + 1, max(0, j - radius):j + radius + 1].min()
                      for j in range(16)] for i in range(11)])
    np.testing.assert_array_equal(min_filter(a, radius), want)



def test_braking_friction_is_the_least_of_the_ground_within_reach(flat_scene):
    """A stop slides onto ground only: what lies off the ground (here a ring of unknown, frictionless cells around the
    room, as a scene's grid has beyond its border) changes neither the braking friction of a free cell nor ``s_eff``
    (it put 4-12% of the free cells of 9 of the 12 benchmark scenes at the floor speed); each free cell brakes with the
    least friction of the free cells within the reach, which takes in the gravel and the wet tile."""
    from dataclasses import replace

    from pcntf_warp._src.scenes.grid import UNKNOWN
    from pcntf_warp._src.sim.speed import braking_friction

    grid, robot = flat_scene.grid, flat_scene.robot.with_(payload_mass=40.0)
    ring = np.zeros(grid.shape, bool)
    ring[:2], ring[-2:], ring[:, :2], ring[:, -2:] = True, True, True, True
    assert not np.any(ring & (grid.occupancy == FREE))  # the room's outer walls lie inside the ring
    ringed = replace(grid, occupancy=np.where(ring, UNKNOWN, grid.occupancy).astype(grid.occupancy.dtype),
                     friction=np.where(ring, 0.0, grid.friction).astype(grid.friction.dtype))
    free = grid.occupancy == FREE
    mu, mu_ringed = braking_friction(grid, robot, 0.8), braking_friction(ringed, robot, 0.8)
    np.testing.assert_array_equal(mu_ringed[free], mu[free])
    np.testing.assert_array_equal(effective_speed_grid(ringed, robot)[free], effective_speed_grid(grid, robot)[free])
    assert mu[free].min() == pytest.approx(0.8 * grid.friction[free].min())  # the wet tile's, near it
    assert np.all(mu[free] <= 0.8 * grid.friction[free] + 1e-7)
    np.testing.assert_array_equal(mu_ringed[~free], np.maximum(ringed.friction[~free], 0.0) * 0.8)
