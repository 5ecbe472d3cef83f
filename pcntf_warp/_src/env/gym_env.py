"""``NavEnv``: one robot navigating to a goal in a USD scene, as a ``gymnasium.Env`` over :class:`NavVectorEnv`.

``reset(seed=..., options={"start": (x, y, yaw), "goal": (x, y), "regime": Regime})``: without a start and goal the
episode is drawn from the scene's free space with :func:`sample_queries` (reachable, at least ``min_distance`` [m]
apart), the regime is the environment's. Observations and ``info`` as in :mod:`.vector` (without the batch axis);
actions ``(v, omega)`` [m/s, rad/s] inside the robot's limits (reverse down to ``-0.4 max_speed``).
"""

from __future__ import annotations

import numpy as np

from ..errors import ArgumentError
from .vector import EnvConfig, NavVectorEnv, Regime, history_for

#: Reverse speed limit as a fraction of ``max_speed`` (the datasets' exploration policy and the planner's).
REVERSE_FRACTION = 0.4


def sample_queries(scene, count: int, rng: np.random.Generator, min_distance: float = 2.0,
                   clearance: float = 0.1) -> list[tuple[tuple[float, float, float], tuple[float, float]]]:
    """``count`` (start pose, goal) pairs in one reachable component of ``scene``'s free space (cells at least
    ``footprint_radius + clearance`` [m] from obstacles), ``min_distance`` [m] apart in a straight line, with the
    start heading uniform."""
    from ..scenes.suites import reachable_components

    g = scene.grid
    labels = reachable_components(g, scene.robot.footprint_radius + clearance)
    xs, ys = g.cell_centers()
    iy, ix = np.nonzero(labels >= 0)
    if len(iy) == 0:
        raise ArgumentError("the scene has no free space wide enough for the robot")
    pts, lab = np.stack([xs[ix], ys[iy]], 1), labels[iy, ix]
    out = []
    for _ in range(200 * count):
        if len(out) == count:
            break
        s, t = rng.integers(len(pts), size=2)
        if lab[s] != lab[t] or np.hypot(*(pts[s] - pts[t])) < min_distance:
            continue
        out.append(((float(pts[s, 0]), float(pts[s, 1]), float(rng.uniform(-np.pi, np.pi))),
                    (float(pts[t, 0]), float(pts[t, 1]))))
    if len(out) < count:
        raise ArgumentError(f"found only {len(out)} of {count} start-goal pairs >= {min_distance} m apart")
    return out


def _gym():
    try:
        import gymnasium
    except ImportError as exc:  # pragma: no cover - gymnasium is a dependency
        raise ImportError("NavEnv needs gymnasium (pip install gymnasium)") from exc
    return gymnasium


class NavEnv(_gym().Env):
    """One robot, one goal, one regime; see the module docstring. ``scene``: a loaded scene or a USD path."""

    metadata = {"render_modes": []}

    def __init__(self, scene, regime: Regime = Regime(), config: EnvConfig = EnvConfig(),
                 min_distance: float = 2.0):
        spaces = _gym().spaces
        if isinstance(scene, (str, bytes)) or hasattr(scene, "__fspath__"):
            from ..scenes.loader import load_scene

            scene = load_scene(scene)
        self.scene, self.regime, self.min_distance = scene, regime, float(min_distance)
        dt = 0.1
        config = EnvConfig(**{**config.__dict__, "history": max(config.history, history_for([regime.actuation_delay],
                                                                                            dt))})
        self._vec = NavVectorEnv([scene], config)
        r = scene.robot
        cam = config.camera_config()
        lo = np.array([-REVERSE_FRACTION * r.max_speed, -r.max_yaw_rate], np.float32)
        hi = np.array([r.max_speed, r.max_yaw_rate], np.float32)
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        inf = np.float32(np.inf)
        obs = dict(imu=spaces.Box(-inf, inf, (5,), np.float32), prev_command=spaces.Box(lo, hi, dtype=np.float32),
                   pose=spaces.Box(-inf, inf, (3,), np.float32), goal=spaces.Box(-inf, inf, (2,), np.float32))
        if config.render:
            obs["rgb"] = spaces.Box(0, 255, (3, cam.height, cam.width), np.uint8)
            obs["depth"] = spaces.Box(0.0, np.float32(cam.max_range * 2), (cam.height, cam.width), np.float32)
        self.observation_space = spaces.Dict(obs)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"start", "goal", "regime"}
        if unknown:
            raise ArgumentError(f"NavEnv.reset options: unknown keys {sorted(unknown)}; use start, goal, regime")
        if ("start" in options) != ("goal" in options):
            raise ArgumentError("NavEnv.reset options need both 'start' and 'goal', or neither")
        if "start" in options:
            start, goal = tuple(options["start"]), tuple(options["goal"])
            check_query(self.scene, start, goal)
        else:
            start, goal = sample_queries(self.scene, 1, self.np_random, self.min_distance)[0]
        regime = options.get("regime", self.regime)
        if history_for([regime.actuation_delay], self._vec.sim.dt) > self._vec.config.history:
            raise ArgumentError(f"regime delay {regime.actuation_delay} s exceeds the environment's command "
                                f"history ({self._vec.config.history} steps); build NavEnv with that regime")
        self.start, self.goal, self.current_regime = start, goal, regime
        env_seed = int(self.np_random.integers(2**31))
        obs = self._vec.reset([start], regime.params(self.scene.robot)[None], 0, [goal], seed=env_seed)
        return self._single(obs), {"start": start, "goal": goal, "regime": regime.vector()}

    def step(self, action):
        a = np.asarray(action, np.float32).reshape(2)
        if not self.action_space.contains(a):
            raise ArgumentError(f"action {a.tolist()} outside the robot's limits "
                                f"[{self.action_space.low.tolist()}, {self.action_space.high.tolist()}]")
        obs, reward, term, trunc, info = self._vec.step(a[None])
        info = {k: (v[0] if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        return self._single(obs), float(reward[0]), bool(term[0]), bool(trunc[0]), info

    @staticmethod
    def _single(obs: dict) -> dict:
        return {k: v[0] for k, v in obs.items()}


def check_query(scene, start, goal) -> None:
    """Raise a clear error unless ``start`` (x, y, yaw) and ``goal`` (x, y) lie in the scene's free space with
    room for the robot and the goal is reachable from the start."""
    from ..eikonal.speed import footprint_blocked

    g, r = scene.grid, scene.robot.footprint_radius
    if len(start) != 3 or len(goal) != 2 or not np.isfinite([*start, *goal]).all():
        raise ArgumentError(f"a query needs a finite start (x, y, yaw) and goal (x, y), got {start}, {goal}")
    blocked = footprint_blocked(g, r)
    for what, p in (("start", start), ("goal", goal)):
        cell = g.cell_of(np.asarray(p[:2], np.float64)[None])[0]
        ix, iy = int(cell[0]), int(cell[1])
        inside = 0 <= iy < g.shape[0] and 0 <= ix < g.shape[1]
        if not inside or blocked[iy, ix]:
            raise ArgumentError(f"{what} {tuple(round(float(v), 3) for v in p[:2])} is outside the scene or "
                                f"within the robot's footprint radius ({r} m) of an obstacle")
    from ..eikonal.query import geodesic_length

    if not np.isfinite(geodesic_length(g, start[:2], goal, footprint_radius=r)):
        raise ArgumentError(f"goal {tuple(goal)} is unreachable from start {tuple(start[:2])} for the robot's "
                            f"footprint ({r} m)")
