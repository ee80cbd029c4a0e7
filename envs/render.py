"""Small helpers for frames: subsampling, side-by-side clips, Gymnasium replays, GIF/MP4 files.

A task draws its own frames (``Driver.render`` in ``driver.py``) with these helpers; this module
imports no task.

Frames are always ``[F, H, W, 3]`` uint8 numpy arrays. Pillow, matplotlib and imageio are
imported inside the functions that use them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchpref.errors import MissingDependencyError, TorchprefTypeError, ValidationError

CLIP_SUFFIXES = (".gif", ".mp4")


def need(module: str, extra: str):
    """Import ``module``, or raise an error naming the extra that installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependencyError(
            f'{module} is needed here; install it with: pip install "torchpref[{extra}]"'
        ) from None


def check_frames(frames, name: str = "frames") -> np.ndarray:
    """Check that ``frames`` is ``[F, H, W, 3]`` uint8 with ``F >= 1`` and return it as an array."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or min(frames.shape[:3]) < 1:
        raise ValidationError(f"{name} must have shape (F, H, W, 3) with F, H, W >= 1, got {frames.shape}")
    if frames.dtype != np.uint8:
        raise TorchprefTypeError(f"{name} must be uint8, got {frames.dtype}")
    return frames


def frame_indices(num_states: int, max_frames: int) -> list[int]:
    """At most ``max_frames`` evenly spaced indices into ``num_states`` states, first and last kept.

    Raises:
        ValueError: if either number is below 1.
    """
    if num_states < 1:
        raise ValidationError(f"there must be at least one state to render, got {num_states}")
    from torchpref.checks import check_integer

    check_integer(max_frames, "max_frames")
    if num_states <= max_frames:
        return list(range(num_states))
    if max_frames == 1:
        return [num_states - 1]
    picks = np.linspace(0, num_states - 1, max_frames).round().astype(int)
    return sorted(set(picks.tolist()))


# ---- side by side ----------------------------------------------------------------------
def _label_font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: bitmap font only
        return ImageFont.load_default()


def side_by_side(
    frames_a,
    frames_b,
    labels: Sequence[str] = ("A", "B"),
    gap: int = 8,
    header: int = 36,
    background: int = 255,
) -> np.ndarray:
    """Two clips next to each other with a label above each, for a query ``(A, B)``.

    The shorter clip holds its last frame; clips of different heights are centred vertically.

    Args:
        frames_a: ``[F_a, H_a, W_a, 3]`` uint8 frames of trajectory A (left).
        frames_b: ``[F_b, H_b, W_b, 3]`` uint8 frames of trajectory B (right).
        labels: the two labels drawn in the header strip.
        gap: pixels between the clips.
        header: height in pixels of the label strip above the clips.
        background: grey level (0-255) of the canvas.

    Returns:
        ``max(F_a, F_b) x (header + max(H)) x (W_a + gap + W_b) x 3`` uint8 frames.
    """
    a, b = check_frames(frames_a, "frames_a"), check_frames(frames_b, "frames_b")
    if len(labels) != 2:
        raise ValidationError(f"side_by_side needs two labels, got {list(labels)}")
    if gap < 0 or header < 0:
        raise ValidationError(f"gap and header must be >= 0, got gap={gap}, header={header}")
    from PIL import Image, ImageDraw

    num = max(a.shape[0], b.shape[0])
    height = header + max(a.shape[1], b.shape[1])
    width = a.shape[2] + gap + b.shape[2]
    canvas = Image.new("RGB", (width, header), (background,) * 3)
    if header > 0:
        draw = ImageDraw.Draw(canvas)
        font = _label_font(max(10, int(header * 0.7)))
        ink = (0, 0, 0) if background > 127 else (255, 255, 255)
        for label, left, w in ((labels[0], 0, a.shape[2]), (labels[1], a.shape[2] + gap, b.shape[2])):
            box = draw.textbbox((0, 0), str(label), font=font)
            x = left + (w - (box[2] - box[0])) // 2 - box[0]
            y = (header - (box[3] - box[1])) // 2 - box[1]
            draw.text((x, y), str(label), fill=ink, font=font)
    strip = np.asarray(canvas, dtype=np.uint8)
    out = np.full((num, height, width, 3), background, dtype=np.uint8)
    out[:, :header] = strip
    for clip, left in ((a, 0), (b, a.shape[2] + gap)):
        top = header + (height - header - clip.shape[1]) // 2
        idx = np.minimum(np.arange(num), clip.shape[0] - 1)
        out[:, top : top + clip.shape[1], left : left + clip.shape[2]] = clip[idx]
    return out


# ---- files -----------------------------------------------------------------------------
def _pad_to(frames: np.ndarray, multiple: int) -> np.ndarray:
    """Pad height and width up to a multiple of ``multiple`` by repeating the edge pixels."""
    h, w = frames.shape[1:3]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return frames
    return np.pad(frames, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")


def write_clip(frames, path: str | Path, fps: float = 25.0) -> Path:
    """Write frames to a GIF (Pillow) or an MP4 (imageio + ffmpeg, H.264), chosen by the suffix.

    MP4 frames are padded (edge pixels) to multiples of 16 so that no codec rescales them.

    Args:
        frames: ``[F, H, W, 3]`` uint8 frames.
        path: file to write, ending in ``.gif`` or ``.mp4``; parent folders are created.
        fps: frames per second.

    Returns:
        The path written.

    Raises:
        ValueError: for another suffix or a non-positive fps.
        ImportError: naming the extra to install when Pillow or imageio-ffmpeg is missing.
    """
    frames = check_frames(frames)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLIP_SUFFIXES:
        raise ValidationError(f"clip file must end in one of {', '.join(CLIP_SUFFIXES)}, got '{path.name}'")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValidationError(f"fps must be a positive number, got {fps!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        image = need("PIL.Image", "viz")
        images = [image.fromarray(f) for f in frames]
        images[0].save(
            path, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0
        )
    else:
        need("imageio_ffmpeg", "video")
        iio = need("imageio.v3", "video")
        iio.imwrite(path, _pad_to(frames, 16), fps=fps, codec="libx264", macro_block_size=1)
    return path


def write_image(frame, path: str | Path) -> Path:
    """Write one ``[H, W, 3]`` uint8 frame as an image (format from the suffix, e.g. ``.png``)."""
    frame = check_frames(np.asarray(frame)[None], "frame")[0]
    image = need("PIL.Image", "viz")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.fromarray(frame).save(path)
    return path


def replay_frames(task, inputs, make_env, run_episode, max_frames: int = 60) -> np.ndarray:
    """Frames of one Gymnasium trajectory, replayed in ``rgb_array`` mode.

    Args:
        task: the task (for its name, width and rollout length).
        inputs: ``[z]`` one input.
        make_env: ``() -> env`` creating the environment with ``render_mode="rgb_array"``.
        run_episode: ``(env, row, frames=, keep=)`` stepping ``env`` through one input and
            appending ``env.render()`` for the state indices in ``keep``.
        max_frames: most frames (initial state and recorded states, evenly subsampled).

    Returns:
        ``[F, H, W, 3]`` uint8 frames.
    """
    import torch

    inputs = torch.as_tensor(inputs).detach().cpu()
    if inputs.dim() != 1:
        raise ValidationError(
            f"{task.name} render takes one input of shape ({task.input_dim},), got {tuple(inputs.shape)}"
        )
    length = int(task.rollout(inputs[None].to(torch.float64)).lengths[0])
    keep = set(frame_indices(length + 1, max_frames))
    env = make_env()
    try:
        frames: list[np.ndarray] = []
        run_episode(env, inputs.double().numpy(), frames=frames, keep=keep)
    finally:
        env.close()
    return np.stack(frames).astype(np.uint8)
