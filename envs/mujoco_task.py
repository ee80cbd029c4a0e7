"""The plumbing shared by MuJoCo tasks.

Batched rollouts through ``mujoco.rollout`` into features and recorded states.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchpref.checks import check_integer

from . import mujoco_util as mu
from .base import Rollout, Task
from .render import frame_indices


class MujocoTask(Task):
    """A task simulated by MuJoCo.

    Subclasses set ``horizon`` and ``state_width`` (nq + nv), and implement ``_load_model``,
    ``_start_and_control`` and ``features_from_states``.

    Args:
        nthread: threads for ``mujoco.rollout`` (results do not depend on it).
        chunk: trajectories simulated per rollout call (bounds memory).
    """

    horizon: int = 0
    state_width: int = 0

    def __init__(self, *bounds, nthread: int = 1, chunk: int = 256):
        super().__init__(*bounds)
        for value, what in ((nthread, "nthread"), (chunk, "chunk")):
            check_integer(value, f"{self.name} {what}")
        self.nthread, self.chunk = nthread, chunk
        self._model: Any = None

    @property
    def model(self) -> Any:
        """The compiled ``MjModel``, built on first use."""
        if self._model is None:
            self._model = self._load_model()
        return self._model

    def _load_model(self) -> Any:
        raise NotImplementedError

    def _start_and_control(self, inputs: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Initial qpos ``[N, nq]`` and per-step controls ``[N, T, nu]`` (float64)."""
        raise NotImplementedError

    @staticmethod
    def features_from_states(states: np.ndarray) -> np.ndarray:
        """Features ``[N, d]`` from recorded states ``[N, T, state_width]`` (float64)."""
        raise NotImplementedError

    def _camera(self, path: np.ndarray) -> dict:
        """Camera settings for a trajectory's qpos ``path [T + 1, nq]``.

        The keys are ``lookat``, ``distance``, ``azimuth`` and ``elevation``.
        """
        raise NotImplementedError

    def render(
        self, inputs: Tensor, max_frames: int = 60, *, height: int = 240, width: int = 320
    ) -> np.ndarray:
        """Frames of one trajectory, offscreen (``MUJOCO_GL=egl`` or ``osmesa``).

        Args:
            inputs: ``[z]`` one input.
            max_frames: at most this many frames, evenly spaced over the initial state and the
                recorded states (first and last included).
            height: frame height in pixels.
            width: frame width in pixels.

        Returns:
            ``[F, height, width, 3]`` uint8 frames, ``F <= max_frames``.
        """
        inputs = self.check_inputs(torch.as_tensor(inputs).reshape(1, -1))
        qpos0, _ = self._start_and_control(inputs)
        states = self._rollout(inputs).states[0].numpy()
        path = np.concatenate([qpos0, states[:, : qpos0.shape[1]]])
        picked = path[frame_indices(path.shape[0], max_frames)]
        return mu.render_qpos(self.model, picked, self._camera(path), height=height, width=width)

    def _simulate(self, inputs: Tensor):
        qpos, control = self._start_and_control(inputs)
        return mu.rollout_states(self.model, qpos, control, nthread=self.nthread, chunk=self.chunk)

    def _features(self, inputs: Tensor) -> Tensor:
        out = np.empty((inputs.shape[0], self.feature_dim))
        for rows, states in self._simulate(inputs):
            out[rows] = self.features_from_states(states)
        return torch.as_tensor(out, device=inputs.device)

    def _rollout(self, inputs: Tensor) -> Rollout:
        return self._features_and_rollout(inputs, features=False)[1]

    def _features_and_rollout(self, inputs: Tensor, features: bool = True) -> tuple[Tensor, Rollout]:
        n = inputs.shape[0]
        out = np.empty((n, self.horizon, self.state_width))
        phi = np.empty((n, self.feature_dim))
        for rows, states in self._simulate(inputs):
            out[rows] = states
            if features:
                phi[rows] = self.features_from_states(states)
        lengths = torch.full((n,), self.horizon, dtype=torch.int64, device=inputs.device)
        rollout = Rollout(torch.as_tensor(out, device=inputs.device), lengths)
        return torch.as_tensor(phi, device=inputs.device), rollout
