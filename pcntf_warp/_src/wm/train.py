"""Training loop of the world models: AdamW, warm-up + cosine schedule, periodic validation, checkpoint selection.

Outputs in ``out_dir``:

- ``checkpoint.pt``: the selected checkpoint (lowest validation loss among evaluations whose ELWM rollout
  energy residual is at most ``TrainConfig.select_max_energy_residual``; the paper selects with the logged
  energy and momentum residuals); ``last.pt``: the final weights;
- ``history.json``: per evaluation, the mean training terms since the previous one and the validation terms
  (prediction, SIGReg, decoder, rollout energy residual, dissipation sign, target energy / momentum residuals);
- ``loss_curves.png``; ``config.json``: model kind, both configurations and the selection.

The folder is built in a temporary sibling and swapped in whole when training ends
(:func:`~pcntf_warp._src.io.atomic_folder`): an interrupted run (Ctrl-C, an error) leaves the old folder
as it was and no temporary behind; an existing folder is replaced only with ``force`` (``--force``).

Training is bounded by ``TrainConfig.steps``. ``TrainConfig.max_minutes`` (default ``None``) is an opt-in
wall-clock limit; when it ends a run early, :class:`TrainResult`, every ``history.json`` record, ``config.json``
and both checkpoints carry ``truncated_by_time_limit: true`` (and ``steps_run`` < ``steps_planned``).

Determinism: parameters from ``torch.manual_seed(seed)``; minibatches and SIGReg directions from their own
seeded ``torch.Generator``; the validation SIGReg uses the same directions at every evaluation.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from ..errors import ArgumentError
from ..io import write_json
from ..runtime import parse_device
from .batch import WMBatch
from .checkpoint import CHECKPOINT_NAME, save_checkpoint
from .config import ELWMConfig, TrainConfig, preset
from .losses import wm_objective
from .models import WorldModel, build_model


def torch_device(name) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a ``torch.device``, checked to exist here."""
    s = parse_device(name)
    dev = torch.device(s)
    if dev.type == "cuda" and (not torch.cuda.is_available() or dev.index >= torch.cuda.device_count()):
        raise ArgumentError(f"device {s!r} is not available here")
    return dev


@dataclass
class TrainResult:
    model: WorldModel  # the selected weights, in eval mode
    history: list = field(default_factory=list)
    best_step: int = 0
    best_val: dict = field(default_factory=dict)
    out_dir: Path | None = None
    elapsed_s: float = 0.0
    steps_run: int = 0  # optimisation steps taken (skipped non-finite steps included)
    steps_planned: int = 0  # TrainConfig.steps
    truncated_by_time_limit: bool = False  # TrainConfig.max_minutes ended the run before steps_planned


def _lr_at(step: int, tcfg: TrainConfig) -> float:
    if step < tcfg.warmup_steps:
        return tcfg.lr * (step + 1) / tcfg.warmup_steps
    frac = (step - tcfg.warmup_steps) / max(1, tcfg.steps - tcfg.warmup_steps)
    return tcfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, frac))))


def _mean_logs(logs: list[dict]) -> dict:
    keys = {k for d in logs for k in d}
    out = {}
    for k in sorted(keys):
        vals = [d[k] for d in logs if k in d]
        if k.endswith("_max") or k == "energy_residual_abs_max":
            out[k] = max(vals)
        elif k in ("dissipation_nonneg_fraction", "fp_converged_fraction"):
            out[k] = min(vals)
        else:
            out[k] = sum(vals) / len(vals)
    return out


@torch.no_grad()
def validate(model: WorldModel, val: WMBatch, tcfg: TrainConfig, device, seed: int = 12345) -> dict:
    """Mean objective terms over ``val`` in chunks of the training batch size (SIGReg scales with the batch)."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    logs = []
    n = len(val)
    for start in range(0, n - tcfg.batch_size + 1 if n >= tcfg.batch_size else 1, tcfg.batch_size):
        chunk = val.index(slice(start, start + tcfg.batch_size)).to(device)
        logs.append(wm_objective(model, chunk, tcfg, gen, with_residuals=True).logs)
    model.train()
    return _mean_logs(logs)


def _selectable(kind: str, val_logs: dict, tcfg: TrainConfig) -> bool:
    if kind != "elwm":
        return True
    return val_logs.get("energy_residual_max", math.inf) <= tcfg.select_max_energy_residual


def plot_loss_curves(history: list[dict], dest, title: str = "") -> None:
    """Training / validation loss and their terms against the step, as a PNG."""
    from ..io import new_figure, save_figure

    steps = [h["step"] for h in history]
    fig, axes = new_figure(1, 3, figsize=(13, 3.6))
    for key, ax in zip(("loss", "pred", "decoder"), axes):
        ax.plot(steps, [h["train"].get(key, math.nan) for h in history], label="train")
        ax.plot(steps, [h["val"].get(key, math.nan) for h in history], label="val")
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title({"loss": "total loss", "pred": "latent prediction", "decoder": "decoder loss"}[key])
        ax.grid(alpha=0.3)
    ax2 = axes[0].twinx()
    ax2.plot(steps, [h["val"].get("sigreg", math.nan) for h in history], "k:", label="val SIGReg")
    ax2.set_ylabel("SIGReg (val)")
    handles = axes[0].get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    axes[0].legend(handles=handles, loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, dest)


def adapt_config(mcfg: ELWMConfig, batch: WMBatch) -> ELWMConfig:
    """``mcfg`` with the data-dependent sizes (history, horizon, dt, image, proprio, meta, action) of ``batch``."""
    return replace(
        mcfg,
        history=batch.history,
        horizon=min(mcfg.horizon, batch.horizon),
        dt=float(batch.dt),
        image_hw=tuple(batch.rgbd.shape[-2:]),
        proprio_dim=batch.proprio.shape[-1],
        meta_dim=batch.meta.shape[-1],
        action_dim=batch.actions.shape[-1],
    ).validate()


#: Files of which an existing folder must hold at least one to be replaced by a new training folder.
TRAINING_MARKERS = (CHECKPOINT_NAME, "last.pt", "history.json", "config.json", "loss_curves.png")


def train_world_model(kind: str, train: WMBatch, val: WMBatch, out_dir=None, model_cfg: ELWMConfig | None = None,
                      train_cfg: TrainConfig | None = None, force: bool = False) -> TrainResult:
    """Train an ``"elwm"`` or ``"generic"`` world model on ``train``, select on ``val``, write ``out_dir``.

    The data-dependent sizes of ``model_cfg`` are taken from ``train`` (:func:`adapt_config`); the horizon is
    capped by the windows'. ``out_dir=None`` trains without writing anything. An existing, non-empty ``out_dir``
    is replaced only when ``force`` is true, and only once training has finished.
    """
    if out_dir is None:
        return _train(kind, train, val, None, model_cfg, train_cfg)
    from ..io import atomic_folder

    with atomic_folder(out_dir, force, "training folder", TRAINING_MARKERS) as tmp:
        result = _train(kind, train, val, tmp, model_cfg, train_cfg)
    result.out_dir = Path(out_dir)
    return result


def _train(kind, train, val, out, model_cfg, train_cfg) -> TrainResult:
    mcfg = (model_cfg or ELWMConfig()).validate()
    tcfg = (train_cfg or TrainConfig()).validate()
    device = torch_device(tcfg.device)
    if tcfg.threads > 0:
        torch.set_num_threads(tcfg.threads)
    mcfg = adapt_config(mcfg, train)
    if len(train) < tcfg.batch_size:
        raise ArgumentError(f"training split has {len(train)} windows, fewer than batch_size={tcfg.batch_size}")
    if len(val) < 1:
        raise ArgumentError("validation split has no windows")

    torch.manual_seed(tcfg.seed)
    model = build_model(kind, mcfg)
    model.fit_normalizers(train)
    model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    batch_gen = torch.Generator().manual_seed(tcfg.seed + 1)
    sig_gen = torch.Generator().manual_seed(tcfg.seed + 2)
    val_sub = val.index(slice(0, tcfg.val_windows))

    history, window_logs = [], []
    best = (math.inf, None, None)  # (val loss, step, state_dict)
    best_any = (math.inf, None, None)
    order, pos = torch.randperm(len(train), generator=batch_gen), 0
    start = time.monotonic()
    skipped = 0
    truncated = False
    bar = None
    if tcfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=tcfg.steps, desc=f"train {kind}", unit="step")

    def evaluate(step: int):
        nonlocal best, best_any
        v = validate(model, val_sub, tcfg, device)
        rec = {"step": step, "time_s": time.monotonic() - start, "train": _mean_logs(window_logs) if window_logs
               else {}, "val": v, "skipped_steps": skipped, "truncated_by_time_limit": truncated}
        history.append(rec)
        window_logs.clear()
        snap = lambda: {k: t.detach().clone() for k, t in model.state_dict().items()}  # noqa: E731
        if v["loss"] < best_any[0]:
            best_any = (v["loss"], step, snap())
        if _selectable(kind, v, tcfg) and v["loss"] < best[0]:
            best = (v["loss"], step, snap())
        if out is not None:
            write_json(out / "history.json", history)
            if len(history) >= 2:
                plot_loss_curves(history, out / "loss_curves.png", title=f"{kind} world model")
        return v

    evaluate(0)
    step = 0
    for step in range(1, tcfg.steps + 1):
        if pos + tcfg.batch_size > len(order):
            order, pos = torch.randperm(len(train), generator=batch_gen), 0
        idx = order[pos : pos + tcfg.batch_size]
        pos += tcfg.batch_size
        for g in opt.param_groups:
            g["lr"] = _lr_at(step - 1, tcfg)
        batch = train.index(idx).to(device)
        res = wm_objective(model, batch, tcfg, sig_gen)
        if not torch.isfinite(res.loss):
            skipped += 1
            continue
        opt.zero_grad(set_to_none=True)
        res.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        window_logs.append(res.logs)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{res.logs['loss']:.4f}")
        truncated = (tcfg.max_minutes is not None and step < tcfg.steps
                     and time.monotonic() - start > 60.0 * tcfg.max_minutes)
        if step % tcfg.eval_every == 0 or step == tcfg.steps or truncated:
            evaluate(step)
        if truncated:
            break
    if bar is not None:
        bar.close()

    elapsed = time.monotonic() - start
    run_info = {"steps_run": step, "truncated_by_time_limit": truncated}
    if out is not None:
        save_checkpoint(out / "last.pt", model, tcfg, step, history[-1]["val"], **run_info)
    chosen = best if best[2] is not None else best_any
    note = "selected" if best[2] is not None else "no evaluation met the energy-residual bound; lowest val loss"
    model.load_state_dict(chosen[2])
    model.eval()
    best_val = next(h["val"] for h in history if h["step"] == chosen[1])
    if out is not None:
        save_checkpoint(out / CHECKPOINT_NAME, model, tcfg, chosen[1], best_val, **run_info)
        write_json(out / "config.json", {
            "model": kind, "config": asdict(mcfg), "train_config": asdict(tcfg), "params": model.num_parameters(),
            "selected_step": chosen[1], "selection": note, "steps_run": step, "steps_planned": tcfg.steps,
            "truncated_by_time_limit": truncated, "elapsed_s": elapsed,
        })
    return TrainResult(model=model, history=history, best_step=chosen[1], best_val=best_val, out_dir=out,
                       elapsed_s=elapsed, steps_run=step, steps_planned=tcfg.steps, truncated_by_time_limit=truncated)


def train_from_root(kind: str, root, out_dir, quick: bool = False, loader=None, device: str | None = None,
                    force: bool = False, **overrides) -> TrainResult:
    """Train on the ``train`` / ``val`` splits of the dataset at ``root`` with the quick or default preset.

    ``loader(root, split) -> WMBatch`` defaults to ``pcntf_warp._src.data.load_windows``; ``overrides`` replace
    fields of the :class:`TrainConfig` preset (e.g. ``steps=100``). ``force`` lets an existing ``out_dir`` be
    replaced; it is checked before the data are loaded.
    """
    if loader is None:
        from ..data import load_windows as loader
    mcfg, tcfg = preset(quick)
    if device is not None:
        overrides["device"] = device
    tcfg = replace(tcfg, **overrides).validate()
    build_model(kind, mcfg)  # an unknown kind fails before the data are loaded
    if out_dir is not None:
        check_training_folder(out_dir, force)
    train = loader(root, "train")
    val = loader(root, "val")
    return train_world_model(kind, train, val, out_dir, mcfg, tcfg, force=force)


def check_training_folder(out_dir, force: bool) -> None:
    """Raise :class:`ArgumentError` now if ``out_dir`` could not be replaced at the end of training."""
    from ..io import claim_folder

    claim_folder(out_dir, force, "training folder", TRAINING_MARKERS)
