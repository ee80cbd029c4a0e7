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
from .render import frame_indices, need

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
    surrogate_synthesis = True  # the polished surrogate: ~3x quicker than autograd, same queries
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


# ---- drawing ----------------------------------------------------------------------------
CAR_LENGTH, CAR_WIDTH = 0.12, 0.06


def _car_corners(x: float, y: float, h: float) -> np.ndarray:
    """``[5, 2]`` outline of a car (a rectangle with a pointed nose) centred at ``(x, y)``."""
    half_l, half_w = CAR_LENGTH / 2, CAR_WIDTH / 2
    local = np.array(
        [
            [-half_l, -half_w],
            [0.6 * half_l, -half_w],
            [half_l, 0.0],
            [0.6 * half_l, half_w],
            [-half_l, half_w],
        ]
    )
    c, s = math.cos(h), math.sin(h)
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _camera(robot_y: float, other_y: float, half_h: float, margin: float = 0.2) -> tuple[float, float]:
    """``(centre y, zoom)`` of a frame: the robot low in the picture, zoomed out to keep the other car.

    The view is ``2 half_h`` high at zoom 1 with the robot 0.4 ``half_h`` below its centre; when
    the other car would leave it (``margin`` from the edge), the view widens about both cars.
    """
    cy = robot_y + 0.4 * half_h
    if abs(other_y - cy) + margin <= half_h:
        return cy, 1.0
    lo, hi = min(robot_y, other_y) - margin, max(robot_y, other_y) + margin
    return (lo + hi) / 2, max(1.0, (hi - lo) / (2 * half_h))


def draw_driver(path: np.ndarray, max_frames: int = 60, size: tuple[int, int] = (480, 320)) -> np.ndarray:
    """Draw the Driver scene from above with matplotlib (Agg, no display).

    Args:
        path: ``[T + 1, 8]`` states ``[robot x, y, heading, speed, other x, y, heading, speed]``,
            the initial state first.
        max_frames: most frames returned.
        size: ``(H, W)`` pixels of each frame.

    Returns:
        ``[F, H, W, 3]`` uint8 frames; the camera follows the robot (orange) and widens to keep
        the other car (white) in the picture; both leave a trail.
    """
    need("matplotlib", "viz")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon, Rectangle

    path = np.asarray(path, dtype=np.float64)
    height, width = size
    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    ax.set_facecolor("#4a8c3a")  # grass
    fig.set_facecolor("#4a8c3a")
    half_w = 0.5
    half_h = half_w * height / width
    most = max(_camera(path[i, 1], path[i, 5], half_h)[1] for i in range(path.shape[0]))
    ylo, yhi = path[:, [1, 5]].min() - 2 * half_h * most, path[:, [1, 5]].max() + 2 * half_h * most
    ax.add_patch(Rectangle((FENCES[0], ylo), FENCES[1] - FENCES[0], yhi - ylo, color="#555555", zorder=0))
    for edge in (LANE_CENTRES[0] - LANE_WIDTH / 2, LANE_CENTRES[-1] + LANE_WIDTH / 2):
        ax.plot([edge, edge], [ylo, yhi], color="white", lw=2, zorder=1)
    for c0, c1 in zip(LANE_CENTRES[:-1], LANE_CENTRES[1:]):
        mid = (c0 + c1) / 2
        ax.plot([mid, mid], [ylo, yhi], color="white", lw=1.5, ls=(0, (6, 6)), zorder=1)
    for fence in FENCES:
        ax.plot([fence, fence], [ylo, yhi], color="#c8c8c8", lw=4, zorder=1)
    (trail_r,) = ax.plot([], [], color="#ff8c00", lw=2, alpha=0.8, zorder=2)
    (trail_h,) = ax.plot([], [], color="white", lw=2, alpha=0.8, zorder=2)
    car_r = Polygon(_car_corners(*path[0, :3]), closed=True, fc="#ff8c00", ec="black", lw=1, zorder=3)
    car_h = Polygon(_car_corners(*path[0, 4:7]), closed=True, fc="white", ec="black", lw=1, zorder=3)
    ax.add_patch(car_r)
    ax.add_patch(car_h)
    text = ax.text(
        0.03,
        0.97,
        "",
        transform=ax.transAxes,
        va="top",
        ha="left",
        color="white",
        fontsize=9,
        bbox={"facecolor": "black", "alpha": 0.5, "pad": 2, "lw": 0},
    )
    frames = []
    for i in frame_indices(path.shape[0], max_frames):
        trail_r.set_data(path[: i + 1, 0], path[: i + 1, 1])
        trail_h.set_data(path[: i + 1, 4], path[: i + 1, 5])
        car_r.set_xy(_car_corners(*path[i, :3]))
        car_h.set_xy(_car_corners(*path[i, 4:7]))
        text.set_text(f"t = {i}  v = {path[i, 3]:.2f}")
        cy, zoom = _camera(path[i, 1], path[i, 5], half_h)
        ax.set_xlim(-half_w * zoom, half_w * zoom)
        ax.set_ylim(cy - half_h * zoom, cy + half_h * zoom)
        canvas.draw()
        rgba = np.asarray(canvas.buffer_rgba())
        frames.append(rgba[..., :3].copy())
    return np.stack(frames)
