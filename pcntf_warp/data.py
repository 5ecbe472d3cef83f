"""Interaction datasets for world models: closed-loop exploration episodes simulated on scene suites, their
on-disk format (``manifest.json`` + one ``.npz`` shard per split, documented in ``_src/data/store.py``) and the
windows of history and future that training reads (``load_split``: cut on demand, what training and evaluation
use; ``pcntf_warp.wm.load_windows`` materialises them as one batch); ``ensure_dataset`` simulates a dataset folder
that does not exist yet. The field tables (``SHARD_FIELDS``, ``META_COLUMNS``, ``PROPRIO_COLUMNS``) are declared
once in ``_src/data/fields.py``."""

from ._src.data.fields import (
    META_COLUMNS,
    META_FIELDS,
    PROPRIO_COLUMNS,
    PROPRIO_FIELDS,
    SHARD_FIELDS,
    ShardField,
    meta_vector,
)
from ._src.data.generate import SPLITS, DatasetConfig
from ._src.data.store import (
    DEFAULT_DATA,
    QUICK_DATA,
    WindowDataset,
    ensure_dataset,
    generate_dataset,
    load_episodes,
    load_manifest,
    load_split,
)

__all__ = ["DEFAULT_DATA", "META_COLUMNS", "META_FIELDS", "PROPRIO_COLUMNS", "PROPRIO_FIELDS", "QUICK_DATA",
           "SHARD_FIELDS", "SPLITS", "DatasetConfig", "ShardField", "WindowDataset", "ensure_dataset",
           "generate_dataset", "load_episodes", "load_manifest", "load_split", "meta_vector"]
