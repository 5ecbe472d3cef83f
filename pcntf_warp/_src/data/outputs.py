"""Output folders built aside and swapped in whole: a dataset or training folder is either the old one or the new one.

:func:`atomic_folder` applies the project's overwrite policy (:func:`~pcntf_warp._src.io.claim_output`: an
existing folder is replaced only with ``force``), builds the new folder in a temporary sibling
``.<name>.<random>.tmp``, and on success renames the old folder aside (``.<name>.<random>.old``), the new one in,
and deletes the old one. On any exception, ``KeyboardInterrupt`` included, the temporary folder is removed and the
old folder stays as it was. Temporaries orphaned by a killed process (SIGKILL skips every clean-up) are removed by
the next run for the same destination; an old folder renamed aside by a run killed between its two renames is
renamed back first.

This module imports nothing heavy, so that the world-model trainer can use it without loading the simulator.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from ..errors import ArgumentError
from ..io import claim_output, remove_stale_temporaries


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
    dest.parent.mkdir(parents=True, exist_ok=True)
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
