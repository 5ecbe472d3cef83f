"""Time-field checkpoints: ``state_dict`` + configuration + scene hash + speed model, written atomically.

Layout (a ``torch.save`` dict of plain types, loadable with ``weights_only=True``)::

    {"format": "pcntf-time-field", "version": 1, "config": asdict(FieldConfig), "speed": asdict(GeoSpeed),
     "scene_hash": sha256 of the scene grid, "box": {"centre": [x, y], "half_extent": h},
     "meta": {...} (training record: scene path, train config, train_s, steps), "state_dict": {...}}

:func:`load_field` checks before a model is used: the file exists and unpickles, is a time-field checkpoint, its
configuration builds a model, the ``state_dict`` has that model's keys and shapes (the first mismatch is named),
every tensor is finite (the first non-finite one is named), and, given a scene grid, the scene hash matches.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import torch

from ..errors import ArgumentError, CheckpointError, PcntfError
from ..io import atomic_path
from .model import FieldConfig, GeoSpeed, TimeField, scene_hash, speed_from_dict

FORMAT, VERSION = "pcntf-time-field", 1
CHECKPOINT_NAME = "field.pt"


def torch_device(name: str) -> torch.device:
    """A torch device for a parsed device name, refusing a CUDA device this machine does not have."""
    if name.startswith("cuda"):
        index = int(name.split(":")[1])
        if not torch.cuda.is_available():
            raise ArgumentError(f"device {name!r} is not available: torch sees no CUDA device")
        if index >= torch.cuda.device_count():
            raise ArgumentError(f"device {name!r} is not available: torch sees {torch.cuda.device_count()} CUDA "
                                "device(s)")
    return torch.device(name)


def save_field(path, model: TimeField, *, speed: GeoSpeed, grid=None, scene_digest: str | None = None,
               meta: dict | None = None) -> Path:
    """Write ``model`` with its configuration, speed model and the scene hash (of ``grid``, or ``scene_digest``)
    to ``path`` atomically."""
    if scene_digest is None:
        if grid is None:
            raise ArgumentError("save_field needs the scene grid (or its hash)")
        scene_digest = scene_hash(grid)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": asdict(model.config),
        "speed": speed.to_dict(),
        "scene_hash": scene_digest,
        "box": {"centre": [float(v) for v in model.centre.tolist()], "half_extent": float(model.half_extent)},
        "meta": dict(meta or {}),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }
    path = Path(path)
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(payload, tmp)
    return path


def load_field(path, *, grid=None, device="cpu") -> tuple[TimeField, dict]:
    """Load a time field saved by :func:`save_field`; returns ``(model in eval mode, payload without weights)``.

    Raises:
        CheckpointError: missing, unreadable or foreign file, bad configuration, wrong keys or shapes,
            non-finite weights, or (``grid`` given) a checkpoint trained on another scene.
    """
    from ..runtime import parse_device

    dev = torch_device(parse_device(device))
    path = Path(path)
    where = f"time-field checkpoint {str(path)!r}"
    if not path.is_file():
        raise CheckpointError(f"{where} does not exist" if not path.exists() else f"{where} is not a file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, zeroed, random bytes, not a torch file
        detail = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{where} cannot be read (corrupted or not a checkpoint): {detail}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{where} is not a time-field checkpoint (format {FORMAT!r} expected)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{where} has version {payload.get('version')!r}, this build reads {VERSION}")
    for key in ("config", "speed", "scene_hash", "box", "state_dict"):
        if key not in payload:
            raise CheckpointError(f"{where} lacks its {key!r} entry")
    try:
        config = FieldConfig.from_dict(payload["config"])
        speed = speed_from_dict(payload["speed"])
        box = payload["box"]
        centre, half = tuple(float(v) for v in box["centre"]), float(box["half_extent"])
        if len(centre) != 2 or not all(math.isfinite(v) for v in (*centre, half)) or half <= 0:
            raise ArgumentError(f"bad scene box {box!r}")
        # a landmark field's grid shape is that of its stored landmark times
        times = payload["state_dict"].get("landmark_times") if isinstance(payload["state_dict"], dict) else None
        grid_shape = tuple(times.shape[1:]) if isinstance(times, torch.Tensor) else None
        model = TimeField(config, centre, half, max_speed=speed.max_speed, landmark_grid=grid_shape)
    except (PcntfError, TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{where} holds an invalid configuration: {exc}") from None
    state = payload["state_dict"]
    expected = model.state_dict()
    if not isinstance(state, dict) or set(state) != set(expected):
        got = set(state) if isinstance(state, dict) else set()
        missing, extra = sorted(set(expected) - got), sorted(got - set(expected))
        raise CheckpointError(f"{where} does not match its configuration: missing keys {missing[:3]}, "
                              f"unexpected keys {extra[:3]}")
    for k, v in expected.items():
        t = state[k]
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != tuple(v.shape):
            shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise CheckpointError(f"{where}: weight {k!r} has shape {shape}, expected {tuple(v.shape)}")
        if not t.is_floating_point():
            raise CheckpointError(f"{where}: weight {k!r} has dtype {t.dtype}, expected floating point")
        if not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{where}: weight {k!r} holds non-finite values")
    model.load_state_dict(state)
    if grid is not None and payload["scene_hash"] != scene_hash(grid):
        raise CheckpointError(f"{where} was trained on another scene (scene hash {payload['scene_hash'][:12]}... "
                              f"!= {scene_hash(grid)[:12]}...)")
    info = {k: v for k, v in payload.items() if k != "state_dict"}
    info["speed_model"] = speed
    return model.to(dev).eval(), info
