"""History encoder ``E_theta(H_t^phy) -> (M_t, Q_t, V_t)`` and the input/output normalisation statistics.

Per step, a small CNN reads the RGB-D frame and an MLP the proprioceptive vector; the per-step features of the
``L`` history steps are concatenated with the normalised meta-information ``mu_r`` and mapped by an MLP to the
slow latent ``M``, the latent coordinates ``Q`` and the latent velocities ``V``. The per-step features of a whole
window (``L + K`` steps) are computed once and reused by the ``K + 1`` sliding histories (the current one and
the ``K`` whose encodings are the prediction targets), so a training window costs ``L + K`` CNN passes, not
``(K + 1) L``.
"""

from __future__ import annotations

import torch
from torch import nn

from .batch import WMBatch


def mlp(sizes, act=nn.SiLU, final_act: bool = False) -> nn.Sequential:
    """``Linear -> act -> ... -> Linear`` (optionally with a final activation)."""
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or final_act:
            layers.append(act())
    return nn.Sequential(*layers)


class Normalizer(nn.Module):
    """Per-channel statistics fitted on the training split, stored as buffers (they travel with checkpoints).

    Inputs are standardised before the networks; decoder targets are standardised in the loss. Standard
    deviations are floored at ``1e-3 + 0.05 |mean|`` so that a channel that is constant in training (e.g. a wheel
    radius shared by every training robot) does not blow up on a held-out configuration.
    """

    def __init__(self, cfg):
        super().__init__()
        k = cfg.horizon
        shapes = dict(
            rgbd=4, proprio=cfg.proprio_dim, meta=cfg.meta_dim, action=cfg.action_dim, twist=2, inc=3,
        )
        for name, d in shapes.items():
            self.register_buffer(f"{name}_mean", torch.zeros(d))
            self.register_buffer(f"{name}_std", torch.ones(d))
        self.register_buffer("progress_scale", torch.ones(()))
        self.register_buffer("pose_std", torch.ones(k, 3))  # relative pose at t + k, per component
        self.register_buffer("flow_std", torch.ones(3))  # per-step KE change, actuator work, losses [J]
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @staticmethod
    def _stats(x: torch.Tensor, dims):
        mean = x.mean(dims)
        std = x.std(dims)
        return mean, torch.maximum(std, 1e-3 + 0.05 * mean.abs())

    @torch.no_grad()
    def fit(self, batch: WMBatch, max_windows: int = 2048) -> None:
        """Fit every statistic on (up to ``max_windows`` windows of) a training batch."""
        b = batch.index(slice(0, max_windows))
        rgbd = b.rgbd.float()
        self._set("rgbd", *self._stats(rgbd.transpose(2, -1).reshape(-1, 4), 0))
        self.fit_motion(b)

    def fit_motion(self, b: WMBatch) -> None:
        """Fit the statistics of everything but the frames on a batch (its ``rgbd`` may be a placeholder)."""
        from .decoders import motion_targets

        self._set("proprio", *self._stats(b.proprio.reshape(-1, b.proprio.shape[-1]), 0))
        self._set("meta", *self._stats(b.meta, 0))
        self._set("action", *self._stats(b.actions.reshape(-1, b.actions.shape[-1]), 0))
        self._set("twist", *self._stats(b.twist.reshape(-1, 2), 0))
        tgt = motion_targets(b, self.pose_std.shape[0])
        self._set("inc", *self._stats(tgt.increments.reshape(-1, 3), 0))
        self.progress_scale.copy_(tgt.progress.abs().mean().clamp_min(1e-3))
        self.pose_std.copy_(torch.maximum(tgt.pose.std(0), torch.full_like(self.pose_std, 1e-3)))
        from .losses import energy_targets

        flows = torch.stack(energy_targets(b, self.pose_std.shape[0]), -1).reshape(-1, 3)
        self.flow_std.copy_(flows.std(0).clamp_min(1e-3))  # [J]; a flow that is ~0 in training
        self.fitted.fill_(True)

    @torch.no_grad()
    def fit_windows(self, windows, max_windows: int = 2048, chunk: int = 64) -> None:
        """:meth:`fit` on the first ``max_windows`` windows of a window source (see :mod:`.windows`) without
        materialising their frames: the motion statistics come from one frame-less batch, the RGB-D channel
        statistics from two float64 passes over chunks of ``chunk`` windows (the same definitions as
        :meth:`fit`, up to the summation order)."""
        import numpy as np

        n = min(max_windows, len(windows))
        light = windows.batch(np.arange(n), frames=False)
        chunks = [np.arange(s, min(n, s + chunk)) for s in range(0, n, chunk)]
        total, count = torch.zeros(4, dtype=torch.float64), 0
        for idx in chunks:
            x = windows.batch(idx).rgbd.transpose(2, -1).reshape(-1, 4).double()
            total += x.sum(0)
            count += x.shape[0]
        mean = total / count
        sq = torch.zeros(4, dtype=torch.float64)
        for idx in chunks:
            x = windows.batch(idx).rgbd.transpose(2, -1).reshape(-1, 4).double()
            sq += (x - mean).square().sum(0)
        std = (sq / max(1, count - 1)).sqrt()
        mean, std = mean.float(), std.float()
        self.fit_motion(light)
        self._set("rgbd", mean, torch.maximum(std, 1e-3 + 0.05 * mean.abs()))

    def _set(self, name, mean, std):
        getattr(self, f"{name}_mean").copy_(mean)
        getattr(self, f"{name}_std").copy_(std)

    def normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def normalize_rgbd(self, rgbd: torch.Tensor) -> torch.Tensor:
        """``[..., 4, H, W]`` standardised per channel."""
        return (rgbd - self.rgbd_mean.view(4, 1, 1)) / self.rgbd_std.view(4, 1, 1)


class HistoryEncoder(nn.Module):
    """Per-step CNN + proprio MLP, then an MLP over the ``L`` steps of a history and ``mu_r``."""

    def __init__(self, cfg):
        super().__init__()
        self.history, self.slow_dim, self.n = cfg.history, cfg.slow_dim, cfg.n
        convs, c_in = [], 4
        h, w = cfg.image_hw
        for c in cfg.conv_channels:
            convs += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.SiLU()]
            c_in, h, w = c, (h + 1) // 2, (w + 1) // 2
        self.conv = nn.Sequential(*convs, nn.Flatten(), nn.Linear(c_in * h * w, cfg.frame_features), nn.SiLU())
        self.proprio = mlp([cfg.proprio_dim, cfg.proprio_features], final_act=True)
        per_step = cfg.frame_features + cfg.proprio_features
        self.temporal = mlp(
            [cfg.history * per_step + cfg.meta_dim, cfg.encoder_hidden, cfg.encoder_hidden, cfg.slow_dim + 2 * cfg.n]
        )

    def step_features(self, rgbd_n: torch.Tensor, proprio_n: torch.Tensor) -> torch.Tensor:
        """Normalised ``rgbd [N, T, 4, H, W]`` and ``proprio [N, T, p]`` -> per-step features ``[N, T, F]``."""
        n, t = rgbd_n.shape[:2]
        img = self.conv(rgbd_n.reshape(n * t, *rgbd_n.shape[2:])).view(n, t, -1)
        return torch.cat([img, self.proprio(proprio_n)], -1)

    def aggregate(self, feats: torch.Tensor, meta_n: torch.Tensor):
        """Per-step features ``[N, T, F]`` (``T >= L``) -> ``(M, Q, V)`` for every history of ``L`` consecutive
        steps: ``[N, T - L + 1, .]``, history ``j`` covering steps ``j .. j + L - 1``."""
        windows = feats.unfold(1, self.history, 1)  # [N, W, F, L]
        windows = windows.transpose(-1, -2).flatten(-2)  # [N, W, L * F], step-major
        meta = meta_n.unsqueeze(1).expand(-1, windows.shape[1], -1)
        out = self.temporal(torch.cat([windows, meta], -1))
        m, q, v = out.split([self.slow_dim, self.n, self.n], -1)
        return m, q, v
