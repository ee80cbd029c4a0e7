"""A differentiable stand-in for a simulator's features, fitted to trajectories already simulated.

Non-batch synthesis needs the gradient of the objective with respect to both sides' inputs. A
black-box simulator has none (the paper's code takes finite differences: ``2 z + 1`` rollouts per
gradient), and autograd through a long differentiable rollout can cost more still. A small
network ``inputs -> features`` fitted once to the pool's own trajectories gives cheap gradients;
:func:`torchpref.optim.synthesize_query` (``gradient="surrogate"``) optimises through it and then
simulates the candidates for real, so the query that is asked, its features and its objective
value are exact. The surrogate only has to point the search the right way.

A pool whose trajectories are few (``pairs_from`` pools pair a few hundred of them) is topped up
with random inputs simulated once, so that every input dimension is covered.
"""

from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from .adam import Adam
from .checks import check_finite
from .errors import ValidationError
from .maximise import to_unit

if TYPE_CHECKING:
    from .envs import Task
    from .pool import QueryPool

MIN_TRAJECTORIES = 2048  # simulated when the pool has fewer distinct trajectories
MAX_TRAJECTORIES = 8192  # a random subset of larger pools (more barely changes the fit)
HIDDEN = 64
STEPS = 1000

_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # pool -> {task key: surrogate}


class FeatureSurrogate(nn.Module):
    """``features(inputs)`` of one task approximated by a two-hidden-layer network.

    The inputs are mapped to the unit box and the outputs standardised, so one learning rate
    fits every task; the network is smooth (SiLU), as L-BFGS needs.

    Args:
        low: ``[z]`` lower bounds of the task's inputs.
        high: ``[z]`` upper bounds.
        mean: ``[d]`` the training features' mean.
        std: ``[d]`` their standard deviation (positive).
        hidden: width of both hidden layers.
    """

    def __init__(self, low: Tensor, high: Tensor, mean: Tensor, std: Tensor, hidden: int = HIDDEN):
        super().__init__()
        z, d = low.numel(), mean.numel()
        self.register_buffer("low", low.double())
        self.register_buffer("high", high.double())
        self.register_buffer("mean", mean.double())
        self.register_buffer("std", std.double())
        self.net = nn.Sequential(
            nn.Linear(z, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, d)
        ).double()
        self.r2: list[float] = []  # held-out R^2 per feature, set by fit_surrogate

    def net_inputs(self, inputs: Tensor) -> Tensor:
        """``[N, z]`` inputs mapped into ``[-1, 1]`` (a zero-width coordinate to 0), float64."""
        return 2 * to_unit(inputs.to(self.low.dtype), self.low, self.high) - 1

    def standardised(self, inputs: Tensor) -> Tensor:
        """``[N, d]`` standardised feature predictions for ``[N, z]`` inputs."""
        return self.net(self.net_inputs(inputs))

    def features(self, inputs: Tensor) -> Tensor:
        """``[N, d]`` predicted features of ``[N, z]`` inputs, in their dtype (differentiable)."""
        return (self.standardised(inputs) * self.std + self.mean).to(inputs.dtype)


class SurrogateTask:
    """The task seen through its surrogate: what :class:`~torchpref.optim.QueryModule` needs."""

    differentiable = True

    def __init__(self, task: Task, surrogate: FeatureSurrogate):
        self.name, self.surrogate = task.name, surrogate

    def features(self, inputs: Tensor) -> Tensor:
        """``[N, d]`` predicted features of ``[N, z]`` inputs (differentiable)."""
        return self.surrogate.features(inputs)


def fit_surrogate(
    task: Task,
    inputs: Tensor,
    features: Tensor,
    *,
    hidden: int = HIDDEN,
    steps: int = STEPS,
    seed: int = 0,
) -> FeatureSurrogate:
    """Fit a :class:`FeatureSurrogate` to simulated ``(inputs, features)`` pairs.

    Full-batch Adam (float32) on the standardised squared error with a cosine learning rate, on
    all rows but a tenth (at most 500) held out to report each feature's R^2 (``surrogate.r2``).

    Args:
        task: the task the rows come from (its bounds).
        inputs: ``[n, z]`` inputs inside the task's bounds (n >= 20).
        features: ``[n, d]`` their simulated features, finite.
        hidden: width of the hidden layers.
        steps: Adam steps.
        seed: the initialisation's seed (same seed, same surrogate).

    Returns:
        The fitted surrogate, float64, in evaluation mode, on CPU.
    """
    if inputs.dim() != 2 or inputs.shape[1] != task.input_dim:
        raise ValidationError(f"surrogate inputs must be n x {task.input_dim}, got {tuple(inputs.shape)}")
    if features.shape != (inputs.shape[0], task.feature_dim):
        raise ValidationError(
            f"surrogate features must be {inputs.shape[0]} x {task.feature_dim}, got {tuple(features.shape)}"
        )
    if inputs.shape[0] < 20:
        raise ValidationError(f"a surrogate needs at least 20 trajectories, got {inputs.shape[0]}")
    check_finite(features, "surrogate features")
    x, y = inputs.detach().double().cpu(), features.detach().double().cpu()
    n = x.shape[0]
    held = min(500, n // 10)
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    test, train = order[:held], order[held:]
    surrogate = _fit(task, x[train], y[train], hidden, steps, seed)
    with torch.no_grad():
        error = (surrogate.features(x[test]) - y[test]).pow(2).mean(0)
        spread = y[test].var(0, unbiased=False).clamp_min(1e-12)
    surrogate.r2 = [round(float(v), 4) for v in 1 - error / spread]
    return surrogate


def _fit(task: Task, x: Tensor, y: Tensor, hidden: int, steps: int, seed: int) -> FeatureSurrogate:
    low, high = task.bounds(torch.float64)
    mean, std = y.mean(0), y.std(0).clamp_min(1e-8)
    with torch.random.fork_rng(devices=[]):  # the initialisation; the caller's stream is kept
        torch.manual_seed(seed)
        surrogate = FeatureSurrogate(low, high, mean, std, hidden)
    net = surrogate.net.float()
    u = surrogate.net_inputs(x).float()
    target = ((y - mean) / std).float()
    optimiser = Adam(list(net.parameters()), lr=3e-3)
    for step in range(steps):
        optimiser.set_lr(3e-3 * 0.5 * (1 + math.cos(math.pi * step / steps)))
        optimiser.zero_grad()
        loss = (net(u) - target).pow(2).mean()
        loss.backward()
        optimiser.step()
    surrogate.net.double()
    return surrogate.eval().requires_grad_(False)


def training_rows(
    task: Task,
    pool: QueryPool | None = None,
    *,
    minimum: int = MIN_TRAJECTORIES,
    maximum: int = MAX_TRAJECTORIES,
    seed: int = 0,
) -> tuple[Tensor, Tensor]:
    """``(inputs [n, z], features [n, d])`` float64 to fit a surrogate on.

    The pool's distinct trajectories (a random ``maximum`` of them when there are more), topped
    up to ``minimum`` with random inputs simulated now (seeded by ``seed``).
    """
    z, d = task.input_dim, task.feature_dim
    x, y = torch.zeros(0, z, dtype=torch.float64), torch.zeros(0, d, dtype=torch.float64)
    if pool is not None and getattr(pool, "inputs", None) is not None:
        x = pool.inputs.reshape(-1, z).double().cpu()
        y = pool.features.reshape(-1, d).double().cpu()
        x, first = _distinct_rows(x)
        y = y[first]
    generator = torch.Generator().manual_seed(seed)
    if x.shape[0] > maximum:
        keep = torch.randperm(x.shape[0], generator=generator)[:maximum]
        x, y = x[keep], y[keep]
    if x.shape[0] < minimum:
        extra = task.sample_inputs(minimum - x.shape[0], generator=generator, dtype=torch.float64)
        x, y = torch.cat([x, extra]), torch.cat([y, task.features(extra).double()])
    return x, y


def _distinct_rows(x: Tensor) -> tuple[Tensor, Tensor]:
    """The distinct rows of ``x [n, z]`` and the index of each one's first occurrence."""
    rows, inverse = torch.unique(x, dim=0, return_inverse=True)
    first = torch.full((rows.shape[0],), x.shape[0], dtype=torch.long)
    first.scatter_reduce_(0, inverse, torch.arange(x.shape[0]), reduce="amin")
    return x[first], first


def surrogate_for(task: Task, pool: QueryPool | None = None, *, seed: int = 0) -> FeatureSurrogate:
    """The surrogate of ``task`` fitted to ``pool``'s trajectories, fitted once per pool and task.

    Args:
        task: the task.
        pool: a :class:`~torchpref.pool.QueryPool` (or anything with ``.inputs [K, 2, z]`` and
            ``.features [K, 2, d]``), or None to fit on random inputs simulated now.
        seed: the fit's seed.

    Returns:
        The cached surrogate (later calls with the same pool object and task return it).
    """
    key = (task.name, task.input_dim, task.feature_dim, seed)
    if pool is None:
        return fit_surrogate(task, *training_rows(task, None, seed=seed), seed=seed)
    per_pool = _cache.setdefault(pool, {})
    if key not in per_pool:
        per_pool[key] = fit_surrogate(task, *training_rows(task, pool, seed=seed), seed=seed)
    return per_pool[key]


__all__ = ["FeatureSurrogate", "SurrogateTask", "fit_surrogate", "surrogate_for", "training_rows"]
