"""Picture of a solved time field: ``T`` as colour with iso-time contours, obstacles dark, unknown grey."""

from __future__ import annotations

import numpy as np

from ..io import save_figure
from ..scenes.grid import OBSTACLE, UNKNOWN
from .solver import EikonalSolution


def save_time_field_png(solution: EikonalSolution, dest, *, paths=(), title: str | None = None) -> None:
    """Write a PNG of ``solution.T`` [s] to ``dest`` (atomically), with the goals and optional ``paths``
    (sequences of ``[M, 2]`` world points) drawn on top."""
    from ..io import new_figure

    grid = solution.grid
    T = solution.T
    ny, nx = grid.shape
    x0, y0 = grid.origin
    extent = (x0, x0 + nx * grid.resolution, y0, y0 + ny * grid.resolution)
    fig, ax = new_figure(figsize=(7, 7 * ny / max(nx, 1) + 0.5))
    shown = np.ma.masked_invalid(np.where(np.isfinite(T), T, np.nan))
    im = ax.imshow(shown, origin="lower", extent=extent, cmap="viridis", interpolation="nearest")
    walls = np.zeros((ny, nx, 4))
    walls[grid.occupancy == OBSTACLE] = (0.1, 0.1, 0.12, 1.0)
    walls[grid.occupancy == UNKNOWN] = (0.6, 0.6, 0.6, 1.0)
    ax.imshow(walls, origin="lower", extent=extent, interpolation="nearest")
    if np.isfinite(T).any():
        xs, ys = grid.cell_centers()
        ax.contour(xs, ys, shown, levels=12, colors="white", linewidths=0.5, alpha=0.7)
    for p in paths:
        p = np.asarray(p)
        ax.plot(p[:, 0], p[:, 1], color="tab:red", linewidth=1.5)
    ax.plot(solution.goals[:, 0], solution.goals[:, 1], "*", color="tab:red", markersize=12)
    fig.colorbar(im, ax=ax, label="arrival time T [s]", shrink=0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "Eikonal arrival time")
    save_figure(fig, dest)
