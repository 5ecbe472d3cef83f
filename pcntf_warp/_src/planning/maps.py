"""The map each robot plans and executes on: the scene's grid (``--map known``) or its own map built online from its
depth camera (``--map online``, the paper's open-world setting).

Both give, per robot, what the planner reads:

- ``planning_grid(i)``: the grid the fields are solved and trained on. Online: the robot's
  :class:`~pcntf_warp._src.fields.online.OnlineMap` with unknown space free (``optimistic_grid``: every method
  plans through unknown space as free ground at the clearance speed of the observed obstacles; unseen ground is the
  map's default material, the first of the scene's material table);
- ``blocked(i)``: the cells the robot's centre may not enter on that grid (footprint-inflated observed obstacles;
  online, never the goal's cell: the task says the goal is free, and a depth return one cell off beside it must not
  make it unreachable on the robot's map);
- ``unsafe_plan(idx)`` / ``unsafe_exec(idx)``: the masks of the candidates' feasibility (observed obstacles,
  inflated by the footprint and the cost margin; unknown space allowed) and of the projection (observed
  obstacles and unknown space under the footprint: the projection executes only into observed free space);
- ``version[i]``: a counter that moves when robot ``i``'s map changes (occupancy or ground classes), so that a field
  is re-solved on the new map.

Online, every replanning cycle integrates each running robot's newest RGB-D frame at its pose (the ``map`` stage of
the latency); the disc of ``footprint_radius + projection margin + 2 cells`` under the robot is assumed free
(:class:`~pcntf_warp._src.fields.online.OnlineMapConfig` ``robot_radius``: the robot stands there, and without it
the emergency stop would hold a robot whose sides it has not seen; an obstacle the camera sees there later is an
obstacle at its first hit). The camera looks forward only, so the planner does not reverse on an online map (its
reversing candidates are infeasible): the disc is re-assumed at every pose, and backing up would creep into space
nobody observed.
"""

from __future__ import annotations

import numpy as np

from ..scenes.grid import FREE

#: Cells beyond the footprint and the projection margin that an online map marks free under the robot.
NEAR_FIELD_CELLS = 2


class KnownMaps:
    """Every robot plans and executes on the scene's grid (nothing changes during an episode)."""

    online = False

    def __init__(self, grid, robot, goals, cost_margin: float, projection_margin: float):
        from ..eikonal.speed import footprint_blocked
        from .projection import unsafe_mask

        self.grid = grid
        self._blocked = footprint_blocked(grid, robot.footprint_radius)
        self._plan = unsafe_mask(grid, robot.footprint_radius, cost_margin)
        self._exec = unsafe_mask(grid, robot.footprint_radius, projection_margin)
        self.version = np.zeros(len(goals), np.int64)

    def observe(self, idx, poses, rgbd) -> None:
        """Nothing to learn: the map is known."""

    def planning_grid(self, i: int):
        """The scene's grid."""
        return self.grid

    def blocked(self, i: int) -> np.ndarray:
        """``[ny, nx]``: the free cells within the footprint of an obstacle."""
        return self._blocked

    def unsafe_plan(self, idx) -> np.ndarray:
        """``[ny, nx]`` (the same mask for every robot)."""
        return self._plan

    def unsafe_exec(self, idx) -> np.ndarray:
        """``[ny, nx]`` (the same mask for every robot)."""
        return self._exec

    def known_fraction(self, i: int) -> float:
        return 1.0


class OnlineMaps:
    """One :class:`~pcntf_warp._src.fields.online.OnlineMap` per robot, started empty (see the module docstring)."""

    online = True

    def __init__(self, grid, robot, goals, camera, cost_margin: float, projection_margin: float):
        from ..fields.online import OnlineMap, OnlineMapConfig

        self.robot, self.n = robot, len(goals)
        self.goal_cells = grid.cell_of(np.asarray(goals, np.float64))  # [n, 2] (ix, iy)
        self.cost_margin, self.projection_margin = float(cost_margin), float(projection_margin)
        near = robot.footprint_radius + self.projection_margin + NEAR_FIELD_CELLS * grid.resolution
        config = OnlineMapConfig(robot_radius=near)
        self.maps = [OnlineMap.like(grid, camera=camera, config=config) for _ in range(self.n)]
        self.version = np.zeros(self.n, np.int64)
        self._derived: list[dict | None] = [None] * self.n
        for i in range(self.n):
            self._update(i)

    def observe(self, idx, poses, rgbd) -> None:
        """Integrate the newest frame ``rgbd [len(idx), 4, H, W]`` (RGB in [0, 1], depth [m]) of robots ``idx`` taken
        at ``poses [len(idx), 3]``."""
        for j, i in enumerate(idx):
            m = self.maps[i]
            revision = m.revision
            m.integrate(poses[j : j + 1], rgbd[j : j + 1, 3], rgbd[j : j + 1, :3])
            if m.revision != revision:
                self._update(i)

    def _update(self, i: int) -> None:
        from ..eikonal.speed import footprint_blocked
        from ..fields.active import optimistic_grid
        from .projection import unsafe_mask

        seen = self.maps[i].to_grid()
        plan = optimistic_grid(seen)
        ix, iy = self.goal_cells[i]
        plan.occupancy[iy, ix] = FREE
        r = self.robot.footprint_radius
        blocked = footprint_blocked(plan, r)
        blocked[iy, ix] = False
        self._derived[i] = dict(plan=plan, blocked=blocked,
                                unsafe_plan=unsafe_mask(plan, r, self.cost_margin),
                                unsafe_exec=unsafe_mask(seen, r, self.projection_margin))
        self.version[i] += 1

    def planning_grid(self, i: int):
        """Robot ``i``'s map with unknown space free (see the module docstring)."""
        return self._derived[i]["plan"]

    def blocked(self, i: int) -> np.ndarray:
        """``[ny, nx]``: the cells of that grid within the footprint of an observed obstacle, the goal's excepted."""
        return self._derived[i]["blocked"]

    def unsafe_plan(self, idx) -> np.ndarray:
        """``[len(idx), ny, nx]``, one mask per robot."""
        return np.stack([self._derived[i]["unsafe_plan"] for i in idx])

    def unsafe_exec(self, idx) -> np.ndarray:
        """``[len(idx), ny, nx]``, one mask per robot."""
        return np.stack([self._derived[i]["unsafe_exec"] for i in idx])

    def known_fraction(self, i: int) -> float:
        """The fraction of the map's cells robot ``i`` has observed."""
        return self.maps[i].known_fraction()
