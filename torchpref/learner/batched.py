"""Many learners' next batches at once: a population of participants over one shared pool.

:func:`ask_together` samples every learner's posterior as one batched tensor (``[P, M, d]``),
scores the shared pool for all of them at once (``[P, K]``) and selects each learner's batch;
:meth:`ActiveLearner.ask <torchpref.ActiveLearner.ask>` is the ``P = 1`` case, so there is one
implementation. Each learner keeps its own random streams, so a learner asked together with
others gets the queries it would get alone, up to floating-point rounding (batched arithmetic
may round differently).

Learners are batched where they can share the work: the same sampler configuration for the
posteriors, and the same pool, objective and scoring for the scores; others are computed in
groups of their own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Hashable, Sequence

import torch
from torch import Tensor

from ..errors import ValidationError
from ..objectives import two_stage_scores

SAMPLE_GROUP = 64  # participants per batched posterior draw


def ask_together(learners: Sequence, sizes: Sequence[int | None] | None = None) -> list:
    """The next batch of each learner, computed together.

    Args:
        learners: ``P`` learners (usually over one pool): :class:`~torchpref.ActiveLearner`
            objects, none of them the non-batch method after its first batch, are computed
            together; other learners (learned features) each ask on their own.
        sizes: ``P`` batch sizes (``None`` entries: that learner's batch size).

    Returns:
        ``P`` :class:`~torchpref.learner.Batch` objects, as ``learner.ask(b)`` would give each.

    Raises:
        ValidationError: a size larger than the queries left in a learner's pool, or lengths
            that differ.

    >>> import torch
    >>> from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
    >>> pool = QueryPool.sample(envs.make("lds", dim=2), 200, seed=0)
    >>> people = [ActiveLearner(pool, batch_size=3, num_samples=100, seed=s) for s in range(4)]
    >>> users = [SimulatedUser(torch.tensor([1.0, -0.5]), kind="oracle") for _ in people]
    >>> for _ in range(2):
    ...     for learner, user, batch in zip(people, users, ask_together(people)):
    ...         learner.tell(batch.ids, user.answer(batch.psi))
    >>> [learner.num_answered for learner in people]
    [6, 6, 6, 6]
    """
    learners = list(learners)
    sizes = [None] * len(learners) if sizes is None else list(sizes)
    if len(sizes) != len(learners):
        raise ValidationError(f"ask_together got {len(learners)} learners but {len(sizes)} batch sizes")
    if any(batches_with_others(x) and x.selector is None and not x.asks_at_random for x in learners):
        raise ValidationError("ask_together serves pool batches; ask a non-batch learner on its own")
    sizes = [learner.batch_size if b is None else b for learner, b in zip(learners, sizes)]
    alone = [i for i, learner in enumerate(learners) if not batches_with_others(learner)]
    if alone:  # learners that choose their own way (learned features) ask on their own
        out = [learners[i].ask(sizes[i]) if i in alone else None for i in range(len(learners))]
        rest = [i for i in range(len(learners)) if i not in alone]
        for i, batch in zip(rest, ask_together([learners[i] for i in rest], [sizes[i] for i in rest])):
            out[i] = batch
        return out
    start = time.perf_counter()
    excluded = [learner.excluded_for(b) for learner, b in zip(learners, sizes)]
    scored = [i for i, learner in enumerate(learners) if not learner.asks_at_random]
    draw_posteriors([learners[i] for i in scored])
    values: list[Tensor | None] = [None] * len(learners)
    for i, v in zip(scored, score_together([learners[i] for i in scored], [excluded[i] for i in scored])):
        values[i] = v
    share = (time.perf_counter() - start) / max(1, len(learners))
    batches = []
    for learner, v, ex, b in zip(learners, values, excluded, sizes):
        t = time.perf_counter()
        batch = learner.choose(v, ex, b)
        learner.note_batch(batch, share + time.perf_counter() - t)
        batches.append(batch)
    return batches


def batches_with_others(learner: object) -> bool:
    """Whether ``learner``'s batches are computed together with others'.

    So are an :class:`~torchpref.ActiveLearner`'s (it exposes ``excluded_for``, ``choose`` and
    ``scoring_samples``); other learners ask on their own.
    """
    return all(
        callable(getattr(learner, name, None)) for name in ("excluded_for", "choose", "scoring_samples")
    )


def draw_posteriors(learners: Sequence) -> None:
    """Draw the posterior of every learner whose answers changed, as one batch per sampler kind.

    Each learner gets its own :class:`~torchpref.posterior.Samples` (``[M, d]``) through
    ``set_posterior``, drawn with its own generator and warm start.
    """
    stale = [learner for learner in learners if learner.posterior_stale]
    groups = _groups(stale, _sampler_key)
    # at most SAMPLE_GROUP participants per call: larger ones outgrow the cache (each step's
    # tensors are P x C x n) and gain nothing; a participant's samples do not depend on its group
    groups = [g[s : s + SAMPLE_GROUP] for g in groups for s in range(0, len(g), SAMPLE_GROUP)]
    for group in groups:
        first = group[0]
        start = time.perf_counter()
        results = first.sampler.sample_many(
            [learner.data() for learner in group],
            first.num_samples,
            generators=[learner.streams.sampler for learner in group],
            inits=[learner.chain_state for learner in group],
        )
        if first.device.type == "cuda":
            torch.cuda.synchronize(first.device)
        seconds = (time.perf_counter() - start) / len(group)
        for learner, samples in zip(group, results):
            learner.set_posterior(samples, seconds)


def score_together(learners: Sequence, excluded: Sequence[Tensor | None] | None = None) -> list[Tensor]:
    """Objective values ``[K]`` of each learner's pool under its current posterior, together.

    Learners over the same pool with the same objective and scoring are scored as one
    ``[P, K]`` computation over their stacked samples ``[P, M, d]``.

    Args:
        learners: ``P`` learners whose posteriors are drawn (see :func:`draw_posteriors`).
        excluded: per learner a ``[K]`` bool mask set to ``-inf`` (None: nothing excluded).
    """
    learners = list(learners)
    excluded = [None] * len(learners) if excluded is None else list(excluded)
    out: list[Tensor | None] = [None] * len(learners)
    order = {id(learner): i for i, learner in enumerate(learners)}
    for group in _groups(learners, _scoring_key):
        first = group[0]
        samples = torch.stack([learner.scoring_samples().to(first.device) for learner in group])
        objective = first.make_objective(samples)  # [P, M, d] -> values [P, K]
        psi = first.pool.psi
        if first.scoring == "two_stage":
            gens = [learner.streams.scoring for learner in group]
            values, _ = two_stage_scores(objective, psi, keep=first.two_stage_keep, generator=gens)
        else:
            values = objective(psi)
        for row, learner in zip(values, group):
            i = order[id(learner)]
            out[i] = row if excluded[i] is None else row.masked_fill(excluded[i], -math.inf)
    return out  # type: ignore[return-value]


def _groups(items: Sequence, key) -> list[list]:
    groups: dict[Hashable, list] = {}
    for item in items:
        groups.setdefault(key(item), []).append(item)
    return list(groups.values())


def _sampler_key(learner) -> Hashable:
    return (type(learner.sampler), repr(learner.sampler), learner.num_samples, str(learner.device))


def _scoring_key(learner) -> Hashable:
    return (
        id(learner.pool),
        learner.objective_factory,
        learner.likelihood,
        learner.beta,
        tuple(sorted(learner.noise.options().items())),
        learner.scoring,
        learner.two_stage_keep if learner.scoring == "two_stage" else None,
        learner.workers,
        str(learner.device),
    )
