"""LDS: the paper's simulator-free task, whose features are the controls themselves.

x' = A x + B u, y = C x + D u with A = B = C = 0 and D = I.
"""

from __future__ import annotations

from torch import Tensor

from torchpref.checks import check_integer

from .base import Rollout, Task


class LDS(Task):
    """Linear dynamical system whose features are its ``dim`` controls in ``[-1, 1]``."""

    name = "lds"
    differentiable = True

    def __init__(self, dim: int = 4):
        check_integer(dim, "lds dim")
        super().__init__([], [], [-1.0] * dim, [1.0] * dim, dim=dim)
        self.feature_names = tuple(f"u{i}" for i in range(dim))

    def _features(self, inputs: Tensor) -> Tensor:
        return inputs.clone()

    def _rollout(self, inputs: Tensor) -> Rollout:
        n = inputs.shape[0]
        return Rollout(inputs[:, None, :], inputs.new_ones(n).long())
