"""Evaluation of one trained world model on one split (the metrics of the paper's Tables 1 and 2, and more);
the benchmark over splits, models and seeds is :mod:`.benchmark`.

Definitions (all over the windows of one split, horizon ``K = 8`` steps = 0.8 s, recorded actions):

- *Observable motion*: 5 components per future step ``k = 1 .. K``: the pose at ``t + k`` relative to ``t`` in
  the robot frame at ``t`` (x, y [m], psi [rad]) and the twist (v [m/s], omega [rad/s]) at ``t + k``.
- ``nrmse_0p8s``: for each component, the RMSE over all windows and all steps up to 0.8 s divided by the
  standard deviation of that component's ground truth over the same windows and steps; averaged over the 5
  components. ``pose_error`` / ``twist_error``: the same average over (x, y, psi) / (v, omega).
  ``nrmse_final``: the same at the 0.8 s step only (normalised by the spread at that step).
- ``action_intervention``: ``nrmse_0p8s`` with the future commands permuted across windows (a derangement)
  over ``nrmse_0p8s`` with the true ones; ``slow_m_intervention``: the same with ``M`` permuted.
- ``latent_mse``: mean over windows and steps of ``|Zhat_{t+k} - Z+_{t+k}|^2 / d_z``; it depends on the scale of
  each model's latent (an untrained encoder's latents are nearly collapsed), so ``latent_nmse`` also divides it
  by the mean per-dimension variance of the targets across windows.
- ``energy_residual``: per window ``max_k |dH - (h y^T u - h gbar^T R gbar)|`` over ``max_k |H|``, averaged over
  windows; ``energy_residual_max``: worst window; ``dissipation_nonneg_fraction``: fraction of rollout steps
  with ``gbar^T R gbar >= 0``; ``momentum_residual``: relative translation-momentum balance residual. These are
  ``None`` for the Generic WM, which has no energy.
- ``target_energy_residual`` / ``target_momentum_residual``: the one-step balance residuals along the encoder's
  own target trajectory (what the paper logs for checkpoint selection).
- ``nrmse_3p2s``: ``nrmse_0p8s`` over the steps up to 3.2 s (``LONG_HORIZON`` = 32) of an open-loop rollout of
  the same model (trained on 8 steps), on windows long enough (``None`` otherwise).
- ``latent_nmse_3p2s``: ``|Zhat_{t+32} - Z+_{t+32}|^2`` of that rollout against the same encoder's latent of the
  history ending at 3.2 s, over the targets' mean per-dimension variance; ``shape_growth_3p2s``: the mean spread
  ``|rho(Q)|`` of the latent points after the rollout over that of the encoded latents at 3.2 s (1: the rollout
  keeps the shape of the encoder's latents; above 1: the points drift apart).
- ``slow_m_drift``: mean ``|M_{t+k} - M_t|^2`` over the ``K + 1`` histories of each window, over the variance of
  ``M`` across windows (0 for an episode constant).
- ``kinetic_nrmse`` / ``work_nrmse`` / ``losses_nrmse`` (ELWM): RMSE of ``c dH``, ``c h y^T u`` and
  ``c h gbar^T R gbar`` against the simulated kinetic-energy change, actuator work and slip + rolling + contact
  losses of each step, over the standard deviation of the simulated flow (``c``: the model's energy scale);
  ``kinetic_nrmse_fit`` the same for ``dH`` with the least-squares scale on the split (one number fitted), so that it
  says whether ``dH`` follows the kinetic energy at all when ``c`` was not trained (no energy tie).
- ``params``: trainable parameters.
"""

from __future__ import annotations

from dataclasses import fields

import torch

from .decoders import motion_targets
from .losses import latent_mse, rollout_energy_stats
from .models import LatentState, WorldModel, build_model
from .structure import centered

COMPONENTS = ("x", "y", "psi", "v", "omega")


def observable(motion) -> torch.Tensor:
    """``[N, K, 5]``: relative pose at ``t+1 .. t+K`` and twist at the same steps."""
    return torch.cat([motion.pose, motion.twist[:, 1:]], -1)


def nrmse(pred: torch.Tensor, target: torch.Tensor, std: torch.Tensor | None = None) -> torch.Tensor:
    """Per-component RMSE over all leading dims divided by the target's std: ``[C]`` for ``[..., C]`` inputs."""
    c = pred.shape[-1]
    err = (pred - target).reshape(-1, c).double()
    if std is None:
        std = target.reshape(-1, c).double().std(0)
    return err.square().mean(0).sqrt() / std.clamp_min(1e-12)


def derangement(n: int, generator: torch.Generator) -> torch.Tensor:
    """A permutation of ``range(n)`` without fixed points (a random cycle), ``n >= 2``."""
    perm = torch.randperm(n, generator=generator)
    out = torch.empty_like(perm)
    out[perm] = perm.roll(1)
    return out


def random_init_like(model: WorldModel, seed: int = 0) -> WorldModel:
    """A freshly initialised ELWM with ``model``'s configuration and normalisation statistics (sanity reference)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fresh = build_model("elwm", model.cfg)
    fresh.norm.load_state_dict(model.norm.state_dict())
    return fresh.to(next(model.parameters()).device).eval()


def _cat_states(states: list[LatentState]) -> LatentState:
    return LatentState(**{f.name: torch.cat([getattr(s, f.name) for s in states]) for f in fields(LatentState)})


@torch.no_grad()
def evaluate_model(model: WorldModel, data, batch_size: int = 256, seed: int = 0, device="cpu") -> dict:
    """Every metric of the module docstring for one model on one split (a :class:`WMBatch` or a window dataset
    such as ``load_split``'s, whose frames are cut chunk by chunk and never held for the whole split)."""
    import numpy as np

    from .windows import as_windows

    data = as_windows(data)
    model = model.to(device).eval()
    n, K = len(data), model.cfg.horizon
    gen = torch.Generator().manual_seed(seed)
    act_perm = derangement(n, gen)
    m_perm = derangement(n, gen)
    chunks = [slice(s, min(n, s + batch_size)) for s in range(0, n, batch_size)]

    states, targets, target_m, far = [], [], [], []
    L = model.cfg.history
    for sl in chunks:
        chunk = data.batch(np.arange(sl.start, sl.stop)).to(device)
        enc = model.encode_windows(chunk)
        states.append(enc.current)
        targets.append(enc.target_z)
        target_m.append(enc.target_M)
        if data.horizon >= LONG_HORIZON:  # the same-encoder latent at 3.2 s, from the history ending there
            h = slice(LONG_HORIZON, LONG_HORIZON + L)
            far.append(model.encode(chunk.rgbd[:, h], chunk.proprio[:, h], chunk.meta).z)
    state, target_z = _cat_states(states), torch.cat(targets)
    motion_data = data.batch(np.arange(n), frames=False)  # every window's motion fields, no frames
    actions = model.future_actions(motion_data).to(device)
    truth = motion_targets(motion_data, K)
    obs_true = observable(truth).to(device)

    pred_obs, pred_prog, lat, energies, shuffled, slow, e_res, m_res, h_abs = [], [], [], [], [], [], [], [], []
    for sl in chunks:
        st = state.index(sl)
        roll = model.rollout(st, actions[sl])
        motion = model.decode(st, roll)
        pred_obs.append(observable(motion))
        pred_prog.append(motion.progress)
        lat.append(latent_mse(roll.z, target_z[sl]))
        if roll.energy is not None:
            energies.append(roll.energy)
            er, mr, H = model.balance_residuals(torch.cat([st.z.unsqueeze(1), target_z[sl]], 1), roll.u,
                                             st.structure_ctx)
            e_res.append(er)
            m_res.append(mr)
            h_abs.append(H.abs())
        shuffled.append(observable(model.predict_motion(st, actions[act_perm[sl]])))
        st_m = st.with_slow(state.M[m_perm[sl]])
        slow.append(observable(model.predict_motion(st_m, actions[sl])))

    pred = torch.cat(pred_obs)
    long = _long_horizon_metrics(model, state, motion_data, torch.cat(far) if far else None, batch_size, device)
    drift = slow_m_drift(state.M, torch.cat(target_m))
    std = obs_true.reshape(-1, 5).double().std(0)
    comp = nrmse(pred, obs_true, std)
    base = comp.mean().item()
    final = nrmse(pred[:, -1], obs_true[:, -1])
    pos_err = (pred[..., :2] - obs_true[..., :2]).double().norm(dim=-1)
    out = {
        "nrmse_0p8s": base,
        "nrmse_final": final.mean().item(),
        "pose_error": comp[:3].mean().item(),
        "twist_error": comp[3:].mean().item(),
        **{f"nrmse_{c}": comp[i].item() for i, c in enumerate(COMPONENTS)},
        "position_rmse_m": pos_err.square().mean().sqrt().item(),
        "final_position_rmse_m": pos_err[:, -1].square().mean().sqrt().item(),
        "heading_rmse_rad": (pred[..., 2] - obs_true[..., 2]).double().square().mean().sqrt().item(),
        "v_rmse": (pred[..., 3] - obs_true[..., 3]).double().square().mean().sqrt().item(),
        "omega_rmse": (pred[..., 4] - obs_true[..., 4]).double().square().mean().sqrt().item(),
        "progress_rmse": (torch.cat(pred_prog) - truth.progress.to(device)).double().square().mean().sqrt().item(),
        "action_intervention": nrmse(torch.cat(shuffled), obs_true, std).mean().item() / max(base, 1e-30),
        "slow_m_intervention": nrmse(torch.cat(slow), obs_true, std).mean().item() / max(base, 1e-30),
        "latent_mse": torch.cat(lat).double().mean().item(),
        "latent_nmse": torch.cat(lat).double().mean().item() / _latent_variance(target_z),
        "params": model.num_parameters(),
        "windows": n,
        **long,
        "slow_m_drift": drift,
    }
    energy_keys = ("energy_residual", "energy_residual_max", "energy_residual_abs_max",
                   "dissipation_nonneg_fraction", "momentum_residual", "fp_converged_fraction", "fp_iterations")
    if energies:
        merged = _merge_energy(energies)
        out.update(rollout_energy_stats(merged))
        e, m, h = torch.cat(e_res), torch.cat(m_res), torch.cat(h_abs)
        out["target_energy_residual"] = (e.double().square().mean().sqrt() / h.double().mean()).item()
        out["target_momentum_residual"] = m.double().square().mean().sqrt().item()
        out.update(_physical_energy_nrmse(model.energy_scale, merged, motion_data))
    else:
        out.update({k: None for k in energy_keys})
        out["target_energy_residual"] = out["target_momentum_residual"] = None
        out.update({k: None for k in PHYSICAL_ENERGY_METRICS})
    return out


#: The benchmark's long horizon [steps]: 3.2 s, an open-loop rollout of the same model past its 8 training steps.
LONG_HORIZON = 32
PHYSICAL_ENERGY_KEYS = ("kinetic_nrmse", "work_nrmse", "losses_nrmse")
#: every key :func:`_physical_energy_nrmse` returns (None for a model without energy)
PHYSICAL_ENERGY_METRICS = (*PHYSICAL_ENERGY_KEYS, "kinetic_nrmse_fit")


def _long_horizon_metrics(model, state: LatentState, light, far_z, batch_size: int, device) -> dict:
    """``nrmse_3p2s``, ``latent_nmse_3p2s`` and ``shape_growth_3p2s`` (None when the windows are shorter than
    ``LONG_HORIZON``): each window rolled out open loop from its encoded state under its recorded commands
    (``light``: every window's motion fields, a frame-less batch), against the motion and against the same
    encoder's latent ``far_z [N, d_z]`` of the history ending at 3.2 s."""
    keys = ("nrmse_3p2s", "latent_nmse_3p2s", "shape_growth_3p2s")
    if light.horizon < LONG_HORIZON:
        return dict.fromkeys(keys)
    L = model.cfg.history
    actions = light.actions[:, L - 1 : L - 1 + LONG_HORIZON].to(device)
    preds, last = [], []
    for s in range(0, len(light), batch_size):
        sl = slice(s, min(len(light), s + batch_size))
        st = state.index(sl)
        roll = model.rollout(st, actions[sl])
        preds.append(observable(model.decode(st, roll)))
        last.append(roll.z[:, -1])
    truth = observable(motion_targets(light, LONG_HORIZON)).to(device)
    z_end, n, points = torch.cat(last).double(), model.cfg.n, model.cfg.q_points
    far_z = far_z.double()
    spread = lambda z: centered(z[:, :n], points).norm(dim=-1).mean()  # noqa: E731  # mean |rho(Q)|
    return {"nrmse_3p2s": nrmse(torch.cat(preds), truth).mean().item(),
            "latent_nmse_3p2s": (z_end - far_z).square().mean().item() / _latent_variance(far_z),
            "shape_growth_3p2s": (spread(z_end) / spread(far_z).clamp_min(1e-30)).item()}


def slow_m_drift(M: torch.Tensor, M_targets: torch.Tensor) -> float:
    """Mean ``|M_{t+k} - M_t|^2`` over the windows' ``K + 1`` histories, over the variance of ``M`` across
    windows (0: ``M`` is constant within a window; 1: it drifts as much as it varies between windows)."""
    from .losses import slow_drift

    return slow_drift(M.double(), M_targets.double()).item()


def _physical_energy_nrmse(scale: torch.Tensor, energy, batch) -> dict:
    """RMSE of ``c dH``, ``c h y^T u`` and ``c h gbar^T R gbar`` against the simulated kinetic-energy change,
    actuator work and slip + rolling + contact losses, over each target's standard deviation."""
    from .losses import energy_targets, physical_energy_predictions

    targets = energy_targets(batch, energy.H0.shape[1])
    preds = physical_energy_predictions(scale.detach().double().cpu(), energy)
    def rel_rmse(p, t):
        return ((p - t).square().mean().sqrt() / t.std().clamp_min(1e-12)).item()

    out = {key: rel_rmse(p.double().cpu(), t.double()) for key, p, t in zip(PHYSICAL_ENERGY_KEYS, preds, targets)}
    # the same for dH with the least-squares scale on this split: whether dH is proportional to the simulated
    # kinetic-energy change at all, whatever c training gave (c has no gradient without the energy tie)
    dh, dke = (energy.H1 - energy.H0).double().cpu().flatten(), targets[0].double().flatten()
    out["kinetic_nrmse_fit"] = rel_rmse((dh * dke).sum() / dh.square().sum().clamp_min(1e-30) * dh, dke)
    return out


def _latent_variance(target_z: torch.Tensor) -> float:
    """Mean per-dimension variance of the targets ``[N, K, d_z]`` over windows (the scale of ``latent_mse``)."""
    return target_z.double().var(0).mean().clamp_min(1e-30).item()


def _merge_energy(logs):
    from .models import EnergyLog

    return EnergyLog(
        **{k: torch.cat([getattr(e, k) for e in logs]) for k in
           ("H0", "H1", "work", "dissipated", "residual", "momentum_residual", "momentum", "converged")},
        iterations=[i for e in logs for i in e.iterations],
    )
