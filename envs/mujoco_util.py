"""Shared MuJoCo helpers for the Swimmer and the Tosser.

Lazy import, batched open-loop rollouts through ``mujoco.rollout`` and offscreen rendering.

Nothing here imports MuJoCo at module import time; :func:`import_mujoco` does, after it has
chosen a headless OpenGL backend (``MUJOCO_GL=egl``, or ``osmesa`` where only OSMesa is
installed, unless the variable is already set).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchpref.checks import check_integer
from torchpref.errors import MissingDependencyError, ValidationError

ASSETS = Path(__file__).resolve().parent / "assets"
INSTALL_HINT = 'pip install "torchpref[envs]"'


# headless OpenGL backends MuJoCo can use on Linux, best first, with the library each loads
HEADLESS_BACKENDS = (("egl", "EGL"), ("osmesa", "OSMesa"))


def headless_backend(find_library: Any = None) -> str | None:
    """The first headless backend of ``HEADLESS_BACKENDS`` whose library this machine has.

    ``None`` off Linux (macOS and Windows render offscreen with their own backends) or when
    neither library is installed.

    Args:
        find_library: ``name -> path or None`` (default ``ctypes.util.find_library``).
    """
    if not sys.platform.startswith("linux"):
        return None
    if find_library is None:
        from ctypes.util import find_library
    for backend, library in HEADLESS_BACKENDS:
        if find_library(library):
            return backend
    return None


def ensure_gl_backend(default: str | None = None) -> str:
    """Choose MuJoCo's OpenGL backend before ``mujoco`` is first imported.

    MuJoCo reads ``MUJOCO_GL`` once, when it is imported; unset, it means GLFW, which needs a
    display. When the variable is unset this sets it to ``default``, else to ``egl`` or
    ``osmesa``, whichever library is installed (:func:`headless_backend`), and returns the
    value in use. After ``mujoco`` has been imported, the variable is left alone.
    """
    if "mujoco" not in sys.modules and not os.environ.get("MUJOCO_GL"):
        backend = default or headless_backend()
        if backend:
            os.environ["MUJOCO_GL"] = backend
    return os.environ.get("MUJOCO_GL", "")


def import_mujoco(task: str = "this task") -> Any:
    """Import and return the ``mujoco`` module (headless backend chosen first).

    Raises:
        ImportError: when MuJoCo is not installed, naming the extra that installs it.
    """
    ensure_gl_backend()
    try:
        import mujoco
    except ImportError as err:
        raise MissingDependencyError(f"{task} needs MuJoCo; install it with: {INSTALL_HINT}") from err
    return mujoco


def load_model(path: str | Path, disable_contacts: bool = False, task: str = "this task") -> Any:
    """Compile an MJCF file into an ``MjModel``.

    Args:
        path: the MJCF file.
        disable_contacts: switch off collision detection (``<flag contact="disable"/>``).
        task: the task's name, used in error messages.
    """
    mujoco = import_mujoco(task)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{task}: model file {path} does not exist")
    model = mujoco.MjModel.from_xml_path(str(path))
    if disable_contacts:
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return model


def initial_states(model: Any, qpos: np.ndarray) -> np.ndarray:
    """Full physics states (MuJoCo's ``mjSTATE_FULLPHYSICS``) at rest at the given positions.

    Args:
        model: the ``MjModel``.
        qpos: ``[N, nq]`` joint positions (float64); velocities, time and actuator states zero.

    Returns:
        ``[N, nstate]`` float64 states for ``mujoco.rollout``.
    """
    mujoco = import_mujoco()
    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    template = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, template, spec)
    states = np.repeat(template[None], qpos.shape[0], axis=0)
    start = _qpos_offset(model)
    states[:, start : start + model.nq] = qpos
    return states


def _qpos_offset(model: Any) -> int:
    # The components of a state vector come in the order of their mjtState bits: time, qpos, ...
    mujoco = import_mujoco()
    return int(mujoco.mj_stateSize(model, int(mujoco.mjtState.mjSTATE_TIME)))


def rollout_states(
    model: Any, qpos: np.ndarray, control: np.ndarray, nthread: int = 1, chunk: int = 256
) -> Iterator[tuple[slice, np.ndarray]]:
    """Open-loop rollouts from rest, ``chunk`` trajectories at a time.

    Each chunk runs in MuJoCo's C rollout loop (``mujoco.rollout.Rollout``) spread over
    ``nthread`` threads, so no Python code runs per time step.

    Args:
        model: the ``MjModel``.
        qpos: ``[N, nq]`` initial joint positions (float64), zero initial velocities.
        control: ``[N, T, nu]`` control applied during each of the T steps (float64).
        nthread: number of threads; 1 runs on the calling thread.
        chunk: trajectories per call, which bounds the memory of one chunk's states.

    Yields:
        ``(rows, states)``: the slice of the batch and its ``[n, T, nq + nv]`` recorded
        states ``[qpos, qvel]`` after each step (float64).
    """
    mujoco = import_mujoco()
    from mujoco import rollout

    check_integer(nthread, "nthread")
    n, nq, nv = qpos.shape[0], model.nq, model.nv
    if control.shape[0] != n or control.shape[2] != model.nu:
        raise ValidationError(f"control must have shape ({n}, T, {model.nu}), got {control.shape}")
    start = _qpos_offset(model)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    with rollout.Rollout(nthread=0 if nthread == 1 else nthread) as runner:
        for first in range(0, n, chunk):
            rows = slice(first, min(first + chunk, n))
            init = initial_states(model, np.ascontiguousarray(qpos[rows], dtype=np.float64))
            ctrl = np.ascontiguousarray(control[rows], dtype=np.float64)
            state, _ = runner.rollout(model, datas, init, ctrl)
            yield rows, state[:, :, start : start + nq + nv]


def render_qpos(
    model: Any,
    qpos: np.ndarray,
    camera: dict[str, Any] | str,
    height: int = 240,
    width: int = 320,
) -> np.ndarray:
    """Offscreen frames of a model at given joint positions (shadows and reflections off).

    Args:
        model: the ``MjModel``.
        qpos: ``[F, nq]`` joint positions, one frame each.
        camera: a camera name in the model, or a free camera as a dict with ``lookat``
            (3 numbers), ``distance``, ``azimuth`` and ``elevation`` (degrees).
        height: frame height in pixels (at most the model's offscreen buffer).
        width: frame width in pixels (at most the model's offscreen buffer).

    Returns:
        ``[F, height, width, 3]`` uint8 frames.
    """
    mujoco = import_mujoco()
    if isinstance(camera, str):
        cam: Any = camera
    else:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = camera["lookat"]
        cam.distance = float(camera["distance"])
        cam.azimuth = float(camera["azimuth"])
        cam.elevation = float(camera["elevation"])
    buffer = (int(model.vis.global_.offheight), int(model.vis.global_.offwidth))
    for value, what, most in ((height, "height", buffer[0]), (width, "width", buffer[1])):
        check_integer(value, f"frame {what} (at most the model's offscreen buffer)", high=most)
    data = mujoco.MjData(model)
    frames = np.empty((qpos.shape[0], height, width, 3), dtype=np.uint8)
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # no usable OpenGL: say which backends work headless
        raise RuntimeError(
            f"MuJoCo could not open an offscreen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
            f"{err}. Set MUJOCO_GL=egl (or MUJOCO_GL=osmesa with libosmesa6 installed) before "
            "mujoco is first imported"
        ) from err
    try:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        for i, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam)
            frames[i] = renderer.render()
    finally:
        renderer.close()
    return frames


def as_numpy64(x: Any) -> np.ndarray:
    """A detached CPU float64 numpy copy of a tensor or array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def piecewise_constant(actions: np.ndarray, steps_per_interval: int) -> np.ndarray:
    """Hold each interval's action for its steps.

    Args:
        actions: ``[N, I, nu]`` one action per interval.
        steps_per_interval: steps each action is held.

    Returns:
        ``[N, I * steps_per_interval, nu]`` per-step controls.
    """
    return np.repeat(actions, steps_per_interval, axis=1)


__all__: Sequence[str] = [
    "ASSETS",
    "INSTALL_HINT",
    "as_numpy64",
    "ensure_gl_backend",
    "headless_backend",
    "import_mujoco",
    "initial_states",
    "load_model",
    "piecewise_constant",
    "render_qpos",
    "rollout_states",
]
