"""The error of a learner configuration that cannot work, worded by whoever reports it.

A :class:`SpecError` keeps its message as a template over the options it names (``terms``), so
the library writes them as keywords (``objective="volume_removal"``, :func:`keyword`) and the
command line as flags (``--objective volume_removal``, :meth:`SpecError.worded`). The rules that
raise it are :mod:`torchpref.spec_rules`'.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from .errors import UnsupportedError, ValidationError


class SpecError(UnsupportedError, ValidationError):
    """A learner configuration that cannot work, in one line naming the options involved.

    Attributes:
        template: the message with ``{name}`` fields for the options (see :meth:`worded`).
        terms: the options' names and given values.
    """

    def __init__(self, template: str, **terms: Any):
        """An error whose message is ``template`` with the options ``terms`` written as keywords.

        The fields of ``template`` name ``terms``: ``{x}`` is the option with its value,
        ``{x:name}`` the option alone, ``{x:value}`` its value alone (``{x:repr}``: as Python
        writes it) and ``{x:=v}`` the option with the value ``v`` (JSON, else text).
        """
        self.template, self.terms = template, terms
        super().__init__(self.worded(keyword))

    def worded(self, word: Callable[[str, Any], str], name: Callable[[str], str] | None = None) -> str:
        """The message with each option written by ``word(name, value)`` (and ``name(name)``).

        ``name`` defaults to ``word(name, None)``. The library writes keywords
        (:func:`keyword`); the command line writes flags.
        """
        name = name or (lambda n: word(n, None))
        return self.template.format(**{k: _Term(k, v, word, name) for k, v in self.terms.items()})

    def __reduce__(self):
        """Pickled as its template and terms (it crosses to and from worker processes)."""
        return _spec_error, (type(self), self.template, self.terms)


def _spec_error(cls: type, template: str, terms: dict[str, Any]) -> SpecError:
    return cls(template, **terms)


def keyword(name: str, value: Any) -> str:
    """An option as a keyword argument: ``objective="volume_removal"`` (the name alone for None)."""
    if value is None:
        return name
    text = json.dumps(value) if isinstance(value, str) else repr(value)
    return f"{name}={text}"


class _Term:
    def __init__(self, name: str, value: Any, word: Callable[[str, Any], str], bare: Callable[[str], str]):
        self.name, self.value, self.word, self.bare = name, value, word, bare

    def __format__(self, spec: str) -> str:
        if spec == "name":
            return self.bare(self.name)
        if spec == "repr":
            return repr(self.value)
        if spec == "value":
            value = self.value
            return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
        if spec.startswith("="):
            return self.word(self.name, _literal(spec[1:]))
        return self.word(self.name, self.value)


def _literal(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text
