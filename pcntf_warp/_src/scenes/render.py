"""Top-down PNG pictures of scenes: ground materials, obstacles, unknown space, episodes, and optional paths."""

from __future__ import annotations

import numpy as np

from .grid import OBSTACLE, UNKNOWN


def scene_image(grid) -> np.ndarray:
    """``[ny, nx, 3]`` RGB picture of a raster: material colours, obstacles dark grey, unknown space black."""
    from .grid import ground_colors

    img = ground_colors(grid).copy()
    img[grid.occupancy == OBSTACLE] = (0.25, 0.25, 0.28)
    img[grid.occupancy == UNKNOWN] = (0.0, 0.0, 0.0)
    return img


def plot_scene(scene, ax=None, episodes: bool = True, title: str | None = None):
    """Draw a loaded scene on a matplotlib axis (created if ``None``) and return the axis."""
    from matplotlib.patches import Patch

    from ..io import new_figure

    grid = scene.grid
    if ax is None:
        w, h = grid.size
        _, ax = new_figure(figsize=(min(12, 2 + 0.6 * w), min(12, 1 + 0.6 * h)))
    x0, y0 = grid.origin
    w, h = grid.size
    ax.imshow(scene_image(grid), origin="lower", extent=(x0, x0 + w, y0, y0 + h), interpolation="nearest")
    if episodes:
        for i, ep in enumerate(scene.episodes):
            sx, sy, yaw = ep.start
            ax.annotate("", xy=(sx + 0.4 * np.cos(yaw), sy + 0.4 * np.sin(yaw)), xytext=(sx, sy),
                        arrowprops=dict(arrowstyle="->", color="tab:blue", lw=1.2))
            ax.plot([sx], [sy], "o", color="tab:blue", ms=4)
            ax.plot([ep.goal[0]], [ep.goal[1]], "*", color="tab:red", ms=9)
            ax.text(sx, sy, f" {i}", color="tab:blue", fontsize=7)
    used = sorted({int(m) for m in np.unique(grid.material) if m >= 0})
    handles = [Patch(color=grid.materials[i].color, label=grid.materials[i].name) for i in used]
    handles.append(Patch(color=(0.25, 0.25, 0.28), label="obstacle"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(title or f"{scene.suite} seed {scene.seed}: {scene.description}", fontsize=9)
    return ax


def render_scene_png(scene, dest, title: str | None = None) -> None:
    """Write a top-down PNG of ``scene`` to ``dest`` (atomically)."""
    from ..io import save_figure

    ax = plot_scene(scene, title=title)
    save_figure(ax.figure, dest)
