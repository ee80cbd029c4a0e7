"""The ``torchpref`` command line.

Thin wrappers that parse, build parts from registries and
call the library. A mistake a user can fix (a ``TorchprefError``, a bad argument, a missing
file) prints as one line and exits with status 2; anything else is a bug: one line naming it and
where it happened, exit status 1, and ``torchpref --debug ...`` shows its traceback.

One module per subcommand; each defines ``add_parser(subparsers)`` (which sets ``func`` to its
``execute(args) -> int``), so a new subcommand is one new module listed in ``SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import traceback
from pathlib import Path

from torchpref import __version__
from torchpref.errors import TorchprefError

from . import optimize, plot, pool, render, reproduce, run, study
from .common import UsageError, make_task

SUBCOMMANDS = (run, pool, render, optimize, study, reproduce, plot)

# Exit statuses: 2 for a mistake the user can fix, 1 for a bug, 130 for Ctrl-C.
USAGE_STATUS, BUG_STATUS, INTERRUPT_STATUS = 2, 1, 130
# OSErrors about the paths a user gave (``--out``, ``--pool``): the user's to fix.
PATH_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError)
DEBUG_HELP = "on an error, show the full traceback"
DESCRIPTION = (
    "Batch active preference-based learning of reward functions: learn a reward from a simulated "
    "user (run), build or verify a query pool (pool), render a query as a clip (render), find "
    "the behaviour a reward prefers (optimize), run user studies (study), reproduce the paper's "
    "results (reproduce) and plot runs' learning curves (plot)."
)
EPILOG = "Run 'torchpref COMMAND --help' for the options of a command and their defaults."


class ArgumentParser(argparse.ArgumentParser):
    """An ``argparse`` parser whose errors raise :class:`UsageError` (one line, exit 2).

    It does not print the usage and exit. It keeps what was added to it, which ``argparse``
    lists only in private attributes: :attr:`options` (every argument, in order) and
    :attr:`subcommands` (name -> parser).
    """

    def __init__(self, *args, **kwargs):
        """As :class:`argparse.ArgumentParser`."""
        self.options: list[argparse.Action] = []  # every argument added, ``--help`` first
        self.subcommands: dict[str, argparse.ArgumentParser] = {}
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs) -> argparse.Action:
        """As :meth:`argparse.ArgumentParser.add_argument`, remembering the argument in :attr:`options`."""
        action = super().add_argument(*args, **kwargs)
        self.options.append(action)
        return action

    def add_subparsers(self, **kwargs):
        """As :meth:`argparse.ArgumentParser.add_subparsers`; its parsers appear in :attr:`subcommands`."""
        action = super().add_subparsers(**kwargs)
        self.subcommands = action.choices  # filled as subcommands are added
        return action

    def error(self, message: str):
        """Raise :class:`UsageError` with ``message``, a hint where one helps, and ``--help``.

        An unknown option gets the closest known one ("did you mean"); an option that lost its
        value to a leading minus sign (``--w-true -0.3,...``) gets the ``=`` form.
        """
        raise UsageError(f"{message}{_hint(self, message)} (see {self.prog} --help)")


def _options(parser: argparse.ArgumentParser) -> list[str]:
    """Every option string of ``parser`` and of its subcommands, recursively."""
    found = [
        o for action in getattr(parser, "options", ()) for o in action.option_strings if o.startswith("--")
    ]
    for sub in getattr(parser, "subcommands", {}).values():
        found += _options(sub)
    return sorted(set(found))


def _hint(parser: argparse.ArgumentParser, message: str) -> str:
    import difflib

    unknown = re.match(r"unrecognized arguments: (\S+)", message)
    if unknown and unknown.group(1).startswith("--"):
        word = unknown.group(1).split("=")[0]
        close = difflib.get_close_matches(word, _options(parser), n=1, cutoff=0.75)
        if close:
            return f"; did you mean {close[0]}?"
    lost = re.match(r"argument (--[\w-]+)(?:/\S+)?: expected one argument", message)
    if lost:
        return f"; a value that starts with '-' needs the = form: {lost.group(1)}=-0.3,..."
    return ""


def build_parser() -> argparse.ArgumentParser:
    """The ``torchpref`` parser with every subcommand in ``SUBCOMMANDS``.

    ``--debug`` may come before the subcommand or after it.
    """
    parser = ArgumentParser(prog="torchpref", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"torchpref {__version__}")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    for subparser in _subcommands(parser):
        # SUPPRESS: a subcommand without --debug leaves the global flag as it is
        subparser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
        show_defaults(subparser)
    return parser


def _subcommands(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parsers of every subcommand below ``parser``, nested ones (``study status``) too."""
    found = []
    for sub in getattr(parser, "subcommands", {}).values():
        found += [sub, *_subcommands(sub)]
    return found


def show_defaults(parser: argparse.ArgumentParser) -> None:
    """Add ``(default X)`` to the help of each option whose help does not state its default.

    Options whose default is ``None``, ``False`` or suppressed are left alone (``None`` means
    "decided later", and the help says by what); so a new flag shows its default without
    restating it in the help text. ``parser`` is an :class:`ArgumentParser` (it lists its options).
    """
    for action in parser.options:
        if not action.option_strings or action.help == argparse.SUPPRESS:
            continue
        if any(action.default is v for v in (None, False, argparse.SUPPRESS)) or "default" in (
            action.help or ""
        ):
            continue
        action.help = f"{action.help or ''} (default %(default)s)".lstrip()


def _first_line(err: BaseException) -> str:
    text = str(err)
    return text.splitlines()[0] if text.strip() else type(err).__name__


def _where(err: BaseException) -> str:
    """``file:line`` of the innermost frame ``err`` passed through, relative to the checkout."""
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return "unknown place"
    frame = frames[-1]
    path = Path(frame.filename)
    root = Path(__file__).resolve().parents[2]  # the folder holding torchpref/ (and envs/)
    with contextlib.suppress(OSError, ValueError):  # outside the checkout: the full path
        path = path.resolve().relative_to(root)
    return f"{path}:{frame.lineno}"


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``) and return its exit status.

    A mistake a user can fix (a :class:`~torchpref.errors.TorchprefError`, a
    :class:`UsageError` or bad argument, a missing or unreadable file) prints as one
    ``error: ...`` line on stderr and returns 2 (with ``--debug``, after its traceback). Any
    other exception is a bug: one ``error: internal error: ...`` line naming its type, message
    and place, and 1; with ``--debug`` it propagates with its traceback. Ctrl-C returns 130.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        args = build_parser().parse_args(argv)
        debug = args.debug
        return args.func(args)
    except (TorchprefError, *PATH_ERRORS) as err:
        if debug:
            traceback.print_exc()
        print(f"error: {_first_line(err)}", file=sys.stderr)
        return USAGE_STATUS
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return INTERRUPT_STATUS
    except Exception as err:
        if debug:
            raise
        print(
            f"error: internal error: {type(err).__name__}: {_first_line(err)} (in {_where(err)}); "
            "rerun with --debug for the traceback, and please report it",
            file=sys.stderr,
        )
        return BUG_STATUS


__all__ = [
    "SUBCOMMANDS",
    "ArgumentParser",
    "UsageError",
    "build_parser",
    "main",
    "make_task",
    "show_defaults",
]
