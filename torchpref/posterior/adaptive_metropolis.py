"""Adaptive Metropolis (Haario, Saksman & Tamminen 2001) on the unit ball or through ``z / |z|``.

Two forms:

- :class:`AdaptiveMetropolisChain` (``"adaptive_metropolis_chain"``): the paper's classic
  single chain (burn-in 1000, thinning 50, initial proposal covariance ``I / 10000``), with
  Haario's proposal covariance ``s_d Cov(x_0 .. x_{t-1}) + s_d eps I``, ``s_d = 2.4^2 / d``.
- :class:`AdaptiveMetropolis` (``"adaptive_metropolis"``): ``C`` chains advanced as one
  ``[C, d]`` tensor per step with no host synchronisation inside the loop; the proposal
  covariance is pooled over the chains' states during warm-up, then frozen; a call given the
  previous call's state (``init=previous.state``) warm-starts from its samples.

Both propose Gaussian random-walk moves (tie answers, ``0`` under the ``"weak"`` noise model,
enter the target through :meth:`~torchpref.posterior.Sampler.split_data`). With
``prior="ball"`` a proposal outside the ball has prior 0 and is rejected; with
``prior="sphere"`` the chains walk in ``R^d`` on the target ``lik(z / |z|) exp(-|z|^2 / 2)``:
a symmetric move in ``R^d``, so no Hastings correction is needed as the covariance adapts (a
walk projected back onto the sphere would need one); see :mod:`torchpref.posterior.base`.
Random numbers are drawn in blocks from a device generator seeded from the caller's generator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ..checks import check_integer, check_number
from ..errors import ValidationError
from ..likelihood import NoiseModel
from .base import SAMPLERS, Sampler
from .diagnostics import effective_sample_size, effective_sample_sizes, r_hats
from .samples import ChainState, Samples, normalise


def _check_int(value: int, name: str, minimum: int) -> int:
    return check_integer(value, name, low=minimum)


def _check_float(value: float, name: str) -> float:
    return check_number(value, name)


def _stats_dtype(device: torch.device, dtype: torch.dtype) -> torch.dtype:
    """float64 for running moments where the device has it (MPS has not)."""
    return dtype if device.type == "mps" else torch.float64


def _cholesky(cov: Tensor, scale: float, eps: float) -> Tensor:
    """Lower Cholesky factor of ``scale * (cov + eps I)`` (``cov [..., d, d]``), without a host sync."""
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    return torch.linalg.cholesky_ex(scale * (cov + eps * eye)).L


@SAMPLERS.register("adaptive_metropolis_chain")
class AdaptiveMetropolisChain(Sampler):
    """The paper's single adaptive Metropolis chain (its baseline; slow by design).

    ``M`` samples take ``burn_in + thin * M`` steps of a Python loop (``51000`` for the
    paper's ``M = 1000``). The chain starts at a draw from the prior, as in the paper; with
    ``warm_start=True`` and an ``init`` state drawn for the first rows of the data, it starts
    at the state's last raw sample instead (the schedule is unchanged). For steps
    ``t <= adapt_start`` the proposal covariance is ``initial_cov``; afterwards it is
    ``s_d Cov(x_0 .. x_{t-1}) + s_d eps I`` (Haario et al. 2001, ``s_d = 2.4^2 / d``), with
    the chain's running mean and covariance updated from its whole history every
    ``adapt_every`` steps (Chan's merge of block moments: O(d^2) per step, exact).

    ``dim``, ``likelihood``, ``beta``, ``device``, ``dtype``, ``num_threads``, ``prior``,
    ``beta_median`` and ``beta_sigma`` are those of :class:`~torchpref.posterior.Sampler`.

    Args:
        burn_in: steps discarded before the first kept sample.
        thin: steps between kept samples.
        initial_cov: the first proposal covariance: a number (times ``I``) or a ``[d, d]``
            positive-definite tensor.
        adapt_start: Haario's initial period ``t0`` (steps with the initial covariance).
        adapt_every: steps between proposal updates (the random numbers are drawn in blocks of
            this many steps).
        eps: Haario's regularisation ``eps``.
        warm_start: start at the last sample of an ``init`` state; ``False`` (the paper's
            way, the default) ignores ``init``.

    The returned ``state`` holds the ``[M, d]`` kept raw samples (inside the ball; the raw ``z``
    for ``prior="sphere"``, whose chain starts at ``z ~ N(0, I)``) and the data.

    >>> psi, answers = torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([1, 1])
    >>> sampler = AdaptiveMetropolisChain(2, burn_in=100, thin=2)
    >>> out = sampler.sample(psi, answers, 50, generator=torch.Generator().manual_seed(0))
    >>> out.samples.shape, bool(torch.allclose(out.samples.norm(dim=1), torch.ones(50)))
    (torch.Size([50, 2]), True)
    """

    name = "adaptive_metropolis_chain"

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
        burn_in: int = 1000,
        thin: int = 50,
        initial_cov: float | Tensor = 1e-4,
        adapt_start: int = 500,
        adapt_every: int = 50,
        eps: float = 1e-6,
        warm_start: bool = False,
    ):
        super().__init__(
            dim,
            likelihood,
            beta,
            device=device,
            dtype=dtype,
            num_threads=num_threads,
            prior=prior,
            beta_median=beta_median,
            beta_sigma=beta_sigma,
            beta_metric=beta_metric,
        )
        self.burn_in = _check_int(burn_in, "burn_in", 0)
        self.thin = _check_int(thin, "thin", 1)
        self.adapt_start = _check_int(adapt_start, "adapt_start", 1)
        self.adapt_every = _check_int(adapt_every, "adapt_every", 1)
        self.eps = _check_float(eps, "eps")
        self.warm_start = bool(warm_start)
        width = self.state_width  # d, or d + 1 with log beta
        if isinstance(initial_cov, Tensor):
            if initial_cov.shape != (width, width):
                raise ValidationError(
                    f"initial_cov must be [{width}, {width}], got shape {tuple(initial_cov.shape)}"
                )
            cov0 = initial_cov.to(self.device, self.dtype)
        else:
            cov0 = _check_float(initial_cov, "initial_cov") * torch.eye(
                width, device=self.device, dtype=self.dtype
            )
        L0, info = torch.linalg.cholesky_ex(cov0)
        if int(info) != 0:
            raise ValidationError("initial_cov must be symmetric positive definite")
        self.initial_chol = L0

    @torch.no_grad()
    def _sample(
        self,
        psi: Tensor,
        answers: Tensor,
        num_samples: int,
        generator: torch.Generator,
        init: ChainState | None,
    ) -> Samples:
        d, dev, dt = self.state_width, self.device, self.dtype  # the chain's width
        gen = self.device_generator(generator)
        spsi, tpsi = self.split_data(psi, answers)  # signed strict rows (y = spsi @ w), tie rows
        ties = tpsi is not None and tpsi.shape[0] > 0
        sdt = _stats_dtype(dev, dt)
        s_d = 2.4**2 / d
        # 0-dim tensors for the numbers of a step (a Python number is a tensor copy per call)
        neg_inf, one, half = (torch.tensor(v, device=dev, dtype=dt) for v in (-math.inf, 1.0, 0.5))

        sphere, scaled = self.prior == "sphere", self.infers_beta
        warm = self.warm_start and init is not None
        # Inference mode: the same kernels as under no_grad, less bookkeeping per operation;
        # the results leave it through the functional stacks below, as ordinary tensors.
        with torch.inference_mode():
            x = init.samples[-1].clone() if warm else self.draw_prior(1, gen)[0]
            lp = (self.log_density if sphere or scaled else self.log_likelihood)(x[None], spsi, tpsi)[0]
            L = self.initial_chol
            count, mean = 0, torch.zeros(d, device=dev, dtype=sdt)
            m2 = torch.zeros(d, d, device=dev, dtype=sdt)
            total = self.burn_in + self.thin * num_samples
            kept: list[Tensor] = []
            accepted: list[Tensor] = []
            t = 0  # steps done
            while t < total:
                B = min(self.adapt_every, total - t)
                inc = (torch.randn(B, d, generator=gen, device=dev, dtype=dt) @ L.T).unbind(0)
                log_u = torch.rand(B, generator=gen, device=dev, dtype=dt).log().unbind(0)
                history = [x]  # x_t .. x_{t+B-1} (the states before each step)
                for j in range(B):
                    prop = x + inc[j]
                    if scaled:
                        lp_prop = self.log_density(prop[None], spsi, tpsi)[0]
                    elif sphere:
                        sq = prop.dot(prop)
                        w = prop / sq.sqrt()
                        ll = self.noise.log_lik(spsi @ w).sum()
                        if ties:
                            ll = ll + self.noise.log_lik_tie(tpsi @ w).sum()
                        lp_prop = ll - half * sq
                    else:
                        ll = self.noise.log_lik(spsi @ prop).sum()
                        if ties:
                            ll = ll + self.noise.log_lik_tie(tpsi @ prop).sum()
                        lp_prop = torch.where(prop.dot(prop) <= one, ll, neg_inf)
                    acc = log_u[j] < lp_prop - lp
                    x = torch.where(acc, prop, x)
                    lp = torch.where(acc, lp_prop, lp)
                    accepted.append(acc)
                    step = t + j + 1
                    if step > self.burn_in and (step - self.burn_in) % self.thin == 0:
                        kept.append(x)
                    if j + 1 < B:
                        history.append(x)
                t += B
                # Fold x_{t-B} .. x_{t-1} into the running moments (Chan et al.'s parallel update).
                block = torch.stack(history).to(sdt)
                nb = block.shape[0]
                bmean = block.mean(0)
                centred = block - bmean
                delta = bmean - mean
                new_count = count + nb
                mean = mean + delta * (nb / new_count)
                m2 = m2 + centred.T @ centred + torch.outer(delta, delta) * (count * nb / new_count)
                count = new_count
                if t >= self.adapt_start and count >= 2:
                    L = _cholesky((m2 / (count - 1)).to(dt), s_d, self.eps)
        chain = torch.stack(kept)  # M x d, inside the ball (or the raw z, and log beta)
        samples = normalise(chain[:, : self.dim])
        acc_rate = float(torch.stack(accepted).to(dt).mean())
        diagnostics = {
            "acceptance_rate": acc_rate,
            "ess": effective_sample_size(samples) if num_samples >= 2 else float("nan"),
            "num_chains": 1.0,
            "steps": float(total),
            "burn_in": float(self.burn_in),
            "thin": float(self.thin),
        }
        if self.warm_start:
            diagnostics["warm_started"] = float(warm)
        return self.make_samples(chain, diagnostics, psi, answers)


@SAMPLERS.register("adaptive_metropolis")
class AdaptiveMetropolis(Sampler):
    """Vectorised adaptive Metropolis: ``C`` chains as one ``[C, d]`` tensor.

    Each call runs ``warmup`` steps (``warm_warmup`` when warm-started), adapting the proposal
    covariance every ``adapt_every`` steps to ``2.4^2 / d`` times the covariance pooled over
    all chains (of the ``C x adapt_every`` states they visited since the previous adaptation,
    plus ``eps I``); then it freezes the proposal (so the sampling phase is an exact Metropolis
    chain per chain) and keeps every ``thin``-th state of every chain until ``M`` samples are
    collected (``ceil(M / C)`` per chain; the latest ``M`` are returned). For small ``M`` fewer
    chains run, so that each gives at least ``min_draws`` samples:
    ``C = clamp(M // min_draws, 2, num_chains)``. No host synchronisation happens in the loop:
    acceptances are counted in tensors.

    Warm starts: the sampler keeps no state; each call returns ``state`` (its ``[M, d]`` raw
    samples, inside the ball or, for ``prior="sphere"``, the raw ``z``, and the data
    ``psi [n, d]``, ``answers [n]``). Given it back as
    ``init`` for data that extend it (the same first ``n`` rows, possibly more answers), the
    chains start from ``C`` of those samples drawn (without replacement where possible) with
    probability proportional to the likelihood of the new answers, i.e. an
    importance-resampled approximation of the new posterior, and warm up for only
    ``warm_warmup`` steps (the full ``warmup`` if the resampling weights' effective size is
    below ``C / 4``). ``init=None``, a state for other data, or ``warm_start=False`` (which
    ignores ``init``) start the chains from the prior (uniform in the ball, or ``z ~ N(0, I)``):
    the same samples as ``init=None``.

    Defaults (``C = 100``, warm-up 300 / 100, thinning 30) draw ``M = 1000`` in 600 (warm:
    400) steps of the ``[100, d]`` state; see ``benchmarks/bench_samplers.py`` for timings and
    R-hat (below 1.05 at d = 4 with n = 50 and 200 answers). Diagnostics: ``acceptance_rate``
    (sampling phase), ``ess`` and ``r_hat`` over the ``C`` chains of normalised samples (where
    each chain has at least 4 draws), ``num_chains``, ``steps``, ``warmup``, ``thin``,
    ``warm_started``.

    Many participants: :meth:`~torchpref.posterior.Sampler.sample_many` runs ``P``
    participants' chains as one ``[P, C, d]`` state (their answers zero-padded to
    ``[P, n_pad, d]`` with masks, one proposal factor ``[P, d, d]`` and one acceptance count
    per participant); a single :meth:`sample` is its ``P = 1`` case, the same code.
    Participants are grouped by warm-up length (a warm start's ``warm_warmup`` or the full
    ``warmup``; ``C`` and the sampling phase depend only on the shared ``M``), and each group
    runs as one batch with one block schedule. Each participant's random numbers come from
    its own generator, drawn per block with the calls and shapes of a single draw, and the
    step's arithmetic does not depend on the batch, so participant ``p`` gets bitwise the
    samples of ``sample(psi_p, answers_p, M, generator=g_p, init=init_p)`` (on the CPU with
    one thread; see :func:`_log_lik`). ESS and R-hat are computed for all participants in one
    Pyro call per group (about 2.5 ms per participant at ``M = 1000``, under a tenth of the
    sampling; ``diagnostics=False`` skips them).

    ``dim``, ``likelihood``, ``beta``, ``device``, ``dtype``, ``num_threads``, ``prior``,
    ``beta_median`` and ``beta_sigma`` are those of :class:`~torchpref.posterior.Sampler`.

    Args:
        num_chains: ``C`` (the most chains; see ``min_draws``).
        warmup: warm-up steps from a cold start.
        warm_warmup: warm-up steps after a warm start.
        thin: steps between kept states of a chain.
        min_draws: the fewest samples per chain (fewer chains run for small ``M``).
        adapt_every: steps between proposal updates during warm-up.
        warm_start: start from the samples of an ``init`` state; ``False`` ignores ``init``.
        eps: covariance regularisation (times ``I``).
        diagnostics: compute ESS and R-hat (via Pyro).

    >>> psi, answers = torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([1, 1])
    >>> sampler, g = AdaptiveMetropolis(2), torch.Generator().manual_seed(0)
    >>> first = sampler.sample(psi[:1], answers[:1], 200, generator=g)
    >>> out = sampler.sample(psi, answers, 200, generator=g, init=first.state)  # warm start
    >>> out.samples.shape, out.diagnostics["warm_started"], bool((out.samples.mean(0) > 0).all())
    (torch.Size([200, 2]), 1.0, True)
    """

    name = "adaptive_metropolis"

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
        num_chains: int = 100,
        warmup: int = 300,
        warm_warmup: int = 100,
        thin: int = 30,
        min_draws: int = 10,
        adapt_every: int = 20,
        warm_start: bool = True,
        eps: float = 1e-6,
        diagnostics: bool = True,
    ):
        super().__init__(
            dim,
            likelihood,
            beta,
            device=device,
            dtype=dtype,
            num_threads=num_threads,
            prior=prior,
            beta_median=beta_median,
            beta_sigma=beta_sigma,
            beta_metric=beta_metric,
        )
        self.num_chains = _check_int(num_chains, "num_chains", 2)
        self.warmup = _check_int(warmup, "warmup", 0)
        self.warm_warmup = _check_int(warm_warmup, "warm_warmup", 0)
        self.thin = _check_int(thin, "thin", 1)
        self.min_draws = _check_int(min_draws, "min_draws", 1)
        self.adapt_every = _check_int(adapt_every, "adapt_every", 1)
        self.warm_start = bool(warm_start)
        self.eps = _check_float(eps, "eps")
        self.diagnostics = bool(diagnostics)

    def _starting_points(
        self, psi: Tensor, answers: Tensor, C: int, gen: torch.Generator, init: ChainState | None
    ) -> tuple[Tensor, bool, int]:
        """``[C, d]`` starting states, whether they are warm, and the warm-up length.

        ``init`` (when not ``None``) was drawn for the first ``n`` rows of ``psi`` and
        ``answers`` (checked by :meth:`Sampler.sample`).
        """
        if self.warm_start and init is not None:
            raw, n_old = init.samples, init.psi.shape[0]
            new_spsi, new_tpsi = self.split_data(psi[n_old:], answers[n_old:])
            weights = torch.softmax(self.log_likelihood(self.weights_of(raw), new_spsi, new_tpsi), 0)
            ess = float(1.0 / weights.square().sum())
            idx = torch.multinomial(weights, C, replacement=raw.shape[0] < C, generator=gen)
            steps = self.warm_warmup if ess >= C / 4 else self.warmup
            return raw[idx], True, steps
        return self.draw_prior(C, gen), False, self.warmup

    def _sample(
        self,
        psi: Tensor,
        answers: Tensor,
        num_samples: int,
        generator: torch.Generator,
        init: ChainState | None,
    ) -> Samples:
        return self._sample_many([(psi, answers)], num_samples, [generator], [init])[0]

    @torch.no_grad()
    def _sample_many(
        self,
        data: list[tuple[Tensor, Tensor]],
        num_samples: int,
        generators: list[torch.Generator],
        inits: list[ChainState | None],
    ) -> list[Samples]:
        """All participants' chains as ``[P, C, d]``, one batch per warm-up length.

        Each participant seeds its device generator and picks its starting points exactly as
        a single draw does; participants with the same warm-up length share a block schedule
        and run as one batch (:meth:`_run_chains`).
        """
        d, width = self.dim, self.state_width
        C = min(max(num_samples // self.min_draws, 2), self.num_chains)
        per_chain = -(-num_samples // C)
        starts = []  # (device generator, [C, d] starting states, warm, warm-up length)
        for (psi, answers), generator, init in zip(data, generators, inits, strict=True):
            gen = self.device_generator(generator)
            starts.append((gen, *self._starting_points(psi, answers, C, gen, init)))
        results: list[Samples | None] = [None] * len(data)
        for warmup in sorted({start[3] for start in starts}):
            group = [p for p, start in enumerate(starts) if start[3] == warmup]
            x = torch.stack([starts[p][1] for p in group])
            chains, accepted = self._run_chains(
                [data[p] for p in group], x, [starts[p][0] for p in group], warmup, per_chain
            )  # [G, C, T, d] raw, [G] accepted moves of the sampling phase
            steps = accepted.new_tensor(C * self.thin * per_chain)
            rates = (accepted.to(torch.float64) / steps).tolist()
            ess = r = [float("nan")] * len(group)
            if self.diagnostics and per_chain >= 4:
                unit = normalise(chains[..., :d])
                ess, r = effective_sample_sizes(unit).tolist(), r_hats(unit).tolist()
                if self.infers_beta:  # of log beta, a [G, C, T, 1] coordinate of its own
                    ess_beta = effective_sample_sizes(chains[..., d:]).tolist()
                    r_beta = r_hats(chains[..., d:]).tolist()
            for j, p in enumerate(group):
                psi, answers = data[p]
                raw = chains[j].transpose(0, 1).reshape(-1, width)[-num_samples:]  # step-major, latest M
                diagnostics = {
                    "acceptance_rate": rates[j],
                    "num_chains": float(C),
                    "steps": float(warmup + self.thin * per_chain),
                    "warmup": float(warmup),
                    "thin": float(self.thin),
                    "warm_started": float(starts[p][2]),
                    "ess": ess[j],
                }
                if self.diagnostics and per_chain >= 4:
                    diagnostics["r_hat"] = r[j]
                    if self.infers_beta:
                        diagnostics["ess_beta"], diagnostics["r_hat_beta"] = ess_beta[j], r_beta[j]
                results[p] = self.make_samples(raw, diagnostics, psi, answers)
        return [out for out in results if out is not None]

    def _run_chains(
        self,
        data: list[tuple[Tensor, Tensor]],
        x: Tensor,
        gens: list[torch.Generator],
        warmup: int,
        per_chain: int,
    ) -> tuple[Tensor, Tensor]:
        """Warm up and sample ``G`` participants' chains together, from ``x [G, C, d]``.

        Per block, each participant's increments ``[B, C, d]`` and uniforms ``[B, C]`` come
        from its own generator (the same calls as for ``G = 1``) and are stacked; each step
        is then one batch of elementwise tensor operations, in which every participant's
        numbers are computed exactly as they would be alone (see :func:`_log_lik`), so a
        participant's chains do not depend on who else is in the batch.

        Returns:
            ``[G, C, T, d]`` kept raw states (``T = per_chain``) and ``[G]`` accepted moves
            in the sampling phase (int64).
        """
        G, C, D = x.shape  # D = d, or d + 1 with log beta
        d, dev, dt = self.dim, self.device, self.dtype
        s_d = 2.4**2 / D
        rows, strict, tie = _pad_rows([self.split_rows(psi, answers) for psi, answers in data], d)
        rows_t = None if rows is None else rows.transpose(-1, -2)  # [G, d, n_pad]
        if strict is not None and tie is None and bool(strict.all()):
            strict = None  # no padding and no ties: the mask would keep every element
        noise, tiny = self.noise, torch.finfo(dt).tiny
        # 0-dim tensors in place of Python numbers: an operation with a number converts it to a
        # tensor at every call (a copy, about a third of such an operation's time at these
        # sizes); the values, and so every result, are the same
        numbers = (-math.inf, 0.0, 1.0, 0.5, -0.5)
        neg_inf, zero, one, half, minus_half = (torch.tensor(v, device=dev, dtype=dt) for v in numbers)
        sigma = torch.tensor(self.beta_sigma, device=dev, dtype=dt)

        # log_target: [G, C, D] -> [G, C, 1] (a trailing 1 so that the acceptance broadcasts
        # over the state's columns without a view per step); one closure per prior, so that
        # the step does no Python branching.
        if self.infers_beta:
            fixed_median = self.beta_metric is None  # then log_beta_median is a constant
            if fixed_median:
                median = torch.full((G, C, 1), math.log(self.beta_median), device=dev, dtype=dt)

            def log_target(X: Tensor) -> Tensor:
                z, lam = X[..., :d], X[..., d:]
                sq = (z * z).sum(-1, keepdim=True)
                W = z * (lam.exp() / sq.sqrt().clamp_min(tiny))
                log_median = median if fixed_median else self.log_beta_median(z)[..., None]
                scaled = (lam - log_median) / sigma
                log_prior = minus_half * (sq + scaled * scaled)
                return _log_lik(noise, W, rows_t, strict, tie, zero) + log_prior

            first_target = log_target
        elif self.prior == "sphere":

            def log_target(X: Tensor) -> Tensor:
                sq = (X * X).sum(-1, keepdim=True)
                W = X / sq.sqrt().clamp_min(tiny)
                return _log_lik(noise, W, rows_t, strict, tie, zero) - half * sq

            first_target = log_target
        else:

            def log_target(X: Tensor) -> Tensor:
                sq = (X * X).sum(-1, keepdim=True)
                return torch.where(sq <= one, _log_lik(noise, X, rows_t, strict, tie, zero), neg_inf)

            def first_target(X: Tensor) -> Tensor:  # the starting points lie in the ball
                return _log_lik(noise, X, rows_t, strict, tie, zero)

        def proposal(states: Tensor) -> Tensor:  # [G, N, D] -> [G, D, D] lower Cholesky
            covs = torch.stack([torch.cov(chain.T).reshape(D, D) for chain in states])
            return _cholesky(covs, s_d, self.eps)

        total = warmup + self.thin * per_chain
        thin = self.thin
        visited: list[Tensor] = []  # states since the last adaptation (warm-up only)
        kept: list[Tensor] = []
        accepted: list[Tensor] = []  # [G, C, 1] per sampling step
        # Inference mode: the same kernels as under no_grad, with less bookkeeping per
        # operation (about a quarter of a step's time at these sizes); the results leave it
        # through the functional stacks below, as ordinary tensors.
        with torch.inference_mode():
            lp = first_target(x)
            Lt = proposal(x).transpose(-1, -2)  # [G, D, D]: increments are z @ L.T
            t = 0
            while t < total:
                # Blocks end at every adaptation point and at the end of warm-up.
                warming = t < warmup
                B = min(self.adapt_every, warmup - t) if warming else min(256, total - t)
                z = torch.stack([torch.randn(B, C, D, generator=g, device=dev, dtype=dt) for g in gens], 1)
                inc = _matvec(z, Lt[None, :, None]).unbind(0)  # B x [G, C, D]
                log_u = torch.stack(
                    [torch.rand(B, C, generator=g, device=dev, dtype=dt).log() for g in gens], 1
                )[..., None].unbind(0)  # B x [G, C, 1]
                for j in range(B):
                    prop = x + inc[j]
                    lp_prop = log_target(prop)
                    acc = log_u[j] < lp_prop - lp
                    x = torch.where(acc, prop, x)
                    lp = torch.where(acc, lp_prop, lp)
                    if warming:
                        visited.append(x)
                    else:
                        accepted.append(acc)
                        if (t + j + 1 - warmup) % thin == 0:
                            kept.append(x)
                t += B
                if t <= warmup:
                    Lt = proposal(torch.cat(visited, 1)).transpose(-1, -2)
                    visited = []
        # [G, C, T, D] inside the ball (or the raw z, and log beta); accepted moves per participant
        return torch.stack(kept, 2), torch.stack(accepted).sum((0, 2, 3))

    def split_rows(self, psi: Tensor, answers: Tensor) -> tuple[Tensor, Tensor]:
        """``[n, d]`` rows ``I_i psi_i`` (strict answers) or ``psi_i`` (ties), and ``[n]`` tie flags.

        The data in their order, one row per answer, for :func:`_log_lik`.
        """
        tie = answers == 0 if self.noise.supports_ties else torch.zeros_like(answers, dtype=torch.bool)
        signs = torch.where(tie, torch.ones_like(answers), answers)
        return psi * signs[:, None], tie


_CHUNK = 64  # answers per summed chunk; a multiple of every CPU vector width


def _pad_rows(
    data: list[tuple[Tensor, Tensor]], d: int
) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """``G`` participants' rows zero-padded to ``[G, n_pad, d]``, with ``[G, n_pad]`` masks.

    ``n_pad = 64 * 2^k``, the smallest such at least every ``n_p``: the padded rows cost
    at most twice the work of the longest participant's. Returns the rows, the strict
    answers' mask and the ties' mask (``None`` without ties); all ``None`` when no
    participant has an answer (the prior).
    """
    n_max = max(rows.shape[0] for rows, _ in data)
    if n_max == 0:
        return None, None, None
    n_pad = _CHUNK * (1 << (-(-n_max // _CHUNK) - 1).bit_length())
    ref = data[0][0]
    rows = ref.new_zeros(len(data), n_pad, d)
    strict = torch.zeros(len(data), n_pad, dtype=torch.bool, device=ref.device)
    tie = torch.zeros_like(strict)
    for p, (r, t) in enumerate(data):
        n = r.shape[0]
        rows[p, :n] = r
        strict[p, :n] = ~t
        tie[p, :n] = t
    # [G, 1, n_pad] masks, broadcasting over the chains
    return rows, strict[:, None], (tie[:, None] if bool(tie.any()) else None)


def _matvec(z: Tensor, Lt: Tensor) -> Tensor:
    """``z @ Lt`` over the last dimension (``z [..., d]``, ``Lt [..., d, d]``), summed in order."""
    out = z[..., 0, None] * Lt[..., 0, :]
    for k in range(1, z.shape[-1]):
        out = out + z[..., k, None] * Lt[..., k, :]
    return out


def _log_lik(
    noise: NoiseModel,
    W: Tensor,
    rows_t: Tensor | None,
    strict: Tensor | None,
    tie: Tensor | None,
    zero: Tensor,
) -> Tensor:
    """Log likelihood of ``W [G, C, d]`` -> ``[G, C, 1]`` under each participant's padded rows.

    ``rows_t [G, d, n_pad]`` (the transposed signed strict rows and tie rows, zeros after
    participant ``g``'s ``n_g``); padded rows contribute exactly 0 (``strict [G, 1, n_pad]``
    masks them out; ``None`` where no row is padded or a tie). The numbers are meant not to
    depend on the padding or on the other participants: the noise model is applied to
    ``[G, C, n_pad]`` (a multiple of 64 elements per participant, so the CPU kernels' vector
    paths cover every element, never a scalar tail), the sum over answers adds chunks of 64
    in a fixed pairwise tree that padding only feeds zeros, and the dot products are one
    batched matrix product whose column count is a multiple of 64 (the BLAS computes each of
    them the same way whatever the batch and padding: checked bitwise on MKL / AVX-512, one
    thread, in ``tests/test_posterior_population.py``; another BLAS, several threads or a
    GPU may round differently, and then the chains agree in distribution, not bitwise).
    ``zero``: a 0-dim 0 of ``W``'s dtype (the masked value).
    """
    if rows_t is None:
        return W.new_zeros(*W.shape[:-1], 1)
    y = torch.bmm(W, rows_t)  # [G, C, n_pad]: what W @ rows_t calls, without its checks
    ll = noise.log_lik(y)
    if strict is not None:
        ll = torch.where(strict, ll, zero)
    if tie is not None:
        ll = torch.where(tie, noise.log_lik_tie(y), ll)
    ll = ll.reshape(*ll.shape[:-1], -1, _CHUNK).sum(-1)  # [G, C, n_pad / 64]
    while ll.shape[-1] > 1:
        half = ll.shape[-1] // 2
        ll = ll[..., :half] + ll[..., half:]
    return ll  # [G, C, 1]
