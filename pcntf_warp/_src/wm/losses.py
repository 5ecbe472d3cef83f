"""Training objective of the world models (paper Eq. 7) plus the supervised decoder loss.

    L = lambda_pred (1/K) sum_k w_k |Zhat_{t+k} - Z+_{t+k}|^2 / (d_z var)  +  lambda_sig * SIGReg  +  lambda_dec * L_dec
        + lambda_slow * L_slow  +  lambda_phys * L_phys (ELWM)  +  lambda_regime * L_regime
        [+ lambda_energy * eps_energy + lambda_momentum * eps_momentum]   (ablation, 0 by default)

- ``Z+_{t+k}`` are same-encoder encodings of the histories at ``t + k``; no stop-gradient by default
  (LeWorldModel), SIGReg prevents the collapse. ``TrainConfig.normalized_prediction`` (off by default) divides
  the error of each latent dimension by that dimension's variance over the batch's targets (detached), an NMSE;
  measured, it dwarfed the decoder loss early in training and, through gradient clipping, stalled it (motion
  NRMSE 0.96 after 400 steps against 0.22), so the prediction term is rebalanced by SIGReg's placement instead.
- SIGReg is applied to ``s = [M, Z]``, one statistic per time index (samples = the windows of the batch),
  averaged: by default (``sig_on="current"``) on the current latents only, which is where the isotropy the planner
  relies on is needed; ``sig_on="all"`` adds the targets and the rolled-out latents (with the current ``M``), the
  earlier placement under which SIGReg was about 85% of the validation loss.
- ``L_slow`` (beyond the paper's text, which calls ``M`` the slow physical regularities): the drift of ``M`` over
  the ``K + 1`` histories of a window, ``mean_k |M_{t+k} - M_t|^2`` (SIGReg keeps ``M`` near unit variance;
  dividing by the batch variance of ``M`` instead made the encoder shrink that variance and stalled training),
  so that ``M`` is trained to be an episode constant: a regime, not a state.
- ``L_regime`` (beyond the paper; privileged supervision in the manner of rapid motor adaptation: the simulator's
  regime is a training signal, never an input): how badly ``M`` *linearly* encodes the episode's actuation delay,
  motor time constant, friction and rolling scales (:data:`REGIME_TARGETS`; not the payload, which ``mu_r``
  holds), :func:`regime_decodability`. No parameters are added (the regression is solved on the batch), so the
  capacity match with the generic model stands.
- ``L_phys`` (ELWM; beyond the paper): the energy structure tied to the simulator's recorded energy flows. With
  a learned scale ``c`` [J per unit of H] (:attr:`~.models.ELWM.energy_scale`), over the rollout steps:
  ``c (H_{k+1} - H_k)`` against the body's kinetic-energy change, ``c h y^T u`` against the actuator work and
  ``c h gbar^T R gbar`` against the slip + rolling + contact losses, each a mean square error over the flow's
  standard deviation on the training split (:func:`energy_targets`). The discrete balance makes the three
  consistent (``dH = work - dissipated`` exactly), so the port is the actuator and ``R`` the physical losses.
- ``L_dec``, the decoder loss, is not in the paper (which is silent on how its decoders are fitted). It is the
  mean of four standardised mean-square errors: twist at ``t .. t+K``, relative pose at ``t+1 .. t+K``
  (per-horizon standard deviations), body-frame step increments and step progress. With
  ``TrainConfig.decoder_to_encoder`` (default) its gradients reach the rollout and the encoder, so that the
  latent is shaped to carry the observable motion the planner consumes; without it the decoders are probes on
  latents trained by prediction and SIGReg alone.
- ``eps_energy = mean (H(Z+_{k+1}) - H(Z+_k) - W_k)^2`` and ``eps_momentum`` (its translation-momentum analogue)
  are the discrete balance residuals of the target trajectory (:meth:`ELWM.balance_residuals`): logged,
  and in the loss only for the ablation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .decoders import Motion, motion_targets
from .sigreg import sigreg


def horizon_weights(horizon: int, gamma: float, device="cpu") -> torch.Tensor:
    """``w_k ~ gamma^(k-1)``, ``k = 1 .. K``, normalised to mean 1: ``[K]``."""
    w = gamma ** torch.arange(horizon, dtype=torch.float32, device=device)
    return w / w.mean()


def prediction_loss(z_hat: torch.Tensor, z_target: torch.Tensor, weights: torch.Tensor,
                    normalized: bool = False) -> torch.Tensor:
    """``(1/K) sum_k w_k / d_z |z_hat_k - z_target_k|^2`` averaged over windows; ``z [N, K, d_z]``. With
    ``normalized`` each dimension's error is divided by its variance over the targets (detached)."""
    err = (z_hat - z_target).square()
    if normalized:
        err = err / z_target.detach().flatten(0, 1).var(0).clamp_min(1e-8)
    per_step = err.mean(-1).mean(0)  # [K]
    return (weights * per_step).mean()


def slow_drift(M: torch.Tensor, M_targets: torch.Tensor, relative: bool = True) -> torch.Tensor:
    """``mean_k |M_{t+k} - M_t|^2 / m``: the slow latent's drift within windows (``M [N, m]``,
    ``M_targets [N, K, m]``); ``relative`` divides each dimension by its variance across windows (detached)."""
    err = (M_targets - M.unsqueeze(1)).square()
    if relative:
        err = err / M.detach().var(0).clamp_min(1e-8)
    return err.mean()


#: columns of the ``regime`` array (``data.fields.REGIME_FIELDS``) that ``L_regime`` asks ``M`` to carry
REGIME_TARGETS = (1, 2, 3, 4)


def regime_decodability(M: torch.Tensor, regime: torch.Tensor, ridge: float = 1e-2) -> torch.Tensor:
    """About ``1 - R^2`` (``(N - 1) / N`` of it: the targets are standardised with the sample deviation) of the
    batch's own ridge regression from ``M [N, m]`` to each standardised regime value of :data:`REGIME_TARGETS`
    (``regime [N, 5]``), averaged over the values that vary in the batch (0 when none does). The regression is
    solved in closed form on the batch (``ridge`` times ``N`` on the diagonal, on ``M`` as it is: SIGReg keeps its
    scale near 1), so its gradient makes ``M`` linearly decodable rather than fitting a head. In-sample: an ``M``
    unrelated to the regime already scores about ``1 - m / N``."""
    y = regime[:, list(REGIME_TARGETS)].to(M.dtype)
    y = y - y.mean(0)
    sd = y.std(0)
    varies = sd > 1e-6
    if not bool(varies.any()):
        return M.sum() * 0.0
    y = y[:, varies] / sd[varies]
    x = M - M.mean(0)
    eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    w = torch.linalg.solve(x.T @ x + ridge * len(x) * eye, x.T @ y)
    return (y - x @ w).square().mean()


def energy_targets(batch, horizon: int | None = None):
    """The simulated energy flows of the ``K`` steps after the history: ``(dKE, work, losses)``, each ``[N, K]``
    [J]: the body's kinetic-energy change, the actuator work and slip + rolling + contact dissipation."""
    L = batch.history
    K = batch.horizon if horizon is None else horizon
    ke = batch.kinetic[:, L - 1 : L + K]
    flows = batch.energy[:, L - 1 : L - 1 + K]
    return ke[:, 1:] - ke[:, :-1], flows[..., 0], flows[..., 1:].sum(-1)


def physical_energy_predictions(scale: torch.Tensor, energy) -> tuple:
    """``(c dH, c h y^T u, c h gbar^T R gbar)`` [J] per rollout step of an :class:`~.models.EnergyLog`: what
    :func:`energy_targets` is compared with."""
    return scale * (energy.H1 - energy.H0), scale * energy.work, scale * energy.dissipated


def physical_energy_terms(scale: torch.Tensor, energy, batch, norm) -> dict:
    """Standardised squared errors of :func:`physical_energy_predictions` against :func:`energy_targets`
    (tensors; see the module docstring)."""
    targets = energy_targets(batch, energy.H0.shape[1])
    pred = physical_energy_predictions(scale, energy)
    return {name: ((p - t) / s).square().mean()
            for name, p, t, s in zip(("kinetic", "work", "losses"), pred, targets, norm.flow_std)}


def latent_mse(z_hat: torch.Tensor, z_target: torch.Tensor) -> torch.Tensor:
    """Per window and step ``|z_hat - z_target|^2 / d_z``: ``[N, K]``."""
    return (z_hat - z_target).square().mean(-1)


def decoder_loss(pred: Motion, target: Motion, norm) -> tuple[torch.Tensor, dict]:
    """Mean of the standardised MSEs of twist, relative pose, increments and progress (see module docstring)."""
    k = pred.pose.shape[1]
    parts = {
        "twist": ((pred.twist - target.twist) / norm.twist_std).square().mean(),
        "pose": ((pred.pose - target.pose) / norm.pose_std[:k]).square().mean(),
        "increments": ((pred.increments - target.increments) / norm.inc_std).square().mean(),
        "progress": ((pred.progress - target.progress) / norm.progress_scale).square().mean(),
    }
    return sum(parts.values()) / len(parts), parts


def rollout_energy_stats(energy) -> dict:
    """Summary of an ELWM rollout's :class:`~.models.EnergyLog` (floats).

    ``energy_residual`` is, per window, ``max_k |H1 - H0 - (work - dissipated)|`` over ``max_k max(|H0|, |H1|)``,
    averaged over windows (``energy_residual_max``: the worst window); ``dissipation_nonneg_fraction`` is the
    fraction of steps with ``gbar^T R gbar >= 0``; ``momentum_residual`` the mean absolute translation-momentum
    residual over the mean translation-momentum magnitude (plus one, as momenta may vanish).
    """
    res = energy.residual.abs()  # [N, K] float64
    scale = torch.maximum(energy.H0.abs(), energy.H1.abs()).double().amax(1).clamp_min(1e-30)
    per_window = res.amax(1) / scale
    mom_scale = 1.0 + energy.momentum.double().abs().mean()
    return {
        "energy_residual": per_window.mean().item(),
        "energy_residual_max": per_window.max().item(),
        "energy_residual_abs_max": res.max().item(),
        "dissipation_nonneg_fraction": (energy.dissipated >= 0).double().mean().item(),
        "momentum_residual": (energy.momentum_residual.abs().mean() / mom_scale).item(),
        "fp_converged_fraction": energy.converged.double().mean().item(),
        "fp_iterations": sum(energy.iterations) / max(1, len(energy.iterations)),
    }


@dataclass
class ObjectiveOutput:
    loss: torch.Tensor
    logs: dict  # floats
    encoding: object
    rollout: object
    motion: Motion


class _GatherWindows(torch.autograd.Function):
    """All-gather along ``dim`` whose backward sums the gradients of every rank and keeps this rank's slice
    (an all-reduce then a slice: a reduce-scatter that gloo and nccl both run)."""

    @staticmethod
    def forward(ctx, x, dim):
        import torch.distributed as dist

        x = x.contiguous()
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x)
        ctx.dim, ctx.size, ctx.rank = dim, x.shape[dim], dist.get_rank()
        return torch.cat(parts, dim)

    @staticmethod
    def backward(ctx, grad):
        import torch.distributed as dist

        grad = grad.contiguous().clone()
        dist.all_reduce(grad, op=dist.ReduceOp.SUM)
        return grad.narrow(ctx.dim, ctx.rank * ctx.size, ctx.size), None


def gather_windows(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``x`` concatenated along ``dim`` over the ranks of the default process group, in rank order, with
    gradients flowing back to each rank's own part (the backward sums, over ranks, the gradients every rank
    computes for this rank's slice, as ``torch.distributed.nn.functional.all_gather`` does). Every rank must pass
    the same shape. Without an initialised process group (or with one process) ``x`` itself."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return x
    return _GatherWindows.apply(x, dim)


def wm_objective(model, batch, tcfg, generator: torch.Generator | None = None,
                 with_residuals: bool = False, gather: bool = False) -> ObjectiveOutput:
    """The training loss of ``model`` on ``batch`` and its logged terms.

    ``generator`` draws the SIGReg directions; ``with_residuals`` also computes the target balance residuals
    (always computed when their weights are non-zero; ELWM only).

    ``gather`` (data-parallel training): ``batch`` is this rank's shard of the global batch; SIGReg, a statistic
    of the batch, is computed on the embeddings all-gathered over the process group (:func:`gather_windows`),
    with the directions of ``generator`` (seeded identically on every rank), so that its value is the one of the
    global batch on every rank. With DDP's gradient averaging over ``W`` equal shards, the gradient of the
    prediction and decoder means is the global one, and the SIGReg gradient, which every rank computes for the
    whole batch and the all-gather backward sums onto the owners, is ``W`` times its share before the average:
    the global one as well. The loss value of a rank is its shard's means plus the global SIGReg term; their
    mean over ranks is the global loss.
    """
    K = model.cfg.horizon
    enc = model.encode_windows(batch)
    roll = model.rollout(enc.current, model.future_actions(batch))
    target_z = enc.target_z.detach() if tcfg.stop_grad_targets else enc.target_z
    w = horizon_weights(K, tcfg.horizon_gamma, batch.actions.device)
    pred = prediction_loss(roll.z, target_z, w, normalized=tcfg.normalized_prediction)

    cur = enc.current
    emb = torch.cat([cur.M, cur.z], -1).unsqueeze(0)  # [1, N, D]
    if tcfg.sig_on == "all":
        s_tgt = torch.cat([enc.target_M, enc.target_z], -1).transpose(0, 1)  # [K, N, D]
        s_roll = torch.cat([cur.M.unsqueeze(1).expand(-1, K, -1), roll.z], -1).transpose(0, 1)
        emb = torch.cat([emb, s_tgt, s_roll], 0)  # [2K + 1, N, D]
    if gather:
        emb = gather_windows(emb, 1)
    sig = sigreg(emb, slices=tcfg.sig_slices, generator=generator)

    motion = model.decode(cur, roll, detach=not tcfg.decoder_to_encoder)
    dec, dec_parts = decoder_loss(motion, motion_targets(batch, K), model.norm)

    slow = slow_drift(cur.M, enc.target_M, relative=False)  # SIGReg holds M near unit variance
    loss = tcfg.lambda_pred * pred + tcfg.lambda_sig * sig + tcfg.lambda_dec * dec + tcfg.lambda_slow * slow
    logs = {"pred": pred.item(), "sigreg": sig.item(), "decoder": dec.item(), "slow_drift": slow.item()}
    if tcfg.lambda_regime > 0:
        regime = regime_decodability(cur.M, batch.regime)
        loss = loss + tcfg.lambda_regime * regime
        logs["regime"] = regime.item()
    logs.update({f"dec_{k}": v.item() for k, v in dec_parts.items()})
    if roll.energy is not None:
        phys = physical_energy_terms(model.energy_scale, roll.energy, batch, model.norm)
        phys_loss = sum(phys.values()) / len(phys)
        loss = loss + tcfg.lambda_phys * phys_loss
        logs["phys"] = phys_loss.item()
        logs.update({f"phys_{k}": v.item() for k, v in phys.items()})

    wants_res = tcfg.lambda_energy > 0 or tcfg.lambda_momentum > 0
    if model.kind == "elwm" and (with_residuals or wants_res):
        z_seq = torch.cat([cur.z.unsqueeze(1), target_z], 1)
        e_res, m_res, H = model.balance_residuals(z_seq, roll.u, cur.structure_ctx)
        eps_e, eps_m = e_res.square().mean(), m_res.square().mean()
        loss = loss + tcfg.lambda_energy * eps_e + tcfg.lambda_momentum * eps_m
        logs["target_energy_residual"] = (eps_e.sqrt() / H.abs().mean().clamp_min(1e-12)).item()
        logs["target_momentum_residual"] = eps_m.sqrt().item()
    if roll.energy is not None:
        logs.update(rollout_energy_stats(roll.energy))
    logs["loss"] = loss.item()
    return ObjectiveOutput(loss=loss, logs=logs, encoding=enc, rollout=roll, motion=motion)
