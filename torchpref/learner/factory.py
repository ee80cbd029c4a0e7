"""The one place that picks a learner class: for a saved file, by the format string it carries."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

from ..errors import ValidationError
from .active import load_checkpoint
from .active_state import SAVE_FORMAT, read_checkpoint
from .files import file_format
from .neural import NeuralActiveLearner
from .neural_state import SAVE_FORMAT as NEURAL_FORMAT

if TYPE_CHECKING:
    from torch import Tensor

    from ..pool import QueryPool
    from ..users import SimulatedUser
    from .protocol import Learner
    from .records import BatchRecord


def load_learner(
    path: str | os.PathLike, pool: QueryPool, **overrides: Any
) -> tuple[Learner, SimulatedUser | None, list[BatchRecord]]:
    """The learner saved in ``path`` (either kind), its saved user and its records.

    Dispatches on the file's format: an :class:`~torchpref.ActiveLearner` file or a
    :class:`~torchpref.features.NeuralActiveLearner` file.

    Args:
        path: a learner file.
        pool: the pool it was saved with.
        **overrides: what the learner's own loader takes (``callbacks``, ``device``, ...).

    Returns:
        ``(learner, user, records)``: the user is the saved simulated user or None.

    Raises:
        ValidationError: a damaged file, or a format no learner here writes.
    """
    found = file_format(path)
    if found == SAVE_FORMAT:
        saved = load_checkpoint(path, pool, **overrides)
        return saved.learner, saved.user, saved.records
    if found == NEURAL_FORMAT:
        return NeuralActiveLearner.resume(path, pool, **overrides)
    raise _unknown_format(path, found)


def read_learner(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """The JSON and the tensors of a learner file of either kind, read by its own reader.

    Raises:
        FileNotFoundError: no file there. ValidationError: a damaged file, or a format no
            learner here writes.
    """
    found = file_format(path)
    if found == SAVE_FORMAT:
        return read_checkpoint(path)
    if found == NEURAL_FORMAT:
        return NeuralActiveLearner.read(path)
    raise _unknown_format(path, found)


def _unknown_format(path: str | os.PathLike, found: str) -> ValidationError:
    return ValidationError(
        f"{os.fspath(path)} has format {found!r}; known: {SAVE_FORMAT!r}, {NEURAL_FORMAT!r}"
    )
