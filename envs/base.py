"""The task interface: bounded inputs in, trajectories and features out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from torchpref.checks import check_finite
from torchpref.errors import TorchprefTypeError, UnsupportedOperationError, ValidationError


@dataclass(frozen=True)
class Rollout:
    """Recorded states of N trajectories.

    Attributes:
        states: ``[N, T, S]`` states after each step, padded with the last state after an
            early end.
        lengths: ``[N]`` number of recorded states of each trajectory (int64).
        actions: ``[N, T, a]`` action of each step, zero after an early end; ``None`` for tasks
            that record no actions.
    """

    states: Tensor
    lengths: Tensor
    actions: Tensor | None = None


class Task(ABC):
    """A task maps one bounded input vector ``[initial state, controls]`` to features.

    Subclasses set ``name``, ``feature_names``, ``differentiable``, ``version`` and the bounds
    (``state_low/high`` of width ``s`` and ``control_low/high`` of width ``c``; ``z = s + c``),
    and implement ``_features`` (and ``_rollout`` / ``render`` where they can).
    """

    name: str = ""
    feature_names: tuple[str, ...] = ()
    differentiable: bool = False
    # False where autograd through the rollout costs more than the features surrogate
    # (torchpref.surrogate): non-batch synthesis then optimises through the surrogate.
    cheap_gradients: bool = True
    # True where the surrogate (polished through autograd when the gradients are cheap) finds
    # as good a query faster than autograd alone (Driver: measured in benchmarks/bench_synthesis.py).
    surrogate_synthesis: bool = False
    version: int = 1
    pool_chunk: int = 10_000  # pairs per pool chunk: smaller for slow simulators (resume granularity)

    def __init__(self, state_low, state_high, control_low, control_high, nominal_state=None, **options):
        def vec(x) -> Tensor:
            return torch.as_tensor(x, dtype=torch.float64).reshape(-1)

        self.state_low, self.state_high = vec(state_low), vec(state_high)
        self.control_low, self.control_high = vec(control_low), vec(control_high)
        self.nominal_state = vec(nominal_state if nominal_state is not None else [])
        self.options: dict[str, Any] = options

    # ---- description -------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        """``s``: width of the initial-state part of one input."""
        return self.state_low.numel()

    @property
    def input_dim(self) -> int:
        """``z``: width of one trajectory's input."""
        return self.state_low.numel() + self.control_low.numel()

    @property
    def feature_dim(self) -> int:
        """``d``: number of features."""
        return len(self.feature_names)

    def bounds(self, dtype: torch.dtype = torch.float64, device=None) -> tuple[Tensor, Tensor]:
        """Lower and upper bounds of one input, each ``z``."""
        low = torch.cat([self.state_low, self.control_low]).to(dtype=dtype, device=device)
        high = torch.cat([self.state_high, self.control_high]).to(dtype=dtype, device=device)
        return low, high

    def spec(self) -> dict[str, Any]:
        """A JSON-able description; pools are refused when loaded for a different spec."""
        low, high = self.bounds()
        return {
            "task": self.name,
            "options": dict(self.options),
            "low": [float(v) for v in low],
            "high": [float(v) for v in high],
            "state_dim": self.state_dim,
            "feature_names": list(self.feature_names),
            "features_version": self.version,
        }

    def __repr__(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options.items())
        return f"{type(self).__name__}({opts})"

    # ---- inputs ------------------------------------------------------------------------
    def sample_inputs(
        self,
        n: int,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device=None,
    ) -> Tensor:
        """``[n, z]`` inputs drawn uniformly inside the bounds (on CPU from ``generator``)."""
        low, high = self.bounds(torch.float64)
        u = torch.rand(n, self.input_dim, generator=generator, dtype=torch.float64)
        return (low + u * (high - low)).to(dtype=dtype, device=device)

    def check_inputs(self, inputs: Tensor, tol: float = 1e-6) -> Tensor:
        """Raise a named error for inputs of the wrong width, non-finite, or out of bounds."""
        if not isinstance(inputs, Tensor):
            got = type(inputs).__name__
            raise TorchprefTypeError(f"{self.name} inputs must be a torch.Tensor, got {got}")
        if inputs.dim() != 2 or inputs.shape[1] != self.input_dim:
            raise ValidationError(
                f"{self.name} inputs must have shape (N, {self.input_dim}), got {tuple(inputs.shape)}"
            )
        check_finite(inputs, f"{self.name} inputs")
        low, high = self.bounds(inputs.dtype, inputs.device)
        below = inputs < low - tol
        above = inputs > high + tol
        if bool((below | above).any()):
            column = int((below | above).any(0).nonzero()[0])
            raise ValidationError(
                f"{self.name} inputs are outside the bounds in column {column} "
                f"(allowed [{float(low[column]):g}, {float(high[column]):g}])"
            )
        return inputs

    # ---- simulation --------------------------------------------------------------------
    def features(self, inputs: Tensor) -> Tensor:
        """Features of each input.

        Args:
            inputs: ``[N, z]`` inputs (initial-state part first, then the controls).

        Returns:
            ``[N, d]`` features in the dtype and on the device of ``inputs``.
        """
        self.check_inputs(inputs)
        return self._features(inputs).to(inputs.dtype)

    @abstractmethod
    def _features(self, inputs: Tensor) -> Tensor: ...

    def rollout(self, inputs: Tensor) -> Rollout:
        """Recorded states of each input's trajectory (``inputs``: ``[N, z]``)."""
        self.check_inputs(inputs)
        return self._rollout(inputs)

    def _rollout(self, inputs: Tensor) -> Rollout:
        raise UnsupportedOperationError(f"task '{self.name}' records no states")

    def features_and_rollout(self, inputs: Tensor) -> tuple[Tensor, Rollout]:
        """Features and recorded states together: what :meth:`features` and :meth:`rollout` give.

        Tasks that get their features from a simulation run it once for both (the black-box
        simulators); the others compute the two separately.

        Args:
            inputs: ``[N, z]`` inputs.

        Returns:
            ``[N, d]`` features in the dtype of ``inputs``, and the :class:`Rollout`.
        """
        self.check_inputs(inputs)
        features, rollout = self._features_and_rollout(inputs)
        return features.to(inputs.dtype), rollout

    def _features_and_rollout(self, inputs: Tensor) -> tuple[Tensor, Rollout]:
        return self._features(inputs), self._rollout(inputs)

    def render(self, inputs: Tensor, max_frames: int = 60):
        """Frames of one trajectory: ``[F, H, W, 3]`` uint8 (``inputs``: ``z``)."""
        raise UnsupportedOperationError(f"task '{self.name}' cannot be rendered")


class FeatureMap(torch.nn.Module):
    """A task's feature map as an ``nn.Module``: ``inputs [N, z] -> features [N, d]``."""

    def __init__(self, task: Task):
        super().__init__()
        self.task = task

    def forward(self, inputs: Tensor) -> Tensor:
        """``features [N, d]`` of ``inputs [N, z]``."""
        return self.task.features(inputs)
