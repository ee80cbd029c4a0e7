"""Posterior samplers over reward weights on the unit ball (samples returned unit length).

``make_sampler(name, dim, likelihood, beta, device=...)`` builds one by registry name:
``adaptive_metropolis`` (vectorised, warm-started; the default choice),
``adaptive_metropolis_chain`` (the paper's single chain) and ``nuts`` (Pyro NUTS). Each
``sample(psi, answers, M, generator, init=...)`` returns :class:`Samples` whose ``state``
(a :class:`ChainState` of plain tensors) warm-starts the next call as ``init``.
"""

from .adaptive_metropolis import AdaptiveMetropolis, AdaptiveMetropolisChain
from .base import SAMPLERS, ChainState, Sampler, Samples, make_sampler
from .diagnostics import effective_sample_size, r_hat
from .nuts import NUTS

__all__ = [
    "NUTS",
    "SAMPLERS",
    "AdaptiveMetropolis",
    "AdaptiveMetropolisChain",
    "ChainState",
    "Sampler",
    "Samples",
    "effective_sample_size",
    "make_sampler",
    "r_hat",
]
