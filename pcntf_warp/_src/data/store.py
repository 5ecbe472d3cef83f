"""On-disk format of interaction datasets, and windows cut from them for world models.

A dataset folder holds ``manifest.json`` (format version, the :class:`~.generate.DatasetConfig`, the scene list,
the robot configurations, the held-out ids, per-split episode counts and the field table below) and one
``<split>.npz`` per split with arrays indexed ``[episode, step, ...]`` (``T`` steps of 0.1 s):

==============  ==========================  ==========================================================
field           dtype, shape                meaning
==============  ==========================  ==========================================================
rgb             uint8 [E, T, 3, H, W]       camera colour (x 1/255 for [0, 1])
depth           float16 [E, T, H, W]        camera depth along the optical axis [m], 0 = no return
proprio         float32 [E, T, 7]           IMU ax, ay [m/s^2], yaw rate [rad/s]; odometry v [m/s],
                                            omega [rad/s]; previous command v, omega
actions         float32 [E, T, 2]           command issued at the step (held for 0.1 s)
meta            float32 [E, 8]              robot meta-information (``wm.batch.META_FIELDS``)
pose            float32 [E, T, 3]           ground-truth x, y [m], yaw [rad] (unwrapped)
twist           float32 [E, T, 2]           ground-truth body speed [m/s] and yaw rate [rad/s]
progress        float32 [E, T]              path length [m] of the step ending at the index
energy          float32 [E, T, 4]           actuator work, slip, rolling, contact dissipation [J]
                                            during the step that *starts* at the index
contact         uint8 [E, T]                1 where the robot touched an obstacle during that step
scene_id        int64 [E]                   index into the manifest's scene list
surface_id      int64 [E]                   index of the ground modifier
config_id       int64 [E]                   index of the robot configuration
episode_seed    int64 [E]                   the episode's seed
==============  ==========================  ==========================================================

Everything is written to temporary files and renamed, manifest last, so an interrupted run leaves no dataset that
looks complete.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import ArgumentError
from ..io import atomic_path, write_json
from ..sim.rollout import SimConfig
from .generate import SPLITS, DatasetConfig, config_json, plan_episodes, scene_specs, simulate_episodes

FORMAT_VERSION = 1


def generate_dataset(root, config: DatasetConfig = DatasetConfig(), progress: bool = True) -> dict:
    """Simulate every split of ``config`` and write the dataset to ``root``; return the manifest."""
    from tqdm import tqdm

    from ..scenes.loader import load_scene
    from ..scenes.authoring import write_scene
    from ..scenes.suites import generate

    root = Path(root)
    (root / "scenes").mkdir(parents=True, exist_ok=True)
    # the manifest is written last: remove an old one first so an interrupted run never looks complete
    (root / "manifest.json").unlink(missing_ok=True)
    scenes = []
    for suite, seed in tqdm(scene_specs(config), desc="scenes", disable=not progress):
        path = root / "scenes" / f"{suite}_{seed}.usda"
        write_scene(generate(suite, seed), path)
        scenes.append(load_scene(path))
    plans = plan_episodes(config, scenes)
    counts = {}
    for split in SPLITS:
        split_plans = [p for p in plans if p.split == split]
        with tqdm(total=len(split_plans) * config.steps, desc=f"simulate {split}", unit="robot-step",
                  disable=not progress) as bar:
            episodes = simulate_episodes(split_plans, scenes, config, progress=bar)
        with atomic_path(root / f"{split}.npz", suffix=".npz") as tmp:
            np.savez(tmp, **episodes.arrays)
        counts[split] = len(episodes)
    manifest = {"format_version": FORMAT_VERSION, "config": config_json(config), "episodes": counts,
                "dt": SimConfig().dt, "fields": _FIELDS}
    write_json(root / "manifest.json", manifest)
    return manifest


def load_manifest(root) -> dict:
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise ArgumentError(f"{str(root)!r} is not a dataset folder (no manifest.json); run `pcntf data generate`")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ArgumentError(f"{str(path)!r} is not valid JSON ({exc}); regenerate the dataset") from None
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ArgumentError(f"{str(path)!r}: dataset format {manifest.get('format_version')} is not "
                            f"{FORMAT_VERSION}; regenerate it")
    return manifest


def load_episodes(root, split: str) -> dict:
    """All arrays of one split (see the module docstring)."""
    if split not in SPLITS:
        raise ArgumentError(f"unknown split {split!r}; choose one of {SPLITS}")
    load_manifest(root)
    path = Path(root) / f"{split}.npz"
    if not path.is_file():
        raise ArgumentError(f"{str(path)!r} is missing from the dataset; regenerate it")
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


class WindowDataset:
    """Windows of ``history + horizon`` consecutive steps cut from the episodes of one split.

    Windows start every ``stride`` steps and never cross episodes. ``batch(idx)`` materialises selected windows as
    a :class:`~pcntf_warp._src.wm.batch.WMBatch` (float32 tensors), ``all()`` every window.
    """

    def __init__(self, arrays: dict, history: int, horizon: int, stride: int, dt: float = 0.1):
        if history < 1 or horizon < 1 or stride < 1:
            raise ArgumentError(f"history, horizon and stride must be >= 1, got {history}, {horizon}, {stride}")
        self.arrays, self.history, self.horizon, self.dt = arrays, history, horizon, dt
        steps = arrays["actions"].shape[1]
        span = history + horizon
        if span > steps:
            raise ArgumentError(f"windows of {span} steps do not fit episodes of {steps} steps")
        starts = np.arange(0, steps - span + 1, stride)
        episodes = np.arange(arrays["actions"].shape[0])
        self.index = np.stack(np.meshgrid(episodes, starts, indexing="ij"), axis=-1).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.index)

    def labels(self, name: str) -> np.ndarray:
        """Per-window label (``scene_id``, ``surface_id``, ``config_id``)."""
        return self.arrays[name][self.index[:, 0]]

    def batch(self, idx):
        import torch

        from ..wm.batch import WMBatch

        e, s = self.index[np.asarray(idx)].T
        steps = s[:, None] + np.arange(self.history + self.horizon)[None]
        a = self.arrays

        def cut(name, dtype=np.float32):
            return torch.from_numpy(np.ascontiguousarray(a[name][e[:, None], steps], dtype=dtype))

        rgb = torch.from_numpy(a["rgb"][e[:, None], steps].astype(np.float32) / 255.0)
        depth = torch.from_numpy(a["depth"][e[:, None], steps].astype(np.float32))[:, :, None]
        return WMBatch(rgbd=torch.cat([rgb, depth], dim=2), proprio=cut("proprio"), actions=cut("actions"),
                       meta=torch.from_numpy(a["meta"][e].astype(np.float32)), pose=cut("pose"), twist=cut("twist"),
                       progress=cut("progress"), scene_id=torch.from_numpy(a["scene_id"][e]),
                       surface_id=torch.from_numpy(a["surface_id"][e]), config_id=torch.from_numpy(a["config_id"][e]),
                       history=self.history, dt=self.dt)

    def all(self):
        return self.batch(np.arange(len(self)))


def load_split(root, split: str, history: int = 8, horizon: int = 8, stride: int = 4) -> WindowDataset:
    """Windows of one split of the dataset in ``root``."""
    manifest = load_manifest(root)
    return WindowDataset(load_episodes(root, split), history, horizon, stride, dt=float(manifest["dt"]))


#: Field table written into every manifest (mirrors the module docstring).
_FIELDS = {
    "rgb": "uint8 [E, T, 3, H, W] camera colour (x 1/255 for [0, 1])",
    "depth": "float16 [E, T, H, W] camera depth along the optical axis [m], 0 = no return",
    "proprio": "float32 [E, T, 7] IMU ax, ay [m/s^2], yaw rate [rad/s]; odometry v [m/s], omega [rad/s]; "
               "previous command v, omega",
    "actions": "float32 [E, T, 2] command issued at the step (held for dt)",
    "meta": "float32 [E, 8] robot meta-information (wm.batch.META_FIELDS)",
    "pose": "float32 [E, T, 3] ground-truth x, y [m], yaw [rad] (unwrapped)",
    "twist": "float32 [E, T, 2] ground-truth body speed [m/s] and yaw rate [rad/s]",
    "progress": "float32 [E, T] path length [m] of the step ending at the index",
    "energy": "float32 [E, T, 4] actuator work, slip, rolling, contact dissipation [J] during the step starting at "
              "the index (future information: not an input)",
    "contact": "uint8 [E, T] 1 where the robot touched an obstacle during the step starting at the index",
    "scene_id": "int64 [E] index into config.scenes",
    "surface_id": "int64 [E] index into config.ground_modifiers",
    "config_id": "int64 [E] index into config.configs",
    "episode_seed": "int64 [E]",
}


def load_windows(root, split: str, history: int = 8, horizon: int = 8, stride: int = 8):
    """Every window of one split as one in-memory :class:`~pcntf_warp._src.wm.batch.WMBatch` (what the world-model
    trainer and evaluator take); ``stride`` 8 keeps about 1 GB of float32 frames for the default training split."""
    return load_split(root, split, history, horizon, stride).all()
