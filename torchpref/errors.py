"""torchpref's error family.

Every error torchpref raises on purpose (bad input, an unknown name, a combination it cannot do,
a damaged file, a missing optional extra) is a :class:`TorchprefError`; each subclass also
subclasses the built-in it replaces, so ``except ValueError`` (or ``TypeError``,
``ImportError``, ``FileNotFoundError``) keeps working. Messages name parameters
(``num_queries``), not command-line flags. The CLI prints a ``TorchprefError`` as one line and
exits with status 2; any other exception is a bug and keeps its traceback (``--debug``).

This module imports nothing heavy: the CLI uses it before torch loads.
"""

from __future__ import annotations


class TorchprefError(Exception):
    """Base class of the errors torchpref raises on purpose (bad input, damaged files)."""


class ValidationError(TorchprefError, ValueError):
    """A bad input value: out of range, the wrong shape, NaN, an empty direction."""


class TorchprefTypeError(TorchprefError, TypeError):
    """An input of the wrong type (a list where a tensor is needed, a float tensor of ids)."""


class NotAnIntegerError(TorchprefTypeError, ValueError):
    """A count or seed that is not an integer (a float, a bool, a string).

    Both a ``TypeError`` and a ``ValueError``: the hand-written checks that
    :func:`torchpref.checks.check_integer` replaced raised ``ValueError`` for it.
    """


class UnsupportedError(TorchprefError, ValueError):
    """A combination or value the library cannot do (e.g. a batch size a method refuses)."""


class UnsupportedOperationError(UnsupportedError, NotImplementedError):
    """An operation a part does not offer (rendering a task that has no renderer)."""


class TaskOptionError(ValidationError, TypeError):
    """Unknown or missing options for a task constructor (``envs.make("lds", bogus=1)``).

    A ``ValueError`` (as ``envs.make`` raised before) and a ``TypeError`` (as Python reports a
    bad keyword argument).
    """


class RegistryError(TorchprefError, ValueError):
    """A registry misuse: a name registered twice."""


class UnknownNameError(RegistryError):
    """A name no registry holds; the message lists the known ones."""


class MissingDependencyError(TorchprefError, ImportError):
    """An optional package is missing; the message says which extra installs it."""


class PoolError(TorchprefError, ValueError):
    """A query pool cannot be built or loaded: a bad size, a damaged or foreign pool directory."""


class PoolNotFoundError(PoolError, FileNotFoundError):
    """No pool in a directory (no ``manifest.json``)."""


class StudyError(TorchprefError, ValueError):
    """A study folder or database that cannot be used: missing, damaged, or of another version."""


class TorchprefWarning(UserWarning):
    """Base class of the warnings torchpref issues (e.g. a prefilter larger than the pool)."""


__all__ = [
    "MissingDependencyError",
    "NotAnIntegerError",
    "PoolError",
    "PoolNotFoundError",
    "RegistryError",
    "TaskOptionError",
    "TorchprefError",
    "TorchprefTypeError",
    "TorchprefWarning",
    "UnknownNameError",
    "UnsupportedError",
    "UnsupportedOperationError",
    "ValidationError",
]
