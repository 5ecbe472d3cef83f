"""Atomic file output: nothing is ever left half-written.

Every writer in the project goes through :func:`atomic_path` (write to a temporary file in the same folder,
then rename over the destination), so an interrupted run leaves either the old file or no file. Folders
(datasets, training runs) go through :func:`atomic_folder`: built in a temporary sibling
``.<name>.<random>.tmp`` and swapped in whole on success (the old folder renamed aside, the new one in, the old one
deleted); on any exception, ``KeyboardInterrupt`` included, the temporary folder is removed and the old one stays.
Temporaries orphaned by a killed process (SIGKILL skips every clean-up) are removed by the next run for the same
destination, and an old folder set aside by a run killed between its two renames is renamed back first.

The overwrite policy (:func:`claim_output`, :func:`claim_folder`): what exists is replaced only with ``force``.
A command's output folder is made by :func:`output_folder`: a run that fails before writing anything into it leaves no
empty folder behind (nor the parents it made); the writers above use it for their destination's parent.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from .errors import ArgumentError


@contextlib.contextmanager
def output_folder(path: str | os.PathLike):
    """Yield the folder ``path``, created with its missing parents; if the block raises (``KeyboardInterrupt`` and
    ``SystemExit`` included), the folders this call created are removed again, deepest first, as long as they are
    empty. A folder that holds something (a partial result kept on purpose) stays, and so do its parents."""
    path = Path(path)
    made = []
    p = path
    while not p.exists() and p != p.parent:
        made.append(p)
        p = p.parent
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    except BaseException:
        for folder in made:
            try:
                folder.rmdir()
            except OSError:  # not empty (or already gone): kept, and so are its parents
                break
        raise


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path next to ``dest``; on success rename it to ``dest``, on error delete it (and the
    folders made for it, :func:`output_folder`).

    ``suffix`` defaults to the destination's suffix so that writers which pick a format from the extension
    (USD, PNG, NumPy) keep working.
    """
    dest = Path(dest)
    suffix = dest.suffix if suffix is None else suffix
    with output_folder(dest.parent):
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=suffix, dir=dest.parent)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; outputs get the usual permissions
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
                    shutil.rmtree(stale)
                else:
                    stale.unlink()
                removed += 1
    return removed


def recover_and_clean(dest: Path) -> None:
    """Undo what a killed run for ``dest`` left behind: rename an old folder set aside back when ``dest`` is
    missing, then remove every ``.<name>.*`` temporary beside it."""
    parent = dest.parent
    if not parent.is_dir():
        return
    if not dest.exists():
        olds = sorted(parent.glob(f".{dest.name}.*.old"), key=lambda p: p.stat().st_mtime)
        if olds:
            with contextlib.suppress(OSError):
                os.rename(olds[-1], dest)
    remove_stale_temporaries(parent, dest.name)


def claim_folder(dest, force: bool, what: str, markers: tuple[str, ...] = ()) -> Path:
    """``dest`` as an absolute Path once it may be written: it does not exist, is empty, or ``force`` is true and
    it holds one of ``markers`` (when given); raise :class:`ArgumentError` otherwise. Leftovers of a killed run
    for ``dest`` are cleaned up first (:func:`recover_and_clean`)."""
    shown = Path(dest)  # messages name the path as given
    dest = Path(os.path.abspath(os.fspath(dest)))
    if dest.exists() and not dest.is_dir():
        raise ArgumentError(f"{what} {str(shown)!r} exists and is not a folder")
    for parent in dest.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ArgumentError(f"cannot create {what} {str(shown)!r}: {str(parent)!r} is not a folder")
            break
    recover_and_clean(dest)
    if dest.is_dir() and any(dest.iterdir()):
        claim_output(shown, force, what)
        if markers and not any((dest / m).exists() for m in markers):
            raise ArgumentError(f"{what} {str(shown)!r} exists and holds none of {list(markers)}; refusing to "
                                "replace a folder that is not one (even with --force)")
    return dest


@contextlib.contextmanager
def atomic_folder(dest, force: bool, what: str, markers: tuple[str, ...] = ()):
    """Yield an empty temporary folder beside ``dest``; on success it replaces ``dest`` in one rename.

    Args:
        dest: the folder to write.
        force: replace ``dest`` if it exists and is not empty (an empty folder is replaced without it).
        what: how messages name the output, e.g. ``"dataset folder"``.
        markers: names of which at least one must be in an existing, non-empty ``dest`` for it to be replaced at
            all, so that ``--force`` never deletes a folder that is not an output of this kind (``--out .``).
    """
    dest = claim_folder(dest, force, what, markers)
    with output_folder(dest.parent):
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
        try:
            os.chmod(tmp, 0o777 & ~_umask())
            yield tmp
            swap_in(tmp, dest)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def swap_in(new: Path, dest: Path) -> None:
    """Replace the folder ``dest`` (if any) by the folder ``new``: old aside, new in, old deleted."""
    old = None
    if dest.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".old", dir=dest.parent))
        os.rename(dest, old)  # onto the empty folder just made: atomic on POSIX
    try:
        os.rename(new, dest)
    except BaseException:
        if old is not None:
            os.rename(old, dest)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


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
