"""Interaction datasets for world models: simulation (:mod:`.generate`) and on-disk format (:mod:`.store`)."""

from .generate import SPLITS, DatasetConfig
from .store import WindowDataset, generate_dataset, load_manifest, load_split

__all__ = ["SPLITS", "DatasetConfig", "WindowDataset", "generate_dataset", "load_manifest", "load_split"]
