"""torchpref's error family: the CLI turns a ``TorchprefError`` into one line and exit code 2."""

from __future__ import annotations


class TorchprefError(Exception):
    """Base class of the errors torchpref raises on purpose (bad input, damaged files)."""


class PoolError(TorchprefError, ValueError):
    """A query pool cannot be built or loaded: a bad size, a damaged or foreign pool directory."""


class PoolNotFoundError(PoolError, FileNotFoundError):
    """No pool in a directory (no ``manifest.json``)."""
