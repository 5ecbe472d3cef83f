"""Evaluation of trained world models on the held-out splits (the paper's Tables 1 and 2).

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
- ``params``: trainable parameters.
"""

from __future__ import annotations

import math
from dataclasses import fields

import torch

from ..errors import CheckpointError
from .decoders import motion_targets
from .losses import latent_mse, rollout_energy_stats
from .models import LatentState, WorldModel, build_model

SPLITS = ("heldout_regime", "heldout_scene")
MODEL_NAMES = ("elwm", "generic", "random_init")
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

    states, targets = [], []
    for sl in chunks:
        enc = model.encode_windows(data.batch(np.arange(sl.start, sl.stop)).to(device))
        states.append(enc.current)
        targets.append(enc.target_z)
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
            er, mr, H = model.balance_residuals(torch.cat([st.z.unsqueeze(1), target_z[sl]], 1), roll.u, st.ctx)
            e_res.append(er)
            m_res.append(mr)
            h_abs.append(H.abs())
        shuffled.append(observable(model.predict_motion(st, actions[act_perm[sl]])))
        st_m = st.with_slow(state.M[m_perm[sl]])
        slow.append(observable(model.predict_motion(st_m, actions[sl])))

    pred = torch.cat(pred_obs)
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
    }
    energy_keys = ("energy_residual", "energy_residual_max", "energy_residual_abs_max",
                   "dissipation_nonneg_fraction", "momentum_residual", "fp_converged_fraction", "fp_iterations")
    if energies:
        merged = _merge_energy(energies)
        out.update(rollout_energy_stats(merged))
        e, m, h = torch.cat(e_res), torch.cat(m_res), torch.cat(h_abs)
        out["target_energy_residual"] = (e.double().square().mean().sqrt() / h.double().mean()).item()
        out["target_momentum_residual"] = m.double().square().mean().sqrt().item()
    else:
        out.update({k: None for k in energy_keys})
        out["target_energy_residual"] = out["target_momentum_residual"] = None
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


def evaluate_world_models(elwm: WorldModel, generic: WorldModel, splits: dict,
                          random_init: WorldModel | None = None, seed: int = 0, batch_size: int = 256,
                          device="cpu") -> dict:
    """``{split: {"elwm" | "generic" | "random_init": metrics}}`` for every split in ``splits``."""
    random_init = random_init if random_init is not None else random_init_like(elwm, seed)
    models = {"elwm": elwm, "generic": generic, "random_init": random_init}
    return {split: {name: evaluate_model(m, data, batch_size, seed, device) for name, m in models.items()}
            for split, data in splits.items()}


def evaluate_from_dirs(elwm_dir, generic_dir, root, loader=None, splits=SPLITS, device="cpu", seed: int = 0,
                       batch_size: int = 256, labels: tuple[str, str] = ("ELWM", "generic")) -> dict:
    """Load both checkpoints (files or training folders) and evaluate them on ``splits`` of the dataset at
    ``root`` (``loader(root, split)`` returns a window dataset or a WMBatch; the default,
    :func:`~.train.default_loader`, cuts the windows of ``load_windows`` on demand).

    Raises :class:`~pcntf_warp._src.errors.CheckpointError` (naming the argument by ``labels``) when a checkpoint
    is corrupted or of the wrong kind (the two swapped), when both name the same checkpoint, and when a model does
    not fit the dataset's windows. Each model's metrics carry ``truncated_by_time_limit``
    (from its checkpoint: ``--max-minutes`` ended its training early) and ``trained_steps``.
    """
    from .checkpoint import check_compatible, load_checkpoint, read_checkpoint, resolve_checkpoint
    from .train import torch_device
    from .windows import as_windows, first_windows

    if loader is None:
        from .train import default_loader as loader
    dev = torch_device(device)
    paths = (resolve_checkpoint(elwm_dir), resolve_checkpoint(generic_dir))
    if paths[0].resolve() == paths[1].resolve():
        raise CheckpointError(f"{labels[0]} and {labels[1]} name the same checkpoint {str(paths[0])!r}; give the "
                              "two trained models")
    elwm = load_checkpoint(paths[0], dev, expect="elwm", label=labels[0])
    generic = load_checkpoint(paths[1], dev, expect="generic", label=labels[1])
    raw = [read_checkpoint(p) for p in paths]
    data = {s: as_windows(loader(root, s)) for s in splits}
    for (label, path), model in zip(zip(labels, paths), (elwm, generic)):
        for s, windows in data.items():
            check_compatible(model, first_windows(windows, 1, frames=False), f"{label} checkpoint {str(path)!r}",
                             f"split {s!r} of {str(root)!r}")
    results = evaluate_world_models(elwm, generic, data, seed=seed, batch_size=batch_size, device=dev)
    info = {name: {"truncated_by_time_limit": bool(r.get("truncated_by_time_limit", False)),
                   "trained_steps": int(r.get("steps_run", r["step"]))} for name, r in zip(("elwm", "generic"), raw)}
    info["random_init"] = {"truncated_by_time_limit": False, "trained_steps": 0}
    for models in results.values():
        for name, metrics in models.items():
            metrics.update(info[name])
    return results


def _fmt(v, spec=".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and (abs(v) < 1e-3 and v != 0):
        return f"{v:.2e}"
    return format(v, spec) if isinstance(v, float) else str(v)


def format_tables(results: dict) -> str:
    """Plain-text mirror of the paper's Table 1 (per split) and Table 2, plus the structural metrics."""
    lines = []
    for split, models in results.items():
        lines.append(f"Table 1 - world-model physical consistency ({split})")
        lines.append(f"{'method':<12}{'NRMSE@0.8s':>12}{'pose':>9}{'twist':>9}{'action int.':>13}{'slow-M int.':>13}")
        for name in ("generic", "elwm"):
            m = models.get(name)
            if m:
                lines.append(f"{name:<12}{_fmt(m['nrmse_0p8s']):>12}{_fmt(m['pose_error']):>9}"
                             f"{_fmt(m['twist_error']):>9}{_fmt(m['action_intervention']):>13}"
                             f"{_fmt(m['slow_m_intervention']):>13}")
        lines.append("")
    splits = list(results)
    lines.append("Table 2 - comparison with random initialisation")
    lines.append(f"{'metric':<16}{'setting':<13}" + "".join(f"{s:>16}" for s in splits))
    for metric, label in (("nrmse_0p8s", "motion NRMSE"), ("latent_mse", "latent MSE"), ("latent_nmse", "latent NMSE")):
        for name in ("random_init", "elwm"):
            vals = "".join(f"{_fmt(results[s].get(name, {}).get(metric), '.4f'):>16}" for s in splits)
            lines.append(f"{label:<16}{name:<13}{vals}")
    lines.append("")
    lines.append("Energy structure (ELWM)")
    for metric in ("energy_residual", "energy_residual_max", "dissipation_nonneg_fraction", "momentum_residual",
                   "target_energy_residual", "params"):
        vals = "".join(f"{_fmt(results[s].get('elwm', {}).get(metric), '.4f'):>16}" for s in splits)
        lines.append(f"{metric:<29}{vals}")
    lines.append(f"{'params (generic)':<29}" + "".join(
        f"{_fmt(results[s].get('generic', {}).get('params')):>16}" for s in splits))
    return "\n".join(lines)


def check_targets(results: dict) -> dict:
    """The issue's acceptance targets, per split: ``{split: {target: bool}}`` (paper: 0.29 vs 0.36, ~1e-7, 1.193)."""
    out = {}
    for split, m in results.items():
        e, g = m.get("elwm", {}), m.get("generic", {})
        out[split] = {
            "nrmse_ratio_le_0p8": e.get("nrmse_0p8s", math.inf) <= 0.8 * g.get("nrmse_0p8s", math.nan),
            "energy_residual_le_1e-6": (e.get("energy_residual_max") or math.inf) <= 1e-6,
            "dissipation_nonneg_all_steps": e.get("dissipation_nonneg_fraction") == 1.0,
            "action_intervention_ge_1p19": e.get("action_intervention", 0.0) >= 1.19,
            "params_within_10pct": abs(e.get("params", 0) - g.get("params", 0)) <= 0.1 * max(1, e.get("params", 1)),
        }
    return out
