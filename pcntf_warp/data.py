"""Interaction datasets for world models: closed-loop exploration episodes simulated on scene suites, their
on-disk format (``manifest.json`` + one ``.npz`` shard per split, documented in ``_src/data/store.py``) and the
windows of history and future that training reads."""

from ._src.data.generate import SPLITS, DatasetConfig
from ._src.data.store import WindowDataset, generate_dataset, load_episodes, load_manifest, load_split, load_windows

__all__ = ["SPLITS", "DatasetConfig", "WindowDataset", "generate_dataset", "load_episodes", "load_manifest",
           "load_split", "load_windows"]
