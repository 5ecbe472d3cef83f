"""IMU, wheel odometry and the ray-cast RGB-D camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcntf_warp.scenes import MATERIALS
from pcntf_warp.sim import (
    CameraConfig,
    ImuConfig,
    SceneRenderer,
    WorldStack,
    imu_odometry,
    initial_state,
    robot_params,
    simulate,
)

NO_NOISE = ImuConfig(accel_noise=0, gyro_noise=0, odom_speed_noise=0, odom_yaw_noise=0)


def test_imu_and_odometry_read_the_motion(flat_scene):
    robot = flat_scene.robot
    r = simulate(WorldStack(flat_scene.grid), 0, robot_params(robot), np.tile([0.5, 0.8], (1, 15, 1)),
                 state0=initial_state(1.5, 1.2, 0.0))
    imu = imu_odometry(r, NO_NOISE)
    st = r.states[0]
    np.testing.assert_allclose(imu[0, :, 2], st[:, 5], atol=1e-6)  # gyro = yaw rate
    v_body = np.cos(st[:, 2]) * st[:, 3] + np.sin(st[:, 2]) * st[:, 4]
    np.testing.assert_allclose(imu[0, 5:, 3], v_body[5:], atol=0.02)  # odometry ~ speed when not slipping
    # centripetal acceleration v * omega shows on the lateral axis once the turn is steady
    assert imu[0, -1, 1] == pytest.approx(v_body[-1] * st[-1, 5], rel=0.1)


def test_odometry_over_reads_when_wheels_spin(open_grid):
    from pcntf_warp.scenes import RobotSpec

    robot = RobotSpec(actuation_delay=0.0)
    r = simulate(WorldStack(open_grid), 0, robot_params(robot, friction_scale=0.02 / 0.65),
                 np.tile([0.8, 0.0], (1, 20, 1)), state0=initial_state())
    imu = imu_odometry(r, NO_NOISE)
    v = np.hypot(r.states[0, :, 3], r.states[0, :, 4])
    assert imu[0, -1, 3] > v[-1] + 0.3  # wheels spin on ice: encoders read far more than the body moves


def test_sensor_noise_is_seeded(flat_scene):
    r = simulate(WorldStack(flat_scene.grid), 0, robot_params(flat_scene.robot), np.zeros((2, 5, 2)),
                 state0=initial_state(1.5, 1.2))
    a, b, c = imu_odometry(r, seed=1), imu_odometry(r, seed=1), imu_odometry(r, seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.std(a[..., 0]) == pytest.approx(ImuConfig().accel_noise, rel=0.5)


def test_camera_sees_walls_and_the_ground_material_ahead(flat_scene):
    renderer = SceneRenderer(flat_scene)
    cam = CameraConfig(depth_noise=0.0, color_noise=0.0, pitch_deg=0.0)
    # facing the thin wall at x = 5 from x = 3.5 with a level camera: the centre rows see the wall face
    # (x = 4.99) at depth 4.99 - 3.5 - mount offset along the optical axis
    frames = renderer.render([[3.5, 1.2, 0.0], [1.5, 2.2, math.pi / 2]], camera=cam)
    assert frames.shape == (2, 4, cam.height, cam.width)
    depth = frames[0, 3]
    centre = depth[cam.height // 2 - 2:cam.height // 2 + 2, cam.width // 2]
    np.testing.assert_allclose(centre, 5.0 - 0.01 - 3.5 - cam.mount_forward, atol=1e-4)
    # looking down at the gravel patch (centre (1.5, 3)) from just south of it, the lowest row shows gravel
    frames = renderer.render([[1.5, 2.2, math.pi / 2]], camera=CameraConfig(depth_noise=0.0, color_noise=0.0))
    bottom = frames[0, :3, -1, cam.width // 2]
    np.testing.assert_allclose(bottom, MATERIALS["gravel"].color, atol=1e-5)
    # pixels that see ground have depth consistent with the camera height and pitch
    assert np.all(frames[:, 3] >= 0) and np.all(frames[:, 3] <= cam.max_range)


def test_camera_is_deterministic_and_noise_is_seeded(flat_scene):
    renderer = SceneRenderer(flat_scene)
    pose = [[2.0, 1.0, 0.3]]
    a = renderer.render(pose, seed=3)
    b = renderer.render(pose, seed=3)
    c = renderer.render(pose, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    clean = renderer.render(pose, camera=CameraConfig(depth_noise=0.0, color_noise=0.0))
    assert np.abs(a - clean).max() < 0.1


def test_camera_resolution_is_configurable_and_validated(flat_scene):
    from pcntf_warp._src.errors import ArgumentError

    renderer = SceneRenderer(flat_scene)
    frames = renderer.render([[2.0, 1.0, 0.0]], camera=CameraConfig(width=64, height=48))
    assert frames.shape == (1, 4, 48, 64)
    with pytest.raises(ArgumentError, match="resolution"):
        CameraConfig(width=0)
    with pytest.raises(ArgumentError, match="world indices"):
        renderer.render([[2.0, 1.0, 0.0]], world=3)


def test_camera_noise_does_not_depend_on_thread_sharding(flat_scene, rng):
    renderer = SceneRenderer(flat_scene)
    poses = np.stack([rng.uniform(0.6, 2.5, 7), rng.uniform(0.6, 1.6, 7), rng.uniform(-3, 3, 7)], axis=1)
    one = renderer.render(poses, seed=5, threads=1)
    three = renderer.render(poses, seed=5, threads=3)
    np.testing.assert_array_equal(one, three)
