"""The ``torchpref`` command line.

Thin wrappers that parse, build parts from registries and
call the library. Errors print as one line and exit with status 2.

One module per subcommand; each defines ``add_parser(subparsers)`` (which sets ``func`` to its
``execute(args) -> int``), so a new subcommand is one new module listed in ``SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import sys

from . import optimize, pool, render, run
from .common import UsageError, make_task

SUBCOMMANDS = (run, pool, render, optimize)


def build_parser() -> argparse.ArgumentParser:
    """The ``torchpref`` parser with every subcommand in ``SUBCOMMANDS``."""
    parser = argparse.ArgumentParser(prog="torchpref", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``) and return its exit status.

    Errors a user can fix (``ValueError``, ``TypeError``, ``FileNotFoundError``,
    ``ImportError``, ``NotImplementedError``) print as one ``error: ...`` line on stderr and
    return 2.
    """
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, FileNotFoundError, ImportError, NotImplementedError) as err:
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        print(f"error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


__all__ = ["SUBCOMMANDS", "UsageError", "build_parser", "main", "make_task"]
