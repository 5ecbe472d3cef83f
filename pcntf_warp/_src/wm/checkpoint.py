"""Checkpoints: ``state_dict`` + configuration dataclasses, written atomically, rebuilt by :func:`load_checkpoint`.

Layout of the file (a ``torch.save`` dict of plain types, loadable with ``weights_only=True``)::

    {"format": 1, "model": "elwm" | "generic", "config": asdict(ELWMConfig), "train_config": asdict(TrainConfig),
     "state_dict": ..., "step": int, "metrics": {...}}
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import torch

from ..errors import ArgumentError
from ..io import atomic_path
from .config import ELWMConfig, TrainConfig, config_from_dict
from .models import build_model

FORMAT = 1
CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(path, model, train_cfg: TrainConfig | None = None, step: int = 0, metrics: dict | None = None):
    """Write ``model`` (its kind, config and weights) to ``path`` atomically."""
    payload = {
        "format": FORMAT,
        "model": model.kind,
        "config": asdict(model.cfg),
        "train_config": asdict(train_cfg) if train_cfg is not None else None,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "step": int(step),
        "metrics": dict(metrics or {}),
    }
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(payload, tmp)


def resolve_checkpoint(path) -> Path:
    """``path`` itself if it is a file, else ``path/checkpoint.pt`` (a training output folder)."""
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    if not p.is_file():
        raise ArgumentError(f"no world-model checkpoint at {os.fspath(p)!r}")
    return p


def read_checkpoint(path) -> dict:
    """The raw checkpoint dict (file or training folder)."""
    p = resolve_checkpoint(path)
    data = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("model") not in ("elwm", "generic"):
        raise ArgumentError(f"{os.fspath(p)!r} is not a pcntf world-model checkpoint (format {FORMAT})")
    return data


def load_checkpoint(path, device="cpu"):
    """Rebuild the model saved at ``path`` (file or training folder) on ``device``, in eval mode."""
    data = read_checkpoint(path)
    cfg = config_from_dict(ELWMConfig, data["config"])
    model = build_model(data["model"], cfg)
    model.load_state_dict(data["state_dict"])
    return model.to(device).eval()


def train_config_of(data: dict) -> TrainConfig | None:
    tc = data.get("train_config")
    return config_from_dict(TrainConfig, tc) if tc else None
