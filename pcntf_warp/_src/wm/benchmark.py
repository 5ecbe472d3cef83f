"""The world-model benchmark: every model on every split, with reference rows, probes and seeds.

Splits (windows of 8 history + 32 future steps, stride 4, so that 0.8 s and 3.2 s are measured on the same windows):
``val`` (in distribution), ``extrap_actuation``, ``extrap_payload``, ``extrap_ground``, ``extrap`` (the three
together) and ``heldout_scene``. Models: ``elwm`` and ``generic`` (trained on 8-step windows; the 3.2 s figure is
a 32-step open-loop rollout of the same model), ``mlp`` (the floor: proprioception only), ``oracle`` (a ceiling:
the same MLP given the true regime, :mod:`.reference`), ``simulator`` (the ceiling that extrapolates: the Warp
simulator under the true regime in the true scene, :class:`~.reference.SimulatorReference`) and ``random_init`` (a
freshly initialised ELWM with the first ELWM's normalisers). Every model kind may have several trained instances
(seeds): each metric is their mean, with a ``<metric>_sd`` twin (sample standard deviation over seeds; 0 for one
seed).

Metrics: the world models' (:func:`~.evaluate.evaluate_model`) and, for the reference rows, the motion metrics
they share. On ``val`` the world models also carry linear probes of ``M``: ridge regressions from the slow latent
of training windows to each regime value, scored by R^2 on ``val`` (``probe_r2_delay``, ``probe_r2_motor_tau``,
``probe_r2_payload``; payload is also an input through the meta vector, delay and motor lag are not).
The probes' ceiling, :func:`regime_identifiability`, is what a network trained *on the regime labels* reads
from the same history: a probe of ``M`` cannot be expected above it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import ArgumentError
from .decoders import motion_targets
from .evaluate import COMPONENTS, LONG_HORIZON, nrmse, observable

BENCH_SPLITS = ("val", "extrap_actuation", "extrap_payload", "extrap_ground", "extrap", "heldout_scene")
BENCH_MODELS = ("elwm", "generic", "mlp", "oracle", "simulator", "random_init")
WORLD_MODELS = ("elwm", "generic")
REFERENCES = ("mlp", "oracle")  # the trained reference rows (folders); the simulator row needs no training
#: ELWM ablations ``pcntf bench wm --ablations`` trains on the same seeds, each switching one change of the
#: benchmark issue away from the defaults: ``(ELWMConfig overrides, TrainConfig overrides)``. Rows are named
#: ``elwm:<ablation>``. ``paper_objective`` switches every change off (one-command port, SIGReg on every latent,
#: no slow-M loss, the truncated gradient of one iteration), ``phys_tie`` turns the energy tie on, ``port_m`` lets the
#: control port read ``M``, ``regime_id`` supervises ``M`` with the non-input regime values (``lambda_regime``) and
#: ``regime_port_m`` does both; ``payload_affine`` lets the payload reach the transition only through the structure
#: (``ELWMConfig.payload_affine``: ``G`` and ``R`` affine in the payload ratio, no network reads the payload).
ABLATIONS = {
    "paper_objective": ({"command_history": 1, "fp_grad_iters": 1}, {"sig_on": "all", "lambda_slow": 0.0}),
    "no_command_history": ({"command_history": 1}, {}),
    "sig_all": ({}, {"sig_on": "all"}),
    "no_slow": ({}, {"lambda_slow": 0.0}),
    "phys_tie": ({}, {"lambda_phys": 0.1}),
    "one_grad_iter": ({"fp_grad_iters": 1}, {}),
    "port_m": ({"port_sees_m": True}, {}),
    "regime_id": ({}, {"lambda_regime": 1.0}),
    "regime_port_m": ({"port_sees_m": True}, {"lambda_regime": 1.0}),
    "payload_affine": ({"payload_affine": True}, {}),
}


def model_kind(name: str) -> str:
    """The model kind of a benchmark row name (``elwm:phys_tie`` -> ``elwm``)."""
    return name.split(":", 1)[0]


def row_order(names) -> list[str]:
    """Rows in table order: ``BENCH_MODELS``, then the ablation rows."""
    return [n for n in BENCH_MODELS if n in names] + sorted(n for n in names if n not in BENCH_MODELS)


#: (probe name, regime column) of the linear probes of M.
PROBES = (("probe_r2_payload", 0), ("probe_r2_delay", 1), ("probe_r2_motor_tau", 2))


def benchmark_windows(root, split: str, stride: int = 4, episodes: dict | None = None):
    """The windows of one benchmark split (``extrap``: the three extrapolation splits' episodes together).
    ``episodes`` (``{split: arrays}``) caches the shards read so far, so ``extrap`` does not read its parts twice."""
    from ..data import load_manifest
    from ..data.generate import EXTRAP_SPLITS
    from ..data.store import WindowDataset, load_episodes

    if split not in BENCH_SPLITS:
        raise ArgumentError(f"unknown benchmark split {split!r}; choose from {BENCH_SPLITS}")
    dt = float(load_manifest(root)["dt"])
    parts = EXTRAP_SPLITS if split == "extrap" else (split,)
    episodes = {} if episodes is None else episodes
    for s in parts:
        if s not in episodes:
            episodes[s] = load_episodes(root, s)
    arrays = [episodes[s] for s in parts]
    merged = {k: np.concatenate([a[k] for a in arrays]) for k in arrays[0]}
    return WindowDataset(merged, 8, LONG_HORIZON, stride, dt=dt)


@torch.no_grad()
def evaluate_reference(model, data, batch_size: int = 512) -> dict:
    """Motion metrics of a reference MLP on a window source (0.8 s and 3.2 s, the same definitions as
    :func:`~.evaluate.evaluate_model`)."""
    from .windows import as_windows

    data = as_windows(data)
    light = data.batch(np.arange(len(data)), frames=False)
    H = min(model.cfg.horizon, data.horizon)
    preds = [observable(model.predict(light.index(slice(s, s + batch_size)), H))
             for s in range(0, len(light), batch_size)]
    pred = torch.cat(preds)
    truth = observable(motion_targets(light, H))
    k = 8
    comp = nrmse(pred[:, :k], truth[:, :k])
    out = {"nrmse_0p8s": comp.mean().item(), "pose_error": comp[:3].mean().item(),
           "twist_error": comp[3:].mean().item(), **{f"nrmse_{c}": comp[i].item() for i, c in enumerate(COMPONENTS)},
           "nrmse_final": nrmse(pred[:, k - 1], truth[:, k - 1]).mean().item(),
           "nrmse_3p2s": nrmse(pred, truth).mean().item() if H >= LONG_HORIZON else None,
           "params": model.num_parameters(), "windows": len(light)}
    return out


@torch.no_grad()
def probe_slow_latent(model, train, val, max_train: int = 2048, ridge: float = 1e-3, batch_size: int = 256,
                      device="cpu") -> dict:
    """R^2 on ``val`` of ridge regressions from ``M`` (fitted on the first ``max_train`` training windows) to
    the regime values of ``PROBES`` (``None`` when a value does not vary on ``val``)."""
    from .windows import as_windows

    def slow(data, n):
        data = as_windows(data)
        idx = np.arange(min(n, len(data)))
        Ms = [model.encode_windows(data.batch(idx[s : s + batch_size]).to(device)).current.M.double().cpu()
              for s in range(0, len(idx), batch_size)]
        return torch.cat(Ms), data.batch(idx, frames=False).regime.double()

    model = model.to(device).eval()
    M_tr, r_tr = slow(train, max_train)
    M_va, r_va = slow(val, len(val))
    mean, std = M_tr.mean(0), M_tr.std(0).clamp_min(1e-12)
    X_tr = torch.cat([(M_tr - mean) / std, torch.ones(len(M_tr), 1, dtype=torch.float64)], 1)
    X_va = torch.cat([(M_va - mean) / std, torch.ones(len(M_va), 1, dtype=torch.float64)], 1)
    A = X_tr.T @ X_tr + ridge * len(X_tr) * torch.eye(X_tr.shape[1], dtype=torch.float64)
    out = {}
    for name, col in PROBES:
        w = torch.linalg.solve(A, X_tr.T @ r_tr[:, col])
        y = r_va[:, col]
        ss = (y - y.mean()).square().sum()
        out[name] = None if ss <= 1e-12 else (1.0 - (X_va @ w - y).square().sum() / ss).item()
    return out


def regime_identifiability(train, val, seed: int = 0, steps: int = 3000, batch_size: int = 512,
                           hidden: int = 256, max_train: int | None = None) -> dict:
    """How much of the regime an ``L``-step history reveals at all: the R^2 on ``val`` of a 2-layer MLP (SiLU,
    ``hidden`` wide) trained with the labels, by standardised mean-square error over ``steps`` AdamW steps, from
    the windows' proprioceptive history (``L x 7``, what the encoders see of the interaction) and the meta vector
    to each regime value of ``PROBES`` (``None`` where a value does not vary on ``val``). Seeded and bounded by
    steps. Measured on the default dataset (3 seeds, 3000 steps): delay 0.69, motor time constant 0.35; longer
    training overfits the 1,200 training episodes (10,000 steps: 0.52 / 0.0)."""
    from .encoder import mlp
    from .windows import as_windows

    def inputs(data, n=None):
        data = as_windows(data)
        b = data.batch(np.arange(len(data) if n is None else min(n, len(data))), frames=False)
        x = torch.cat([b.proprio[:, : b.history].flatten(1), b.meta], 1).double()
        return x, b.regime.double()[:, [col for _, col in PROBES]]

    x_tr, y_tr = inputs(train, max_train)
    x_va, y_va = inputs(val)
    x_mean, x_std = x_tr.mean(0), x_tr.std(0).clamp_min(1e-9)
    y_mean, y_std = y_tr.mean(0), y_tr.std(0).clamp_min(1e-9)
    x_tr, x_va = ((x_tr - x_mean) / x_std).float(), ((x_va - x_mean) / x_std).float()
    y_n = ((y_tr - y_mean) / y_std).float()
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = mlp([x_tr.shape[1], hidden, hidden, y_n.shape[1]])
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    for _ in range(steps):
        idx = torch.randint(0, len(x_tr), (batch_size,), generator=gen)
        loss = (net(x_tr[idx]) - y_n[idx]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(x_va).double() * y_std + y_mean
    out = {}
    for j, (name, _) in enumerate(PROBES):
        ss = (y_va[:, j] - y_va[:, j].mean()).square().sum()
        out[name] = None if ss <= 1e-12 else (1.0 - (pred[:, j] - y_va[:, j]).square().sum() / ss).item()
    return out


def aggregate(per_seed: list[dict]) -> dict:
    """Mean of each metric over seeds and its ``_sd`` twin (sample standard deviation; 0 for one seed).
    Non-numeric values are taken from the first seed; a metric that is ``None`` for any seed stays ``None``."""
    out = {}
    for key in per_seed[0]:
        vals = [m.get(key) for m in per_seed]
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            arr = np.asarray(vals, dtype=np.float64)
            out[key] = float(arr.mean())
            out[f"{key}_sd"] = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
        elif any(v is None for v in vals):
            out[key] = None
            out[f"{key}_sd"] = None
        else:
            out[key] = vals[0]
    out["seeds"] = len(per_seed)
    return out


def evaluate_benchmark(models: dict, splits: dict, probe_train=None, seed: int = 0, device="cpu",
                       progress=None) -> dict:
    """``{split: {model: metrics}}`` for ``models = {name: [instances]}`` (names from ``BENCH_MODELS``; the
    instances of one name are seeds) on ``splits = {name: window source}``. ``random_init`` is added from the
    first ELWM when absent. ``probe_train`` (training windows) enables the probes of ``M`` on the ``val`` split.
    ``progress(label)`` is called after each model instance and split."""
    from .evaluate import evaluate_model, random_init_like

    models = {k: list(v) for k, v in models.items() if v}
    if "elwm" in models and "random_init" not in models:
        models["random_init"] = [random_init_like(models["elwm"][0], seed)]
    unknown = {n for n in models if n not in BENCH_MODELS and model_kind(n) not in WORLD_MODELS}
    if unknown:
        raise ArgumentError(f"unknown benchmark models {sorted(unknown)}; choose from {BENCH_MODELS} or "
                            "elwm:<name> / generic:<name> rows")
    results = {}
    for split, data in splits.items():
        results[split] = {}
        for name in row_order(models):
            per_seed = []
            for model in models.get(name, ()):
                if name in REFERENCES or name == "simulator":
                    m = evaluate_reference(model, data)
                else:
                    m = evaluate_model(model, data, seed=seed, device=device)
                    if split == "val" and model_kind(name) in WORLD_MODELS and probe_train is not None:
                        m.update(probe_slow_latent(model, probe_train, data, device=device))
                per_seed.append(m)
                if progress is not None:
                    progress(f"{split}/{name}")
            if per_seed:
                results[split][name] = aggregate(per_seed)
    return results


def evaluate_from_dirs(folders: dict, root, splits=BENCH_SPLITS, device="cpu", seed: int = 0,
                       progress=None, simulator: bool = True) -> dict:
    """Load the trained models ``folders = {name: [folder or checkpoint, ...]}`` (every checkpoint verified:
    readable, content hash, kind, shapes, finite weights, fit to the dataset's windows; the same file twice is
    refused) and run :func:`evaluate_benchmark` on ``splits`` of the dataset at ``root``, with the ``simulator``
    row unless told otherwise. Each world model's
    metrics carry ``truncated_by_time_limit`` (any of its seeds cut by ``--max-minutes``) and ``trained_steps``."""
    from .checkpoint import check_compatible, read_checkpoint, resolve_checkpoint
    from .reference import SimulatorReference
    from .train import default_loader, torch_device
    from .windows import as_windows, first_windows

    dev = torch_device(device)
    models = load_models(folders, dev)
    if simulator:
        models["simulator"] = [SimulatorReference(root)]
    shards: dict = {}
    data = {s: as_windows(benchmark_windows(root, s, episodes=shards)) for s in splits}
    world = [n for n in folders if model_kind(n) in WORLD_MODELS]
    for name in world:
        for path, model in zip(folders.get(name, ()), models.get(name, ())):
            for s, windows in data.items():
                check_compatible(model, first_windows(windows, 1, frames=False),
                                 f"--{name} checkpoint {str(resolve_checkpoint(path))!r}",
                                 f"split {s!r} of {str(root)!r}")
    probe_train = default_loader(root, "train") if "val" in data and world else None
    results = evaluate_benchmark(models, data, probe_train, seed=seed, device=dev, progress=progress)
    info = {"random_init": {"truncated_by_time_limit": False, "trained_steps": 0}}
    for name in world:
        raw = [read_checkpoint(resolve_checkpoint(p)) for p in folders.get(name, ())]
        if raw:
            info[name] = {"truncated_by_time_limit": any(bool(r.get("truncated_by_time_limit", False)) for r in raw),
                          "trained_steps": min(int(r.get("steps_run", r["step"])) for r in raw)}
    for per_model in results.values():
        for name, metrics in per_model.items():
            metrics.update(info.get(name, {}))
    return results


def discrimination(results: dict) -> dict:
    """Whether the splits can tell models apart (the benchmark's precondition): on each extrapolation split and
    on ``extrap``, the generic model's error over its in-distribution (``val``) error (>= 1.3 required on
    ``extrap``) and a ceiling's error over the generic model's (<= 0.85 required on ``extrap``), at 0.8 s.
    ``discriminates`` takes the oracle MLP as the ceiling (the issue's rule); ``discriminates_simulator`` the
    simulator row, the ceiling that extrapolates."""
    out = {}
    val_g = results.get("val", {}).get("generic", {}).get("nrmse_0p8s")
    for split in ("extrap_actuation", "extrap_payload", "extrap_ground", "extrap"):
        m = results.get(split, {})
        g = m.get("generic", {}).get("nrmse_0p8s")
        o, sim = m.get("oracle", {}).get("nrmse_0p8s"), m.get("simulator", {}).get("nrmse_0p8s")
        out[split] = {
            "generic_over_val": None if g is None or not val_g else g / val_g,
            "oracle_over_generic": None if g is None or o is None else o / g,
            "simulator_over_generic": None if g is None or sim is None else sim / g,
        }
    e = out["extrap"]
    shifted = e["generic_over_val"] is not None and e["generic_over_val"] >= 1.3
    out["discriminates"] = bool(shifted and _at_most(e["oracle_over_generic"], 0.85))
    out["discriminates_simulator"] = bool(shifted and _at_most(e["simulator_over_generic"], 0.85))
    return out


def _at_most(value, bound: float) -> bool:
    """``value <= bound``, False for a missing value (a 0.0 is a value, not a missing one)."""
    return value is not None and value <= bound


def _at_least(value, bound: float) -> bool:
    """``value >= bound``, False for a missing value."""
    return value is not None and value >= bound


def benchmark_targets(results: dict) -> dict:
    """The issue's targets for ELWM against the generic model, per split (``None`` where a figure is missing)."""
    def ratio_and_gap(split, metric):
        m = results.get(split, {})
        e, g = m.get("elwm", {}), m.get("generic", {})
        if e.get(metric) is None or g.get(metric) is None:
            return None, None
        separated = e[metric] + (e.get(f"{metric}_sd") or 0.0) < g[metric] - (g.get(f"{metric}_sd") or 0.0)
        return e[metric] / g[metric], separated

    out = {}
    for split in ("extrap_actuation", "extrap_payload", "extrap_ground", "extrap"):
        row = {}
        for metric in ("nrmse_0p8s", "nrmse_3p2s"):
            r, sep = ratio_and_gap(split, metric)
            row[f"{metric}_ratio"] = r
            row[f"{metric}_le_0p9_separated"] = None if r is None else bool(r <= 0.9 and sep)
        out[split] = row
    for split in ("val", "heldout_scene"):
        r, _ = ratio_and_gap(split, "nrmse_0p8s")
        out[split] = {"nrmse_0p8s_ratio": r, "nrmse_0p8s_le_1p05": None if r is None else bool(r <= 1.05)}
    v = results.get("val", {}).get("elwm", {})
    residuals = [results[s]["elwm"].get("energy_residual") for s in results if "elwm" in results[s]]
    out["structure"] = {
        "energy_residual_le_1e-6": bool(residuals) and all(_at_most(r, 1e-6) for r in residuals),
        "dissipation_nonneg_all_steps": all(results[s].get("elwm", {}).get("dissipation_nonneg_fraction") == 1.0
                                            for s in results if "elwm" in results[s]),
        "probe_r2_delay_ge_0p8": _at_least(v.get("probe_r2_delay"), 0.8),
        "probe_r2_motor_tau_ge_0p8": _at_least(v.get("probe_r2_motor_tau"), 0.8),
        "kinetic_nrmse_le_0p1": _at_most(v.get("kinetic_nrmse"), 0.1),
        # the same with the least-squares scale: never above kinetic_nrmse, a looser reading of the target
        "kinetic_nrmse_fit_le_0p1": _at_most(v.get("kinetic_nrmse_fit"), 0.1),
    }
    return out


def load_models(folders: dict, device="cpu") -> dict:
    """``{name: [model]}`` from ``{name: [folder or checkpoint]}`` (world models through the checkpoint checks,
    references through :func:`~.reference.load_reference`), each argument named in errors."""
    from .checkpoint import load_checkpoint, resolve_checkpoint
    from .reference import load_reference

    out, seen = {}, {}
    for name, paths in folders.items():
        out[name] = []
        for p in paths:
            label = f"--{name} {p}"
            if model_kind(name) in WORLD_MODELS:
                path = resolve_checkpoint(p)
                key = str(Path(path).resolve())
                if key in seen:
                    from ..errors import CheckpointError

                    raise CheckpointError(f"{label} and {seen[key]} name the same checkpoint {str(path)!r}; give "
                                          "different trained models")
                seen[key] = label
                out[name].append(load_checkpoint(path, device, expect=model_kind(name), label=label))
            elif name in REFERENCES:
                out[name].append(load_reference(p, expect=name, label=label).to(device))
            else:
                raise ArgumentError(f"no trained models of kind {name!r}; choose from {WORLD_MODELS + REFERENCES}")
    return out


def _fmt(m: dict | None, key: str, spec: str = ".3f") -> str:
    """``mean +- sd`` of a metric (``-`` when absent)."""
    if not m or m.get(key) is None:
        return "-"
    v, sd = m[key], m.get(f"{key}_sd")
    text = f"{v:.2e}" if isinstance(v, float) and 0 < abs(v) < 1e-3 else format(v, spec)
    if sd and m.get("seeds", 1) > 1:
        text += f"+-{sd:.2e}" if 0 < abs(sd) < 1e-3 else f"+-{format(sd, spec)}"
    return text


def format_tables(results: dict) -> str:
    """Plain-text tables: motion errors per split (Table 1 of the paper plus the reference rows and the 3.2 s
    horizon), the structural metrics of ELWM, and the probes of ``M``."""
    lines = []
    for split, models in results.items():
        lines.append(f"World-model prediction ({split}; mean+-sd over seeds)")
        lines.append(f"{'method':<24}{'NRMSE@0.8s':>16}{'NRMSE@3.2s':>16}{'pose':>14}{'twist':>14}"
                     f"{'action int.':>14}{'slow-M int.':>14}")
        for name in row_order(models):
            m = models.get(name)
            if m:
                lines.append(f"{name:<24}{_fmt(m, 'nrmse_0p8s'):>16}{_fmt(m, 'nrmse_3p2s'):>16}"
                             f"{_fmt(m, 'pose_error'):>14}{_fmt(m, 'twist_error'):>14}"
                             f"{_fmt(m, 'action_intervention'):>14}{_fmt(m, 'slow_m_intervention'):>14}")
        lines.append("")
    lines.append("Energy structure and slow latent (ELWM)")
    for metric in ("energy_residual_max", "dissipation_nonneg_fraction", "kinetic_nrmse", "kinetic_nrmse_fit",
                   "work_nrmse", "losses_nrmse", "slow_m_drift", "params"):
        vals = "".join(f"{_fmt(results[s].get('elwm'), metric, '.4f'):>22}" for s in results)
        lines.append(f"{metric:<29}{vals}")
    lines.append(f"{'params (generic)':<29}" + "".join(f"{_fmt(results[s].get('generic'), 'params', '.0f'):>22}"
                                                       for s in results))
    lines.append("")
    lines.append("Open-loop latent at 3.2 s against the same encoder's (per split, as above)")
    names = row_order({n for models in results.values() for n in models})
    for name in (n for n in names if model_kind(n) in WORLD_MODELS):
        for metric in ("latent_nmse_3p2s", "shape_growth_3p2s"):
            vals = "".join(f"{_fmt(results[s].get(name), metric, '.3f'):>22}" for s in results)
            lines.append(f"{name + ' ' + metric:<29}{vals}")
    val = results.get("val", {})
    if any(val.get(n, {}).get("probe_r2_delay") is not None for n in WORLD_MODELS):
        lines.append("")
        lines.append("Linear probes of M on val (R^2)")
        for n in row_order(val):
            if model_kind(n) in WORLD_MODELS and n != "random_init":
                lines.append(f"{n:<12}" + "".join(f"{key[9:]}={_fmt(val[n], key)}  " for key, _ in PROBES))
    return "\n".join(lines)
