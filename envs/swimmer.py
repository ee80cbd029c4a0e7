"""Swimmer: Gymnasium's three-link MuJoCo swimmer (v5 asset, contacts off), 420 physics steps.

The input is ``[3 initial angles, 12 intervals x 2 actions]``; each action is held for 35
steps of 0.01 s. Features come from the planar position of the front body (the slider joints
``slider1``, ``slider2``): final x, final y and the distance travelled.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from torchpref.errors import MissingDependencyError

from . import mujoco_util as mu
from .mujoco_task import MujocoTask

HORIZON = 420
INTERVALS = 12
STEPS_PER_INTERVAL = HORIZON // INTERVALS  # 35


def swimmer_asset() -> Path:
    """Path of Gymnasium's installed Swimmer model (``envs/mujoco/assets/swimmer.xml``).

    Found without importing Gymnasium.

    Raises:
        ImportError: when Gymnasium is not installed, naming the extra.
    """
    spec = importlib.util.find_spec("gymnasium")
    if spec is None or not spec.submodule_search_locations:
        raise MissingDependencyError(
            f"the Swimmer needs Gymnasium's swimmer model; install it with: {mu.INSTALL_HINT}"
        )
    path = Path(next(iter(spec.submodule_search_locations))) / "envs" / "mujoco" / "assets" / "swimmer.xml"
    if not path.is_file():
        raise FileNotFoundError(f"the Swimmer model is missing from the Gymnasium install: {path}")
    return path


class Swimmer(MujocoTask):
    """The paper's Swimmer at physics-step resolution (not frame-skip).

    Input ``z = 27``: ``[rot, rot2, rot3]`` initial angles in ``[-pi/2, pi/2]`` (qpos of
    ``free_body_rot``, ``motor1_rot``, ``motor2_rot``; the sliders start at 0) followed by
    12 intervals x 2 motor actions in ``[-1, 1]`` (interval-major).
    Features ``d = 3``: final x, final y, and the path length of the front body in the plane
    (sum of the 419 step lengths between the 420 recorded states).

    Args:
        nthread: threads for ``mujoco.rollout`` (results do not depend on it).
        chunk: trajectories simulated per rollout call (bounds memory).
    """

    name = "swimmer"
    pool_chunk = 500
    feature_names = ("final_x", "final_y", "distance")
    differentiable = False
    version = 1
    horizon = HORIZON
    state_width = 10  # qpos (x, y, 3 angles) then qvel

    def __init__(self, nthread: int = 1, chunk: int = 256):
        half = math.pi / 2
        bounds = ([-half] * 3, [half] * 3, [-1.0] * (2 * INTERVALS), [1.0] * (2 * INTERVALS), [0.0, 0.0, 0.0])
        super().__init__(*bounds, nthread=nthread, chunk=chunk)

    def _load_model(self) -> Any:
        """Gymnasium's asset, contacts disabled."""
        return mu.load_model(swimmer_asset(), disable_contacts=True, task="the Swimmer")

    # qpos = [slider1 (x), slider2 (y), free_body_rot, motor1_rot, motor2_rot]
    def _start_and_control(self, inputs: Tensor) -> tuple[np.ndarray, np.ndarray]:
        x = mu.as_numpy64(inputs)
        qpos = np.zeros((x.shape[0], 5))
        qpos[:, 2:5] = x[:, :3]
        actions = x[:, 3:].reshape(-1, INTERVALS, 2)
        return qpos, mu.piecewise_constant(actions, STEPS_PER_INTERVAL)

    @staticmethod
    def features_from_states(states: np.ndarray) -> np.ndarray:
        """Features from recorded states.

        Args:
            states: ``[N, T, S]`` recorded states whose first two columns are the slider
                positions (x, y).

        Returns:
            ``[N, 3]`` float64 ``[final x, final y, path length]``.
        """
        xy = states[:, :, :2]
        steps = np.linalg.norm(np.diff(xy, axis=1), axis=2)
        return np.concatenate([xy[:, -1], steps.sum(1, keepdims=True)], axis=1)

    def _camera(self, path: np.ndarray) -> dict:
        """Seen from above, fixed on the path's centre."""
        centre = path[:, :2].mean(0)
        return {"lookat": [centre[0], centre[1], 0.0], "distance": 5.5, "azimuth": 90.0, "elevation": -60.0}
