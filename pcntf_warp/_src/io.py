"""Atomic file output: nothing is ever left half-written.

Every writer in the project goes through :func:`atomic_path` (write to a temporary file in the same folder,
then rename over the destination), so an interrupted run leaves either the old file or no file.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path next to ``dest``; on success rename it to ``dest``, on error delete it.

    ``suffix`` defaults to the destination's suffix so that writers which pick a format from the extension
    (USD, PNG, NumPy) keep working.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=suffix if suffix is not None else dest.suffix, dir=dest.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; outputs get the usual permissions
    try:
        yield Path(tmp)
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_paths(*dests: str | os.PathLike | None):
    """:func:`atomic_path` for several outputs of one command (``None`` entries are passed through): every
    destination is renamed into place only after all were written, so a failure in the last leaves none."""
    with contextlib.ExitStack() as stack:
        yield [None if d is None else stack.enter_context(atomic_path(d)) for d in dests]


def claim_output(dest: str | os.PathLike, force: bool, what: str = "output") -> Path:
    """Return ``dest`` as a Path, or raise :class:`ArgumentError` if it already exists and ``force`` is false.

    The project's policy: an existing file or folder is never replaced without ``--force``; with it, the writer
    still replaces it atomically.
    """
    from .errors import ArgumentError

    dest = Path(dest)
    if dest.exists() and not force:
        kind = "folder" if dest.is_dir() else "file"
        raise ArgumentError(f"{what} {str(dest)!r} exists ({kind}); pass --force to replace it")
    return dest


def remove_stale_temporaries(folder: str | os.PathLike, name: str) -> int:
    """Delete temporary files that :func:`atomic_path` left for ``name`` in ``folder`` when a process was killed
    (SIGKILL skips the clean-up); return how many were removed."""
    removed = 0
    folder = Path(folder)
    if folder.is_dir():
        for stale in folder.glob(f".{name}.*"):
            with contextlib.suppress(OSError):
                if stale.is_dir():
                    import shutil

                    shutil.rmtree(stale)
                else:
                    stale.unlink()
                removed += 1
    return removed


def write_json(dest: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON to ``dest`` atomically."""
    with atomic_path(dest) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def save_npy(dest: str | os.PathLike, array) -> None:
    """Save a NumPy array to ``dest`` atomically."""
    import numpy as np

    with atomic_path(dest, suffix=".npy") as tmp:
        np.save(tmp, np.asarray(array))


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(7, 5)):
    """A matplotlib figure and its axes drawn off-screen (Agg canvas), without pyplot: the caller's backend and
    pyplot state are left alone."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols)


def save_figure(fig, dest: str | os.PathLike, dpi: int = 120) -> None:
    """Save a matplotlib figure (from :func:`new_figure`) as PNG atomically."""
    with atomic_path(dest, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
