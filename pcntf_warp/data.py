"""Interaction datasets for world models: closed-loop exploration episodes simulated on scene suites, their
on-disk format (``manifest.json`` + one ``.npz`` shard per split, documented in ``_src/data/store.py``) and the
windows of history and future that training reads (``load_split``: cut on demand, what training and evaluation
use; ``load_windows``: materialised); ``ensure_dataset`` simulates a dataset folder that does not exist yet."""

from ._src.cli.train import DEFAULT_DATA, QUICK_DATA, ensure_dataset
from ._src.data.generate import SPLITS, DatasetConfig
from ._src.data.store import WindowDataset, generate_dataset, load_episodes, load_manifest, load_split, load_windows

__all__ = ["DEFAULT_DATA", "QUICK_DATA", "SPLITS", "DatasetConfig", "WindowDataset", "ensure_dataset",
           "generate_dataset", "load_episodes", "load_manifest", "load_split", "load_windows"]
