import pytest
import torch

from torchpref.users import SimulatedUser, random_w_true


def test_w_true_is_normalised_and_reproducible():
    user = SimulatedUser(torch.tensor([3.0, 4.0]))
    torch.testing.assert_close(user.w_true, torch.tensor([0.6, 0.8]))
    assert torch.equal(random_w_true(5, seed=2), random_w_true(5, seed=2))
    assert not torch.equal(random_w_true(5, seed=2), random_w_true(5, seed=3))
    assert random_w_true(5, seed=2).norm() == pytest.approx(1.0)


def test_oracle_answers_the_sign():
    user = SimulatedUser(torch.tensor([1.0, -1.0]), kind="oracle")
    psi = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 1.0], [0.0, 0.0]])
    assert user.answer(psi).tolist() == [1, -1, 1, 1]


def test_softmax_user_matches_bradley_terry_frequencies():
    user = SimulatedUser(torch.tensor([1.0, 0.0]), kind="softmax", beta=2.0, seed=0)
    psi = torch.tensor([[0.5, 0.0]]).repeat(20000, 1)
    share = (user.answer(psi) == 1).float().mean()
    expected = torch.sigmoid(torch.tensor(1.0))  # beta * w . psi = 1
    assert abs(float(share - expected)) < 0.015  # 4 standard errors at n = 20000


def test_softmax_user_is_seeded():
    psi = torch.rand(50, 3, generator=torch.Generator().manual_seed(0)) - 0.5
    a = SimulatedUser(torch.ones(3), seed=5).answer(psi)
    b = SimulatedUser(torch.ones(3), seed=5).answer(psi)
    assert torch.equal(a, b)


def test_bad_users_are_named():
    with pytest.raises(ValueError, match="all zeros"):
        SimulatedUser(torch.zeros(3))
    with pytest.raises(ValueError, match="unknown user 'grumpy'"):
        SimulatedUser(torch.ones(3), kind="grumpy")
    with pytest.raises(ValueError, match="psi must have 3 columns"):
        SimulatedUser(torch.ones(3)).answer(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="user beta must be positive"):
        SimulatedUser(torch.ones(3), beta=-1)


def test_w_true_that_float32_cannot_hold_is_refused():
    # 1e39 is a float64 that becomes inf in float32; normalising it would give NaN answers.
    with pytest.raises(ValueError, match=r"w_true holds 1 values beyond float32's range \(about 3.4e38\)"):
        SimulatedUser(torch.tensor([1e39, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="w_true holds 1 NaN or infinite values"):
        SimulatedUser([float("inf"), 1.0])
    with pytest.raises(ValueError, match="w_true holds 1 NaN or infinite values"):
        SimulatedUser(torch.tensor([float("nan"), 1.0]))
