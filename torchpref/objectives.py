"""Acquisition objectives: score candidate queries against posterior weight samples.

Each objective is an ``nn.Module`` holding the samples ``W [M, d]`` as a buffer, so
``.to(device)`` moves it; ``forward(psi [N, d]) -> [N]`` (higher is better) works in chunks of
N so that large pools score in bounded memory. Values are means over the M samples (the
paper's code reports M times these).

A population (a study serving P participants) scores one shared pool together: with samples
``W [P, M, d]`` (participant p's posterior is ``W[p]``), ``forward(psi [N, d]) -> [P, N]``, and
row ``p`` equals the objective over ``W[p]`` alone, bit for bit; ``[M, d]`` is the ``P = 1``
case returned as ``[N]``.

Volume removal under Bradley-Terry reaches its maximum 0.5 at any query whose answer is
balanced, including ``psi = 0`` (A and B identical); pools therefore exclude near-identical
pairs. The paper's approximate-likelihood form has no such degeneracy (it is 0 at psi = 0).

Information gain also takes the weak-preference model (``"weak"``: answers +1, -1 and 0,
"about the same"), over the three outcomes; volume removal has no form for tie answers.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_finite, check_matrix, check_positive
from .errors import TorchprefTypeError, UnknownNameError, UnsupportedError, ValidationError
from .likelihood import weak_log_probs
from .parallel import Scratch, check_workers, map_rows_batched
from .registry import Registry

OBJECTIVES: Registry[type[Objective]] = Registry("objective")


class Objective(nn.Module, ABC):
    """Base class of the objectives: ``objective(psi [N, d]) -> values [N]`` (or ``[P, N]``).

    ``samples`` is ``[M, d]``, or ``[P, M, d]`` for P participants scored together;
    subclasses implement ``_score`` (differentiable) and ``_chunk_stats`` + ``_combine`` (sums
    over one participant's samples in reusable buffers, no autograd).

    Scoring without gradients runs :func:`torchpref.parallel.map_rows_batched`: ``workers``
    threads with one torch intra-op thread each take (participant, row chunk) items from a
    shared counter, which stays fast when other processes share the CPU. With gradients (the
    non-batch optimiser) the chunks run in the calling thread through the differentiable path.

    Args:
        samples: ``[M, d]`` posterior weight samples (unit length), or ``[P, M, d]``: M samples
            of each of P participants.
        beta: the model's rationality.
        chunk: rows of psi scored at once; default ``max(16, 2**19 // (M * buffers))`` (the
            objective's ``buffers`` scratch tensors of ``[chunk, M]`` then fill about 2 MB, a
            core's cache here, while keeping few calls per chunk). It fixes the floating-point
            results; the worker count does not.
        workers: scoring threads (``None``: ``torchpref.parallel.default_workers()``, i.e.
            ``torch.get_num_threads()``).
    """

    def __init__(
        self, samples: Tensor, beta: float = 1.0, chunk: int | None = None, workers: int | None = None
    ):
        super().__init__()
        _check_samples(samples)
        check_positive(beta, "beta")
        if chunk is not None:
            check_positive(chunk, "chunk")
        check_workers(workers)
        self.register_buffer("samples", samples)
        self.beta, self.chunk, self.workers = float(beta), chunk, workers

    def with_samples(self, samples: Tensor) -> Objective:
        """The same objective over other samples (``[M', d]`` or ``[P', M', d]``)."""
        return type(self)(samples, beta=self.beta, chunk=self.chunk, workers=self.workers, **self._options())

    def _options(self) -> dict:
        return {}

    #: The largest value the objective can take, where one is known (``None``: none known). A
    #: query that reaches it cannot be improved on, whatever the samples.
    upper_bound: float | None = None

    @property
    def dim(self) -> int:
        """``d``, the width of the samples (and of the ``psi`` it scores)."""
        return self.samples.shape[-1]

    @property
    def batched(self) -> bool:
        """Whether the samples are ``[P, M, d]`` (scores ``[P, N]``) rather than ``[M, d]``."""
        return self.samples.dim() == 3

    @property
    def num_participants(self) -> int:
        """``P``: 1 for ``[M, d]`` samples."""
        return self.samples.shape[0] if self.batched else 1

    @property
    def num_samples(self) -> int:
        """``M``, the samples per participant."""
        return self.samples.shape[-2]

    def _population(self) -> Tensor:
        """The samples as ``[P, M, d]`` (a view; ``P = 1`` for ``[M, d]``)."""
        return self.samples if self.batched else self.samples.unsqueeze(0)

    def _chunk_size(self) -> int:
        return self.chunk or max(16, 2**19 // (self.num_samples * self.num_buffers))

    def forward(self, psi: Tensor) -> Tensor:
        """Objective value of each query, for each participant.

        Args:
            psi: ``[N, d]`` feature differences (any float dtype; scored in the samples' dtype),
                one pool shared by every participant.

        Returns:
            ``[N]`` values for ``[M, d]`` samples, ``[P, N]`` for ``[P, M, d]`` (row p: the
            objective over ``samples[p]`` alone, bit-identical to scoring it separately), in the
            samples' dtype, on the samples' device.
        """
        psi = _check_psi(psi, self.samples).to(self.samples)  # one copy, shared
        values = self._score_groups([psi] * self.num_participants)
        return values if self.batched else values[0]

    def score_each(self, psis: Sequence[Tensor]) -> Tensor:
        """Each participant's own queries: ``psis[p] [n, d]`` under ``samples[p]``, no gradients.

        Args:
            psis: ``P`` tensors of ``n`` rows each (the same ``n``; any float dtype, scored in
                the samples' dtype), one per participant (``P = 1`` for ``[M, d]`` samples).

        Returns:
            ``[P, n]`` values in the samples' dtype (row p as ``forward`` over ``samples[p]``
            alone would give for ``psis[p]``).

        Raises:
            ValidationError: not one tensor per participant, rows that differ, or a bad width.
        """
        psis = [_check_psi(psi, self.samples) for psi in psis]
        if len(psis) != self.num_participants or len({psi.shape[0] for psi in psis}) > 1:
            raise ValidationError(
                f"score_each needs one [n, d] tensor per participant ({self.num_participants}) with the "
                f"same n; got {len(psis)} of {sorted({psi.shape[0] for psi in psis})} rows"
            )
        with torch.no_grad():
            return self._score_groups(psis)

    def _score_groups(self, psis: list[Tensor]) -> Tensor:
        """``[P, n]`` values of ``psis[p] [n, d]`` under participant p's samples (n shared)."""
        psis = [psi.to(self.samples) for psi in psis]
        M, chunk = self.num_samples, self._chunk_size()
        # one fresh ``[d, M]`` matrix per participant: the same tensor a single objective builds
        Wts = [self._weights(W) for W in self._population()]
        if torch.is_grad_enabled() and (any(p.requires_grad for p in psis) or self.samples.requires_grad):
            return torch.stack(
                [
                    torch.cat([self._score(part, Wt) for part in psi.split(chunk)])
                    for psi, Wt in zip(psis, Wts)
                ]
            )
        with torch.no_grad():
            stats = map_rows_batched(
                lambda p, part, scratch, out: self._chunk_stats(part, Wts[p], scratch, out),
                psis,
                chunk,
                width=self.num_stats,
                workers=self.workers,
            )
            # combined one participant at a time: the exact kernels a single objective runs
            return torch.stack([self._combine(part, M) for part in stats])

    def _weights(self, samples: Tensor) -> Tensor:
        """The ``[d, M]`` matrix the chunks of ``samples [M, d]`` are multiplied by.

        Beta folded in once: y = beta psi . w.
        """
        return (self.beta * samples).T.contiguous()

    @abstractmethod
    def _score(self, psi: Tensor, Wt: Tensor) -> Tensor:
        """Differentiable values of one chunk: ``psi [n, d]``, ``Wt [d, M]`` -> ``[n]``."""

    likelihoods: tuple[str, ...] = ("paper", "softmax")  # the noise models it is defined for
    default_likelihood: str = "paper"  # the one a run uses unless told otherwise
    num_stats: int = 1  # per-query statistics that ``_chunk_stats`` writes
    num_buffers: int = 1  # ``[chunk, M]`` scratch buffers it uses

    @abstractmethod
    def _chunk_stats(self, psi: Tensor, Wt: Tensor, scratch: Scratch, out: Tensor) -> None:
        """The sums over the samples that one chunk's values need, into ``out [num_stats, n]``.

        Runs without autograd, in ``scratch`` buffers.
        """

    @abstractmethod
    def _combine(self, stats: Tensor, M: int) -> Tensor:
        """Values ``[N]`` from the statistics ``[num_stats, N]`` of every query."""

    def extra_repr(self) -> str:
        """``M``, ``d`` and ``beta`` (and ``P`` when batched) for the module's repr."""
        population = f"P={self.num_participants}, " if self.batched else ""
        return f"{population}M={self.num_samples}, d={self.dim}, beta={self.beta}"


def _check_samples(samples: Tensor) -> Tensor:
    """Check that ``samples`` is a finite float ``[M, d]`` or ``[P, M, d]`` tensor, none empty."""
    if not isinstance(samples, Tensor):
        raise TorchprefTypeError(f"samples must be a torch.Tensor, got {type(samples).__name__}")
    if samples.dim() not in (2, 3):
        raise ValidationError(
            "samples must be 2-D [M, d] (one posterior) or 3-D [P, M, d] (P participants), "
            f"got shape {tuple(samples.shape)}"
        )
    if 0 in samples.shape:
        raise ValidationError(f"samples must not be empty, got shape {tuple(samples.shape)}")
    return check_finite(samples, "samples")


def _check_psi(psi: Tensor, samples: Tensor) -> Tensor:
    """Check that ``psi`` is a finite ``[N, d]`` pool matching the samples' width ``d``."""
    if isinstance(psi, Tensor) and psi.dim() == 2 and psi.shape[1] != samples.shape[-1]:
        layout = "[P, M, d]" if samples.dim() == 3 else "[M, d]"
        raise ValidationError(
            f"psi must have {samples.shape[-1]} columns (d, the width of the samples "
            f"{tuple(samples.shape)} read as {layout}); got psi of shape {tuple(psi.shape)}"
        )
    if isinstance(psi, Tensor) and psi.dim() != 2:
        raise ValidationError(
            f"psi must be 2-D [N, d], one pool shared by every participant; got shape {tuple(psi.shape)}"
        )
    return check_matrix(psi, "psi", cols=samples.shape[-1])


@OBJECTIVES.register("volume_removal")
class VolumeRemoval(Objective):
    """Volume removal: ``min(E_w[1 - P(I=+1|w)], E_w[1 - P(I=-1|w)])``.

    With ``likelihood="paper"`` (``P = min(1, exp(y))``) this is
    ``min(mean_m 1 - exp(-relu(y_m)), mean_m 1 - exp(-relu(-y_m)))``, ``y = beta psi . w_m``;
    with ``"softmax"`` it is ``min(mean sigmoid(y), 1 - mean sigmoid(y))``.

    Args:
        samples: ``[M, d]`` posterior weight samples, or ``[P, M, d]`` for P participants
            (scores ``[P, N]``).
        likelihood: ``"paper"`` or ``"softmax"``.
        beta: the model's rationality.
        chunk: rows of psi scored at once.
        workers: scoring threads.

    >>> W = torch.tensor([[0.6, 0.8], [-0.6, 0.8]])
    >>> VolumeRemoval(W)(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    tensor([0.2256, 0.0000])
    """

    # both forms are 1 minus the larger of two means that sum to at least 1
    upper_bound = 0.5

    def __init__(
        self,
        samples: Tensor,
        likelihood: str = "paper",
        beta: float = 1.0,
        chunk: int | None = None,
        workers: int | None = None,
    ):
        super().__init__(samples, beta=beta, chunk=chunk, workers=workers)
        if likelihood == "weak":
            raise UnsupportedError(
                'volume removal has no form for tie answers (likelihood "weak"); '
                "use objective information_gain with it"
            )
        if likelihood not in ("paper", "softmax"):
            raise UnknownNameError(f"unknown likelihood '{likelihood}'; known: paper, softmax")
        self.likelihood = likelihood

    def _options(self) -> dict:
        return {"likelihood": self.likelihood}

    def _score(self, psi: Tensor, Wt: Tensor) -> Tensor:
        y = psi @ Wt
        if self.likelihood == "softmax":
            p = torch.sigmoid(y).mean(-1)
            return torch.minimum(p, 1 - p)
        kept_a = torch.exp(y.clamp(max=0)).mean(-1)  # P(A | w) = min(1, exp(y))
        kept_b = torch.exp((-y).clamp(max=0)).mean(-1)
        return 1 - torch.maximum(kept_a, kept_b)

    @property
    def num_stats(self) -> int:
        """Sums per row that the chunked scoring keeps: 1 (softmax) or 2 (paper)."""
        return 1 if self.likelihood == "softmax" else 2

    num_buffers = num_stats

    def _chunk_stats(self, psi: Tensor, Wt: Tensor, scratch: Scratch, out: Tensor) -> None:
        n, M = psi.shape[0], Wt.shape[1]
        u = torch.matmul(psi, Wt, out=scratch.get(0, n, M, psi))
        if self.likelihood == "softmax":
            torch.sum(u.sigmoid_(), -1, out=out[0])
            return
        # One exponential per (query, sample): u = exp(y) gives P(A | w) = min(u, 1) and
        # P(B | w) = min(1/u, 1) = 1 / max(u, 1); overflow to inf and underflow to 0 stay exact.
        u.exp_()
        torch.sum(torch.clamp(u, max=1, out=scratch.get(1, n, M, psi)), -1, out=out[0])
        torch.sum(u.clamp_(min=1).reciprocal_(), -1, out=out[1])

    def _combine(self, stats: Tensor, M: int) -> Tensor:
        if self.likelihood == "softmax":
            p = stats[0] / M
            return torch.minimum(p, 1 - p)
        return 1 - stats.max(0).values / M

    def extra_repr(self) -> str:
        """The base repr plus the likelihood."""
        return super().extra_repr() + f", likelihood={self.likelihood}"


@OBJECTIVES.register("information_gain")
class InformationGain(Objective):
    """Mutual information (nats) between the answer and w.

    Biyik et al. 2019: ``H(mean_m p_m) - mean_m H(p_m)``, where ``p_m`` is the distribution of
    the answer under sample ``w_m``: ``sigmoid(beta psi . w_m)`` over (A, B) for the softmax
    (Bradley-Terry) noise model, or, for ``likelihood="weak"``, the three outcomes
    ``(P(A), P(B), P(about the same))`` of :class:`~torchpref.likelihood.WeakPreference` with
    ``Delta = beta psi . w_m`` and threshold ``delta``.

    It is defined for those two noise models; a run that uses it samples the posterior under
    the same model.

    Args:
        samples: ``[M, d]`` posterior weight samples, or ``[P, M, d]`` for P participants
            (scores ``[P, N]``).
        beta: the model's rationality.
        chunk: rows of psi scored at once.
        likelihood: ``"softmax"`` (the default) or ``"weak"``.
        workers: scoring threads.
        delta: the weak model's tie threshold (``> 0``; default 1.0); only with ``"weak"``.

    Raises:
        UnsupportedError: another likelihood, or ``delta`` without ``"weak"``.

    >>> W = torch.tensor([[0.6, 0.8], [-0.6, 0.8]])
    >>> InformationGain(W)(torch.tensor([[3.0, 0.0], [0.0, 3.0]])).round(decimals=4)
    tensor([0.2848, 0.0000])
    >>> P2 = torch.stack([W, W.flip(-1)])  # [P, M, d]: two participants, one shared pool
    >>> InformationGain(P2)(torch.tensor([[3.0, 0.0], [0.0, 3.0]])).round(decimals=4)
    tensor([[0.2848, 0.0000],
            [0.0000, 0.2848]])
    >>> weak = InformationGain(W, likelihood="weak", delta=1.0)  # three outcomes
    >>> weak(torch.tensor([[3.0, 0.0], [1.0, 1.0]])).round(decimals=4)
    tensor([0.3157, 0.0479])
    """

    def __init__(
        self,
        samples: Tensor,
        beta: float = 1.0,
        chunk: int | None = None,
        likelihood: str = "softmax",
        workers: int | None = None,
        delta: float | None = None,
    ):
        if likelihood not in self.likelihoods:
            raise UnsupportedError(
                'information gain is defined for the softmax noise model (and "weak", for answers '
                f'with ties), not {likelihood!r}; use likelihood="softmax" (or "weak")'
            )
        if delta is not None and likelihood != "weak":
            raise UnsupportedError(f'delta is the tie threshold of likelihood "weak", not of "{likelihood}"')
        super().__init__(samples, beta=beta, chunk=chunk, workers=workers)
        self.likelihood = likelihood
        self.delta = None
        if likelihood == "weak":
            delta = 1.0 if delta is None else delta
            check_positive(delta, "delta")
            self.delta = float(delta)

    def _options(self) -> dict:
        options: dict = {"likelihood": self.likelihood}
        if self.delta is not None:
            options["delta"] = self.delta
        return options

    def _weights(self, samples: Tensor) -> Tensor:
        if self.likelihood == "weak":
            return super()._weights(samples)  # y = beta psi . w
        return super()._weights(samples) / 2  # the fast path works with h = y / 2

    likelihoods = ("softmax", "weak")
    default_likelihood = "softmax"
    num_stats = num_buffers = 3

    def _chunk_stats(self, psi: Tensor, Wt: Tensor, scratch: Scratch, out: Tensor) -> None:
        if self.likelihood == "weak":
            # sum_m P_m(A), sum_m P_m(B) and sum_m H(p_m) over the three outcomes
            y = torch.matmul(psi, Wt, out=scratch.get(0, psi.shape[0], Wt.shape[1], psi))
            log_p = weak_log_probs(y, self.delta)  # n x M x 3
            p = log_p.exp()
            torch.sum(p[..., 0], -1, out=out[0])
            torch.sum(p[..., 1], -1, out=out[1])
            torch.sum(-(p * log_p).sum(-1), -1, out=out[2])
            return
        # With h = y / 2 and t = tanh(h): sigmoid(y) = (1 + t) / 2 and
        # H(sigmoid(y)) = log 2 - log1p(|t|) + |h| - h t  (|h| |t| = h t, formed per element
        # so that large |h| does not cancel in the sums). One tanh (an exponential and a
        # reciprocal) and one logarithm per element.
        n, M = psi.shape[0], Wt.shape[1]
        h = torch.matmul(psi, Wt, out=scratch.get(0, n, M, psi))
        t = torch.tanh(h, out=scratch.get(1, n, M, psi))
        torch.sum(t, -1, out=out[0])
        torch.sum(torch.abs(h, out=scratch.get(2, n, M, psi)).addcmul_(h, t, value=-1), -1, out=out[1])
        torch.sum(t.abs_().log1p_(), -1, out=out[2])

    def _combine(self, stats: Tensor, M: int) -> Tensor:
        if self.likelihood == "weak":
            a, b = stats[0] / M, stats[1] / M
            mean = torch.stack([a, b, (1 - a - b).clamp_min(0)], -1).clamp(0, 1)
            return -torch.special.xlogy(mean, mean).sum(-1) - stats[2] / M
        p_mean = (1 + stats[0] / M) / 2
        cond = math.log(2) + (stats[1] - stats[2]) / M
        return _binary_entropy(p_mean) - cond

    def _score(self, psi: Tensor, Wt: Tensor) -> Tensor:
        if self.likelihood == "weak":
            log_p = weak_log_probs(psi @ Wt, self.delta)  # n x M x 3
            p = log_p.exp()
            mean = p.mean(1)
            return -torch.special.xlogy(mean, mean).sum(-1) + (p * log_p).sum(-1).mean(-1)
        y = 2 * (psi @ Wt)
        p_mean = torch.sigmoid(y).mean(-1)
        # H(sigmoid(y)) = softplus(y) - y * sigmoid(y), stable for large |y|
        cond = (F.softplus(y) - y * torch.sigmoid(y)).mean(-1)
        return _binary_entropy(p_mean) - cond

    def extra_repr(self) -> str:
        """The base repr, plus the likelihood and delta for ``"weak"``."""
        weak = f", likelihood=weak, delta={self.delta}" if self.likelihood == "weak" else ""
        return super().extra_repr() + weak


def _binary_entropy(p: Tensor) -> Tensor:
    # xlogy(0, 0) = 0: a clamp to 1 - 1e-12 rounds to 1 in float32 and gave 0 * log 0 = NaN
    p = p.clamp(0, 1)
    q = 1 - p
    return -(torch.special.xlogy(p, p) + torch.special.xlogy(q, q))


def make_objective(
    name: str, samples: Tensor, likelihood: str | None = None, beta: float = 1.0, **kw
) -> Objective:
    """An objective by registry name (``"volume_removal"`` or ``"information_gain"``).

    ``likelihood=None`` takes the objective's own default (``"paper"`` for volume removal,
    ``"softmax"`` for information gain).
    """
    cls = OBJECTIVES.get(name)
    if likelihood is not None:
        kw["likelihood"] = likelihood
    return cls(samples, beta=beta, **kw)


ObjectiveFactory = Callable[..., Objective]


def objective_factory(
    objective: str | type[Objective] | ObjectiveFactory,
) -> tuple[ObjectiveFactory, type | None]:
    """What ``ActiveLearner(objective=...)`` takes, as ``(factory, objective class)``.

    Args:
        objective: a registry name, an :class:`Objective` subclass, or a factory such as
            ``functools.partial(VolumeRemoval, chunk=512)``; the learner calls it as
            ``factory(samples [M, d], likelihood=..., beta=..., workers=...)`` for every batch
            (plus the noise model's own options, ``delta=...`` for ``"weak"``).

    Returns:
        The factory, and the class it makes where that can be seen (``None`` for an opaque
        callable), whose ``likelihoods`` the learner checks its noise model against.

    >>> objective_factory("information_gain")[1].likelihoods
    ('softmax', 'weak')
    """
    if isinstance(objective, str):
        cls = OBJECTIVES.get(objective)
        return cls, cls
    if isinstance(objective, type):
        if not issubclass(objective, Objective):
            raise TorchprefTypeError(f"objective class {objective.__name__} is not a torchpref Objective")
        return objective, objective
    if isinstance(objective, Objective):
        raise TorchprefTypeError(
            "objective must be a name, an Objective class or a factory, not an objective built on "
            f"samples; pass {type(objective).__name__} (the class) instead"
        )
    if not callable(objective):
        raise TorchprefTypeError(
            "objective must be a registry name, an Objective class or a factory, "
            f"got {type(objective).__name__}"
        )
    inner = getattr(objective, "func", None)  # functools.partial
    cls = inner if isinstance(inner, type) and issubclass(inner, Objective) else None
    return objective, cls


def objective_name(cls: type | None, objective: object) -> str:
    """The registry name of an objective class (else its class or function name)."""
    for name in OBJECTIVES.names():
        if OBJECTIVES.get(name) is cls:
            return name
    target = cls or objective
    return getattr(target, "__name__", type(target).__name__)


def two_stage_scores(
    objective: Objective,
    psi: Tensor,
    keep: int,
    subset: int = 150,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> tuple[Tensor, Tensor]:
    """Approximate scoring of ``psi [N, d]`` in two stages.

    Score all N with a random subset of the samples, keep the best ``keep`` (a generous
    shortlist) and rescore those exactly. A batched objective (samples ``[P, M, d]``) gives each
    participant its own subset and shortlist: participant p's rows equal this function on the
    single objective over ``samples[p]`` with participant p's generator.

    Args:
        objective: the exact objective (its samples are subsampled for stage one).
        psi: ``[N, d]`` candidates, shared by every participant.
        keep: shortlist size (clamped to N).
        subset: samples used in stage one (clamped to M).
        generator: picks the subsets (CPU generators): one generator, or one per participant
            (a list of P). One generator for P participants draws their subsets in turn.

    Returns:
        ``(values, index)``: ``values [N]`` exact on the shortlist and ``-inf`` elsewhere, and
        the shortlist ``index [keep]``; ``[P, N]`` and ``[P, keep]`` for a batched objective.

    >>> W = F.normalize(torch.randn(2, 40, 3), dim=-1)  # 2 participants, 40 samples each
    >>> gens = [torch.Generator().manual_seed(p) for p in range(2)]
    >>> psi = torch.randn(30, 3)
    >>> values, index = two_stage_scores(InformationGain(W), psi, keep=5, subset=10, generator=gens)
    >>> values.shape, index.shape
    (torch.Size([2, 30]), torch.Size([2, 5]))
    """
    P, M = objective.num_participants, objective.num_samples
    _check_psi(psi, objective.samples)
    generators = _participant_generators(generator, P)
    subset = min(int(subset), M)
    keep = min(int(keep), psi.shape[0])
    population = objective._population()
    picks = [torch.randperm(M, generator=g)[:subset].to(population.device) for g in generators]
    sub = torch.stack([W[pick] for W, pick in zip(population, picks)])
    coarse = objective.with_samples(sub if objective.batched else sub[0])(psi)
    coarse = coarse if objective.batched else coarse.unsqueeze(0)
    index = torch.stack([torch.topk(row, keep).indices for row in coarse])
    values = torch.full_like(coarse, -math.inf)
    exact = objective._score_groups([psi[rows] for rows in index])
    for row, rows, part in zip(values, index, exact):
        row[rows] = part
    return (values, index) if objective.batched else (values[0], index[0])


def _participant_generators(
    generator: torch.Generator | Sequence[torch.Generator] | None, P: int
) -> list[torch.Generator | None]:
    """One generator per participant: a list of P as given, else the one generator P times."""
    if generator is None or isinstance(generator, torch.Generator):
        return [generator] * P
    generators = list(generator)
    if len(generators) != P or not all(isinstance(g, torch.Generator) for g in generators):
        raise ValidationError(
            f"generator must be one torch.Generator or a list of one per participant ({P}); "
            f"got {len(generators)} items of types {sorted({type(g).__name__ for g in generators})}"
        )
    return generators
