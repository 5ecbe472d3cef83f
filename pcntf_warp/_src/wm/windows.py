"""Training and evaluation windows served lazily: a ``torch.utils.data.Dataset`` protocol, its collate, and the
seeded global-batch sampler of the trainer (single process and DDP).

A *window source* is any map-style dataset with

- ``len(ds)`` windows; ``ds[i]``: one window as a dict of tensors (``rgbd [S, 4, H, W]``, ``proprio [S, 7]``,
  ``actions [S, 2]``, ``meta [8]``, ``pose [S, 3]``, ``twist [S, 2]``, ``progress [S]``, the three int64 labels
  as 0-d tensors) plus ``history`` and ``dt``; :func:`collate_windows` stacks such dicts into a
  :class:`~.batch.WMBatch`;
- ``ds.batch(idx, frames=True)``: the windows ``idx`` as one :class:`~.batch.WMBatch` (vectorised cut);
  with ``frames=False`` its ``rgbd`` is a zero-stride placeholder of the right shape (no memory), for code that
  reads only the motion fields (normalisation statistics, evaluation targets);
- ``history``, ``horizon``, ``dt`` and ``image_hw``.

:class:`~pcntf_warp._src.data.store.WindowDataset` cuts windows from the episode arrays of a dataset split on
demand (nothing is materialised beyond a batch), served here by :class:`DatasetWindows`; :class:`BatchWindows`
serves an in-memory :class:`WMBatch` (synthetic windows, tests) through the same protocol. :func:`as_windows`
accepts either.

:class:`GlobalBatchSampler` draws the *global* batch of every step from one seeded ``torch.Generator`` (a fresh
permutation per epoch, incomplete last batches dropped) and hands each rank its contiguous shard, so that the
sequence of global batches does not depend on the number of processes, and its position can be saved and
restored exactly (:meth:`GlobalBatchSampler.state_dict`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ArgumentError
from .batch import WMBatch

#: Tensor fields of a window, in WMBatch order.
WINDOW_FIELDS = ("rgbd", "proprio", "actions", "meta", "pose", "twist", "progress", "scene_id", "surface_id",
                 "config_id", "episode_id", "kinetic", "energy", "contact", "regime")


def collate_windows(items: list[dict]) -> WMBatch:
    """Stack windows (dicts from a window source's ``__getitem__``) into a :class:`WMBatch`."""
    if not items:
        raise ArgumentError("cannot collate an empty list of windows")
    first = items[0]
    return WMBatch(**{k: torch.stack([it[k] for it in items]) for k in WINDOW_FIELDS},
                   history=int(first["history"]), dt=float(first["dt"]))


def placeholder_frames(n: int, steps: int, hw) -> torch.Tensor:
    """A zero ``[n, steps, 4, H, W]`` float32 tensor that takes no memory (stride 0)."""
    return torch.zeros((), dtype=torch.float32).expand(n, steps, 4, int(hw[0]), int(hw[1]))


class BatchWindows(torch.utils.data.Dataset):
    """An in-memory :class:`WMBatch` served through the window-source protocol (see the module docstring)."""

    def __init__(self, batch: WMBatch):
        self.data = batch
        self.history, self.horizon, self.dt = batch.history, batch.horizon, float(batch.dt)
        self.image_hw = tuple(batch.rgbd.shape[-2:])

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, i) -> dict:
        d = self.data
        out = {k: getattr(d, k)[i] for k in WINDOW_FIELDS}
        out.update(history=d.history, dt=d.dt)
        return out

    def batch(self, idx, frames: bool = True) -> WMBatch:
        idx = torch.as_tensor(np.asarray(idx, dtype=np.int64))
        if frames:
            return self.data.index(idx)
        light = WMBatch(**{k: getattr(self.data, k)[idx] for k in WINDOW_FIELDS if k != "rgbd"},
                        rgbd=placeholder_frames(len(idx), self.data.actions.shape[1], self.image_hw),
                        history=self.data.history, dt=self.data.dt)
        return light


class DatasetWindows(torch.utils.data.Dataset):
    """A dataset's windows (anything with ``cut(idx, frames)`` returning batched fields, e.g.
    :class:`~pcntf_warp._src.data.store.WindowDataset`) served through the window-source protocol."""

    def __init__(self, dataset):
        self.dataset = dataset
        self.history, self.horizon, self.dt = dataset.history, dataset.horizon, float(dataset.dt)
        self.image_hw = tuple(dataset.image_hw)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i) -> dict:
        return self.dataset[i]

    def __getattr__(self, name):  # labels(), arrays, ... of the dataset
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def batch(self, idx, frames: bool = True) -> WMBatch:
        return WMBatch(**self.dataset.cut(idx, frames=frames))


def as_windows(data):
    """A window source for ``data``: a :class:`WMBatch` is wrapped in :class:`BatchWindows`, a dataset with
    ``cut`` (e.g. :class:`~pcntf_warp._src.data.store.WindowDataset`) in :class:`DatasetWindows`; a window source
    is returned as is."""
    if isinstance(data, WMBatch):
        return BatchWindows(data)
    if isinstance(data, (BatchWindows, DatasetWindows)):
        return data
    if hasattr(data, "cut") and hasattr(data, "__getitem__") and hasattr(data, "__len__"):
        return DatasetWindows(data)
    raise ArgumentError(f"expected a WMBatch or a window dataset, got {type(data).__name__}")


def load_windows(root, split: str, history: int = 8, horizon: int = 8, stride: int = 8) -> WMBatch:
    """Every window of one split as one in-memory :class:`WMBatch` (materialised: about 1 GB of float32 frames for
    the default training split at ``stride`` 8). The trainer and the evaluator read
    :func:`pcntf_warp.data.load_split` instead, which cuts windows on demand."""
    from ..data import load_split

    windows = DatasetWindows(load_split(root, split, history, horizon, stride))
    return windows.batch(np.arange(len(windows)))


def first_windows(ds, n: int, frames: bool = True) -> WMBatch:
    """The first ``min(n, len(ds))`` windows of ``ds`` as one batch."""
    return ds.batch(np.arange(min(n, len(ds))), frames=frames)


class GlobalBatchSampler(torch.utils.data.Sampler):
    """Endless batch sampler: global batches of ``batch_size`` windows from seeded per-epoch permutations; each
    rank yields its contiguous shard ``[rank * b, (rank + 1) * b)`` with ``b = batch_size / world_size``.

    The permutation of epoch ``e`` is ``torch.randperm(n, generator=g)`` where ``g`` has drawn the permutations
    of the epochs before it; an epoch has ``n // batch_size`` batches (the rest of the permutation is dropped).
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        if batch_size % world_size:
            raise ArgumentError(f"batch_size={batch_size} is not divisible by the {world_size} processes")
        if n < batch_size:
            raise ArgumentError(f"{n} windows are fewer than batch_size={batch_size}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.per_rank = batch_size // world_size
        self.batches_per_epoch = n // batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self._epoch_states = {0: self.generator.get_state()}
        self._start = (0, 0)

    def __len__(self) -> int:  # one epoch (the iterator itself is endless)
        return self.batches_per_epoch

    def __iter__(self):
        epoch, offset = self._start
        g = torch.Generator()
        g.set_state(self._epoch_states[epoch])
        lo = self.rank * self.per_rank
        while True:
            perm = torch.randperm(self.n, generator=g)
            self._epoch_states[epoch + 1] = g.get_state()
            for old in [e for e in self._epoch_states if e < epoch - 64]:
                del self._epoch_states[old]
            for b in range(offset, self.batches_per_epoch):
                glob = perm[b * self.batch_size : (b + 1) * self.batch_size]
                yield glob[lo : lo + self.per_rank].tolist()
            epoch, offset = epoch + 1, 0

    def global_batch(self, consumed: int) -> list[int]:
        """The global batch drawn after ``consumed`` batches (for tests and single-process references)."""
        epoch, b = divmod(consumed, self.batches_per_epoch)
        g = torch.Generator().manual_seed(self.seed)
        for _ in range(epoch + 1):
            perm = torch.randperm(self.n, generator=g)
        return perm[b * self.batch_size : (b + 1) * self.batch_size].tolist()

    def state_dict(self, consumed: int) -> dict:
        """Where the sampler stands once ``consumed`` batches (since the start of the run) have been used: the
        generator state at the start of that epoch and the offset in it (independent of prefetching)."""
        epoch, offset = divmod(consumed, self.batches_per_epoch)
        if epoch not in self._epoch_states:
            raise RuntimeError(f"sampler state of epoch {epoch} is no longer known")
        for old in [e for e in self._epoch_states if e < epoch]:
            del self._epoch_states[old]
        return {"n": self.n, "batch_size": self.batch_size, "seed": self.seed, "epoch": epoch, "offset": offset,
                "generator": self._epoch_states[epoch].clone()}

    def load_state_dict(self, state: dict) -> None:
        """Restart at the saved position (the dataset size and batch size must be the same)."""
        if state["n"] != self.n or state["batch_size"] != self.batch_size:
            raise ArgumentError(f"cannot resume: the run drew batches of {state['batch_size']} from {state['n']} "
                                f"windows, this one would draw batches of {self.batch_size} from {self.n} "
                                "(another dataset or batch size)")
        epoch = int(state["epoch"])
        self._epoch_states = {epoch: state["generator"].clone()}
        self._start = (epoch, int(state["offset"]))
