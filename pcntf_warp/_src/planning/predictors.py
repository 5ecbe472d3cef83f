"""How each method predicts the execution of a candidate: :class:`Prediction` from a kinematic model (ANTF), a
world model and its physics decoders (PC-NTF, Generic WM), or the Warp simulator under the true regime (oracle).

Every predictor takes the robots' :class:`History` and candidate commands ``[E, N, H, 2]`` and returns world-frame
poses ``[E, N, H + 1, 3]`` (the first is the current pose), body speeds ``[E, N, H + 1]`` [m/s], the execution
delay ``dT [E, N]`` [s] (``>= 0``, the extra time the executed progress costs against the commanded one), the
tracking error [m/s], the slip fraction and the contact probability.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import ArgumentError
from .candidates import unicycle


@dataclass
class Prediction:
    poses: np.ndarray  # [E, N, H+1, 3] world frame
    speed: np.ndarray  # [E, N, H+1] body forward speed [m/s]
    dT: np.ndarray  # [E, N] [s]
    tracking: np.ndarray  # [E, N] [m/s]
    slip: np.ndarray  # [E, N] [-]
    contact: np.ndarray  # [E, N] probability
    stages: dict = field(default_factory=dict)  # seconds per stage (encode, rollout, decode)


@dataclass
class History:
    """What the robots have sensed so far (the newest ``length`` steps), in the world models' input layout:
    ``rgbd [E, L, 4, H, W]`` (RGB in [0, 1], depth [m]), ``proprio [E, L, 7]`` (IMU, odometry, previous command),
    the ground truth of the simulator for the oracle (``state [E, 10]``, ``past [E, D, 2]``), and poses."""

    length: int
    rgbd: np.ndarray | None = None
    proprio: np.ndarray | None = None
    pose: np.ndarray | None = None
    state: np.ndarray | None = None
    past: np.ndarray | None = None
    steps: int = 0

    def push(self, obs: dict, env=None) -> None:
        """Append one observation of :class:`~pcntf_warp._src.env.vector.NavVectorEnv` (at the first one the
        history is filled with it: the robot stood still before the episode)."""
        proprio = np.concatenate([obs["imu"], obs["prev_command"]], 1).astype(np.float32)
        frames = None
        if "rgb" in obs:
            frames = np.concatenate([obs["rgb"].astype(np.float32) / 255.0, obs["depth"][:, None]], 1)
        if self.proprio is None:
            self.proprio = np.repeat(proprio[:, None], self.length, 1)
            self.rgbd = None if frames is None else np.repeat(frames[:, None], self.length, 1)
        else:
            self.proprio = np.concatenate([self.proprio[:, 1:], proprio[:, None]], 1)
            if frames is not None:
                self.rgbd = np.concatenate([self.rgbd[:, 1:], frames[:, None]], 1)
        self.pose = obs["pose"].astype(np.float64)
        if env is not None:
            self.state, self.past = env.state.copy(), env.past.copy()
        self.steps += 1


def rows(hist, total: int) -> np.ndarray:
    """The robots of the batch that ``hist`` holds (a planner passes the running ones)."""
    return np.asarray(getattr(hist, "idx", np.arange(total)))


class KinematicPredictor:
    """Perfect tracking on the unicycle (what a geometry-only planner assumes): no delay, no slip, no contact."""

    name = "kinematic"

    def __init__(self, dt: float = 0.1):
        self.dt = dt

    def predict(self, hist: History, commands: np.ndarray) -> Prediction:
        e, n = commands.shape[:2]
        t0 = time.perf_counter()
        poses = unicycle(np.broadcast_to(hist.pose[:, None], (e, n, 3)), commands, self.dt)
        speed = np.concatenate([np.zeros((e, n, 1)), commands[..., 0]], -1)
        zeros = np.zeros((e, n))
        return Prediction(poses, speed, zeros, zeros, zeros, zeros, {"rollout": time.perf_counter() - t0})


def to_world(pose, rel):
    """Poses ``rel [..., 3]`` relative to ``pose [..., 3]`` -> world frame (NumPy arrays, or torch tensors)."""
    xp = torch if isinstance(rel, torch.Tensor) else np
    c, s = xp.cos(pose[..., 2]), xp.sin(pose[..., 2])
    x = pose[..., 0] + c * rel[..., 0] - s * rel[..., 1]
    y = pose[..., 1] + s * rel[..., 0] + c * rel[..., 1]
    return xp.stack([x, y, pose[..., 2] + rel[..., 2]], -1)


class WorldModelPredictor:
    """A frozen world model (ELWM or the generic one) and its physics decoders: one encoding of the shared history
    per robot, one latent rollout per candidate, the decoders on the rollout's ends.

    ``shuffle_M``: the Table 4 ablation, the slow context ``M`` permuted across the robots of the batch (a cyclic
    shift, so no robot keeps its own)."""

    def __init__(self, model, decoders, meta: np.ndarray, name: str = "elwm", shuffle_M: bool = False):
        self.model, self.decoders, self.name, self.shuffle_M = model.eval(), decoders.eval(), name, shuffle_M
        self.meta = torch.as_tensor(np.asarray(meta, np.float32))
        self.dt = float(model.cfg.dt)
        self._bank = None
        if model.cfg.horizon < 1:
            raise ArgumentError("the world model needs a horizon >= 1")

    @torch.no_grad()
    def encode(self, hist: History):
        if hist.rgbd is None:
            raise ArgumentError(f"{self.name}: the world model needs camera frames (EnvConfig(render=True))")
        r = rows(hist, len(self.meta))
        state = self.model.encode(torch.as_tensor(hist.rgbd), torch.as_tensor(hist.proprio), self.meta[r])
        if self.shuffle_M:
            if len(self.meta) < 2:
                raise ArgumentError("the shuffled-M ablation needs a batch of at least two robots")
            if self._bank is None:
                self._bank = state.M.new_zeros((len(self.meta), state.M.shape[1]))
                self._bank[r] = state.M
            self._bank[r] = state.M
            # every robot gets the latest M of the next robot of the batch (cyclically), never its own
            state = state.with_slow(self._bank[(torch.as_tensor(r) + 1) % len(self.meta)])
        return state

    @torch.no_grad()
    def predict(self, hist: History, commands: np.ndarray, state=None) -> Prediction:
        e, n, h = commands.shape[:3]
        t0 = time.perf_counter()
        state = self.encode(hist) if state is None else state
        t1 = time.perf_counter()
        s = state.repeat_interleave(n)
        cmd = torch.as_tensor(commands.reshape(e * n, h, 2))
        roll = self.model.planning_rollout(s, cmd)
        t2 = time.perf_counter()
        motion = self.model.decode(s, roll)
        cons = self.decoders.consequences(s.ctx, s.z, roll.z[:, -1], cmd)
        rel = motion.pose.numpy().reshape(e, n, h, 3)
        poses = np.concatenate([np.broadcast_to(hist.pose[:, None, None], (e, n, 1, 3)),
                                to_world(hist.pose[:, None, None], rel)], 2)
        speed = motion.twist[..., 0].numpy().reshape(e, n, h + 1)
        get = lambda k: cons[k].numpy().reshape(e, n)  # noqa: E731
        contact = 1.0 / (1.0 + np.exp(-get("contact_logit")))
        t3 = time.perf_counter()  # the decode stage includes putting the decoded poses in the world frame
        return Prediction(poses, speed, get("dT"), get("tracking"), get("slip"), contact,
                          {"encode": t1 - t0, "rollout": t2 - t1, "decode": t3 - t2})

    @torch.no_grad()
    def speed_grid(self, state, grid, footprint_radius: float, inputs=None, rows=None) -> np.ndarray:
        """``[E, ny, nx]`` the decoded ``s_eff`` [m/s] of every robot of ``state`` (or of its ``rows``) over the free
        cells of ``grid`` (0 elsewhere): the physics condition of the robot's field."""
        from ..wm.physics import speed_inputs

        inputs = inputs or speed_inputs(grid, footprint_radius)
        ctx = state.ctx if rows is None else state.ctx[list(rows)]
        return decoded_speed_grid(self.decoders, ctx, grid.shape, inputs).numpy()


def decoded_speed_grid(decoders, ctx: torch.Tensor, shape: tuple[int, int], inputs) -> torch.Tensor:
    """``[E, ny, nx]`` ``s_eff`` [m/s] decoded for the contexts ``ctx [E, c]`` at the free cells of ``inputs``
    (:func:`~..wm.physics.speed_inputs`), 0 elsewhere; differentiable (the fine-tuning loop's condition) unless
    called under ``no_grad`` (the planner's)."""
    free, mat, near, clear = inputs
    mat_t, near_t, clear_t = (torch.as_tensor(a, dtype=ctx.dtype) for a in (mat, near, clear))
    flat = torch.as_tensor(free[:, 0] * shape[1] + free[:, 1])
    v = decoders.speed_at_cells(ctx, mat_t, near_t, clear_t)
    return v.new_zeros(len(ctx), shape[0] * shape[1]).index_copy(1, flat, v).view(len(ctx), *shape)


class SimulatorPredictor:
    """The oracle: the Warp simulator under each robot's true regime, from its true state and command history."""

    name = "simulator"

    def __init__(self, scenes, params: np.ndarray, world: np.ndarray, history: int, sim=None):
        from ..sim.config import SimConfig
        from ..sim.worlds import WorldStack

        self.worlds = WorldStack([s.grid for s in scenes])
        self.params, self.world, self.history = np.asarray(params, np.float32), np.asarray(world), history
        self.sim = sim or SimConfig()
        self.dt = self.sim.dt
        self._engine = None

    def predict(self, hist: History, commands: np.ndarray) -> Prediction:
        from ..sim.rollout import RolloutEngine

        e, n, h = commands.shape[:3]
        t0 = time.perf_counter()
        if self._engine is None or self._engine.batch != e * n or self._engine.steps != h:
            self._engine = RolloutEngine(self.worlds, e * n, h, self.sim, history=self.history)
        rep = lambda a: np.repeat(a, n, 0)  # noqa: E731
        r_ = rows(hist, len(self.params))
        self._engine.set_inputs(world=rep(self.world[r_]), params=rep(self.params[r_]),
                                commands=commands.reshape(e * n, h, 2),
                                prev_command=rep(hist.past), state0=rep(hist.state))
        self._engine.forward()
        r = self._engine.result
        st = r.states.reshape(e, n, h + 1, -1)
        poses = st[..., :3].astype(np.float64)
        t = lambda a: torch.as_tensor(np.asarray(a))  # noqa: E731
        c = execution_consequences(t(commands.reshape(e * n, h, 2)), t(r.substates), t(r.energy), t(r.contact),
                                   self.sim.substeps, self.dt)
        get = lambda k: c[k].double().numpy().reshape(e, n)  # noqa: E731
        speed = c["speed"].double().numpy().reshape(e, n, h + 1)
        return Prediction(poses, speed, get("dT"), get("tracking"), get("slip"), get("contact"),
                          {"rollout": time.perf_counter() - t0})


def execution_consequences(commands, substates, energy, contact, substeps: int, dt: float) -> dict:
    """What executing ``commands [B, H, 2]`` did in the simulator (``substates [B, H S + 1, 10]``, ``energy
    [B, H S, 4]``, ``contact [B, H S]``, torch): body speed ``[B, H + 1]`` [m/s] at the control steps, and
    ``[B]``: the execution delay ``dT`` [s] (the commanded progress's extra time), RMS ``tracking`` error [m/s],
    ``slip`` fraction of the actuator work, ``contact`` (1 if the footprint touched an obstacle). The oracle's
    predictions and the fine-tuning loop's consistency targets alike."""
    from ..wm.decoders import body_twist

    speed = body_twist(substates[:, ::substeps])[..., 0]
    p_exec = torch.linalg.vector_norm(substates[:, 1:, :2] - substates[:, :-1, :2], dim=-1).sum(1)
    p_cmd = commands[..., 0].abs().sum(-1) * dt
    d_t = torch.where(p_cmd > 1e-3, commands.shape[1] * dt * (1.0 - p_exec / p_cmd.clamp_min(1e-3)).clamp_min(0.0),
                      torch.zeros_like(p_cmd))
    tracking = (speed[:, 1:] - commands[..., 0]).square().mean(-1).sqrt()
    en = energy.sum(1)
    slip = (en[:, 1] / en[:, 0].clamp_min(1e-3)).clamp(0.0, 1.0)
    hit = (contact.amax(1) > 0).to(substates.dtype)
    return {"speed": speed, "dT": d_t, "tracking": tracking, "slip": slip, "contact": hit}
