"""The public names of ``torchpref``, ``torchpref.learner`` and ``torchpref.pool``, kept in a snapshot.

``tests/test_import_graph.py`` compares today's names with ``public_names.json``. A change that
adds, moves or drops a public name on purpose updates the snapshot with::

    .venv/bin/python -m tests.golden.public_names

and commits the JSON with it (its diff shows the names that changed).

A module's public names are its ``__all__`` if it has one, else every name in it without a
leading underscore except modules, ``TYPE_CHECKING``, and classes, functions and other objects
of libraries outside torchpref (``Path``, ``Any``, ``torch``): what ``from torchpref.x import
NAME`` finds there, re-exports included.
"""

from __future__ import annotations

import importlib
import inspect
import json
import types
from pathlib import Path

MODULES = ("torchpref", "torchpref.learner", "torchpref.pool")
SNAPSHOT = Path(__file__).resolve().parent / "public_names.json"
_DATA = (int, float, str, bytes, tuple, list, dict, set, frozenset, bool, type(None))


def public_names(name: str) -> list[str]:
    """The sorted public names of module ``name`` (see the module docstring)."""
    module = importlib.import_module(name)
    if hasattr(module, "__all__"):
        return sorted(module.__all__)
    names = []
    for key, value in vars(module).items():
        if key.startswith("_") or key == "TYPE_CHECKING" or isinstance(value, types.ModuleType):
            continue
        if inspect.isclass(value) or inspect.isroutine(value):
            if not str(getattr(value, "__module__", "")).startswith("torchpref"):
                continue
        elif not isinstance(value, _DATA) and not type(value).__module__.startswith("torchpref"):
            continue
        names.append(key)
    return sorted(names)


def snapshot() -> dict[str, list[str]]:
    """``module -> its public names`` for every module of :data:`MODULES`."""
    return {name: public_names(name) for name in MODULES}


def dumps(names: dict[str, list[str]]) -> str:
    return json.dumps(names, indent=1) + "\n"


if __name__ == "__main__":
    SNAPSHOT.write_text(dumps(snapshot()))
    print(f"wrote {SNAPSHOT}")
