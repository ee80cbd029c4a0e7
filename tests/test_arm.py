"""Arm: features against hand-written forward kinematics, gradients against finite
differences, input checks, shapes and drawing."""

import math

import numpy as np
import pytest
import torch

from torchpref.envs import make

LENGTHS = (0.375, 0.375, 0.25)  # upper arm, forearm, hand; the column is 0.25 m high
TARGET = np.array([0.5, 0.3, 0.4])


@pytest.fixture(scope="module", autouse=True)
def envs_extra():
    # imported by the tests that run, not at collection (1.9 CPU s in every xdist worker)
    import pytorch_kinematics  # noqa: F401  (the envs extra: a missing package fails, never skips)


def fingertip_numpy(q: np.ndarray) -> np.ndarray:
    """Yaw about z, then three pitches about y of links that point up at zero."""
    yaw, a, b, c = q
    pitch = np.cumsum([a, b, c])
    reach = sum(length * math.sin(p) for length, p in zip(LENGTHS, pitch))
    height = 0.25 + sum(length * math.cos(p) for length, p in zip(LENGTHS, pitch))
    return np.array([reach * math.cos(yaw), reach * math.sin(yaw), height])


def joint_path_numpy(x: np.ndarray) -> np.ndarray:
    knots = x.reshape(5, 4)
    path = []
    for t in range(1, 61):
        s = t * 4 / 60
        k = min(int(s), 3)
        path.append(knots[k] + (s - k) * (knots[k + 1] - knots[k]))
    return np.array(path)


def features_numpy(x: np.ndarray) -> np.ndarray:
    p = np.array([fingertip_numpy(q) for q in joint_path_numpy(x)])
    length = sum(np.linalg.norm(p[t + 1] - p[t]) for t in range(59))
    rough = sum(np.sum((p[t + 1] - 2 * p[t] + p[t - 1]) ** 2) for t in range(1, 59))
    return np.array([p[:, 2].mean(), np.linalg.norm(p[-1] - TARGET), length / 5, 5 * rough])


@pytest.fixture(scope="module")
def arm():
    return make("arm")


def test_fingertip_matches_hand_written_kinematics(arm, generator):
    q = arm.sample_inputs(50, generator=generator, dtype=torch.float64)[:, :4]
    expected = np.stack([fingertip_numpy(row) for row in q.numpy()])
    np.testing.assert_allclose(arm.fingertip(q).numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(
        arm.fingertip(torch.zeros(4, dtype=torch.float64)).numpy(), [0, 0, 1.25], atol=1e-12
    )


def test_features_match_an_independent_computation(arm, generator):
    inputs = arm.sample_inputs(6, generator=generator, dtype=torch.float64)
    expected = np.stack([features_numpy(x) for x in inputs.numpy()])
    np.testing.assert_allclose(arm.features(inputs).numpy(), expected, atol=1e-10)


def test_waypoints_are_reached_every_15_steps(arm, generator):
    inputs = arm.sample_inputs(3, generator=generator, dtype=torch.float64)
    path = arm.joint_path(inputs)
    assert path.shape == (3, 60, 4)
    knots = inputs.reshape(3, 5, 4)
    torch.testing.assert_close(path[:, 14::15], knots[:, 1:], atol=1e-12, rtol=0)


def test_gradients_match_finite_differences(arm, generator):
    inputs = arm.sample_inputs(2, generator=generator, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(arm.features, (inputs,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_fingertip_jacobian_against_numpy_differences(arm):
    q = np.array([0.3, -0.4, 0.9, -1.2])
    qt = torch.tensor(q, requires_grad=True)
    jac = torch.autograd.functional.jacobian(arm.fingertip, qt).numpy()
    h = 1e-6
    fd = np.stack([(fingertip_numpy(q + h * e) - fingertip_numpy(q - h * e)) / (2 * h) for e in np.eye(4)], 1)
    np.testing.assert_allclose(jac, fd, atol=1e-8)


def test_dtype_follows_inputs_and_gradient_flows(arm, generator):
    inputs = arm.sample_inputs(4, generator=generator, dtype=torch.float32).requires_grad_()
    phi = arm.features(inputs)
    assert phi.dtype == torch.float32 and phi.shape == (4, 4)
    phi.sum().backward()
    assert inputs.grad is not None and torch.isfinite(inputs.grad).all() and inputs.grad.abs().sum() > 0


def test_bounds_match_the_urdf_joint_limits(arm):
    low, high = arm.chain().get_joint_limits()
    assert arm.chain().get_joint_parameter_names() == ["yaw", "shoulder", "elbow", "wrist"]
    np.testing.assert_allclose(arm.state_low.numpy(), low, atol=1e-4)
    np.testing.assert_allclose(arm.state_high.numpy(), high, atol=1e-4)
    np.testing.assert_allclose(arm.control_low.numpy(), np.tile(low, 4), atol=1e-4)
    assert (arm.input_dim, arm.state_dim, arm.feature_dim) == (20, 4, 4)
    assert arm.differentiable and arm.nominal_state.tolist() == [0, 0, 0, 0]


def test_bad_inputs_raise_named_errors(arm):
    good = torch.zeros(2, 20, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"shape \(N, 20\)"):
        arm.features(torch.zeros(2, 21, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"shape \(N, 20\)"):
        arm.features(torch.zeros(20, dtype=torch.float64))
    nan = good.clone()
    nan[1, 7] = float("nan")
    with pytest.raises(ValueError, match="1 NaN"):
        arm.features(nan)
    far = good.clone()
    far[0, 6] = 2.5  # elbow of waypoint 1 beyond 2 rad
    with pytest.raises(ValueError, match=r"column 6 \(allowed \[-2, 2\]\)"):
        arm.features(far)


def test_rollout_holds_joints_and_fingertip(arm, generator):
    inputs = arm.sample_inputs(3, generator=generator, dtype=torch.float64)
    roll = arm.rollout(inputs)
    assert roll.states.shape == (3, 60, 7) and roll.lengths.tolist() == [60] * 3
    tips = np.stack([[fingertip_numpy(q) for q in joint_path_numpy(x)] for x in inputs.numpy()])
    np.testing.assert_allclose(roll.states[:, :, 4:].numpy(), tips, atol=1e-12)
    np.testing.assert_allclose(arm.link_points(roll.states[0, :, :4])[:, -1].numpy(), tips[0], atol=1e-12)


def test_render_gives_non_blank_frames(arm, generator):
    x = arm.sample_inputs(1, generator=generator, dtype=torch.float64)[0]
    frames = arm.render(x, max_frames=3, height=120, width=160)
    assert frames.shape == (3, 120, 160, 3) and frames.dtype == np.uint8
    for frame in frames:
        assert frame.std() > 10
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20
    assert not np.array_equal(frames[0], frames[-1])
