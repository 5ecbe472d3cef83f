"""Gradient of the solved arrival time with respect to the speed grid (the adjoint of the upwind system).

At convergence every passable cell ``i`` satisfies its local upwind equation
``F_i = sum_k alpha_k^2 (T_i - b_k)^2 - (h / S_i)^2 = 0``, where ``b_k`` are affine in upwind neighbours that
all have smaller ``T``. Differentiating gives ``dT = W dT + D dS`` with ``W`` strictly "upwind" (a DAG ordered
by ``T``) and ``D`` diagonal. For a scalar ``J(T)``, ``dJ/dS = D^T lambda`` with
``lambda = (I - W)^-T dJ/dT``, found in one pass over the cells in decreasing ``T``
(:func:`kernels.eikonal.adjoint_sweep`); cells that took the straight path from an obstacle corner
differentiate that path instead. Frozen cells near the goal use the derivative of their exact start (slowness
integrated along the straight ray, :class:`~.solver.ExactStart`). The gradient is exact for the discrete
solution (up to the solver tolerance; use ``EikonalConfig(tol=0)`` when comparing with finite differences)
wherever the upwind choices do not switch.

First order is the one to differentiate: its ``T`` is a continuous, piecewise-smooth function of the speed
grid and the adjoint matches finite differences. Second order switches between the one-sided three-point and
two-point differences wherever the upwind data change monotonicity (as second-order fast marching does), which
makes ``T`` jump slightly under small speed changes; its adjoint is the gradient of the smooth piece the solve
landed on. :func:`eikonal_time_at_points` therefore defaults to first order.

:func:`eikonal_time_at_points` wraps solve + query + adjoint as a ``torch.autograd.Function`` so a speed
field (e.g. a network's output) can be trained end to end through the Eikonal solve.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..errors import ArgumentError
from ..runtime import init_warp
from .query import as_points, sample_time, splat_time_weights
from .solver import PAD, EikonalConfig, EikonalSolution, _load_kernels, solve_eikonal


def speed_gradient(solution: EikonalSolution, dj_dt) -> np.ndarray:
    """``dJ/dS`` [per m/s] on the grid (float64 ``[ny, nx]``, 0 outside passable cells) from ``dJ/dT`` on the
    grid (``[ny, nx]``; entries at unreachable cells are ignored)."""
    wp = init_warp()
    layout = solution.layout
    dj_dt = np.asarray(dj_dt, dtype=np.float64)
    if dj_dt.shape != (layout.ny, layout.nx):
        raise ArgumentError(f"dJ/dT has shape {dj_dt.shape}, expected the grid's shape {(layout.ny, layout.nx)}")
    t_pad = solution.t_dev.numpy()
    lam = np.zeros(layout.padded_shape, dtype=np.float64)
    lam[PAD:-PAD, PAD:-PAD] = np.where(np.isfinite(solution.T), dj_dt, 0.0)
    lam = lam.ravel()
    finite = np.flatnonzero(np.isfinite(t_pad))
    order_desc = finite[np.argsort(-t_pad[finite], kind="stable")].astype(np.int32)

    device = solution.device
    K = _load_kernels(device)
    lam_dev = wp.array(lam, dtype=wp.float64, device=device)
    grad_dev = wp.zeros(lam.shape[0], dtype=wp.float64, device=device)
    order_dev = wp.array(order_desc, dtype=wp.int32, device=device)
    wp.launch(K.adjoint_sweep, dim=1,
              inputs=[solution.t_dev, solution.cost_dev, solution.fans_dev, order_dev, layout.stride,
                      float(solution.grid.resolution), int(solution.config.order), lam_dev, grad_dev],
              device=device)
    lam = lam_dev.numpy()
    grad = grad_dev.numpy()

    # Frozen cells: T_i = sum_j w_j / S(cell_j) along the straight ray to the goal.
    speed_pad = np.ones(lam.shape[0])
    speed_pad.reshape(layout.padded_shape)[PAD:-PAD, PAD:-PAD] = solution.speed
    ex = solution.exact
    cells = ex.ray_cell
    np.add.at(grad, cells, -lam[ex.cells[ex.ray_owner]] * ex.ray_weight / speed_pad[cells] ** 2)
    return grad.reshape(layout.padded_shape)[PAD:-PAD, PAD:-PAD].copy()


def point_speed_gradient(solution: EikonalSolution, points, weights=None) -> np.ndarray:
    """``dJ/dS`` on the grid for ``J = sum_i weights[i] T(points[i])`` (``weights`` default to 1)."""
    pts = as_points(points)
    weights = np.ones(len(pts)) if weights is None else weights
    return speed_gradient(solution, splat_time_weights(solution, pts, weights))


@lru_cache(maxsize=1)
def _time_at_points_function():
    """The ``torch.autograd.Function`` behind :func:`eikonal_time_at_points` (built on first use: torch is a
    heavy import that the rest of this package does not need)."""
    import torch

    class EikonalTimeAtPoints(torch.autograd.Function):
        """``T(points)`` for a speed grid; backward through the adjoint of the upwind system."""

        @staticmethod
        def forward(ctx, speed, points, problem):
            grid, goal, blocked, config = problem
            device = "cpu" if speed.device.type == "cpu" else f"cuda:{speed.device.index or 0}"
            sol = solve_eikonal(grid, goal, speed.detach().cpu().numpy(), blocked=blocked, config=config,
                                device=device)
            pts = points.detach().cpu().numpy().astype(np.float64)
            t, grad_t = sample_time(sol, pts)
            ctx.solution, ctx.points, ctx.grad_t = sol, pts, grad_t
            return torch.as_tensor(t, dtype=speed.dtype, device=speed.device)

        @staticmethod
        def backward(ctx, grad_out):
            # grad_out may be an expanded view with zero strides: make it a plain array.
            w = grad_out.detach().contiguous().cpu().numpy().astype(np.float64)
            grad_speed = grad_points = None
            if ctx.needs_input_grad[0]:
                gs = point_speed_gradient(ctx.solution, ctx.points, w)
                grad_speed = torch.as_tensor(gs, dtype=grad_out.dtype, device=grad_out.device)
            if ctx.needs_input_grad[1]:
                grad_points = torch.as_tensor(w[:, None] * ctx.grad_t, dtype=grad_out.dtype, device=grad_out.device)
            return grad_speed, grad_points, None

    return EikonalTimeAtPoints


def eikonal_time_at_points(speed, grid, goal, points, *, blocked=None, config: EikonalConfig | None = None):
    """Differentiable ``T`` [s] at ``points`` for a torch speed grid: a ``torch.Tensor [Q]``.

    Args:
        speed: ``torch.Tensor [ny, nx]`` speed [m/s]; gradients flow back to it through the adjoint.
        grid: the scene grid (obstacles, resolution, origin).
        goal: goal point(s) [m].
        points: ``torch.Tensor`` or array ``[Q, 2]`` world points [m]; a tensor that requires grad gets
            ``dT/dx = grad T`` (the interpolant's gradient, see :func:`sample_time`).
        blocked: optional extra blocked mask (see :func:`solve_eikonal`).
        config: solver settings; default ``EikonalConfig(order=1)``, the differentiable scheme (see the module
            docstring).

    The solve runs on the Warp device matching ``speed.device``. Points outside the reached region give
    ``T = inf`` and no gradient.
    """
    import torch

    if not isinstance(speed, torch.Tensor):
        raise ArgumentError(f"speed must be a torch.Tensor [ny, nx], got {type(speed).__name__}")
    if not isinstance(points, torch.Tensor):
        points = torch.as_tensor(as_points(points), dtype=speed.dtype, device=speed.device)
    config = EikonalConfig(order=1) if config is None else config
    return _time_at_points_function().apply(speed, points, (grid, goal, blocked, config))
