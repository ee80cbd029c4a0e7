"""Video clips of trajectories for a browser study, stored under the SHA-256 of their bytes.

A clip is a WebM (VP9) file, encoded by the ffmpeg binary that imageio-ffmpeg ships, so a
browser plays it with a plain ``<video>`` element. The same frames give the same bytes
(single-threaded encoder, bit-exact muxer), so the same trajectory gets the same clip id in
every run and on every machine with the same ffmpeg.

Trajectories are numbered per pool (:func:`trajectory_inputs`, :func:`pair_trajectories`): a
``pairs_from`` pool's trajectory ``i`` is row ``i`` of its trajectory table; an independent
pool's query ``k`` has trajectories ``2k`` (side A) and ``2k + 1`` (side B).

:func:`render_clips` splits the rendering over worker processes the way the pool builder does:
worker processes with one torch thread, each rebuilding the task from its registry name (or the
import path the user gave) and dying with the parent.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from torchpref.checks import check_integer
from torchpref.errors import (
    MissingDependencyError,
    TorchprefError,
    TorchprefWarning,
    UnsupportedError,
    UnsupportedOperationError,
    ValidationError,
)

if TYPE_CHECKING:
    from torchpref.envs import Task
    from torchpref.pool import QueryPool

__all__ = [
    "ClipEncodingError",
    "ClipNotFoundError",
    "ClipStore",
    "encode_webm",
    "pair_trajectories",
    "render_clip",
    "render_clips",
    "trajectory_inputs",
]

log = logging.getLogger(__name__)

SUFFIX = ".webm"
_CLIP_ID = re.compile(r"[0-9a-f]{64}")
_INSTALL = 'pip install "imageio[ffmpeg]" (or "torchpref[study]")'


class ClipNotFoundError(TorchprefError, KeyError):
    """No clip with this id in the store."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class ClipEncodingError(TorchprefError, RuntimeError):
    """ffmpeg failed to encode a clip; the message ends with the tail of its stderr."""


# ---- encoding ---------------------------------------------------------------------------
def _ffmpeg_exe() -> str:
    """The path of the ffmpeg binary shipped with imageio-ffmpeg."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise MissingDependencyError(
            f"encoding clips needs imageio-ffmpeg; install it with: {_INSTALL}"
        ) from None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError as err:
        raise MissingDependencyError(
            f"imageio-ffmpeg found no ffmpeg binary ({err}); reinstall it with: {_INSTALL}"
        ) from None


def _check_frames(frames) -> np.ndarray:
    """``frames`` as a C-contiguous ``[T, H, W, 3]`` uint8 array with ``T, H, W >= 1``."""
    if isinstance(frames, Tensor):
        frames = frames.detach().cpu().numpy()
    if not isinstance(frames, np.ndarray):
        raise ValidationError(
            f"frames must be a numpy array of shape (T, H, W, 3), got {type(frames).__name__}"
        )
    if frames.ndim != 4 or frames.shape[-1] != 3 or min(frames.shape[:3]) < 1:
        raise ValidationError(f"frames must have shape (T, H, W, 3) with T, H, W >= 1, got {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValidationError(f"frames must be uint8 (0-255 RGB), got {frames.dtype}")
    return np.ascontiguousarray(frames)


def _pad_even(frames: np.ndarray) -> np.ndarray:
    """Pad height and width to even sizes (yuv420p needs them) by repeating the edge pixels."""
    h, w = frames.shape[1:3]
    if h % 2 == 0 and w % 2 == 0:
        return frames
    return np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def _stderr_tail(stderr: bytes, chars: int = 300) -> str:
    lines = [line.strip() for line in stderr.decode(errors="replace").splitlines() if line.strip()]
    tail = " | ".join(lines[-3:])
    return tail[-chars:] if tail else "no output on stderr"


def encode_webm(frames: np.ndarray, fps: int = 15) -> bytes:
    """Encode frames as a WebM (VP9) file, in memory.

    Raw rgb24 frames go to ffmpeg's stdin; it writes the file to a private temporary folder (so
    that the file carries its duration and seek index, which a pipe cannot) and the bytes are
    read back. Odd heights or widths are padded to even by repeating the edge pixels. The
    encoder runs single-threaded with bit-exact flags, so the same frames give the same bytes.

    Args:
        frames: ``[T, H, W, 3]`` uint8 RGB frames, ``T, H, W >= 1``.
        fps: frames per second of the clip.

    Returns:
        The bytes of a WebM file: ``T`` frames of ``H' x W'`` (``H, W`` rounded up to even).

    Raises:
        ValidationError: frames of the wrong shape or dtype, or a bad ``fps``.
        MissingDependencyError: imageio-ffmpeg is not installed.
        ClipEncodingError: ffmpeg failed (the message ends with its stderr).

    >>> data = encode_webm(np.zeros((3, 16, 16, 3), dtype=np.uint8))
    >>> data[:4].hex(), b"V_VP9" in data
    ('1a45dfa3', True)
    """
    frames = _pad_even(_check_frames(frames))
    fps = check_integer(fps, "fps", low=1, high=240)
    exe = _ffmpeg_exe()
    t, h, w, _ = frames.shape
    with tempfile.TemporaryDirectory(prefix="torchpref-clip-") as folder:
        out = os.path.join(folder, "clip" + SUFFIX)
        # fmt: off
        cmd = [
            exe, "-hide_banner", "-nostdin", "-loglevel", "error",
            "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps), "-i", "-",
            "-an", "-c:v", "libvpx-vp9", "-deadline", "realtime", "-cpu-used", "8",
            "-b:v", "0", "-crf", "40", "-pix_fmt", "yuv420p", "-threads", "1",
            "-fflags", "+bitexact", "-flags:v", "+bitexact",
            "-f", "webm", "-y", out,
        ]
        # fmt: on
        try:
            done = subprocess.run(cmd, input=frames.tobytes(), capture_output=True, check=False)
        except OSError as err:
            raise ClipEncodingError(f"could not run ffmpeg ({exe}): {err}") from None
        if done.returncode != 0:
            raise ClipEncodingError(
                f"ffmpeg failed to encode {t} frames of {w}x{h} as WebM/VP9 "
                f"(exit status {done.returncode}): {_stderr_tail(done.stderr)}"
            )
        try:
            return Path(out).read_bytes()
        except FileNotFoundError:
            raise ClipEncodingError(
                f"ffmpeg wrote no file for {t} frames of {w}x{h}: {_stderr_tail(done.stderr)}"
            ) from None


# ---- the store --------------------------------------------------------------------------
def _check_clip_id(clip_id: Any) -> str:
    if not isinstance(clip_id, str) or _CLIP_ID.fullmatch(clip_id) is None:
        shown = clip_id if isinstance(clip_id, str) and len(clip_id) <= 80 else type(clip_id).__name__
        raise ValidationError(f"a clip id is 64 lowercase hexadecimal characters (a SHA-256), got {shown!r}")
    return clip_id


class ClipStore:
    """A folder of clips, each stored as ``<sha256 of its bytes>.webm``.

    Writes are atomic (a temporary file unique to the writer, fsynced, then renamed into
    place) and idempotent, so concurrent writers of one clip never leave a partial file. Clip
    ids given to :meth:`path` are checked to be 64 lowercase hex characters, so a string from a
    request can never name a file outside the folder.

    Args:
        directory: the folder (created if missing).

    >>> import tempfile
    >>> store = ClipStore(tempfile.mkdtemp())
    >>> clip_id = store.put(b"not really a video")
    >>> clip_id in store, store.path(clip_id).name == clip_id + ".webm"
    (True, True)
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)  # the owner alone (as the study)

    def __repr__(self) -> str:
        return f"ClipStore({str(self.directory)!r})"

    def _file(self, clip_id: str) -> Path:
        return self.directory / f"{clip_id}{SUFFIX}"

    def put(self, data: bytes) -> str:
        """Store ``data`` (once) and return its id, the SHA-256 hex digest of the bytes."""
        from torchpref.atomic import write_bytes

        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValidationError(f"a clip is bytes, got {type(data).__name__}")
        data = bytes(data)
        if not data:
            raise ValidationError("a clip cannot be empty")
        import hashlib

        clip_id = hashlib.sha256(data).hexdigest()
        path = self._file(clip_id)
        if not path.is_file():
            write_bytes(path, data, fsync=True)
            path.chmod(0o600)
            _fsync_directory(self.directory)
        return clip_id

    def path(self, clip_id: str) -> Path:
        """The file of clip ``clip_id``.

        Raises:
            ValidationError: ``clip_id`` is not 64 lowercase hex characters.
            ClipNotFoundError: no such clip in the store (a ``KeyError``).
        """
        path = self._file(_check_clip_id(clip_id))
        if not path.is_file():
            raise ClipNotFoundError(f"no clip {clip_id} in {self.directory}")
        return path

    def __contains__(self, clip_id: object) -> bool:
        """Whether the store holds ``clip_id`` (False for anything that is not a clip id)."""
        try:
            return self._file(_check_clip_id(clip_id)).is_file()
        except ValidationError:
            return False


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (POSIX; a no-op where directories cannot be opened)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# ---- rendering --------------------------------------------------------------------------
def _headless() -> None:
    """Default to offscreen rendering, as the tests and benchmarks do (before MuJoCo or SDL load)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def _check_renders(task: Task) -> None:
    from torchpref.envs import Task

    if type(task).render is Task.render:
        raise UnsupportedOperationError(
            f"task '{task.name}' cannot be rendered, so it has no clips; "
            "a study with clips needs a task with a renderer (e.g. driver, tosser, lunar_lander)"
        )


def _render_frames(task: Task, inputs: Tensor, max_frames: int) -> np.ndarray:
    if not isinstance(inputs, Tensor):
        raise ValidationError(f"{task.name} clip inputs must be a torch.Tensor, got {type(inputs).__name__}")
    if inputs.dim() != 1 or inputs.shape[0] != task.input_dim:
        raise ValidationError(
            f"a clip shows one trajectory: inputs of shape ({task.input_dim},), got {tuple(inputs.shape)}"
        )
    try:
        frames = task.render(inputs.detach().cpu(), max_frames=max_frames)
    except NotImplementedError as err:  # UnsupportedOperationError included
        raise UnsupportedOperationError(f"task '{task.name}' cannot be rendered to a clip: {err}") from err
    try:
        return _check_frames(frames)
    except ValidationError as err:
        raise ValidationError(f"task '{task.name}' rendered bad frames: {err}") from None


def render_clip(task: Task, inputs: Tensor, max_frames: int = 60, fps: int = 15) -> bytes:
    """One trajectory as a WebM clip: ``task.render`` then :func:`encode_webm`.

    Args:
        task: a ``torchpref.envs.Task`` with a renderer.
        inputs: ``[z]`` the trajectory's input (any float dtype, on any device).
        max_frames: most frames in the clip.
        fps: frames per second.

    Returns:
        The WebM file's bytes.

    Raises:
        UnsupportedOperationError: the task cannot render (the message names it).
        ValidationError: inputs of the wrong shape, or bad frames from the renderer.

    >>> from torchpref import envs
    >>> task = envs.make("driver")
    >>> data = render_clip(task, task.sample_inputs(1)[0], max_frames=3)
    >>> data[:4].hex()
    '1a45dfa3'
    """
    check_integer(max_frames, "max_frames")
    fps = check_integer(fps, "fps", low=1, high=240)
    _headless()
    _check_renders(task)
    return encode_webm(_render_frames(task, inputs, max_frames), fps=fps)


# How a worker process rebuilds the task: ("make", name, options) or ("load", path, None).
_Recipe = tuple[str, str, Any]
_WORKER_TASKS: dict[str, Task] = {}


def _rebuild(recipe: _Recipe) -> Task:
    from torchpref import envs

    how, name, options = recipe
    return envs.load_task(name) if how == "load" else envs.make(name, **options)


def _spec_key(task: Task) -> str:
    return json.dumps([type(task).__module__, type(task).__qualname__, task.spec()], sort_keys=True)


def _worker_recipe(task: Task) -> tuple[_Recipe | None, str]:
    """How workers rebuild ``task``, or None and the reason they cannot."""
    from torchpref import envs

    name = task.name
    if envs.is_import_path(name):
        recipe: _Recipe = ("load", name, None)
    elif name in envs.TASKS and isinstance(envs.TASKS.get(name), str):
        recipe = ("make", name, dict(task.options))
    elif name in envs.TASKS:
        return None, f"task '{name}' was registered at run time (envs.register), which worker processes lack"
    else:
        return None, f"task '{name}' is not in the task registry, so workers cannot rebuild it"
    try:
        same = _spec_key(_rebuild(recipe)) == _spec_key(task)
    except Exception as err:  # a task that cannot be rebuilt from its spec renders here
        return None, f"task '{name}' cannot be rebuilt from its spec ({type(err).__name__}: {err})"
    if not same:
        return None, f"task '{name}' rebuilt from its name and options differs from the one given"
    return recipe, ""


def _worker_render(recipe: _Recipe, key: str, row: np.ndarray, max_frames: int, fps: int) -> bytes:
    if key not in _WORKER_TASKS:
        _WORKER_TASKS[key] = _rebuild(recipe)
    return render_clip(_WORKER_TASKS[key], torch.from_numpy(row), max_frames, fps)


def render_clips(
    task: Task,
    inputs: Tensor,
    store: ClipStore,
    *,
    max_frames: int = 60,
    fps: int = 15,
    workers: int | None = None,
    progress: bool = True,
) -> list[str]:
    """Render many trajectories to clips in ``store`` and return their ids, in order.

    The work is split over ``workers`` worker processes (one torch thread each, Ctrl-C left
    to this process, killed when it dies), each rebuilding the task from its registry name and
    options, or from the import path it was loaded from. A task that cannot be rebuilt there
    (registered at run time, or not from the registry) renders in this process instead, with a
    warning that says why. The ids depend only on the inputs, never on ``workers``.

    Args:
        task: a ``torchpref.envs.Task`` with a renderer.
        inputs: ``[n, z]`` one row per trajectory.
        store: where the clips go.
        max_frames: most frames per clip.
        fps: frames per second.
        workers: processes (``None``: the available CPUs, at most ``n``; 1: this process).
        progress: show a "rendering clips" progress bar.

    Returns:
        ``n`` clip ids (SHA-256 hex), ``ids[i]`` the clip of ``inputs[i]``.

    Raises:
        UnsupportedOperationError: the task cannot render.
        ValidationError: inputs that are not ``[n, z]``.

    >>> import tempfile; from torchpref import envs
    >>> task = envs.make("driver")
    >>> ids = render_clips(task, task.sample_inputs(2), ClipStore(tempfile.mkdtemp()),
    ...                    max_frames=2, workers=1, progress=False)
    >>> len(ids), all(len(i) == 64 for i in ids)
    (2, True)
    """
    from tqdm.auto import tqdm

    from torchpref.parallel import available_cpus
    from torchpref.workers import run_processes

    check_integer(max_frames, "max_frames")
    fps = check_integer(fps, "fps", low=1, high=240)
    if not isinstance(inputs, Tensor) or inputs.dim() != 2 or inputs.shape[1] != task.input_dim:
        shape = tuple(inputs.shape) if isinstance(inputs, Tensor) else type(inputs).__name__
        raise ValidationError(
            f"{task.name} clip inputs must be a tensor of shape (n, {task.input_dim}), got {shape}"
        )
    _check_renders(task)
    _headless()  # before workers start, so that they inherit it
    n = inputs.shape[0]
    asked = workers is not None
    workers = min(available_cpus(), n) if workers is None else check_integer(workers, "workers")
    rows = inputs.detach().cpu()
    recipe = None
    if workers > 1 and n > 1:
        recipe, reason = _worker_recipe(task)
        if recipe is None:
            message = f"rendering {n} clips in this process: {reason}"
            if asked:
                warnings.warn(message, TorchprefWarning, stacklevel=2)
            else:
                log.info(message)
    ids: list[str | None] = [None] * n
    bar = tqdm(total=n, unit="clip", desc="rendering clips", disable=not progress, leave=False)
    try:
        if recipe is None:
            for i in range(n):
                ids[i] = store.put(render_clip(task, rows[i], max_frames, fps))
                bar.update(1)
        else:
            key = _spec_key(task)
            calls = [(recipe, key, rows[i].numpy(), max_frames, fps) for i in range(n)]

            def finish(i: int, data: bytes) -> None:
                ids[i] = store.put(data)
                bar.update(1)

            run_processes(_worker_render, calls, min(workers, n), finish)
    finally:
        bar.close()
    return ids  # type: ignore[return-value]


# ---- trajectory numbering ---------------------------------------------------------------
def _pool_inputs(pool: QueryPool) -> None:
    if pool.inputs is None:
        raise UnsupportedError(
            f"pool {pool!r} holds no inputs (it was made from features alone), so its trajectories "
            "cannot be replayed as clips; build the pool from a task"
        )
    if pool.pairs is not None and (pool.trajectories is None or pool.trajectories.inputs is None):
        raise UnsupportedError(f"pool {pool!r} has pairs but no trajectory table with inputs")


def trajectory_inputs(pool: QueryPool) -> Tensor:
    """The inputs of every distinct trajectory of ``pool``, one row per trajectory id.

    Args:
        pool: a pool built from a task.

    Returns:
        float32 ``[N, z]`` on the pool's device: a ``pairs_from`` pool's trajectory table
        (``N`` trajectories), or an independent pool's ``[2K, z]`` sides (query ``k`` side ``s``
        is row ``2k + s``).

    Raises:
        UnsupportedError: the pool holds no inputs.

    >>> from torchpref import envs; from torchpref.pool import QueryPool
    >>> pool = QueryPool.sample(envs.make("lds", dim=2), 5, seed=0)
    >>> trajectory_inputs(pool).shape
    torch.Size([10, 2])
    """
    _pool_inputs(pool)
    if pool.pairs is not None:
        return pool.trajectories.inputs
    return pool.inputs.reshape(-1, pool.inputs.shape[-1])


def pair_trajectories(pool: QueryPool, index: int) -> tuple[int, int]:
    """The trajectory ids (rows of :func:`trajectory_inputs`) of both sides of query ``index``.

    Raises:
        UnsupportedError: the pool holds no inputs.
        ValidationError: ``index`` outside ``[0, K - 1]``.

    >>> from torchpref import envs; from torchpref.pool import QueryPool
    >>> pair_trajectories(QueryPool.sample(envs.make("lds", dim=2), 5, seed=0), 3)
    (6, 7)
    """
    _pool_inputs(pool)
    index = check_integer(index, "query index", low=0, high=len(pool) - 1)
    if pool.pairs is not None:
        a, b = pool.pairs[index].tolist()
        return int(a), int(b)
    return 2 * index, 2 * index + 1
