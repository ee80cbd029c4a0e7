"""Pieces the subcommands share: the usage error, argument types and task construction."""

from __future__ import annotations

import argparse
from typing import Any

from torchpref.errors import TorchprefError
from torchpref.experiment import RUN_DEFAULTS, git_rev  # noqa: F401 (the run defaults, for the flags)


class UsageError(TorchprefError, ValueError):
    """A command-line mistake, worded in flags and reported as one line (exit status 2)."""


def floats(text: str) -> list[float]:
    """An argparse type: a comma-separated list of numbers."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of numbers, got {text!r}"
        ) from None


def make_task(name: str, task_dim: int | None):
    """The task ``name``, with ``task_dim`` features where its dimension is an option.

    ``name`` is a registry name or a ``module:factory`` import path (Gymnasium's convention),
    imported here because the user named it with ``--task``.

    Raises:
        UsageError: ``task_dim`` given for a task of fixed dimension.
        UnknownNameError: an unknown task name, or a path that does not import.
    """
    from torchpref.errors import ValidationError
    from torchpref.experiment import make_task as library_make_task

    try:
        return library_make_task(name, task_dim, dim_name="--task-dim")
    except ValidationError as err:
        if type(err) is not ValidationError:
            raise
        raise UsageError(str(err)) from None


def task_choice(names: list[str]):
    """An argparse ``type`` for ``--task``: a registry name in ``names`` or a ``module:factory`` path.

    >>> task_choice(["lds"])("mypkg.tasks:make_pendulum")
    'mypkg.tasks:make_pendulum'
    >>> task_choice(["lds"])("lunar_volcano")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: unknown task 'lunar_volcano'; known: lds (or give a module:factory path)
    """
    from .names import is_import_path

    known = registry_choice(names, "task")

    def parse(text: str) -> str:
        if is_import_path(text):
            return text
        try:
            return known(text)
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentTypeError(f"{err} (or give a module:factory path)") from None

    parse.__name__ = "task"
    return parse


def registry_choice(names: list[str], kind: str):
    """An argparse ``type`` that takes one of ``names`` (from a registry), else says which exist.

    >>> registry_choice(["greedy", "random"], "method")("fastest")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: unknown method 'fastest'; known: greedy, random
    """
    known = sorted(names)

    def parse(text: str) -> str:
        if text in known:
            return text
        raise argparse.ArgumentTypeError(f"unknown {kind} '{text}'; known: {', '.join(known)}")

    parse.__name__ = kind  # argparse names the type in its messages
    return parse


def group_options(parser: argparse.ArgumentParser, groups: dict[str, list[str]]) -> None:
    """Show ``parser``'s options under titled groups in ``--help``: ``title -> dests`` in order.

    Only the help layout changes (the options were added to the parser as usual); dests that
    the parser lacks are skipped, and options in no group stay under "options".
    """
    general = parser._optionals._group_actions
    by_dest = {a.dest: a for a in general if a.option_strings}
    for title, dests in groups.items():
        group = parser.add_argument_group(title)
        for dest in dests:
            action = by_dest.get(dest)
            if action is not None and action in general:
                general.remove(action)
                group._group_actions.append(action)


def flag(name: str) -> str:
    """The flag of a run setting: ``batch_size`` -> ``--batch-size``."""
    return "--" + name.replace("_", "-")


NEGATABLE = ("allow_repeats", "disagreement", "bayesian_head")  # flags with a --no- form


def flag_words(args):
    """How a spec error names an option on this command line: ``(name, value) -> "--name value"``.

    The weak likelihood is ``--weak`` unless the command asked for it as ``--likelihood weak``
    (``args`` has ``weak`` and ``likelihood``, as ``torchpref run`` and ``study create`` do).
    """

    def word(name: str, value: Any) -> str:
        if name == "likelihood" and value == "weak":
            return "--likelihood weak" if args.likelihood == "weak" and not args.weak else "--weak"
        if value is None or value is True:
            return flag(name)
        if value is False and name in NEGATABLE:
            return "--no-" + flag(name)[2:]
        if isinstance(value, (list, tuple)):
            return f"{flag(name)} {','.join(map(str, value))}"
        return f"{flag(name)} {value}"

    return word


def reworded(err, args) -> UsageError:
    """A :class:`~torchpref.spec.SpecError` as a :class:`UsageError` worded in the flags of ``args``.

    ``raise reworded(err, args) from None`` in ``except SpecError as err:``.
    """
    return UsageError(err.worded(flag_words(args), flag))
