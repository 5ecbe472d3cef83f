"""On-disk format of interaction datasets, and windows cut from them for world models.

A dataset folder holds ``manifest.json`` (format version, the :class:`~.generate.DatasetConfig`, the scene list,
the robot configurations, the held-out ids, per-split episode counts and the field table) and one ``<split>.npz``
per split with arrays indexed ``[episode, step, ...]`` (``T`` steps of 0.1 s). The arrays are declared once, in
:data:`~.fields.SHARD_FIELDS` (name, dtype, shape, meaning, units); the manifest's ``fields`` table is that
declaration written out, and every shard is checked against it.

A dataset is built in a temporary sibling folder and renamed into place only when complete
(:func:`~pcntf_warp._src.io.atomic_folder`), so an interrupted or killed run leaves the old dataset (or none),
never a mix; an existing dataset is replaced only with ``force`` (``--force``). Every shard is checked against the manifest when
it is read (:func:`load_episodes`): the zip's CRC, each array's dtype and shape, finite values in every float
array, ids inside the manifest's tables; a failure raises :class:`~pcntf_warp._src.errors.DatasetError` naming the
shard and the array.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import ArgumentError, DatasetError
from ..io import atomic_folder, atomic_path, write_json
from .fields import SHARD_FIELDS, shard_shape
from .paths import DEFAULT_DATA, QUICK_DATA  # noqa: F401  (public through pcntf_warp.data)
from .generate import SPLITS, DatasetConfig, config_json, plan_episodes, scene_specs, simulate_episodes

FORMAT_VERSION = 2  # 2: extrapolation splits, kinetic energy, regime values, episode ids

#: Files of which an existing folder must hold at least one to be replaced by a new dataset.
DATASET_MARKERS = ("manifest.json", "scenes", *(f"{s}.npz" for s in SPLITS))


def generate_dataset(root, config: DatasetConfig = DatasetConfig(), progress: bool = True,
                     force: bool = False, workers: int | None = None, ray_address: str | None = None) -> dict:
    """Simulate every split of ``config`` and write the dataset to ``root``; return the manifest.

    An existing, non-empty ``root`` is replaced (atomically) only when ``force`` is true; the new dataset is built
    beside it and swapped in whole at the end. ``workers`` local processes (default 1: serially) or Ray tasks at
    ``ray_address`` share the episodes (:mod:`pcntf_warp._src.parallel`); the dataset is identical either way.
    """
    from ..parallel import Workers
    from .generate import WORKER_MODULES, warm_kernels

    # bad arguments and an unreachable cluster fail here, before any folder is touched
    with Workers(workers, ray_address, warm=warm_kernels, preload=WORKER_MODULES) as pool, \
            atomic_folder(root, force, "dataset folder", DATASET_MARKERS) as tmp:
        manifest = _write_dataset(tmp, config, progress, pool)
    return manifest


def _write_dataset(root: Path, config: DatasetConfig, progress: bool, workers=None) -> dict:
    from tqdm import tqdm

    from ..parallel import Workers
    from ..scenes.authoring import write_scene
    from ..scenes.loader import load_scene
    from ..scenes.suites import generate
    from ..sim.config import SimConfig

    (root / "scenes").mkdir(parents=True, exist_ok=True)
    scenes = []
    for suite, seed in tqdm(scene_specs(config), desc="scenes", disable=not progress):
        path = scene_path(root, f"{suite}:{seed}")
        write_scene(generate(suite, seed), path)
        scenes.append(load_scene(path))
    plans = plan_episodes(config, scenes)
    counts = {}
    workers = workers if workers is not None else Workers()
    for split in SPLITS:
        split_plans = [p for p in plans if p.split == split]
        with tqdm(total=len(split_plans) * config.steps, desc=f"simulate {split}", unit="robot-step",
                  disable=not progress) as bar:
            episodes = simulate_episodes(split_plans, scenes, config, progress=bar, workers=workers)
        with atomic_path(root / f"{split}.npz", suffix=".npz") as tmp:
            np.savez(tmp, **episodes.arrays)
        counts[split] = len(episodes)
    manifest = {"format_version": FORMAT_VERSION, "config": config_json(config), "episodes": counts,
                "dt": SimConfig().dt, "fields": _FIELDS}
    write_json(root / "manifest.json", manifest)  # last: a folder with a manifest is complete
    return manifest


def ensure_dataset(root, quick: bool, progress: bool = True):
    """The dataset at ``root``, simulated first when the folder does not exist or is empty."""
    r = Path(root)
    if not (r / "manifest.json").exists():
        if r.is_dir() and any(r.iterdir()):
            raise DatasetError(f"dataset folder {str(root)!r} holds no manifest.json (an incomplete or foreign "
                               f"folder); run `pcntf data generate --out {root} --force` to replace it")
        generate_dataset(root, DatasetConfig.quick() if quick else DatasetConfig(), progress=progress)
    return root


def scene_path(root, name: str) -> Path:
    """The USD file of a dataset scene named ``suite:seed`` in the manifest (``root/scenes/<suite>_<seed>.usda``)."""
    suite, _, seed = name.partition(":")
    return Path(root) / "scenes" / f"{suite}_{seed}.usda"


def load_dataset_scenes(root, manifest: dict | None = None) -> list:
    """The scenes of a dataset, indexed as its ``scene_id`` (the manifest's ``config.scenes`` order)."""
    from ..scenes.loader import load_scene

    manifest = load_manifest(root) if manifest is None else manifest
    return [load_scene(scene_path(root, name)) for name in manifest["config"]["scenes"]]


def load_manifest(root) -> dict:
    """The manifest of the dataset at ``root``, checked for the keys the loaders use."""
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise ArgumentError(f"{str(root)!r} is not a dataset folder (no manifest.json); run `pcntf data generate`")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArgumentError(f"{str(path)!r} is not valid JSON ({exc}); regenerate the dataset") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{str(path)!r}: expected a JSON object, got {type(manifest).__name__}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ArgumentError(f"{str(path)!r}: dataset format {manifest.get('format_version')} is not "
                            f"{FORMAT_VERSION}; regenerate it")
    _check_manifest(manifest, path)
    return manifest


def _check_manifest(m: dict, path: Path) -> None:
    def bad(key, expected):
        raise DatasetError(f"{str(path)!r}: key {key!r} must be {expected}; regenerate the dataset")

    episodes = m.get("episodes")
    if not isinstance(episodes, dict) or not episodes or not set(episodes) <= set(SPLITS):
        bad("episodes", f"an object with split names among {list(SPLITS)}")
    for split, count in episodes.items():
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            bad(f"episodes.{split}", "an integer >= 1")
    cfg = m.get("config")
    if not isinstance(cfg, dict):
        bad("config", "an object")
    for key in ("steps", "camera_width", "camera_height"):
        v = cfg.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            bad(f"config.{key}", "an integer >= 1")
    for key in ("scenes", "configs", "surfaces"):
        if not isinstance(cfg.get(key), list) or not cfg[key]:
            bad(f"config.{key}", "a non-empty list")
    dt = m.get("dt")
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        bad("dt", "a finite number > 0")


def shard_layout(manifest: dict, split: str) -> dict:
    """``{field: (dtype, shape)}`` every array of the split's shard must have, from the manifest."""
    cfg = manifest["config"]
    sizes = (manifest["episodes"][split], cfg["steps"], cfg["camera_height"], cfg["camera_width"])
    return {f.name: (np.dtype(f.dtype), shard_shape(f, *sizes)) for f in SHARD_FIELDS}


def load_episodes(root, split: str) -> dict:
    """All arrays of one split (see the module docstring), checked against the manifest.

    Raises :class:`DatasetError` naming the shard and the array when the file is not a readable ``.npz`` (a
    truncated file, a flipped bit caught by the zip CRC), an array is missing or has the wrong dtype or shape, a
    float array holds NaN or infinity, or an id is outside the manifest's tables.
    """
    if split not in SPLITS:
        raise ArgumentError(f"unknown split {split!r}; choose one of {SPLITS}")
    manifest = load_manifest(root)
    path = Path(root) / f"{split}.npz"
    if split not in manifest["episodes"]:
        raise DatasetError(f"{str(Path(root) / 'manifest.json')!r} lists no split {split!r}; regenerate the dataset")
    if not path.is_file():
        raise ArgumentError(f"{str(path)!r} is missing from the dataset; regenerate it")
    layout = shard_layout(manifest, split)
    where = f"dataset shard {str(path)!r}"
    out = {}
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - zipfile.BadZipFile, ValueError, EOFError, OSError ...
        raise DatasetError(f"{where} cannot be read as .npz ({_why(exc)}); regenerate the dataset") from None
    with data:
        if not hasattr(data, "files"):
            raise DatasetError(f"{where} is a single array, not an .npz archive; regenerate the dataset")
        for name, (dtype, shape) in layout.items():
            if name not in data.files:
                raise DatasetError(f"{where} has no array {name!r}; regenerate the dataset")
            try:
                a = data[name]
            except Exception as exc:  # noqa: BLE001 - a bad CRC-32, a truncated member, a corrupted .npy header
                raise DatasetError(f"{where}: array {name!r} cannot be read ({_why(exc)}); regenerate the dataset"
                                   ) from None
            if a.dtype != dtype or a.shape != shape:
                raise DatasetError(f"{where}: array {name!r} is {a.dtype} {list(a.shape)}, expected {dtype} "
                                   f"{list(shape)} from the manifest; regenerate the dataset")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                bad = np.argwhere(~np.isfinite(a))[0].tolist()
                raise DatasetError(f"{where}: array {name!r} holds non-finite values (first at index {bad}); "
                                   "regenerate the dataset")
            out[name] = a
    cfg = manifest["config"]
    for name, table in (("scene_id", "scenes"), ("config_id", "configs"), ("surface_id", "surfaces")):
        ids = out[name]
        if ids.size and (ids.min() < 0 or ids.max() >= len(cfg[table])):
            raise DatasetError(f"{where}: array {name!r} holds ids outside [0, {len(cfg[table])}) "
                               f"(manifest config.{table}); regenerate the dataset")
    return out


def _why(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


#: Per-episode integer labels every window carries.
LABELS = ("scene_id", "surface_id", "config_id", "episode_id")


class WindowDataset:
    """Windows of ``history + horizon`` consecutive steps cut from the episodes of one split, on demand.

    Windows start every ``stride`` steps and never cross episodes. Nothing is materialised up front: the episode
    arrays stay in their stored dtypes (uint8 colour, float16 depth) and a window is cut when it is asked for.
    ``ds[i]`` is one window as a dict of float32 tensors (the window-source protocol of
    :mod:`pcntf_warp._src.wm.windows`, stacked by its ``collate_windows``), ``cut(idx)`` the selected windows as
    one dict of batched tensors (vectorised). The dataset knows nothing of world models: ``wm.as_windows`` wraps
    it into the window source the trainer and evaluator read.

    It is a map-style ``torch.utils.data`` dataset (``__len__`` and ``__getitem__``, what ``DataLoader`` reads)
    without subclassing ``torch.utils.data.Dataset``, so that importing :mod:`pcntf_warp.data` does not import
    torch (the project imports heavy dependencies only when used).
    """

    def __init__(self, arrays: dict, history: int, horizon: int, stride: int, dt: float = 0.1):
        if history < 1 or horizon < 1 or stride < 1:
            raise ArgumentError(f"history, horizon and stride must be >= 1, got {history}, {horizon}, {stride}")
        self.arrays, self.history, self.horizon, self.dt = arrays, history, horizon, dt
        self.stride = stride
        steps = arrays["actions"].shape[1]
        span = history + horizon
        if span > steps:
            raise ArgumentError(f"windows of {span} steps do not fit episodes of {steps} steps")
        starts = np.arange(0, steps - span + 1, stride)
        episodes = np.arange(arrays["actions"].shape[0])
        self.index = np.stack(np.meshgrid(episodes, starts, indexing="ij"), axis=-1).reshape(-1, 2)
        self.image_hw = tuple(int(v) for v in arrays["rgb"].shape[-2:])

    def __len__(self) -> int:
        return len(self.index)

    def labels(self, name: str) -> np.ndarray:
        """Per-window label (``LABELS``, or any per-episode array such as ``regime``)."""
        return self.arrays[name][self.index[:, 0]]

    def __getitem__(self, i) -> dict:
        """Window ``i`` (a dict of tensors, see :mod:`pcntf_warp._src.wm.windows`), cut from the episodes."""
        import torch

        e, s = (int(v) for v in self.index[i])
        sl = slice(s, s + self.history + self.horizon)
        a = self.arrays

        def cut(name):
            return torch.from_numpy(np.array(a[name][e, sl], dtype=np.float32))

        rgb = torch.from_numpy(a["rgb"][e, sl].astype(np.float32) / 255.0)
        depth = torch.from_numpy(a["depth"][e, sl].astype(np.float32))[:, None]
        return {"rgbd": torch.cat([rgb, depth], dim=1), "proprio": cut("proprio"), "actions": cut("actions"),
                "meta": torch.from_numpy(a["meta"][e].astype(np.float32)), "pose": cut("pose"),
                "twist": cut("twist"), "progress": cut("progress"), "kinetic": cut("kinetic"), "energy": cut("energy"),
                "contact": cut("contact"), "regime": torch.from_numpy(a["regime"][e].astype(np.float32)),
                **{k: torch.tensor(int(a[k][e])) for k in LABELS}, "history": self.history, "dt": self.dt}

    def cut(self, idx, frames: bool = True) -> dict:
        """The windows ``idx`` as a dict of batched tensors (the fields of a world-model batch, with ``history``
        and ``dt``); ``frames=False`` leaves ``rgbd`` a zero-stride placeholder (the motion fields only, no image
        memory). ``pcntf_warp.wm.as_windows`` turns this into the world models' batches."""
        import torch

        e, s = self.index[np.asarray(idx, dtype=np.int64).reshape(-1)].T
        steps = s[:, None] + np.arange(self.history + self.horizon)[None]
        a = self.arrays

        def cut(name, dtype=np.float32):
            return torch.from_numpy(np.ascontiguousarray(a[name][e[:, None], steps], dtype=dtype))

        if frames:
            rgb = torch.from_numpy(a["rgb"][e[:, None], steps].astype(np.float32) / 255.0)
            depth = torch.from_numpy(a["depth"][e[:, None], steps].astype(np.float32))[:, :, None]
            rgbd = torch.cat([rgb, depth], dim=2)
        else:
            rgbd = torch.zeros((), dtype=torch.float32).expand(len(e), steps.shape[1], 4, *self.image_hw)
        return dict(rgbd=rgbd, proprio=cut("proprio"), actions=cut("actions"),
                    meta=torch.from_numpy(a["meta"][e].astype(np.float32)), pose=cut("pose"), twist=cut("twist"),
                    progress=cut("progress"), kinetic=cut("kinetic"), energy=cut("energy"),
                    contact=cut("contact"), regime=torch.from_numpy(a["regime"][e].astype(np.float32)),
                    **{k: torch.from_numpy(a[k][e]) for k in LABELS}, history=self.history, dt=self.dt)


def load_split(root, split: str, history: int = 8, horizon: int = 8, stride: int = 4) -> WindowDataset:
    """Windows of one split of the dataset in ``root``."""
    manifest = load_manifest(root)
    return WindowDataset(load_episodes(root, split), history, horizon, stride, dt=float(manifest["dt"]))


#: Field table written into every manifest.
_FIELDS = {f.name: f.describe() for f in SHARD_FIELDS}
