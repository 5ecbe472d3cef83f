"""Checks of rollout inputs at the boundary: shapes, world indices, finiteness (naming the rollout), parameter
signs, the friction range and the substep length."""

from __future__ import annotations

import numpy as np

from kernels.layout import NONNEGATIVE_PARAMS, PARAM_DIM, PARAM_FIELDS, STATE_DIM

from ..errors import ArgumentError
from ..scenes.grid import MAX_FRICTION
from .config import SimConfig
from .worlds import WorldStack


def check_inputs(worlds: WorldStack, world, params, commands, prev_command, state0):
    b = commands.shape[0]
    history = prev_command.shape[1] if prev_command.ndim == 3 else -1
    expect = {"world": (b,), "params": (b, PARAM_DIM), "prev_command": (b, max(history, 1), 2),
              "state0": (b, STATE_DIM)}
    got = {"world": tuple(world.shape), "params": tuple(params.shape), "prev_command": tuple(prev_command.shape),
           "state0": tuple(state0.shape)}
    if commands.ndim != 3 or commands.shape[2] != 2 or commands.shape[1] < 1:
        raise ArgumentError(f"commands must have shape [B, T, 2] with T >= 1, got {tuple(commands.shape)}")
    for name, shape in expect.items():
        if got[name] != shape:
            raise ArgumentError(f"{name} must have shape {list(shape)}, got {list(got[name])}")
    w = np.broadcast_to(as_numpy(world), (b,))
    if w.size and (w.min() < 0 or w.max() >= len(worlds)):
        raise ArgumentError(f"world indices must lie in [0, {len(worlds) - 1}], got range [{w.min()}, {w.max()}]")
    for name, value in (("params", params), ("commands", commands), ("prev_command", prev_command),
                        ("state0", state0)):
        a = as_numpy(value)
        finite = np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
        if not finite.all():
            bad = np.flatnonzero(~finite)
            raise ArgumentError(f"{name} must be finite; non-finite values in rollout(s) {bad[:8].tolist()}"
                                f"{' ...' if len(bad) > 8 else ''}")
    p = as_numpy(params)
    friction = p[:, PARAM_FIELDS.index("friction_scale")] * worlds.max_friction[w.astype(np.int64)]
    if np.any(friction > MAX_FRICTION):
        bad = np.flatnonzero(friction > MAX_FRICTION)
        raise ArgumentError(f"friction_scale times the ground's largest friction must be <= {MAX_FRICTION}, got "
                            f"{friction[bad[0]]:.3g} in rollout {int(bad[0])}")
    positive = [i for i, f in enumerate(PARAM_FIELDS) if f not in NONNEGATIVE_PARAMS]
    if np.any(p[:, positive] <= 0) or np.any(p < 0):
        bad = sorted({PARAM_FIELDS[j] for j in np.argwhere((p <= 0) & np.isin(np.arange(PARAM_DIM), positive)
                                                            | (p < 0))[:, 1]})
        raise ArgumentError(f"params must be positive (delay and scales may be zero); bad columns: {bad}")


def as_numpy(a) -> np.ndarray:
    return np.asarray(a.detach().cpu() if hasattr(a, "detach") else a)


def check_substep(config: SimConfig, params: np.ndarray) -> None:
    # The contact projection cannot tunnel if one substep moves the centre less than the footprint radius.
    speed, radius = params[:, PARAM_FIELDS.index("max_speed")], params[:, PARAM_FIELDS.index("footprint_radius")]
    reach = 1.5 * speed * config.h
    if np.any(reach >= radius):
        raise ArgumentError(f"substep too long: 1.5 * max_speed * h = {reach.max():.3f} m reaches the footprint "
                            f"radius {radius.min():.3f} m; raise SimConfig.substeps")
