"""Tosser: the model against the parameter table, the reference values, a throw into each
basket, input checks, shapes and rendering."""

import math
import sys

import mujoco  # the envs extra: a missing package fails, never skips
import numpy as np
import pytest
import torch

from torchpref.envs import make

from .conftest import run_fresh

REFERENCE = [
    ([0, 0, 0, -0.085, 0, 1, 1, -1, -1], [0.750507, -0.487036, 0.623300, 0.415435]),
    ([0.1, -0.5, 0.05, -0.08, 1, -1, 0.5, 1, -0.5], [0.274107, -0.437267, 0.488602, 0.116962]),
    ([-0.2, 0.785, -0.1, -0.1, -1.5, 0.3, -0.3, 0.8, 0.2], [0.172658, -0.778044, 0.311958, 0.101565]),
]
# Found by a random search over the bounds (and checked to stay in when every action moves by 1e-3).
INTO_RED = [0.139, -0.358, -0.084, -0.088, -0.688, -0.003, -0.914, -0.202, 0.663]
INTO_GREEN = [0.121, 0.117, 0.080, -0.078, 0.056, -0.202, -0.769, -0.480, 0.569]


@pytest.fixture(scope="module")
def tosser():
    return make("tosser")


def test_model_follows_the_parameter_table(tosser):
    m = tosser.model
    assert m.opt.timestep == pytest.approx(0.002) and m.opt.iterations == 50
    assert m.opt.solver == int(mujoco.mjtSolver.mjSOL_PGS)
    names = [m.joint(i).name for i in range(m.njnt)]
    assert names == ["wr_js", "wr_jr", "ballz", "bally", "ballx"] and m.nq == 5
    np.testing.assert_allclose(m.jnt_range[:2], [[-0.6, 0.25], [-1.57, 0.8]])
    assert m.jnt_limited.tolist() == [1, 1, 0, 0, 0]
    np.testing.assert_allclose(m.dof_damping, [10, 1, 0.01, 0.01, 0.01])
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    assert m.jnt_type.tolist() == [slide, hinge, slide, slide, hinge]
    np.testing.assert_allclose(m.jnt_axis, [[0, 0, 1], [1, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0]])
    np.testing.assert_allclose(m.actuator_gear[:, 0], [35, 35])
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-1, 1], [-1, 1]])
    np.testing.assert_allclose(m.body("object").pos, [0, -0.08, 1])
    np.testing.assert_allclose(m.geom("object").size[:2], [0.05, 0.075])
    np.testing.assert_allclose(m.body("basket_red").pos, [0, -1, 0])
    np.testing.assert_allclose(m.body("basket_green").pos, [0, -1.5, 0])


def test_reference_values(tosser):
    inputs = torch.tensor([row for row, _ in REFERENCE], dtype=torch.float64)
    expected = torch.tensor([phi for _, phi in REFERENCE], dtype=torch.float64)
    torch.testing.assert_close(tosser.features(inputs), expected, atol=2e-6, rtol=0)


def test_features_are_the_definitions_over_states_200_to_999(tosser):
    inputs = torch.tensor([REFERENCE[1][0]], dtype=torch.float64)
    s = tosser.rollout(inputs).states[0].numpy()
    z, y, angle = s[200:, 2], s[200:, 3], s[200:, 4]
    closeness = math.exp(-3 * math.hypot(min(abs(y[-1] + 0.9), abs(y[-1] + 1.4)), z[-1] + 0.85))
    flips = sum(abs(angle[t + 1] - angle[t]) for t in range(799)) / (2 * math.pi)
    expected = [-min(y), max(z), flips, closeness]
    np.testing.assert_allclose(tosser.features(inputs)[0].numpy(), expected, atol=1e-12)
    # before step 150 the hand is unactuated: the same start with other actions is identical
    other = inputs.clone()
    other[0, 5:] = torch.tensor([0.9, 0.9, 0.9, 0.9])
    s_other = tosser.rollout(other).states[0].numpy()
    np.testing.assert_array_equal(s_other[:150], s[:150])
    assert not np.allclose(s_other[160], s[160])


@pytest.mark.parametrize(("row", "basket_y"), [(INTO_RED, -1.0), (INTO_GREEN, -1.5)])
def test_a_known_throw_lands_in_a_basket(tosser, row, basket_y):
    final = tosser.rollout(torch.tensor([row], dtype=torch.float64)).states[0, -1].numpy()
    world_y = -0.08 + final[3]  # object body starts at y = -0.08, z = 1
    world_z = 1.0 + final[2]
    # inside the side walls (capsules at y = basket +- 0.1) and below the rim (0.12 + 0.1 cos 0.2)
    assert abs(world_y - basket_y) < 0.1
    assert world_z < 0.12 + 0.1 * math.cos(0.2)
    assert np.abs(final[5:]).max() < 0.1  # at rest
    assert tosser.features(torch.tensor([row], dtype=torch.float64))[0, 3] > 0.9


def test_deterministic_and_independent_of_threads_and_chunks(tosser, generator):
    inputs = tosser.sample_inputs(5, generator=generator, dtype=torch.float64)
    first = tosser.features(inputs)
    assert torch.equal(first, tosser.features(inputs))
    assert torch.equal(first, make("tosser", nthread=2, chunk=2).features(inputs))


def test_rollout_shapes(tosser, generator):
    inputs = tosser.sample_inputs(3, generator=generator, dtype=torch.float64)
    roll = tosser.rollout(inputs)
    assert roll.states.shape == (3, 1000, 10) and roll.lengths.tolist() == [1000] * 3
    np.testing.assert_array_equal(
        tosser.features_from_states(roll.states.numpy()), tosser.features(inputs).numpy()
    )
    assert (tosser.input_dim, tosser.state_dim, tosser.feature_dim) == (9, 5, 4)
    assert tosser.nominal_state.tolist() == [0, 0, 0, -0.085, 0]


def test_bad_inputs_raise_named_errors(tosser):
    good = torch.tensor([REFERENCE[0][0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"shape \(N, 9\)"):
        tosser.features(good[:, :8])
    nan = good.clone()
    nan[0, 6] = float("inf")
    with pytest.raises(ValueError, match="NaN or infinite"):
        tosser.features(nan)
    far = good.clone()
    far[0, 3] = 0.0  # object y must lie in [-0.1, -0.07]
    with pytest.raises(ValueError, match=r"column 3 \(allowed \[-0.1, -0.07\]\)"):
        tosser.features(far)
    with pytest.raises(TypeError):
        tosser.features(good.numpy())


def test_render_gives_non_blank_frames(tosser):
    frames = tosser.render(torch.tensor(INTO_RED, dtype=torch.float64), max_frames=4, height=96, width=128)
    assert frames.shape == (4, 96, 128, 3) and frames.dtype == np.uint8
    for frame in frames:
        assert frame.std() > 10
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50
    assert not np.array_equal(frames[0], frames[-1])


def test_frame_size_beyond_the_offscreen_buffer_is_refused(tosser):
    with pytest.raises(ValueError, match="offscreen buffer"):
        tosser.render(torch.tensor(INTO_RED, dtype=torch.float64), max_frames=1, width=5000)


def test_missing_mujoco_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # makes `import mujoco` fail
    with pytest.raises(ImportError, match=r'pip install "torchpref\[envs\]"'):
        make("tosser").model  # noqa: B018


def test_headless_backend_is_chosen_before_mujoco_is_imported():
    code = (
        "import os, sys; os.environ.pop('MUJOCO_GL', None); from torchpref.envs import make; "
        "t = make('tosser'); assert 'mujoco' not in sys.modules; t.model; print(os.environ['MUJOCO_GL'])"
    )
    out = run_fresh(code)  # a process of its own that has imported torch only
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "egl"
