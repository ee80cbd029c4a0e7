"""MountainCar: the torch twin against Gymnasium step for step, features, gradients, checks."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchpref.envs import make
from torchpref.envs.mountain_car import MountainCarTorch, make_mountain_car


class SmoothTwin(MountainCarTorch):
    """The twin without Gymnasium's float32 rounding: a smooth function for finite differences."""

    exact = False


@pytest.fixture(scope="module")
def twin():
    return make("mountain_car")


@pytest.fixture(scope="module")
def gym_task():
    return make("mountain_car", backend="gymnasium")


@pytest.fixture(scope="module")
def inputs(twin) -> torch.Tensor:
    """Random inputs; half of them bang-bang, so that several reach the flag and terminate."""
    x = twin.sample_inputs(40, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x[:20, 2:] = torch.sign(x[:20, 2:])
    return x


def step_gym_by_hand(row: np.ndarray) -> np.ndarray:
    """A fresh Gymnasium env stepped through one input; recorded positions."""
    env = gym.make("MountainCarContinuous-v0")
    env.reset(seed=0)
    env.unwrapped.state = np.array(row[:2], dtype=np.float64)
    positions = []
    for t in range(900):
        obs, _, terminated, truncated, _ = env.step(np.array([row[2 + t // 75]], dtype=np.float32))
        positions.append(float(obs[0]))
        if terminated or truncated:
            break
    env.close()
    return np.array(positions)


def test_twin_follows_gymnasium_step_for_step(twin, gym_task, inputs):
    a, b = twin.rollout(inputs), gym_task.rollout(inputs)
    assert torch.equal(a.lengths, b.lengths)
    assert 0 < int((a.lengths < 900).sum()) < 40  # the termination path is exercised
    assert float((a.states[..., 0] - b.states[..., 0]).abs().max()) <= 1e-4
    # Stronger: the twin reproduces Gymnasium's float32 arithmetic bit for bit.
    assert torch.equal(a.states, b.states)
    phi_a, phi_b = twin.features(inputs), gym_task.features(inputs)
    assert float((phi_a - phi_b).abs().max()) <= 1e-3
    torch.testing.assert_close(phi_a, phi_b, atol=1e-12, rtol=0)  # only the summation order differs


def test_running_features_equal_the_features_of_the_recorded_states(twin, inputs):
    # The twin's features keep running max / min / displacement instead of all states.
    out = twin.rollout(inputs)
    torch.testing.assert_close(twin.features(inputs), twin.features_from_states(out), atol=1e-12, rtol=0)


def test_features_against_a_hand_stepped_environment(twin, inputs):
    rows = inputs[[0, 1, 25]]
    phi = twin.features(rows).numpy()
    for row, got in zip(rows.numpy(), phi):
        x = step_gym_by_hand(row)
        expected = [x.max(), x.min(), np.abs(np.diff(x)).sum()]
        np.testing.assert_allclose(got, expected, atol=1e-12, rtol=0)


def test_recorded_states_stop_at_termination(twin, inputs):
    out = twin.rollout(inputs)
    done = out.lengths < 900
    for i in torch.nonzero(done).flatten().tolist():
        last = out.lengths[i] - 1
        p, v = out.states[i, last]
        assert p >= np.float32(0.45) and v >= 0
        assert bool((out.states[i, last:] == out.states[i, last]).all())  # padded with the last state
        assert not bool(
            ((out.states[i, :last, 0] >= np.float32(0.45)) & (out.states[i, :last, 1] >= 0)).any()
        )


def test_both_backends_present_the_same_task(twin, gym_task):
    a, b = twin.spec(), gym_task.spec()
    assert a.pop("options") == {"backend": "torch"} and b.pop("options") == {"backend": "gymnasium"}
    assert a == b
    assert a["low"][:2] == [-0.6, -0.01] and a["high"][:2] == [-0.4, 0.01] and a["state_dim"] == 2
    assert twin.differentiable and not gym_task.differentiable
    assert twin.nominal_state.tolist() == gym_task.nominal_state.tolist() == [-0.5, 0.0]


def test_float32_inputs_give_float32_features(twin, gym_task, inputs):
    x = inputs[:4].float()
    for task in (twin, gym_task):
        phi = task.features(x)
        assert phi.dtype == torch.float32 and phi.shape == (4, 3)
    torch.testing.assert_close(twin.features(x), gym_task.features(x), atol=0, rtol=0)


def test_same_inputs_same_features(twin, gym_task, inputs):
    assert torch.equal(twin.features(inputs[:6]), twin.features(inputs[:6].clone()))
    assert torch.equal(gym_task.features(inputs[:3]), gym_task.features(inputs[:3].clone()))


def test_smooth_twin_gradcheck_and_straight_through_gradient(twin):
    # Small forces keep the car away from the walls, the speed limit and the flag.
    x = twin.sample_inputs(1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    x[:, 2:] *= 0.3
    smooth = SmoothTwin()
    out = smooth.rollout(x)
    assert int(out.lengths) == 900 and float(out.states[..., 0].min()) > -1.1
    assert float(out.states[..., 1].abs().max()) < 0.06
    x.requires_grad_(True)
    # max and min position are smooth here; |dx| has kinks at the turning points.
    assert torch.autograd.gradcheck(
        lambda v: smooth.features(v)[:, :2], (x,), atol=1e-5, rtol=1e-4, fast_mode=True
    )
    (g_exact,) = torch.autograd.grad(twin.features(x).sum(), x)
    (g_smooth,) = torch.autograd.grad(smooth.features(x).sum(), x)
    torch.testing.assert_close(g_exact, g_smooth, atol=0, rtol=1e-3)


def test_walls_and_clamps_pass_zero_gradient(twin):
    # Left, then right, right, right (x3): the car swings back to the left wall, where the
    # position is clamped, so the min position does not depend on the inputs there.
    x = torch.tensor([[-0.6, -0.01] + [-1.0, 1.0, 1.0, 1.0] * 3], dtype=torch.float64, requires_grad=True)
    out = twin.rollout(x)
    assert float(out.states[0, :, 0].detach().min()) == pytest.approx(-1.2)
    grad_max, grad_min = (torch.autograd.grad(twin.features(x)[0, j], x)[0] for j in (0, 1))
    assert float(grad_min.abs().max()) == 0.0
    assert float(grad_max.abs().max()) > 0.0


def test_unknown_backend_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown mountain_car backend 'jax'; known: gymnasium, torch"):
        make_mountain_car("jax")
    with pytest.raises(ValueError, match="bad options for task 'mountain_car'"):
        make("mountain_car", horizon=10)


@pytest.mark.parametrize("backend", ["torch", "gymnasium"])
@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.zeros(1, 13), r"shape \(N, 14\)"),
        (torch.tensor([[-0.5, float("nan")] + [0.0] * 12]), "NaN"),
        (torch.tensor([[-0.3, 0.0] + [0.0] * 12]), r"column 0 \(allowed \[-0.6, -0.4\]\)"),
        (torch.tensor([[-0.5, 0.02] + [0.0] * 12]), r"column 1 \(allowed \[-0.01, 0.01\]\)"),
        (torch.tensor([[-0.5, 0.0] + [0.0] * 11 + [-2.0]]), r"column 13 \(allowed \[-1, 1\]\)"),
    ],
)
def test_bad_inputs_raise_named_errors(backend, bad, match):
    with pytest.raises(ValueError, match=match):
        make_mountain_car(backend).features(bad)
