"""Driver: reference values, an independent numpy simulation, gradients, input checks."""

import math

import numpy as np
import pytest
import torch

from torchpref.envs import make
from torchpref.envs.driver import Driver

# tasks.md's reference values (computed independently from the definitions).
REFERENCE = [
    ([0.0] * 10, [1.000000, 0.870384, 1.000000, 0.183128]),
    ([0.5, 1, -0.5, 1, 0, 0.5, 0, 0.5, 0, -1], [0.959903, 0.330648, 0.989951, 0.370180]),
]


def numpy_driver(controls: np.ndarray) -> np.ndarray:
    """The task written out step by step for one input (10 controls) -> 4 features."""
    robot = np.array([0.0, -0.3, math.pi / 2, 0.4])
    other = np.array([0.17, 0.0, math.pi / 2, 0.41])
    plan = [(0.0, 0.41), (1.0, 0.41), (-1.0, 0.41), (0.0, 1.3 * 0.41), (0.0, 1.3 * 0.41)]

    def step(s, u):
        x, y, h, v = s
        return np.array(
            [x + 0.1 * v * math.cos(h), y + 0.1 * v * math.sin(h), h + 0.1 * v * u[0], v + 0.1 * (u[1] - v)]
        )

    lane, speed, heading, collision = [], [], [], []
    for t in range(50):
        robot = step(robot, controls[2 * (t // 10) : 2 * (t // 10) + 2])
        other = step(other, plan[t // 10])
        lane.append(math.exp(-30 * min((robot[0] - c) ** 2 for c in (-0.17, 0.0, 0.17))))
        speed.append((robot[3] - 1) ** 2)
        heading.append(math.sin(robot[2]))
        collision.append(math.exp(-(7 * (robot[0] - other[0]) ** 2 + 3 * (robot[1] - other[1]) ** 2)))
    return np.array([np.mean(lane), np.mean(speed), np.mean(heading), np.mean(collision)])


@pytest.fixture(scope="module")
def driver() -> Driver:
    return make("driver")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_reference_values(driver, dtype):
    inputs = torch.tensor([r[0] for r in REFERENCE], dtype=dtype)
    expected = torch.tensor([r[1] for r in REFERENCE], dtype=torch.float64)
    phi = driver.features(inputs)
    assert phi.dtype == dtype and phi.shape == (2, 4)
    torch.testing.assert_close(phi.double(), expected, atol=1e-5, rtol=0)


def test_matches_a_step_by_step_numpy_simulation(driver):
    inputs = driver.sample_inputs(16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    expected = np.stack([numpy_driver(row) for row in inputs.numpy()])
    np.testing.assert_allclose(driver.features(inputs).numpy(), expected, atol=1e-12, rtol=0)


def test_batch_equals_one_at_a_time(driver):
    inputs = driver.sample_inputs(7, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    rows = torch.cat([driver.features(row[None]) for row in inputs])
    assert torch.allclose(driver.features(inputs), rows, atol=1e-14, rtol=0)


def test_rollout_records_both_cars_and_gives_the_features(driver):
    inputs = driver.sample_inputs(5, generator=torch.Generator().manual_seed(2), dtype=torch.float32)
    out = driver.rollout(inputs)
    assert out.states.shape == (5, 50, 8) and out.states.dtype == torch.float32
    assert out.lengths.dtype == torch.int64 and out.lengths.tolist() == [50] * 5
    # The other car follows its fixed plan whatever the robot does.
    assert torch.equal(out.states[:, :, 4:], out.states[:1, :, 4:].expand(5, -1, -1))
    # First recorded state: one Euler step from the robot's start [0, -0.3, pi/2, 0.4].
    first = out.states[:, 0, :4].double()
    assert torch.allclose(first[:, 1], torch.full((5,), -0.26, dtype=torch.float64), atol=1e-6)
    phi = Driver.features_from_states(driver.rollout(inputs.double()).states)
    torch.testing.assert_close(phi, driver.features(inputs.double()))


def test_same_inputs_same_features(driver):
    inputs = driver.sample_inputs(4, generator=torch.Generator().manual_seed(3))
    assert torch.equal(driver.features(inputs), driver.features(inputs.clone()))


def test_gradcheck_through_the_dynamics(driver):
    # Small steering keeps the robot in the middle lane, away from the kinks of the min over
    # lane centres (at x = +-0.085); the check below makes sure of that.
    g = torch.Generator().manual_seed(4)
    inputs = driver.sample_inputs(3, generator=g, dtype=torch.float64)
    inputs[:, 0::2] *= 0.1
    x = driver.rollout(inputs).states[..., 0]
    assert float((x.abs() - 0.085).abs().min()) > 1e-3
    inputs.requires_grad_(True)
    assert torch.autograd.gradcheck(driver.features, (inputs,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_gradient_keeps_float32_and_reaches_every_control(driver):
    inputs = driver.sample_inputs(2, generator=torch.Generator().manual_seed(5)).requires_grad_(True)
    (grad,) = torch.autograd.grad(driver.features(inputs)[:, 1].sum(), inputs)
    assert grad.dtype == torch.float32
    assert bool((grad[:, 1::2] != 0).all())  # every acceleration changes the speed feature


@pytest.mark.parametrize(
    "bad, error, match",
    [
        (torch.zeros(2, 9), ValueError, r"shape \(N, 10\)"),
        (torch.zeros(10), ValueError, r"shape \(N, 10\)"),
        (torch.full((1, 10), float("nan")), ValueError, "NaN"),
        (torch.tensor([[0.0] * 9 + [1.5]]), ValueError, r"column 9 \(allowed \[-1, 1\]\)"),
        (np.zeros((1, 10)), TypeError, "torch.Tensor"),
    ],
)
def test_bad_inputs_raise_named_errors(driver, bad, error, match):
    with pytest.raises(error, match=match):
        driver.features(bad)


def test_description(driver):
    assert driver.differentiable and driver.input_dim == 10 and driver.state_dim == 0
    assert driver.feature_dim == 4 and driver.nominal_state.numel() == 0
    spec = driver.spec()
    assert spec["task"] == "driver" and spec["low"] == [-1.0] * 10 and spec["high"] == [1.0] * 10
