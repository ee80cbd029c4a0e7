"""Griffe extensions for the API reference (used by mkdocstrings, see ``mkdocs.yml``).

- :class:`MountEnvs`: the tasks' source (``envs/``) documented as ``torchpref.envs``. The
  package maps ``torchpref.envs`` to the repository's ``envs/`` folder (``package-dir`` in
  ``pyproject.toml``), which static analysis cannot see from ``torchpref/``.
- :class:`DoctestBlocks`: the docstrings' doctests (``>>>`` lines and their output, written
  without an ``Examples:`` heading) shown as Python console code blocks rather than as
  Markdown text, where ``>>>`` would read as nested quotes and ``[6, 6]`` as a link.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

PROMPT = re.compile(r"^(\s*)>>> ")
FENCE = re.compile(r"^\s*(```|~~~)")


def fence_doctests(text: str) -> str:
    """``text`` with each run of doctest lines (from a ``>>>`` line to a blank one) fenced."""
    lines, out, i, in_fence = text.splitlines(), [], 0, False
    while i < len(lines):
        line = lines[i]
        if FENCE.match(line):
            in_fence = not in_fence
        prompt = None if in_fence else PROMPT.match(line)
        if prompt is None:
            out.append(line)
            i += 1
            continue
        indent = prompt.group(1)
        out.append(f"{indent}```pycon")
        while i < len(lines) and lines[i].strip():
            out.append(lines[i])
            i += 1
        out.append(f"{indent}```")
    return "\n".join(out)


class MountEnvs(griffe.Extension):
    """Mount the ``envs`` package as the ``envs`` member of ``torchpref``."""

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        """Load ``envs/`` beside ``torchpref`` and make it ``torchpref.envs``."""
        if pkg.name == "torchpref" and "envs" not in pkg.members:
            pkg.set_member("envs", loader.load("envs"))


class DoctestBlocks(griffe.Extension):
    """Fence the doctests of every docstring as ``pycon`` code blocks."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        """Rewrite ``obj``'s docstring, if it has doctests."""
        if obj.docstring is not None and ">>> " in obj.docstring.value:
            obj.docstring.value = fence_doctests(obj.docstring.value)
