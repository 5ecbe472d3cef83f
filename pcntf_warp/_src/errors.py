"""Error types that name what was wrong and where.

Every user-facing failure on bad input raises one of these, so that a message always says which file, prim,
attribute or argument was at fault and what was expected.
"""

from __future__ import annotations


class PcntfError(Exception):
    """Base class of all errors raised on bad input by pcntf-warp."""


class SceneError(PcntfError, ValueError):
    """A scene file, prim or attribute is missing or holds an invalid value.

    Args:
        message: what is wrong and what was expected.
        path: the file the problem is in, if known.
        prim: the USD prim path, if known.
        attribute: the attribute name on that prim, if known.
    """

    def __init__(self, message: str, *, path: str | None = None, prim: str | None = None, attribute: str | None = None):
        self.path, self.prim, self.attribute = path, prim, attribute
        where = []
        if path:
            where.append(f"file {path!r}")
        if prim:
            where.append(f"prim {prim!r}")
        if attribute:
            where.append(f"attribute {attribute!r}")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


class MapError(PcntfError, ValueError):
    """An occupancy map (ROS map_server image + YAML) cannot be read or holds invalid values."""


class ArgumentError(PcntfError, ValueError):
    """A function or command-line argument holds an invalid value."""


def require_finite_nonnegative(value: float, what: str, *, path=None, prim=None, attribute=None,
                               positive=False) -> float:
    """Return ``value`` as a float, or raise :class:`SceneError` if it is non-finite or negative (or zero when
    ``positive``). ``what`` is a short human description used in the message."""
    import math

    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SceneError(f"{what} must be a number, got {value!r}", path=path, prim=prim, attribute=attribute) from None
    if not math.isfinite(v):
        raise SceneError(f"{what} must be finite, got {v}", path=path, prim=prim, attribute=attribute)
    if v < 0.0 or (positive and v == 0.0):
        bound = "> 0" if positive else ">= 0"
        raise SceneError(f"{what} must be {bound}, got {v}", path=path, prim=prim, attribute=attribute)
    return v


class CheckpointError(PcntfError, ValueError):
    """A world-model checkpoint cannot be read, is corrupted, or does not hold what was asked for."""


class DatasetError(PcntfError, ValueError):
    """A dataset folder, its manifest or one of its shards is missing, corrupted or inconsistent."""
