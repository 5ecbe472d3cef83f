"""A small analytic stand-in for the simulator's dataset: unicycle windows with lagged, slipping actuation.

Used by the tests and smoke runs of the world-model code; it is *not* the project's dataset (that comes from
the simulator through ``pcntf_warp._src.data.load_split``). Each window draws its own robot and ground:

- wheel-level speeds ``(v_w, omega_w)`` follow the (optionally one-step delayed) command through a first-order
  lag with time constants that grow with the total mass, and an acceleration limit;
- the ground moves the robot at ``traction * (v_w, omega_w)`` (slip), so odometry (wheel speeds) and IMU
  disagree in a way that reveals the traction: the model has to infer it from the history;
- the camera looks into an axis-aligned box room: depth of each image column is the ray distance to the wall
  (planar depth), rows below the horizon see the floor; RGB is the wall colour shaded by distance.

Splits: ``train`` / ``val`` share a distribution (different seeds); ``extrap_actuation`` has slower actuators,
``extrap_payload`` heavier payloads, ``extrap_ground`` lower traction (the dataset's extrapolation splits, one factor
each), ``heldout_scene`` larger rooms with other wall colours. The kinetic energy is the body's ``1/2 m v^2`` plus
a rotational term; the losses are a slip term growing with ``1 - traction`` and a rolling term, both proportional
to speed, and the actuator work closes the balance.
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ArgumentError
from .batch import WMBatch

SPLITS = ("train", "val", "extrap_actuation", "extrap_payload", "extrap_ground", "heldout_scene")
_SPLIT_SEED = {split: i for i, split in enumerate(SPLITS)}
_WALL_RGB = np.array([[0.8, 0.3, 0.3], [0.3, 0.7, 0.3], [0.3, 0.3, 0.8], [0.8, 0.8, 0.3]])
_WALL_RGB_HELDOUT = np.array([[0.6, 0.2, 0.7], [0.2, 0.7, 0.7], [0.9, 0.5, 0.1], [0.5, 0.5, 0.5]])


def _render(pose: np.ndarray, half: np.ndarray, palette: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """RGB-D ``[N, T, 4, H, W]`` of poses ``[N, T, 3]`` inside rooms of half-extents ``half [N, 2]``."""
    H, W = hw
    fov = np.deg2rad(90.0)
    offs = np.linspace(fov / 2, -fov / 2, W)  # left to right
    ang = pose[..., 2:3] + offs  # [N, T, W]
    c, s = np.cos(ang), np.sin(ang)
    x, y = pose[..., 0:1], pose[..., 1:2]
    hx, hy = half[:, None, 0:1], half[:, None, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (hx - x) / c, np.where(c < 0, (-hx - x) / c, np.inf))
        ty = np.where(s > 0, (hy - y) / s, np.where(s < 0, (-hy - y) / s, np.inf))
    t = np.minimum(tx, ty)
    wall = np.where(tx < ty, np.where(c > 0, 0, 1), np.where(s > 0, 2, 3))
    depth_col = t * np.cos(offs)  # planar depth [N, T, W]
    img = np.zeros(pose.shape[:2] + (4, H, W))
    horizon = H // 2
    shade = 1.0 / (1.0 + 0.15 * depth_col)
    rgb = palette[wall] * shade[..., None]  # [N, T, W, 3]
    img[:, :, :3, :horizon, :] = np.moveaxis(rgb, -1, 2)[:, :, :, None, :]
    img[:, :, 3, :horizon, :] = depth_col[:, :, None, :]
    # floor: camera 0.3 m high, rows below the horizon look down at increasing angles
    rows = np.arange(H - horizon)
    floor_depth = 0.3 / np.tan(np.deg2rad(2.0 + 40.0 * (rows + 1) / (H - horizon)))
    fd = np.minimum(floor_depth[None, None, :, None], depth_col[:, :, None, :])
    img[:, :, 3, horizon:, :] = fd
    img[:, :, :3, horizon:, :] = 0.45 / (1.0 + 0.1 * fd[:, :, None])
    return img


def synthetic_windows(n: int, history: int = 8, horizon: int = 8, dt: float = 0.1, seed: int = 0,
                      split: str = "train", image_hw: tuple[int, int] = (24, 32), substeps: int = 10) -> WMBatch:
    """``n`` synthetic windows of ``history + horizon`` steps (see the module docstring)."""
    if split not in SPLITS:
        raise ArgumentError(f"split must be one of {SPLITS}, got {split!r}")
    rng = np.random.default_rng([seed, _SPLIT_SEED[split]])
    S, pre = history + horizon, 4
    T = pre + S
    scene = split == "heldout_scene"

    payload = rng.uniform(15.0, 25.0, n) if split == "extrap_payload" else rng.uniform(0.0, 15.0, n)
    mass = 20.0 + payload
    traction = rng.uniform(0.55, 0.75, n) if split == "extrap_ground" else rng.uniform(0.75, 1.0, n)
    tau_base = rng.uniform(0.3, 0.45, n) if split == "extrap_actuation" else rng.uniform(0.1, 0.3, n)
    tau_v, tau_w = tau_base * mass / 25.0, 0.7 * tau_base * mass / 25.0
    delay = rng.integers(0, 2, n)
    max_speed, max_yaw, max_acc = rng.uniform(0.8, 1.2, n), rng.uniform(1.0, 2.0, n), rng.uniform(1.0, 2.5, n)
    meta = np.stack([mass, payload, rng.uniform(0.35, 0.5, n), rng.uniform(0.06, 0.1, n),
                     rng.uniform(0.25, 0.4, n), max_speed, max_yaw, max_acc], 1)
    half = rng.uniform(5.0, 7.0, (n, 2)) if scene else rng.uniform(3.0, 5.0, (n, 2))
    palette = _WALL_RGB_HELDOUT if scene else _WALL_RGB

    # piecewise-constant commands, resampled with probability 0.3 per step
    cmd = np.zeros((n, T, 2))
    cur = np.stack([rng.uniform(-0.3, 1.0, n) * max_speed, rng.uniform(-1, 1, n) * max_yaw], 1)
    for j in range(T):
        change = rng.random(n) < 0.3
        new = np.stack([rng.uniform(-0.3, 1.0, n) * max_speed, rng.uniform(-1, 1, n) * max_yaw], 1)
        cur = np.where(change[:, None], new, cur)
        cmd[:, j] = cur

    pose = np.zeros((n, T, 3))
    twist = np.zeros((n, T, 2))
    wheel = np.zeros((n, T, 2))
    progress = np.zeros((n, T))
    p = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)], 1)
    w = np.zeros((n, 2))
    h = dt / substeps
    tau = np.stack([tau_v, tau_w], 1)
    acc_lim = np.stack([max_acc, 2.0 * max_acc], 1)
    for j in range(T):
        # the command issued at step j - delay acts over [j, j + 1)
        applied = np.where((delay > 0)[:, None], cmd[:, max(j - 1, 0)], cmd[:, j])
        dist = np.zeros(n)
        for _ in range(substeps):
            dw = np.clip((applied - w) / tau, -acc_lim, acc_lim)
            w = w + h * dw
            v, om = traction * w[:, 0], traction * w[:, 1]
            p = p + h * np.stack([v * np.cos(p[:, 2]), v * np.sin(p[:, 2]), om], 1)
            dist += h * np.abs(v)
        # state recorded at index j + 1 is the end of the step issued at j
        if j + 1 < T:
            pose[:, j + 1], wheel[:, j + 1] = p, w
            twist[:, j + 1] = np.stack([traction * w[:, 0], traction * w[:, 1]], 1)
            progress[:, j + 1] = dist

    acc = np.diff(twist[:, :, 0], axis=1, prepend=twist[:, :1, 0]) / dt
    noise = lambda *shape: 0.01 * rng.standard_normal(shape)  # noqa: E731
    proprio = np.stack([
        acc + noise(n, T), twist[:, :, 0] * twist[:, :, 1] + noise(n, T), twist[:, :, 1] + noise(n, T),
        wheel[:, :, 0] + noise(n, T), wheel[:, :, 1] + noise(n, T),
        np.pad(cmd[:, :-1, 0], ((0, 0), (1, 0))), np.pad(cmd[:, :-1, 1], ((0, 0), (1, 0))),
    ], -1)
    sl = slice(pre, pre + S)
    rgbd = _render(pose[:, sl], half, palette, image_hw)
    inertia = 0.5 * mass * 0.2**2
    kinetic = 0.5 * mass[:, None] * twist[:, :, 0] ** 2 + 0.5 * inertia[:, None] * twist[:, :, 1] ** 2
    energy = np.zeros((n, T, 4))
    # slip and rolling losses grow with speed and with the slip (1 - traction); the actuator supplies the rest
    speed = np.abs(twist[:, :, 0])
    energy[:, :-1, 1] = (1.0 - traction[:, None]) * mass[:, None] * 9.81 * 0.05 * speed[:, :-1] * dt
    energy[:, :-1, 2] = 0.02 * mass[:, None] * 9.81 * speed[:, :-1] * dt
    energy[:, :-1, 0] = np.diff(kinetic, axis=1) + energy[:, :-1, 1] + energy[:, :-1, 2]
    regime = np.stack([payload, delay * dt, tau_base, traction, np.ones(n)], 1)
    f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    i64 = lambda a: torch.as_tensor(a, dtype=torch.int64)  # noqa: E731
    return WMBatch(
        rgbd=f32(rgbd), proprio=f32(proprio[:, sl]), actions=f32(cmd[:, sl]), meta=f32(meta),
        pose=f32(pose[:, sl]), twist=f32(twist[:, sl]), progress=f32(progress[:, sl]),
        scene_id=i64(np.floor(half[:, 0]).astype(np.int64) + 100 * scene),
        surface_id=i64(np.floor(traction * 10).astype(np.int64)),
        config_id=i64(np.floor(payload / 5).astype(np.int64)), episode_id=i64(np.arange(n)),
        kinetic=f32(kinetic[:, sl]), energy=f32(energy[:, sl]),
        contact=f32(np.zeros((n, S))), regime=f32(regime),
        history=history, dt=dt,
    )


def synthetic_split(root, split: str, n: int = 512, history: int = 8, horizon: int = 8, seed: int = 0) -> WMBatch:
    """Signature-compatible stand-in for ``load_split(root, split)`` (``root`` is ignored)."""
    return synthetic_windows(n, history=history, horizon=horizon, seed=seed, split=split)
