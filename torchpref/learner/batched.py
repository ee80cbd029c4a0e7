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

A round may also compute less than the exact batch (:class:`PopulationScoring`): fewer
posterior samples, a random subset of the pool per participant, and a first stage with fewer
samples whose best candidates alone are rescored. Each is drawn from the participant's own
streams, so the approximate batch too is the one the participant gets when asked alone.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ..checks import check_integer
from ..errors import ValidationError
from ..objectives import two_stage_scores
from ..parallel import intra_op_threads

SAMPLE_GROUP = 64  # participants per batched posterior draw


@dataclass(frozen=True)
class PopulationScoring:
    """How much a round computes for each participant: everything (exact) or less.

    The default (every field ``None``) is exact: every posterior sample scores every pool
    query the participant may still be asked. Each field set computes less; the alignment
    each costs is measured by ``benchmarks/bench_population_quality.py``. The random subsets
    come from the learner's own scoring stream (``learner.streams.scoring``, CPU), one draw per
    batch, so the approximate batches are reproducible from the seed and do not depend on
    who else is in the round.

    Attributes:
        samples: ``M'``: draw at most this many posterior samples for a participant whose
            answers changed (``None``: the learner's ``num_samples``). The draw and the
            scoring both shrink; the learner keeps this posterior (its ``w_hat``, the next
            draw's warm start).
        candidates: ``S``: score only this many of the participant's queries left, a fresh
            uniform random subset each batch (``None``: all of them). At least the selector's
            shortlist ``B``; the others get ``-inf``.
        coarse_samples: ``m``: score the candidates first with a random ``m`` of the samples
            (with ``keep``; ``None``: one stage)...
        keep: ...and rescore only the best ``keep`` of them with every sample (at least
            ``B``); the others get ``-inf``.

    Raises:
        ValidationError: a field that is not a positive integer, or only one of
            ``coarse_samples`` and ``keep``.

    >>> PopulationScoring.from_text("samples=200,candidates=2000")
    PopulationScoring(samples=200, candidates=2000, coarse_samples=None, keep=None)
    >>> PopulationScoring().text, PopulationScoring(candidates=500).text
    ('exact', 'candidates=500')
    """

    samples: int | None = None
    candidates: int | None = None
    coarse_samples: int | None = None
    keep: int | None = None

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                check_integer(value, f"PopulationScoring.{f.name}")
        if (self.coarse_samples is None) != (self.keep is None):
            raise ValidationError(
                "PopulationScoring: coarse_samples and keep go together (a first stage with "
                f"coarse_samples samples keeps the best keep); got coarse_samples={self.coarse_samples}, "
                f"keep={self.keep}"
            )

    @property
    def exact(self) -> bool:
        """Whether nothing is approximated (every field ``None``)."""
        return all(getattr(self, f.name) is None for f in fields(self))

    @property
    def text(self) -> str:
        """``"exact"`` or ``"name=value,..."`` of the fields set (what :meth:`from_text` reads)."""
        parts = [
            f"{f.name}={getattr(self, f.name)}" for f in fields(self) if getattr(self, f.name) is not None
        ]
        return ",".join(parts) or "exact"

    @classmethod
    def from_text(cls, text: str) -> PopulationScoring:
        """Parse ``"exact"``, a preset name (:data:`POPULATION_PRESETS`) or ``"name=value,..."``.

        Raises:
            ValidationError: an unknown name or a value that is not a positive integer.
        """
        text = str(text).strip()
        if text in POPULATION_PRESETS:
            return POPULATION_PRESETS[text]
        known = [f.name for f in fields(cls)]
        values: dict[str, int] = {}
        for part in text.split(","):
            match = re.fullmatch(r"\s*(\w+)\s*=\s*(\d+)\s*", part)
            if match is None or match.group(1) not in known:
                raise ValidationError(
                    f"population scoring {text!r}: expected 'exact', a preset "
                    f"({', '.join(POPULATION_PRESETS)}) or name=value pairs with names from "
                    f"{', '.join(known)} and positive integer values"
                )
            values[match.group(1)] = int(match.group(2))
        return cls(**values)


POPULATION_PRESETS: dict[str, PopulationScoring] = {
    "exact": PopulationScoring(),
}
"""Named :class:`PopulationScoring` settings (what a study's ``population`` setting may name)."""


def as_population_scoring(scoring: PopulationScoring | str | None) -> PopulationScoring:
    """A :class:`PopulationScoring` from itself, its text or a preset name (``None``: exact)."""
    if scoring is None:
        return PopulationScoring()
    if isinstance(scoring, PopulationScoring):
        return scoring
    if isinstance(scoring, str):
        return PopulationScoring.from_text(scoring)
    raise ValidationError(
        f"population scoring must be a PopulationScoring, its text or None, got {type(scoring).__name__}"
    )


def ask_together(
    learners: Sequence,
    sizes: Sequence[int | None] | None = None,
    scoring: PopulationScoring | str | None = None,
) -> list:
    """The next batch of each learner, computed together.

    Args:
        learners: ``P`` learners (usually over one pool): :class:`~torchpref.ActiveLearner`
            objects, none of them the non-batch method after its first batch, are computed
            together; other learners (learned features) each ask on their own.
        sizes: ``P`` batch sizes (``None`` entries: that learner's batch size).
        scoring: how much to compute (:class:`PopulationScoring`, its text or a preset name;
            ``None``: exact, each learner's own ``scoring``). An approximation replaces the
            learners' own scoring for this batch.

    Returns:
        ``P`` :class:`~torchpref.learner.Batch` objects, as ``learner.ask(b)`` would give each.

    Raises:
        ValidationError: a size larger than the queries left in a learner's pool, lengths
            that differ, or an approximation's ``candidates`` or ``keep`` below a learner's
            shortlist ``B``.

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
    scoring = as_population_scoring(scoring)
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
        together = ask_together([learners[i] for i in rest], [sizes[i] for i in rest], scoring)
        for i, batch in zip(rest, together):
            out[i] = batch
        return out
    start = time.perf_counter()
    with intra_op_threads(1):  # small [K] tensor work: a second thread only waits on the first
        excluded = [learner.excluded_for(b) for learner, b in zip(learners, sizes)]
    scored = [i for i, learner in enumerate(learners) if not learner.asks_at_random]
    if not scoring.exact:
        for i in scored:
            check_budget(scoring, learners[i], sizes[i])
    draw_posteriors([learners[i] for i in scored], scoring.samples)
    values: list[Tensor | None] = [None] * len(learners)
    chosen = ([learners[i] for i in scored], [excluded[i] for i in scored])
    rows = score_together(*chosen) if scoring.exact else score_approximately(*chosen, scoring)
    for i, v in zip(scored, rows):
        values[i] = v
    share = (time.perf_counter() - start) / max(1, len(learners))
    batches = []
    with intra_op_threads(1):  # the selectors' work is small too (measured: 40x faster under load)
        for learner, v, ex, b in zip(learners, values, excluded, sizes):
            t = time.perf_counter()
            batch = learner.choose(v, ex, b)
            learner.note_batch(batch, share + time.perf_counter() - t)
            batches.append(batch)
    return batches


def check_budget(scoring: PopulationScoring, learner, b: int) -> None:
    """Refuse ``candidates`` or ``keep`` below the learner's shortlist ``B`` (its prefilter or 20 b).

    Raises:
        ValidationError: naming the setting, its value and ``B``.
    """
    shortlist = learner.prefilter or 20 * b
    for name in ("candidates", "keep"):
        value = getattr(scoring, name)
        if value is not None and value < shortlist:
            raise ValidationError(
                f"PopulationScoring.{name}={value} is below the selector's shortlist B={shortlist} "
                f"(prefilter, or 20 x the batch size {b}); use at least {shortlist}"
            )


def batches_with_others(learner: object) -> bool:
    """Whether ``learner``'s batches are computed together with others'.

    So are an :class:`~torchpref.ActiveLearner`'s (it exposes ``excluded_for``, ``choose`` and
    ``scoring_samples``); other learners ask on their own.
    """
    return all(
        callable(getattr(learner, name, None)) for name in ("excluded_for", "choose", "scoring_samples")
    )


def draw_posteriors(learners: Sequence, num_samples: int | None = None) -> None:
    """Draw the posterior of every learner whose answers changed, as one batch per sampler kind.

    Each learner gets its own :class:`~torchpref.posterior.Samples` (``[M, d]``) through
    ``set_posterior``, drawn with its own generator and warm start.

    Args:
        learners: the learners.
        num_samples: draw at most this many samples ``M`` (``None``: each learner's
            ``num_samples``).
    """
    stale = [learner for learner in learners if learner.posterior_stale]

    def size(learner) -> int:
        return learner.num_samples if num_samples is None else min(num_samples, learner.num_samples)

    groups = _groups(stale, lambda learner: (_sampler_key(learner), size(learner)))
    # at most SAMPLE_GROUP participants per call of 1000 samples (more for fewer samples: fewer
    # chains): larger ones outgrow the cache (each step's tensors are P x C x n) and gain
    # nothing; a participant's samples do not depend on its group
    groups = [
        g[s : s + step]
        for g in groups
        for step in [max(SAMPLE_GROUP, SAMPLE_GROUP * 1000 // size(g[0]))]
        for s in range(0, len(g), step)
    ]
    for group in groups:
        first = group[0]
        start = time.perf_counter()
        results = first.sampler.sample_many(
            [learner.data() for learner in group],
            size(first),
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


def score_approximately(
    learners: Sequence, excluded: Sequence[Tensor], scoring: PopulationScoring
) -> list[Tensor]:
    """Objective values ``[K]`` of each learner's pool computed with less work, together.

    For each learner (its posterior drawn): ``S = scoring.candidates`` of its queries left,
    drawn uniformly without replacement from ``learner.streams.scoring`` (all of them when
    fewer are left or ``candidates`` is ``None``), scored with all its samples, or first with
    ``scoring.coarse_samples`` of them (drawn from the same stream next) and then the best
    ``scoring.keep`` with all. Learners over the same pool and objective are scored as one
    call per stage (:meth:`~torchpref.objectives.Objective.score_each`, ``[P, S]``).

    Args:
        learners: ``P`` learners whose posteriors are drawn.
        excluded: per learner a ``[K]`` bool mask of the queries it may not be asked.
        scoring: the approximation.

    Returns:
        Per learner ``[K]`` values (the samples' dtype, the learner's device): the objective on
        the queries scored last, ``-inf`` elsewhere. Learners that lack the candidates or
        samples to leave out are scored exactly as :func:`score_together` would.
    """
    learners, excluded = list(learners), list(excluded)
    out: list[Tensor | None] = [None] * len(learners)
    exact, subsets = [], []  # learner positions scored exactly; (position, pool ids) of the others
    with intra_op_threads(1):
        for i, learner in enumerate(learners):
            ids = candidate_ids(excluded[i], scoring.candidates, learner.streams.scoring)
            left = excluded[i].numel() - int(excluded[i].sum())
            M = learner.posterior().samples.shape[0]
            staged = scoring.coarse_samples is not None and (
                scoring.coarse_samples < M or scoring.keep < left
            )
            if ids is None and not staged:
                exact.append(i)
            else:
                subsets.append((i, (~excluded[i]).nonzero().squeeze(1) if ids is None else ids))
    for i, v in zip(exact, score_together([learners[i] for i in exact], [excluded[i] for i in exact])):
        out[i] = v
    # one call per pool and objective (as score_together groups them) and subset size
    for group in _groups(subsets, lambda item: (_scoring_key(learners[item[0]]), item[1].shape[0])):
        for (i, _), v in zip(
            group, _score_subsets([learners[i] for i, _ in group], [ids for _, ids in group], scoring)
        ):
            out[i] = v
    return out  # type: ignore[return-value]


def candidate_ids(excluded: Tensor, size: int | None, generator: torch.Generator) -> Tensor | None:
    """``size`` pool indices drawn uniformly without replacement from the queries not excluded.

    Args:
        excluded: ``[K]`` bool mask (any device).
        size: how many (``None``, or at least the queries left: ``None``, the whole pool).
        generator: a CPU generator; the draw takes ``K`` uniform keys from it (the
            ``size`` largest keys of the queries left win).

    Returns:
        ``LongTensor [size]`` ascending, on ``excluded``'s device, or ``None``.
    """
    left = excluded.numel() - int(excluded.sum())
    if size is None or size >= left:
        return None
    keys = torch.rand(excluded.numel(), generator=generator).to(excluded.device)
    keys.masked_fill_(excluded, -1.0)  # below every key in [0, 1): never among the largest
    return keys.topk(size, sorted=False).indices.sort().values


def _score_subsets(learners: list, pool_ids: list[Tensor], scoring: PopulationScoring) -> list[Tensor]:
    """Values ``[K]`` per learner from its ``pool_ids [n]`` (the same n for all), in one or two stages."""
    first = learners[0]
    psi = first.pool.psi
    samples = torch.stack([learner.scoring_samples().to(first.device) for learner in learners])
    objective = first.make_objective(samples)  # [P, M, d]
    ids = torch.stack(pool_ids)  # [P, n]
    M = samples.shape[1]
    if scoring.coarse_samples is not None and (scoring.coarse_samples < M or scoring.keep < ids.shape[1]):
        m = min(scoring.coarse_samples, M)
        with intra_op_threads(1):
            subsets = [torch.randperm(M, generator=learner.streams.scoring)[:m].to(first.device)
                       for learner in learners]  # fmt: skip
        coarse_samples = torch.stack([W[pick] for W, pick in zip(samples, subsets)])
        coarse = objective.with_samples(coarse_samples).score_each(list(psi[ids]))  # [P, n]
        keep = min(scoring.keep, ids.shape[1])
        best = coarse.topk(keep, dim=1).indices.sort(dim=1).values  # [P, keep], ascending pool order
        ids = ids.gather(1, best)
    values = objective.score_each(list(psi[ids]))  # [P, n]
    full = torch.full((len(learners), len(first.pool)), -math.inf, dtype=values.dtype, device=values.device)
    full.scatter_(1, ids, values)
    return list(full)


def _groups(items: Sequence, key) -> list[list]:
    groups: dict[Hashable, list] = {}
    for item in items:
        groups.setdefault(key(item), []).append(item)
    return list(groups.values())


def _sampler_key(learner) -> Hashable:
    # the repr names the model and the prior; the attributes are the sampler's own options
    # (chains, warm-up, thinning, a chain's first covariance, ...), which a group draws with its
    # first learner's sampler
    sampler = learner.sampler
    plain = (str, int, float, tuple, torch.dtype, type(None))
    options = sorted(
        (k, (tuple(v.shape), tuple(v.flatten().tolist())) if isinstance(v, Tensor) else v)
        for k, v in vars(sampler).items()
        if isinstance(v, plain) or (isinstance(v, Tensor) and v.numel() <= 4096)
    )
    return (type(sampler), repr(sampler), tuple(options), learner.num_samples, str(learner.device))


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
