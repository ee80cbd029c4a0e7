"""Tosser: a wall-mounted hand (slide + hinge) flicks a capsule towards two baskets.

The model is ``assets/tosser.xml``, written from the parameter table of the task definition.
The input is ``[5 initial qpos, a1, a2 (steps 150-174), a1, a2 (steps 175-199)]``, zero
control at every other step; 1000 steps of 0.002 s are recorded and the features use the
recorded states 200 to 999.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from torch import Tensor

from . import mujoco_util as mu
from .mujoco_task import MujocoTask

HORIZON = 1000
FIRST_PUSH = (150, 175)  # 0-based steps [start, stop) holding the first action
SECOND_PUSH = (175, 200)
FEATURE_START = 200  # features use the recorded states 200 .. 999
# qpos columns
WR_JS, WR_JR, BALLZ, BALLY, BALLX = range(5)
# basket centres in the object's joint coordinates (y relative to the object's start body y)
BASKET_Y = (-0.9, -1.4)
BASKET_Z = -0.85


class Tosser(MujocoTask):
    """The paper's Tosser.

    Input ``z = 9``: initial qpos ``[wr_js in [-0.2, 0.2], wr_jr in [-0.785, 0.785],
    ballz in [-0.1, 0.1], bally in [-0.1, -0.07], ballx in [-1.5, 1.5]]`` (zero velocities),
    then ``[a1, a2]`` held at steps 150-174 and ``[a1, a2]`` held at steps 175-199, each in
    ``[-1, 1]`` (a1 drives the slide, a2 the hinge, gear 35).
    Features ``d = 4`` over the recorded states 200..999 (object joint coordinates):
    horizontal range ``-min y``; maximum altitude ``max z``; flips ``sum |d angle| / (2 pi)``;
    closeness to the nearest basket at the end
    ``exp(-3 |(min(|y + 0.9|, |y + 1.4|), z + 0.85)|)``.

    Args:
        nthread: threads for ``mujoco.rollout`` (results do not depend on it).
        chunk: trajectories simulated per rollout call (bounds memory).
    """

    name = "tosser"
    pool_chunk = 500
    feature_names = ("horizontal_range", "max_altitude", "flips", "basket_closeness")
    differentiable = False
    version = 1
    horizon = HORIZON
    state_width = 10  # qpos [wr_js, wr_jr, ballz, bally, ballx] then qvel

    def __init__(self, nthread: int = 1, chunk: int = 128):
        low, high = [-0.2, -0.785, -0.1, -0.1, -1.5], [0.2, 0.785, 0.1, -0.07, 1.5]
        nominal = [0.0, 0.0, 0.0, -0.085, 0.0]
        super().__init__(low, high, [-1.0] * 4, [1.0] * 4, nominal, nthread=nthread, chunk=chunk)

    def _load_model(self) -> Any:
        return mu.load_model(mu.ASSETS / "tosser.xml", task="the Tosser")

    @staticmethod
    def controls(inputs: np.ndarray) -> np.ndarray:
        """Per-step controls ``[N, 1000, 2]`` from inputs ``[N, 9]`` (float64)."""
        control = np.zeros((inputs.shape[0], HORIZON, 2))
        control[:, FIRST_PUSH[0] : FIRST_PUSH[1]] = inputs[:, None, 5:7]
        control[:, SECOND_PUSH[0] : SECOND_PUSH[1]] = inputs[:, None, 7:9]
        return control

    def _start_and_control(self, inputs: Tensor) -> tuple[np.ndarray, np.ndarray]:
        x = mu.as_numpy64(inputs)
        return x[:, :5], self.controls(x)

    @staticmethod
    def features_from_states(states: np.ndarray) -> np.ndarray:
        """Features from recorded states.

        Args:
            states: ``[N, 1000, S]`` recorded states whose first five columns are the qpos
                ``[wr_js, wr_jr, ballz, bally, ballx]``.

        Returns:
            ``[N, 4]`` float64 features.
        """
        late = states[:, FEATURE_START:]
        z, y, angle = late[:, :, BALLZ], late[:, :, BALLY], late[:, :, BALLX]
        y_end, z_end = y[:, -1], z[:, -1]
        dy = np.minimum(np.abs(y_end - BASKET_Y[0]), np.abs(y_end - BASKET_Y[1]))
        closeness = np.exp(-3.0 * np.hypot(dy, z_end - BASKET_Z))
        flips = np.abs(np.diff(angle, axis=1)).sum(1) / (2 * math.pi)
        return np.stack([-y.min(1), z.max(1), flips, closeness], axis=1)

    def _camera(self, path: np.ndarray) -> dict:
        """Seen from the side: the hand on the right, the baskets on the left."""
        return {"lookat": [0.0, -0.75, 0.5], "distance": 2.6, "azimuth": 180.0, "elevation": -10.0}
