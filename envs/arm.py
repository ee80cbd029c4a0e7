"""Arm: a 4-joint spatial arm moved along a joint-space path; features of its fingertip path.

Beyond the paper. The kinematics come from ``assets/arm.urdf`` through pytorch-kinematics
(float64), so the features are differentiable end to end with respect to the inputs.
The input is ``[initial joints q0 (4), waypoint 1 (4), ..., waypoint 4 (4)]``; the joint path
goes linearly from ``q0`` through the waypoints, each segment taking 15 of the 60 steps, and
the recorded states are the configurations after each step (``t = 1 .. 60``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchpref.errors import MissingDependencyError

from . import mujoco_util as mu
from .base import Rollout, Task
from .render import frame_indices

HORIZON = 60
WAYPOINTS = 4
JOINTS = ("yaw", "shoulder", "elbow", "wrist")
JOINT_LOW = (-math.pi / 2, -math.pi / 2, -2.0, -2.0)
JOINT_HIGH = (math.pi / 2, math.pi / 2, 2.0, 2.0)
TARGET = (0.5, 0.3, 0.4)  # metres, in the base frame
PATH_SCALE = 5.0  # metres: path length is divided by this
ROUGHNESS_SCALE = 5.0  # per square metre: sum of squared second differences is multiplied by this
TIP = "tip"


def _import_pk() -> Any:
    # pytorch_kinematics imports mujoco, so the headless GL backend is chosen first.
    mu.ensure_gl_backend()
    try:
        import pytorch_kinematics as pk
    except ImportError as err:
        raise MissingDependencyError(
            f"the Arm needs pytorch-kinematics; install it with: {mu.INSTALL_HINT}"
        ) from err
    return pk


def interpolation_weights(horizon: int, waypoints: int, dtype=torch.float64, device=None) -> Tensor:
    """Linear-interpolation matrix ``[T, K + 1]`` from the knots to the recorded states.

    Row ``t - 1`` holds the hat-function weights of step ``t`` at path parameter
    ``s = t K / T``; each row sums to 1.
    """
    s = torch.arange(1, horizon + 1, dtype=dtype, device=device) * (waypoints / horizon)
    knots = torch.arange(waypoints + 1, dtype=dtype, device=device)
    return (1 - (s[:, None] - knots[None, :]).abs()).clamp(min=0)


class Arm(Task):
    """A 4-joint spatial arm (base yaw, then shoulder, elbow, wrist pitch) following a path.

    Input ``z = 20``: initial joints ``q0`` then 4 waypoints, each ``[yaw, shoulder, elbow,
    wrist]`` with yaw and shoulder in ``[-pi/2, pi/2]`` and elbow and wrist in ``[-2, 2]``.
    Features ``d = 4`` of the fingertip positions ``p_1 .. p_60`` (metres, base frame):
    mean height ``mean z``; final distance to the target ``|p_60 - (0.5, 0.3, 0.4)|``;
    path length ``sum |p_{t+1} - p_t| / 5``; roughness ``5 sum |p_{t+1} - 2 p_t + p_{t-1}|^2``.
    Differentiable: gradients flow from the features to the inputs.
    """

    name = "arm"
    pool_chunk = 2000
    feature_names = ("mean_height", "target_distance", "path_length", "roughness")
    differentiable = True
    version = 1

    def __init__(self):
        super().__init__(
            list(JOINT_LOW),
            list(JOINT_HIGH),
            list(JOINT_LOW) * WAYPOINTS,
            list(JOINT_HIGH) * WAYPOINTS,
            [0.0] * len(JOINTS),
        )
        self._chains: dict[str, Any] = {}

    def chain(self, device=None) -> Any:
        """The float64 ``pytorch_kinematics.SerialChain`` from the base to the fingertip."""
        key = str(torch.device(device) if device is not None else torch.device("cpu"))
        if key not in self._chains:
            pk = _import_pk()
            urdf = (mu.ASSETS / "arm.urdf").read_bytes()
            chain = pk.build_serial_chain_from_urdf(urdf, TIP)
            self._chains[key] = chain.to(dtype=torch.float64, device=key)
        return self._chains[key]

    # ---- kinematics ------------------------------------------------------------------------
    def joint_path(self, inputs: Tensor) -> Tensor:
        """Joint configurations after each step.

        Args:
            inputs: ``[N, 20]`` inputs (any float dtype).

        Returns:
            ``[N, 60, 4]`` float64 joint angles on the inputs' device.
        """
        x = inputs.to(torch.float64)
        knots = x.reshape(x.shape[0], WAYPOINTS + 1, len(JOINTS))
        weights = interpolation_weights(HORIZON, WAYPOINTS, device=x.device)
        return torch.einsum("tk,nkj->ntj", weights, knots)

    def fingertip(self, q: Tensor) -> Tensor:
        """Fingertip positions ``... x 3`` (float64, metres) of joint angles ``... x 4``."""
        flat = q.to(torch.float64).reshape(-1, len(JOINTS))
        matrix = self.chain(q.device).forward_kinematics(flat).get_matrix()
        return matrix[:, :3, 3].reshape(*q.shape[:-1], 3)

    @staticmethod
    def features_from_path(tip: Tensor) -> Tensor:
        """Features ``[N, 4]`` of fingertip paths ``[N, T, 3]`` (same dtype, differentiable)."""
        target = torch.tensor(TARGET, dtype=tip.dtype, device=tip.device)
        height = tip[:, :, 2].mean(1)
        distance = torch.linalg.vector_norm(tip[:, -1] - target, dim=1)
        length = torch.linalg.vector_norm(tip[:, 1:] - tip[:, :-1], dim=2).sum(1) / PATH_SCALE
        second = tip[:, 2:] - 2 * tip[:, 1:-1] + tip[:, :-2]
        roughness = ROUGHNESS_SCALE * second.square().sum((1, 2))
        return torch.stack([height, distance, length, roughness], dim=1)

    def _features(self, inputs: Tensor) -> Tensor:
        return self.features_from_path(self.fingertip(self.joint_path(inputs)))

    def _rollout(self, inputs: Tensor) -> Rollout:
        """States ``[N, 60, 7]``: the 4 joint angles then the fingertip position (float64)."""
        q = self.joint_path(inputs)
        states = torch.cat([q, self.fingertip(q)], dim=2)
        lengths = torch.full((q.shape[0],), HORIZON, dtype=torch.int64, device=q.device)
        return Rollout(states, lengths)

    def link_points(self, q: Tensor) -> Tensor:
        """Positions ``[F, 6, 3]`` of the base, the four joints and the fingertip (``q``: ``[F, 4]``)."""
        frames = self.chain(q.device).forward_kinematics(q.to(torch.float64), end_only=False)
        names = ("base", "turret", "upper_arm", "forearm", "hand", TIP)
        return torch.stack([frames[n].get_matrix()[:, :3, 3] for n in names], dim=1)

    # ---- drawing ---------------------------------------------------------------------------
    def render(
        self, inputs: Tensor, max_frames: int = 60, *, height: int = 320, width: int = 320
    ) -> np.ndarray:
        """Frames of one trajectory drawn with matplotlib (Agg).

        They show the arm, the fingertip path so far and the target.

        Args:
            inputs: ``[z]`` one input.
            max_frames: at most this many frames, evenly spaced over the initial configuration
                and the 60 recorded ones (first and last included).
            height: frame height in pixels.
            width: frame width in pixels.

        Returns:
            ``[F, height, width, 3]`` uint8 frames, ``F <= max_frames``.
        """
        try:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure
        except ImportError as err:
            raise MissingDependencyError(
                'drawing the Arm needs matplotlib; install it with: pip install "torchpref[viz]"'
            ) from err
        inputs = self.check_inputs(torch.as_tensor(inputs).reshape(1, -1))
        with torch.no_grad():
            q0 = inputs.to(torch.float64)[:, : len(JOINTS)]
            q = torch.cat([q0, self.joint_path(inputs)[0]]).cpu()
            points = self.link_points(q).numpy()
        tip = points[:, -1]
        picked = frame_indices(q.shape[0], max_frames)

        fig = Figure(figsize=(width / 100, height / 100), dpi=100)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_subplot(projection="3d")
        ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(0, 1.4), xlabel="x", ylabel="y", zlabel="z")
        ax.view_init(elev=25, azim=-60)
        ax.scatter(*TARGET, color="tab:red", marker="*", s=120)
        (links,) = ax.plot([], [], [], "-o", color="tab:blue", lw=4, ms=4)
        (trace,) = ax.plot([], [], [], "-", color="tab:orange", lw=1.5)
        frames = np.empty((len(picked), height, width, 3), dtype=np.uint8)
        for i, t in enumerate(picked):
            links.set_data_3d(points[t, :, 0], points[t, :, 1], points[t, :, 2])
            trace.set_data_3d(tip[: t + 1, 0], tip[: t + 1, 1], tip[: t + 1, 2])
            canvas.draw()
            frames[i] = np.asarray(canvas.buffer_rgba())[:height, :width, :3]
        return frames
