"""The shared candidate set of a replanning cycle and the robot's command limits.

Every method ranks the same ``N = len(speeds) * len(headings)`` candidates (32 by default): command sequences of
``H`` steps (0.8 s) that steer towards a heading ``nominal + offset`` at a target speed, with the speed scaled down
by the heading error (a robot facing away turns on the spot first), built by integrating the unicycle so each step's
command is what a heading controller would issue on the way. Every sequence starts from the previous command and
respects the velocity limits (``[-REVERSE_FRACTION max_speed, max_speed]``, ``|omega| <= max_yaw_rate``) and the
acceleration limits (``max_accel`` at the body, ``2 max_accel / wheel_base`` in yaw) step by step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..env.gym_env import REVERSE_FRACTION
from ..errors import ArgumentError


@dataclass(frozen=True)
class CommandLimits:
    """Velocity [m/s, rad/s] and acceleration [m/s^2, rad/s^2] bounds of the commands, per control step ``dt``."""

    v_min: float
    v_max: float
    w_max: float
    accel: float
    yaw_accel: float
    dt: float = 0.1

    @classmethod
    def for_robot(cls, robot, dt: float = 0.1) -> "CommandLimits":
        return cls(-REVERSE_FRACTION * robot.max_speed, robot.max_speed, robot.max_yaw_rate, robot.max_accel,
                   2.0 * robot.max_accel / robot.wheel_base, dt)

    def clip_velocity(self, cmd):
        """``cmd [..., 2]`` (NumPy or torch) inside the velocity limits."""
        if not isinstance(cmd, np.ndarray) and hasattr(cmd, "clamp"):
            import torch

            return torch.stack([cmd[..., 0].clamp(self.v_min, self.v_max), cmd[..., 1].clamp(-self.w_max, self.w_max)],
                               -1)
        return np.stack([np.clip(cmd[..., 0], self.v_min, self.v_max), np.clip(cmd[..., 1], -self.w_max, self.w_max)],
                        -1)

    def clip_step(self, cmd, prev):
        """``cmd`` inside the velocity limits and within one step's acceleration of ``prev`` (NumPy arrays, or torch
        tensors: then the gradient of a clipped component is zero, that of the others one, split in half on an exact
        tie with a bound)."""
        dv, dw = self.accel * self.dt, self.yaw_accel * self.dt
        if not isinstance(cmd, np.ndarray) and hasattr(cmd, "clamp"):
            import torch

            step = torch.tensor([dv, dw], dtype=cmd.dtype, device=cmd.device)
            return self.clip_velocity(torch.minimum(torch.maximum(cmd, prev - step), prev + step))
        out = np.stack([np.clip(cmd[..., 0], prev[..., 0] - dv, prev[..., 0] + dv),
                        np.clip(cmd[..., 1], prev[..., 1] - dw, prev[..., 1] + dw)], -1)
        return self.clip_velocity(out)

    def feasible(self, seq: np.ndarray, prev: np.ndarray, tol: float = 1e-5) -> np.ndarray:
        """Whether each sequence ``[..., H, 2]`` (after ``prev [..., 2]``) keeps every limit."""
        prev = np.broadcast_to(prev, seq.shape[:-2] + (2,))
        full = np.concatenate([prev[..., None, :], seq], -2)
        d = np.abs(np.diff(full, axis=-2))
        return ((seq[..., 0] >= self.v_min - tol).all(-1) & (seq[..., 0] <= self.v_max + tol).all(-1)
                & (np.abs(seq[..., 1]) <= self.w_max + tol).all(-1)
                & (d[..., 0] <= self.accel * self.dt + tol).all(-1)
                & (d[..., 1] <= self.yaw_accel * self.dt + tol).all(-1))


@dataclass(frozen=True)
class CandidateConfig:
    """The candidate grid: target speeds as fractions of ``max_speed``, heading offsets [rad] from the nominal
    descent direction, horizon ``H`` [steps], and the heading controller's gain [1/s]."""

    speeds: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    headings: tuple[float, ...] = (0.0, 0.2, -0.2, 0.5, -0.5, 1.0, -1.0, math.pi)
    horizon: int = 8
    heading_gain: float = 2.5

    def __post_init__(self):
        if not self.speeds or not self.headings:
            raise ArgumentError("CandidateConfig needs at least one speed and one heading")
        if any(not 0.0 <= s <= 1.0 for s in self.speeds):
            raise ArgumentError(f"CandidateConfig.speeds are fractions of max_speed in [0, 1], got {self.speeds}")
        if self.horizon < 1:
            raise ArgumentError(f"CandidateConfig.horizon must be >= 1, got {self.horizon}")

    @property
    def count(self) -> int:
        return len(self.speeds) * len(self.headings)


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def unicycle(pose: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
    """Poses ``[..., H + 1, 3]`` of the kinematic unicycle from ``pose [..., 3]`` under ``commands [..., H, 2]``
    (perfect tracking: what a geometry-only planner assumes)."""
    out = [pose]
    p = pose
    for k in range(commands.shape[-2]):
        v, w = commands[..., k, 0], commands[..., k, 1]
        mid = p[..., 2] + 0.5 * w * dt
        p = np.stack([p[..., 0] + v * dt * np.cos(mid), p[..., 1] + v * dt * np.sin(mid), p[..., 2] + w * dt], -1)
        out.append(p)
    return np.stack(out, -2)


def candidate_commands(pose: np.ndarray, nominal: np.ndarray, prev: np.ndarray, limits: CommandLimits,
                       config: CandidateConfig = CandidateConfig()) -> np.ndarray:
    """``[E, N, H, 2]`` candidate command sequences for robots at ``pose [E, 3]`` with nominal headings
    ``nominal [E]`` [rad] and previous commands ``prev [E, 2]`` (see the module docstring)."""
    e = len(pose)
    speeds = np.repeat(np.asarray(config.speeds), len(config.headings)) * limits.v_max  # [N]
    offsets = np.tile(np.asarray(config.headings), len(config.speeds))
    target = nominal[:, None] + offsets[None]  # [E, N]
    p = np.broadcast_to(pose[:, None], (e, len(speeds), 3)).copy()
    last = np.broadcast_to(prev[:, None], (e, len(speeds), 2)).copy()
    seq = []
    for _ in range(config.horizon):
        err = wrap(target - p[..., 2])
        want = np.stack([speeds * np.clip(np.cos(err), 0.0, None) ** 2,
                         config.heading_gain * err], -1)
        cmd = limits.clip_step(want, last)
        seq.append(cmd)
        p = unicycle(p, cmd[..., None, :], limits.dt)[..., -1, :]
        last = cmd
    return np.stack(seq, -2).astype(np.float32)
