"""LunarLander: the six features by hand, a hand-stepped environment, early ends, checks."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchpref.envs import make
from torchpref.envs.lunar_lander import LunarLander

# Found by search: the first flies all 200 steps; the second crashes early.
FULL = [-0.04, 0.46, 2.0, -0.87, -0.48, 0.05, 0.94, 0.63, 0.99, 0.97, 0.59, -0.89, -0.04, -0.51]
CRASH = [0.05, 0.21, -0.32, 3.37, 0.29, 0.58, -0.64, -0.3, 0.16, -0.42, -0.09, -0.65, -0.29, 0.24]


@pytest.fixture(scope="module")
def lander() -> LunarLander:
    task = make("lunar_lander")
    yield task
    task.close()


def features_by_hand(states: np.ndarray, horizon: int = 200) -> list[float]:
    """tasks.md's six features written out over ``T' x 6`` recorded states (angle, w, vx, vy, x, y)."""
    angle, vy, pos = states[:, 0], states[:, 3], states[:, 4:6]
    n = len(states)
    path = sum(math.hypot(*(pos[i] - pos[i - 1])) for i in range(1, n))
    return [
        float(np.mean([math.acos(math.cos(a)) for a in angle])),
        math.exp(-0.33 * math.hypot(pos[-1, 0] - 10.0, pos[-1, 1] - 3.9)),
        abs(angle[-1] - angle[0]) / (2 * math.pi),
        path / 15,
        float(np.mean(vy[max(0, n - 5) :])) / 15,
        n / horizon,
    ]


def step_gym_by_hand(row: list[float]) -> np.ndarray:
    """A fresh LunarLanderContinuous-v3 stepped through one input (independent of the task code)."""
    env = gym.make("LunarLanderContinuous-v3")
    env.reset(seed=0)
    body = env.unwrapped.lander
    body.angle, body.angularVelocity = row[0], row[1]
    body.linearVelocity = (row[2], row[3])
    states = []
    for t in range(200):
        k = 4 + 2 * (t // 40)
        _, _, terminated, truncated, _ = env.step(np.array(row[k : k + 2], dtype=np.float32))
        b = env.unwrapped.lander
        states.append([b.angle, b.angularVelocity, *b.linearVelocity, *b.position])
        if terminated or truncated:
            break
    env.close()
    return np.array(states)


def test_features_match_hand_formulas_over_the_recorded_states(lander):
    inputs = torch.tensor([FULL, CRASH], dtype=torch.float64)
    out = lander.rollout(inputs)
    phi = lander.features(inputs)
    for i in range(2):
        recorded = out.states[i, : out.lengths[i]].numpy()
        np.testing.assert_allclose(phi[i].numpy(), features_by_hand(recorded), atol=1e-12, rtol=0)


@pytest.mark.parametrize("row", [FULL, CRASH])
def test_rollout_matches_a_hand_stepped_environment(lander, row):
    expected = step_gym_by_hand(row)
    out = lander.rollout(torch.tensor([row], dtype=torch.float64))
    assert int(out.lengths[0]) == len(expected)
    np.testing.assert_array_equal(out.states[0, : len(expected)].numpy(), expected)
    np.testing.assert_allclose(
        lander.features(torch.tensor([row], dtype=torch.float64))[0].numpy(),
        features_by_hand(expected),
        atol=1e-12,
    )


def test_early_termination_shortens_the_recording(lander):
    out = lander.rollout(torch.tensor([FULL, CRASH], dtype=torch.float64))
    assert out.lengths.tolist()[0] == 200
    crash = int(out.lengths[1])
    assert 1 <= crash < 200
    assert bool((out.states[1, crash:] == out.states[1, crash - 1]).all())  # padded with the last state
    phi = lander.features(torch.tensor([CRASH], dtype=torch.float64))[0]
    assert float(phi[5]) == pytest.approx(crash / 200)
    # The features see only the real length: padding more copies of the last state would
    # change the mean angle if they were counted.
    padded = out.states[1].numpy()
    assert float(phi[0]) != pytest.approx(float(np.mean(np.arccos(np.cos(padded[:, 0])))), abs=1e-9)


def test_same_inputs_same_features(lander):
    inputs = lander.sample_inputs(6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    first = lander.features(inputs)
    assert torch.equal(first, lander.features(inputs.clone()))
    assert torch.equal(first[2:3], lander.features(inputs[2:3]))  # no state leaks between rollouts


def test_initial_state_is_written_on_the_body(lander):
    # The velocity part of the input moves the lander: vy = +4 climbs where vy = -4 falls.
    base = torch.tensor([FULL], dtype=torch.float64).repeat(2, 1)
    base[0, 3], base[1, 3] = 4.0, -4.0
    states = lander.rollout(base).states
    assert float(states[0, 0, 3]) > 3.5 and float(states[1, 0, 3]) < -3.5
    assert float(states[0, 0, 5]) > float(states[1, 0, 5])


def test_float32_inputs_and_shapes(lander):
    x = torch.tensor([FULL, CRASH])
    phi = lander.features(x)
    assert phi.dtype == torch.float32 and phi.shape == (2, 6)
    out = lander.rollout(x)
    assert out.states.shape == (2, 200, 6) and out.states.dtype == torch.float32
    assert out.lengths.dtype == torch.int64


def test_description(lander):
    assert not lander.differentiable and lander.input_dim == 14 and lander.state_dim == 4
    assert lander.nominal_state.tolist() == [0.0, 0.0, 0.0, 0.0]
    low, high = lander.bounds()
    assert low[:4].tolist() == [-0.05, -0.5, -4.0, -4.0] and high[4:].tolist() == [1.0] * 10
    assert lander.spec()["feature_names"][5] == "flight_duration"


def test_pickles_without_its_environment(lander):
    import pickle

    lander.features(torch.tensor([CRASH]))  # the environment exists now
    clone = pickle.loads(pickle.dumps(lander))
    assert clone._env is None
    assert torch.equal(clone.features(torch.tensor([CRASH])), lander.features(torch.tensor([CRASH])))
    clone.close()


@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.zeros(1, 10), r"shape \(N, 14\)"),
        (torch.tensor([[float("inf")] + [0.0] * 13]), "NaN or infinite"),
        (torch.tensor([[0.1] + [0.0] * 13]), r"column 0 \(allowed \[-0.05, 0.05\]\)"),
        (torch.tensor([[0.0, 0.0, 5.0] + [0.0] * 11]), r"column 2 \(allowed \[-4, 4\]\)"),
    ],
)
def test_bad_inputs_raise_named_errors(lander, bad, match):
    with pytest.raises(ValueError, match=match):
        lander.features(bad)
