"""The one place that picks a learner class: for a recipe by its features, for a file by its format."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

from ..errors import ValidationError
from .active import ActiveLearner, load_checkpoint
from .active_state import SAVE_FORMAT, read_checkpoint
from .files import file_format
from .neural import NeuralActiveLearner
from .neural_state import SAVE_FORMAT as NEURAL_FORMAT
from .neural_state import neural_kwargs

if TYPE_CHECKING:
    from collections.abc import Sequence

    from torch import Tensor

    from ..callbacks import Callback
    from ..envs import Task
    from ..pool import QueryPool
    from ..spec import LearnerSpec
    from ..users import SimulatedUser
    from .protocol import Learner
    from .records import BatchRecord


def make_learner(
    spec: LearnerSpec,
    pool: QueryPool,
    *,
    task: Task | None = None,
    seed: int = 0,
    w_true: Tensor | None = None,
    holdout: Any = None,
    callbacks: Sequence[Callback] = (),
    device: Any = "cpu",
    workers: int | None = None,
) -> Learner:
    """The learner of the recipe ``spec`` over ``pool``, with the run's own arguments.

    The task's features give an :class:`~torchpref.ActiveLearner`
    (:meth:`~torchpref.spec.LearnerSpec.learner_kwargs`), learned ones a
    :class:`~torchpref.features.NeuralActiveLearner` (its options from the spec's
    :meth:`~torchpref.spec.LearnerSpec.features_object`).

    Args:
        spec: the learner's recipe (checked by every rule when it was made).
        pool: the candidate queries.
        task: the pool's task (learned features re-simulate its trajectories; default
            ``pool.make_task()`` there).
        seed: the learner's seed.
        w_true: the true weights over the pool's features, for the alignment figures.
        holdout: held-out pairs: ``[H, d]`` feature differences for the task's features, a
            :class:`~torchpref.features.HeldOut` for learned ones.
        callbacks: the learner's callbacks.
        device: where the posterior and the scoring compute.
        workers: scoring threads.

    >>> from torchpref import QueryPool, envs
    >>> from torchpref.spec import LearnerSpec
    >>> pool = QueryPool.sample(envs.make("lds", dim=2), 60, seed=0)
    >>> type(make_learner(LearnerSpec(samples=50), pool)).__name__
    'ActiveLearner'
    >>> spec = LearnerSpec(features="learned", ensemble=2, feature_dim=2, samples=50, train="epochs=30")
    >>> learner = make_learner(spec, pool, seed=1)
    >>> type(learner).__name__, learner.spec() == spec.__class__.from_dict(learner.config())
    ('NeuralActiveLearner', True)
    """
    run = dict(seed=seed, w_true=w_true, holdout=holdout, callbacks=callbacks, device=device, workers=workers)
    if spec.features == "task":
        return ActiveLearner(pool, **spec.learner_kwargs(), task=task, **run)
    return NeuralActiveLearner(pool, task, **neural_kwargs(spec), **run)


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
