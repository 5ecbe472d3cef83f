"""Error types: every failure on bad input raises a :class:`PcntfError` that names the file, prim, attribute,
argument or key at fault and what was expected (the ``pcntf`` command turns it into one line and exit status 2)."""

from ._src.errors import ArgumentError, CheckpointError, DatasetError, MapError, PcntfError, SceneError

__all__ = ["ArgumentError", "CheckpointError", "DatasetError", "MapError", "PcntfError", "SceneError"]
