"""Robot sensors computed from rollout states: IMU, wheel odometry and a ray-cast RGB-D camera.

All noise is Gaussian, drawn from Warp's counter-based generator seeded per call, so outputs are reproducible.
"""

import warp as wp

from .layout import Grids, cell_of


@wp.kernel
def imu_odometry(
    substates: wp.array3d[float],
    substeps: int,
    h: float,
    wheel_radius: wp.array[float],
    wheel_base: wp.array[float],
    noise: wp.vec4,
    seed: int,
    out: wp.array3d[float],
):
    """IMU and odometry at control step ``k`` of rollout ``b`` (``tid = (b, k)``), from the rollout kernel's
    ``substates[B, T*S+1, 10]``.

    ``out[b, k] = (a_long [m/s^2], a_lat [m/s^2], yaw rate [rad/s], odometry v [m/s], odometry omega [rad/s])``:
    the specific force in the body frame over the substep ending at the step (zero at ``k = 0``), the gyro rate, and
    the wheel-encoder estimates ``r (w_l + w_r) / 2`` and ``r (w_r - w_l) / b``, which over-read when wheels slip.
    ``noise = (accel, gyro, odometry speed, odometry yaw rate)`` standard deviations.
    """
    b, k = wp.tid()
    j = k * substeps
    psi = substates[b, j, 2]
    ax = float(0.0)
    ay = float(0.0)
    if j > 0:
        ax = (substates[b, j, 3] - substates[b, j - 1, 3]) / h
        ay = (substates[b, j, 4] - substates[b, j - 1, 4]) / h
    c = wp.cos(psi)
    s = wp.sin(psi)
    r = wheel_radius[b]
    wl = substates[b, j, 6]
    wr = substates[b, j, 7]
    state = wp.rand_init(seed, b * out.shape[1] + k)
    out[b, k, 0] = c * ax + s * ay + noise[0] * wp.randn(state)
    out[b, k, 1] = -s * ax + c * ay + noise[0] * wp.randn(state)
    out[b, k, 2] = substates[b, j, 5] + noise[1] * wp.randn(state)
    out[b, k, 3] = 0.5 * r * (wl + wr) + noise[2] * wp.randn(state)
    out[b, k, 4] = r * (wr - wl) / wheel_base[b] + noise[3] * wp.randn(state)


@wp.struct
class Camera:
    """Pinhole camera rigidly mounted on the robot, looking forward and pitched down."""

    width: int
    height: int
    focal: float  # [px]
    mount_forward: float  # [m] ahead of the robot centre
    mount_height: float  # [m] above the ground
    pitch: float  # [rad], positive looks down
    max_range: float  # [m]; farther surfaces give depth 0 (no return)
    depth_noise: float  # standard deviation relative to depth [-]
    color_noise: float  # standard deviation of each colour channel [-]


@wp.kernel
def render_rgbd(
    camera: Camera,
    poses: wp.array[wp.vec3],
    world: wp.array[int],
    meshes: wp.array[wp.uint64],
    face_color: wp.array[wp.vec3],
    face_offset: wp.array[int],
    grids: Grids,
    ground_color: wp.array[wp.vec3],
    seed: int,
    frame_offset: int,
    out: wp.array4d[float],
):
    """Render pixel ``(v, u)`` of frame ``f`` (``tid = (f, v, u)``) from robot pose ``poses[f] = (x, y, psi)``.

    Rays hit the obstacle mesh of the frame's world (face colours) or the ground plane z = 0 (the colour of the
    material under the hit point). ``out[f] = (R, G, B, depth [m])`` with depth measured along the optical axis.
    Noise is drawn per pixel of frame ``frame_offset + f``, so it does not depend on how a batch is sharded.
    """
    f, v, u = wp.tid()
    pose = poses[f]
    w = world[f]
    c = wp.cos(pose[2])
    s = wp.sin(pose[2])
    fwd_h = wp.vec3(c, s, 0.0)
    left = wp.vec3(-s, c, 0.0)
    up = wp.vec3(0.0, 0.0, 1.0)
    cp = wp.cos(camera.pitch)
    sp = wp.sin(camera.pitch)
    axis = fwd_h * cp - up * sp  # optical axis
    cam_up = fwd_h * sp + up * cp
    origin = wp.vec3(pose[0], pose[1], 0.0) + fwd_h * camera.mount_forward + up * camera.mount_height
    px = (float(u) + 0.5 - 0.5 * float(camera.width)) / camera.focal
    py = (0.5 * float(camera.height) - float(v) - 0.5) / camera.focal
    ray = wp.normalize(axis - left * px + cam_up * py)

    best_t = camera.max_range / wp.max(wp.dot(ray, axis), 1.0e-3)
    color = wp.vec3(0.0, 0.0, 0.0)
    hit = int(0)
    if ray[2] < -1.0e-6:
        t = -origin[2] / ray[2]
        if t < best_t:
            cell = cell_of(grids, w, wp.vec2(origin[0] + ray[0] * t, origin[1] + ray[1] * t))
            if cell >= 0:
                best_t = t
                color = ground_color[cell]
                hit = 1
    query = wp.mesh_query_ray(meshes[w], origin, ray, best_t)
    if query.result:
        best_t = query.t
        color = face_color[face_offset[w] + query.face]
        hit = 1
    state = wp.rand_init(seed, ((frame_offset + f) * camera.height + v) * camera.width + u)
    depth = float(0.0)
    if hit == 1:
        depth = best_t * wp.dot(ray, axis)
        depth = depth * (1.0 + camera.depth_noise * wp.randn(state))
    out[f, 0, v, u] = wp.clamp(color[0] + camera.color_noise * wp.randn(state), 0.0, 1.0)
    out[f, 1, v, u] = wp.clamp(color[1] + camera.color_noise * wp.randn(state), 0.0, 1.0)
    out[f, 2, v, u] = wp.clamp(color[2] + camera.color_noise * wp.randn(state), 0.0, 1.0)
    out[f, 3, v, u] = depth
