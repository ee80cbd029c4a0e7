"""Driver: a robot car on a three-lane road next to another car (pure torch, differentiable).

The dynamics, the other car's plan and the four features follow the paper's code (Biyik &
Sadigh, CoRL 2018); see ``docs/tasks.md``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from torchpref.errors import ValidationError

from .base import Rollout, Task

DT = 0.1
FRICTION = 1.0
LANE_WIDTH = 0.17
LANE_CENTRES = (-LANE_WIDTH, 0.0, LANE_WIDTH)
FENCES = (-2 * LANE_WIDTH, 2 * LANE_WIDTH)
ROBOT_START = (0.0, -0.3, math.pi / 2, 0.4)
OTHER_START = (LANE_WIDTH, 0.0, math.pi / 2, 0.41)
HORIZON = 50
INTERVALS = 5


def car_step(state: Tensor, control: Tensor, dt: float = DT, friction: float = FRICTION) -> Tensor:
    """One explicit Euler step of the car model (all derivatives from the old state).

    Args:
        state: ``[N, 4]`` cars ``[x, y, heading, speed]``.
        control: ``[N, 2]`` ``[steer, accel]``.
        dt: the time step.
        friction: the speed damping per unit time.

    Returns:
        ``[N, 4]`` next states, same dtype and device as ``state``.
    """
    x, y, h, v = state.unbind(-1)
    steer, accel = control.unbind(-1)
    return torch.stack(
        [
            x + dt * v * torch.cos(h),
            y + dt * v * torch.sin(h),
            h + dt * v * steer,
            v + dt * (accel - v * friction),
        ],
        dim=-1,
    )


def other_car_plan(horizon: int = HORIZON, v0: float = OTHER_START[3]) -> list[tuple[float, float]]:
    """The other car's ``(steer, accel)`` at each of the ``horizon`` steps (the plan in fifths)."""
    fifths = [(0.0, v0), (1.0, v0), (-1.0, v0), (0.0, 1.3 * v0), (0.0, 1.3 * v0)]
    return [fifths[min(4, 5 * t // horizon)] for t in range(horizon)]


class Driver(Task):
    """Robot car driving next to another car that changes lanes.

    Input ``z = 10``: five intervals of ten steps, each ``(steer, accel)`` in ``[-1, 1]``; no
    initial-state part. Recorded states (``S = 8``): ``[robot x, y, heading, speed, other x, y,
    heading, speed]`` after each of the ``T = 50`` steps. The simulation runs in float64 and is
    differentiable end to end.
    """

    name = "driver"
    feature_names = ("staying_in_lane", "keeping_speed", "heading", "collision_avoidance")
    differentiable = True
    version = 1
    horizon = HORIZON

    def __init__(self) -> None:
        super().__init__([], [], [-1.0] * (2 * INTERVALS), [1.0] * (2 * INTERVALS))

    # ---- simulation --------------------------------------------------------------------
    def _simulate(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        """Float64 recorded states: the robot's ``[N, T, 4]`` and the other car's ``[T, 4]``."""
        n, device = inputs.shape[0], inputs.device
        controls = inputs.to(torch.float64).reshape(n, INTERVALS, 2)
        robot = torch.tensor(ROBOT_START, dtype=torch.float64, device=device).expand(n, 4)
        other = torch.tensor(OTHER_START, dtype=torch.float64, device=device)[None]
        plan = torch.tensor(other_car_plan(self.horizon), dtype=torch.float64, device=device)
        per_interval = self.horizon // INTERVALS
        robot_states, other_states = [], []
        for t in range(self.horizon):
            robot = car_step(robot, controls[:, t // per_interval])
            other = car_step(other, plan[t : t + 1])  # the same for every input
            robot_states.append(robot)
            other_states.append(other[0])
        return torch.stack(robot_states, 1), torch.stack(other_states, 0)

    def _rollout(self, inputs: Tensor) -> Rollout:
        robot, other = self._simulate(inputs)
        states = torch.cat([robot, other.expand(robot.shape[0], -1, -1)], dim=2)
        lengths = torch.full((inputs.shape[0],), self.horizon, dtype=torch.int64, device=inputs.device)
        return Rollout(states.to(inputs.dtype), lengths)

    def _features(self, inputs: Tensor) -> Tensor:
        return _car_features(*self._simulate(inputs))

    @staticmethod
    def features_from_states(states: Tensor) -> Tensor:
        """The four features from recorded states.

        Args:
            states: ``[N, T, 8]`` recorded states (robot then other car).

        Returns:
            ``[N, 4]`` features (lane, speed, heading, collision), dtype of ``states``.
        """
        return _car_features(states[..., :4], states[..., 4:])

    # ---- rendering ---------------------------------------------------------------------
    def render(self, inputs: Tensor, max_frames: int = 60, size: tuple[int, int] = (480, 320)) -> np.ndarray:
        """Frames of one trajectory seen from above, the camera following the robot car.

        Args:
            inputs: ``[z]`` one input (10 controls).
            max_frames: most frames returned (the initial state and the recorded states are
                subsampled evenly, first and last kept).
            size: ``(H, W)`` of each frame in pixels.

        Returns:
            ``[F, H, W, 3]`` uint8 frames, ``F <= max_frames``.
        """
        from .render import draw_driver

        inputs = torch.as_tensor(inputs).detach().cpu()
        if inputs.dim() != 1:
            raise ValidationError(
                f"driver render takes one input of shape ({self.input_dim},), got {tuple(inputs.shape)}"
            )
        states = self.rollout(inputs[None].to(torch.float64)).states[0]
        start = torch.tensor(ROBOT_START + OTHER_START, dtype=torch.float64)
        path = torch.cat([start[None], states], 0).numpy()
        return draw_driver(path, max_frames=max_frames, size=size)


def _car_features(robot: Tensor, other: Tensor) -> Tensor:
    """Features from the robot's ``[N, T, 4]`` states and the other car's (broadcastable) ones."""
    xr, yr, hr, vr = robot.unbind(-1)
    xh, yh = other[..., 0], other[..., 1]
    centres = torch.tensor(LANE_CENTRES, dtype=robot.dtype, device=robot.device)
    lane = torch.exp(-30.0 * ((xr[..., None] - centres) ** 2).min(dim=-1).values).mean(1)
    speed = ((vr - 1.0) ** 2).mean(1)
    heading = torch.sin(hr).mean(1)
    collision = torch.exp(-(7.0 * (xr - xh) ** 2 + 3.0 * (yr - yh) ** 2)).mean(1)
    return torch.stack([lane, speed, heading, collision], dim=1)
