"""The active learning loop: sample the posterior, score the pool, select a batch, ask, update."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from . import selectors
from .callbacks import Callback, check_callbacks
from .checks import (
    as_float32,
    as_unit,
    check_answers,
    check_batch,
    check_ids,
    check_integer,
    check_matrix,
    check_positive,
)
from .errors import TorchprefTypeError, UnknownNameError, UnsupportedError, ValidationError
from .likelihood import NoiseModel, make_noise_model
from .objectives import Objective, objective_factory, objective_name, two_stage_scores
from .parallel import check_workers, single_threaded
from .pool import QueryPool
from .selectors import Selector

if TYPE_CHECKING:
    from .envs import Task
    from .posterior import Sampler
    from .posterior.base import Samples
    from .users import User


@dataclass(frozen=True)
class Batch:
    """Queries handed to a user.

    Attributes:
        ids: ``[b]`` int64 query ids (unique within a learner; pass them back to ``tell``).
        indices: ``[b]`` int64 pool indices (``-1`` for synthesised queries).
        inputs: ``[b, 2, z]`` both sides' inputs.
        psi: ``[b, d]`` feature differences.
        values: ``[b]`` objective values (NaN for the random first batch).
    """

    ids: Tensor
    indices: Tensor
    inputs: Tensor
    psi: Tensor
    values: Tensor

    def __len__(self) -> int:
        return self.ids.numel()


@dataclass(frozen=True)
class BatchRecord:
    """What happened in one batch, emitted to callbacks after its answers.

    Attributes:
        queries: queries answered so far.
        alignment: ``w_true . w_hat / |w_hat|`` (None without ``w_true``).
        w_hat: ``[d]`` posterior mean of the unit samples.
        diagnostics: the sampler's (acceptance rate, ESS, R-hat, ...).
        indices: pool indices of the batch (``-1`` where synthesised).
        answers: the batch's answers.
        objective: objective values of the chosen queries (NaN for a random batch).
        sample_seconds: seconds to draw the posterior after this batch's answers.
        select_seconds: seconds to score and select this batch (0 for the random first batch).
        holdout_accuracy: share of held-out pairs whose true answer ``w_hat`` predicts.
        extra: method-specific fields (e.g. synthesised inputs and psi).
    """

    queries: int
    alignment: float | None
    w_hat: list[float]
    diagnostics: dict[str, float]
    indices: list[int]
    answers: list[int]
    objective: list[float]
    sample_seconds: float
    select_seconds: float
    holdout_accuracy: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The record as a flat JSON-able dict (the ``extra`` fields merged in)."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "extra"}
        out.update(self.extra)
        return out


def derive_seed(seed: int, stream: str) -> int:
    """A seed for one named random stream of a run (sampler, selector, ...)."""
    words = [int(seed), *stream.encode()]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


NONBATCH = "nonbatch"  # the selector value that synthesises each query instead of choosing from the pool
SCORING = ("exact", "two_stage")


DEFAULT_OBJECTIVE = "information_gain"  # measured best against the paper's setting: docs/results/same_work.md


def default_objective(likelihood: str | NoiseModel | None) -> str:
    """The objective a run uses unless given: it follows the noise model.

    Information gain under Bradley-Terry learns best in the paper's setting (a noisy softmax
    user; measured in ``docs/results/same_work.md``), so it is the default; asking for the
    paper's likelihood gives the paper's volume removal, its exact configuration.

    >>> default_objective(None), default_objective("softmax"), default_objective("paper")
    ('information_gain', 'information_gain', 'volume_removal')
    """
    name = likelihood.name if isinstance(likelihood, NoiseModel) else likelihood
    return "volume_removal" if name == "paper" else DEFAULT_OBJECTIVE


def default_likelihood(objective: str | type[Objective] | Callable[..., Objective]) -> str:
    """The noise model an objective implies: its class's ``default_likelihood``.

    ``"softmax"`` for information gain (a proper distribution over the answers), the paper's
    ``"paper"`` for volume removal.

    >>> default_likelihood("information_gain"), default_likelihood("volume_removal")
    ('softmax', 'paper')
    """
    cls = objective_factory(objective)[1]
    return cls.default_likelihood if cls is not None else "paper"


def default_batch_size(selector: object) -> int:
    """``b`` when none is given: 1 for the non-batch method, else 10 (the paper's)."""
    return 1 if selector == NONBATCH else 10


def _sampler_base() -> type:
    from .posterior import Sampler

    return Sampler


def _generator(seed: int, stream: str) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(seed, stream))


class ActiveLearner:
    """Batch active preference learning over a query pool.

    Args:
        pool: the candidate queries.
        selector: how a batch is chosen: a :class:`~torchpref.selectors.Selector` (a selector
            with its options, e.g. ``Selector("dpp", gamma=2.0)``), a selector function, a
            registry name (``torchpref.selectors.SELECTORS``), or ``"nonbatch"`` (synthesise
            each query by L-BFGS instead of choosing from the pool).
        objective: what scores a query: a registry name (``"volume_removal"``,
            ``"information_gain"``), an :class:`~torchpref.objectives.Objective` subclass, or a
            factory such as ``functools.partial(VolumeRemoval, chunk=512)``. None (the
            default) follows the likelihood (see :func:`default_objective`): information gain,
            or volume removal when the paper's likelihood is given.
        likelihood: the noise model of the sampler and the objective: a name (``"paper"``,
            ``"softmax"``) or a :class:`~torchpref.likelihood.NoiseModel` (with its own
            ``beta``). None (the default) takes a given sampler object's noise model, else the
            objective's default: ``"paper"`` for volume removal, ``"softmax"`` for information
            gain (which refuses ``"paper"``: that likelihood does not sum to 1 over the
            answers). One noise model serves the whole run; a combination that cannot work is
            refused here.
        beta: the rationality of a likelihood given by name.
        batch_size: b, queries per batch (default 10; 1 for ``"nonbatch"``).
        prefilter: B, candidates the diversity selectors look at (default 20 b), for a selector
            given by name (a :class:`~torchpref.selectors.Selector` carries its own).
        num_samples: M, posterior samples per batch (an integer).
        sampler: a :class:`~torchpref.posterior.Sampler` (its dimension, device and noise model
            must match the run's), a sampler class, or a registry name
            (``"adaptive_metropolis"``, ``"adaptive_metropolis_chain"``, ``"nuts"``).
        prior: the sampler's prior over the weights, for a sampler given by name or class:
            ``"ball"`` (uniform on the unit ball, the paper's) or ``"sphere"`` (uniform on the
            unit sphere); ``None`` (the default) takes the sampler's default, ``"ball"``. A
            :class:`~torchpref.posterior.Sampler` object carries its own: ``prior`` must then
            be ``None`` or the same. The one used is :attr:`prior`.
        scoring: ``"exact"`` (default) or ``"two_stage"`` (score with a sample subset, rescore
            a shortlist exactly).
        allow_repeats: ask queries again that were answered before (the paper's code does).
        w_true: ``[d]`` true weights, to report alignment.
        holdout: ``[H, d]`` finite psi of held-out pairs, to report holdout accuracy (needs
            ``w_true``).
        callbacks: :class:`torchpref.callbacks.Callback` instances; ``run`` calls their
            ``on_start``, ``on_batch`` and ``on_end`` (other objects raise ``TypeError``).
        seed: seeds every random stream of the run.
        device: where the math runs.
        task: the task (needed by ``"nonbatch"``).
        workers: threads that score the pool (``None``: ``torch.get_num_threads()``). Each
            scores row chunks with one torch intra-op thread, taking them from a shared
            counter, and the learner's other work runs with one intra-op thread, so a batch
            stays fast when other processes share the CPU; results do not depend on it.

    Example:
        >>> import torch
        >>> from torchpref import QueryPool, SimulatedUser, envs
        >>> pool = QueryPool.sample(envs.make("lds", dim=2), 50, seed=0)
        >>> w_true = torch.tensor([1.0, 0.0])
        >>> learner = ActiveLearner(pool, batch_size=2, num_samples=50, w_true=w_true)
        >>> records = learner.run(SimulatedUser(w_true, seed=0), 4)  # 2 batches of b = 2
        >>> [r.queries for r in records], learner.posterior().samples.shape
        ([2, 4], torch.Size([50, 2]))

        Or drive it by hand: ``ask`` hands out a :class:`Batch`, ``tell`` takes its answers.

        >>> batch = learner.ask()
        >>> batch.psi.shape
        torch.Size([2, 2])
        >>> learner.tell(batch.ids, SimulatedUser(w_true, kind="oracle").answer(batch.psi))
        >>> learner.num_answered
        6
    """

    def __init__(
        self,
        pool: QueryPool,
        selector: str | Selector | Callable[..., Tensor] = "successive_elimination",
        objective: str | type[Objective] | Callable[..., Objective] | None = None,
        likelihood: str | NoiseModel | None = None,
        beta: float = 1.0,
        batch_size: int | None = None,
        prefilter: int | None = None,
        num_samples: int = 1000,
        sampler: str | Sampler | type[Sampler] = "adaptive_metropolis",
        prior: str | None = None,
        scoring: str = "exact",
        allow_repeats: bool = False,
        w_true: Tensor | None = None,
        holdout: Tensor | None = None,
        callbacks: Sequence[Callback] = (),
        seed: int = 0,
        device: str | torch.device = "cpu",
        task: Task | None = None,
        workers: int | None = None,
    ):
        from .posterior import ChainState

        self.device = torch.device(device)
        self.pool = pool.to(self.device)
        if scoring not in SCORING:
            raise UnknownNameError(f"unknown scoring '{scoring}'; known: {', '.join(SCORING)}")
        batch_size = default_batch_size(selector) if batch_size is None else batch_size
        check_batch(len(self.pool), batch_size)
        check_integer(num_samples, "num_samples")
        self.selector = self._resolve_selector(selector, prefilter)
        if objective is None:
            given = (
                sampler.noise if likelihood is None and isinstance(sampler, _sampler_base()) else likelihood
            )
            objective = default_objective(given)
        self._objective, objective_class = objective_factory(objective)
        self.objective_name = objective_name(objective_class, objective)
        self.noise = self._resolve_noise(likelihood, beta, sampler, objective_class)
        self.likelihood, self.beta = self.noise.name, self.noise.beta
        self.sampler = self._resolve_sampler(sampler, prior)
        if self.selector is None:  # non-batch
            if batch_size != 1:
                raise UnsupportedError(
                    f"the nonbatch method asks one query at a time; got batch size {batch_size}"
                )
            if task is None:
                task = self.pool.make_task()
        self.batch_size, self.num_samples = batch_size, int(num_samples)
        self.scoring, self.allow_repeats, self.task = scoring, allow_repeats, task
        self.workers = check_workers(workers) if workers is not None else None
        self.callbacks = check_callbacks(callbacks)
        self.seed = int(seed)
        self.w_true = None if w_true is None else as_unit(as_float32(w_true, "w_true"), "w_true")
        if self.w_true is not None and self.w_true.numel() != self.pool.dim:
            raise ValidationError(
                f"w_true has {self.w_true.numel()} entries but the pool's features have {self.pool.dim}"
            )
        self.holdout = None
        if holdout is not None:
            holdout = check_matrix(as_float32(holdout, "holdout"), "holdout", cols=self.pool.dim)
            self.holdout = holdout.to(self.device)
        self._sampler_gen = _generator(seed, "sampler")
        # The sampler's warm start: the last draw's Samples.state, passed as init= to the next
        # draw. Plain tensors (ChainState.to_tensors) that save with the rest of the learner.
        self.chain_state: ChainState | None = None
        self._selector_gen = _generator(seed, "selector")
        self._scoring_gen = _generator(seed, "scoring")
        self._synth_gen = _generator(seed, "synthesis")
        # answered queries
        self._psi: list[Tensor] = []
        self._answers: list[int] = []
        self._asked_indices = torch.zeros(len(self.pool), dtype=torch.bool, device=self.device)
        # pending queries: id -> (pool index, psi, inputs)
        self._pending: dict[int, tuple[int, Tensor, Tensor]] = {}
        self._next_id = 0
        self._samples = None  # posterior Samples for the answers so far
        self._samples_n = -1
        self._sample_seconds = 0.0
        self._last_batch: dict[str, Any] | None = None

    # ---- components ------------------------------------------------------------------------
    @staticmethod
    def _resolve_selector(selector, prefilter: int | None) -> Selector | None:
        """The run's selector object (``None`` for the non-batch method)."""
        if isinstance(selector, Selector):
            if prefilter is not None:
                raise UnsupportedError(
                    f"prefilter={prefilter} given beside {selector!r}; set it on the Selector instead"
                )
            return selector
        if selector == NONBATCH:
            return None
        if isinstance(selector, str):
            return Selector(selector, prefilter=prefilter)
        if callable(selector):
            return Selector(selector, prefilter=prefilter)
        raise TorchprefTypeError(
            "selector must be a Selector, a selector function or a registry name, "
            f"got {type(selector).__name__}"
        )

    @staticmethod
    def _resolve_noise(likelihood, beta: float, sampler, objective_class) -> NoiseModel:
        """The run's one noise model, checked against the objective."""
        from .posterior import Sampler

        if isinstance(likelihood, NoiseModel):
            noise = likelihood
        elif likelihood is None and isinstance(sampler, Sampler):
            noise = sampler.noise
        elif likelihood is None:
            default = objective_class.default_likelihood if objective_class is not None else "paper"
            noise = make_noise_model(default, beta)
        elif isinstance(likelihood, str):
            noise = make_noise_model(likelihood, beta)
        else:
            raise TorchprefTypeError(
                f"likelihood must be a name, a NoiseModel or None, got {type(likelihood).__name__}"
            )
        supported = getattr(objective_class, "likelihoods", None)
        if supported is not None and noise.name not in supported:
            raise UnsupportedError(
                f'objective "{objective_name(objective_class, objective_class)}" needs likelihood='
                + " or ".join(f'"{n}"' for n in supported)
                + f', not "{noise.name}"'
                + (" (the paper's likelihood does not sum to 1 over the answers)" * (noise.name == "paper"))
                + "; pass one of those or leave likelihood out"
            )
        return noise

    def _resolve_sampler(self, sampler, prior: str | None) -> Sampler:
        """The run's sampler object, under the run's noise model, dimension, device and prior."""
        from .posterior import Sampler, make_sampler
        from .posterior.base import check_prior

        d = self.pool.dim
        options = {} if prior is None else {"prior": check_prior(prior)}
        if isinstance(sampler, str):
            return make_sampler(sampler, d, likelihood=self.noise, device=self.device, **options)
        if isinstance(sampler, type) and issubclass(sampler, Sampler):
            return sampler(d, self.noise, device=self.device, **options)
        if not isinstance(sampler, Sampler):
            raise TorchprefTypeError(
                f"sampler must be a Sampler, a Sampler class or a registry name, got {type(sampler).__name__}"
            )
        if sampler.dim != d:
            raise ValidationError(f"the sampler has dim={sampler.dim} but the pool's features have {d}")
        if prior is not None and prior != sampler.prior:
            raise UnsupportedError(
                f'prior="{prior}" given beside {sampler!r}; set it on the sampler instead, or leave prior out'
            )
        if sampler.device != self.device:
            raise UnsupportedError(f"the sampler runs on {sampler.device} but the learner on {self.device}")
        if type(sampler.noise) is not type(self.noise) or sampler.noise.beta != self.noise.beta:
            raise UnsupportedError(
                f"the sampler samples under {sampler.noise!r} but the run's likelihood is {self.noise!r}; "
                "one noise model serves the whole run: give the same one to both, or leave likelihood out"
            )
        return sampler

    @property
    def prior(self) -> str:
        """The sampler's prior over the weights: ``"ball"`` or ``"sphere"``."""
        return self.sampler.prior

    @property
    def selector_name(self) -> str:
        """The selector's name (``"nonbatch"`` for the non-batch method)."""
        return NONBATCH if self.selector is None else self.selector.name

    @property
    def prefilter(self) -> int | None:
        """B, the selector's shortlist size (``None``: its default, 20 b)."""
        return None if self.selector is None else self.selector.prefilter

    def make_objective(self, samples: Tensor) -> Objective:
        """The run's objective over ``samples [M, d]``."""
        return self._objective(samples, likelihood=self.likelihood, beta=self.beta, workers=self.workers)

    # ---- state -----------------------------------------------------------------------------
    @property
    def num_answered(self) -> int:
        """``n``, the queries answered so far."""
        return len(self._answers)

    @property
    def num_pending(self) -> int:
        """Queries handed out by ``ask`` and not yet answered."""
        return len(self._pending)

    def data(self) -> tuple[Tensor, Tensor]:
        """Answered queries: ``psi [n, d]`` (float32) and ``answers [n]`` (int64)."""
        d = self.pool.dim
        if not self._psi:
            return torch.zeros(0, d, device=self.device), torch.zeros(0, dtype=torch.long, device=self.device)
        return torch.stack(self._psi), torch.tensor(self._answers, dtype=torch.long, device=self.device)

    def posterior(self) -> Samples:
        """Posterior samples for the answers so far (``Samples``: ``[M, d]`` unit rows).

        Re-sampled only when answers arrived since the last draw. Each draw warm-starts from
        :attr:`chain_state` (the previous draw's ``Samples.state``, passed as the sampler's
        ``init``) and replaces it with the new state; set ``chain_state`` (e.g. to
        ``ChainState.from_tensors(saved)``) before the next draw to rebuild a saved learner's
        posterior, or to ``None`` for a cold start.
        """
        if self._samples_n != self.num_answered:
            psi, answers = self.data()
            start = time.perf_counter()
            self._samples = self.sampler.sample(
                psi, answers, self.num_samples, generator=self._sampler_gen, init=self.chain_state
            )
            self.chain_state = self._samples.state
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self._sample_seconds = time.perf_counter() - start
            self._samples_n = self.num_answered
        return self._samples

    def w_hat(self) -> Tensor:
        """``w_hat [d]``, the posterior mean of the unit weight samples."""
        return self.posterior().samples.mean(0)

    # ---- asking ----------------------------------------------------------------------------
    @single_threaded
    def ask(self, b: int | None = None) -> Batch:
        """The next ``b`` queries (default the batch size); never one still awaiting its answer.

        The first batch of a run is random, as in the paper; later ones come from the method.

        Raises:
            TypeError: ``b`` is not an integer (e.g. ``"3"`` or ``2.5``).
            ValueError: ``b`` is not positive, or more than the queries left in the pool.
        """
        b = self.batch_size if b is None else check_integer(b, "b")
        start = time.perf_counter()
        if self.selector is None and self.num_answered + self.num_pending > 0:
            batch = self._ask_synthesised(b)
        else:
            batch = self._ask_pool(b)
        self._last_batch = {
            "select_seconds": time.perf_counter() - start if batch.values.isfinite().any() else 0.0,
            "indices": batch.indices.tolist(),
            "objective": batch.values.tolist(),
        }
        if self.selector is None and batch.indices[0] < 0:
            self._last_batch["inputs"] = batch.inputs.tolist()
            self._last_batch["psi"] = batch.psi.tolist()
            self._last_batch.update(self._synthesis_info)
        return batch

    def _excluded(self) -> Tensor:
        return self._asked_indices if not self.allow_repeats else self._pending_mask()

    def _pending_mask(self) -> Tensor:
        mask = torch.zeros(len(self.pool), dtype=torch.bool, device=self.device)
        idx = [i for i, _, _ in self._pending.values() if i >= 0]
        if idx:
            mask[torch.tensor(idx, device=self.device)] = True
        return mask

    def _ask_pool(self, b: int) -> Batch:
        excluded = self._excluded()
        available = len(self.pool) - int(excluded.sum())
        if b > available:
            raise ValidationError(
                f"batch size b={b} is larger than the queries left in the pool ({available})"
            )
        first = self.num_answered + self.num_pending == 0
        if first or self.selector is None or self.selector.fn is selectors.SELECTORS.get("random"):
            values = torch.zeros(len(self.pool), device=self.device).masked_fill_(excluded, -math.inf)
            idx = selectors.select("random", self.pool.psi, values, b, generator=self._selector_gen)
            chosen = torch.full((b,), math.nan, device=self.device)
        else:
            values = self.score(excluded)
            idx = self.selector(self.pool.psi, values, b, generator=self._selector_gen)
            chosen = values[idx]
        return self._hand_out(idx, self.pool.psi[idx], self.pool.inputs[idx], chosen)

    @single_threaded
    def score(self, excluded: Tensor | None = None) -> Tensor:
        """Objective values ``[K]`` of every pool query under the current posterior.

        ``-inf`` for excluded queries, and outside the shortlist in two-stage scoring.
        """
        samples = self.posterior().samples.to(self.device)
        objective = self.make_objective(samples)
        if self.scoring == "two_stage":
            prefilter = self.prefilter or 20 * self.batch_size
            keep = max(50 * prefilter, len(self.pool) // 10)  # measured: 99%+ of top-B sets exact
            values, _ = two_stage_scores(objective, self.pool.psi, keep=keep, generator=self._scoring_gen)
        else:
            values = objective(self.pool.psi)
        if excluded is not None:
            values = values.masked_fill(excluded, -math.inf)
        return values

    def _ask_synthesised(self, b: int) -> Batch:
        from .optim import synthesize_query

        samples = self.posterior().samples.to(self.device)
        objective = self.make_objective(samples)
        result = synthesize_query(
            self.task, objective, pool=self.pool, exclude=self._excluded(), generator=self._synth_gen
        )
        self._synthesis_info = {
            "synthesis": {
                "value": result.value,
                "pool_value": result.pool_value,
                "iterations": result.iterations,
                "status": result.status,
                "evaluations": result.evaluations,
                "source": result.source,
                "seconds": result.seconds,
                "gradient": result.gradient,
                "starts": result.starts,
            }
        }
        idx = torch.full((1,), -1, dtype=torch.long, device=self.device)
        values = torch.tensor([result.value], device=self.device)
        return self._hand_out(
            idx,
            result.psi.reshape(1, -1).to(self.device, torch.float32),
            result.inputs.reshape(1, 2, -1).to(self.device),
            values,
        )

    def _hand_out(self, idx: Tensor, psi: Tensor, inputs: Tensor, values: Tensor) -> Batch:
        ids = torch.arange(self._next_id, self._next_id + idx.numel(), dtype=torch.long)
        self._next_id += idx.numel()
        for qid, i, p, x in zip(ids.tolist(), idx.tolist(), psi, inputs):
            self._pending[qid] = (i, p, x)
        pool_idx = idx[idx >= 0]
        self._asked_indices[pool_idx] = True
        return Batch(ids, idx, inputs, psi, values)

    # ---- answers ---------------------------------------------------------------------------
    def tell(self, ids: Tensor | Sequence[int], answers: Tensor | Sequence[int]) -> None:
        """Record answers (+1: A preferred, -1: B) for pending query ids.

        In any order; part of a batch may be answered now and the rest later.

        Raises:
            TypeError: ``ids`` that are not integers (``1.7``, float tensors) or ``answers``
                that are booleans.
            ValueError: unknown or repeated ids, or answers other than +1 / -1.
        """
        ids = check_ids(ids, "ids")
        answers = torch.as_tensor(answers).reshape(-1).cpu()
        check_answers(answers, ids.numel())
        if ids.unique().numel() != ids.numel():
            raise ValidationError("tell got the same query id twice")
        unknown = [int(i) for i in ids if int(i) not in self._pending]
        if unknown:
            raise ValidationError(f"query ids {unknown[:5]} are not awaiting answers")
        for qid, a in zip(ids.tolist(), answers.tolist()):
            _, p, _ = self._pending.pop(qid)
            self._psi.append(p.to(self.device, torch.float32))
            self._answers.append(int(a))

    # ---- reporting -------------------------------------------------------------------------
    @single_threaded
    def record(self, answers: Sequence[int] = ()) -> BatchRecord:
        """A record of the state after the latest answers (draws the posterior if needed)."""
        samples = self.posterior()
        w_hat = samples.samples.mean(0).float().cpu()
        alignment = holdout = None
        if self.w_true is not None:
            alignment = float(w_hat @ self.w_true / w_hat.norm().clamp_min(1e-12))
            if self.holdout is not None and self.holdout.shape[0] > 0:
                truth = self.holdout @ self.w_true.to(self.device) >= 0
                guess = self.holdout @ w_hat.to(self.device) >= 0
                holdout = float((truth == guess).float().mean())
        last = dict(self._last_batch or {"select_seconds": 0.0, "indices": [], "objective": []})
        select_seconds = last.pop("select_seconds")
        indices, objective = last.pop("indices"), last.pop("objective")
        return BatchRecord(
            queries=self.num_answered,
            alignment=alignment,
            w_hat=w_hat.tolist(),
            diagnostics={k: float(v) for k, v in samples.diagnostics.items()},
            indices=indices,
            answers=[int(a) for a in answers],
            objective=objective,
            sample_seconds=self._sample_seconds,
            select_seconds=select_seconds,
            holdout_accuracy=holdout,
            extra=last,
        )

    def run(self, user: User, num_queries: int) -> list[BatchRecord]:
        """Ask ``num_queries`` queries in batches, answering each batch with ``user``.

        Returns:
            One record per batch.
        """
        check_positive(num_queries, "num_queries")
        if num_queries % self.batch_size:
            raise ValidationError(
                f"num_queries {num_queries} is not a multiple of batch_size {self.batch_size}"
            )
        records = []
        for cb in self.callbacks:
            cb.on_start(self)
        while self.num_answered < num_queries:
            batch = self.ask(self.batch_size)  # sample the posterior, score the pool, select
            answers = user.answer(batch.psi)  # the human (or a simulation) answers
            self.tell(batch.ids, answers)
            records.append(self.record(answers.tolist()))  # alignment, timings, diagnostics
            for cb in self.callbacks:
                cb.on_batch(records[-1])
        for cb in self.callbacks:
            cb.on_end(records)
        return records
