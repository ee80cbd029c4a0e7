"""Swimmer: the paper's reference values, the batched C rollout against a plain mj_step loop,
input checks, shapes and rendering."""

import math

import gymnasium  # noqa: F401  (the envs extra: a missing package fails, never skips)
import mujoco
import numpy as np
import pytest
import torch

from torchpref.envs import make

REFERENCE = [
    ([0.0, 0.0, 0.0] + [1.0, -1.0] * 12, [-0.530536, 0.555224, 1.272748]),
    ([0.5, -0.5, 1.0] + [0.5, 0.5, -0.5, -0.5] * 6, [-0.354028, 0.653323, 2.820023]),
]


@pytest.fixture(scope="module")
def swimmer():
    return make("swimmer")


def loop_features(model, x: np.ndarray) -> np.ndarray:
    """Independent computation: one mj_step at a time, the definitions written out."""
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[2:5] = x[:3]
    xy = np.empty((420, 2))
    for t in range(420):
        data.ctrl[:] = x[3 + 2 * (t // 35) : 5 + 2 * (t // 35)]
        mujoco.mj_step(model, data)
        xy[t] = data.qpos[:2]
    path = sum(math.hypot(*(xy[t + 1] - xy[t])) for t in range(419))
    return np.array([xy[-1, 0], xy[-1, 1], path])


def test_reference_values(swimmer):
    inputs = torch.tensor([row for row, _ in REFERENCE], dtype=torch.float64)
    expected = torch.tensor([phi for _, phi in REFERENCE], dtype=torch.float64)
    torch.testing.assert_close(swimmer.features(inputs), expected, atol=2e-6, rtol=0)


def test_model_is_gymnasium_swimmer_without_contacts(swimmer):
    m = swimmer.model
    assert m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    assert m.opt.timestep == pytest.approx(0.01) and m.opt.viscosity == pytest.approx(0.1)
    assert m.opt.integrator == int(mujoco.mjtIntegrator.mjINT_RK4)
    names = [m.joint(i).name for i in range(m.njnt)]
    assert names == ["slider1", "slider2", "free_body_rot", "motor1_rot", "motor2_rot"]
    assert (m.nq, m.nu) == (5, 2)


def test_batched_rollout_matches_a_step_loop(swimmer, generator):
    inputs = swimmer.sample_inputs(3, generator=generator, dtype=torch.float64)
    expected = np.stack([loop_features(swimmer.model, x) for x in inputs.numpy()])
    np.testing.assert_allclose(swimmer.features(inputs).numpy(), expected, atol=1e-10, rtol=0)


def test_deterministic_and_independent_of_threads_and_chunks(swimmer, generator):
    inputs = swimmer.sample_inputs(7, generator=generator, dtype=torch.float64)
    first = swimmer.features(inputs)
    assert torch.equal(first, swimmer.features(inputs))
    assert torch.equal(first, make("swimmer", nthread=2, chunk=3).features(inputs))


def test_rollout_shapes_and_features_agree(swimmer, generator):
    inputs = swimmer.sample_inputs(4, generator=generator, dtype=torch.float64)
    roll = swimmer.rollout(inputs)
    assert roll.states.shape == (4, 420, 10) and roll.states.dtype == torch.float64
    assert roll.lengths.tolist() == [420] * 4
    phi = swimmer.features_from_states(roll.states.numpy())
    np.testing.assert_array_equal(phi, swimmer.features(inputs).numpy())
    assert swimmer.input_dim == 27 and swimmer.state_dim == 3 and swimmer.feature_dim == 3


def test_dtype_follows_the_inputs(swimmer):
    inputs = torch.tensor([REFERENCE[0][0]], dtype=torch.float32)
    out = swimmer.features(inputs)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out[0], torch.tensor(REFERENCE[0][1]), atol=1e-4, rtol=0)


def test_bad_inputs_raise_named_errors(swimmer):
    good = torch.zeros(1, 27, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"shape \(N, 27\)"):
        swimmer.features(torch.zeros(1, 26, dtype=torch.float64))
    nan = good.clone()
    nan[0, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        swimmer.features(nan)
    far = good.clone()
    far[0, 0] = 2.0  # an angle beyond pi/2
    with pytest.raises(ValueError, match="column 0"):
        swimmer.features(far)
    with pytest.raises(ValueError, match="nthread"):
        make("swimmer", nthread=0)


def test_bounds_and_nominal_state(swimmer):
    low, high = swimmer.bounds()
    assert torch.allclose(low[:3], torch.full((3,), -math.pi / 2, dtype=torch.float64)) and torch.all(
        low[3:] == -1
    )
    assert torch.allclose(high[:3], torch.full((3,), math.pi / 2, dtype=torch.float64)) and torch.all(
        high[3:] == 1
    )
    assert swimmer.nominal_state.tolist() == [0.0, 0.0, 0.0]


def test_render_gives_non_blank_frames(swimmer):
    frames = swimmer.render(
        torch.tensor(REFERENCE[1][0], dtype=torch.float64), max_frames=3, height=96, width=128
    )
    assert frames.shape == (3, 96, 128, 3) and frames.dtype == np.uint8
    for frame in frames:
        assert frame.std() > 10
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50
    assert not np.array_equal(frames[0], frames[-1])  # the swimmer moved
