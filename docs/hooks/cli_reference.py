"""MkDocs hook: the CLI reference page (``cli.md``), generated at build time.

The help of ``torchpref`` and of every subcommand (and their own subcommands, such as
``study create``), rendered from :func:`torchpref.cli.build_parser`, so that no checked-in copy
can go stale: a subcommand added to the parser appears here at the next build.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator

from mkdocs.structure.files import File, Files

CLI_PAGE = "cli.md"
HELP_WIDTH = "100"  # argparse wraps help to $COLUMNS; a fixed width gives the same page everywhere


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands of ``parser`` by name, in the order they were added (aliases once)."""
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                if sub not in found.values():
                    found[name] = sub
    return found


def walk(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], str]]:
    """``(command words, help text)`` for ``parser`` and every subcommand below it, depth first."""
    yield path, parser.format_help()
    for name, sub in subcommands(parser).items():
        yield from walk(sub, (*path, name))


def cli_reference() -> str:
    """The Markdown of the CLI reference page."""
    from torchpref.cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_WIDTH
    try:
        entries = list(walk(build_parser()))
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    lines = [
        "# CLI reference",
        "",
        "Generated from the command line's own parser (`torchpref.cli.build_parser`) when this",
        "site is built, so it lists exactly the options and defaults of this version. The same text",
        "is printed by `torchpref --help` and `torchpref COMMAND --help`.",
        "",
    ]
    for words, text in entries:
        command = " ".join(("torchpref", *words))
        level = "#" * min(2 + max(len(words) - 1, 0), 4)
        lines += [f"{level} `{command}`", "", "```text", text.rstrip(), "```", ""]
    return "\n".join(lines)


def on_files(files: Files, config) -> Files:
    """Add the generated CLI reference to the site's files."""
    old = files.get_file_from_path(CLI_PAGE)
    if old is not None:
        files.remove(old)
    files.append(File.generated(config, CLI_PAGE, content=cli_reference()))
    return files
