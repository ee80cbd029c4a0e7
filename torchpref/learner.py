"""The active learning loop: sample the posterior, score the pool, select a batch, ask, update."""

from __future__ import annotations

import inspect
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from . import selectors
from .callbacks import Callback, check_callbacks
from .checks import (
    as_float32,
    as_unit,
    check_answer_values,
    check_answers,
    check_batch,
    check_ids,
    check_integer,
    check_matrix,
    check_positive,
)
from .errors import TorchprefTypeError, UnknownNameError, UnsupportedError, ValidationError
from .features.spec import Learned, learned_spec
from .likelihood import NoiseModel, make_noise_model, reference_beta
from .loop import (
    NONBATCH,
    SCORING,
    Batch,
    BatchRecord,
    default_batch_size,
    default_objective,
    derive_seed,
    read_learner_file,
    resolve_noise,
    resolve_selector,
    saved_user,
    write_learner_file,
)
from .objectives import Objective, objective_factory, objective_name
from .parallel import check_workers, single_threaded
from .pool import QueryPool, _describe_spec, _spec_identity
from .posterior import SAMPLERS, ChainState, Sampler, make_sampler
from .posterior.base import Samples, beta_summary, check_prior
from .selectors import Selector

if TYPE_CHECKING:
    from .envs import Task
    from .users import User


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
            ``"softmax"``, ``"weak"``) or a :class:`~torchpref.likelihood.NoiseModel` (with its
            own ``beta``, and ``delta`` for a
            :class:`~torchpref.likelihood.WeakPreference`). None (the default) takes a given
            sampler object's noise model, else the objective's default: ``"paper"`` for volume
            removal, ``"softmax"`` for information gain (which refuses ``"paper"``: that
            likelihood does not sum to 1 over the answers). ``"weak"`` admits tie answers
            (``0``, "about the same") and goes with information gain over three outcomes
            (volume removal has no form for ties). One noise model serves the whole run; a
            combination that cannot work is refused here.
        beta: the person's rationality. ``None`` (the default) infers it jointly with the
            weights (prior ``"scaled"``: every sample is a ``(w, beta)`` pair; see
            ``beta_scoring`` for how the objectives use them); a number fixes it, as the paper
            does with 1. With a fixed-direction prior (``prior="ball"`` or ``"sphere"``) given
            explicitly, or a :class:`~torchpref.likelihood.NoiseModel` object, an unset beta is
            the model's own (1 for a name); so it is with ``likelihood="paper"``, whose answer
            probabilities do not sum to 1 and so cannot carry an inferred beta (it is the
            paper's configuration).
            An inferred beta takes the softmax likelihood unless ``"weak"`` is given, whatever
            the objective.
        beta_prior: ``(median, sigma)``, the prior of an inferred beta: ``log beta`` is normal
            with median ``median`` times the pool's reference rationality
            (:func:`~torchpref.likelihood.reference_beta`, so that one default means the same
            on every task) and standard deviation ``sigma``. Default
            :data:`DEFAULT_BETA_PRIOR`, settled on a grid of tasks and users
            (``docs/results/person_model.md``).
        beta_scoring: how the objective scores the samples of an inferred beta: ``"median"``
            (the default) scores every sampled direction at the posterior median of beta, so
            that queries are chosen for what they say about the reward; ``"joint"`` scores each
            sample with its own beta, which also values what an answer says about beta itself
            (measured on the grid: it spends queries on the rationality and learns the reward
            more slowly where one feature dominates the others' scale). No effect with a fixed
            beta.
        delta: the tie threshold of ``likelihood="weak"`` given by name (``> 0``; ``None``:
            the model's default, 1.0); refused beside any other likelihood or a
            :class:`~torchpref.likelihood.NoiseModel` object (which carries its own).
        batch_size: b, queries per batch (default 10; 1 for ``"nonbatch"``).
        prefilter: B, candidates the diversity selectors look at (default 20 b), for a selector
            given by name (a :class:`~torchpref.selectors.Selector` carries its own).
        num_samples: M, posterior samples per batch (an integer).
        sampler: a :class:`~torchpref.posterior.Sampler` (its dimension, device and noise model
            must match the run's), a sampler class, or a registry name
            (``"adaptive_metropolis"``, ``"adaptive_metropolis_chain"``, ``"nuts"``).
        prior: the sampler's prior over the weights, for a sampler given by name or class:
            ``"scaled"`` (directions uniform on the sphere, the rationality inferred),
            ``"ball"`` (uniform on the unit ball, the paper's) or ``"sphere"`` (uniform on the
            unit sphere), the last two with a fixed beta; ``None`` (the default) is
            ``"scaled"`` when ``beta`` is ``None``, else ``"ball"``. A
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
        features: ``"task"`` (the pool's features, the default) or learned ones:
            ``"learned"`` or a :class:`~torchpref.features.Learned` with their options, which
            makes the learner a :class:`~torchpref.features.NeuralActiveLearner` (the other
            options by keyword; ``holdout`` a :class:`~torchpref.features.HeldOut`; exact
            scoring only).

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

    def __new__(cls, *args: Any, features: str | Learned = "task", **kwargs: Any):
        """An ActiveLearner, or with learned ``features`` a NeuralActiveLearner (see ``features``)."""
        spec = learned_spec(features)
        if spec is None:
            return super().__new__(cls)
        from .features.learner import NeuralActiveLearner

        if len(args) > 1:
            raise ValidationError(
                "with learned features give the learner's options by keyword (after the pool)"
            )
        if kwargs.get("scoring", "exact") != "exact":
            raise UnsupportedError(
                f"learned features score exactly; scoring={kwargs['scoring']!r} is not supported"
            )
        if isinstance(kwargs.get("holdout"), Tensor):
            raise UnsupportedError(
                "learned features measure held-out accuracy on held-out trajectories: give "
                "holdout=torchpref.features.HeldOut.sample(task, size, seed), not a psi tensor"
            )
        kwargs.pop("scoring", None)
        return NeuralActiveLearner(*args, **kwargs, **spec.options())

    def __init__(
        self,
        pool: QueryPool,
        selector: str | Selector | Callable[..., Tensor] = "successive_elimination",
        objective: str | type[Objective] | Callable[..., Objective] | None = None,
        likelihood: str | NoiseModel | None = None,
        beta: float | None = None,
        delta: float | None = None,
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
        features: str | Learned = "task",
        beta_prior: Sequence[float] | None = None,
        beta_scoring: str = "median",
    ):
        self.device = torch.device(device)
        self.pool = pool.to(self.device)
        if scoring not in SCORING:
            raise UnknownNameError(f"unknown scoring '{scoring}'; known: {', '.join(SCORING)}")
        batch_size = default_batch_size(selector) if batch_size is None else batch_size
        check_batch(len(self.pool), batch_size)
        check_integer(num_samples, "num_samples")
        self.selector = self._resolve_selector(selector, prefilter)
        if objective is None:
            given = sampler.noise if likelihood is None and isinstance(sampler, Sampler) else likelihood
            objective = default_objective(given)
        self._objective, objective_class = objective_factory(objective)
        self.objective_name = objective_name(objective_class, objective)
        prior = _resolve_prior(prior, beta, likelihood, sampler)
        if prior == "scaled" and likelihood is None:
            likelihood = "softmax"  # inferring beta needs answers' probabilities that sum to 1
        self.beta_prior = check_beta_prior(DEFAULT_BETA_PRIOR if beta_prior is None else beta_prior)
        if beta_scoring not in BETA_SCORING:
            raise UnknownNameError(f"unknown beta_scoring {beta_scoring!r}; known: {', '.join(BETA_SCORING)}")
        self.beta_scoring = beta_scoring
        noise_beta = 1.0 if beta is None else beta  # inferred: the chains carry the scale
        self.noise = self._resolve_noise(likelihood, noise_beta, delta, sampler, objective, objective_class)
        self.likelihood = self.noise.name
        self.sampler = self._resolve_sampler(sampler, prior)
        self.beta = None if self.sampler.infers_beta else self.noise.beta
        if self.beta is not None and beta_prior is not None:
            raise UnsupportedError(
                f"beta_prior={tuple(beta_prior)} is the prior of an inferred beta, but beta is fixed "
                f"(prior {self.prior!r}); leave beta (and prior) out to infer it"
            )
        if self.selector is None:  # non-batch
            if batch_size != 1:
                raise UnsupportedError(
                    f"the nonbatch method asks one query at a time; got batch size {batch_size}"
                )
            if task is None:
                task = self.pool.make_task("synthesise queries (the nonbatch method)")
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
    _resolve_selector = staticmethod(resolve_selector)
    _resolve_noise = staticmethod(resolve_noise)

    def _resolve_sampler(self, sampler, prior: str | None) -> Sampler:
        """The run's sampler object, under the run's noise model, dimension, device and prior."""
        d = self.pool.dim
        options = {} if prior is None else {"prior": check_prior(prior)}
        if prior == "scaled" and not isinstance(sampler, Sampler):
            median, sigma = self.beta_prior
            options.update(beta_median=median * reference_beta(self.pool.psi), beta_sigma=sigma)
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
        if (
            type(sampler.noise) is not type(self.noise)
            or sampler.noise.beta != self.noise.beta
            or sampler.noise.options() != self.noise.options()
        ):
            raise UnsupportedError(
                f"the sampler samples under {sampler.noise!r} but the run's likelihood is {self.noise!r}; "
                "one noise model serves the whole run: give the same one to both, or leave likelihood out"
            )
        return sampler

    @property
    def prior(self) -> str:
        """The sampler's prior over the weights: ``"scaled"``, ``"ball"`` or ``"sphere"``."""
        return self.sampler.prior

    @property
    def infers_beta(self) -> bool:
        """Whether the person's rationality is inferred with the weights (``beta`` is ``None``)."""
        return self.sampler.infers_beta

    @property
    def selector_name(self) -> str:
        """The selector's name (``"nonbatch"`` for the non-batch method)."""
        return NONBATCH if self.selector is None else self.selector.name

    @property
    def prefilter(self) -> int | None:
        """B, the selector's shortlist size (``None``: its default, 20 b)."""
        return None if self.selector is None else self.selector.prefilter

    def scoring_samples(self) -> Tensor:
        """``[M, d]`` float32 weights the objective scores with, on the learner's device.

        The posterior samples where beta is fixed; where it is inferred, ``v = beta w`` for the
        objective's beta of 1, with beta the posterior median (``beta_scoring="median"``) or
        each sample's own (``"joint"``).
        """
        samples = self.posterior()
        if samples.beta is None or self.beta_scoring == "joint":
            return samples.scaled.to(self.device)
        return (samples.samples * samples.beta.median()).to(self.device)

    def make_objective(self, samples: Tensor) -> Objective:
        """The run's objective over ``samples [M, d]``.

        The factory gets ``likelihood``, ``beta`` and ``workers``, plus the noise model's own
        options (``delta`` for ``"weak"``). With an inferred beta, ``samples`` are the
        posterior's ``v = beta w`` (:attr:`~torchpref.posterior.Samples.scaled`) and the
        objective's beta is 1.
        """
        beta = 1.0 if self.beta is None else self.beta
        return self._objective(
            samples, likelihood=self.likelihood, beta=beta, workers=self.workers, **self.noise.options()
        )

    # ---- state -----------------------------------------------------------------------------
    @property
    def num_answered(self) -> int:
        """``n``, the queries answered so far."""
        return len(self._answers)

    @property
    def num_pending(self) -> int:
        """Queries handed out by ``ask`` and not yet answered."""
        return len(self._pending)

    @property
    def pending_ids(self) -> list[int]:
        """The ids of the queries handed out by ``ask`` and not yet answered, in order."""
        return list(self._pending)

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
        if self.posterior_stale:
            psi, answers = self.data()
            start = time.perf_counter()
            samples = self.sampler.sample(
                psi, answers, self.num_samples, generator=self._sampler_gen, init=self.chain_state
            )
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.set_posterior(samples, time.perf_counter() - start)
        return self._samples

    @property
    def posterior_stale(self) -> bool:
        """Whether answers arrived since the last posterior draw (the next needs a new one)."""
        return self._samples_n != self.num_answered

    def set_posterior(self, samples: Samples, seconds: float) -> None:
        """Take a posterior drawn elsewhere for the answers so far (as :meth:`posterior` would).

        :func:`torchpref.population.ask_together` draws many learners' posteriors at once and
        hands each its own; ``samples.state`` becomes the next draw's warm start.
        """
        self._samples, self.chain_state = samples, samples.state
        self._sample_seconds, self._samples_n = float(seconds), self.num_answered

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
        if self.selector is None and self.num_answered + self.num_pending > 0:
            start = time.perf_counter()
            batch = self._ask_synthesised(b)
            self.note_batch(batch, time.perf_counter() - start)
            self._last_batch["inputs"] = batch.inputs.tolist()
            self._last_batch["psi"] = batch.psi.tolist()
            self._last_batch.update(self._synthesis_info)
            return batch
        from .population import ask_together

        return ask_together([self], [b])[0]  # the single learner is the population of one

    def note_batch(self, batch: Batch, seconds: float) -> None:
        """Record the batch just handed out (for :meth:`record`): its indices, values, time."""
        self._last_batch = {
            "select_seconds": seconds if batch.values.isfinite().any() else 0.0,
            "indices": batch.indices.tolist(),
            "objective": batch.values.tolist(),
        }

    def _excluded(self) -> Tensor:
        return self._asked_indices if not self.allow_repeats else self._pending_mask()

    def _pending_mask(self) -> Tensor:
        mask = torch.zeros(len(self.pool), dtype=torch.bool, device=self.device)
        idx = [i for i, _, _ in self._pending.values() if i >= 0]
        if idx:
            mask[torch.tensor(idx, device=self.device)] = True
        return mask

    def excluded_for(self, b: int) -> Tensor:
        """``[K]`` bool: the pool queries a batch of ``b`` may not take (asked, or pending).

        Raises:
            ValidationError: fewer than ``b`` queries are left.
        """
        excluded = self._excluded()
        available = len(self.pool) - int(excluded.sum())
        if b > available:
            raise ValidationError(
                f"batch size b={b} is larger than the queries left in the pool ({available})"
            )
        return excluded

    @property
    def asks_at_random(self) -> bool:
        """Whether the next pool batch is random (the first batch, or the random method)."""
        first = self.num_answered + self.num_pending == 0
        return first or self.selector is None or self.selector.fn is selectors.SELECTORS.get("random")

    def choose(self, values: Tensor | None, excluded: Tensor, b: int) -> Batch:
        """Select ``b`` pool queries from ``values [K]`` (None: at random) and hand them out."""
        if values is None:
            values = torch.zeros(len(self.pool), device=self.device).masked_fill_(excluded, -math.inf)
            idx = selectors.select("random", self.pool.psi, values, b, generator=self._selector_gen)
            chosen = torch.full((b,), math.nan, device=self.device)
        else:
            idx = self.selector(self.pool.psi, values, b, generator=self._selector_gen)
            chosen = values[idx]
        # a pool of features alone has no inputs: its queries carry `[b, 2, 0]`
        pool_inputs = self.pool.inputs
        inputs = pool_inputs[idx] if pool_inputs is not None else self.pool.psi.new_zeros(len(idx), 2, 0)
        return self._hand_out(idx, self.pool.psi[idx], inputs, chosen)

    @single_threaded
    def score(self, excluded: Tensor | None = None) -> Tensor:
        """Objective values ``[K]`` of every pool query under the current posterior.

        ``-inf`` for excluded queries, and outside the shortlist in two-stage scoring.
        """
        from .population import score_together

        self.posterior()
        return score_together([self], [excluded])[0]

    @property
    def two_stage_keep(self) -> int:
        """The shortlist of two-stage scoring: ``max(50 B, K / 10)`` (B the prefilter)."""
        prefilter = self.prefilter or 20 * self.batch_size
        return max(50 * prefilter, len(self.pool) // 10)  # measured: 99%+ of top-B sets exact

    def _ask_synthesised(self, b: int) -> Batch:
        from .optim import synthesize_query

        objective = self.make_objective(self.scoring_samples())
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
        """Record answers (+1: A preferred, -1: B, 0: about the same) for pending query ids.

        In any order; part of a batch may be answered now and the rest later. Ties (``0``) only
        for a noise model that has them (``likelihood="weak"``).

        Raises:
            TypeError: ``ids`` that are not integers (``1.7``, float tensors) or ``answers``
                that are booleans.
            ValueError: unknown or repeated ids, or answers other than +1 / -1 (and 0 under
                ``"weak"``).
        """
        ids = check_ids(ids, "ids")
        answers = check_answer_values(answers)
        self.noise.check_answers(answers, ids.numel())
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
        beta_mean, beta_interval = (None, None) if samples.beta is None else beta_summary(samples.beta)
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
            beta_mean=beta_mean,
            beta_interval=beta_interval,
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

    # ---- saving and loading ----------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """The learner's configuration as JSON: what :meth:`load` rebuilds it from.

        Raises:
            UnsupportedError: a part given as an object that cannot be named (a selector
                function or objective factory outside the registries, an unregistered sampler
                class, a sampler option that is not a plain value).
        """
        return {
            "selector": self._selector_config(),
            "objective": self._objective_config(),
            "likelihood": self.likelihood,
            "beta": self.beta,
            **({"beta_prior": list(self.beta_prior)} if self.infers_beta else {}),
            **({"beta_scoring": self.beta_scoring} if self.infers_beta else {}),
            **({"likelihood_options": self.noise.options()} if self.noise.options() else {}),
            "sampler": self._sampler_config(),
            "batch_size": self.batch_size,
            "num_samples": self.num_samples,
            "scoring": self.scoring,
            "allow_repeats": self.allow_repeats,
            "seed": self.seed,
            "workers": self.workers,
        }

    def _selector_config(self) -> dict[str, Any]:
        if self.selector is None:
            if self.task is not None and _spec_identity(self.task.spec()) != _spec_identity(self.pool.spec):
                raise UnsupportedError(
                    "cannot save the learner: its task differs from the pool's task spec, and only "
                    "the pool's task can be rebuilt"
                )
            return {"name": NONBATCH}
        name, fn = self.selector.name, self.selector.fn
        if name not in selectors.SELECTORS or selectors.SELECTORS.get(name) is not fn:
            raise UnsupportedError(
                f"cannot save the learner: its selector function {name!r} is not in the selector "
                "registry; register it (torchpref.selectors.register_selector) or pass a registry name"
            )
        options = dict(self.selector.options)
        _check_json(options, f"the options of selector {name!r}")
        return {"name": name, "prefilter": self.selector.prefilter, "options": options}

    def _objective_config(self) -> str:
        from .objectives import OBJECTIVES

        name = self.objective_name
        if name not in OBJECTIVES or OBJECTIVES.get(name) is not self._objective:
            raise UnsupportedError(
                f"cannot save the learner: its objective {name!r} is a factory or class outside the "
                "objective registry; pass a registry name (torchpref.objectives.OBJECTIVES)"
            )
        return name

    def _sampler_config(self) -> dict[str, Any]:
        import inspect

        sampler, cls = self.sampler, type(self.sampler)
        if sampler.name not in SAMPLERS or SAMPLERS.get(sampler.name) is not cls:
            raise UnsupportedError(
                f"cannot save the learner: its sampler class {cls.__name__} is not in the sampler registry"
            )
        options: dict[str, Any] = {}
        for key, param in inspect.signature(cls.__init__).parameters.items():
            if key in ("self", "dim", "likelihood", "beta", "device"):
                continue
            if key in ("beta_median", "beta_sigma") and not sampler.infers_beta:
                continue  # the prior of an inferred beta: no option of a fixed-beta sampler's file
            if key == "dtype":
                options[key] = str(sampler.dtype).removeprefix("torch.")
            elif key == "initial_cov":
                default = torch.linalg.cholesky(
                    param.default * torch.eye(sampler.state_width, device=sampler.device, dtype=sampler.dtype)
                )
                if not torch.equal(sampler.initial_chol, default):
                    raise UnsupportedError(
                        f"cannot save the learner: sampler option initial_cov of {cls.__name__} is not "
                        "its default, and only plain option values are saved"
                    )
            elif hasattr(sampler, key):
                options[key] = getattr(sampler, key)
            else:
                raise UnsupportedError(
                    f"cannot save the learner: sampler option {key!r} of {cls.__name__} cannot be read back"
                )
        _check_json(options, f"the options of sampler {sampler.name!r}")
        return {"name": sampler.name, "options": options}

    def pool_identity(self) -> dict[str, Any]:
        """What identifies the learner's pool in a saved file: its task spec, size and psi digest."""
        from .pool import content_hash

        return {
            "spec": self.pool.spec,
            "size": len(self.pool),
            "digest": content_hash({"psi": self.pool.psi.float().cpu()}),
        }

    def state_dict(self) -> dict[str, Any]:
        """The learner's whole state: tensors by name, plus JSON-able ``config``, ``pool``, ``state``.

        Tensors (CPU): ``answered.psi [n, d]``, ``answered.answers [n]``, ``asked [K]`` (bool),
        ``pending.{ids, indices} [p]``, ``pending.psi [p, d]``, ``pending.inputs [p, 2, z]``,
        ``rng.{sampler, selector, scoring, synth}`` (generator states, uint8),
        ``chain.{samples, psi, answers}`` (the sampler's warm start, when drawn),
        ``posterior.samples [M, d]`` (the current draw, when drawn), ``w_true [d]`` and
        ``holdout [H, d]`` (when given). :meth:`save` writes it as one safetensors file.

        Raises:
            UnsupportedError: see :meth:`config`.
        """
        psi, answers = self.data()
        d = self.pool.dim
        z = self.pool.inputs.shape[-1] if self.pool.inputs is not None else 0
        pending = list(self._pending.items())
        tensors: dict[str, Tensor] = {
            "answered.psi": psi,
            "answered.answers": answers,
            "asked": self._asked_indices,
            "pending.ids": torch.tensor([q for q, _ in pending], dtype=torch.long),
            "pending.indices": torch.tensor([v[0] for _, v in pending], dtype=torch.long),
            "pending.psi": torch.stack([v[1] for _, v in pending]) if pending else torch.zeros(0, d),
            "pending.inputs": torch.stack([v[2] for _, v in pending]) if pending else torch.zeros(0, 2, z),
        }
        for stream in _STREAMS:
            tensors[f"rng.{stream}"] = getattr(self, f"_{stream}_gen").get_state()
        if self.chain_state is not None:
            tensors.update({f"chain.{k}": v for k, v in self.chain_state.to_tensors().items()})
        drawn = self._samples is not None and self._samples_n >= 0
        if drawn:
            tensors["posterior.samples"] = self._samples.samples
            if self._samples.beta is not None:
                tensors["posterior.beta"] = self._samples.beta
        if self.w_true is not None:
            tensors["w_true"] = self.w_true
        if self.holdout is not None:
            tensors["holdout"] = self.holdout
        state = {
            "next_id": self._next_id,
            "samples_n": self._samples_n if drawn else -1,
            "diagnostics": {k: float(v) for k, v in self._samples.diagnostics.items()} if drawn else {},
            "sample_seconds": self._sample_seconds,
            "last_batch": self._last_batch,
        }
        out: dict[str, Any] = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
        out.update(config=self.config(), pool=self.pool_identity(), state=state)
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take the state :meth:`state_dict` returned (for a learner of the same config and pool).

        Raises:
            PoolError: the state belongs to a pool of another task spec, size or content.
            ValidationError: the state is of a learner configured otherwise, or malformed.
        """
        from .errors import PoolError

        saved, mine = state["pool"], self.pool_identity()
        if _spec_identity(saved["spec"]) != _spec_identity(mine["spec"]) or saved["size"] != mine["size"]:
            raise PoolError(
                f"the saved learner was built for a pool of {_describe_pool(saved)}, "
                f"not for this pool of {_describe_pool(mine)}"
            )
        if saved["digest"] != mine["digest"]:
            raise PoolError(
                f"the saved learner was built for another pool of {_describe_pool(saved)} "
                f"(psi digest {saved['digest'][:12]}, this pool's {mine['digest'][:12]})"
            )
        ignore = ("workers",)
        theirs = {k: v for k, v in _upgraded(state["config"]).items() if k not in ignore}
        ours = {k: v for k, v in self.config().items() if k not in ignore}
        if json.dumps(theirs, sort_keys=True) != json.dumps(ours, sort_keys=True):
            keys = theirs.keys() | ours.keys()
            diff = sorted(k for k in keys if _json(theirs.get(k)) != _json(ours.get(k)))
            raise ValidationError(
                f"the saved learner is configured otherwise (differs in: {', '.join(diff)}); "
                "rebuild it with ActiveLearner.load"
            )
        dev, meta = self.device, state["state"]
        psi, answers = state["answered.psi"], state["answered.answers"]
        check_answers(answers, psi.shape[0], allow_ties=self.noise.supports_ties)
        if self.selector is not None:  # pool queries: each answered psi is a row the learner asked
            _check_pool_rows(psi, self.pool.psi[state["asked"].to(self.pool.psi.device, torch.bool)])
        self._psi = [row.to(dev, torch.float32) for row in psi]
        self._answers = [int(a) for a in answers.tolist()]
        self._asked_indices = state["asked"].to(dev, torch.bool).clone()
        self._pending = {
            int(q): (int(i), p.to(dev), x.to(dev))
            for q, i, p, x in zip(
                state["pending.ids"].tolist(),
                state["pending.indices"].tolist(),
                state["pending.psi"],
                state["pending.inputs"],
            )
        }
        self._next_id = int(meta["next_id"])
        for stream in _STREAMS:
            getattr(self, f"_{stream}_gen").set_state(state[f"rng.{stream}"].to(torch.uint8))
        chain = {k: state[f"chain.{k}"] for k in ChainState.KEYS if f"chain.{k}" in state}
        self.chain_state = (
            ChainState.from_tensors({k: v.to(dev) for k, v in chain.items()}) if chain else None
        )
        if "posterior.samples" in state and meta["samples_n"] >= 0:
            beta = state.get("posterior.beta")
            self._samples = Samples(
                state["posterior.samples"].to(dev),
                dict(meta["diagnostics"]),
                self.chain_state,
                None if beta is None else beta.to(dev),
            )
            self._samples_n = int(meta["samples_n"])
        else:
            self._samples, self._samples_n = None, -1
        self._sample_seconds = float(meta["sample_seconds"])
        self._last_batch = meta["last_batch"]

    def save(
        self,
        path: str | os.PathLike,
        *,
        user: User | None = None,
        records: Sequence[BatchRecord] = (),
        extra: dict[str, Any] | None = None,
    ) -> None:
        """Write the learner's state to ``path`` atomically: one safetensors file, no pickle.

        The tensors of :meth:`state_dict` (and the user's, prefixed ``user.``) are the file's
        tensors; its JSON (config, pool identity, counters, ``records``, ``extra``) is the
        metadata entry ``"torchpref"``. A crash mid-write leaves the previous file intact.

        Args:
            path: the file to write (its folder is created).
            user: a user whose state to save with it (a :class:`~torchpref.users.SimulatedUser`),
                so that a resumed simulated run is exact.
            records: the records of the batches so far, to hand back on loading.
            extra: more JSON for the caller (the CLI keeps its flags here).

        Raises:
            UnsupportedError: a part that cannot be named (see :meth:`config`), or a user
                without a ``state_dict``.

        >>> import tempfile, torch
        >>> from torchpref import QueryPool, SimulatedUser, envs
        >>> pool = QueryPool.sample(envs.make("lds", dim=2), 50, seed=0)
        >>> learner = ActiveLearner(pool, batch_size=2, num_samples=50)
        >>> records = learner.run(SimulatedUser(torch.tensor([1.0, 0.0]), seed=0), 4)
        >>> path = tempfile.mkdtemp() + "/learner.safetensors"
        >>> learner.save(path)
        >>> ActiveLearner.load(path, pool).num_answered
        4
        """
        state = self.state_dict()
        tensors = {k: v for k, v in state.items() if isinstance(v, Tensor)}
        meta = {k: v for k, v in state.items() if not isinstance(v, Tensor)}
        write_learner_file(path, tensors, meta, SAVE_FORMAT, user=user, records=records, extra=extra)

    @classmethod
    def load(cls, path: str | os.PathLike, pool: QueryPool, **overrides: Any) -> ActiveLearner:
        """The learner saved in ``path`` by :meth:`save`, over ``pool``.

        Args:
            path: a file written by :meth:`save`.
            pool: the pool it was saved with (the same task spec and content).
            **overrides: ``callbacks``, ``device``, ``workers`` or ``task`` for the rebuilt learner.

        Raises:
            PoolError: a pool of another spec, size or content.
            ValidationError: not a torchpref learner file.
        """
        return load_checkpoint(path, pool, **overrides).learner


SAVE_FORMAT = "torchpref.learner/1"
# (median / reference_beta(pool), sd of log beta), settled on a grid: docs/results/person_model.md
DEFAULT_BETA_PRIOR = (3.0, 1.5)
BETA_SCORING = ("median", "joint")


def check_beta_prior(prior: Sequence[float]) -> tuple[float, float]:
    """``(median, sigma)`` of an inferred beta's prior, both positive numbers.

    >>> check_beta_prior([3, 1.5])
    (3.0, 1.5)
    """
    if isinstance(prior, (str, bytes, Tensor)) or not isinstance(prior, Sequence) or len(prior) != 2:
        raise ValidationError(f"beta_prior must be a pair (median, sigma), got {prior!r}")
    check_positive(prior[0], "the beta prior's median")
    check_positive(prior[1], "the beta prior's sigma")
    return float(prior[0]), float(prior[1])


def _resolve_prior(prior: str | None, beta: float | None, likelihood: object, sampler: object) -> str | None:
    """The prior a learner asks its sampler for: ``"scaled"`` where beta is left to infer.

    ``None`` keeps a sampler object's own prior (or, with a fixed beta, the sampler's default).
    The paper's likelihood does not sum to 1 over the answers, so it cannot carry an inferred
    beta: with it an unset beta is the paper's fixed 1.
    """
    if prior is not None:
        check_prior(prior)
        if prior == "scaled" and beta is not None:
            raise UnsupportedError(
                f'prior "scaled" infers beta, so it takes no fixed beta (got beta={beta}); leave beta out'
            )
        return prior
    if beta is not None or isinstance(likelihood, NoiseModel) or isinstance(sampler, Sampler):
        return None
    return None if likelihood == "paper" else "scaled"


_STREAMS = ("sampler", "selector", "scoring", "synth")


# ``inspect.signature(ActiveLearner)`` (help, the CLI's defaults) shows ``__init__``'s
# parameters, not the dispatching ``__new__``'s ``*args, **kwargs``.
_init = inspect.signature(ActiveLearner.__init__)
ActiveLearner.__signature__ = _init.replace(parameters=list(_init.parameters.values())[1:])


def _upgraded(config: dict[str, Any]) -> dict[str, Any]:
    """A saved config in today's terms (files from before ``beta_scoring`` scored each sample at its beta)."""
    if "beta_prior" in config and "beta_scoring" not in config:
        return {**config, "beta_scoring": "joint"}
    return config


def _json(value: object) -> str:
    return json.dumps(value, sort_keys=True)  # 1 and 1.0 differ here, as in the saved file


def _check_pool_rows(psi: Tensor, asked: Tensor) -> None:
    """Refuse a saved ``answered.psi [n, d]`` with a row that is none of the ``asked [k, d]`` pool rows."""
    if psi.shape[0] == 0:
        return
    asked = asked.detach().cpu().float()
    if asked.shape[0] and psi.shape[-1] == asked.shape[-1]:
        found = (psi.detach().cpu().float()[:, None, :] == asked[None]).all(-1).any(-1)
    else:
        found = torch.zeros(psi.shape[0], dtype=torch.bool)
    if not bool(found.all()):
        row = int((~found).nonzero()[0])
        raise ValidationError(
            f"the saved learner's answered.psi row {row} is not a row of the pool it asked "
            "(a damaged file, or a learner of another pool)"
        )


def _describe_pool(identity: dict[str, Any]) -> str:
    return f"{_describe_spec(identity['spec'])}, K={identity['size']}"


def _check_json(value: object, what: str) -> None:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise UnsupportedError(f"cannot save the learner: {what} are not plain JSON values ({err})") from err


@dataclass(frozen=True)
class Checkpoint:
    """What a file written by :meth:`ActiveLearner.save` holds, rebuilt.

    Attributes:
        learner: the learner, in the state it was saved in.
        user: the saved :class:`~torchpref.users.SimulatedUser` (its generator included), or None.
        records: the saved :class:`BatchRecord` list.
        extra: the caller's JSON given to ``save``.
    """

    learner: ActiveLearner
    user: Any
    records: list[BatchRecord]
    extra: dict[str, Any]


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """The JSON and the tensors of a file written by :meth:`ActiveLearner.save`.

    Raises:
        FileNotFoundError: no file there. ValidationError: not a torchpref learner file.
    """
    return read_learner_file(path, SAVE_FORMAT, "torchpref learner")


def load_checkpoint(path: str | os.PathLike, pool: QueryPool, **overrides: Any) -> Checkpoint:
    """The learner, user, records and extra JSON saved in ``path`` by :meth:`ActiveLearner.save`.

    The learner is rebuilt from the saved configuration over ``pool`` (refused unless it is the
    pool it was saved with), then takes the saved state.

    Args:
        path: a file written by :meth:`ActiveLearner.save`.
        pool: the pool it was saved with.
        **overrides: ``callbacks``, ``device``, ``workers`` or ``task`` for the rebuilt learner.
    """
    from .errors import PoolError

    meta, tensors = read_checkpoint(path)
    unknown = sorted(set(overrides) - {"callbacks", "device", "workers", "task"})
    if unknown:
        raise UnknownNameError(
            f"unknown override(s) {', '.join(unknown)}; valid: callbacks, device, task, workers"
        )
    cfg = _upgraded(meta["config"])
    saved = meta["pool"]
    if _spec_identity(saved["spec"]) != _spec_identity(pool.spec) or saved["size"] != len(pool):
        raise PoolError(
            f"{os.fspath(path)} was saved with a pool of {_describe_pool(saved)}, not "
            f"{_describe_pool({'spec': pool.spec, 'size': len(pool)})}"
        )
    device = torch.device(overrides.get("device", "cpu"))
    beta = 1.0 if cfg["beta"] is None else cfg["beta"]  # inferred: the saved sampler's prior carries it
    noise = make_noise_model(cfg["likelihood"], beta, **cfg.get("likelihood_options", {}))
    options = dict(cfg["sampler"]["options"])
    if "dtype" in options:
        options["dtype"] = getattr(torch, options["dtype"])
    sampler = make_sampler(cfg["sampler"]["name"], pool.dim, likelihood=noise, device=device, **options)
    sel = cfg["selector"]
    selector = (
        NONBATCH
        if sel["name"] == NONBATCH
        else Selector(sel["name"], prefilter=sel["prefilter"], **sel["options"])
    )
    learner = ActiveLearner(
        pool,
        selector=selector,
        objective=cfg["objective"],
        likelihood=noise,
        beta=cfg["beta"],
        beta_prior=cfg.get("beta_prior"),
        beta_scoring=cfg.get("beta_scoring", "median"),
        batch_size=cfg["batch_size"],
        num_samples=cfg["num_samples"],
        sampler=sampler,
        scoring=cfg["scoring"],
        allow_repeats=cfg["allow_repeats"],
        w_true=tensors.get("w_true"),
        holdout=tensors.get("holdout"),
        callbacks=overrides.get("callbacks", ()),
        seed=cfg["seed"],
        device=device,
        task=overrides.get("task"),
        workers=overrides.get("workers", cfg["workers"]),
    )
    state: dict[str, Any] = {k: v for k, v in tensors.items() if not k.startswith("user.")}
    state.update(config=cfg, pool=saved, state=meta["state"])
    try:
        learner.load_state_dict(state)
    except (KeyError, TypeError, AttributeError, IndexError, RuntimeError) as err:
        what = f"no entry {err}" if isinstance(err, KeyError) else str(err)
        raise ValidationError(f"{os.fspath(path)} is malformed: {what}") from err
    records = [BatchRecord.from_json(r) for r in meta.get("records", [])]
    return Checkpoint(learner, saved_user(meta, tensors), records, dict(meta.get("extra") or {}))
