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


def _as_batches(chains: Tensor, name: str) -> Tensor:
    if not isinstance(chains, Tensor):
        raise TorchprefTypeError(f"{name} must be a torch.Tensor, got {type(chains).__name__}")
    if chains.dim() != 4:
        raise ValidationError(f"{name} must be [P, C, T, d], got shape {tuple(chains.shape)}")
    return chains.detach().to("cpu", torch.float64)


def effective_sample_sizes(chains: Tensor) -> Tensor:
    """:func:`effective_sample_size` of each of ``P`` participants' chains, in one call.

    Args:
        chains: ``[P, C, T, d]`` draws (``C`` chains of ``T`` draws per participant).

    Returns:
        ``[P]`` float64 (CPU): the minimum over the d coordinates; ``nan`` when ``T < 2``.
    """
    x = _as_batches(chains, "chains")
    if x.shape[2] < 2:
        return torch.full(x.shape[:1], float("nan"), dtype=torch.float64)
    return _pyro_stats().effective_sample_size(x, chain_dim=1, sample_dim=2).amin(-1)


def r_hats(chains: Tensor) -> Tensor:
    """:func:`r_hat` (not split) of each of ``P`` participants' chains, in one call.

    Args:
        chains: ``[P, C, T, d]`` draws, ``C >= 2`` and ``T >= 2``.

    Returns:
        ``[P]`` float64 (CPU): the maximum over the d coordinates.
    """
    x = _as_batches(chains, "chains")
    if x.shape[1] < 2 or x.shape[2] < 2:
        raise ValidationError(
            f"r_hat needs at least 2 chains of at least 2 draws, got {x.shape[1]} chains of {x.shape[2]}"
        )
    return _pyro_stats().gelman_rubin(x, chain_dim=1, sample_dim=2).amax(-1)
