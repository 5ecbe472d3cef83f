"""Training loop of the world models: AdamW, warm-up + cosine schedule, periodic validation, checkpoint selection.

Outputs in ``out_dir``:

- ``checkpoint.pt``: the selected checkpoint (lowest validation motion NRMSE, ``TrainConfig.select_on``, among
  evaluations whose ELWM rollout energy residual (mean over windows) is at most
  ``TrainConfig.select_max_energy_residual``; the paper
  selects with the logged energy and momentum residuals); ``last.pt``: the final weights with the training state a
  resumed run continues from (optimizer, step, RNG states of torch / numpy / python / the SIGReg and DataLoader
  generators, the sampler position, history, best weights so far; :func:`resume_training`, ``--resume``);
- ``history.json``: per evaluation, the mean training terms since the previous one and the validation terms
  (prediction, SIGReg, decoder, rollout energy residual, dissipation sign, target energy / momentum residuals);
- ``loss_curves.png``; ``config.json``: model kind, both configurations and the selection.

The folder is built in a temporary sibling and swapped in whole when training ends
(:func:`~pcntf_warp._src.io.atomic_folder`): an interrupted run (Ctrl-C, an error) leaves the old folder
as it was and no temporary behind; an existing folder is replaced only with ``force`` (``--force``).

Training is bounded by ``TrainConfig.steps``. ``TrainConfig.max_minutes`` (default ``None``) is an opt-in
wall-clock limit; when it ends a run early, :class:`TrainResult`, every ``history.json`` record, ``config.json``
and both checkpoints carry ``truncated_by_time_limit: true`` (and ``steps_run`` < ``steps_planned``).

Data: windows are cut on demand by a ``torch.utils.data.DataLoader`` over a window dataset
(:mod:`.windows`; ``TrainConfig.workers`` worker processes) whose batch sampler draws the global batch of every
step from a seeded per-epoch permutation; under ``torch.distributed`` each rank reads its contiguous shard of it,
and SIGReg is computed on the all-gathered batch (:func:`~.losses.wm_objective`), so that the objective is the
single-process one.

Determinism: parameters from ``torch.manual_seed(seed)``; minibatches and SIGReg directions from their own
seeded ``torch.Generator``; the validation SIGReg uses the same directions at every evaluation. ``threads``
applies while training only (the previous value is restored).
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
def validate(model: WorldModel, val, tcfg: TrainConfig, device, seed: int = 12345, n: int | None = None) -> dict:
    """Mean objective terms over the first ``n`` windows of ``val`` (a WMBatch or a window dataset; default:
    all) in chunks of the training batch size (SIGReg scales with the batch)."""
    import numpy as np

    from .decoders import motion_targets
    from .evaluate import nrmse, observable
    from .windows import as_windows

    val = as_windows(val)
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    logs, pred, truth = [], [], []
    n = len(val) if n is None else min(n, len(val))
    for start in range(0, n - tcfg.batch_size + 1 if n >= tcfg.batch_size else 1, tcfg.batch_size):
        chunk = val.batch(np.arange(start, min(n, start + tcfg.batch_size))).to(device)
        out = wm_objective(model, chunk, tcfg, gen, with_residuals=True)
        logs.append(out.logs)
        pred.append(observable(out.motion))
        truth.append(observable(motion_targets(chunk, model.cfg.horizon)))
    model.train()
    result = _mean_logs(logs)
    result["motion_nrmse"] = nrmse(torch.cat(pred), torch.cat(truth)).mean().item()
    return result


def _selectable(kind: str, val_logs: dict, tcfg: TrainConfig) -> bool:
    if kind != "elwm":
        return True
    return val_logs.get("energy_residual", math.inf) <= tcfg.select_max_energy_residual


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


#: ELWMConfig fields :func:`adapt_config` takes from the data.
DATA_SIZED_FIELDS = ("history", "horizon", "dt", "image_hw", "proprio_dim", "meta_dim", "action_dim")


def adapt_config(mcfg: ELWMConfig, batch: WMBatch) -> ELWMConfig:  # frames may be a placeholder
    """``mcfg`` with the data-dependent sizes (:data:`DATA_SIZED_FIELDS`) of ``batch``."""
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
LAST_NAME = "last.pt"


def _dist():
    """``(rank, world_size)`` of the default process group, ``(0, 1)`` without one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def train_world_model(kind: str, train, val, out_dir=None, model_cfg: ELWMConfig | None = None,
                      train_cfg: TrainConfig | None = None, force: bool = False, stop_after: int | None = None,
                      resume: dict | None = None, data_root=None) -> TrainResult:
    """Train an ``"elwm"`` or ``"generic"`` world model on ``train``, select on ``val``, write ``out_dir``.

    ``train`` / ``val`` are :class:`WMBatch` es or window datasets (:mod:`.windows`; e.g. ``load_split``, whose
    windows are cut on demand). The data-dependent sizes of ``model_cfg`` are taken from ``train``
    (:func:`adapt_config`); the horizon is capped by the windows'. ``out_dir=None`` trains without writing
    anything. An existing, non-empty ``out_dir`` is replaced only when ``force`` is true, and only once training
    has finished. ``stop_after`` ends this invocation after that many steps (of ``train_cfg.steps``), writing a
    folder that :func:`resume_training` continues; ``resume`` is the state read from a ``last.pt``.

    Under ``torch.distributed`` (``torchrun``; the process group initialised by the caller) the model is wrapped
    in DistributedDataParallel, every rank reads its shard of each global batch and only rank 0 validates and
    writes ``out_dir`` (the other ranks ignore it). ``data_root`` (the dataset folder, if any) is recorded in
    ``last.pt`` for ``--resume``.
    """
    rank, _ = _dist()
    if out_dir is None or rank != 0:
        return _train(kind, train, val, None, model_cfg, train_cfg, stop_after, resume, data_root)
    from ..io import atomic_folder

    with atomic_folder(out_dir, force, "training folder", TRAINING_MARKERS) as tmp:
        result = _train(kind, train, val, tmp, model_cfg, train_cfg, stop_after, resume, data_root)
    result.out_dir = Path(out_dir)
    return result


def _rng_state(extra: dict) -> dict:
    import random

    import numpy as np

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, pstate, gauss = random.getstate()
    out = {"torch": torch.get_rng_state(), "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)),
                                                      "pos": int(pos), "has_gauss": int(has_gauss),
                                                      "cached_gaussian": float(cached)},
           "python": {"version": version, "state": list(pstate), "gauss": gauss}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    out.update({k: g.get_state() for k, g in extra.items()})
    return out


def _set_rng_state(state: dict, extra: dict) -> None:
    import random

    import numpy as np

    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        try:
            torch.cuda.set_rng_state_all(state["cuda"])
        except Exception:  # noqa: BLE001 - another number of devices: the CUDA streams are not used by training
            pass
    for k, g in extra.items():
        g.set_state(state[k])


def _all_finite(loss: torch.Tensor, world: int) -> bool:
    ok = torch.isfinite(loss.detach()).to(torch.float32).reshape(1)
    if world > 1:
        import torch.distributed as dist

        dist.all_reduce(ok, op=dist.ReduceOp.MIN)
    return bool(ok.item() > 0)


def _gather_logs(logs: dict, world: int) -> dict:
    """The logs of the global batch: per-rank values combined as :func:`_mean_logs` does over steps."""
    if world == 1:
        return logs
    import torch.distributed as dist

    parts = [None] * world
    dist.all_gather_object(parts, logs)
    return _mean_logs(parts)


def _broadcast_flag(flag: bool, world: int) -> bool:
    if world == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0])
    dist.broadcast(t, 0)
    return bool(t.item() > 0)


def _train(kind, train, val, out, model_cfg, train_cfg, stop_after=None, resume=None, data_root=None) -> TrainResult:
    from .windows import GlobalBatchSampler, as_windows, collate_windows, first_windows

    prev_threads = torch.get_num_threads()
    try:
        return _train_inner(kind, as_windows(train), as_windows(val), out, model_cfg, train_cfg, stop_after, resume,
                            data_root, GlobalBatchSampler, collate_windows, first_windows)
    finally:
        if torch.get_num_threads() != prev_threads:
            torch.set_num_threads(prev_threads)  # no process-wide side effect of TrainConfig.threads


def _train_inner(kind, train, val, out, model_cfg, train_cfg, stop_after, resume, data_root, GlobalBatchSampler,
                 collate_windows, first_windows) -> TrainResult:
    rank, world = _dist()
    mcfg = (model_cfg or ELWMConfig()).validate()
    tcfg = (train_cfg or TrainConfig()).validate()
    device = torch_device(tcfg.device)
    if tcfg.threads > 0:
        torch.set_num_threads(tcfg.threads)
    probe = first_windows(train, 1, frames=False)
    mcfg = adapt_config(mcfg, probe) if resume is None else mcfg
    if len(train) < tcfg.batch_size:
        raise ArgumentError(f"training split has {len(train)} windows, fewer than batch_size={tcfg.batch_size}")
    if len(val) < 1:
        raise ArgumentError("validation split has no windows")
    if stop_after is not None and stop_after < 1:
        raise ArgumentError(f"stop_after must be >= 1, got {stop_after}")

    torch.manual_seed(tcfg.seed)
    model = build_model(kind, mcfg)
    if resume is None:
        model.fit_normalizers(train)
    else:
        model.load_state_dict(resume["state_dict"])
    model.to(device).train()
    ddp = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ddp = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                      forward_sync_buffers=False)  # buffers (normalisers) are fitted identically
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sampler = GlobalBatchSampler(len(train), tcfg.batch_size, tcfg.seed + 1, rank, world)
    sig_gen = torch.Generator().manual_seed(tcfg.seed + 2)
    loader_gen = torch.Generator().manual_seed(tcfg.seed + 3)  # seeds DataLoader workers (and nothing else)
    val_n = min(len(val), tcfg.val_windows)

    history, window_logs = [], []
    best = (math.inf, None, None)  # (val loss, step, state_dict)
    best_any = (math.inf, None, None)
    skipped, first_step, elapsed_before = 0, 1, 0.0
    if resume is not None:
        r = resume["resume"]
        opt.load_state_dict(r["optimizer"])
        sampler.load_state_dict(r["sampler"])
        _set_rng_state(r["rng"], {"sigreg": sig_gen, "loader": loader_gen})
        history = list(r["history"])
        window_logs = list(r["window_logs"])
        skipped, elapsed_before = int(r["skipped_steps"]), float(r["elapsed_s"])
        first_step = int(resume["step"]) + 1
        for key in ("best", "best_any"):
            b = r[key]
            if b is not None:
                val_b = (float(b["loss"]), int(b["step"]), b["state_dict"])
                if key == "best":
                    best = val_b
                else:
                    best_any = val_b
    loader = torch.utils.data.DataLoader(train, batch_sampler=sampler, collate_fn=collate_windows,
                                         num_workers=tcfg.workers, generator=loader_gen,
                                         persistent_workers=False)
    start = time.monotonic()
    truncated = False
    bar = None
    if tcfg.progress and rank == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=tcfg.steps, initial=first_step - 1, desc=f"train {kind}", unit="step")

    def evaluate(step: int):
        nonlocal best, best_any
        v = validate(model, val, tcfg, device, n=val_n)
        rec = {"step": step, "time_s": elapsed_before + time.monotonic() - start,
               "train": _mean_logs(window_logs) if window_logs else {}, "val": v, "skipped_steps": skipped,
               "truncated_by_time_limit": truncated}
        history.append(rec)
        window_logs.clear()
        snap = lambda: {k: t.detach().cpu().clone() for k, t in model.state_dict().items()}  # noqa: E731
        score = v[tcfg.select_on]
        if score < best_any[0]:
            best_any = (score, step, snap())
        if _selectable(kind, v, tcfg) and score < best[0]:
            best = (score, step, snap())
        if out is not None:
            write_json(out / "history.json", history)
            if len(history) >= 2:
                plot_loss_curves(history, out / "loss_curves.png", title=f"{kind} world model")
        return v

    if resume is None and rank == 0:
        evaluate(0)
    elif out is not None and history:
        write_json(out / "history.json", history)
        if len(history) >= 2:
            plot_loss_curves(history, out / "loss_curves.png", title=f"{kind} world model")
    step = first_step - 1
    last = tcfg.steps if stop_after is None else min(tcfg.steps, step + stop_after)
    batches = iter(loader) if step < last else None
    for step in range(first_step, last + 1):
        batch = next(batches)
        for g in opt.param_groups:
            g["lr"] = _lr_at(step - 1, tcfg)
        batch = batch.to(device)
        res = ddp(batch, tcfg, sig_gen, gather=world > 1)
        if not _all_finite(res.loss, world):
            skipped += 1
            continue
        opt.zero_grad(set_to_none=True)
        res.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        logs = _gather_logs(res.logs, world)
        window_logs.append(logs)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{logs['loss']:.4f}")
        truncated = _broadcast_flag(tcfg.max_minutes is not None and step < tcfg.steps
                                    and elapsed_before + time.monotonic() - start > 60.0 * tcfg.max_minutes, world)
        if rank == 0 and (step % tcfg.eval_every == 0 or step == tcfg.steps or truncated):
            evaluate(step)
        if truncated:
            break
    if bar is not None:
        bar.close()
    del batches

    elapsed = elapsed_before + time.monotonic() - start
    run_info = {"steps_run": step, "truncated_by_time_limit": truncated}
    if rank != 0:
        model.eval()
        return TrainResult(model=model, history=[], out_dir=None, elapsed_s=elapsed, steps_run=step,
                           steps_planned=tcfg.steps, truncated_by_time_limit=truncated)
    if out is not None:
        pack = lambda b: None if b[2] is None else {"loss": b[0], "step": b[1], "state_dict": b[2]}  # noqa: E731
        state = {
            "optimizer": opt.state_dict(),
            "rng": _rng_state({"sigreg": sig_gen, "loader": loader_gen}),
            "sampler": sampler.state_dict(step),
            "history": history,
            "window_logs": window_logs,
            "best": pack(best),
            "best_any": pack(best_any),
            "skipped_steps": skipped,
            "elapsed_s": elapsed,
            "world_size": world,
            "data": None if data_root is None else str(data_root),
        }
        save_checkpoint(out / LAST_NAME, model, tcfg, step, history[-1]["val"], resume=state, **run_info)
    chosen = best if best[2] is not None else best_any
    note = (f"lowest validation {tcfg.select_on} under the energy-residual bound" if best[2] is not None else
            f"no evaluation met the energy-residual bound; lowest validation {tcfg.select_on}")
    model.load_state_dict(chosen[2])
    model.eval()
    best_val = next(h["val"] for h in history if h["step"] == chosen[1])
    if out is not None:
        save_checkpoint(out / CHECKPOINT_NAME, model, tcfg, chosen[1], best_val, **run_info)
        write_json(out / "config.json", {
            "model": kind, "config": asdict(mcfg), "train_config": asdict(tcfg), "params": model.num_parameters(),
            "selected_step": chosen[1], "selection": note, "steps_run": step, "steps_planned": tcfg.steps,
            "truncated_by_time_limit": truncated, "elapsed_s": elapsed, "world_size": world,
            "resumable": step < tcfg.steps,
        })
    return TrainResult(model=model, history=history, best_step=chosen[1], best_val=best_val, out_dir=out,
                       elapsed_s=elapsed, steps_run=step, steps_planned=tcfg.steps, truncated_by_time_limit=truncated)


def default_loader(root, split: str):
    """The windows of ``split`` at ``root`` that training reads: cut on demand (``load_split``, history 8,
    horizon 8, stride 4)."""
    from ..data import load_split

    return load_split(root, split, history=8, horizon=8, stride=4)


def train_from_root(kind: str, root, out_dir, quick: bool = False, loader=None, device: str | None = None,
                    force: bool = False, stop_after: int | None = None, model_overrides: dict | None = None,
                    **overrides) -> TrainResult:
    """Train on the ``train`` / ``val`` splits of the dataset at ``root`` with the quick or default preset.

    ``loader(root, split)`` returns a window dataset or a ``WMBatch`` and defaults to :func:`default_loader`
    (windows cut on demand); ``overrides`` replace fields of the :class:`TrainConfig` preset (e.g.
    ``steps=100``), ``model_overrides`` fields of the :class:`ELWMConfig` preset. ``force`` lets an existing
    ``out_dir`` be replaced; it is checked before the data are loaded. ``stop_after``: see
    :func:`train_world_model`.
    """
    if loader is None:
        loader = default_loader
    mcfg, tcfg = preset(quick)
    mcfg = replace(mcfg, **(model_overrides or {})).validate()
    if device is not None:
        overrides["device"] = device
    tcfg = replace(tcfg, **overrides).validate()
    build_model(kind, mcfg)  # an unknown kind fails before the data are loaded
    if out_dir is not None and _dist()[0] == 0:
        check_training_folder(out_dir, force)
    train = loader(root, "train")
    val = loader(root, "val")
    return train_world_model(kind, train, val, out_dir, mcfg, tcfg, force=force, stop_after=stop_after,
                             data_root=root)


#: TrainConfig fields a resumed run may change (they do not alter the optimisation; ``steps`` extends the run).
RESUME_OVERRIDES = ("steps", "device", "threads", "max_minutes", "progress", "workers")


def read_resume_state(run_dir) -> dict:
    """The verified ``last.pt`` of a training folder, with its resume state (raises ArgumentError when the folder
    or its ``last.pt`` is missing, CheckpointError when that file is corrupted or holds no resume state)."""
    import os

    from ..errors import CheckpointError
    from .checkpoint import check_state_dict, read_checkpoint
    from .config import config_from_dict

    d = Path(run_dir)
    if not d.is_dir():
        raise ArgumentError(f"--resume: no training folder {os.fspath(d)!r}")
    p = d / LAST_NAME
    if not p.is_file():
        raise ArgumentError(f"--resume: {os.fspath(d)!r} holds no {LAST_NAME} (not a training folder of pcntf)")
    data = read_checkpoint(p)
    where = f"--resume checkpoint {os.fspath(p)!r}"
    r = data.get("resume")
    keys = ("optimizer", "rng", "sampler", "history", "window_logs", "best", "best_any", "skipped_steps",
            "elapsed_s")
    if not isinstance(r, dict) or any(k not in r for k in keys):
        raise CheckpointError(f"{where} holds no resume state (written before resumable checkpoints, or not a "
                              "last.pt); retrain from scratch")
    if not data.get("train_config"):
        raise CheckpointError(f"{where} holds no training configuration")
    try:
        mcfg = config_from_dict(ELWMConfig, data["config"]).validate()
        tcfg = config_from_dict(TrainConfig, data["train_config"]).validate()
        model = build_model(data["model"], mcfg)
    except Exception as exc:  # noqa: BLE001 - invalid or wrongly typed fields
        raise CheckpointError(f"{where}: its configuration does not build a model ({exc})") from None
    check_state_dict(model, data["state_dict"], where)
    data["_model_cfg"], data["_train_cfg"], data["_path"] = mcfg, tcfg, p
    return data


def resume_training(run_dir, train, val, stop_after: int | None = None, model: str | None = None,
                    data_root=None, **overrides) -> TrainResult:
    """Continue the run whose folder is ``run_dir`` (its ``last.pt``) on the same ``train`` / ``val`` windows
    and write the folder back (replaced whole when training ends). The optimizer, RNG and sampler states, the
    history and the best weights so far are restored, so that ``N`` steps, a resume, and ``M`` more steps give
    the run of ``N + M`` steps exactly (on CPU). ``overrides`` may change :data:`RESUME_OVERRIDES` only
    (``steps`` extends a finished run; the learning-rate schedule then follows the new step count)."""
    data = read_resume_state(run_dir)
    if model is not None and model != data["model"]:
        raise ArgumentError(f"--model {model} but {str(data['_path'])!r} holds a {data['model']} run")
    bad = sorted(set(overrides) - set(RESUME_OVERRIDES))
    if bad:
        raise ArgumentError(f"a resumed run cannot change {', '.join(bad)}")
    tcfg = replace(data["_train_cfg"], **overrides).validate()
    if data["step"] >= tcfg.steps:
        raise ArgumentError(f"the run in {str(run_dir)!r} already ran its {tcfg.steps} steps; pass --steps N "
                            f"(N > {data['step']}) to extend it")
    return train_world_model(data["model"], train, val, run_dir, data["_model_cfg"], tcfg, force=True,
                             stop_after=stop_after, resume=data,
                             data_root=data_root if data_root is not None else data["resume"].get("data"))


def check_training_folder(out_dir, force: bool) -> None:
    """Raise :class:`ArgumentError` now if ``out_dir`` could not be replaced at the end of training."""
    from ..io import claim_folder

    claim_folder(out_dir, force, "training folder", TRAINING_MARKERS)
