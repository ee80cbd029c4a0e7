"""Posterior samplers over reward weights on the unit ball (samples returned unit length).

``make_sampler(name, dim, likelihood, beta, device=...)`` builds one by registry name:
``adaptive_metropolis`` (vectorised, warm-started; the default choice),
``adaptive_metropolis_chain`` (the paper's single chain) and ``nuts`` (Pyro NUTS). Each
``sample(psi, answers, M, generator, init=...)`` returns :class:`Samples` whose ``state``
(a :class:`ChainState` of plain tensors) warm-starts the next call as ``init``;
``sample_many(data, M, generators, inits)`` draws for ``P`` participants at once (batched for
``adaptive_metropolis``) and :func:`stack_samples` stacks them to ``[P, M, d]``.
"""

from .adaptive_metropolis import AdaptiveMetropolis, AdaptiveMetropolisChain
from .base import SAMPLERS, Sampler, make_sampler
from .diagnostics import effective_sample_size, r_hat
from .nuts import NUTS
from .samples import ChainState, Samples, stack_samples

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
    "stack_samples",
]
