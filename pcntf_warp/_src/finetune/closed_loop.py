"""The differentiable closed loop: PC-NTF's replanning cycle with a soft selection, executed by the simulator
through its adjoint, over a truncated segment of ``K`` cycles.

Every cycle, in the planner's order (:mod:`..planning.planner`):

1. the field's descent direction and the shared candidates, from what the robot sensed (:func:`sense`);
2. ELWM encodes the sensed history and rolls every candidate out; the physics decoders give the consequence heads
   and, once per segment, ``s_eff`` over the map (it enters the speed-limit penalty; unlike the planner, the field
   is not fine-tuned towards it per robot: that conditioning is itself a training loop, not differentiated, so the
   cycle ranks with the scene's field);
3. the candidate costs, :func:`~..planning.planner.candidate_costs` (the planner's own, on torch tensors), with the
   field's ``T`` at the predicted terminal states;
4. **soft selection**: weights ``softmax(-(c - mean c) / (temperature * sd c))`` over the feasible candidates
   (``sd``: the costs' spread, so the temperature is relative and one schedule suits a robot whose candidates differ
   by 0.1 s as well as one whose differ by 5 s), the command their weighted first command; as the temperature
   falls it becomes the planner's argmin;
5. **the projection, masked**: :func:`~..planning.projection.project_decisions` decides on the detached command
   and its decisions are applied to the torch command: the acceleration and velocity clipping by ``clamp`` (a
   clipped component passes no gradient), a safety reduction as the constant factor it applied (1/2 or 1/4 of the
   forward speed; turn-only zeroes it and its gradient, an emergency stop both components). Not straight-through:
   a gradient never claims that a command the projection replaced was executed;
6. one control step of the simulator: :class:`WarpStep` (the Warp kernels and their adjoints, float32) or
   :class:`ReferenceStep` (``rollout_reference`` on float64 torch, for the finite-difference check); and, as
   data for :func:`candidate_heads_loss`, every candidate rolled out forward by the same simulator under the true
   regime (the oracle's prediction), which the consequence heads are taught on.

**What is differentiated**: parameters -> costs -> soft commands -> simulated states -> losses, and through the
simulator's command history (actuation delay) from one cycle's command to later states. **What is held**: what the
robot senses (rendered RGB-D, IMU and odometry, the observed pose the candidates start from, and so the candidate
set itself). Rendering is not differentiable, so sensing is an input of the segment; this is the truncation
every closed-loop gradient through a non-differentiable sensor makes, and it is what :class:`RecordedSensing`
replays for the finite-difference check. Contacts: the simulator's contact flag carries no gradient; the loss's
collision term is a differentiable clearance penalty on the signed distance along the simulated substeps.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..errors import ArgumentError
from ..planning.candidates import CandidateConfig, CommandLimits, candidate_commands
from ..planning.planner import (
    GROUND_MARGIN,
    CostConfig,
    candidate_costs,
    descent_headings,
    drop_stopped,
    ground_margin_speed,
    terminal_turn_time,
)
from ..planning.predictors import Prediction, decoded_speed_grid, execution_consequences, to_world
from ..planning.projection import ProjectionConfig, cells_hit, project_decisions, projection_flags, unsafe_mask
from ..sim.reference import _Ops, ground_sample


@dataclass
class Sensed:
    """What the robots sensed at one cycle, the constants of the differentiable segment: the world models' inputs
    ``rgbd [E, L, 4, H, W]`` and ``proprio [E, L, 7]``, the observed ``pose [E, 3]``, the shared candidates
    ``[E, N, H, 2]`` built from it, and which robots still run ``[E]``."""

    rgbd: np.ndarray
    proprio: np.ndarray
    pose: np.ndarray
    candidates: np.ndarray
    running: np.ndarray


def sense(hist, field_model, goals: np.ndarray, prev: np.ndarray, limits: CommandLimits,
          candidates: CandidateConfig, running: np.ndarray) -> Sensed:
    """:class:`Sensed` from a :class:`~..planning.predictors.History`: the field's descent direction at the observed
    poses (no gradient) and the shared candidates around it (steps 1-2 of the cycle)."""
    pose = np.asarray(hist.pose, np.float64)
    dtype = next(field_model.parameters()).dtype
    xs = torch.as_tensor(pose[:, :2], dtype=dtype)
    _, grad, _ = field_model.time_and_grad(xs, torch.as_tensor(goals, dtype=dtype), goal_grad=False)
    nominal = descent_headings(grad.detach().double().numpy(), pose, goals)
    cands = candidate_commands(pose, nominal, np.asarray(prev, np.float64), limits, candidates)
    return Sensed(np.asarray(hist.rgbd, np.float32), np.asarray(hist.proprio, np.float32), pose, cands,
                  np.asarray(running, bool).copy())


class RecordedSensing:
    """Sensing replayed from a list of :class:`Sensed` (one per cycle): the finite-difference check drives the same
    segment with perturbed parameters under the same observations."""

    def __init__(self, frames: list[Sensed]):
        self.frames, self.k = list(frames), 0

    def sense(self) -> Sensed:
        return self.frames[self.k]

    def advance(self, commands: np.ndarray) -> None:
        self.k += 1


class WarpStep:
    """One control step of the Warp simulator, differentiable (:func:`~..sim.autograd.rollout_torch`): ``(command
    [E, 2], command history [E, D, 2], state [E, 10]) -> (substates [E, S + 1, 10], energy [E, S, 4], contact
    [E, S])``, float32."""

    def __init__(self, worlds, world, params: torch.Tensor, config=None, threads: int | None = 1):
        from ..sim.config import SimConfig

        self.worlds, self.world, self.params = worlds, world, params.float()
        self.config, self.threads = config or SimConfig(), threads

    def __call__(self, cmd, past, state):
        from ..sim.autograd import rollout_torch

        r = rollout_torch(self.worlds, self.world, self.params, cmd.float()[:, None], past.float(), state.float(),
                          self.config, threads=self.threads)
        return r.substates, r.energy, r.contact

    def rollouts(self, rows: np.ndarray, commands, past, state):
        """Forward-only rollouts of ``commands [M, H, 2]`` for the robots ``rows [M]`` from their ``past [M, D, 2]``
        and ``state [M, 10]`` (the candidates' true consequences): ``(substates, energy, contact)`` tensors."""
        from ..sim.rollout import simulate

        r = simulate(self.worlds, np.asarray(self.world)[rows], self.params.detach().numpy()[rows],
                     _np32(commands), _np32(past), _np32(state), self.config, threads=self.threads)
        return torch.as_tensor(r.substates), torch.as_tensor(r.energy), torch.as_tensor(r.contact)


class ReferenceStep:
    """The same step with the float64 torch reference simulator (``rollout_reference``), differentiated by torch
    autograd: the finite-difference check's ground truth."""

    def __init__(self, grid, params: torch.Tensor, config=None):
        from ..sim.config import SimConfig
        from ..sim.reference import reference_fields

        self.fields = reference_fields(grid, torch, dtype=torch.float64)
        self.origin, self.res = tuple(float(v) for v in grid.origin), float(grid.resolution)
        self.params, self.config = params.double(), config or SimConfig()

    def __call__(self, cmd, past, state):
        from ..sim.reference import rollout_reference

        return rollout_reference(torch, self.fields, self.origin, self.res, self.params, cmd.double()[:, None],
                                 past.double(), state.double(), self.config)

    @torch.no_grad()
    def rollouts(self, rows: np.ndarray, commands, past, state):
        """As :meth:`WarpStep.rollouts`, on the reference simulator."""
        from ..sim.reference import rollout_reference

        return rollout_reference(torch, self.fields, self.origin, self.res, self.params[torch.as_tensor(rows)],
                                 commands.double(), past.double(), state.double(), self.config)


def _np32(t) -> np.ndarray:
    return t.detach().float().numpy()


#: The terms :func:`segment_losses` returns besides ``total`` (logged per step, plotted, summarised).
LOSS_KEYS = ("time", "collision", "consistency", "speed", "heads", "eikonal")


def bilinear(grid_stack: torch.Tensor, grid, xy: torch.Tensor) -> torch.Tensor:
    """``[P, C]`` values of ``C`` maps ``grid_stack [ny, nx, C]`` on ``grid`` at world points ``xy [P, 2]`` [m]:
    the interpolation the planner's ``SceneGrid.sample`` and the simulator's ground lookup use."""
    value, _, _ = ground_sample(_Ops(torch), grid_stack, grid.origin, float(grid.resolution), xy[:, 0], xy[:, 1])
    return value


@dataclass(frozen=True)
class SoftPlanConfig:
    """The soft selection and the segment's losses (each loss term in seconds of time-to-go)."""

    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    collision_margin: float = 0.05  # [m] beyond the footprint where the clearance penalty starts
    w_collision: float = 5.0  # [s] per (penetration / margin)^2, mean over substeps, summed over cycles
    w_consistency: float = 1.0  # [s] per unit of the standardised consistency error
    w_eikonal: float = 0.1  # [s] per unit of the NTFields loss
    w_heads: float = 1.0  # weight of the consequence heads' loss on every candidate, in the consistency group
    # whether the ranking (closed-loop) gradient reaches the consequence heads through the costs. False keeps them
    # calibrated predictors, taught by the consistency group only (measured: dT MAE on val 0.059 s against 0.095),
    # but plans worse (nav time-SPL terrain -2.7% against +7.3%, heldout +32% against +42%): README
    rank_through_heads: bool = True
    # the planner's PlannerConfig.skip_stopped: the soft selection leaves out the candidates whose first command the
    # projection would stop, while it lets any feasible one move
    skip_stopped: bool = True
    # the planner's PlannerConfig.ground_margin [m]: the decoded s_eff is planned on as the slowest ground within it
    ground_margin: float = GROUND_MARGIN
    eikonal_points: int = 512

    def __post_init__(self):
        for name in ("collision_margin", "w_collision", "w_consistency", "w_eikonal", "w_heads", "ground_margin"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ArgumentError(f"SoftPlanConfig.{name} must be finite and >= 0, got {v!r}")
        if self.collision_margin <= 0 or self.eikonal_points < 1:
            raise ArgumentError("SoftPlanConfig.collision_margin must be > 0 [m] and eikonal_points >= 1")


@dataclass
class CycleRecord:
    command: torch.Tensor  # [E, 2] executed (after the projection)
    substates: torch.Tensor  # [E, S + 1, 10]
    energy: torch.Tensor  # [E, S, 4]
    contact: torch.Tensor  # [E, S]
    running: np.ndarray  # [E] at the start of the cycle
    entropy: float  # mean entropy of the soft weights [nats]
    heads: torch.Tensor | None = None  # the consequence heads' loss on every candidate (see candidate_heads_loss)


@dataclass
class Segment:
    """A driven segment: the state encoded at its first cycle (the consistency rollout starts there), the decoded
    ``s_eff`` it planned with, the cycles, and the final state."""

    start_latent: object
    speed: torch.Tensor  # [E, ny, nx]
    cycles: list[CycleRecord]
    state: torch.Tensor  # [E, 10]
    past: torch.Tensor  # [E, D, 2]


class SoftPlanner:
    """PC-NTF's cycle with a differentiable soft selection for the robots of one scene (see the module docstring).

    ``model``: ELWM; ``decoders``: its :class:`~..wm.physics.PhysicsDecoders`; ``field_model``: the scene's
    :class:`~..fields.model.TimeField`; ``meta [E, 8]``: the robots' nominal descriptors; ``goals [E, 2]`` [m].
    """

    def __init__(self, model, decoders, field_model, scene, goals: np.ndarray, meta: np.ndarray,
                 config: SoftPlanConfig = SoftPlanConfig(), dt: float = 0.1):
        from ..eikonal.speed import footprint_blocked
        from ..wm.physics import speed_inputs

        self.model, self.decoders, self.field = model, decoders, field_model
        self.scene, self.grid, self.robot, self.config, self.dt = scene, scene.grid, scene.robot, config, dt
        self.dtype = next(model.parameters()).dtype
        self.goals = np.asarray(goals, np.float64)
        self.goals_t = torch.as_tensor(self.goals, dtype=self.dtype)
        self.meta = torch.as_tensor(np.asarray(meta), dtype=self.dtype)
        self.limits = CommandLimits.for_robot(scene.robot, dt)
        r = scene.robot.footprint_radius
        self.unsafe_plan = unsafe_mask(self.grid, r, config.cost.margin)
        self.unsafe_exec = unsafe_mask(self.grid, r, config.projection.margin)
        self.blocked = footprint_blocked(self.grid, r)
        self._speed_in = speed_inputs(self.grid, r)
        self._free = torch.as_tensor(self.grid.free, dtype=self.dtype)
        self._sdf = torch.as_tensor(np.asarray(self.grid.sdf, np.float64), dtype=self.dtype)[..., None]

    def as_t(self, a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=self.dtype)

    # -- the cycle -----------------------------------------------------------------------------------------------
    def encode(self, s: Sensed):
        return self.model.encode(self.as_t(s.rgbd), self.as_t(s.proprio), self.meta)

    def speed_grid(self, latent) -> torch.Tensor:
        """``[E, ny, nx]`` decoded ``s_eff`` [m/s] (differentiable; at least 1 mm/s on free cells, 0 elsewhere, with
        the ground margin, as the planner's physics condition)."""
        speed = decoded_speed_grid(self.decoders, latent.ctx, self.grid.shape, self._speed_in)
        return ground_margin_speed(speed.clamp_min(1e-3) * self._free, self.grid, self.config.ground_margin)

    def predict(self, s: Sensed, latent) -> Prediction:
        """ELWM's prediction of every candidate (torch, differentiable), poses in the world frame."""
        cands = self.as_t(s.candidates)
        e, n, h = cands.shape[:3]
        st = latent.repeat_interleave(n)
        cmd = cands.reshape(e * n, h, 2)
        roll = self.model.rollout(st, cmd)
        motion = self.model.decode(st, roll)
        cons = self.decoders.consequences(st.ctx, st.z, roll.z[:, -1], cmd)
        pose = self.as_t(s.pose)
        rel = motion.pose.reshape(e, n, h, 3)
        poses = torch.cat([pose[:, None, None].expand(e, n, 1, 3), to_world(pose[:, None, None], rel)], 2)
        return Prediction(poses, motion.twist[..., 0].reshape(e, n, h + 1), cons["dT"].reshape(e, n),
                          cons["tracking"].reshape(e, n), cons["slip"].reshape(e, n),
                          torch.sigmoid(cons["contact_logit"]).reshape(e, n))

    def costs(self, s: Sensed, pred: Prediction, speed: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        """``[E, N]`` candidate costs (``inf`` where infeasible), as the planner's ``_evaluate``."""
        e, n, h1 = pred.poses.shape[:3]
        end = pred.poses[:, :, -1, :2].reshape(e * n, 2)
        t_end = self.field(end, self.goals_t.repeat_interleave(n, 0)).reshape(e, n)
        xy = pred.poses[..., :2].reshape(-1, 2)
        at = bilinear(speed.permute(1, 2, 0), self.grid, xy).reshape(e, n, h1, e)
        speed_at = at[torch.arange(e), :, :, torch.arange(e)]  # each robot's own s_eff
        xy_np = xy.detach().double().numpy()
        bad = cells_hit(self.unsafe_plan, self.grid, xy_np).reshape(e, n, h1)[:, :, 1:].any(-1)
        end_blocked = cells_hit(self.blocked, self.grid, xy_np).reshape(e, n, h1)[:, :, -1]
        turn = None
        if self.config.cost.heading > 0:  # the field's direction at the end, differentiable in the end and the field
            g_end = torch.autograd.grad(t_end.sum(), end, create_graph=True)[0] if end.requires_grad else \
                self.field.time_and_grad(end, self.goals_t.repeat_interleave(n, 0), create_graph=True,
                                         goal_grad=False)[1]
            turn = terminal_turn_time(pred.poses[:, :, -1, 2], g_end.reshape(e, n, 2), self.limits.w_max)
        bad |= end_blocked
        if self.config.skip_stopped:
            flags = projection_flags(np.asarray(s.candidates)[:, :, 0], prev.detach().double().numpy(), s.pose,
                                     self.unsafe_exec, self.grid, self.limits, self.config.projection)
            bad = drop_stopped(bad | ~np.isfinite(t_end.detach().numpy()), flags)
        return candidate_costs(pred, t_end, speed_at, self.as_t(s.candidates), prev, torch.as_tensor(bad),
                               self.config.cost, turn)

    def command(self, s: Sensed, latent, speed: torch.Tensor, prev: torch.Tensor, temperature: float):
        """The executed command ``[E, 2]`` after the soft selection and the masked projection, the soft weights'
        mean entropy, and the candidates' :class:`Prediction` (differentiable)."""
        pred = self.predict(s, latent)
        ranked = pred if self.config.rank_through_heads else replace(
            pred, dT=pred.dT.detach(), tracking=pred.tracking.detach(), slip=pred.slip.detach(),
            contact=pred.contact.detach())
        w = soft_weights(self.costs(s, ranked, speed, prev), temperature)
        first = (w[..., None] * self.as_t(s.candidates)[:, :, 0]).sum(1)  # nothing feasible: a stop
        ent = -(w * torch.log(w.clamp_min(1e-12))).sum(1).mean()
        _, _, factor = project_decisions(first.detach().double().numpy(), prev.detach().double().numpy(), s.pose,
                                         self.unsafe_exec, self.grid, self.limits, self.config.projection)
        executed = self.limits.clip_step(first, prev) * self.as_t(factor)
        return executed, float(ent.detach()), pred


def soft_weights(cost: torch.Tensor, temperature: float) -> torch.Tensor:
    """``[E, N]`` selection weights ``softmax(-(c - mean c) / (temperature * (sd c + 1 ms)))`` over the finite costs
    ``cost [E, N]`` (0 on infeasible candidates; all 0 where nothing is feasible: a stop). The spread's square root
    is taken of a variance floored at 1e-12, so a robot with a single feasible candidate (spread 0) passes a zero,
    not a NaN, gradient."""
    feasible = torch.isfinite(cost)
    c = torch.where(feasible, cost, torch.zeros_like(cost))
    count = feasible.sum(1, keepdim=True).clamp_min(1)
    mean = c.sum(1, keepdim=True) / count
    var = torch.where(feasible, c - mean, torch.zeros_like(c)).square().sum(1, keepdim=True) / count
    spread = var.clamp_min(1e-12).sqrt()
    logits = torch.where(feasible, -(c - mean) / (temperature * (spread + 1e-3)), torch.full_like(c, float("-inf")))
    any_ok = feasible.any(1, keepdim=True)
    return torch.softmax(torch.where(any_ok, logits, torch.zeros_like(logits)), 1) * any_ok


def candidate_heads_loss(planner: SoftPlanner, step, s: Sensed, pred: Prediction, past: torch.Tensor,
                         state: torch.Tensor) -> torch.Tensor | None:
    """The consequence heads' loss over every candidate of the running robots: ``pred`` (ELWM's heads) against
    what the simulator under each robot's true regime does with that candidate from the true ``state [E, 10]``
    and command history ``past [E, D, 2]`` (forward only, as data). The planner ranks all candidates by these
    heads, so they are taught on all of them, not only on the executed one (on that one alone, 4 samples per
    step from the near-cheapest candidates, the delay head drifted: dT MAE on ``val`` 0.056 -> 0.090 s).
    ``None`` when no robot runs or the candidates' horizon is not the heads' own."""
    cands = torch.as_tensor(np.asarray(s.candidates))
    e, n, h = cands.shape[:3]
    run = np.flatnonzero(s.running)
    if len(run) == 0 or h != planner.model.cfg.horizon:
        return None
    rows = np.repeat(run, n)
    sub, energy, contact = step.rollouts(rows, cands[run].reshape(-1, h, 2), past.detach()[rows],
                                         state.detach()[rows])
    substeps = (sub.shape[1] - 1) // h
    truth = {k: v.to(planner.dtype) for k, v in execution_consequences(
        cands[run].reshape(-1, h, 2).to(sub.dtype), sub, energy, contact, substeps, planner.dt).items()}
    idx = torch.as_tensor(run)
    pick = lambda a: a[idx].reshape(-1)  # noqa: E731
    parts = heads_errors(pick(pred.dT), pick(pred.tracking), pick(pred.slip), truth)
    parts.append(torch.nn.functional.binary_cross_entropy(pick(pred.contact).clamp(1e-6, 1 - 1e-6), truth["contact"]))
    return sum(parts) / len(parts)


def heads_errors(d_t, tracking, slip, truth: dict) -> list:
    """The consequence heads' Huber errors (delta 0.1) against :func:`execution_consequences` ``truth``: ``dT``
    [s], tracking [m/s], slip [-] (the contact term is the caller's: logits or probabilities)."""
    huber = torch.nn.functional.huber_loss
    return [huber(d_t, truth["dT"], delta=0.1), huber(tracking, truth["tracking"], delta=0.1),
            huber(slip, truth["slip"], delta=0.1)]


def drive_segment(planner: SoftPlanner, step, sensing, state: torch.Tensor, past: torch.Tensor, cycles: int,
                  temperature: float) -> Segment:
    """``cycles`` differentiable cycles from the simulator ``state [E, 10]`` and command history ``past [E, D, 2]``
    (the executed commands, newest last); ``sensing`` gives each cycle's :class:`Sensed` and is advanced with the
    executed commands (the environment steps its own copy of the simulation for the next observation)."""
    if not (np.isfinite(temperature) and temperature > 0):
        raise ArgumentError(f"temperature must be > 0 [s], got {temperature!r}")
    records, start, speed = [], None, None
    for k in range(cycles):
        s = sensing.sense()
        latent = planner.encode(s)
        if k == 0:
            start, speed = latent, planner.speed_grid(latent)
        run = torch.as_tensor(s.running)
        prev = past[:, -1].to(planner.dtype)
        cmd, ent, pred = planner.command(s, latent, speed, prev, temperature)
        heads = candidate_heads_loss(planner, step, s, pred, past, state) if planner.config.w_heads > 0 else None
        cmd = torch.where(run[:, None], cmd, torch.zeros_like(cmd))
        sub, energy, contact = step(cmd, past, state)
        sub = sub.to(planner.dtype)
        hold = ~run[:, None, None]
        sub = torch.where(hold, state.to(planner.dtype)[:, None].expand_as(sub), sub)
        energy = torch.where(hold, torch.zeros_like(energy), energy).to(planner.dtype)
        contact = torch.where(hold[..., 0], torch.zeros_like(contact), contact)
        records.append(CycleRecord(cmd, sub, energy, contact, s.running.copy(), ent, heads))
        state = sub[:, -1]
        past = torch.cat([past[:, 1:].to(planner.dtype), cmd[:, None]], 1)
        sensing.advance(cmd.detach().float().numpy())
    return Segment(start, speed, records, state, past)


def segment_losses(planner: SoftPlanner, seg: Segment, params: torch.Tensor, critic_params: dict,
                   eikonal_points: np.ndarray | None = None, speed_targets: np.ndarray | None = None) -> dict:
    """The fine-tuning losses of a driven segment (tensors; ``total`` is their weighted sum, in seconds):

    - ``time``: the field's time-to-go at the reached state plus the elapsed time, mean over the robots running at
      the segment's start; the field enters with ``critic_params`` (detached): the cost-to-go is the critic, so
      the field cannot lower the loss by lowering its own ``T`` where the robots end up (the field learns only
      through the ranking it provides; the gradient is exact for the critic held fixed);
    - ``collision``: the squared penetration of the simulated substeps into the margin around the footprint;
    - ``consistency``: :func:`consistency_loss` on the executed segment (commands and simulation as data, so it
      teaches the models what happened and never steers the planner towards predictable commands); robots running
      through the whole segment;
    - ``eikonal``: the field's NTFields loss under its clearance speed ``s_geo`` at ``eikonal_points`` (the field
      keeps solving its Eikonal equation while it is tuned);
    - ``speed``: with ``speed_targets [E, ny, nx]`` (the simulator's envelope ``s*`` under each robot's true
      regime), the speed decoder's own training loss, a Huber loss of the decoded ``s_eff`` on the free cells, so
      that the decoder stays an estimate of the physics (without it, fine-tuning inflated ``s_eff``, which lowers
      the speed-limit penalty of fast candidates: measured, bias +0.10 m/s on ``val``). Part of the consistency
      group (:func:`consistency_group`);
    - ``heads``: the mean over the cycles of :func:`candidate_heads_loss` (every candidate's consequence heads
      against its simulated execution), also in the consistency group.
    """
    from torch.func import functional_call

    from ..fields.model import GeoSpeed
    from ..fields.train import ntf_speed_loss

    cfg, dt = planner.config, planner.dt
    substeps = seg.cycles[0].substates.shape[1] - 1
    run0 = torch.as_tensor(seg.cycles[0].running)
    out = {}
    zero = torch.zeros((), dtype=planner.dtype)
    if not bool(run0.any()):
        return {k: zero for k in ("total", *LOSS_KEYS)}
    elapsed = dt * torch.as_tensor(np.stack([c.running for c in seg.cycles]).sum(0), dtype=planner.dtype)
    t_go = functional_call(planner.field, critic_params, (seg.state[:, :2], planner.goals_t))
    out["time"] = (t_go + elapsed)[run0].mean()
    subs = torch.cat([c.substates[:, 1:] for c in seg.cycles], 1)  # [E, K S, 10]
    sdf = bilinear(planner._sdf, planner.grid, subs[..., :2].reshape(-1, 2)).reshape(subs.shape[:2])
    depth = (planner.robot.footprint_radius + cfg.collision_margin - sdf).clamp_min(0.0) / cfg.collision_margin
    out["collision"] = depth.square().mean(1)[run0].sum() / run0.sum() * len(seg.cycles)

    whole = torch.as_tensor(seg.cycles[-1].running)
    if bool(whole.any()) and cfg.w_consistency > 0:
        full = torch.cat([seg.cycles[0].substates[:, :1]] + [c.substates[:, 1:] for c in seg.cycles], 1)
        out["consistency"] = consistency_loss(
            planner, seg.start_latent.index(whole), torch.stack([c.command for c in seg.cycles], 1).detach()[whole],
            full.detach()[whole], torch.cat([c.energy for c in seg.cycles], 1).detach()[whole],
            torch.cat([c.contact for c in seg.cycles], 1).detach()[whole], params[whole], substeps)
    else:
        out["consistency"] = zero
    if eikonal_points is not None and cfg.w_eikonal > 0:
        pts = planner.as_t(eikonal_points)
        goals = planner.goals_t[torch.as_tensor(np.arange(len(pts)) % len(planner.goals))]
        _, grad, _ = planner.field.time_and_grad(pts, goals, create_graph=True)
        s_geo = planner.as_t(GeoSpeed.for_robot(planner.robot).at(planner.grid, eikonal_points))
        out["eikonal"] = ntf_speed_loss(grad, s_geo).mean()
    else:
        out["eikonal"] = zero
    if speed_targets is not None:
        free = torch.as_tensor(planner.grid.free)
        target = planner.as_t(speed_targets)[run0][:, free]
        delta = planner.decoders.cfg.huber_delta  # and divided by it, as the decoder was trained
        out["speed"] = torch.nn.functional.huber_loss(seg.speed[run0][:, free], target, delta=delta) / delta
    else:
        out["speed"] = zero
    heads = [c.heads for c in seg.cycles if c.heads is not None]
    out["heads"] = sum(heads) / len(heads) if heads else zero
    out["total"] = (out["time"] + cfg.w_collision * out["collision"] + cfg.w_eikonal * out["eikonal"]
                    + cfg.w_consistency * consistency_group(out, cfg))
    return out


def consistency_group(losses: dict, config: SoftPlanConfig) -> torch.Tensor:
    """The losses that keep the models true to the simulation, summed (weighted by ``w_consistency`` in the total
    and clipped together by :func:`~.train.balanced_step`): ``consistency + speed + w_heads * heads``."""
    zero = torch.zeros(())
    return losses["consistency"] + losses.get("speed", zero) + config.w_heads * losses.get("heads", zero)


def consistency_loss(planner: SoftPlanner, latent, commands, substates, energy, contact, params, substeps: int):
    """ELWM and its decoders against one executed segment, given as data: the rollout of ``commands [W, K, 2]``
    from ``latent`` decoded to motion (the world model's decoder loss), its energy flows against the simulated
    kinetic-energy change, actuator work and losses (standardised as in training), and, when ``K`` is the model's
    horizon (the heads' own), the consequence heads against :func:`execution_consequences` of ``substates
    [W, K S + 1, 10]``, ``energy``, ``contact``."""
    from ..sim.result import Rollout
    from ..wm.decoders import simulated_motion
    from ..wm.losses import decoder_loss, physical_energy_predictions

    model = planner.model
    roll = model.rollout(latent, commands)
    pred = model.decode(latent, roll)
    ctrl = substates[:, ::substeps]  # [W, K + 1, 10]
    parts = [decoder_loss(pred, simulated_motion(substates, substeps), model.norm)[0]]
    if roll.energy is not None:
        ke = Rollout(ctrl, None, None, 1, torch.as_tensor(params).to(planner.dtype)).kinetic_energy()
        step_e = energy.reshape(len(substates), -1, substeps, energy.shape[-1]).sum(2)
        targets = (ke[:, 1:] - ke[:, :-1], step_e[..., 0], step_e[..., 1:].sum(-1))
        preds = physical_energy_predictions(model.energy_scale, roll.energy)
        parts += [((pp - tt) / sd).square().mean() for pp, tt, sd in zip(preds, targets, model.norm.flow_std)]
    if commands.shape[1] == model.cfg.horizon:  # the heads describe rollouts of the model's horizon only
        truth = execution_consequences(commands, substates, energy, contact, substeps, planner.dt)
        heads = planner.decoders.consequences(latent.ctx, latent.z, roll.z[:, -1], commands)
        parts += [*heads_errors(heads["dT"], heads["tracking"], heads["slip"], truth),
                  torch.nn.functional.binary_cross_entropy_with_logits(heads["contact_logit"], truth["contact"])]
    return sum(parts) / len(parts)


def detached_parameters(module: torch.nn.Module, copy: bool = False) -> dict:
    """The module's parameters and buffers, detached (``copy``: cloned, a snapshot that later in-place updates
    leave alone): the critic of :func:`segment_losses`."""
    take = (lambda v: v.detach().clone()) if copy else (lambda v: v.detach())  # noqa: E731
    return {**{k: take(v) for k, v in module.named_parameters()}, **{k: take(v) for k, v in module.named_buffers()}}
