"""The projection ``Pi_C`` between the planner and the robot: limits, observed free space, emergency stop.

A command is admitted when the unicycle arc it starts, continued until the robot could have braked to a stop
(at ``braking_decel`` after ``reaction`` [s]), keeps the footprint (``footprint_radius + margin``) in observed free
space: no obstacle and no unknown cell under it. Otherwise the forward speed is reduced (halved, then quartered)
with the turn kept, and at last set to zero (turning on the spot moves no part of a disc footprint into a new
place). A robot whose footprint (``+ margin``) already overlaps an obstacle or unknown space gets a full stop (the
emergency stop), at every cycle while it is there: a robot that slow actuation carried inside the margin stays there
(README, "Ranking what the projection lets move"). Velocity and acceleration limits are applied first; only the
safety reductions may decelerate faster than ``max_accel`` (a stop is always allowed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError
from ..scenes.grid import UNKNOWN
from .candidates import CommandLimits

#: The fractions of the forward speed the projection tries, in order, when a command's arc is not safe.
SLOWDOWNS = (0.5, 0.25)

#: Projection outcomes (the ``flags`` of :func:`project`).
ADMITTED, SLOWED, TURN_ONLY, EMERGENCY_STOP = 0, 1, 2, 3


@dataclass(frozen=True)
class ProjectionConfig:
    margin: float = 0.05  # [m] beyond the footprint radius
    braking_decel: float = 1.0  # [m/s^2] assumed when checking that a stop stays inside free space
    reaction: float = 0.3  # [s] before braking starts (covers actuation delay and motor lag)
    sample_spacing: float = 0.05  # [m] along the arc


def unsafe_mask(grid, footprint_radius: float, margin: float) -> np.ndarray:
    """``[ny, nx]`` cells where the robot's centre may not be: within ``footprint_radius + margin`` of an obstacle,
    or with unknown space under the footprint."""
    from ..fields.online import truncated_sdf

    r = footprint_radius + margin
    known = grid.occupancy != UNKNOWN
    # within r of an unknown cell's boundary, measured as the signed distance measures obstacles (a disc, not the
    # box around it: the box kept a robot on a freshly observed disc of its own size from ever moving); from the
    # known side, whose cells an online map has few of
    near_unknown = (truncated_sdf(known, grid.resolution, r + grid.resolution) > -r if not known.all()
                    else np.zeros(grid.shape, bool))
    return (np.asarray(grid.sdf) < r) | near_unknown | ~(grid.free | (grid.occupancy == UNKNOWN))


def cells_hit(unsafe: np.ndarray, grid, xy: np.ndarray) -> np.ndarray:
    """Whether the world points ``xy [..., 2]`` [m] lie outside ``grid`` or in a cell of the ``[ny, nx]`` mask
    ``unsafe``; a mask per robot, ``[E, ny, nx]`` (each robot's own map), takes points ``[E, ..., 2]``."""
    if unsafe.ndim == 2:
        return grid.cell_value(unsafe, xy, outside=True)
    if unsafe.shape[1:] != tuple(grid.shape):
        raise ArgumentError(f"cells_hit: masks of shape {unsafe.shape[1:]} are not on this {grid.shape} grid")
    c = grid.cell_of(xy)
    ny, nx = grid.shape
    inside = (c[..., 0] >= 0) & (c[..., 0] < nx) & (c[..., 1] >= 0) & (c[..., 1] < ny)
    ix, iy = np.clip(c[..., 0], 0, nx - 1), np.clip(c[..., 1], 0, ny - 1)
    if len(unsafe) != len(ix):
        raise ValueError(f"cells_hit: {len(unsafe)} masks for points of {len(ix)} robots")
    robot = np.arange(len(unsafe)).reshape((-1,) + (1,) * (ix.ndim - 1))
    return ~inside | unsafe[robot, iy, ix]


def arc_is_safe(unsafe: np.ndarray, grid, pose: np.ndarray, cmd: np.ndarray, config: ProjectionConfig,
                dt: float) -> np.ndarray:
    """``[E]`` whether holding ``cmd [E, 2]`` for one step, then braking, keeps the centre out of ``unsafe``; with
    ``cmd [E, N, 2]`` (``N`` commands per robot at ``pose [E, 3]``) ``[E, N]``."""
    cmd, pose = np.asarray(cmd), np.asarray(pose)
    if cmd.ndim == 3:
        pose = pose[:, None]
    v = np.abs(cmd[..., 0])
    horizon = dt + config.reaction + v / config.braking_decel  # [s] until stopped (held speed: conservative)
    dist = v * horizon + 1e-9
    n = int(np.ceil(float(dist.max()) / config.sample_spacing)) + 1
    t = horizon[..., None] * np.linspace(0.0, 1.0, n)  # [E, (N,) n]
    w, heading = cmd[..., 1:2], pose[..., 2:3]
    psi = heading + w * t
    # the exact arc of constant (v, w), in closed form (straight where w ~ 0)
    small = np.abs(w) < 1e-6
    ws = np.where(small, 1.0, w)
    vs = cmd[..., 0:1]
    dx = np.where(small, vs * t * np.cos(heading), vs / ws * (np.sin(psi) - np.sin(heading)))
    dy = np.where(small, vs * t * np.sin(heading), -vs / ws * (np.cos(psi) - np.cos(heading)))
    xy = np.stack([pose[..., 0:1] + dx, pose[..., 1:2] + dy], -1)
    return ~cells_hit(unsafe, grid, xy).any(-1)


def projection_flags(cmd: np.ndarray, prev: np.ndarray, pose: np.ndarray, unsafe: np.ndarray, grid,
                     limits: CommandLimits, config: ProjectionConfig = ProjectionConfig()) -> np.ndarray:
    """``[E, N]`` the flag :func:`project` would give each of the commands ``cmd [E, N, 2]`` of robots at ``pose
    [E, 3]`` after ``prev [E, 2]`` (``unsafe`` as there), in one batched pass. Every arc gets as many samples as the
    longest needs, so a short one is sampled at least as densely as :func:`project` samples it alone (at most
    ``sample_spacing`` apart either way)."""
    limited = limits.clip_step(np.asarray(cmd, np.float64), np.asarray(prev, np.float64)[:, None])
    flags = np.full(limited.shape[:2], TURN_ONLY)
    # the largest safe fraction wins, as in project, which tries them from the largest down
    for scale, flag in [*((f, SLOWED) for f in reversed(SLOWDOWNS)), (1.0, ADMITTED)]:
        trial = limited.copy()
        trial[..., 0] *= scale
        flags[arc_is_safe(unsafe, grid, pose, trial, config, limits.dt)] = flag
    flags[cells_hit(unsafe, grid, pose[:, :2])] = EMERGENCY_STOP
    return flags


def project(cmd: np.ndarray, prev: np.ndarray, pose: np.ndarray, unsafe: np.ndarray, grid, limits: CommandLimits,
            config: ProjectionConfig = ProjectionConfig()) -> tuple[np.ndarray, np.ndarray]:
    """``(safe commands [E, 2], flags [E])`` for planned commands ``cmd [E, 2]`` after ``prev [E, 2]`` at ``pose
    [E, 3]``; ``unsafe`` from :func:`unsafe_mask` on the map the robot has observed (see the module docstring), one
    ``[ny, nx]`` mask for all robots or ``[E, ny, nx]``, one each."""
    out, flags, _ = project_decisions(cmd, prev, pose, unsafe, grid, limits, config)
    return out, flags


def project_decisions(cmd, prev, pose, unsafe, grid, limits: CommandLimits,
                      config: ProjectionConfig = ProjectionConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`project` and the factor ``[E, 2]`` its safety reductions applied to the limited command (1 admitted;
    ``(1/2 or 1/4, 1)`` slowed; ``(0, 1)`` turn only; ``(0, 0)`` emergency stop), so that a differentiable
    closed loop can apply the same decisions to a torch command."""
    out = limits.clip_step(np.asarray(cmd, np.float64), np.asarray(prev, np.float64))
    flags = np.full(len(out), ADMITTED)
    factor = np.ones((len(out), 2))
    ok = arc_is_safe(unsafe, grid, pose, out, config, limits.dt)
    for scale in SLOWDOWNS:
        if ok.all():
            break
        trial = out.copy()
        trial[~ok, 0] *= scale
        good = ~ok & arc_is_safe(unsafe, grid, pose, trial, config, limits.dt)
        out[good], flags[good], factor[good, 0] = trial[good], SLOWED, scale
        ok |= good
    out[~ok, 0] = 0.0
    flags[~ok], factor[~ok, 0] = TURN_ONLY, 0.0
    stuck = cells_hit(unsafe, grid, pose[:, :2])
    out[stuck] = 0.0
    flags[stuck], factor[stuck] = EMERGENCY_STOP, 0.0
    return out.astype(np.float32), flags, factor
