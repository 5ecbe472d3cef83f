"""The ``pcntf`` command line: one sub-command module per area, each with ``register(subparsers)``.

Sub-command modules keep their heavy imports inside their ``run`` functions so that ``pcntf --help`` is quick.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from ..errors import PcntfError
from ..parallel import EXIT_TERMINATED

#: Modules under ``pcntf_warp._src.cli`` that contribute sub-commands, in ``--help`` order.
COMMAND_MODULES = ("demo", "scene", "eikonal", "data", "train", "evaluate", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pcntf",
        description="pcntf-warp: differentiable simulation, energy-structured world models and physics-conditioned "
        "neural time fields for robot navigation.",
        epilog="--debug (anywhere on the line) prints the traceback of an unexpected error.",
    )
    from ... import __version__

    parser.add_argument("--version", action="version", version=f"pcntf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def _quiet_warp() -> None:
    """Silence Warp's start-up and module-load messages before anything (Newton included) initialises it, so that
    ``--json`` output is pure JSON."""
    from ..runtime import init_warp

    init_warp()


def emit(result: dict, as_json: bool, human_lines=None) -> None:
    """Print ``result`` as JSON (``--json``) or as human-readable lines (``human_lines(result)`` or key: value)."""
    if as_json:
        from ..io import _json_default

        print(json.dumps(result, indent=2, default=_json_default))
        return
    lines = human_lines(result) if human_lines else [f"{k}: {v}" for k, v in result.items()]
    for line in lines:
        print(line)


#: Exit statuses: bad input (argparse uses 2 too), an unexpected failure, and Ctrl-C (128 + SIGINT).
EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 2, 1, 130


def main(argv=None) -> int:
    """Run one ``pcntf`` command. Every failure ends in one line on stderr: bad input (exit 2) names the file,
    prim, attribute or argument; anything unexpected (exit 1) is reported with a hint to rerun with ``--debug``,
    which prints the traceback instead; Ctrl-C exits 130 after the command's outputs were rolled back, and so does
    SIGTERM while worker processes run, with 143."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    _quiet_warp()
    parser = build_parser()
    args = parser.parse_args(argv)
    name = args.command
    try:
        return int(args.func(args) or 0)
    except (PcntfError, OSError) as exc:  # bad input, or a file that cannot be read or written (named by OSError)
        if debug:
            raise
        print(f"pcntf {name}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"pcntf {name}: interrupted; partial outputs were removed", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as exc:  # SIGTERM while worker processes ran (parallel.Workers raises it)
        if exc.code != EXIT_TERMINATED or debug:
            raise
        print(f"pcntf {name}: terminated; the workers were stopped and partial outputs removed", file=sys.stderr)
        return EXIT_TERMINATED
    except Exception as exc:  # the last resort: one line, never a traceback unless asked for
        if debug:
            raise
        detail = str(exc).splitlines()[0] if str(exc) else ""
        print(f"pcntf {name}: internal error: {type(exc).__name__}: {detail} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL
