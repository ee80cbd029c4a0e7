"""MCMC diagnostics (effective sample size, R-hat) as plain floats, wrapping ``pyro.ops.stats``.

Pyro is imported inside the functions, so importing this module stays light.
"""

from __future__ import annotations

from types import ModuleType

import torch
from torch import Tensor

from ..errors import MissingDependencyError, TorchprefTypeError, ValidationError


def _pyro_stats() -> ModuleType:
    try:
        import pyro.ops.stats as stats
    except ImportError as err:  # pragma: no cover - pyro is a core dependency
        raise MissingDependencyError(
            'MCMC diagnostics and the NUTS sampler need Pyro; install it with: pip install "pyro-ppl>=1.9"'
        ) from err
    return stats


def _as_chains(samples: Tensor, name: str) -> Tensor:
    if not isinstance(samples, Tensor):
        raise TorchprefTypeError(f"{name} must be a torch.Tensor, got {type(samples).__name__}")
    if samples.dim() == 2:
        samples = samples[None]
    if samples.dim() != 3:
        raise ValidationError(f"{name} must be [T, d] or [C, T, d], got shape {tuple(samples.shape)}")
    # Diagnostics are cheap; float64 on the CPU keeps the FFT autocorrelations accurate.
    return samples.detach().to("cpu", torch.float64)


def effective_sample_size(samples: Tensor) -> float:
    """Effective sample size (Geyer's initial monotone sequence, pooled over chains).

    Args:
        samples: ``[T, d]`` draws of one chain or ``[C, T, d]`` draws of C chains (in step order).

    Returns:
        The minimum over the d coordinates; ``nan`` when there are fewer than 2 draws per chain.
    """
    x = _as_chains(samples, "samples")
    if x.shape[1] < 2:
        return float("nan")
    return float(_pyro_stats().effective_sample_size(x, chain_dim=0, sample_dim=1).min())


def r_hat(chains: Tensor, split: bool = False) -> float:
    """Gelman-Rubin potential scale reduction.

    Args:
        chains: ``[C, T, d]`` draws of ``C >= 2`` chains (``T >= 2``; ``T >= 4`` with split).
        split: split every chain in halves first (``pyro.ops.stats.split_gelman_rubin``).

    Returns:
        The maximum over the d coordinates.
    """
    x = _as_chains(chains, "chains")
    num_chains, num_draws = x.shape[:2]
    min_chains, min_draws = (1, 4) if split else (2, 2)
    if num_chains < min_chains or num_draws < min_draws:
        raise ValidationError(
            f"r_hat needs at least {min_chains} chains of at least {min_draws} draws, "
            f"got {num_chains} chains of {num_draws}"
        )
    stats = _pyro_stats()
    fn = stats.split_gelman_rubin if split else stats.gelman_rubin
    return float(fn(x, chain_dim=0, sample_dim=1).max())
