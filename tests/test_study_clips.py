"""Clips for a browser study: WebM encoding, the content-addressed store, rendering, numbering."""

import doctest
import hashlib
import os
import stat
import sys

import numpy as np
import pytest
import torch

from torchpref import envs
from torchpref.errors import (
    MissingDependencyError,
    TorchprefError,
    TorchprefWarning,
    UnsupportedError,
    UnsupportedOperationError,
    ValidationError,
)
from torchpref.pool import QueryPool

pytest.importorskip("imageio_ffmpeg")
from torchpref.study import clips  # noqa: E402
from torchpref.study.clips import (  # noqa: E402
    ClipEncodingError,
    ClipNotFoundError,
    ClipStore,
    encode_webm,
    pair_trajectories,
    render_clip,
    render_clips,
    trajectory_inputs,
)


def moving_frames(t: int = 6, h: int = 24, w: int = 32) -> np.ndarray:
    """``[t, h, w, 3]`` uint8 frames of a bright square moving right (not noise: easy to encode)."""
    frames = np.full((t, h, w, 3), 40, dtype=np.uint8)
    for i in range(t):
        frames[i, 4:12, 2 + i * 3 : 10 + i * 3] = (250, 120, 30)
    return frames


def decode(data: bytes, tmp_path) -> tuple[int, tuple[int, int]]:
    """Frame count and ``(W, H)`` of WebM bytes, read back with imageio-ffmpeg."""
    import imageio_ffmpeg

    path = tmp_path / f"{hashlib.sha256(data).hexdigest()[:8]}.webm"
    path.write_bytes(data)
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    count = sum(1 for _ in reader)
    return count, tuple(meta["size"])


@pytest.fixture(scope="module")
def driver():
    return envs.make("driver")


def small_inputs(task, n: int, seed: int = 0) -> torch.Tensor:
    return task.sample_inputs(n, generator=torch.Generator().manual_seed(seed))


@pytest.fixture
def tiny_render(monkeypatch):
    """Driver frames at 48 x 64 pixels, so that rendering tests stay fast."""
    from torchpref.envs.driver import Driver

    full = Driver.render
    monkeypatch.setattr(
        Driver, "render", lambda self, x, max_frames=60: full(self, x, max_frames, size=(48, 64))
    )


# ---- encode_webm -------------------------------------------------------------------------
def test_encode_webm_writes_a_vp9_webm_file_that_decodes_to_the_same_frames(tmp_path):
    data = encode_webm(moving_frames(6, 24, 32), fps=15)
    assert data[:4] == bytes.fromhex("1a45dfa3")  # EBML magic
    assert b"webm" in data[:64] and b"V_VP9" in data
    assert decode(data, tmp_path) == (6, (32, 24))


def test_encode_webm_is_deterministic():
    # clip ids are hashes of the bytes, so the same trajectory must give the same file
    frames = moving_frames(5)
    assert encode_webm(frames) == encode_webm(frames.copy())
    assert encode_webm(frames) != encode_webm(frames[::-1].copy())


def test_odd_sizes_are_padded_to_even(tmp_path):
    data = encode_webm(moving_frames(3, 15, 21))
    assert decode(data, tmp_path) == (3, (22, 16))


def test_a_single_frame_is_a_clip(tmp_path):
    assert decode(encode_webm(moving_frames(1)), tmp_path)[0] == 1


@pytest.mark.parametrize(
    "frames",
    [
        np.zeros((4, 8, 8), dtype=np.uint8),  # no channel axis
        np.zeros((4, 8, 8, 4), dtype=np.uint8),  # RGBA
        np.zeros((0, 8, 8, 3), dtype=np.uint8),  # no frames
        np.zeros((2, 8, 8, 3), dtype=np.float32),  # not uint8
        [[[[0, 0, 0]]]],  # a list
    ],
)
def test_bad_frame_arrays_are_refused(frames):
    with pytest.raises(ValidationError, match="frames"):
        encode_webm(frames)


def test_bad_fps_is_refused():
    with pytest.raises(ValidationError, match="fps"):
        encode_webm(moving_frames(2), fps=0)


def test_missing_imageio_ffmpeg_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import raises ImportError
    with pytest.raises(MissingDependencyError, match=r"imageio\[ffmpeg\].*torchpref\[study\]"):
        encode_webm(moving_frames(2))


def test_an_ffmpeg_failure_is_one_line_with_its_stderr(tmp_path, monkeypatch):
    fake = tmp_path / "ffmpeg"
    fake.write_text(
        "#!/bin/sh\ncat > /dev/null\necho 'first line' >&2\necho 'Unknown encoder libvpx-vp9' >&2\nexit 1\n"
    )
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setattr(clips, "_ffmpeg_exe", lambda: str(fake))
    with pytest.raises(ClipEncodingError, match="exit status 1.*Unknown encoder libvpx-vp9") as info:
        encode_webm(moving_frames(2))
    assert "\n" not in str(info.value) and isinstance(info.value, TorchprefError)


# ---- ClipStore ---------------------------------------------------------------------------
def test_put_stores_the_bytes_under_their_sha256(tmp_path):
    store = ClipStore(tmp_path / "clips")
    data = b"\x1a\x45\xdf\xa3 some clip"
    clip_id = store.put(data)
    assert clip_id == hashlib.sha256(data).hexdigest()
    assert store.path(clip_id) == tmp_path / "clips" / f"{clip_id}.webm"
    assert store.path(clip_id).read_bytes() == data
    assert clip_id in store and hashlib.sha256(b"other").hexdigest() not in store


def test_put_is_idempotent_and_leaves_no_temporary_files(tmp_path):
    store = ClipStore(tmp_path)
    first = store.put(b"clip")
    before = os.stat(store.path(first)).st_mtime_ns
    os.utime(store.path(first), ns=(before - 10**9, before - 10**9))  # so a rewrite would show
    assert store.put(bytearray(b"clip")) == first
    assert os.stat(store.path(first)).st_mtime_ns == before - 10**9
    store.put(b"another clip")
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".webm", ".webm"]


def test_a_failed_write_leaves_no_file(tmp_path, monkeypatch):
    store = ClipStore(tmp_path)

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        store.put(b"clip")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "bad",
    [
        "../x",
        "../" + "a" * 61,
        "A" * 64,
        "a" * 63,
        "a" * 65,
        "g" * 64,
        "a" * 64 + "\n",
        "",
        "a" * 64 + ".webm",
        12,
    ],
)
def test_clip_ids_that_are_not_sha256_hex_are_refused(tmp_path, bad):
    # a request-supplied id can never become a path outside the store
    store = ClipStore(tmp_path)
    with pytest.raises(ValidationError, match="64 lowercase hexadecimal"):
        store.path(bad)
    assert bad not in store


def test_an_absent_clip_is_a_key_error(tmp_path):
    store = ClipStore(tmp_path)
    missing = "0" * 64
    with pytest.raises(KeyError) as info:
        store.path(missing)
    assert isinstance(info.value, ClipNotFoundError) and isinstance(info.value, TorchprefError)
    assert str(info.value).startswith(f"no clip {missing}")


def test_empty_or_non_bytes_clips_are_refused(tmp_path):
    store = ClipStore(tmp_path)
    for bad in (b"", "text"):
        with pytest.raises(ValidationError):
            store.put(bad)


# ---- rendering ---------------------------------------------------------------------------
def test_render_clip_renders_one_driver_trajectory(driver, tiny_render, tmp_path):
    x = small_inputs(driver, 1)[0]
    data = render_clip(driver, x, max_frames=5, fps=10)
    assert decode(data, tmp_path) == (5, (64, 48))
    assert render_clip(driver, x.double(), max_frames=5, fps=10) == data


def test_render_clip_wants_one_trajectory(driver):
    with pytest.raises(ValidationError, match=r"one trajectory.*\(10,\)"):
        render_clip(driver, small_inputs(driver, 2))


def test_a_task_without_a_renderer_gives_a_clear_error(tmp_path):
    lds = envs.make("lds", dim=2)
    with pytest.raises(UnsupportedOperationError, match="task 'lds' cannot be rendered"):
        render_clip(lds, torch.zeros(2))
    with pytest.raises(UnsupportedOperationError, match="task 'lds' cannot be rendered"):
        render_clips(lds, torch.zeros(3, 2), ClipStore(tmp_path), progress=False)


def test_render_clips_stores_one_clip_per_row_in_order(driver, tiny_render, tmp_path):
    store = ClipStore(tmp_path)
    x = small_inputs(driver, 3)
    ids = render_clips(driver, torch.cat([x, x[:1]]), store, max_frames=4, workers=1, progress=False)
    assert ids[3] == ids[0] and len(set(ids)) == 3
    assert ids[1] == hashlib.sha256(render_clip(driver, x[1], max_frames=4)).hexdigest()
    assert all(i in store for i in ids)


def test_render_clips_refuses_inputs_of_the_wrong_shape(driver, tmp_path):
    with pytest.raises(ValidationError, match=r"\(n, 10\)"):
        render_clips(driver, small_inputs(driver, 1)[0], ClipStore(tmp_path), progress=False)


def test_a_task_workers_cannot_rebuild_renders_here_with_a_warning(driver, tiny_render, tmp_path):
    from torchpref.envs.driver import Driver

    class Unregistered(Driver):
        name = "my_driver"

    task = Unregistered()
    x = small_inputs(task, 2)
    with pytest.warns(TorchprefWarning, match="'my_driver' is not in the task registry"):
        ids = render_clips(task, x, ClipStore(tmp_path), max_frames=3, workers=2, progress=False)
    assert ids == render_clips(driver, x, ClipStore(tmp_path), max_frames=3, workers=1, progress=False)


@pytest.mark.slow
def test_render_clips_gives_the_same_ids_with_two_worker_processes(driver, tmp_path):
    # workers are spawned and rebuild the Driver from its name (at its full frame size)
    x = small_inputs(driver, 4, seed=1)
    one = render_clips(driver, x, ClipStore(tmp_path / "one"), max_frames=4, workers=1, progress=False)
    two = render_clips(driver, x, ClipStore(tmp_path / "two"), max_frames=4, workers=2, progress=False)
    assert one == two
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(f"{i}.webm" for i in set(one))


def test_render_clips_without_workers_uses_one_process_per_cpu_up_to_the_clips(driver, tmp_path, monkeypatch):
    # The default's choice, on a machine of 3 CPUs: the processes (spawned in the test above)
    # replaced by a runner that records how many it was asked for and renders here
    import torchpref.parallel
    import torchpref.workers

    asked = []

    def runner(fn, calls, workers, finish):
        asked.append(workers)
        for i, call in enumerate(calls):
            finish(i, fn(*call))

    monkeypatch.setattr(torchpref.parallel, "available_cpus", lambda: 3)
    monkeypatch.setattr(torchpref.workers, "run_processes", runner)
    x = small_inputs(driver, 4, seed=1)
    ids = render_clips(driver, x, ClipStore(tmp_path / "a"), max_frames=2, progress=False)
    assert render_clips(driver, x[:2], ClipStore(tmp_path / "b"), max_frames=2, progress=False) == ids[:2]
    assert asked == [3, 2]  # every CPU, and never more processes than clips
    assert ids == render_clips(driver, x, ClipStore(tmp_path / "c"), max_frames=2, workers=1, progress=False)


# ---- trajectory numbering ----------------------------------------------------------------
def test_an_independent_pool_numbers_query_k_side_s_as_2k_plus_s(driver):
    pool = QueryPool.sample(driver, 6, seed=0)
    table = trajectory_inputs(pool)
    assert table.shape == (2 * len(pool), driver.input_dim)
    for k in range(len(pool)):
        a, b = pair_trajectories(pool, k)
        assert (a, b) == (2 * k, 2 * k + 1)
        assert torch.equal(table[a], pool.inputs[k, 0]) and torch.equal(table[b], pool.inputs[k, 1])


def test_a_pairs_from_pool_numbers_trajectories_by_table_row(driver, tmp_path):
    pool = QueryPool.build(driver, tmp_path / "pool", pairs_from=5, chunk_size=2, progress=False)
    table = trajectory_inputs(pool)
    assert table.shape == (5, driver.input_dim)
    assert torch.equal(table, pool.trajectories.inputs)
    seen = set()
    for k in range(len(pool)):
        a, b = pair_trajectories(pool, k)
        seen |= {a, b}
        assert torch.equal(table[a], pool.inputs[k, 0]) and torch.equal(table[b], pool.inputs[k, 1])
    assert seen == set(range(5))


def test_pair_trajectories_checks_the_index(driver):
    pool = QueryPool.sample(driver, 3, seed=0)
    for bad in (-1, len(pool)):
        with pytest.raises(ValidationError, match="query index"):
            pair_trajectories(pool, bad)


def test_a_pool_without_inputs_is_refused():
    pool = QueryPool.from_features(phi_a=torch.rand(4, 2), phi_b=torch.rand(4, 2))
    with pytest.raises(UnsupportedError, match="no inputs"):
        trajectory_inputs(pool)
    with pytest.raises(UnsupportedError, match="no inputs"):
        pair_trajectories(pool, 0)


def test_docstring_examples_run():
    result = doctest.testmod(clips, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted >= 6
