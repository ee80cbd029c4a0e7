"""Rendering: non-blank frames for Driver/MountainCar/LunarLander, side-by-side clips, GIF/MP4 files."""

import numpy as np
import pytest
import torch

from torchpref.envs import make
from torchpref.envs.lunar_lander import _make_env, run_episode
from torchpref.envs.render import _pad_to, frame_indices, side_by_side, write_clip

CRASH = [0.05, 0.21, -0.32, 3.37, 0.29, 0.58, -0.64, -0.3, 0.16, -0.42, -0.09, -0.65, -0.29, 0.24]


def assert_not_blank(frames: np.ndarray, min_std: float = 10.0, min_colours: int = 50) -> None:
    assert frames.dtype == np.uint8 and frames.ndim == 4 and frames.shape[-1] == 3
    for frame in (frames[0], frames[-1]):
        assert frame.std() > min_std
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > min_colours


def test_frame_indices_keep_first_and_last():
    assert frame_indices(5, 10) == [0, 1, 2, 3, 4]
    picks = frame_indices(901, 60)
    assert len(picks) == 60 and picks[0] == 0 and picks[-1] == 900 and picks == sorted(set(picks))
    assert frame_indices(50, 1) == [49]
    with pytest.raises(ValueError, match="max_frames must be a positive integer"):
        frame_indices(10, 0)


def test_driver_frames_show_the_scene_and_move():
    frames = make("driver").render(torch.tensor([0.5, 1, -0.5, 1, 0, 0.5, 0, 0.5, 0, -1.0]), max_frames=6)
    assert frames.shape == (6, 480, 320, 3)
    assert_not_blank(frames)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0
    # The robot car is orange (255, 140, 0) in every frame.
    orange = np.all(frames == np.array([255, 140, 0], dtype=np.uint8), axis=-1)
    assert bool(orange.any(axis=(1, 2)).all())


@pytest.mark.parametrize("backend", ["torch", "gymnasium"])
def test_mountain_car_frames(backend):
    task = make("mountain_car", backend=backend)
    x = torch.tensor([-0.5, 0.0] + [1.0, -1.0] * 6, dtype=torch.float64)
    frames = task.render(x, max_frames=5)
    assert frames.shape == (5, 400, 600, 3)
    assert_not_blank(frames, min_std=10.0, min_colours=50)
    assert not np.array_equal(frames[0], frames[-1])


def test_lunar_lander_frames_show_the_lander():
    task = make("lunar_lander")
    frames = task.render(torch.tensor(CRASH), max_frames=6)
    length = int(task.rollout(torch.tensor([CRASH])).lengths[0])
    assert frames.shape == (min(6, length + 1), 400, 600, 3)
    assert_not_blank(frames)
    lander = np.all(frames[0] == np.array([128, 102, 230], dtype=np.uint8), axis=-1)
    assert int(lander.sum()) > 100
    task.close()


def test_lunar_lander_replay_for_rendering_records_the_same_states():
    # Rendering adds flame particles (Box2D bodies that only touch the ground); the lander's
    # trajectory must stay the one the features were computed from.
    task = make("lunar_lander")
    rows = task.sample_inputs(4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out = task.rollout(rows)
    env = _make_env("rgb_array")
    for row, states, length in zip(rows.numpy(), out.states.numpy(), out.lengths.tolist()):
        frames: list = []
        replay = run_episode(env, row, frames=frames, keep={0})
        assert len(frames) == 1
        np.testing.assert_array_equal(replay, states[:length])
    env.close()
    task.close()


def test_render_takes_one_input():
    with pytest.raises(ValueError, match=r"one input of shape \(10,\)"):
        make("driver").render(torch.zeros(2, 10))
    with pytest.raises(ValueError, match="outside the bounds"):
        make("mountain_car").render(torch.tensor([0.0, 0.0] + [0.0] * 12))


def clip(num: int, h: int, w: int, value: int) -> np.ndarray:
    frames = np.full((num, h, w, 3), value, dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(num, dtype=np.uint8)[:, None, None]  # frame number in red
    return frames


def test_side_by_side_layout_labels_and_hold():
    a, b = clip(3, 40, 30, 100), clip(5, 50, 20, 200)
    out = side_by_side(a, b, gap=4, header=20)
    assert out.shape == (5, 20 + 50, 30 + 4 + 20, 3) and out.dtype == np.uint8
    # Each label is drawn in dark ink over its own clip's column range of the header.
    header = out[0, :20].min(axis=-1)
    assert header[:, :30].min() < 100 and header[:, 34:].min() < 100
    # A is centred vertically (top 20 + 5) and holds its last frame.
    assert out[4, 25, 0, 0] == 2 and out[4, 25, 0, 1] == 100
    assert out[4, 20, 34, 0] == 4 and out[1, 20, 34, 0] == 1
    with pytest.raises(ValueError, match=r"frames_b must have shape \(F, H, W, 3\)"):
        side_by_side(a, np.zeros((2, 10, 10), dtype=np.uint8))
    with pytest.raises(TypeError, match="frames_a must be uint8"):
        side_by_side(a.astype(np.float32), b)


def test_gif_reads_back(tmp_path):
    from PIL import Image

    frames = side_by_side(clip(4, 30, 40, 50), clip(4, 30, 40, 150))
    path = write_clip(frames, tmp_path / "sub" / "query.gif", fps=10)
    with Image.open(path) as im:
        assert im.n_frames == 4 and im.size == (frames.shape[2], frames.shape[1])
        assert im.info["duration"] == 100


def test_mp4_reads_back_padded_to_16(tmp_path):
    import imageio.v3 as iio

    frames = clip(6, 37, 50, 120)
    path = write_clip(frames, tmp_path / "query.mp4", fps=25)
    back = iio.imread(path)
    assert back.shape == (6, 48, 64, 3)
    # H.264 is lossy; the flat grey area survives within a few levels.
    assert abs(float(back[:, 5:30, 5:40, 1].mean()) - 120) < 4


def test_write_clip_rejects_unknown_suffix_and_bad_fps(tmp_path):
    with pytest.raises(ValueError, match=r"must end in one of \.gif, \.mp4"):
        write_clip(clip(1, 8, 8, 0), tmp_path / "x.avi")
    with pytest.raises(ValueError, match="fps must be a positive number"):
        write_clip(clip(1, 8, 8, 0), tmp_path / "x.gif", fps=0)


def test_pad_to_repeats_edges():
    frames = clip(1, 3, 5, 9)
    padded = _pad_to(frames, 4)
    assert padded.shape == (1, 4, 8, 3) and np.array_equal(padded[0, 3, 7], frames[0, 2, 4])
