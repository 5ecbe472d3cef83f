"""The replanning cycle of PC-NTF and its baselines, for a batch of robots in one scene.

In the paper's order, every cycle (:meth:`Planner.act`):

1. query the time field at the current pose: the nominal descent direction ``-grad T``;
2. the shared candidate set (:mod:`.candidates`);
3. the method's predictor rolls every candidate out from the same history (:mod:`.predictors`);
4. each candidate costs ``T(x_hat_{t+H}, g) + dT_phys`` plus penalties (:func:`candidate_costs`) and, with
   ``CostConfig.heading > 0``, the turn from its terminal heading to the field's direction there
   (:func:`terminal_turn_time`); with route
   following (``PlannerConfig.route``, a neural field only) ``T`` is the time to go along the field's own
   bidirectional route (:mod:`pcntf_warp._src.fields.route`, descended in its own latency stage, ``route``), in
   steps 1 and 4 alike;
5. the first command of the cheapest feasible candidate passes the projection ``Pi_C`` (:mod:`.projection`).

The time field changes only with the decoded physics condition and, on an online map (:mod:`.maps`), with the
observed geometry: every ``condition_every`` cycles the method's speed (``s_eff`` decoded from the world model's
current context; online, also a fixed speed model's speed on the robot's current map) is applied to the field: a
neural field is fine-tuned under it (a bounded number of steps); the grid solve, of a grid field or of a landmark
field's landmark times, is redone when the robot's map changed or the decoded speed has moved by ``resolve_change``
or more since the last solve (:func:`speed_change`; 0: at every update). The decode and the update are their own
latency stage, ``field_update``; integrating the newest depth frame into an online map is the ``map`` stage. The
sampling-MPC baseline (``planner="cem"``) replaces steps 2-4 by cross-entropy search with the same model-evaluation
budget.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import ArgumentError
from ..fields.route import RouteConfig
from .candidates import CandidateConfig, CommandLimits, candidate_commands, wrap
from .maps import KnownMaps
from .predictors import History, Prediction
from .projection import ADMITTED, SLOWED, ProjectionConfig, cells_hit, project, projection_flags

#: The default ``PlannerConfig.resolve_change``: 5% of mean relative change of ``s_eff``. Against 0 (a solve at every
#: update) it halved the solves and the p95 latency, at the same success over 96 paired episodes (README,
#: "Re-solving only when s_eff moved").
RESOLVE_CHANGE = 0.05

#: The default ``PlannerConfig.ground_margin`` [m]: 3 cells of the benchmark scenes' 5 cm grids. On PC-NTF's terrain
#: suite it took success from 0.95 / 0.85 / 0.88 to 0.98 / 0.95 / 0.94 on three regime draws (``--seed 0 / 1 / 2``),
#: winning 23 episodes (20 of them payloads of 48-80 kg; the two traced had stood on a high-rolling patch's edge) and
#: losing 4; 0.10 m won fewer on the scene batch tried first (README, "A margin from slower ground").
GROUND_MARGIN = 0.15

#: Latency stages of a cycle, in order.
STAGES = ("map", "field_update", "route", "field_query", "candidates", "encode", "rollout", "decode", "cost",
          "projection")


@dataclass(frozen=True)
class CostConfig:
    """Weights of the candidate cost (each term in seconds of time-to-go)."""

    delay: float = 1.0  # x dT_phys [s]
    tracking: float = 0.5  # [s per m/s] of RMS tracking error
    speed_limit: float = 2.0  # [s per m/s] of predicted speed above the field's speed at the predicted position
    smoothness: float = 0.1  # [s per (m/s)^2] of change of the first command
    contact: float = 3.0  # [s] per unit contact probability
    slip: float = 1.0  # [s] per unit slip fraction
    margin: float = 0.0  # [m] beyond the footprint for the predicted poses to count as feasible
    # [s per s] of the turn on the spot, at the robot's largest yaw rate, from the predicted terminal heading to the
    # field's descent direction there (terminal_turn_time); 0 (the default: measured, README "The terminal
    # heading"): the terminal cost sees the position alone
    heading: float = 0.0

    def __post_init__(self):
        for name in ("delay", "tracking", "speed_limit", "smoothness", "contact", "slip", "margin", "heading"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ArgumentError(f"CostConfig.{name} must be a finite weight >= 0, got {v}")


@dataclass(frozen=True)
class PlannerConfig:
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    condition_every: int = 10  # cycles between physics-condition updates of the field
    # gradient steps of a neural field's update (after the landmark re-solve of NeuralTimeToGo's resolve_landmarks,
    # which may run alone with 0 steps; without it a field needs >= 1)
    condition_steps: int = 8
    # the smallest speed_change of the decoded s_eff since a robot's field was last solved (a grid field, a landmark
    # field's landmark times) that solves it again (0: every update; the first update of an episode always solves).
    # Fine-tuning runs at every update: gating it too stalled robots (README, "Re-solving only when s_eff moved")
    resolve_change: float = RESOLVE_CHANGE
    # a neural field's route following (pcntf_warp._src.fields.route): rank by the time to go along the field's
    # bidirectional route instead of T(x, g), whose forward descent stalls at the landmarks; None: T(x, g)
    route: RouteConfig | None = None
    # leave out of the ranking the candidates whose first command the projection would stop (its forward speed
    # zeroed), while it lets any feasible one move (as it is or slowed): a stopped candidate is not what the robot
    # executes. False: the projection alone reduces the pick; a robot then stood still, planning the same stopped
    # command every cycle (README, "Ranking what the projection lets move")
    skip_stopped: bool = True
    # [m] a physics speed (the decoded s_eff; the true s* of oracle, pcntf-truespeed) is solved on as the slowest
    # speed of the free cells within this distance (ground_margin_speed): a route keeps the robot's centre that far
    # from slower ground. 0: the speed as decoded, every figure before 2026-12-25's seventeenth session
    ground_margin: float = GROUND_MARGIN
    cem_iterations: int = 2
    cem_elites: int = 4
    seed: int = 0

    def __post_init__(self):
        if self.condition_every < 1:
            raise ArgumentError(f"PlannerConfig.condition_every must be >= 1 cycle, got {self.condition_every}")
        if self.route is not None and not isinstance(self.route, RouteConfig):
            raise ArgumentError(f"PlannerConfig.route must be a RouteConfig or None, got {type(self.route).__name__}")
        if not (np.isfinite(self.resolve_change) and self.resolve_change >= 0):
            raise ArgumentError(f"PlannerConfig.resolve_change must be a finite relative change >= 0, got "
                                f"{self.resolve_change}")
        if not (np.isfinite(self.ground_margin) and self.ground_margin >= 0):
            raise ArgumentError(f"PlannerConfig.ground_margin must be a finite distance >= 0 [m], got "
                                f"{self.ground_margin}")


def speed_change(new: np.ndarray, old: np.ndarray) -> float:
    """Mean relative change ``|new - old| / old`` of a speed grid [m/s] over the cells where ``old > 0`` (the free
    cells of a field's speed): how far a newly decoded condition has moved from the one a field describes."""
    cells = old > 0
    return float(np.mean(np.abs(new[cells] - old[cells]) / old[cells])) if cells.any() else 0.0


def ground_margin_speed(speed, grid, margin: float):
    """``speed [..., ny, nx]`` [m/s] with every free cell of ``grid`` at the slowest speed of the free cells within
    ``margin`` [m] of it (centre to centre) that lie no nearer to an obstacle (signed distance at least the cell's
    own); other cells keep theirs. NumPy (float32 out) or torch (differentiable: each cell's minimum passes its
    gradient to the cell it came from).

    Why: the simulator samples the ground under the robot's centre, and a route that is quickest on the speed as
    decoded runs along the edge of slower ground, where a few centimetres of tracking error put the centre on it.
    On ground a loaded robot cannot move on (the load torque above the motors'), that was the end of the episode:
    heavy payloads stood on a high-rolling patch until the time limit (README, "A margin from slower ground").
    Cells nearer an obstacle are left out because their slowness is the braking limit, which already keeps the
    centre from walls: a plain minimum filter slows every doorway."""
    xp = torch if isinstance(speed, torch.Tensor) else np
    if xp is np:
        speed = np.asarray(speed, np.float32)
    reach = margin / grid.resolution * (1 + 1e-6)  # [cells]; the tolerance keeps a margin of whole cells whole
    cells = int(np.floor(reach))
    if cells <= 0:
        return speed
    free, sdf = np.asarray(grid.free, bool), np.asarray(grid.sdf, np.float64)
    ny, nx = grid.shape
    out = speed if xp is torch else speed.copy()
    for dy in range(-cells, cells + 1):
        for dx in range(-cells, cells + 1):
            if (dx, dy) == (0, 0) or dx * dx + dy * dy > reach * reach:
                continue
            # target cells [ty, tx] and their sources [ty + dy, tx + dx], both inside the grid
            ty, sy = slice(max(0, -dy), min(ny, ny - dy)), slice(max(0, dy), min(ny, ny + dy))
            tx, sx = slice(max(0, -dx), min(nx, nx - dx)), slice(max(0, dx), min(nx, nx + dx))
            ok = free[sy, sx] & free[ty, tx] & (sdf[sy, sx] >= sdf[ty, tx] - 1e-9)
            if xp is np:  # in place (the sources are read from the unchanged input)
                np.minimum(out[..., ty, tx], np.where(ok, speed[..., sy, sx], np.inf), out=out[..., ty, tx])
                continue
            # torch out of place, so that autograd sees plain minima
            shifted = torch.full_like(speed, np.inf)
            shifted[..., ty, tx] = torch.where(torch.as_tensor(ok, device=speed.device), speed[..., sy, sx], np.inf)
            out = torch.minimum(out, shifted)
    return out


def terminal_turn_time(heading, grad, yaw_rate: float):
    """``[...]`` time [s] to turn on the spot at ``yaw_rate`` [rad/s] from the predicted terminal headings ``heading
    [...]`` [rad] to the field's descent direction ``-grad T`` (``grad [..., 2]`` [s/m]); 0 where the field is flat
    (the goal). NumPy or torch (differentiable in ``heading`` and in ``grad``).

    Why: the terminal cost ``T(x_hat_{t+H})`` is a function of the position alone, so every candidate that turns on
    the spot ended where it started and cost the same whichever way it faced; the smoothness term then kept the
    previous command, and a robot spun past the direction it wanted or kept a yaw command too small to turn it
    under a heavy payload (README, "The terminal heading")."""
    if isinstance(heading, np.ndarray):
        g = np.nan_to_num(np.asarray(grad, np.float64))
        err = np.abs(wrap(heading - np.arctan2(-g[..., 1], -g[..., 0])))
        return np.where(np.linalg.norm(g, axis=-1) > 1e-6, err / yaw_rate, 0.0)
    g = torch.nan_to_num(torch.as_tensor(grad, dtype=heading.dtype))
    flat = g.detach().norm(dim=-1) <= 1e-6
    g = torch.where(flat[..., None], torch.ones_like(g), g)  # atan2(0, 0) has no derivative, even where discarded
    err = wrap(heading - torch.atan2(-g[..., 1], -g[..., 0])).abs()
    return torch.where(flat, torch.zeros_like(err), err / yaw_rate)


def candidate_costs(pred: Prediction, t_end, speed_at, cands, prev, infeasible, cost: CostConfig, turn=None):
    """``[E, N]`` cost of each candidate ``cands [E, N, H, 2]``: ``T(x_hat_{t+H}) + dT_phys`` plus the penalties of
    :class:`CostConfig`; ``inf`` where infeasible (a predicted pose unsafe, or the end unreachable). ``speed_at
    [E, N, H+1]`` is the field's speed at the predicted positions; ``turn [E, N]`` [s] (:func:`terminal_turn_time`,
    weighted by ``CostConfig.heading``; None: 0) the turn from the terminal heading to the field's direction there.
    NumPy in, NumPy out; torch tensors in, a differentiable torch tensor out (the fine-tuning loop's soft selection
    ranks with the same costs).

    ``dT_phys`` and the tracking, slip and speed-limit penalties count what is particular to the candidate: the
    part beyond the median over the candidates that command at least half the largest commanded progress (what the
    robot shares whichever way it moves). That shared part already shows in every ``x_hat_{t+H}`` (the
    predicted, not the commanded, terminal state); charging it again made standing still, which commands no
    progress and so has no delay, slip or excess speed, the cheapest choice from rest and on hard ground (measured:
    the oracle stalled from rest, and later on friction x0.12 and rolling x2.6). Contact stays absolute."""
    if isinstance(t_end, np.ndarray):
        as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
        p = Prediction(None, as_t(pred.speed), as_t(pred.dT), as_t(pred.tracking), as_t(pred.slip), as_t(pred.contact))
        return candidate_costs(p, as_t(t_end), as_t(speed_at), as_t(cands), as_t(prev),
                               torch.as_tensor(np.asarray(infeasible, bool)), cost,
                               None if turn is None else as_t(turn)).numpy()
    progress = cands[..., 0].abs().sum(-1)
    substantial = progress >= 0.5 * progress.amax(1, keepdim=True)

    def own(x):
        base = torch.nanquantile(torch.where(substantial, x, torch.full_like(x, float("nan"))), 0.5, dim=1,
                                 keepdim=True)
        return (x - torch.nan_to_num(base)).clamp_min(0.0)

    over = (pred.speed.abs() - speed_at).clamp_min(0.0).mean(-1)
    change = (cands[:, :, 0] - prev[:, None]).square().sum(-1)
    c = (t_end + cost.delay * own(pred.dT) + cost.tracking * own(pred.tracking) + cost.speed_limit * own(over)
         + cost.smoothness * change + cost.contact * pred.contact + cost.slip * own(pred.slip))
    if turn is not None:
        c = c + cost.heading * turn
    return torch.where(infeasible | ~torch.isfinite(t_end), torch.full_like(c, float("inf")), c)


def drop_stopped(infeasible: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """``[E, N]`` the candidates left out of the ranking: the ``infeasible`` ones and, for a robot with a feasible
    candidate that the projection lets move (``flags`` of :func:`~.projection.projection_flags` ``ADMITTED`` or
    ``SLOWED``), those it would stop."""
    moving = (flags == ADMITTED) | (flags == SLOWED)
    some = (~infeasible & moving).any(1, keepdims=True)
    return infeasible | (~moving & some)


def descent_headings(grad: np.ndarray, pose: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """``[E]`` nominal headings [rad]: along ``-grad T [E, 2]`` at the robots' poses, straight to the goal where
    the field is flat."""
    g = -np.asarray(grad, np.float64).copy()
    flat = np.linalg.norm(g, axis=1) < 1e-6
    g[flat] = (goals - pose[:, :2])[flat]
    return np.arctan2(g[:, 1], g[:, 0])


class Planner:
    """One method for the robots of one scene (see the module docstring).

    ``field``: a :class:`~.timefield.GridTimeToGo` or :class:`~.timefield.NeuralTimeToGo` for the robots' goals;
    ``speed_grids``: the field speed of each robot, the given start of ``"eff"`` (``condition``: decoded from the
    world model at every update) or a fixed speed (``s_geo``, or the true envelope of the oracle and
    ``pcntf-truespeed``); ``predictor``: from :mod:`.predictors`. ``maps``: the robots' maps (:mod:`.maps`; default
    the scene's grid, ``grid``); on an online map a method with a fixed speed gets it on the robot's current map from
    ``speed_model(i, grid)``.
    """

    def __init__(self, name: str, grid, robot, field, predictor, speed_grids, condition: bool,
                 config: PlannerConfig = PlannerConfig(), planner: str = "rank", dt: float = 0.1, maps=None,
                 speed_model=None):
        if planner not in ("rank", "cem"):
            raise ArgumentError(f"planner must be 'rank' or 'cem', got {planner!r}")
        self.name, self.grid, self.robot, self.field, self.predictor = name, grid, robot, field, predictor
        self.config, self.kind, self.dt = config, planner, dt
        self.limits = CommandLimits.for_robot(robot, dt)
        self.speed_grids = speed_grids  # [E] list of [ny, nx] speed of the field, for the speed-limit penalty
        self.condition = condition
        self.maps = maps if maps is not None else KnownMaps(grid, robot, field.goals, config.cost.margin,
                                                            config.projection.margin)
        if self.maps.online and not condition and speed_model is None:
            raise ArgumentError(f"method {name!r} plans on a fixed speed on an online map: give speed_model(i, grid)")
        self.speed_model = speed_model
        if field.kind == "neural" and getattr(field, "route", None) != config.route:
            raise ArgumentError(f"method {name!r}: PlannerConfig.route ({config.route}) and the neural field's route "
                                f"({field.route}) differ: build the NeuralTimeToGo with route=config.route")
        self.updates = condition or self.maps.online  # whether the field changes during an episode
        if self.updates and field.kind == "neural" and field.sources is None and config.condition_steps < 1:
            raise ArgumentError(f"method {name!r}: its neural field is conditioned on the decoded speed by fine-tuning "
                                f"alone (no landmark re-solve): PlannerConfig.condition_steps must be >= 1, got "
                                f"{config.condition_steps}")
        self.cycles = 0
        # per robot: the speed its field was last solved under (None: not yet), the map version it was solved on,
        # and how many grid solves it got
        self.solved: list[np.ndarray | None] = [None] * len(speed_grids)
        self.solved_version = np.full(len(speed_grids), -1, np.int64)
        self.resolves = np.zeros(len(speed_grids), np.int64)
        self.timings: list[dict] = []
        self.flags: list[np.ndarray] = []
        self.rng = np.random.default_rng(config.seed)
        self._inputs = None

    # -- the cycle ---------------------------------------------------------------------------------------------
    def act(self, hist: History, prev: np.ndarray, active=None) -> np.ndarray:
        """Commands ``[E, 2]`` for the robots' current ``hist`` and previous commands ``prev [E, 2]``; ``active``
        (``[E]`` bool) limits the work to robots still running (the others get a stop)."""
        e = len(prev)
        active = np.ones(e, bool) if active is None else np.asarray(active, bool)
        times = dict.fromkeys(STAGES, 0.0)
        out = np.zeros((e, 2), np.float32)
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            return out
        sub = _SubHistory(hist, idx)
        if self.maps.online:
            t0 = time.perf_counter()
            self.maps.observe(idx, sub.pose, sub.rgbd[:, -1])
            times["map"] = time.perf_counter() - t0
        state = None
        t0 = time.perf_counter()
        if hasattr(self.predictor, "encode"):
            state = self.predictor.encode(sub)
        t_enc = time.perf_counter() - t0
        if self.updates and self.cycles % self.config.condition_every == 0:
            t0 = time.perf_counter()
            self._update_condition(state, idx)
            times["field_update"] = time.perf_counter() - t0
        pose = sub.pose
        if getattr(self.field, "route", None) is not None:
            t0 = time.perf_counter()
            self.field.follow(idx, pose)
            times["route"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        _, grad = self.field.query_subset(idx, pose[:, None, :2])
        nominal = descent_headings(grad[:, 0], pose, self.field.goals[idx])
        times["field_query"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        unsafe = self.maps.unsafe_exec(idx)  # the projection's mask, for the ranking and the projection alike
        t_mask = time.perf_counter() - t0  # counted in the projection stage
        if self.kind == "rank":
            t0 = time.perf_counter()
            cands = candidate_commands(pose, nominal, prev[idx], self.limits, self.config.candidates)
            times["candidates"] = time.perf_counter() - t0
            best, stages = self._rank(sub, idx, cands, prev[idx], state, times, unsafe)
        else:
            best, stages = self._cem(sub, idx, nominal, prev[idx], state, times, unsafe)
        times["encode"] += t_enc
        t0 = time.perf_counter()
        if self.maps.online:
            best[:, 0] = np.maximum(best[:, 0], 0.0)
        safe, flags = project(best, prev[idx], pose, unsafe, self.grid, self.limits, self.config.projection)
        times["projection"] = time.perf_counter() - t0 + t_mask
        out[idx] = safe
        self.flags.append(flags)
        self.timings.append(times)
        self.cycles += 1
        return out

    def _evaluate(self, sub, idx, cands, prev, state, times, unsafe) -> np.ndarray:
        """``[E, N]`` candidate costs; ``unsafe``: the projection's mask of robots ``idx`` (``maps.unsafe_exec``, read
        once per cycle by :meth:`act`)."""
        if state is not None:
            pred = self.predictor.predict(sub, cands, state=state)
        else:
            pred = self.predictor.predict(sub, cands)
        for k, v in pred.stages.items():
            times[k] += v
        t0 = time.perf_counter()
        e, n, h1 = pred.poses.shape[:3]
        turning = self.config.cost.heading > 0
        t_end, g_end = self.field.query_subset(idx, pred.poses[:, :, -1, :2], grad=turning)
        turn = terminal_turn_time(pred.poses[:, :, -1, 2], g_end, self.limits.w_max) if turning else None
        speed_at = np.stack([self.grid.sample(self.speed_grids[i], pred.poses[j, ..., :2].reshape(-1, 2))
                             for j, i in enumerate(idx)]).reshape(e, n, h1)
        infeasible = cells_hit(self.maps.unsafe_plan(idx), self.grid, pred.poses[..., :2])[:, :, 1:].any(-1)
        if self.maps.online:  # the camera looks forward: behind the robot lies space it has not observed
            infeasible |= (cands[..., 0] < 0).any(-1)
        if self.config.skip_stopped:
            flags = projection_flags(cands[:, :, 0], prev, sub.pose, unsafe, self.grid, self.limits,
                                     self.config.projection)
            infeasible = drop_stopped(infeasible | ~np.isfinite(t_end), flags)
        cost = candidate_costs(pred, t_end, speed_at, cands, prev, infeasible, self.config.cost, turn)
        times["cost"] += time.perf_counter() - t0
        return cost

    def _rank(self, sub, idx, cands, prev, state, times, unsafe):
        cost = self._evaluate(sub, idx, cands, prev, state, times, unsafe)
        pick = np.argmin(np.where(np.isfinite(cost), cost, np.inf), axis=1)
        none = ~np.isfinite(cost).any(1)
        best = cands[np.arange(len(idx)), pick, 0].copy()
        best[none] = 0.0  # nothing feasible: stop (the projection keeps it a stop)
        self.last_costs, self.last_candidates = cost, cands
        return best, times

    def _cem(self, sub, idx, nominal, prev, state, times, unsafe):
        """Cross-entropy search over command sequences with ``N`` model evaluations per cycle in total."""
        cfg = self.config
        n_total = cfg.candidates.count
        per_iter = max(cfg.cem_elites + 1, n_total // cfg.cem_iterations)
        h = cfg.candidates.horizon
        e = len(idx)
        t0 = time.perf_counter()
        seed = candidate_commands(sub.pose, nominal, prev, self.limits,
                                  CandidateConfig(speeds=(1.0,), headings=(0.0,), horizon=h))[:, 0]
        mean = seed.astype(np.float64)
        std = np.broadcast_to(np.array([0.3 * self.limits.v_max, 0.6 * self.limits.w_max]), mean.shape).copy()
        times["candidates"] += time.perf_counter() - t0
        best_seq, best_cost = seed.copy(), np.full(e, np.inf)
        for _ in range(cfg.cem_iterations):
            t0 = time.perf_counter()
            raw = mean[:, None] + std[:, None] * self.rng.standard_normal((e, per_iter, h, 2))
            raw[:, 0] = mean  # keep the current mean in the population
            seqs = np.empty_like(raw)
            last = np.broadcast_to(prev[:, None], (e, per_iter, 2))
            for k in range(h):
                seqs[:, :, k] = self.limits.clip_step(raw[:, :, k], last)
                last = seqs[:, :, k]
            seqs = seqs.astype(np.float32)
            times["candidates"] += time.perf_counter() - t0
            cost = self._evaluate(sub, idx, seqs, prev, state, times, unsafe)
            order = np.argsort(np.where(np.isfinite(cost), cost, 1e9), axis=1)[:, : cfg.cem_elites]
            elite = np.take_along_axis(seqs, order[:, :, None, None], 1)
            mean, std = elite.mean(1), elite.std(1) + 1e-3
            c0 = np.take_along_axis(cost, order[:, :1], 1)[:, 0]
            better = c0 < best_cost
            best_cost[better] = c0[better]
            best_seq[better] = elite[better, 0]
        best = best_seq[:, 0].copy()
        best[~np.isfinite(best_cost)] = 0.0
        return best, times

    def _speeds(self, state, idx) -> list[np.ndarray]:
        """The field speed of robots ``idx`` on their current maps: decoded (``condition``) or the fixed model's."""
        from ..wm.physics import speed_inputs

        fr = self.robot.footprint_radius
        if not self.condition:
            return [np.asarray(self.speed_model(i, self.maps.planning_grid(i)), np.float32) for i in idx]
        if not self.maps.online:
            if self._inputs is None:
                self._inputs = speed_inputs(self.grid, fr)
            grids = self.predictor.speed_grid(state, self.grid, fr, self._inputs)
            # the robots share the scene's grid: one margin pass over the batch [E, ny, nx]
            grids = self._with_margin(np.maximum(grids, 1e-3) * self.grid.free, self.grid)
            return [grids[j] for j in range(len(idx))]
        out = []
        for j, i in enumerate(idx):
            grid = self.maps.planning_grid(i)
            s = self.predictor.speed_grid(state, grid, fr, speed_inputs(grid, fr), rows=[j])[0]
            out.append(self._with_margin(np.maximum(s, 1e-3) * grid.free, grid))
        return out

    def _with_margin(self, speed: np.ndarray, grid) -> np.ndarray:
        return ground_margin_speed(speed, grid, self.config.ground_margin)

    def _update_condition(self, state, idx) -> None:
        """The field of each robot under its current speed (:meth:`_speeds`) and map: the grid solves redone for
        the robots whose map changed or whose decoded speed moved by ``resolve_change`` or more since their last."""
        speeds, solve = self._speeds(state, idx), []
        for new, i in zip(speeds, idx):
            old = self.solved[i]
            moved = self.maps.version[i] != self.solved_version[i]
            # "not <": a change that cannot be measured (NaN) solves, so 0 means every update whatever the speed
            solve.append(old is None or (self.maps.online and moved)
                         or not speed_change(new, old) < self.config.resolve_change)
            if solve[-1]:
                self.solved[i] = new
                self.solved_version[i] = self.maps.version[i]
                if self.maps.online:
                    self.field.set_geometry(i, self.maps.planning_grid(i), self.maps.blocked(i))
        records = self.field.set_speed_subset(idx, speeds, self.config.condition_steps,
                                              seed=self.config.seed + self.cycles, solve=solve)
        for i, rec in zip(idx, records):
            self.resolves[i] += rec["solved"]  # a field without landmarks (pcntf-noresolve) solves nothing
            # what the field now describes: the speed of the speed-limit penalty and of the episode's residual
            self.speed_grids[i] = self.field.speeds[i]


class _SubHistory:
    """The rows ``idx`` of a :class:`History` (robots still running)."""

    def __init__(self, hist: History, idx: np.ndarray):
        self.length, self.idx = hist.length, np.asarray(idx)
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        self.rgbd, self.proprio, self.pose = take(hist.rgbd), take(hist.proprio), take(hist.pose)
        self.state, self.past = take(hist.state), take(hist.past)


def latency_summary(timings: list[dict]) -> dict:
    """Median, p95 and maximum [ms] of the total cycle time, and the median and mean of every stage (the mean shows the
    amortised cost of a stage that runs on some cycles only, the field update)."""
    if not timings:
        return {"cycles": 0}
    tot = np.array([sum(t.values()) for t in timings]) * 1e3
    out = {"cycles": len(timings), "latency_ms_median": float(np.median(tot)),
           "latency_ms_p95": float(np.percentile(tot, 95)), "latency_ms_max": float(tot.max()),
           "stages_ms_median": {}, "stages_ms_mean": {}}
    for s in STAGES:
        v = np.array([t[s] for t in timings]) * 1e3
        out["stages_ms_median"][s] = float(np.median(v))
        out["stages_ms_mean"][s] = float(v.mean())
    return out
