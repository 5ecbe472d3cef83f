"""Grid Eikonal solver: the ground truth of time-to-go, ``S(x) |grad T(x)| = 1`` with ``T(goal) = 0``.

Solve on a scene grid from a goal point or set, with any speed grid (``unit_speed``, ``geometric_speed``, or a
physics-conditioned ``s_eff``); query ``T`` and ``grad T`` at arbitrary points; extract paths; measure
geodesic lengths (SPL); evaluate the shared Eikonal residual; differentiate ``T`` with respect to the speed
grid (adjoint, also as a torch autograd function).

Conventions: arrays ``[iy, ix]`` as in :class:`~pcntf_warp._src.scenes.grid.SceneGrid`, SI units (m, s,
m/s), unreachable cells ``T = inf``.

Example::

    from pcntf_warp.eikonal import solve_eikonal, geometric_speed, sample_time, extract_path
    sol = solve_eikonal(scene.grid, goal=(4.0, 2.5), speed=geometric_speed(scene.grid, robot.footprint_radius))
    t, grad_t = sample_time(sol, [[1.0, 1.0]])
    path = extract_path(sol, (1.0, 1.0))
"""

from ._src.eikonal.adjoint import eikonal_time_at_points, point_speed_gradient, speed_gradient
from ._src.eikonal.plot import save_time_field_png
from ._src.eikonal.query import Path, extract_path, extract_paths, geodesic_length, sample_time, splat_time_weights
from ._src.eikonal.residual import eikonal_residual, field_residual, grid_residual, residual_points, speed_at
from ._src.eikonal.solver import EikonalConfig, EikonalSolution, SolveStats, solve_eikonal
from ._src.eikonal.speed import check_speed, footprint_blocked, geometric_speed, passable_mask, unit_speed

__all__ = [
    "EikonalConfig",
    "EikonalSolution",
    "Path",
    "SolveStats",
    "check_speed",
    "eikonal_residual",
    "eikonal_time_at_points",
    "extract_path",
    "extract_paths",
    "field_residual",
    "footprint_blocked",
    "geodesic_length",
    "geometric_speed",
    "grid_residual",
    "passable_mask",
    "point_speed_gradient",
    "residual_points",
    "sample_time",
    "save_time_field_png",
    "solve_eikonal",
    "speed_at",
    "speed_gradient",
    "splat_time_weights",
    "unit_speed",
]
