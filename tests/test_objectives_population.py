"""Scoring one pool for P participants together: samples ``[P, M, d]`` -> scores ``[P, K]``.

Each participant's row is computed by the same kernels, on the same chunk boundaries and on a
fresh ``[d, M]`` weight matrix, as the single objective over that participant's samples, so
every comparison here is exact (``torch.equal``), not a tolerance.
"""

import pytest
import torch

from torchpref.objectives import InformationGain, VolumeRemoval, two_stage_scores
from torchpref.parallel import map_rows, map_rows_batched

from .conftest import unit_rows

# every objective and noise model it is defined for; chunk=7 puts several chunks (one partial)
# in each participant's K = 40 rows
CASES = [
    pytest.param(VolumeRemoval, {"likelihood": "paper"}, id="volume_removal-paper"),
    pytest.param(VolumeRemoval, {"likelihood": "softmax"}, id="volume_removal-softmax"),
    pytest.param(InformationGain, {"likelihood": "softmax"}, id="information_gain-softmax"),
    pytest.param(InformationGain, {"likelihood": "weak", "delta": 0.5}, id="information_gain-weak"),
]


def population(P: int = 5, M: int = 30, d: int = 3, seed: int = 0) -> torch.Tensor:
    return torch.stack([unit_rows(M, d, seed=seed + p) for p in range(P)])


def pool(K: int = 40, d: int = 3, seed: int = 9) -> torch.Tensor:
    return 3 * torch.randn(K, d, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("cls, options", CASES)
@pytest.mark.parametrize("chunk", [7, None])
def test_batched_scores_are_the_stack_of_single_scores(cls, options, chunk):
    W, psi = population(), pool()
    together = cls(W, chunk=chunk, workers=2, **options)(psi)
    alone = torch.stack([cls(W[p], chunk=chunk, workers=2, **options)(psi) for p in range(len(W))])
    assert together.shape == (5, 40)
    assert torch.equal(together, alone)


@pytest.mark.parametrize("cls, options", CASES)
def test_batched_scores_do_not_depend_on_the_worker_count(cls, options):
    W, psi = population(), pool()
    one = cls(W, chunk=7, workers=1, **options)(psi)
    two = cls(W, chunk=7, workers=2, **options)(psi)
    assert torch.equal(one, two)


@pytest.mark.parametrize("cls, options", CASES)
def test_one_participant_is_the_single_objective(cls, options):
    W, psi = population(P=1), pool()
    batched = cls(W, chunk=7, **options)(psi)
    single = cls(W[0], chunk=7, **options)(psi)
    assert batched.shape == (1, 40) and single.shape == (40,)
    assert torch.equal(batched[0], single)


@pytest.mark.parametrize("cls, options", CASES)
def test_the_differentiable_path_matches_per_participant(cls, options):
    # the autograd path loops over participants; same values as scoring each alone
    W, psi = population(P=3), pool(K=10).requires_grad_()
    together = cls(W, **options)(psi)
    alone = torch.stack([cls(W[p], **options)(psi) for p in range(3)])
    assert together.requires_grad and torch.equal(together, alone)
    together.sum().backward()
    assert psi.grad is not None and torch.isfinite(psi.grad).all()


@pytest.mark.parametrize("cls, options", CASES)
def test_two_stage_batched_equals_per_participant_two_stage(cls, options):
    W, psi = population(P=4), pool()
    objective = cls(W, chunk=7, **options)
    gens = [torch.Generator().manual_seed(10 + p) for p in range(4)]
    values, index = two_stage_scores(objective, psi, keep=6, subset=9, generator=gens)
    assert values.shape == (4, 40) and index.shape == (4, 6)
    for p in range(4):
        v, i = two_stage_scores(
            cls(W[p], chunk=7, **options),
            psi,
            keep=6,
            subset=9,
            generator=torch.Generator().manual_seed(10 + p),
        )
        assert torch.equal(values[p], v) and torch.equal(index[p], i)


def test_one_generator_draws_the_participants_subsets_in_turn():
    W, psi = population(P=3), pool()
    values, index = two_stage_scores(
        InformationGain(W), psi, keep=5, subset=8, generator=torch.Generator().manual_seed(4)
    )
    shared = torch.Generator().manual_seed(4)
    for p in range(3):
        v, i = two_stage_scores(InformationGain(W[p]), psi, keep=5, subset=8, generator=shared)
        assert torch.equal(values[p], v) and torch.equal(index[p], i)


def test_two_stage_for_one_participant_is_the_single_call():
    W, psi = population(P=1), pool()
    values, index = two_stage_scores(
        VolumeRemoval(W), psi, keep=5, subset=8, generator=[torch.Generator().manual_seed(2)]
    )
    v, i = two_stage_scores(
        VolumeRemoval(W[0]), psi, keep=5, subset=8, generator=torch.Generator().manual_seed(2)
    )
    assert torch.equal(values[0], v) and torch.equal(index[0], i)


@pytest.mark.parametrize("cls, options", CASES)
def test_with_samples_keeps_the_options_for_either_shape(cls, options):
    W = population(P=2)
    objective = cls(W[0], beta=2.0, chunk=7, **options)
    batched = objective.with_samples(W)
    assert batched.batched and batched.num_participants == 2 and batched.beta == 2.0
    assert batched.with_samples(W[1]).batched is False
    assert {k: getattr(batched, k) for k in options} == options
    assert "P=2, M=30, d=3" in repr(batched)


def test_map_rows_is_the_one_group_case_of_map_rows_batched():
    def square_sum(rows, scratch, out):
        torch.sum(rows * rows, -1, out=out[0])

    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(0))
    single = map_rows(square_sum, x, chunk=7, workers=2)
    groups = map_rows_batched(
        lambda g, rows, scratch, out: square_sum(rows * (g + 1), scratch, out), [x] * 3, 7
    )
    assert torch.equal(groups[0], single)
    assert torch.equal(groups[2], map_rows(square_sum, 3 * x, chunk=7, workers=1))


def test_wrong_shapes_are_named():
    W, psi = population(P=2, d=3), pool(d=3)
    with pytest.raises(ValueError, match=r"samples must be 2-D \[M, d\] .* or 3-D \[P, M, d\]"):
        InformationGain(torch.zeros(2, 3, 4, 5))
    with pytest.raises(ValueError, match="samples must not be empty"):
        InformationGain(torch.zeros(0, 30, 3))
    # `[P, M]` reads as `[M, d]` with d = M: the psi check names both shapes
    with pytest.raises(ValueError, match=r"psi must have 30 columns .*\(2, 30\) read as \[M, d\]"):
        InformationGain(W[:, :, 0])(psi)
    with pytest.raises(ValueError, match=r"psi must have 3 columns .*\(2, 30, 3\) read as \[P, M, d\]"):
        VolumeRemoval(W)(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="psi must be 2-D .* shared by every participant"):
        VolumeRemoval(W)(psi.expand(2, 40, 3))
    with pytest.raises(ValueError, match="one per participant \\(2\\); got 3"):
        two_stage_scores(VolumeRemoval(W), psi, keep=5, generator=[torch.Generator()] * 3)
