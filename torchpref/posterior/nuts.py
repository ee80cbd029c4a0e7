"""Pyro's No-U-Turn sampler on the unit-ball model, through a smooth bijection.

NUTS needs an unconstrained space: ``v`` in ``R^d`` maps to the open unit ball by

    ``w = tanh(s) v / s``,  ``s = |v|``,

a radial map with ``log |det dw/dv| = log sech^2(s) + (d - 1) log(tanh(s) / s)``. The
potential is ``-(log-likelihood(w) + log |det J|)`` (the uniform prior on the ball is
constant; tie answers add ``log_lik_tie(w . psi)`` to the log-likelihood). With
``prior="sphere"`` no bijection is needed: NUTS runs on ``z`` in ``R^d`` with the potential
``-(log-likelihood(z / |z|) - |z|^2 / 2)``, and with ``prior="scaled"`` on ``(z, log beta)``
with the potential ``-(log-likelihood(beta z / |z|) + log prior)`` (see
:mod:`torchpref.posterior.base`). Pyro is imported inside the class, so importing this module
stays light.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence

import torch
from torch import Tensor

from ..checks import check_integer
from ..errors import MissingDependencyError, ValidationError
from ..likelihood import NoiseModel
from .base import SAMPLERS, Sampler
from .diagnostics import effective_sample_size, r_hat
from .samples import ChainState, Samples, normalise

_SMALL = 1e-2  # below this |v| the series expansions are exact to float64 precision


def ball_transform(v: Tensor) -> tuple[Tensor, Tensor]:
    """Map unconstrained ``v [..., d]`` into the open unit ball, with the log-Jacobian.

    Stable and differentiable everywhere, including ``v = 0`` (series expansions below
    ``|v| = 0.01``) and large ``|v|``.

    Returns:
        ``w [..., d]`` with ``|w| = tanh(|v|) < 1`` and ``log |det dw/dv|`` of shape ``[...]``.
    """
    d = v.shape[-1]
    s2 = v.square().sum(-1)
    small = s2 < _SMALL**2
    # Where no |v| is small (a NUTS step's one point, almost always), the series branches are
    # left out: torch.where(False, a, b) is b, and its gradient b's, bit for bit (the same ops
    # in the same order, fewer nodes to differentiate: about 1.5x a potential and its gradient)
    few = not bool(small.any())
    s = s2.sqrt() if few else torch.where(small, torch.ones_like(s2), s2).sqrt()  # the "double where"
    # tanh(s)/s and its log; log sech^2(s) = 2 log 2 - 2 s - 2 softplus(-2 s).
    # tanh saturates to 1 in float32 from |v| ~ 9, and v / |v| can round to a norm just above 1:
    # a few ulps of margin keep w inside the ball as the docstring says
    inside = torch.tanh(s).clamp_max(1 - 8 * torch.finfo(v.dtype).eps)
    ratio = inside / s if few else torch.where(small, 1 - s2 / 3 + 2 * s2.square() / 15, inside / s)
    e = torch.exp(-2 * s)
    log_ratio = torch.log1p(-e) - torch.log1p(e) - torch.log(s)
    if not few:
        log_ratio = torch.where(small, -s2 / 3 + 7 * s2.square() / 90, log_ratio)
    log_sech2 = 2 * math.log(2.0) - 2 * s - 2 * torch.nn.functional.softplus(-2 * s)
    if not few:
        log_sech2 = torch.where(small, -s2 + s2.square() / 6, log_sech2)
    return ratio[..., None] * v, log_sech2 + (d - 1) * log_ratio


def ball_inverse(w: Tensor) -> Tensor:
    """The ``v [..., d]`` that :func:`ball_transform` maps to ``w [..., d]`` (``|w| < 1``).

    ``v = atanh(|w|) w / |w|``; points on or outside the sphere are first pulled just inside.
    """
    r = w.norm(dim=-1, keepdim=True)
    inside = r.clamp_max(1 - torch.finfo(w.dtype).eps)
    scale = torch.where(
        r > 0, torch.atanh(inside) / r.clamp_min(torch.finfo(w.dtype).tiny), torch.ones_like(r)
    )
    return w * scale


@SAMPLERS.register("nuts")
class NUTS(Sampler):
    """Pyro NUTS (one chain) on ``v`` with ``w = tanh(|v|) v / |v|`` (or on ``z``, ``w = z / |z|``).

    Pyro's global seeds are set inside :func:`torch.random.fork_rng` from a seed drawn from
    the caller's generator, and Python's ``random`` and NumPy's global states are restored
    afterwards, so the caller's global random states are untouched.

    The chain starts at ``v ~ N(0, init_scale^2 I)``; with ``warm_start=True`` and an ``init``
    state drawn for the first rows of the data, it starts (Pyro's ``initial_params``) at the
    state's last raw sample mapped back to ``v`` by :func:`ball_inverse` (the warm-up is
    unchanged). The returned ``state`` holds the ``[M, d]`` raw samples ``w`` (inside the ball)
    and the data. With ``prior="sphere"`` the chain runs on ``z`` directly: it starts at
    ``z ~ N(0, I)`` (``init_scale`` is not used) or at the state's last raw ``z``, and the
    state holds the raw ``z``.

    ``dim``, ``likelihood``, ``beta``, ``device``, ``dtype``, ``num_threads``, ``prior``,
    ``beta_median`` and ``beta_sigma`` are those of :class:`~torchpref.posterior.Sampler`.

    Args:
        warmup: NUTS warm-up steps (step size and diagonal mass matrix adaptation).
        target_accept: NUTS target acceptance probability.
        max_tree_depth: NUTS maximum tree depth.
        full_mass: adapt a dense mass matrix.
        jit_compile: let Pyro JIT the potential (faster for long runs, slower to start).
        init_scale: the chain starts at ``v ~ N(0, init_scale^2 I)``.
        progress_bar: show Pyro's progress bar.
        warm_start: start at the last sample of an ``init`` state; ``False`` (the default)
            ignores ``init``.

    >>> psi, answers = torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([1, 1])
    >>> out = NUTS(2, warmup=30).sample(psi, answers, 30, generator=torch.Generator().manual_seed(0))
    >>> out.samples.shape, out.state.samples.shape
    (torch.Size([30, 2]), torch.Size([30, 2]))
    """

    name = "nuts"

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
        warmup: int = 300,
        target_accept: float = 0.8,
        max_tree_depth: int = 10,
        full_mass: bool = False,
        jit_compile: bool = False,
        init_scale: float = 0.1,
        progress_bar: bool = False,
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
        check_integer(warmup, "warmup", low=0)
        if not 0 < target_accept < 1:
            raise ValidationError(f"target_accept must be in (0, 1), got {target_accept!r}")
        check_integer(max_tree_depth, "max_tree_depth")
        if not init_scale > 0:
            raise ValidationError(f"init_scale must be positive, got {init_scale!r}")
        self.warmup = warmup
        self.target_accept = float(target_accept)
        self.max_tree_depth = max_tree_depth
        self.full_mass = bool(full_mass)
        self.jit_compile = bool(jit_compile)
        self.init_scale = float(init_scale)
        self.progress_bar = bool(progress_bar)
        self.warm_start = bool(warm_start)

    def _sample(
        self,
        psi: Tensor,
        answers: Tensor,
        num_samples: int,
        generator: torch.Generator,
        init: ChainState | None,
    ) -> Samples:
        try:
            import numpy as np
            import pyro
            from pyro.infer.mcmc import MCMC
            from pyro.infer.mcmc import NUTS as PyroNUTS
        except ImportError as err:  # pragma: no cover - pyro is a core dependency
            raise MissingDependencyError(
                'the NUTS sampler needs Pyro; install it with: pip install "pyro-ppl>=1.9"'
            ) from err

        spsi, tpsi = self.split_data(psi, answers)  # signed strict rows, tie rows
        ties = tpsi is not None and tpsi.shape[0] > 0
        sphere = self.prior in ("sphere", "scaled")  # chains on z (and log beta): no bijection

        def potential(params: dict[str, Tensor]) -> Tensor:
            if sphere:
                z = params["v"]
                return -(self.log_density(z[None], spsi, tpsi)[0])
            w, log_det = ball_transform(params["v"])
            ll = self.noise.log_lik(spsi @ w).sum()
            if ties:
                ll = ll + self.noise.log_lik_tie(tpsi @ w).sum()
            return -(ll + log_det)

        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator, device=generator.device))
        v0 = self.init_scale * torch.randn(
            self.state_width, generator=self.device_generator(generator), device=self.device, dtype=self.dtype
        )  # drawn even when warm, so the seed stream is the same either way
        if sphere:
            v0 = v0 / self.init_scale  # z ~ N(0, I), from the same draw
        if self.infers_beta:  # log beta from its prior, from the same draw
            v0[-1] = self.log_beta_median(v0[:-1]) + self.beta_sigma * v0[-1]
        warm = self.warm_start and init is not None
        if warm:
            v0 = init.samples[-1].clone() if sphere else ball_inverse(init.samples[-1])
        kernel = PyroNUTS(
            potential_fn=potential,
            target_accept_prob=self.target_accept,
            max_tree_depth=self.max_tree_depth,
            full_mass=self.full_mass,
            jit_compile=self.jit_compile,
            ignore_jit_warnings=True,
        )
        mcmc = MCMC(
            kernel,
            num_samples=num_samples,
            warmup_steps=self.warmup,
            initial_params={"v": v0},
            num_chains=1,
            disable_progbar=not self.progress_bar,
        )
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        py_state, np_state = random.getstate(), np.random.get_state()
        try:
            with torch.random.fork_rng(devices=devices):
                pyro.set_rng_seed(seed)
                mcmc.run()
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)

        v = mcmc.get_samples()["v"].to(self.device, self.dtype).reshape(num_samples, self.state_width)
        raw = v if sphere else ball_transform(v)[0]
        samples = normalise(raw[:, : self.dim])
        pyro_diag = mcmc.diagnostics()
        diagnostics = {
            "acceptance_rate": float(next(iter(pyro_diag["acceptance rate"].values()))),
            "divergences": float(sum(len(x) for x in pyro_diag["divergences"].values())),
            "step_size": float(kernel.step_size),
            "n_eff_v": float(pyro_diag["v"]["n_eff"].min()),
            "num_chains": 1.0,
            "steps": float(self.warmup + num_samples),
            "warmup": float(self.warmup),
            "ess": effective_sample_size(samples) if num_samples >= 2 else float("nan"),
        }
        if self.warm_start:
            diagnostics["warm_started"] = float(warm)
        if num_samples >= 4:
            diagnostics["split_r_hat"] = r_hat(samples[None], split=True)
        return self.make_samples(raw, diagnostics, psi, answers)
