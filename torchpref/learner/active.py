"""The active learner over the task's features: sample the posterior, score the pool, select, ask, update.

Its parts have rooms of their own: the rules of its options (:mod:`torchpref.spec`), their
defaults and resolution (:mod:`.options`), asking on its own and the non-batch synthesis
(:mod:`.asking`), the queries handed out and answered (:mod:`.ledger`), the loop
(:mod:`.loop`), many learners at once (:mod:`.batched`) and saving (:mod:`.active_state`).
"""

from __future__ import annotations

import inspect
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .. import selectors
from ..callbacks import Callback, check_callbacks
from ..checks import as_float32, as_unit, check_batch, check_integer, check_matrix
from ..errors import UnknownNameError, UnsupportedError, ValidationError
from ..features.spec import Learned, learned_spec
from ..likelihood import NoiseModel, reference_beta
from ..objectives import Objective, objective_factory, objective_name
from ..parallel import check_workers, single_threaded
from ..pool import QueryPool
from ..posterior import ChainState, Sampler
from ..posterior.samples import Samples, beta_summary
from ..selectors import Selector
from ..spec import check_batch_size, check_features, check_person_model, check_synthesis
from .active_state import Checkpoint, Saving, load_checkpoint_of
from .asking import Asking
from .ledger import Ledger
from .loop import run_batches
from .options import (
    BETA_SCORING,
    DEFAULT_BETA_PRIOR,
    NONBATCH,
    SCORING,
    Streams,
    check_beta_prior,
    default_batch_size,
    default_objective,
    resolve_noise,
    resolve_prior,
    resolve_sampler,
    resolve_selector,
)
from .records import Batch, BatchRecord

if TYPE_CHECKING:
    from ..envs import Task
    from ..users import User


class ActiveLearner(Saving, Asking):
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
        synthesis: how ``"nonbatch"`` searches (``synthesize_query``'s ``gradient``): ``"auto"``,
            ``"autograd"``, ``"surrogate"`` or ``"finite_difference"`` (the paper's).
        features: ``"task"`` (the pool's features, the default) or learned ones:
            ``"learned"`` or a :class:`~torchpref.features.Learned` with their options, which
            makes the learner a :class:`~torchpref.features.NeuralActiveLearner` (the other
            options by keyword; ``holdout`` a :class:`~torchpref.features.HeldOut`; exact
            scoring only).
        sampler_options: the sampler class's own keyword options for a sampler given by name
            or class (``{"warmup": 100, "thin": 10}`` for ``"adaptive_metropolis"``); not those
            the learner sets itself (``prior``, ``beta``, ``device``, ...). None: its defaults.
        selector_options: the selector's own keyword options for a selector given by name
            (``{"bandwidth": 1.0}`` for ``"dpp"``; a :class:`~torchpref.selectors.Selector`
            carries its own). None: its defaults.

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
        from .neural import NeuralActiveLearner

        if len(args) > 1:
            raise ValidationError("with learned features give the options by keyword (after the pool)")
        named = {k: v for k, v in kwargs.items() if k in ("selector", "prior") and isinstance(v, str)}
        check_features(
            "learned", named.get("selector"), kwargs.pop("scoring", "exact"), prior=named.get("prior"),
            beta_prior=kwargs.pop("beta_prior", None), beta_scoring=kwargs.pop("beta_scoring", "median"),
        )  # fmt: skip
        check_synthesis(named.get("selector") or "", kwargs.pop("synthesis", "auto"))
        if isinstance(kwargs.get("holdout"), Tensor):
            raise UnsupportedError(
                "learned features measure held-out accuracy on held-out trajectories: give "
                "holdout=torchpref.features.HeldOut.sample(task, size, seed), not a psi tensor"
            )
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
        synthesis: str = "auto",
        sampler_options: Mapping[str, Any] | None = None,
        selector_options: Mapping[str, Any] | None = None,
    ):
        self.device = torch.device(device)
        self.pool = pool.to(self.device)
        if scoring not in SCORING:
            raise UnknownNameError(f"unknown scoring '{scoring}'; known: {', '.join(SCORING)}")
        batch_size = default_batch_size(selector) if batch_size is None else batch_size
        check_batch(len(self.pool), batch_size)
        check_integer(num_samples, "num_samples")
        self.selector = resolve_selector(selector, prefilter, selector_options)
        if objective is None:
            given = sampler.noise if likelihood is None and isinstance(sampler, Sampler) else likelihood
            objective = default_objective(given)
        self.objective_factory, objective_class = objective_factory(objective)
        self.objective_name = objective_name(objective_class, objective)
        prior = resolve_prior(prior, beta, likelihood, sampler)
        if prior == "scaled" and likelihood is None:
            likelihood = "softmax"  # inferring beta needs answers' probabilities that sum to 1
        self.beta_prior = check_beta_prior(DEFAULT_BETA_PRIOR if beta_prior is None else beta_prior)
        if beta_scoring not in BETA_SCORING:
            raise UnknownNameError(f"unknown beta_scoring {beta_scoring!r}; known: {', '.join(BETA_SCORING)}")
        self.beta_scoring = beta_scoring
        noise_beta = 1.0 if beta is None else beta  # inferred: the chains carry the scale
        self.noise = resolve_noise(likelihood, noise_beta, delta, sampler, objective, objective_class)
        self.likelihood = self.noise.name
        scale = {}
        if prior == "scaled" and not isinstance(sampler, Sampler):
            median, sigma = self.beta_prior
            scale = {"beta_median": median * reference_beta(self.pool.psi), "beta_sigma": sigma}
        self.sampler = resolve_sampler(
            sampler, prior, self.pool.dim, self.noise, self.device, scale, sampler_options
        )
        # the sampler's own options as given (its file writes a number given for initial_cov)
        self.sampler_options = None if sampler_options is None else dict(sampler_options)
        self.beta = None if self.sampler.infers_beta else self.noise.beta
        if beta_prior is not None:
            named = prior if prior is not None and prior == self.sampler.prior else None
            check_person_model(beta, beta_prior, named, self.likelihood, inferred=self.beta is None)
        check_synthesis(self.selector_name, synthesis)
        self.synthesis = synthesis
        if self.selector is None:  # non-batch
            check_batch_size(NONBATCH, batch_size)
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
        self.streams = Streams.for_seed(seed)
        # The sampler's warm start: the last draw's Samples.state, passed as init= to the next
        # draw. Plain tensors (ChainState.to_tensors) that save with the rest of the learner.
        self.chain_state: ChainState | None = None
        self.ledger = Ledger(len(self.pool), self.pool.dim, self.device)
        self._samples = None  # posterior Samples for the answers so far
        self._samples_n = -1
        self._sample_seconds = 0.0
        self._last_batch: dict[str, Any] | None = None

    # ---- components ------------------------------------------------------------------------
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
        return self.objective_factory(
            samples, likelihood=self.likelihood, beta=beta, workers=self.workers, **self.noise.options()
        )

    # ---- state -----------------------------------------------------------------------------
    @property
    def num_answered(self) -> int:
        """``n``, the queries answered so far."""
        return self.ledger.num_answered

    @property
    def num_pending(self) -> int:
        """Queries handed out by ``ask`` and not yet answered."""
        return self.ledger.num_pending

    @property
    def pending_ids(self) -> list[int]:
        """The ids of the queries handed out by ``ask`` and not yet answered, in order."""
        return self.ledger.pending_ids

    def data(self) -> tuple[Tensor, Tensor]:
        """Answered queries: ``psi [n, d]`` (float32) and ``answers [n]`` (int64)."""
        return self.ledger.data()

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
                psi, answers, self.num_samples, generator=self.streams.sampler, init=self.chain_state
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

    # ---- choosing (the hooks of the batched asking, :mod:`.batched`) ------------------------
    def note_batch(self, batch: Batch, seconds: float, extra: dict[str, Any] | None = None) -> None:
        """Record the batch just handed out (for :meth:`record`): its indices, values, time, ``extra``."""
        self._last_batch = {
            "select_seconds": seconds if batch.values.isfinite().any() else 0.0,
            "indices": batch.indices.tolist(),
            "objective": batch.values.tolist(),
            **(extra or {}),
        }

    def excluded_for(self, b: int) -> Tensor:
        """``[K]`` bool: the pool queries a batch of ``b`` may not take (asked, or pending).

        Raises:
            ValidationError: fewer than ``b`` queries are left.
        """
        excluded = self.ledger.excluded(self.allow_repeats)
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
            idx = selectors.select("random", self.pool.psi, values, b, generator=self.streams.selector)
            chosen = torch.full((b,), math.nan, device=self.device)
        else:
            idx = self.selector(self.pool.psi, values, b, generator=self.streams.selector)
            chosen = values[idx]
        # a pool of features alone has no inputs: its queries carry `[b, 2, 0]`
        pool_inputs = self.pool.inputs
        inputs = pool_inputs[idx] if pool_inputs is not None else self.pool.psi.new_zeros(len(idx), 2, 0)
        return self._hand_out(idx, self.pool.psi[idx], inputs, chosen)

    def _hand_out(self, idx: Tensor, psi: Tensor, inputs: Tensor, values: Tensor) -> Batch:
        return Batch(self.ledger.hand_out(idx, psi, inputs), idx, inputs, psi, values)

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
        self.ledger.take(ids, answers, self.noise)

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
        return run_batches(self, user, num_queries)


# ``inspect.signature(ActiveLearner)`` (help, the CLI's defaults) shows ``__init__``'s
# parameters, not the dispatching ``__new__``'s ``*args, **kwargs``.
_init = inspect.signature(ActiveLearner.__init__)
ActiveLearner.__signature__ = _init.replace(parameters=list(_init.parameters.values())[1:])


def load_checkpoint(path: str | os.PathLike, pool: QueryPool, **overrides: Any) -> Checkpoint:
    """The learner, user, records and extra JSON saved in ``path`` by :meth:`ActiveLearner.save`.

    The learner is rebuilt from the saved configuration over ``pool`` (refused unless it is the
    pool it was saved with), then takes the saved state.

    Args:
        path: a file written by :meth:`ActiveLearner.save`.
        pool: the pool it was saved with.
        **overrides: ``callbacks``, ``device``, ``workers`` or ``task`` for the rebuilt learner.
    """
    return load_checkpoint_of(ActiveLearner, path, pool, **overrides)
