"""Decoders that expose observable motion from latent rollouts, and the ground-truth targets they are fitted to.

Observable motion of a window, relative to the current time ``t`` (history index ``L - 1``):

- ``twist[:, k]`` (v [m/s], omega [rad/s]) at ``t + k``, ``k = 0 .. K`` (``k = 0`` is the current estimate);
- ``increments[:, k]`` the body-frame pose increment (dx, dy [m], dpsi [rad]) from ``t + k`` to ``t + k + 1``,
  expressed in the frame of the robot at ``t + k``, and ``progress[:, k]`` the path length [m] of that step;
- ``pose[:, k - 1]`` the pose at ``t + k`` relative to the pose at ``t``, in the robot frame at ``t``,
  ``k = 1 .. K``: the SE(2) composition of the increments.

The twist decoder reads ``(rho(Q), W, M, mu_r)`` of one latent state; the step decoder reads the latent
displacement ``(Q_{k+1} - Q_k) / dt`` with ``W_k, W_{k+1}, M, mu_r``. ``W`` is the latent velocity
``V = dH/dP = G^{-1} P`` for ELWM and the ``V`` half of the Generic WM's latent (``ELWMConfig.
decode_from_velocity``; otherwise the second half of ``Z`` itself, i.e. ``P`` for ELWM): the same quantity for
both models, and the one that maps most directly to a twist. Both decoders see only relative quantities of
``Q``, so the decoded motion is invariant to a global translation of the latent, like ``U``. Poses are composed
from decoded increments rather than regressed directly, so that a pose at ``t + k`` is consistent with the
decoded motion before it (the composition is geometry, not learned physics, and is shared by both models).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .batch import WMBatch
from .encoder import mlp
from .structure import centered


@dataclass
class Motion:
    """Observable motion over a horizon of ``K`` steps (see the module docstring; physical units)."""

    twist: torch.Tensor  # [N, K + 1, 2]
    increments: torch.Tensor  # [N, K, 3]
    progress: torch.Tensor  # [N, K]
    pose: torch.Tensor  # [N, K, 3]


def relative_pose(pose: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """World poses ``[..., 3]`` expressed in the frame of the reference poses ``ref [..., 3]`` (broadcast)."""
    d = pose[..., :2] - ref[..., :2]
    c, s = torch.cos(ref[..., 2]), torch.sin(ref[..., 2])
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], pose[..., 2] - ref[..., 2]], -1)


def compose_increments(inc: torch.Tensor) -> torch.Tensor:
    """Body-frame increments ``[N, K, 3]`` -> poses ``[N, K, 3]`` relative to the start (SE(2) composition)."""
    heading = torch.cumsum(inc[..., 2], -1)
    before = F.pad(heading[..., :-1], (1, 0))
    c, s = torch.cos(before), torch.sin(before)
    dx = c * inc[..., 0] - s * inc[..., 1]
    dy = s * inc[..., 0] + c * inc[..., 1]
    return torch.stack([torch.cumsum(dx, -1), torch.cumsum(dy, -1), heading], -1)


def motion_targets(batch: WMBatch, horizon: int | None = None) -> Motion:
    """Ground-truth :class:`Motion` of the ``K`` steps after the history of each window.

    Indexing (S = L + K steps, t = index L - 1): twist at indices ``L-1 .. L-1+K``; increments between
    consecutive indices of that range; progress at ``L .. L-1+K`` (the path length of the step ending there).
    """
    L = batch.history
    K = batch.horizon if horizon is None else horizon
    poses = batch.pose[:, L - 1 : L + K]
    increments = relative_pose(poses[:, 1:], poses[:, :-1])
    return Motion(
        twist=batch.twist[:, L - 1 : L + K],
        increments=increments,
        progress=batch.progress[:, L : L + K],
        pose=relative_pose(poses[:, 1:], poses[:, :1]),
    )


def body_twist(states: torch.Tensor) -> torch.Tensor:
    """Simulator states ``[..., 10]`` (``STATE_FIELDS``: world-frame velocity) -> body forward speed [m/s] and yaw
    rate [rad/s], ``[..., 2]``."""
    psi = states[..., 2]
    return torch.stack([torch.cos(psi) * states[..., 3] + torch.sin(psi) * states[..., 4], states[..., 5]], -1)


def simulated_motion(substates: torch.Tensor, substeps: int) -> Motion:
    """The :class:`Motion` of simulated rollouts, ``substates [N, K S + 1, 10]`` (the simulator's counterpart of
    :func:`motion_targets`; differentiable): twist at the ``K + 1`` control steps, increments and poses relative to
    the start, and the path length of each control step."""
    ctrl = substates[:, ::substeps]
    poses = ctrl[..., :3]
    step_len = torch.linalg.vector_norm(substates[:, 1:, :2] - substates[:, :-1, :2], dim=-1)
    return Motion(twist=body_twist(ctrl), increments=relative_pose(poses[:, 1:], poses[:, :-1]),
                  progress=step_len.reshape(len(substates), -1, substeps).sum(-1),
                  pose=relative_pose(poses[:, 1:], poses[:, :1]))


class MotionDecoders(nn.Module):
    """Twist and step decoders (outputs in normalised units, denormalised with the model's :class:`Normalizer`)."""

    def __init__(self, cfg):
        super().__init__()
        n, c, hid = cfg.n, cfg.slow_dim + cfg.meta_dim, cfg.decoder_hidden
        self.n, self.points, self.dt = n, cfg.q_points, cfg.dt
        self.twist_net = mlp([2 * n + c, hid, hid, 2])
        self.step_net = mlp([3 * n + c, hid, hid, 4])

    def forward(self, q: torch.Tensor, w: torch.Tensor, ctx: torch.Tensor, norm) -> Motion:
        """Latent coordinates ``q [N, K + 1, n]`` and velocities (or momenta) ``w [N, K + 1, n]`` (current state
        first), context ``ctx [N, c]`` -> :class:`Motion`."""
        ctx_seq = ctx.unsqueeze(1).expand(-1, q.shape[1], -1)
        tw = self.twist_net(torch.cat([centered(q, self.points), w, ctx_seq], -1))
        twist = norm.twist_mean + norm.twist_std * tw
        dq = (q[:, 1:] - q[:, :-1]) / self.dt
        st = self.step_net(torch.cat([dq, w[:, :-1], w[:, 1:], ctx_seq[:, 1:]], -1))
        increments = norm.inc_mean + norm.inc_std * st[..., :3]
        progress = norm.progress_scale * F.softplus(st[..., 3])
        return Motion(twist=twist, increments=increments, progress=progress, pose=compose_increments(increments))
