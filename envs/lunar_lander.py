"""LunarLander: Gymnasium's LunarLanderContinuous-v3 with the paper's six features.

Every rollout resets the environment with seed 0 (same terrain, same initial push, same
engine dispersion), then writes the input's initial state on the lander body; see
``docs/tasks.md`` for what differs from the paper's Gym ``LunarLanderContinuous-v2``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from torchpref.errors import MissingDependencyError

from .base import Rollout, Task

GYM_ID = "LunarLanderContinuous-v3"
HORIZON = 200
INTERVALS = 5
SEED = 0
PAD = (10.0, 3.9)  # the paper's hard-coded pad centre, world units
STATE_NAMES = ("angle", "angular_velocity", "vx", "vy", "x", "y")


def _make_env(render_mode: str | None = None):
    try:
        import gymnasium

        return gymnasium.make(GYM_ID, render_mode=render_mode)
    except ImportError as err:
        raise MissingDependencyError(
            f'LunarLander needs gymnasium with Box2D ({err}); install it with: pip install "torchpref[envs]"'
        ) from None
    except Exception as err:  # gymnasium's DependencyNotInstalled for a missing Box2D
        if type(err).__name__ == "DependencyNotInstalled":
            raise MissingDependencyError(
                f'LunarLander needs Box2D ({err}); install it with: pip install "torchpref[envs]"'
            ) from None
        raise


def run_episode(env, row: np.ndarray, frames: list | None = None, keep: set[int] | None = None) -> np.ndarray:
    """Step a LunarLanderContinuous env through one input.

    ``env.reset(seed=0)``, then the lander body's angle, angular velocity and linear velocity
    are set from ``row[:4]``; the ten controls are held for 40 steps each; the episode stops
    on termination (or truncation).

    Args:
        env: a ``LunarLanderContinuous-v3`` environment (wrapped or not).
        row: ``z = 14`` float64 input.
        frames: if given, ``env.render()`` frames are appended for the state indices in
            ``keep`` (0 is the state after the input is written, ``t`` the state after step ``t``).
        keep: state indices to render.

    Returns:
        ``T' x 6`` float64 recorded states ``[angle, angular velocity, vx, vy, x, y]`` of the
        lander body, ``1 <= T' <= 200``.
    """
    per_interval = HORIZON // INTERVALS
    env.reset(seed=SEED)
    lander = env.unwrapped.lander
    lander.angle = float(row[0])
    lander.angularVelocity = float(row[1])
    lander.linearVelocity = (float(row[2]), float(row[3]))
    if frames is not None and 0 in keep:
        frames.append(env.render())
    controls = np.asarray(row[4:], dtype=np.float32).reshape(INTERVALS, 2)
    states = []
    for t in range(HORIZON):
        _, _, terminated, truncated, _ = env.step(controls[t // per_interval])
        lander = env.unwrapped.lander
        velocity, position = lander.linearVelocity, lander.position
        states.append(
            (lander.angle, lander.angularVelocity, velocity[0], velocity[1], position[0], position[1])
        )
        if frames is not None and t + 1 in keep:
            frames.append(env.render())
        if terminated or truncated:
            break
    return np.asarray(states, dtype=np.float64)


class LunarLander(Task):
    """Land on the pad with piecewise-constant main and side engine commands.

    Input ``z = 14``: initial ``[angle in [-0.05, 0.05], angular velocity in [-0.5, 0.5],
    vx in [-4, 4], vy in [-4, 4]]`` written on the lander body after ``reset(seed=0)``, then
    5 intervals x ``(main, lateral)`` in ``[-1, 1]``, each held for 40 of the ``T = 200``
    steps. Recorded states (``S = 6``): the body's ``[angle, angular velocity, vx, vy, x, y]``
    (world units) after each step; the rollout stops when the episode terminates and later
    rows repeat the last state. One environment per task object, created on first use; the
    rollouts run one after the other (a simulator, not differentiable).
    """

    name = "lunar_lander"
    pool_chunk = 500
    feature_names = (
        "mean_angle",
        "final_distance",
        "total_rotation",
        "path_length",
        "final_vertical_velocity",
        "flight_duration",
    )
    differentiable = False
    version = 1
    horizon = HORIZON

    def __init__(self) -> None:
        controls = 2 * INTERVALS
        super().__init__(
            [-0.05, -0.5, -4.0, -4.0], [0.05, 0.5, 4.0, 4.0], [-1.0] * controls, [1.0] * controls,
            nominal_state=[0.0, 0.0, 0.0, 0.0],
        )  # fmt: skip
        self._env = None

    def _environment(self):
        if self._env is None:
            self._env = _make_env()
        return self._env

    def close(self) -> None:
        """Close the environment (a later rollout creates a new one)."""
        if self._env is not None:
            self._env.close()
            self._env = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_env"] = None  # environments are rebuilt in each process
        return state

    # ---- simulation --------------------------------------------------------------------
    def _rollout_float64(self, inputs: Tensor) -> Rollout:
        env = self._environment()
        rows = inputs.detach().cpu().double().numpy()
        states = np.empty((rows.shape[0], HORIZON, len(STATE_NAMES)), dtype=np.float64)
        lengths = np.empty(rows.shape[0], dtype=np.int64)
        for i, row in enumerate(rows):
            recorded = run_episode(env, row)
            lengths[i] = recorded.shape[0]
            states[i, : lengths[i]] = recorded
            states[i, lengths[i] :] = recorded[-1]
        return Rollout(
            torch.from_numpy(states).to(inputs.device), torch.from_numpy(lengths).to(inputs.device)
        )

    def _rollout(self, inputs: Tensor) -> Rollout:
        out = self._rollout_float64(inputs)
        return Rollout(out.states.to(inputs.dtype), out.lengths)

    def _features(self, inputs: Tensor) -> Tensor:
        return self.features_from_states(self._rollout_float64(inputs), self.horizon)

    def _features_and_rollout(self, inputs: Tensor) -> tuple[Tensor, Rollout]:
        out = self._rollout_float64(inputs)
        features = self.features_from_states(out, self.horizon)
        return features, Rollout(out.states.to(inputs.dtype), out.lengths)

    @staticmethod
    def features_from_states(rollout: Rollout, horizon: int = HORIZON) -> Tensor:
        """The paper's six features from recorded states.

        Args:
            rollout: ``states`` ``[N, T, 6]`` ``[angle, angular velocity, vx, vy, x, y]`` (rows
                after ``lengths`` repeat the last state) and ``lengths`` ``N``.
            horizon: ``T`` of the task, for the flight duration.

        Returns:
            ``[N, 6]`` features in the dtype of the states: mean ``arccos(cos(angle))``,
            ``exp(-0.33 |final position - (10, 3.9)|)``, ``|last angle - first angle| / 2 pi``,
            path length / 15, mean vy over the last 5 recorded states / 15, length / T.
        """
        states, lengths = rollout.states, rollout.lengths.to(rollout.states.device)
        n, t_max = states.shape[:2]
        steps = torch.arange(t_max, device=states.device)
        valid = steps < lengths[:, None]
        count = lengths.to(states.dtype)
        angle = states[..., 0]
        mean_angle = (torch.arccos(torch.cos(angle)) * valid).sum(1) / count
        last = states[torch.arange(n, device=states.device), lengths - 1]
        pad = torch.tensor(PAD, dtype=states.dtype, device=states.device)
        final_distance = torch.exp(-0.33 * (last[:, 4:6] - pad).norm(dim=1))
        total_rotation = (last[:, 0] - angle[:, 0]).abs() / (2 * math.pi)
        steps_xy = states[:, 1:, 4:6] - states[:, :-1, 4:6]
        path_length = (steps_xy.norm(dim=2) * valid[:, 1:]).sum(1) / 15.0
        tail = valid & (steps >= (lengths - 5)[:, None])
        final_vy = (states[..., 3] * tail).sum(1) / tail.sum(1).to(states.dtype) / 15.0
        duration = count / horizon
        return torch.stack(
            [mean_angle, final_distance, total_rotation, path_length, final_vy, duration], dim=1
        )

    # ---- rendering ---------------------------------------------------------------------
    def render(self, inputs: Tensor, max_frames: int = 60) -> np.ndarray:
        """Frames of one trajectory from Gymnasium's own ``rgb_array`` renderer (a replay).

        Args:
            inputs: ``[z]`` one input.
            max_frames: most frames (initial state and recorded states, evenly subsampled).

        Returns:
            ``[F, 400, 600, 3]`` uint8 frames.
        """
        from .render import replay_frames

        return replay_frames(self, inputs, lambda: _make_env("rgb_array"), run_episode, max_frames)
