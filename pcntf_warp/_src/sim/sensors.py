"""Sensors on simulated rollouts: IMU, wheel odometry and a small ray-cast RGB-D camera.

The camera casts one ray per pixel into the scene's obstacles (a ``wp.Mesh`` built with trimesh from the Newton
model's collider footprints) and the ground plane, whose colour at the hit point is the colour of the terrain
material there: the ground ahead shows what the robot is about to drive on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kernels.layout import PARAM_FIELDS

from ..errors import ArgumentError
from ..runtime import init_warp, resolve_device, run_sharded
from ..scenes.grid import ground_colors
from ..scenes.loader import FOOTPRINT_BOX
from .result import Rollout
from .worlds import pack_cells, pack_grids

IMU_FIELDS = ("imu_ax", "imu_ay", "imu_yaw_rate", "odom_v", "odom_omega")


@dataclass(frozen=True)
class ImuConfig:
    """Noise standard deviations of the inertial and odometry sensors."""

    accel_noise: float = 0.05  # [m/s^2]
    gyro_noise: float = 0.01  # [rad/s]
    odom_speed_noise: float = 0.01  # [m/s]
    odom_yaw_noise: float = 0.02  # [rad/s]


@dataclass(frozen=True)
class CameraConfig:
    """Forward RGB-D camera: resolution, field of view, mounting and noise.

    ``depth`` in the images is along the optical axis [m]; 0 means no return within ``max_range``.
    """

    width: int = 32
    height: int = 24
    hfov_deg: float = 90.0
    mount_forward: float = 0.15  # [m]
    mount_height: float = 0.30  # [m]
    pitch_deg: float = 20.0  # looking down
    max_range: float = 6.0  # [m]
    depth_noise: float = 0.01  # relative
    color_noise: float = 0.01

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ArgumentError(f"camera resolution must be positive, got {self.width}x{self.height}")
        if not 1.0 <= self.hfov_deg < 179.0:
            raise ArgumentError(f"camera hfov_deg must lie in [1, 179), got {self.hfov_deg}")

    def kernel_struct(self):
        from kernels import sensors as k

        c = k.Camera()
        c.width, c.height = int(self.width), int(self.height)
        c.focal = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        c.mount_forward, c.mount_height = float(self.mount_forward), float(self.mount_height)
        c.pitch, c.max_range = math.radians(self.pitch_deg), float(self.max_range)
        c.depth_noise, c.color_noise = float(self.depth_noise), float(self.color_noise)
        return c


def imu_odometry(rollout: Rollout, config: ImuConfig = ImuConfig(), seed: int = 0, device: str = "cpu") -> np.ndarray:
    """``[B, T+1, 5]`` IMU and odometry readings (``IMU_FIELDS``) at every control step of a NumPy rollout."""
    wp = init_warp()
    from kernels import sensors as k

    device = resolve_device(device)
    sub = np.ascontiguousarray(rollout.substates, dtype=np.float32)
    b, steps = sub.shape[0], rollout.steps + 1
    p = np.asarray(rollout.params)
    out = wp.empty((b, steps, 5), dtype=float, device=device)
    wp.launch(k.imu_odometry, dim=(b, steps), device=device, inputs=[
        wp.array(sub, dtype=float, device=device), rollout.substeps, rollout.dt / rollout.substeps,
        wp.array(p[:, PARAM_FIELDS.index("wheel_radius")].copy(), dtype=float, device=device),
        wp.array(p[:, PARAM_FIELDS.index("wheel_base")].copy(), dtype=float, device=device),
        wp.vec4(config.accel_noise, config.gyro_noise, config.odom_speed_noise, config.odom_yaw_noise), int(seed),
        out])
    return out.numpy()


def obstacle_mesh(obstacles):
    """Triangle mesh ``(vertices [V, 3], faces [F, 3], face_colors [F, 3])`` of obstacle footprints extruded to
    their heights, built with trimesh."""
    import trimesh

    parts, colors = [], []
    for i in range(len(obstacles)):
        cx, cy = obstacles.center[i]
        height = float(obstacles.height[i])
        tf = trimesh.transformations.rotation_matrix(float(obstacles.yaw[i]), (0, 0, 1))
        tf[:3, 3] = (cx, cy, 0.5 * height)
        if obstacles.kind[i] == FOOTPRINT_BOX:
            mesh = trimesh.creation.box(extents=(2 * obstacles.half[i, 0], 2 * obstacles.half[i, 1], height),
                                        transform=tf)
        else:
            mesh = trimesh.creation.cylinder(radius=float(obstacles.half[i, 0]), height=height, sections=24,
                                             transform=tf)
        parts.append(mesh)
        colors.append(np.repeat(obstacles.color[i][None], len(mesh.faces), axis=0))
    if not parts:  # an empty scene still needs a mesh: one tiny triangle far below the ground
        return (np.array([[0, 0, -100.0], [1e-3, 0, -100.0], [0, 1e-3, -100.0]], np.float32),
                np.array([[0, 1, 2]], np.int32), np.zeros((1, 3), np.float32))
    mesh = trimesh.util.concatenate(parts)
    return (np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
            np.concatenate(colors).astype(np.float32))


def portable_scenes(scenes) -> tuple:
    """The scenes as worker processes need them (picklable): without the Newton model, which the simulation does not
    use (building it would import Newton in every worker), and with the obstacle mesh the renderer needs (built
    once, kept in each scene's cache)."""
    from dataclasses import replace

    out = []
    for scene in scenes:
        mesh = scene.cache.get("obstacle_mesh") or obstacle_mesh(scene.obstacles)
        scene.cache["obstacle_mesh"] = mesh
        out.append(replace(scene, model=None, cache={"obstacle_mesh": mesh}))
    return tuple(out)


class SceneRenderer:
    """Renders RGB-D frames of robots in one or more loaded scenes (world index = position in ``scenes``)."""

    def __init__(self, scenes, device: str = "cpu"):
        wp = init_warp()
        self.device = resolve_device(device)
        scenes = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
        self.meshes, face_colors, face_offsets = [], [], []
        for scene in scenes:
            verts, faces, fcol = scene.cache.get("obstacle_mesh") or obstacle_mesh(scene.obstacles)
            scene.cache["obstacle_mesh"] = (verts, faces, fcol)
            self.meshes.append(wp.Mesh(points=wp.array(verts, dtype=wp.vec3, device=self.device),
                                       indices=wp.array(faces.reshape(-1), dtype=int, device=self.device)))
            face_offsets.append(sum(len(c) for c in face_colors))
            face_colors.append(fcol)
        grids = [s.grid for s in scenes]
        d = self.device
        self.mesh_ids = wp.array(np.array([m.id for m in self.meshes], np.uint64), dtype=wp.uint64, device=d)
        self.face_color = wp.array(np.concatenate(face_colors), dtype=wp.vec3, device=d)
        self.face_offset = wp.array(np.array(face_offsets, np.int32), dtype=int, device=d)
        self.grids = pack_grids(grids, d)
        self.ground_color = pack_cells(grids, ground_colors, wp.vec3, d)
        self.n_worlds = len(scenes)

    def render(self, poses, world=0, camera: CameraConfig = CameraConfig(), seed: int = 0,
               threads: int | None = None, frame_offset: int = 0) -> np.ndarray:
        """``[N, 4, H, W]`` RGB-D frames (RGB in [0, 1], depth [m]) for robot poses ``[N, 3]`` = (x, y, psi).

        The noise of frame ``i`` is keyed by ``frame_offset + i``, so rendering a sequence in chunks (with each
        chunk's offset) gives exactly the frames of one call."""
        wp = init_warp()
        from kernels import sensors as k

        poses = np.ascontiguousarray(np.asarray(poses, np.float32).reshape(-1, 3))
        n = len(poses)
        world = np.broadcast_to(np.asarray(world, np.int32), (n,)).copy()
        if n and (world.min() < 0 or world.max() >= self.n_worlds):
            raise ArgumentError(f"world indices must lie in [0, {self.n_worlds - 1}]")
        out = wp.empty((n, 4, camera.height, camera.width), dtype=float, device=self.device)
        poses_wp = wp.array(poses, dtype=wp.vec3, device=self.device)
        world_wp = wp.array(world, dtype=int, device=self.device)
        cam = camera.kernel_struct()
        wp.load_module(k, device=self.device)

        def launch(first, count):
            wp.launch(k.render_rgbd, dim=(count, camera.height, camera.width), device=self.device, inputs=[
                cam, poses_wp[first:first + count], world_wp[first:first + count], self.mesh_ids, self.face_color,
                self.face_offset, self.grids, self.ground_color, int(seed), int(frame_offset) + first,
                out[first:first + count]])

        run_sharded(launch, n, self.device, threads)
        return out.numpy()
