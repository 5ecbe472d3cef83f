"""Checkpoints: ``state_dict`` + configuration dataclasses, written atomically, rebuilt by :func:`load_checkpoint`.

Layout of the file (a ``torch.save`` dict of plain types, loadable with ``weights_only=True``)::

    {"format": 1, "model": "elwm" | "generic", "config": asdict(ELWMConfig), "train_config": asdict(TrainConfig),
     "state_dict": ..., "step": int, "metrics": {...}, "steps_run": int, "truncated_by_time_limit": bool,
     ["resume": {...} (last.pt only: optimizer, RNG, sampler states, history, best weights so far),]
     "sha256": hex digest of everything else}

Loading checks everything before a model is used: the file unpickles (a truncated, zeroed or random file is a
:class:`~pcntf_warp._src.errors.CheckpointError` naming it), the stored SHA-256 matches the content (a flipped bit
that still unpickles), the configuration builds a model, the ``state_dict`` has that model's keys with its shapes
and dtypes (the first mismatched key is named), every tensor is finite (the first non-finite one is named), and,
when asked, the kind is the expected one (``--elwm`` given a generic checkpoint). Checkpoints written before the
hash existed load without the hash check.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import asdict
from pathlib import Path

import torch

from ..errors import ArgumentError, CheckpointError, PcntfError
from ..io import atomic_path
from .config import ELWMConfig, TrainConfig, config_from_dict
from .models import build_model

FORMAT = 1
CHECKPOINT_NAME = "checkpoint.pt"
KINDS = ("elwm", "generic")
_ARTICLE = {"elwm": "an ELWM", "generic": "a generic"}


def content_hash(payload: dict) -> str:
    """SHA-256 of a checkpoint dict without its ``"sha256"`` entry: the metadata as canonical JSON, then every
    tensor's name, dtype, shape and bytes in key order."""
    h = hashlib.sha256()
    meta = {k: v for k, v in payload.items() if k not in ("state_dict", "sha256", "resume")}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for name in sorted(payload["state_dict"]):
        _hash_tensor(h, name, payload["state_dict"][name])
    if "resume" in payload:  # training state of last.pt: a tree of dicts, lists, tensors and plain values
        h.update(b"\0resume\0")
        _hash_tree(h, "resume", payload["resume"])
    return h.hexdigest()


def _hash_tensor(h, name: str, t: torch.Tensor) -> None:
    h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
    h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes()
             if t.dtype == torch.bfloat16 else t.detach().cpu().contiguous().numpy().tobytes())


def _hash_tree(h, path: str, obj) -> None:
    if isinstance(obj, torch.Tensor):
        _hash_tensor(h, path, obj)
    elif isinstance(obj, dict):
        h.update(f"\0{path}{{{len(obj)}\0".encode())
        for k in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            _hash_tree(h, f"{path}.{k}", obj[k])
    elif isinstance(obj, (list, tuple)):
        h.update(f"\0{path}[{len(obj)}\0".encode())
        for i, v in enumerate(obj):
            _hash_tree(h, f"{path}.{i}", v)
    else:
        h.update(f"\0{path}={json.dumps(obj, default=str)}\0".encode())


def save_checkpoint(path, model, train_cfg: TrainConfig | None = None, step: int = 0, metrics: dict | None = None,
                    steps_run: int | None = None, truncated_by_time_limit: bool = False, resume: dict | None = None):
    """Write ``model`` (its kind, config and weights, with a content hash) to ``path`` atomically.

    ``steps_run`` is the number of optimisation steps the training ran (default ``step``);
    ``truncated_by_time_limit`` records that ``TrainConfig.max_minutes`` ended it before ``TrainConfig.steps``;
    ``resume`` (``last.pt``) is the training state a resumed run continues from (optimizer, RNG and sampler
    states, history, best weights so far), covered by the content hash as well."""
    payload = {
        "format": FORMAT,
        "model": model.kind,
        "config": asdict(model.cfg),
        "train_config": asdict(train_cfg) if train_cfg is not None else None,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "step": int(step),
        "metrics": dict(metrics or {}),
        "steps_run": int(step if steps_run is None else steps_run),
        "truncated_by_time_limit": bool(truncated_by_time_limit),
    }
    if resume is not None:
        payload["resume"] = resume
    payload["sha256"] = content_hash(payload)
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(payload, tmp)


def resolve_checkpoint(path, label: str | None = None) -> Path:
    """``path`` itself if it is a file, else ``path/checkpoint.pt`` (a training output folder); ``label`` (e.g.
    ``"--elwm"``) says in the message which argument named it."""
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    if not p.is_file():
        raise ArgumentError(f"{label + ': ' if label else ''}no world-model checkpoint at {os.fspath(p)!r}")
    return p


def read_checkpoint(path, label: str | None = None) -> dict:
    """The raw checkpoint dict (file or training folder), its structure and content hash checked; ``label`` as
    in :func:`resolve_checkpoint`."""
    p = resolve_checkpoint(path, label)
    where = f"{label + ' ' if label else ''}checkpoint {os.fspath(p)!r}"
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols before failing on them
            warnings.simplefilter("ignore")
            data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - truncated, zeroed, random bytes, a foreign pickle ...
        raise CheckpointError(f"{where} is not a readable torch checkpoint (truncated or corrupted?): "
                              f"{_why(exc, sentence=True)}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("model") not in KINDS:
        raise CheckpointError(f"{where} is not a pcntf world-model checkpoint (format {FORMAT})")
    for key, types in (("config", dict), ("state_dict", dict), ("step", int)):
        if not isinstance(data.get(key), types):
            raise CheckpointError(f"{where}: key {key!r} must be a {types.__name__}, got "
                                  f"{type(data.get(key)).__name__}")
    for name, t in data["state_dict"].items():
        if not isinstance(name, str) or not isinstance(t, torch.Tensor):
            raise CheckpointError(f"{where}: state_dict entry {name!r} is not a tensor")
    if "sha256" in data:
        try:
            digest = content_hash(data)
        except Exception as exc:  # noqa: BLE001 - whatever a corrupted tensor raises
            raise CheckpointError(f"{where}: content cannot be hashed ({_why(exc)}); the file is corrupted") from None
        if digest != data["sha256"]:
            raise CheckpointError(f"{where}: content does not match its stored SHA-256 (the file is corrupted, e.g. "
                                  "a flipped bit); retrain or copy it again")
    return data


def load_checkpoint(path, device="cpu", expect: str | None = None, label: str | None = None):
    """Rebuild the model saved at ``path`` (file or training folder) on ``device``, in eval mode.

    ``expect`` (``"elwm"`` or ``"generic"``) rejects a checkpoint of the other kind; ``label`` (e.g. ``"--elwm"``)
    says in messages which argument named the checkpoint."""
    data = read_checkpoint(path, label)
    p = resolve_checkpoint(path)
    where = f"{label + ' ' if label else ''}checkpoint {os.fspath(p)!r}"
    if expect is not None and data["model"] != expect:
        raise CheckpointError(f"{where} holds {_ARTICLE[data['model']]} world model, expected "
                              f"{_ARTICLE[expect]} one" + (" (are --elwm and --generic swapped?)" if label else ""))
    model = _build(data, where)
    check_state_dict(model, data["state_dict"], where)
    model.load_state_dict(data["state_dict"])
    return model.to(device).eval()


def _build(data: dict, where: str):
    try:
        cfg = config_from_dict(ELWMConfig, data["config"]).validate()
        return build_model(data["model"], cfg)
    except PcntfError as exc:
        raise CheckpointError(f"{where}: its model configuration is invalid ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - a wrongly typed field
        raise CheckpointError(f"{where}: its model configuration does not build a model ({_why(exc)})") from None


def check_state_dict(model, state: dict, where: str) -> None:
    """Raise :class:`CheckpointError` naming the first key of ``state`` that ``model`` lacks, misses, or whose
    shape or dtype differs, or the first tensor with a non-finite value."""
    expected = model.state_dict()
    for name in expected:
        if name not in state:
            raise CheckpointError(f"{where}: state_dict lacks {name!r}, which its {model.kind} configuration has")
    for name in state:
        if name not in expected:
            raise CheckpointError(f"{where}: state_dict has {name!r}, which its {model.kind} configuration lacks")
    for name, ref in expected.items():
        t = state[name]
        if tuple(t.shape) != tuple(ref.shape) or t.dtype != ref.dtype:
            raise CheckpointError(f"{where}: tensor {name!r} is {str(t.dtype).removeprefix('torch.')} "
                                  f"{list(t.shape)}, expected {str(ref.dtype).removeprefix('torch.')} "
                                  f"{list(ref.shape)} from its configuration")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{where}: tensor {name!r} holds non-finite values (NaN or infinity)")


def check_compatible(model, batch, where: str, data_where: str) -> None:
    """Raise :class:`CheckpointError` if ``model`` cannot read the windows of ``batch`` (a checkpoint trained on
    another camera size, history, proprio or meta layout, control period, or a shorter horizon)."""
    cfg = model.cfg
    pairs = (("history", cfg.history, batch.history), ("image_hw", tuple(cfg.image_hw), tuple(batch.rgbd.shape[-2:])),
             ("proprio_dim", cfg.proprio_dim, batch.proprio.shape[-1]), ("meta_dim", cfg.meta_dim,
                                                                         batch.meta.shape[-1]),
             ("action_dim", cfg.action_dim, batch.actions.shape[-1]))
    for name, mine, theirs in pairs:
        if mine != theirs:
            raise CheckpointError(f"{where} was trained with {name} {mine}, but {data_where} has {theirs}")
    if abs(float(cfg.dt) - float(batch.dt)) > 1e-9:
        raise CheckpointError(f"{where} was trained with dt {cfg.dt}, but {data_where} has {batch.dt}")
    if cfg.horizon > batch.horizon:
        raise CheckpointError(f"{where} predicts {cfg.horizon} steps, but {data_where} has windows of "
                              f"{batch.horizon} future steps")


def train_config_of(data: dict) -> TrainConfig | None:
    tc = data.get("train_config")
    return config_from_dict(TrainConfig, tc) if tc else None


def _why(exc: BaseException, sentence: bool = False) -> str:
    """``Type: first line`` of an exception (only its first sentence with ``sentence``: torch's are long)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if sentence and ". " in text:
        text = text[: text.index(". ")]
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
