"""Time-to-go ``T(x, g)`` for the planner: the grid solver's field or a neural time field, per robot of a batch.

- :class:`GridTimeToGo`: the grid Eikonal solve for each robot's goal under a speed grid (the clearance speed
  ``s_geo``, the decoded ``s_eff``, or the simulator's true envelope ``s*`` for the oracle), re-solved when the
  planner asks (``PlannerConfig.resolve_change``); queried bilinearly (``sample_time``).
- :class:`NeuralTimeToGo`: a :class:`~pcntf_warp._src.fields.model.TimeField` (one network per scene, any goal)
  queried in one batched call; :meth:`NeuralTimeToGo.condition` moves a per-robot copy to a new speed (the decoded
  physics condition) within a step budget: the NTFields Eikonal loss under that speed plus the grid solver's
  ``log T`` for the robot's goal, as :class:`~pcntf_warp._src.fields.active.ActiveField` does for new geometry.
  With ``resolve_landmarks`` (the planner's default) a landmark field's landmark arrival times are first re-solved
  under that speed, so that its bound ``U`` and its inputs describe the new speed. The fine-tuning stays needed:
  the re-solve alone leaves the bound's local minima at the landmarks, which the network learned to correct under
  the clearance speed only, and robots stalled there (README, "Navigation"). With ``route`` (a
  :class:`~pcntf_warp._src.fields.route.RouteConfig`; ``--route``) it returns the time to go along the field's
  bidirectional route instead of ``T(x, g)`` (:mod:`pcntf_warp._src.fields.route`): :meth:`NeuralTimeToGo.follow`
  keeps each robot's route, descended anew when its field or map changed or the robot strayed from it. After a
  change of the field's speed the robot keeps the route it has (timed under the new speed) unless the new descent
  is quicker by more than ``RouteConfig.keep_margin`` or the old route no longer serves
  (:func:`~pcntf_warp._src.fields.route.choose_route`).

Both return ``T [E, M]`` [s] (``inf`` where unreachable) and ``grad T [E, M, 2]`` [s/m] at points ``[E, M, 2]``.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from ..errors import ArgumentError
from .projection import cells_hit


class GridTimeToGo:
    """Grid-solver fields for the goals of a batch (``grid``: the map planned on; ``blocked``: the cells the
    robot's centre may not enter)."""

    kind = "grid"

    def __init__(self, grid, blocked: np.ndarray, goals: np.ndarray, speed: np.ndarray | list):
        self.goals = np.asarray(goals, np.float64)
        # per robot: the map its field is solved on (an online map changes it, set_geometry)
        self.grids, self.blockeds = [grid] * len(self.goals), [blocked] * len(self.goals)
        self.solutions = [None] * len(self.goals)
        self.speeds = [None] * len(self.goals)
        self.set_speed(speed)

    def set_geometry(self, i: int, grid, blocked: np.ndarray) -> None:
        """Robot ``i``'s field is solved on ``grid`` with the centre kept out of ``blocked`` from its next solve on."""
        self.grids[i], self.blockeds[i] = grid, blocked

    def set_speed(self, speed, robots=None) -> None:
        """Re-solve robots ``robots`` (default all) under ``speed``: one ``[ny, nx]`` grid for all of them, or a
        list of grids, one per robot of ``robots``."""
        from ..eikonal.solver import EikonalConfig, solve_eikonal

        robots = list(range(len(self.goals)) if robots is None else robots)
        grids = speed if isinstance(speed, list) else [speed] * len(robots)
        for i, s in zip(robots, grids):
            self.speeds[i] = np.asarray(s, np.float32)
            self.solutions[i] = solve_eikonal(self.grids[i], tuple(self.goals[i]), self.speeds[i],
                                              blocked=self.blockeds[i], config=EikonalConfig(order=2))

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.query_subset(np.arange(len(self.goals)), points)

    def query_subset(self, idx, points: np.ndarray, grad: bool = True,
                     along_route: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """``T, grad T`` of robots ``idx`` at their points ``[len(idx), M, 2]`` (the bilinear sample gives both;
        ``grad`` and ``along_route`` are accepted for the interface of :meth:`NeuralTimeToGo.query_subset`: a grid
        field is descended directly)."""
        from ..eikonal.query import sample_time

        e, m = points.shape[:2]
        t, g = np.empty((e, m)), np.empty((e, m, 2))
        for j, i in enumerate(idx):
            t[j], g[j] = sample_time(self.solutions[i], points[j])
        return t, g

    def set_speed_subset(self, idx, speeds, steps: int = 0, seed: int = 0, solve=None) -> list[dict]:
        """Re-solve robots ``idx`` under their new speeds; ``solve`` (one bool per robot, default all): the robots
        to re-solve, the others keep their speed and solution (``steps`` is a neural field's budget; unused)."""
        solve = [True] * len(idx) if solve is None else list(solve)
        robots = [i for i, do in zip(idx, solve) if do]
        if robots:
            self.set_speed([s for s, do in zip(speeds, solve) if do], robots=robots)
        return [{"steps": 0, "solved": bool(do)} for do in solve]


class NeuralTimeToGo:
    """A neural time field for the goals of a batch; robots share the scene's network until
    :meth:`condition` gives one its own copy."""

    kind = "neural"

    def __init__(self, model, grid, blocked: np.ndarray, goals: np.ndarray, speed=None,
                 resolve_landmarks: bool = False, route=None):
        if resolve_landmarks and not model.uses_landmarks:
            raise ArgumentError(f"resolve_landmarks needs a landmark field, got the {model.config.encoding!r} "
                                "encoding")
        self.base = model.eval()
        self.goals = np.asarray(goals, np.float64)
        self.grids, self.blockeds = [grid] * len(self.goals), [blocked] * len(self.goals)
        self.models = [self.base] * len(self.goals)
        # the landmarks re-solved under each new speed (None: the network's own, solved under the training speed)
        self.sources = model.landmark_sources(grid.free) if resolve_landmarks else None
        self.speeds = [None if speed is None else np.asarray(speed, np.float32)] * len(self.goals)
        # route following (a RouteConfig, or None: T(x, g) itself): each robot's route, descended when first needed
        # and again once its field changed or the robot strayed from it
        from ..fields.route import RouteConfig

        if route is not None and not isinstance(route, RouteConfig):
            raise ArgumentError(f"route must be a RouteConfig or None, got {type(route).__name__}")
        if route is not None and speed is None:
            raise ArgumentError("route following needs the field's speed grid: give NeuralTimeToGo(speed=...)")
        self.route = route
        self.routes = [None] * len(self.goals)
        self.descents = np.zeros(len(self.goals), np.int64)
        self.unmet = np.zeros(len(self.goals), np.int64)  # descents whose two ends did not meet
        self.kept = np.zeros(len(self.goals), np.int64)  # descents after a speed change that left the route as it was
        self.landmark_routes = np.zeros(len(self.goals), np.int64)  # unmet descents replaced by a landmark route
        self.speed_changed = np.zeros(len(self.goals), bool)  # since the route was chosen

    def follow(self, idx, poses: np.ndarray) -> None:
        """Advance robots ``idx``'s routes to their ``poses [len(idx), >=2]`` [m]; descend a route anew
        (:func:`~pcntf_warp._src.fields.route.follow_route`, from the pose to the goal) where there is none yet,
        its map changed (:meth:`set_geometry`), the robot is more than ``RouteConfig.stray`` from it, or no
        waypoint is in reach. After a change of the field's speed (:meth:`condition`) a route is descended on the
        new field and the robot keeps the one it has, timed under the new speed, unless
        :func:`~pcntf_warp._src.fields.route.choose_route` takes the new one. ``descents`` counts every descent,
        ``unmet`` those whose ends did not meet (kept or not), ``landmark_routes`` those of them replaced by a landmark
        route (``RouteConfig.landmark_fallback``), ``kept`` those that left the robot on its route."""
        from ..fields.route import choose_route, follow_route

        if len(idx) != len(poses):
            raise ArgumentError(f"follow needs one pose per robot, got {len(poses)} poses for {len(idx)} robots")
        for j, i in enumerate(idx):
            old = self.routes[i]
            args = (self.grids[i], self.speeds[i], self.blockeds[i])
            if self.speed_changed[i]:
                new = follow_route(self.models[i], *args, poses[j], self.goals[i], self.route)
                self.routes[i] = choose_route(old, new, poses[j], *args, self.route)
                self.kept[i] += self.routes[i] is not new
                self.speed_changed[i] = False
            else:
                new = self.routes[i] = follow_route(self.models[i], *args, poses[j], self.goals[i], self.route, old)
            if new is not old:
                self.descents[i] += 1
                self.unmet[i] += not new.met or new.via is not None
                self.landmark_routes[i] += new.via is not None

    def set_geometry(self, i: int, grid, blocked: np.ndarray) -> None:
        """Robot ``i``'s field describes ``grid`` (its free cells are where :meth:`condition` trains, its landmarks
        are solved on it) with the centre kept out of ``blocked``, from the next query on (its route is descended
        again)."""
        self.grids[i], self.blockeds[i] = grid, blocked
        self.routes[i] = None
        self.speed_changed[i] = False

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.query_subset(np.arange(len(self.goals)), points)

    def query_subset(self, idx, points: np.ndarray, grad: bool = True,
                     along_route: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """``T, grad T`` of robots ``idx`` at their points ``[len(idx), M, 2]`` (one network call per distinct
        network); ``grad=False``: ``T`` alone, without autograd (the candidates' terminal costs), and ``None``. With
        route following, the time to go along each robot's route, unless ``along_route`` is false: then the field's
        own ``T(x, g)`` (what the episode's Eikonal residual measures); a robot whose route's two ends did not meet
        (joined by a straight segment that may cross a wall) gets the field's own ``T(x, g)`` too."""
        e, m = points.shape[:2]
        t = np.empty((e, m))
        g = np.empty((e, m, 2)) if grad else None
        plain = np.ones(e, bool)
        if self.route is not None and along_route:
            for j, i in enumerate(idx):
                if self.routes[i] is None or self.speed_changed[i]:
                    what = " on its new speed" if self.speed_changed[i] else ""
                    raise ArgumentError(f"robot {i} has no route yet{what}: call follow() with its pose first")
                if self.routes[i].met:
                    plain[j] = False
                    t[j], gj = self._route_query(i, points[j], grad)
                    if grad:
                        g[j] = gj
        groups: dict[int, list[int]] = {}
        for j, i in enumerate(idx):
            if plain[j]:
                groups.setdefault(id(self.models[i]), []).append(j)
        for rows in groups.values():
            rows = np.asarray(rows)
            model = self.models[idx[rows[0]]]
            xs = torch.as_tensor(points[rows].reshape(-1, 2), dtype=torch.float32)
            goals = self.goals[np.asarray(idx)[rows]]
            # one robot: its goal [1, 2] broadcasts and is embedded once, not once per point
            xg = torch.as_tensor(goals if len(rows) == 1 else np.repeat(goals, m, 0), dtype=torch.float32)
            if grad:
                tt, gs, _ = model.time_and_grad(xs, xg, goal_grad=False)
                g[rows] = gs.detach().numpy().reshape(len(rows), m, 2)
            else:
                with torch.no_grad():
                    tt = model(xs, xg)
            t[rows] = tt.detach().numpy().reshape(len(rows), m)
        return self._walls(idx, points, t), g

    def _walls(self, idx, points: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``t`` with the points robots ``idx``'s centres cannot occupy unreachable (the network has no notion of
        walls)."""
        for j, i in enumerate(idx):
            t[j, cells_hit(self.blockeds[i], self.grids[i], points[j])] = np.inf
        return t

    def _route_query(self, i: int, points: np.ndarray, grad: bool):
        """``T_route [M]`` [s] and its gradient ``[M, 2]`` [s/m] (or None) of robot ``i`` at ``points [M, 2]``
        (:func:`~pcntf_warp._src.fields.route.route_time`)."""
        from ..fields.route import route_time

        return route_time(self.routes[i], points, self.grids[i], self.speeds[i], self.blockeds[i], self.route, grad)

    def set_speed_subset(self, idx, speeds, steps: int, seed: int = 0, solve=None) -> list[dict]:
        """:meth:`condition` robots ``idx`` on their new speeds; ``solve`` (one bool per robot, default all):
        whether to re-solve each one's landmarks."""
        solve = [True] * len(idx) if solve is None else list(solve)
        return [self.condition(i, s, steps, seed=seed, solve=do) for i, s, do in zip(idx, speeds, solve)]

    def condition(self, i: int, speed: np.ndarray, steps: int, batch: int = 512, lr: float = 5e-4,
                  seed: int = 0, solve: bool = True) -> dict:
        """Move robot ``i``'s field to ``speed [ny, nx]`` [m/s]: with ``resolve_landmarks`` and ``solve``, re-solve
        its landmarks under it (without ``solve`` they stay those of the last re-solve); then ``steps`` gradient
        steps (see the module docstring); returns ``{"steps", "landmarks", "solved", "eikonal", "data"}``
        (``landmarks``: how many were re-solved)."""
        from ..eikonal.query import sample_time
        from ..eikonal.solver import EikonalConfig, solve_eikonal
        from ..fields.train import ntf_speed_loss, resolve_landmark_times

        speed = np.asarray(speed, np.float32)
        resolve = self.sources is not None and solve
        rec = {"steps": 0, "landmarks": 0, "solved": resolve}
        if steps <= 0 and not resolve:  # nothing moves the field: it keeps describing its speed
            return rec
        self.speeds[i] = speed
        self.speed_changed[i] = self.routes[i] is not None  # the field changes: follow() descends a route on it
        if self.models[i] is self.base:
            self.models[i] = copy.deepcopy(self.base)
        model = self.models[i]
        if resolve:
            resolve_landmark_times(model, self.grids[i], speed, sources_on(self.grids[i], self.sources))
            rec["landmarks"] = len(self.sources)
        if steps <= 0:
            return rec
        rng = np.random.default_rng([seed, i])
        grid, blocked = self.grids[i], self.blockeds[i]
        free = np.argwhere(grid.free & ~blocked)
        h, o = grid.resolution, grid.origin
        cells = free[rng.integers(0, len(free), size=steps * batch)]
        pts = np.stack([o[0] + (cells[:, 1] + rng.random(len(cells))) * h,
                        o[1] + (cells[:, 0] + rng.random(len(cells))) * h], 1)
        s_pts = grid.sample(speed, pts)
        sol = solve_eikonal(grid, tuple(self.goals[i]), speed, blocked=blocked, config=EikonalConfig(order=2))
        t_sup, _ = sample_time(sol, pts)
        far = np.linalg.norm(pts - self.goals[i], axis=1) > 2 * h
        ok = np.isfinite(t_sup) & (t_sup > 0) & far
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        f32 = dict(dtype=torch.float32)
        g = torch.as_tensor(self.goals[i][None], **f32)
        model.train()
        for k in range(steps):
            sl = slice(k * batch, (k + 1) * batch)
            x = torch.as_tensor(pts[sl], **f32)
            t, grad, _ = model.time_and_grad(x, g.expand(len(x), 2), create_graph=True)
            eik = ntf_speed_loss(grad, torch.as_tensor(s_pts[sl], **f32)).mean()
            m = torch.as_tensor(ok[sl])
            data = (torch.log(t[m].clamp_min(1e-6)) - torch.as_tensor(np.log(t_sup[sl][ok[sl]]), **f32)).pow(2).mean()
            loss = 0.1 * eik + data
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            rec.update(steps=k + 1, eikonal=float(eik.detach()), data=float(data.detach()))
        model.eval()
        return rec


def sources_on(grid, points: np.ndarray) -> np.ndarray:
    """``points [K, 2]`` [m] with every one whose cell is not free on ``grid`` (a landmark that an online map has
    since seen inside an obstacle) moved to the centre of the nearest free cell: the landmark bound stays a true
    upper bound on ``T`` whatever the source (the triangle inequality)."""
    points = np.asarray(points, np.float64)
    bad = cells_hit(~grid.free, grid, points)
    if not bad.any():
        return points
    c = grid.cell_of(points)
    free = np.argwhere(grid.free)  # (iy, ix)
    xs, ys = grid.cell_centers()
    out = points.copy()
    for k in np.nonzero(bad)[0]:
        iy, ix = free[np.argmin((free[:, 0] - c[k, 1]) ** 2 + (free[:, 1] - c[k, 0]) ** 2)]
        out[k] = (xs[ix], ys[iy])
    return out
