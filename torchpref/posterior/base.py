"""The sampler interface: posterior weight samples on the unit sphere.

Model: answers ``I_i`` in {+1, -1} to queries ``psi_i`` with likelihood ``prod_i P(I_i | w)``
from a :class:`~torchpref.likelihood.NoiseModel`, and one of two priors (``prior=``):

- ``"ball"`` (the paper's): ``w`` uniform on the unit ball ``|w| <= 1`` (log prior 0 inside,
  ``-inf`` outside), i.e. ``log p(w | data) = sum_i log_lik(I_i * w . psi_i) + const``. Chains
  run inside the ball and the samples are normalised afterwards, as the paper's code does; a
  small ``|w|`` acts as a lower rationality, so the posterior over directions depends on it.
- ``"sphere"``: ``w`` uniform on the unit sphere. The chains run on ``z`` in ``R^d`` with a
  standard normal prior and the likelihood of ``w = z / |z|``, i.e.
  ``log p(z | data) = sum_i log_lik(I_i * (z / |z|) . psi_i) - |z|^2 / 2 + const``; since
  ``z / |z|`` of a standard normal ``z`` is uniform on the sphere, the directions are exactly
  the posterior under the uniform prior on the sphere (the model in which a unit-length
  ``w_true`` generates the answers), and the same random-walk and NUTS samplers apply
  unchanged.

- ``"scaled"``: the person's rationality ``beta`` is inferred with ``w``. The answers depend
  on ``v = beta * w`` only, so the chains run on ``(z, lambda)`` in ``R^(d + 1)`` with
  ``w = z / |z|``, ``beta = exp(lambda)``, ``z ~ N(0, I)`` (so ``w`` is uniform on the
  sphere) and ``lambda ~ Normal(log beta_median, beta_sigma^2)``; the likelihood sees
  ``v``, so the noise model's own ``beta`` must be 1. A random walk in ``log beta`` mixes
  over orders of magnitude of rationality, where one in ``v`` would crawl along a cone.

The returned samples are unit length (only the direction of ``w`` matters for the answers'
order); under ``"scaled"`` :attr:`Samples.beta` holds each sample's rationality, and
:attr:`Samples.scaled` the ``v = beta w`` an objective scores with ``beta = 1``.

Tie answers (``I_i = 0``, "about the same"), where the noise model supports them (``"weak"``),
contribute ``log_lik_tie(w . psi_i)`` instead: the samplers split the data once per call into
the signed strict rows ``I_i psi_i`` and the tie rows ``psi_i`` (:meth:`Sampler.split_data`), and
every step evaluates both as matrix products over all chains, with no loop over the answers.

A sampler keeps no state between calls: each call returns the chain's state
(:class:`ChainState`) with the samples, and the next call takes it back as ``init=`` to
warm-start (as Pyro's kernels take ``initial_params``), so the same sampler, seed, data and
``init`` always give the same samples, and a saved state rebuilds a posterior.
"""

from __future__ import annotations

import inspect
import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor

from ..checks import check_integer, check_matrix, check_positive
from ..errors import TorchprefError, TorchprefTypeError, UnknownNameError, UnsupportedError, ValidationError
from ..likelihood import NoiseModel, make_noise_model
from ..registry import Registry

# what a sampler returns lives in .samples; these names stay importable from here
from .samples import ChainState, Samples, beta_summary, normalise, stack_samples  # noqa: F401

SAMPLERS: Registry[type[Sampler]] = Registry("sampler")
PRIORS = ("ball", "scaled", "sphere")


def check_prior(prior: object) -> str:
    """``prior`` if it is one of :data:`PRIORS` (``"ball"``, ``"sphere"``, ``"scaled"``).

    Raises:
        UnknownNameError: any other value.

    >>> check_prior("sphere")
    'sphere'
    """
    if not isinstance(prior, str) or prior not in PRIORS:
        raise UnknownNameError(f"unknown prior {prior!r}; known: {', '.join(PRIORS)}")
    return prior


class Sampler(ABC):
    """Draws ``M`` posterior weight samples given the answered queries.

    Args:
        dim: feature dimension ``d``.
        likelihood: a noise-model name (``"paper"``, ``"softmax"``, ``"weak"``) or a
            :class:`~torchpref.likelihood.NoiseModel` (whose own ``beta`` is then used; a
            ``WeakPreference`` object to set ``delta``).
        beta: rationality of the named noise model.
        device: where the chains run and the samples live.
        dtype: floating dtype of the chain math and of the returned samples.
        num_threads: torch intra-op CPU threads while sampling (the caller's setting is
            restored afterwards); ``None`` keeps the caller's setting. The chains' tensors are
            tiny, so one thread is fastest, and it avoids OpenMP stalls when another process
            holds a core (timings in ``docs/results.md``).
        prior: ``"ball"`` (uniform on the unit ball, the paper's), ``"sphere"`` (uniform on
            the unit sphere, sampled through ``z ~ N(0, I)``, ``w = z / |z|``) or ``"scaled"``
            (the sphere's direction with the rationality inferred: ``v = beta w``); see the
            module docstring.
        beta_median: under ``"scaled"``, the prior median of ``beta`` (``> 0``).
        beta_sigma: under ``"scaled"``, the prior standard deviation of ``log beta`` (``> 0``).
        beta_metric: under ``"scaled"``, optional ``[d, d]`` symmetric positive-definite
            matrix ``A`` (nested sequences or a tensor; trace ``d`` keeps ``beta_median`` the
            median's typical value over directions), e.g. the pool's
            second moment of ``psi`` rescaled: the prior median of ``beta`` at direction
            ``u`` is then ``beta_median / sqrt(u' A u)``, so that the prior expects the same
            agreement with the oracle whichever features the direction weighs (see
            :meth:`log_beta_median`). ``None``: the same median on every direction.

    Raises:
        UnknownNameError: a ``prior`` other than ``"ball"``, ``"sphere"`` or ``"scaled"``.
        UnsupportedError: ``"scaled"`` with a noise model whose ``beta`` is not 1 (the chains
            infer it), or with the paper's likelihood (not a distribution over the answers).
    """

    name: str = ""

    def __init__(
        self,
        dim: int,
        likelihood: str | NoiseModel = "paper",
        beta: float = 1.0,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        num_threads: int | None = 1,
        *,
        prior: str = "ball",
        beta_median: float = 1.0,
        beta_sigma: float = 1.5,
        beta_metric: Sequence[Sequence[float]] | Tensor | None = None,
    ):
        check_integer(dim, "sampler dim")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TorchprefTypeError(f"sampler dtype must be a floating torch.dtype, got {dtype!r}")
        if num_threads is not None:
            check_integer(num_threads, "num_threads")
        self.dim = dim
        self.prior = check_prior(prior)
        self.num_threads = num_threads
        self.noise = likelihood if isinstance(likelihood, NoiseModel) else make_noise_model(likelihood, beta)
        check_positive(beta_median, "beta_median")
        check_positive(beta_sigma, "beta_sigma")
        self.beta_median, self.beta_sigma = float(beta_median), float(beta_sigma)
        self.beta_metric, self._metric = _check_metric(beta_metric, dim)
        if self.prior == "scaled" and self.noise.name == "paper":
            raise UnsupportedError(
                'prior "scaled" cannot infer the rationality under the paper\'s likelihood: its answer '
                "probabilities do not sum to 1, so the smallest beta always fits best; use likelihood "
                '"softmax" (or "weak"), or fix beta with prior "ball" or "sphere"'
            )
        if self.prior == "scaled" and self.noise.beta != 1.0:
            raise UnsupportedError(
                f'prior "scaled" infers the rationality, so the noise model\'s beta must be 1, got '
                f'{self.noise.beta}; fix beta with prior "ball" or "sphere" instead'
            )
        self.device = torch.device(device)
        self.dtype = dtype
        self.noise.to(self.device)

    def sample(
        self,
        psi: Tensor,
        answers: Tensor,
        num_samples: int,
        generator: torch.Generator | None = None,
        *,
        init: ChainState | None = None,
    ) -> Samples:
        """Draw ``num_samples`` unit-length weight samples from the posterior.

        Args:
            psi: ``[n, d]`` float feature differences of the answered queries (``n`` may be 0,
                giving the prior: directions uniform on the sphere).
            answers: ``[n]`` answers in {+1, -1} (any numeric dtype).
            num_samples: ``M >= 1``.
            generator: a torch.Generator (CPU) for every random draw; ``None`` uses a fresh,
                nondeterministically seeded one. The global RNG is never touched.
            init: a previous call's ``Samples.state`` to warm-start from, or ``None`` for a
                cold start from the prior. A state whose data (``psi``, ``answers``) are not the
                first rows of this call's data is not used (a cold start); how a sampler uses a
                state, and its ``warm_start`` option, are in its class docstring. The same
                sampler, seed, data and ``init`` give identical samples.

        Returns:
            :class:`Samples` with ``samples`` ``[M, d]`` in the sampler's dtype, on its device,
            and ``state`` for the next call's ``init``.

        Raises:
            TypeError: ``init`` that is not a :class:`ChainState`.
            ValueError: ``init`` with the wrong shapes, non-finite values, or samples outside
                the unit ball (``"ball"`` prior) or of length 0 (``"sphere"``).

        >>> sampler = make_sampler("adaptive_metropolis", 2)
        >>> psi, answers = torch.tensor([[1.0, 0.0]]), torch.tensor([1])
        >>> first = sampler.sample(psi, answers, 100, torch.Generator().manual_seed(0))
        >>> psi2, answers2 = torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([1, -1])
        >>> a = sampler.sample(psi2, answers2, 100, torch.Generator().manual_seed(1), init=first.state)
        >>> b = sampler.sample(psi2, answers2, 100, torch.Generator().manual_seed(1), init=first.state)
        >>> torch.equal(a.samples, b.samples), a.diagnostics["warm_started"]
        (True, 1.0)
        """
        check_integer(num_samples, "num_samples")
        psi, answers, generator, init = self._prepare(psi, answers, generator, init)
        with self._threads():
            return self._sample(psi, answers, num_samples, generator, init)

    def sample_many(
        self,
        data: Sequence[tuple[Tensor, Tensor]],
        num_samples: int,
        generators: Sequence[torch.Generator],
        inits: Sequence[ChainState | None] | None = None,
    ) -> list[Samples]:
        """Draw ``num_samples`` posterior samples for each of ``P`` participants.

        Participant ``p`` gets exactly what ``sample(psi_p, answers_p, num_samples,
        generator=generators[p], init=inits[p])`` gives (see each sampler for how exactly:
        :class:`~torchpref.posterior.AdaptiveMetropolis` runs all participants as one batch,
        bitwise equal on the CPU with one thread). This default calls the sampler's single
        draw once per participant, in order (what :class:`~torchpref.posterior.NUTS` and
        :class:`~torchpref.posterior.AdaptiveMetropolisChain` use). Every input is checked
        before any sampling starts.

        Args:
            data: ``P`` pairs ``(psi [n_p, d], answers [n_p])`` of answered queries, as for
                :meth:`sample`; ``n_p`` may differ between participants and may be 0 (ties
                ``0`` where the noise model accepts them).
            num_samples: ``M >= 1``, shared by all participants.
            generators: ``P`` distinct torch.Generators (CPU), participant ``p``'s random
                numbers come from ``generators[p]`` only (``None`` entries: fresh,
                nondeterministically seeded ones).
            inits: ``None`` (cold starts) or ``P`` entries, each a previous ``Samples.state``
                of that participant or ``None``.

        Returns:
            ``P`` :class:`Samples` in the order of ``data``, each ``[M, d]`` with its own
            ``state``; :func:`stack_samples` turns them into one ``[P, M, d]`` tensor.

        Raises:
            TypeError: ``data``, ``generators`` or ``inits`` that are not sequences, or an
                entry of the wrong type.
            ValueError: sequences of different lengths, a generator shared by two
                participants, or a participant's input that :meth:`sample` rejects (the
                message names the participant).

        >>> sampler = make_sampler("adaptive_metropolis", 2)
        >>> data = [(torch.tensor([[1.0, 0.0]]), torch.tensor([1])), (torch.zeros(0, 2), torch.zeros(0))]
        >>> gens = [torch.Generator().manual_seed(p) for p in range(2)]
        >>> stack_samples(sampler.sample_many(data, 100, gens)).shape
        torch.Size([2, 100, 2])
        """
        check_integer(num_samples, "num_samples")
        data = _as_sequence(data, "data", "(psi, answers) pairs")
        generators = _as_sequence(generators, "generators", "torch.Generators")
        if inits is None:
            inits = [None] * len(data)
        inits = _as_sequence(inits, "inits", "ChainStates or None")
        if not len(data) == len(generators) == len(inits):
            raise ValidationError(
                f"sample_many needs one generator and one init per participant: got {len(data)} data "
                f"pairs, {len(generators)} generators and {len(inits)} inits"
            )
        owner: dict[int, int] = {}
        for p, generator in enumerate(generators):
            if generator is not None and owner.setdefault(id(generator), p) != p:
                raise ValidationError(
                    f"participants {owner[id(generator)]} and {p} share one generator; give each "
                    "participant its own (e.g. torch.Generator().manual_seed(seed + p))"
                )
        prepared = []
        for p, (pair, generator, init) in enumerate(zip(data, generators, inits, strict=True)):
            try:
                if not isinstance(pair, (tuple, list)) or len(pair) != 2:
                    raise TorchprefTypeError(
                        f"data entries must be (psi, answers) pairs, got {type(pair).__name__}"
                    )
                prepared.append(self._prepare(pair[0], pair[1], generator, init))
            except TorchprefError as err:
                raise type(err)(f"participant {p}: {err}") from err
        if not prepared:
            return []
        psis, answers, gens, states = (list(column) for column in zip(*prepared, strict=True))
        with self._threads():
            return self._sample_many(list(zip(psis, answers, strict=True)), num_samples, gens, states)

    def _sample_many(
        self,
        data: list[tuple[Tensor, Tensor]],
        num_samples: int,
        generators: list[torch.Generator],
        inits: list[ChainState | None],
    ) -> list[Samples]:
        """Draw for ``P >= 1`` participants, the arguments checked as for :meth:`_sample`.

        The default: :meth:`_sample` per participant, in order.
        """
        return [
            self._sample(psi, answers, num_samples, generator, init)
            for (psi, answers), generator, init in zip(data, generators, inits, strict=True)
        ]

    def _prepare(
        self, psi: Tensor, answers: Tensor, generator: torch.Generator | None, init: ChainState | None
    ) -> tuple[Tensor, Tensor, torch.Generator, ChainState | None]:
        """One participant's arguments checked, on the sampler's device and dtype.

        A fresh generator for ``None``; ``init`` set to ``None`` when drawn for other data.
        """
        if not isinstance(psi, Tensor):
            raise TorchprefTypeError(f"psi must be a torch.Tensor, got {type(psi).__name__}")
        check_matrix(psi, "psi", cols=self.dim)
        self.noise.check_answers(answers, psi.shape[0])
        if generator is None:
            generator = torch.Generator()
            generator.seed()
        elif not isinstance(generator, torch.Generator):
            raise TorchprefTypeError(
                f"generator must be a torch.Generator or None, got {type(generator).__name__}"
            )
        psi = psi.detach().to(self.device, self.dtype)
        answers = answers.detach().to(self.device, self.dtype)
        init = self._check_init(init)
        if init is not None and not init.extends_to(psi, answers):
            init = None  # drawn for other data: a cold start
        return psi, answers, generator, init

    @contextmanager
    def _threads(self) -> Iterator[None]:
        """Run the block with ``num_threads`` torch threads, restoring the caller's after."""
        previous = torch.get_num_threads()
        change = self.num_threads is not None and self.num_threads != previous
        if change:
            torch.set_num_threads(self.num_threads)
        try:
            yield
        finally:
            if change:
                torch.set_num_threads(previous)

    @abstractmethod
    def _sample(
        self,
        psi: Tensor,
        answers: Tensor,
        num_samples: int,
        generator: torch.Generator,
        init: ChainState | None,
    ) -> Samples:
        """Draw the samples; the arguments are checked and on the sampler's device and dtype.

        ``psi [n, d]`` and ``answers [n]`` are the data; ``init`` is ``None`` or a checked
        state whose data are the first rows of ``psi`` and ``answers``.
        """

    def _check_init(self, init: ChainState | None) -> ChainState | None:
        """``init`` checked and moved to the sampler's device and dtype."""
        if init is None:
            return None
        if not isinstance(init, ChainState):
            hint = " (pass a Samples' .state)" if isinstance(init, Samples) else ""
            raise TorchprefTypeError(
                "init must be a ChainState (a previous Samples.state) or None, "
                f"got {type(init).__name__}{hint}"
            )
        d, width = self.dim, self.state_width
        for key in ChainState.KEYS:
            if not isinstance(getattr(init, key), Tensor):
                raise TorchprefTypeError(
                    f"init.{key} must be a torch.Tensor, got {type(getattr(init, key)).__name__}"
                )
        raw, psi, answers = init.samples, init.psi, init.answers
        if raw.dim() != 2 or raw.shape[0] < 1 or raw.shape[1] != width:
            extra = ' (z and log beta: prior "scaled")' if width != d else ""
            raise ValidationError(
                f"init.samples must have shape [M, {width}]{extra} with M >= 1, got {tuple(raw.shape)}"
            )
        if psi.dim() != 2 or psi.shape[1] != d:
            raise ValidationError(f"init.psi must have shape [n, {d}], got {tuple(psi.shape)}")
        if answers.shape != (psi.shape[0],):
            raise ValidationError(
                f"init.answers must have shape [n] = ({psi.shape[0]},) to match init.psi, "
                f"got {tuple(answers.shape)}"
            )
        for key in ChainState.KEYS:
            value = getattr(init, key)
            if not (value.is_floating_point() or key == "answers") or value.is_complex():
                raise TorchprefTypeError(
                    f"init.{key} must be a real floating-point tensor, got {value.dtype}"
                )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValidationError(f"init.{key} holds NaN or infinite values")
        raw, psi, answers = (t.detach().to(self.device, self.dtype) for t in (raw, psi, answers))
        if self.prior != "ball":
            if bool((raw[:, :d].square().sum(-1) == 0).any()):
                raise ValidationError(
                    f"init.samples must be nonzero (the raw z of a {self.prior}-prior state)"
                )
        elif bool((raw.square().sum(-1) > 1 + 1e-5).any()):
            raise ValidationError(
                "init.samples must lie in the unit ball (they are the raw chain samples of a "
                "Samples.state, not normalised samples scaled up, nor a prior='sphere' state)"
            )
        return ChainState(raw, psi, answers)

    # ---- shared helpers --------------------------------------------------------------------

    def split_data(self, psi: Tensor, answers: Tensor) -> tuple[Tensor, Tensor | None]:
        """The data as the chains use them: signed strict rows and tie rows.

        Args:
            psi: ``[n, d]`` feature differences.
            answers: ``[n]`` answers (float or integer), ``0`` for ties.

        Returns:
            ``signed_psi [n_s, d]`` (``I_i * psi_i`` of the strict answers) and ``tie_psi
            [n_t, d]`` (``psi_i`` of the ties), or ``None`` for the ties when the noise model
            has none (then ``signed_psi`` is exactly ``psi * answers[:, None]``).

        >>> s = make_sampler("adaptive_metropolis", 2, likelihood="weak")
        >>> psi, answers = torch.tensor([[1.0, 2.0], [0.0, 1.0], [1.0, 1.0]]), torch.tensor([-1.0, 0.0, 1.0])
        >>> [rows.tolist() for rows in s.split_data(psi, answers)]
        [[[-1.0, -2.0], [1.0, 1.0]], [[0.0, 1.0]]]
        """
        if not self.noise.supports_ties:
            return psi * answers[:, None].to(psi.dtype), None
        tie = answers == 0
        strict = ~tie
        return psi[strict] * answers[strict, None].to(psi.dtype), psi[tie]

    def log_likelihood(self, W: Tensor, signed_psi: Tensor, tie_psi: Tensor | None = None) -> Tensor:
        """``sum_i log_lik(w . (I_i psi_i)) + sum_j log_lik_tie(w . psi_j)`` per row of ``W [C, d]`` -> ``C``.

        ``signed_psi [n_s, d]`` holds ``I_i * psi_i`` of the strict answers (exactly
        ``(W @ psi.T) * answers`` since they are +-1); ``tie_psi [n_t, d]`` (or ``None``) the
        ``psi_j`` answered "about the same" (see :meth:`split_data`).
        """
        ll = self.noise.log_lik(W @ signed_psi.T).sum(-1)
        if tie_psi is not None and tie_psi.shape[0]:
            ll = ll + self.noise.log_lik_tie(W @ tie_psi.T).sum(-1)
        return ll

    @property
    def infers_beta(self) -> bool:
        """Whether the rationality is inferred with the weights (``prior="scaled"``)."""
        return self.prior == "scaled"

    @property
    def state_width(self) -> int:
        """Columns of a chain state: ``d``, or ``d + 1`` under ``"scaled"`` (``z``, ``log beta``)."""
        return self.dim + 1 if self.infers_beta else self.dim

    def weights_of(self, X: Tensor) -> Tensor:
        """What the likelihood sees of chain states ``X [..., width]``: ``[..., d]``.

        ``X`` itself (``"ball"``), ``X / |X|`` (``"sphere"``), or ``v = exp(lambda) z / |z|``
        (``"scaled"``, ``X = (z, lambda)``).
        """
        if self.prior == "ball":
            return X
        if self.prior == "sphere":
            return normalise(X)
        return normalise(X[..., :-1]) * X[..., -1:].exp()

    def log_prior(self, X: Tensor) -> Tensor:
        """Unnormalised log prior of chain states ``X [..., width]`` -> ``[...]``.

        ``0`` inside the unit ball and ``-inf`` outside (``"ball"``), ``-|z|^2 / 2``
        (``"sphere"``), and that plus ``-(lambda - log beta_median)^2 / (2 beta_sigma^2)``
        (``"scaled"``).
        """
        if self.prior == "ball":
            sq = X.square().sum(-1)
            return torch.where(sq <= 1, torch.zeros_like(sq), torch.full_like(sq, -math.inf))
        if self.prior == "sphere":
            return -0.5 * X.square().sum(-1)
        lam = (X[..., -1] - self.log_beta_median(X[..., :-1])) / self.beta_sigma
        return -0.5 * (X[..., :-1].square().sum(-1) + lam.square())

    def log_beta_median(self, z: Tensor) -> Tensor:
        """The prior median of ``log beta`` at directions ``z [..., d]`` -> ``[...]``.

        ``log beta_median`` everywhere, or with a ``beta_metric`` ``A [d, d]``
        ``log beta_median - log(u' A u) / 2`` at ``u = z / |z|``: the prior then centres the
        same agreement with the oracle on every direction, whatever its features' spread.
        """
        base = torch.full(z.shape[:-1], math.log(self.beta_median), device=z.device, dtype=z.dtype)
        if self._metric is None:
            return base
        A = self._metric.to(device=z.device, dtype=z.dtype)
        quad = ((z @ A) * z).sum(-1) / z.square().sum(-1).clamp_min(torch.finfo(z.dtype).tiny)
        return base - 0.5 * quad.log()

    def log_density(self, X: Tensor, signed_psi: Tensor, tie_psi: Tensor | None = None) -> Tensor:
        """Unnormalised log posterior of chain states ``X [C, width]`` -> ``C``, under the prior.

        The log likelihood of :meth:`weights_of` plus :meth:`log_prior`: inside the unit ball
        (``-inf`` outside) for ``"ball"``, of ``X / |X|`` minus ``|X|^2 / 2`` for ``"sphere"``.
        ``signed_psi`` and ``tie_psi`` as in :meth:`log_likelihood`.
        """
        return self.log_likelihood(self.weights_of(X), signed_psi, tie_psi) + self.log_prior(X)

    def draw_prior(self, num: int, generator: torch.Generator) -> Tensor:
        """``[num, width]`` chain states drawn from the prior: uniform in the ball, or ``N(0, I)``.

        Under ``"scaled"``, ``z ~ N(0, I)`` and ``log beta ~ Normal(log beta_median, beta_sigma^2)``.
        """
        if self.prior == "sphere":
            return torch.randn(num, self.dim, generator=generator, device=self.device, dtype=self.dtype)
        if self.prior == "scaled":
            x = torch.randn(num, self.dim + 1, generator=generator, device=self.device, dtype=self.dtype)
            lam = self.log_beta_median(x[:, :-1])[:, None] + self.beta_sigma * x[:, -1:]
            return torch.cat([x[:, :-1], lam], 1)
        return self.uniform_ball(num, generator)

    def make_samples(
        self, raw: Tensor, diagnostics: dict[str, float], psi: Tensor, answers: Tensor
    ) -> Samples:
        """:class:`Samples` of raw chain states ``raw [M, width]`` drawn for ``psi``, ``answers``.

        Unit-length directions, and under ``"scaled"`` each sample's ``beta``; the state keeps
        ``raw`` and the data for a warm start.
        """
        state = ChainState(raw, psi.clone(), answers.clone())
        if self.infers_beta:
            return Samples(normalise(raw[:, :-1]).to(self.dtype), diagnostics, state, raw[:, -1].exp())
        return Samples(normalise(raw).to(self.dtype), diagnostics, state)

    def device_generator(self, generator: torch.Generator) -> torch.Generator:
        """A generator on the sampler's device, seeded from ``generator`` (advancing it)."""
        seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device))
        return torch.Generator(device=self.device).manual_seed(seed)

    def uniform_ball(self, num: int, generator: torch.Generator) -> Tensor:
        """``[num, d]`` draws from the uniform distribution on the unit ball (the prior)."""
        z = torch.randn(num, self.dim, generator=generator, device=self.device, dtype=self.dtype)
        r = torch.rand(num, 1, generator=generator, device=self.device, dtype=self.dtype) ** (1.0 / self.dim)
        return z / z.norm(dim=1, keepdim=True).clamp_min(torch.finfo(self.dtype).tiny) * r

    def __repr__(self) -> str:
        scale = f", beta_median={self.beta_median}, beta_sigma={self.beta_sigma}" if self.infers_beta else ""
        beta = "inferred" if self.infers_beta else self.noise.beta
        return (
            f"{type(self).__name__}(dim={self.dim}, likelihood={self.noise.name!r}, beta={beta}, "
            f"prior={self.prior!r}{scale})"
        )


def _as_sequence(value: object, name: str, what: str) -> list[Any]:
    """``value`` as a list, if it is a sequence (not a tensor or a string)."""
    if isinstance(value, (Tensor, str, bytes)) or not isinstance(value, Sequence):
        raise TorchprefTypeError(
            f"{name} must be a sequence of {what}, one per participant, got {type(value).__name__}"
        )
    return list(value)


def make_sampler(
    name: str,
    dim: int,
    likelihood: str | NoiseModel = "paper",
    beta: float = 1.0,
    device: str | torch.device = "cpu",
    **options: Any,
) -> Sampler:
    """A sampler by registry name (``adaptive_metropolis``, ``adaptive_metropolis_chain``, ``nuts``).

    ``options`` are the sampler class's keyword options, ``prior="ball" | "sphere"`` among
    them (an unknown one is an error that lists the valid ones).

    >>> make_sampler("adaptive_metropolis", 3, num_chains=20).num_chains
    20
    >>> make_sampler("nuts", 3, prior="sphere").prior
    'sphere'
    """
    cls = SAMPLERS.get(name)
    params = inspect.signature(cls.__init__).parameters
    valid = [p for p in params if p not in ("self", "dim", "likelihood", "beta", "device")]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise UnknownNameError(
            f"unknown option(s) {', '.join(unknown)} for sampler '{name}'; valid: {', '.join(valid)}"
        )
    return cls(dim, likelihood, beta, device=device, **options)


def _check_metric(metric, dim: int) -> tuple[tuple[tuple[float, ...], ...] | None, Tensor | None]:
    """``beta_metric`` as saved (nested tuples) and as used (a float64 tensor), or ``(None, None)``."""
    if metric is None:
        return None, None
    try:
        A = torch.as_tensor(metric, dtype=torch.float64).detach().cpu()
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValidationError(f"beta_metric must be a {dim} x {dim} matrix of numbers: {err}") from None
    if A.shape != (dim, dim) or not bool(torch.isfinite(A).all()):
        raise ValidationError(f"beta_metric must be a finite {dim} x {dim} matrix, got {tuple(A.shape)}")
    if not torch.allclose(A, A.T, rtol=1e-9, atol=1e-12) or float(torch.linalg.eigvalsh(A)[0]) <= 0:
        raise ValidationError("beta_metric must be symmetric positive-definite")
    return tuple(tuple(float(v) for v in row) for row in A.tolist()), A
