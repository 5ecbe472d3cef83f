"""Argument types shared by every sub-command: each rejects a bad value with a message naming the argument.

argparse turns the ``ArgumentTypeError`` of a type function into ``pcntf CMD: error: argument --X: ...`` and
exit status 2, which is the project's convention for bad input.
"""

from __future__ import annotations

import argparse
import math


def seed(text: str) -> int:
    """A random seed: an integer in [0, 2**32)."""
    value = _int(text)
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"a seed must be an integer in [0, 2**32), got {text!r}")
    return value


def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def positive_float(text: str) -> float:
    value = _float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def nonnegative_float(text: str) -> float:
    value = _float(text)
    if value < 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def output_file(*suffixes: str):
    """An output path type that accepts only the given suffixes (case-insensitive), e.g. ``output_file(".png")``."""

    def check(text: str) -> str:
        from pathlib import Path

        if Path(text).suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(f"{text!r} must end in {' or '.join(suffixes)}")
        return text

    check.__name__ = "path"
    return check


def device(text: str) -> str:
    """A device name, ``cpu``, ``cuda`` or ``cuda:N`` (existence is checked where it is used)."""
    from ..errors import ArgumentError
    from ..runtime import parse_device

    try:
        return parse_device(text)
    except ArgumentError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_workers(parser: argparse.ArgumentParser, runs: str, ray_tasks: str, same: str) -> None:
    """``--workers N`` and ``--ray-address ADDR`` of an episode-parallel command (:class:`~..parallel.Workers`):
    ``runs`` says what the workers do, ``ray_tasks`` how many Ray tasks there are, ``same`` what stays the same for
    any N."""
    parser.add_argument("--workers", type=positive_int, default=None, metavar="N",
                        help=f"{runs} in N worker processes (default 1: in this process; with --ray-address: "
                        f"{ray_tasks}); {same}")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="run the workers as tasks on the Ray cluster at ADDR ('auto', HOST:6379 or "
                        "ray://HOST:10001; 'local' starts a private Ray on this machine); needs the ray extra: "
                        "pip install 'pcntf-warp[ray]'")


def add_force(parser: argparse.ArgumentParser) -> None:
    """``--force``: replace an existing output (atomically) instead of refusing to."""
    parser.add_argument("--force", action="store_true", help="replace the output if it already exists")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value
