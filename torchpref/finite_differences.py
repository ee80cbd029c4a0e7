"""A task's features with gradients from batched forward differences.

Where a task simulates many inputs in one batched call for about the price of one (the
MountainCar twin) but autograd through its rollout is slow, the gradient of ``features`` can
come from finite differences instead: every input's ``z`` perturbations are simulated together
with the inputs themselves, in one call. :func:`torchpref.optim.synthesize_query` polishes the
surrogate's best candidates this way on such tasks.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .envs.base import Task

STEP = 1e-4  # of each input's range: well above the float32 rounding of the simulators' states


class _ForwardDifferences(torch.autograd.Function):
    """``features(inputs)``, with the Jacobian from forward differences for the backward pass."""

    @staticmethod
    def forward(ctx, inputs: Tensor, task: Task, low: Tensor, high: Tensor, step: float) -> Tensor:
        N, z = inputs.shape
        x = inputs.detach()
        h = (step * (high - low)).expand(N, z)
        h = torch.where(x + h <= high, h, -h)  # step backwards at the upper bound: stay inside
        shifted = x[:, None, :] + torch.diag_embed(h)  # [N, z, z]: row j moves coordinate j
        both = task.features(torch.cat([x, shifted.reshape(N * z, z)]))
        base, moved = both[:N], both[N:].reshape(N, z, -1)
        safe = torch.where(h != 0, h, torch.ones_like(h))  # a zero-width coordinate: no gradient
        jacobian = torch.where((h != 0)[..., None], (moved - base[:, None]) / safe[..., None], 0.0)
        ctx.save_for_backward(jacobian)  # [N, z, d]
        return base.to(inputs.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (jacobian,) = ctx.saved_tensors
        grad_inputs = torch.einsum("nzd,nd->nz", jacobian, grad.to(jacobian.dtype))
        return grad_inputs.to(grad.dtype), None, None, None, None


class FiniteDifferenceTask:
    """The task with differentiable ``features``: what :class:`~torchpref.optim.QueryModule` needs.

    Each differentiable call simulates ``N (z + 1)`` inputs in one batch (the inputs and each
    coordinate moved by ``step`` times its range, backwards at the upper bound); a call without
    gradients simulates the ``N`` inputs alone.

    Args:
        task: the task (its ``features`` batched over rows).
        step: the forward-difference step as a fraction of each input's range.
    """

    differentiable = True

    def __init__(self, task: Task, step: float = STEP):
        self.name, self.task, self.step = task.name, task, float(step)

    def features(self, inputs: Tensor) -> Tensor:
        """``[N, d]`` features of ``[N, z]`` inputs inside the bounds, in their dtype."""
        if not (torch.is_grad_enabled() and inputs.requires_grad):
            return self.task.features(inputs).to(inputs.dtype)
        low, high = self.task.bounds(inputs.dtype, inputs.device)
        return _ForwardDifferences.apply(inputs, self.task, low, high, self.step)
