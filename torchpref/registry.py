"""One small registry class.

Each pluggable kind (tasks, noise models, samplers, objectives, selectors) owns one instance.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from .errors import RegistryError, UnknownNameError

T = TypeVar("T")


class Registry(Generic[T]):
    """Maps names to objects (classes, functions or lazy factories).

    Args:
        kind: what is registered, used in error messages (e.g. ``"selector"``).

    >>> shapes = Registry("shape")
    >>> @shapes.register("square")
    ... def square(x):
    ...     return x * x
    >>> shapes.get("square")(3), shapes.names(), "circle" in shapes
    (9, ['square'], False)
    >>> shapes.get("circle")
    Traceback (most recent call last):
    ...
    torchpref.errors.UnknownNameError: unknown shape 'circle'; known: square
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        """Decorator that registers an object under ``name``."""

        def decorate(obj: T) -> T:
            self.add(name, obj)
            return obj

        return decorate

    def add(self, name: str, obj: T) -> None:
        """Register ``obj`` under ``name`` (a name may be registered once)."""
        if name in self._entries:
            raise RegistryError(f"{self.kind} '{name}' is registered twice")
        self._entries[name] = obj

    def get(self, name: str) -> T:
        """The object registered under ``name``.

        Raises:
            UnknownNameError: an unknown name (a ``ValueError``), listing the known ones.
        """
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            known = ", ".join(self.names())
            raise UnknownNameError(f"unknown {self.kind} '{name}'; known: {known}") from None

    def names(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())
