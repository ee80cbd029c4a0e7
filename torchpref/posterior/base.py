"""The sampler interface: posterior weight samples on the unit sphere.

Model: reward weights ``w`` in ``R^d`` with a uniform prior on the unit ball ``|w| <= 1``
(log prior 0 inside, ``-inf`` outside) and answers ``I_i`` in {+1, -1} to queries ``psi_i``
with likelihood ``prod_i P(I_i | w)`` from a :class:`~torchpref.likelihood.NoiseModel`, i.e.
``log p(w | data) = sum_i log_lik(I_i * w . psi_i) + const``. Chains run inside the ball;
returned samples are normalised to unit length, as the paper's code does (only the direction
of ``w`` matters for the answers' order).
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..checks import check_answers, check_matrix
from ..likelihood import NoiseModel, make_noise_model
from ..registry import Registry

SAMPLERS: Registry[type[Sampler]] = Registry("sampler")


@dataclass(frozen=True)
class Samples:
    """Posterior samples and how they were drawn.

    Attributes:
        samples: ``M x d`` weight samples, unit-length rows, in the sampler's dtype and on its
            device.
        diagnostics: floats; every sampler reports ``acceptance_rate``, ``ess`` (minimum over
            the d coordinates of the normalised samples), ``num_chains`` and ``steps`` (steps
            per chain, warm-up included); samplers with several chains add ``r_hat`` (maximum
            over the coordinates).
    """

    samples: Tensor
    diagnostics: dict[str, float] = field(default_factory=dict)


class Sampler(ABC):
    """Draws ``M`` posterior weight samples given the answered queries.

    Args:
        dim: feature dimension ``d``.
        likelihood: a noise-model name (``"paper"``, ``"softmax"``) or a
            :class:`~torchpref.likelihood.NoiseModel` (whose own ``beta`` is then used).
        beta: rationality of the named noise model.
        device: where the chains run and the samples live.
        dtype: floating dtype of the chain math and of the returned samples.
        num_threads: torch intra-op CPU threads while sampling (the caller's setting is
            restored afterwards); ``None`` keeps the caller's setting. The chains' tensors are
            tiny, so one thread is fastest, and it avoids OpenMP stalls when another process
            holds the other core (seen here: 2 threads took 2-4.6 s instead of 0.05-0.1 s).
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
    ):
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"sampler dim must be a positive integer, got {dim!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"sampler dtype must be a floating torch.dtype, got {dtype!r}")
        if num_threads is not None and (
            isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
        ):
            raise ValueError(f"num_threads must be a positive integer or None, got {num_threads!r}")
        self.dim = dim
        self.num_threads = num_threads
        self.noise = likelihood if isinstance(likelihood, NoiseModel) else make_noise_model(likelihood, beta)
        self.device = torch.device(device)
        self.dtype = dtype
        self.noise.to(self.device)

    def sample(
        self,
        psi: Tensor,
        answers: Tensor,
        num_samples: int,
        generator: torch.Generator | None = None,
    ) -> Samples:
        """Draw ``num_samples`` unit-length weight samples from the posterior.

        Args:
            psi: ``n x d`` float feature differences of the answered queries (``n`` may be 0,
                giving the prior: directions uniform on the sphere).
            answers: ``n`` answers in {+1, -1} (any numeric dtype).
            num_samples: ``M >= 1``.
            generator: a torch.Generator (CPU) for every random draw; ``None`` uses a fresh,
                nondeterministically seeded one. The global RNG is never touched; the same seed
                (and the same call history of this sampler) gives identical samples.

        Returns:
            :class:`Samples` with ``samples`` of shape ``M x d`` in the sampler's dtype, on its
            device.
        """
        if not isinstance(psi, Tensor):
            raise TypeError(f"psi must be a torch.Tensor, got {type(psi).__name__}")
        check_matrix(psi, "psi", cols=self.dim)
        check_answers(answers, psi.shape[0])
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be a positive integer, got {num_samples!r}")
        if generator is None:
            generator = torch.Generator()
            generator.seed()
        elif not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        psi = psi.detach().to(self.device, self.dtype)
        answers = answers.detach().to(self.device, self.dtype)
        previous = torch.get_num_threads()
        change = self.num_threads is not None and self.num_threads != previous
        if change:
            torch.set_num_threads(self.num_threads)
        try:
            return self._sample(psi, answers, num_samples, generator)
        finally:
            if change:
                torch.set_num_threads(previous)

    @abstractmethod
    def _sample(self, psi: Tensor, answers: Tensor, num_samples: int, generator: torch.Generator) -> Samples:
        """``psi [n, d]`` and ``answers [n]`` are checked and already on the device, in dtype."""

    # ---- shared helpers --------------------------------------------------------------------

    def log_likelihood(self, W: Tensor, signed_psi: Tensor) -> Tensor:
        """``sum_i log_lik(w . (I_i psi_i))`` for every row of ``W [C, d]`` -> ``C``.

        ``signed_psi [n, d]`` holds ``I_i * psi_i`` (exactly ``(W @ psi.T) * answers`` since
        answers are +-1).
        """
        return self.noise.log_lik(W @ signed_psi.T).sum(-1)

    def device_generator(self, generator: torch.Generator) -> torch.Generator:
        """A generator on the sampler's device, seeded from ``generator`` (advancing it)."""
        seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device))
        return torch.Generator(device=self.device).manual_seed(seed)

    def uniform_ball(self, num: int, generator: torch.Generator) -> Tensor:
        """``num x d`` draws from the uniform distribution on the unit ball (the prior)."""
        z = torch.randn(num, self.dim, generator=generator, device=self.device, dtype=self.dtype)
        r = torch.rand(num, 1, generator=generator, device=self.device, dtype=self.dtype) ** (1.0 / self.dim)
        return z / z.norm(dim=1, keepdim=True).clamp_min(torch.finfo(self.dtype).tiny) * r

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(dim={self.dim}, likelihood={self.noise.name!r}, beta={self.noise.beta})"
        )


def normalise(W: Tensor) -> Tensor:
    """Rows of ``W [..., d]`` scaled to unit length."""
    return W / W.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(W.dtype).tiny)


def make_sampler(
    name: str,
    dim: int,
    likelihood: str | NoiseModel = "paper",
    beta: float = 1.0,
    device: str | torch.device = "cpu",
    **options: Any,
) -> Sampler:
    """A sampler by registry name (``adaptive_metropolis``, ``adaptive_metropolis_chain``,
    ``nuts``); ``options`` are the sampler class's keyword options (an unknown one is an error
    that lists the valid ones)."""
    cls = SAMPLERS.get(name)
    params = inspect.signature(cls.__init__).parameters
    valid = [p for p in params if p not in ("self", "dim", "likelihood", "beta", "device")]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(
            f"unknown option(s) {', '.join(unknown)} for sampler '{name}'; valid: {', '.join(valid)}"
        )
    return cls(dim, likelihood, beta, device=device, **options)
