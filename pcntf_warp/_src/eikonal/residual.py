"""The Eikonal residual: the one metric of how well a time field satisfies ``S(x) |grad T(x)| = 1``.

Definition (used for the grid solver, the neural time fields and the paper's tables alike)::

    residual = mean over sample points x_i of | S(x_i) |grad T(x_i)| - 1 |

- The sample points are drawn uniformly over the *passable* free space (uniform over passable cells, then
  uniform inside the cell, a thousandth of a cell away from its edges) with a fixed seed, excluding points
  within ``exclude_radius`` of the goal(s), where ``T`` has its cone tip and no gradient
  (:func:`residual_points`).
- ``S(x)`` is the speed of the cell containing ``x`` (:func:`speed_at`): the same piecewise-constant speed the
  grid solver uses.
- ``grad T`` is the gradient of the field being assessed: for a grid field, the exact gradient of its bilinear
  interpolant (:func:`~pcntf_warp._src.eikonal.query.sample_time`); for a neural field, autograd
  (:func:`field_residual`).

Points where ``T`` or its gradient is not finite (unreachable cells) are skipped.
"""

from __future__ import annotations

import numpy as np

from ..errors import ArgumentError
from ..scenes.grid import SceneGrid
from .query import as_points, sample_time
from .solver import EikonalSolution, as_goals
from .speed import passable_mask


def eikonal_residual(grad_t, speed):
    """``mean |S |grad T| - 1|`` over sample points, from ``grad_t [N, 2]`` [s/m] and ``speed [N]`` [m/s].

    Works on NumPy arrays (returns a float) and on torch tensors (returns a differentiable 0-d tensor, so the
    residual can also serve as a training loss). Rows with a non-finite gradient or speed are ignored.
    """
    if hasattr(grad_t, "detach"):  # torch
        import torch

        norm = torch.linalg.vector_norm(grad_t, dim=-1)
        speed = torch.as_tensor(speed, dtype=norm.dtype, device=norm.device)
        r = torch.abs(speed * norm - 1.0)
        ok = torch.isfinite(r)
        return r[ok].mean() if bool(ok.any()) else r.new_tensor(float("nan"))
    grad_t = np.asarray(grad_t, dtype=np.float64)
    speed = np.asarray(speed, dtype=np.float64)
    if grad_t.ndim != 2 or grad_t.shape[1] != 2 or speed.shape != grad_t.shape[:1]:
        raise ArgumentError(f"eikonal_residual needs grad_t [N, 2] and speed [N], got {grad_t.shape} and {speed.shape}")
    r = np.abs(speed * np.linalg.norm(grad_t, axis=1) - 1.0)
    r = r[np.isfinite(r)]
    return float(r.mean()) if r.size else float("nan")


def residual_points(grid: SceneGrid, n: int = 10000, *, goal=None, exclude_radius: float | None = None,
                    blocked=None, seed: int = 0) -> np.ndarray:
    """``n`` sample points ``[n, 2]`` [m] for the residual: uniform over passable free space, fixed ``seed``,
    none within ``exclude_radius`` [m] (default: two cells) of any goal."""
    if int(n) != n or n < 1:
        raise ArgumentError(f"n must be a positive integer, got {n!r}")
    passable = passable_mask(grid, blocked)
    iy, ix = np.nonzero(passable)
    if iy.size == 0:
        raise ArgumentError("the grid has no free cell to sample")
    rng = np.random.default_rng(seed)
    h = grid.resolution
    exclude = 2.0 * h if exclude_radius is None else float(exclude_radius)
    goals = as_goals(goal) if goal is not None else np.zeros((0, 2))
    out = np.zeros((0, 2))
    for _ in range(100):  # rejection sampling; the excluded discs are small
        k = rng.integers(0, iy.size, size=2 * n)
        # Stay a thousandth of a cell inside the cell, so rounding never moves a point into a neighbour.
        u = rng.uniform(1e-3, 1.0 - 1e-3, size=(k.size, 2))
        p = np.stack([grid.origin[0] + (ix[k] + u[:, 0]) * h, grid.origin[1] + (iy[k] + u[:, 1]) * h], axis=1)
        if len(goals):
            d = np.linalg.norm(p[:, None, :] - goals[None, :, :], axis=2).min(axis=1)
            p = p[d > exclude]
        out = np.concatenate([out, p])[:n]
        if len(out) == n:
            return out
    raise ArgumentError("could not draw residual points outside the excluded discs; reduce exclude_radius")


def speed_at(grid: SceneGrid, speed, points) -> np.ndarray:
    """Speed [m/s] of the cell containing each point ``[N, 2]`` (NaN outside the grid)."""
    speed = np.asarray(speed)
    if speed.shape != grid.shape:
        raise ArgumentError(f"speed grid has shape {speed.shape}, expected {grid.shape}")
    pts = as_points(points)
    return grid.cell_value(np.asarray(speed, np.float64), pts, outside=np.nan)


def grid_residual(solution: EikonalSolution, points=None, *, n: int = 10000, seed: int = 0) -> float:
    """The Eikonal residual of a solved grid field (default points: :func:`residual_points` for its goals)."""
    if points is None:
        points = residual_points(solution.grid, n, goal=solution.goals, seed=seed,
                                 blocked=~solution.passable & solution.grid.free)
    _, grad = sample_time(solution, points)
    return eikonal_residual(grad, speed_at(solution.grid, solution.speed, points))


def field_residual(time_fn, points, speed):
    """The Eikonal residual of a differentiable field ``time_fn(points [N, 2] tensor) -> T [N]`` (e.g. a
    neural time field with its goal fixed), with ``grad T`` from autograd; ``speed [N]`` is the speed at the
    points (e.g. :func:`speed_at`). Returns a differentiable 0-d tensor."""
    import torch

    pts = points if isinstance(points, torch.Tensor) else torch.as_tensor(as_points(points), dtype=torch.float32)
    pts = pts.detach().requires_grad_(True)
    t = time_fn(pts)
    (grad,) = torch.autograd.grad(t.sum(), pts, create_graph=True)
    s = speed if isinstance(speed, torch.Tensor) else torch.as_tensor(np.asarray(speed), dtype=grad.dtype)
    return eikonal_residual(grad, s.to(grad.device))
