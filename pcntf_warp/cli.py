"""Command-line entry point ``pcntf`` (see ``pcntf --help``)."""

from ._src.cli import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
