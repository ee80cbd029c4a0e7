"""Optimal behaviour for a reward: the controls that maximise ``w . phi`` from one initial state.

This is what the paper shows its users after learning (the optimised driving and tossing): the
initial state is fixed (the task's nominal state unless another is given) and only the controls
move.

- Differentiable tasks: multi-start L-BFGS through autograd over the controls, all starts as one
  batch, in the sigmoid box map of :mod:`torchpref.optim` (plus the optimised points snapped onto
  bounds they nearly reach, so LDS gives exactly ``u = sign(w)``). With a pool, its best sides
  (replayed from the initial state) join the random starts.
- Black-box tasks: the best controls among the pool's sides replayed from the initial state (or
  among random controls without a pool), then a capped local search: ``max_iter`` rounds of
  ``num_starts`` Gaussian perturbations of the best point so far, clipped to the bounds, each round
  one batched features call; the step (a fraction of each control's range) grows by 1.5 after a
  round that improved and halves after one that did not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from .checks import check_finite
from .errors import TorchprefTypeError, ValidationError
from .optim import BoxInputs, check_count, maximise_lbfgs, snap_to_bounds

if TYPE_CHECKING:
    from .envs import Task
    from .pool import QueryPool


@dataclass(frozen=True)
class BehaviourResult:
    """The best behaviour found for a reward.

    Attributes:
        inputs: ``[z]`` the full input (the fixed initial state, then the controls).
        features: ``[d]`` its features.
        reward: ``w . features``.
        method: ``"autograd_lbfgs"``, ``"pool_local_search"`` or ``"random_local_search"``.
        seconds: wall-clock time of the call.
    """

    inputs: Tensor
    features: Tensor
    reward: float
    method: str
    seconds: float


class BehaviourModule(nn.Module):
    """``S`` control sequences from one fixed initial state; ``forward() -> S`` rewards.

    Args:
        task: a differentiable task.
        w: ``[d]`` reward weights.
        state: ``[s]`` the initial state.
        init: ``[S, c]`` starting controls inside the bounds.
        low: ``[c]`` lower control bounds.
        high: ``[c]`` upper control bounds.
    """

    def __init__(self, task: Task, w: Tensor, state: Tensor, init: Tensor, low: Tensor, high: Tensor):
        super().__init__()
        self.task = task
        self.register_buffer("w", w)
        self.register_buffer("state", state)
        self.box = BoxInputs(init, low, high)

    def inputs(self, theta: Tensor | None = None) -> Tensor:
        """``S' x z`` full inputs (at ``S' x c`` unconstrained ``theta``; default the parameter)."""
        controls = self.box.map(self.box.theta if theta is None else theta)
        return torch.cat([self.state.expand(controls.shape[0], -1), controls], dim=1)

    def values(self, theta: Tensor) -> Tensor:
        """``S'`` rewards at ``S' x c`` unconstrained parameters."""
        return self.task.features(self.inputs(theta)) @ self.w

    def forward(self) -> Tensor:
        """Rewards ``[S]`` of the current controls."""
        return self.values(self.box.theta)


def optimal_behaviour(
    task: Task,
    w: Tensor,
    *,
    state: Tensor | None = None,
    pool: QueryPool | None = None,
    num_starts: int = 16,
    pool_starts: int = 4,
    max_pool_sides: int = 256,
    generator: torch.Generator | None = None,
    max_iter: int = 100,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device | None = None,
) -> BehaviourResult:
    """The controls that maximise the reward ``w . phi`` from a fixed initial state.

    Args:
        task: a ``torchpref.envs.Task``.
        w: ``[d]`` reward weights (any nonzero scale; the reward is reported for this ``w``).
        state: ``[s]`` initial state inside the state bounds (default ``task.nominal_state``; empty
            for tasks without a state part).
        pool: optional; anything with ``.inputs`` (``[K, 2, z]``). Its sides' controls are
            replayed from ``state``; with ``.features`` (``[K, 2, d]``) the ``max_pool_sides``
            best sides by their stored reward are replayed, otherwise a random subset of that
            many.
        num_starts: random starts (differentiable tasks) or perturbations per round (black-box).
        pool_starts: differentiable tasks: best replayed pool sides added to the starts.
        max_pool_sides: cap on pool sides replayed.
        generator: draws starts, subsets and perturbations (CPU); ``None`` uses a fresh
            ``torch.Generator()`` (fixed default seed).
        max_iter: L-BFGS iterations, or local-search rounds for black-box tasks.
        dtype: floating dtype of the search.
        device: where it runs (default: ``w``'s device).

    Returns:
        A :class:`BehaviourResult` (``inputs`` ``z``, ``features`` ``d``, in ``dtype``).

    Raises:
        ValueError: for ``w`` of the wrong length or all zeros, a state of the wrong length or
            outside the bounds, or bad counts.
    """
    t0 = time.perf_counter()
    if not isinstance(w, Tensor):
        raise TorchprefTypeError(f"w must be a torch.Tensor, got {type(w).__name__}")
    device = w.device if device is None else torch.device(device)
    d, s, z = task.feature_dim, task.state_dim, task.input_dim
    if w.dim() != 1 or w.shape[0] != d:
        raise ValidationError(f"w must have {d} entries for task '{task.name}', got shape {tuple(w.shape)}")
    check_finite(w, "w")
    if not bool((w != 0).any()):
        raise ValidationError("w is all zeros; every behaviour has the same reward")
    num_starts = check_count(num_starts, 16, "num_starts", minimum=1)
    pool_starts = check_count(pool_starts, 4, "pool_starts", minimum=0)
    max_pool_sides = check_count(max_pool_sides, 256, "max_pool_sides", minimum=1)
    max_iter = check_count(max_iter, 100, "max_iter", minimum=1)
    generator = torch.Generator() if generator is None else generator
    w = w.to(dtype=dtype, device=device)
    state = _check_state(task, state, dtype, device)
    low, high = task.bounds(dtype, device)
    c_low, c_high = low[s:], high[s:]

    def full(controls: Tensor) -> Tensor:  # S x c -> S x z
        return torch.cat([state.expand(controls.shape[0], -1), controls], dim=1)

    def rewards(controls: Tensor) -> Tensor:
        with torch.no_grad():
            return task.features(full(controls)) @ w

    random_controls = task.sample_inputs(num_starts, generator=generator, dtype=dtype, device=device)[:, s:]
    sides = None if pool is None else _pool_controls(pool, w, z, s, max_pool_sides, generator, dtype, device)

    if task.differentiable:
        init = random_controls
        if sides is not None and pool_starts > 0:
            side_rewards = rewards(sides)
            init = torch.cat([init, sides[torch.topk(side_rewards, min(pool_starts, len(sides))).indices]])
        module = BehaviourModule(task, w, state, init, c_low, c_high)
        theta, _ = maximise_lbfgs(module.values, module.box.theta, max_iter)
        with torch.no_grad():
            module.box.theta.copy_(theta)
            found = module.box()
        candidates = torch.cat([init, found, snap_to_bounds(found, c_low, c_high)])
        method = "autograd_lbfgs"
    else:
        starts = random_controls if sides is None else sides
        method = "random_local_search" if sides is None else "pool_local_search"
        candidates = _local_search(rewards, starts, c_low, c_high, num_starts, max_iter, generator)[None]

    with torch.no_grad():
        phi = task.features(full(candidates))
    r = phi @ w
    i = int(torch.argmax(r))
    inputs = full(candidates[i : i + 1])[0]
    return BehaviourResult(inputs, phi[i], float(r[i]), method, time.perf_counter() - t0)


def _check_state(task, state: Tensor | None, dtype, device) -> Tensor:
    """The initial state (``s``) checked for length, finiteness and bounds."""
    s = task.state_dim
    if state is None:
        state = task.nominal_state
        if state.numel() != s:
            raise ValidationError(f"task '{task.name}' has no nominal state of length {s}; pass state=")
    if not isinstance(state, Tensor):
        state = torch.as_tensor(state, dtype=dtype)
    if state.dim() != 1 or state.shape[0] != s:
        raise ValidationError(
            f"state must have {s} entries for task '{task.name}', got shape {tuple(state.shape)}"
        )
    if not state.is_floating_point():
        state = state.to(dtype)
    check_finite(state, "state")
    state = state.to(dtype=dtype, device=device)
    low, high = task.bounds(dtype, device)
    outside = (state < low[:s] - 1e-9) | (state > high[:s] + 1e-9)
    if bool(outside.any()):
        j = int(outside.nonzero()[0])
        raise ValidationError(
            f"state entry {j} is {float(state[j]):g}, outside the bounds "
            f"[{float(low[j]):g}, {float(high[j]):g}] of task '{task.name}'"
        )
    return torch.clamp(state, min=low[:s], max=high[:s])


def _pool_controls(pool, w: Tensor, z: int, s: int, cap: int, generator, dtype, device) -> Tensor:
    """``[n, c]`` controls of up to ``cap`` pool sides (the best by stored reward, else random)."""
    inputs = getattr(pool, "inputs", None)
    if not isinstance(inputs, Tensor) or inputs.dim() != 3 or inputs.shape[1:] != (2, z):
        shape = tuple(inputs.shape) if isinstance(inputs, Tensor) else None
        raise ValidationError(f"pool inputs must be a K x 2 x {z} tensor for this task, got {shape}")
    flat = inputs.reshape(-1, z)
    if flat.shape[0] > cap:
        features = getattr(pool, "features", None)
        if isinstance(features, Tensor) and features.shape[:2] == inputs.shape[:2]:
            stored = features.reshape(flat.shape[0], -1).to(dtype=dtype, device=device) @ w
            index = torch.topk(stored, cap).indices.to(flat.device)
        else:
            index = torch.randperm(flat.shape[0], generator=generator)[:cap].to(flat.device)
        flat = flat[index]
    return flat[:, s:].to(dtype=dtype, device=device)


def _local_search(
    rewards, candidates: Tensor, low: Tensor, high: Tensor, population: int, rounds: int, generator
) -> Tensor:
    """Best of ``candidates`` (``[n, c]``) then ``rounds`` of clipped Gaussian perturbations.

    Returns:
        ``c`` the best point evaluated.
    """
    values = rewards(candidates)
    best, best_value = candidates[int(torch.argmax(values))], float(values.max())
    width = high - low
    sigma = 0.1
    for _ in range(rounds):
        noise = torch.randn(population, best.shape[0], generator=generator, dtype=best.dtype).to(best.device)
        trial = torch.clamp(best + sigma * width * noise, min=low, max=high)
        trial_values = rewards(trial)
        j = int(torch.argmax(trial_values))
        if float(trial_values[j]) > best_value:
            best, best_value = trial[j], float(trial_values[j])
            sigma = min(0.5, sigma * 1.5)
        else:
            sigma = max(1e-4, sigma * 0.5)
    return best


__all__ = ["BehaviourModule", "BehaviourResult", "optimal_behaviour"]
