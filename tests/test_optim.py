"""Non-batch query synthesis (torchpref.optim) and optimal behaviour (torchpref.behaviour)."""

from __future__ import annotations

import math

import pytest
import torch

from torchpref import envs, optim
from torchpref.behaviour import optimal_behaviour
from torchpref.finite_differences import FiniteDifferenceTask
from torchpref.objectives import InformationGain, VolumeRemoval
from torchpref.optim import QueryModule, from_unit, maximise_lbfgs, separation_penalty, synthesize_query
from torchpref.surrogate import fit_surrogate, surrogate_for

from .conftest import unit_rows

M = 200


class SmoothTask(envs.Task):
    """A small nonlinear task with a state part and uneven bounds: phi = tanh(A x_unit + c).

    ``z = 1 + 3``, ``d = 3``. With ``differentiable=False`` it stands in for a black-box
    simulator. Every features call records how far its inputs leave the bounds (no tolerance).
    """

    name = "smooth"
    feature_names = ("f0", "f1", "f2")

    def __init__(self, differentiable: bool = True):
        super().__init__([-0.6], [-0.4], [-0.01, 0.0, -3.0], [0.01, 2.0, 1.0], nominal_state=[-0.5])
        self.differentiable = differentiable
        g = torch.Generator().manual_seed(7)
        self.A = torch.randn(3, 4, generator=g, dtype=torch.float64)
        self.c = torch.randn(3, generator=g, dtype=torch.float64) * 0.3
        self.worst_violation = 0.0
        self.calls = 0

    def _features(self, inputs):
        low, high = self.bounds(inputs.dtype, inputs.device)
        violation = torch.maximum(low - inputs, inputs - high).max().item()
        self.worst_violation = max(self.worst_violation, violation)
        self.calls += 1
        x = (inputs - low) / (high - low) * 2 - 1
        return torch.tanh(x @ self.A.to(inputs).T + self.c.to(inputs))


class Pool:
    """A duck-typed pool: ``inputs [K, 2, z]``, ``features [K, 2, d]``, ``psi [K, d]``."""

    def __init__(self, task, inputs):
        self.inputs = inputs
        K, _, z = inputs.shape
        with torch.no_grad():
            self.features = task.features(inputs.reshape(2 * K, z)).reshape(K, 2, -1)
        self.psi = self.features[:, 0] - self.features[:, 1]


def random_pool(task, K: int, seed: int) -> Pool:
    g = torch.Generator().manual_seed(seed)
    return Pool(task, task.sample_inputs(2 * K, generator=g, dtype=torch.float64).reshape(K, 2, -1))


@pytest.fixture(scope="module")
def surrogate_pool() -> Pool:
    """The surrogate tests' pool of 200 ``SmoothTask`` queries, READ-ONLY: the surrogate is fitted
    once per pool and task name (``surrogate_for``), so the black-box search and both polishes
    share one fit (``SmoothTask``'s features do not depend on ``differentiable``)."""
    return random_pool(SmoothTask(), 200, seed=32)


def objectives(d: int, seed: int = 0):
    W = unit_rows(M, d, seed=seed, dtype=torch.float64)
    return {
        "vr_paper": VolumeRemoval(W, likelihood="paper"),
        "vr_softmax": VolumeRemoval(W, likelihood="softmax"),
        "info_gain": InformationGain(W),
    }


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---- the batched L-BFGS -----------------------------------------------------------------
def negative_rosenbrock(x: torch.Tensor) -> torch.Tensor:
    """Row by row: -((1 - x0)^2 + 100 (x1 - x0^2)^2), maximal at (1, 1)."""
    return -((1 - x[:, 0]) ** 2 + 100 * (x[:, 1] - x[:, 0] ** 2) ** 2)


def test_batched_lbfgs_solves_each_row_on_its_own():
    x0 = torch.tensor([[-1.2, 1.0], [0.0, 0.0], [2.0, -1.0], [1.0, 1.0]], dtype=torch.float64)
    x, run = maximise_lbfgs(negative_rosenbrock, x0, max_iter=500)
    torch.testing.assert_close(x, torch.ones(4, 2, dtype=torch.float64), rtol=0, atol=1e-6)
    assert run.status == "converged" and run.iterations < 500
    # Rows are independent: a row alone follows the same path as in the batch.
    for i in range(3):
        alone, _ = maximise_lbfgs(negative_rosenbrock, x0[i : i + 1], 500)
        torch.testing.assert_close(alone, x[i : i + 1], rtol=0, atol=1e-12)


# ---- synthesis on LDS ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["vr_paper", "vr_softmax", "info_gain"])
def test_synthesised_query_is_at_least_the_best_pool_query(name):
    task = envs.make("lds", dim=4)
    objective = objectives(4)[name]
    pool = random_pool(task, 300, seed=1)
    best_pool = float(objective(pool.psi).max())
    result = synthesize_query(task, objective, pool=pool, generator=gen(2))
    assert result.gradient == "autograd"
    assert result.starts == 8 + 4
    assert result.pool_value == pytest.approx(best_pool, abs=1e-12)
    assert result.value >= best_pool - 1e-12
    # The reported value and psi are the query's own (LDS: phi = u, so psi = A - B).
    assert torch.allclose(result.psi, result.inputs[0] - result.inputs[1], atol=1e-12)
    assert result.value == pytest.approx(float(objective(result.psi[None])[0]), abs=1e-12)
    if name != "vr_softmax":  # the softmax form's maximum 0.5 is nearly reached by the pool already
        assert result.value > best_pool + 0.02


def test_excluded_pool_queries_are_not_starts():
    task = envs.make("lds", dim=4)
    objective = objectives(4)["vr_paper"]
    pool = random_pool(task, 100, seed=3)
    values = objective(pool.psi)
    exclude = values >= values.sort(descending=True).values[2]  # the three best
    result = synthesize_query(task, objective, pool=pool, exclude=exclude, max_iter=1, generator=gen(0))
    assert result.pool_value == pytest.approx(float(values[~exclude].max()), abs=1e-12)
    with pytest.raises(ValueError, match="exclude must be a bool tensor of shape"):
        synthesize_query(task, objective, pool=pool, exclude=exclude[:5])


def test_even_one_iteration_never_returns_worse_than_the_pool():
    task = envs.make("lds", dim=4)
    objective = objectives(4)["vr_paper"]
    pool = random_pool(task, 300, seed=3)
    result = synthesize_query(task, objective, pool=pool, max_iter=1, num_starts=1, generator=gen(0))
    assert result.value >= float(objective(pool.psi).max()) - 1e-12


def test_information_gain_on_lds_reaches_the_box_corners_on_both_paths():
    # Under IG on LDS a longer psi is more informative along every sample, so the maximiser has
    # |psi| at the box's largest (A and B opposite corners). Both gradient paths must find it.
    task = envs.make("lds", dim=3)
    objective = objectives(3)["info_gain"]
    auto = synthesize_query(task, objective, generator=gen(0), num_starts=4, pool_starts=0)
    fd = synthesize_query(
        task, objective, generator=gen(0), num_starts=4, pool_starts=0, gradient="finite_difference"
    )
    assert auto.gradient == "autograd" and fd.gradient == "finite_difference"
    assert fd.value == pytest.approx(auto.value, abs=1e-4)
    assert auto.psi.abs().min() == pytest.approx(2.0, abs=1e-3)


# ---- gradients ----------------------------------------------------------------------------
def central_difference(module: QueryModule, h: float = 1e-6) -> torch.Tensor:
    theta = module.box.theta
    grad = torch.zeros_like(theta)
    flat, gflat = theta.data.view(-1), grad.view(-1)
    with torch.no_grad():
        for i in range(flat.numel()):
            keep = float(flat[i])
            flat[i] = keep + h
            up = float(module().sum())
            flat[i] = keep - h
            down = float(module().sum())
            flat[i] = keep
            gflat[i] = (up - down) / (2 * h)
    return grad


def autograd_gradient(module: QueryModule) -> torch.Tensor:
    module.zero_grad()
    module().sum().backward()
    return module.box.theta.grad.clone()


@pytest.mark.parametrize("task_name", ["lds", "driver", "smooth"])
@pytest.mark.parametrize("name", ["vr_softmax", "info_gain"])
def test_gradient_equals_finite_differences_on_smooth_objectives(task_name, name):
    task = (
        SmoothTask()
        if task_name == "smooth"
        else envs.make(task_name, **({"dim": 4} if task_name == "lds" else {}))
    )
    objective = objectives(task.feature_dim, seed=4)[name]
    low, high = task.bounds()
    init = task.sample_inputs(6, generator=gen(5), dtype=torch.float64).reshape(3, 2, -1)
    module = QueryModule(task, objective, init, low, high, min_separation=1e-3)
    exact, approx = autograd_gradient(module), central_difference(module)
    assert exact.abs().max() > 1e-4  # not a vacuous comparison
    torch.testing.assert_close(exact, approx, rtol=1e-5, atol=1e-8)


def test_gradient_equals_finite_differences_for_the_paper_form_away_from_kinks():
    # The paper form has kinks where some y_m = 0 and where its two terms are equal; choose
    # points where every |y_m| and the gap between the terms exceed what a step of h can cross.
    task = envs.make("lds", dim=4)
    objective = objectives(4, seed=6)["vr_paper"]
    W = objective.samples
    candidates = task.sample_inputs(400, generator=gen(8), dtype=torch.float64).reshape(200, 2, 4)
    psi = candidates[:, 0] - candidates[:, 1]
    y = psi @ W.T
    pos = (1 - torch.exp(-torch.relu(y))).mean(1)
    neg = (1 - torch.exp(-torch.relu(-y))).mean(1)
    smooth = (y.abs().min(1).values > 1e-3) & ((pos - neg).abs() > 1e-3)
    init = candidates[smooth][:3]
    assert init.shape[0] == 3
    low, high = task.bounds()
    module = QueryModule(task, objective, init, low, high, min_separation=1e-3)
    exact, approx = autograd_gradient(module), central_difference(module, h=1e-7)
    assert exact.abs().max() > 1e-4
    torch.testing.assert_close(exact, approx, rtol=1e-5, atol=1e-8)


def test_separation_penalty_is_zero_from_min_separation_on():
    psi = torch.tensor([[0.0, 0.0], [0.5e-3, 0.0], [1e-3, 0.0], [0.3, 0.4]], dtype=torch.float64)
    expected = torch.tensor([1.0, 0.75, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(separation_penalty(psi, 1e-3), expected)
    assert separation_penalty(psi, 0.0).abs().max() == 0


# ---- bounds, determinism, degeneracy ----------------------------------------------------------
def test_the_box_map_never_rounds_outside_the_bounds():
    # In floating point -0.6 + (-0.4 - -0.6) * 1 is -0.39999999999999997 > -0.4.
    low = torch.tensor([-0.6, -3.0, 0.1], dtype=torch.float64)
    high = torch.tensor([-0.4, 0.7, 0.3], dtype=torch.float64)
    for u in (torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)):
        x = from_unit(u, low, high)
        assert bool(((x >= low) & (x <= high)).all())
    assert torch.equal(from_unit(torch.ones(3, dtype=torch.float64), low, high), high)


@pytest.mark.parametrize("gradient", ["autograd", "finite_difference"])
def test_bounds_are_never_violated_even_from_pool_starts_on_the_boundary(gradient):
    task = SmoothTask()
    low, high = task.bounds()
    g = gen(9)
    inputs = task.sample_inputs(40, generator=g, dtype=torch.float64).reshape(20, 2, 4)
    corner = torch.where(torch.rand(20, 2, 4, generator=g, dtype=torch.float64) < 0.5, low, high)
    inputs[:10] = corner[:10]  # ten pool queries sit on the corners of the box
    pool = Pool(task, inputs)
    objective = objectives(3, seed=10)["info_gain"]
    task.worst_violation = -math.inf
    result = synthesize_query(
        task, objective, pool=pool, pool_starts=6, num_starts=3, gradient=gradient, max_iter=15, generator=g
    )
    assert task.worst_violation <= 0.0  # every input the task ever saw lay inside the box
    assert bool(((result.inputs >= low) & (result.inputs <= high)).all())
    assert result.value >= result.pool_value


@pytest.mark.parametrize("gradient", ["autograd", "finite_difference"])
def test_synthesis_is_deterministic_under_a_seed(gradient):
    task = envs.make("lds", dim=4)
    objective = objectives(4)["vr_paper"]
    kw = {"gradient": gradient, "num_starts": 3, "max_iter": 10}
    a = synthesize_query(task, objective, generator=gen(11), **kw)
    b = synthesize_query(task, objective, generator=gen(11), **kw)
    c = synthesize_query(task, objective, generator=gen(12), **kw)
    assert torch.equal(a.inputs, b.inputs) and a.value == b.value and a.iterations == b.iterations
    assert not torch.equal(a.inputs, c.inputs)


def test_softmax_volume_removal_never_returns_coinciding_sides():
    # The softmax form is maximal (0.5) at psi = 0. Pool queries with A == B score exactly 0.5
    # and would win without the guard.
    task = envs.make("lds", dim=4)
    objective = objectives(4)["vr_softmax"]
    pool = random_pool(task, 50, seed=13)
    pool.inputs[:5, 1] = pool.inputs[:5, 0]
    pool = Pool(task, pool.inputs)
    assert float(objective(pool.psi[:5]).min()) == 0.5
    for min_separation in (1e-3, 0.5):
        result = synthesize_query(
            task, objective, pool=pool, min_separation=min_separation, generator=gen(14)
        )
        assert float(result.psi.norm()) >= min_separation
        assert result.value <= 0.5


# ---- black-box path ---------------------------------------------------------------------
def test_paper_style_path_uses_capped_finite_differences():
    task = SmoothTask(differentiable=False)
    objective = objectives(3, seed=15)["vr_paper"]
    pool = random_pool(task, 30, seed=16)
    result = synthesize_query(task, objective, pool=pool, generator=gen(17), gradient="finite_difference")
    assert result.gradient == "finite_difference"
    assert result.starts == 2 + 1  # the smaller default caps
    assert result.iterations <= 3 * 20
    assert result.evaluations <= 3 * 20 * (4 * 4 + 2)
    assert result.value >= float(objective(pool.psi).max()) - 1e-12
    # A hard cap on simulator calls: one features call per evaluation plus one for the choice.
    task.calls = 0
    capped = synthesize_query(
        task, objective, pool=pool, generator=gen(17), max_evals=30, gradient="finite_difference"
    )
    assert capped.evaluations <= 3 * 30 and task.calls == capped.evaluations + 1
    assert capped.status == "max_iter"
    with pytest.raises(ValueError, match="not differentiable"):
        synthesize_query(task, objective, gradient="autograd")


def test_black_box_task_optimises_through_a_surrogate_and_asks_an_exact_query(surrogate_pool):
    task = SmoothTask(differentiable=False)
    objective = objectives(3, seed=23)["info_gain"]
    pool = surrogate_pool
    task.calls = 0
    result = synthesize_query(task, objective, pool=pool, generator=gen(25))
    assert result.gradient == "surrogate" and result.starts == 8 + 8
    # the surrogate is fitted once per pool, from its 400 sides topped up with random inputs
    surrogate = surrogate_for(task, pool)
    assert surrogate is surrogate_for(task, pool) and min(surrogate.r2) > 0.9
    # the answered query is simulated for real: its psi and value are the task's, not the net's
    phi = task.features(result.inputs)
    torch.testing.assert_close(result.psi, phi[0] - phi[1], rtol=0, atol=1e-12)
    assert result.value == pytest.approx(float(objective(result.psi[None])[0]), abs=1e-12)
    assert result.value >= float(objective(pool.psi).max()) - 1e-12
    assert result.source == "optimised"  # the search improved on every pool start
    # the real task saw the top-up and the final choice only, never the search's evaluations
    task.calls = 0
    synthesize_query(task, objective, pool=pool, generator=gen(26))
    assert task.calls == 1
    fd = synthesize_query(task, objective, pool=pool, generator=gen(25), gradient="finite_difference")
    assert result.value >= 0.98 * fd.value


def test_a_differentiable_task_that_asks_for_the_surrogate_gets_it_polished_through_autograd(surrogate_pool):
    task = SmoothTask(differentiable=True)
    task.surrogate_synthesis = True
    objective = objectives(3, seed=31)["info_gain"]
    pool = surrogate_pool
    polished = synthesize_query(task, objective, pool=pool, generator=gen(33))
    assert polished.gradient == "surrogate"
    raw = synthesize_query(task, objective, pool=pool, generator=gen(33), polish=0)
    exact = synthesize_query(task, objective, pool=pool, generator=gen(33), gradient="autograd")
    # the polish starts from the surrogate's best candidates, so it only adds better ones
    assert polished.value >= raw.value - 1e-12 and polished.value >= 0.999 * exact.value
    phi = task.features(polished.inputs)
    torch.testing.assert_close(polished.psi, phi[0] - phi[1], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="polish refines surrogate candidates"):
        synthesize_query(task, objective, pool=pool, gradient="autograd", polish=2)
    with pytest.raises(ValueError, match="polish refines surrogate candidates"):
        synthesize_query(SmoothTask(differentiable=False), objective, pool=pool, polish=1)


def test_forward_differences_give_the_tasks_gradient_without_leaving_the_bounds():
    task = SmoothTask(differentiable=True)
    low, high = task.bounds(torch.float64, "cpu")
    x = low + (high - low) * torch.rand(6, 4, generator=gen(40), dtype=torch.float64)
    x[0], x[1, 2] = high, high[2]  # at the upper bound the step goes backwards
    weights = torch.randn(6, 3, generator=gen(41), dtype=torch.float64)
    exact = x.clone().requires_grad_()
    (task.features(exact) * weights).sum().backward()
    task.worst_violation = 0.0
    moved = x.clone().requires_grad_()
    phi = FiniteDifferenceTask(task).features(moved)
    (phi * weights).sum().backward()
    assert task.worst_violation <= 0.0
    torch.testing.assert_close(phi.detach(), task.features(x), rtol=0, atol=0)
    torch.testing.assert_close(moved.grad, exact.grad, rtol=1e-2, atol=5e-4)  # truncation error O(step)


@pytest.fixture
def fd_polishes(monkeypatch) -> list:
    """The ``FiniteDifferenceTask``s the polish builds, each counting its ``rollouts`` (its
    differentiable calls, one batched simulation each)."""
    built = []

    class Counted(FiniteDifferenceTask):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            built.append(self)
            self.rollouts = 0

        def features(self, inputs):
            self.rollouts += bool(torch.is_grad_enabled() and inputs.requires_grad)
            return super().features(inputs)

    monkeypatch.setattr(optim, "FiniteDifferenceTask", Counted)
    return built


def test_a_task_with_costly_gradients_is_polished_through_forward_differences(fd_polishes, surrogate_pool):
    task = SmoothTask(differentiable=True)
    task.cheap_gradients = False  # as the MountainCar twin: the surrogate, then the polish
    objective = objectives(3, seed=31)["info_gain"]
    pool = surrogate_pool
    built = fd_polishes
    polished = synthesize_query(task, objective, pool=pool, generator=gen(33))
    assert polished.gradient == "surrogate" and len(built) == 1
    # each rollout is costly: the start, then at most a capped line search per iteration
    assert 1 < built[0].rollouts <= 1 + optim.FD_POLISH_ITER * optim.FD_POLISH_LINE_SEARCH
    raw = synthesize_query(task, objective, pool=pool, generator=gen(33), polish=0)
    exact = synthesize_query(task, objective, pool=pool, generator=gen(33), gradient="autograd")
    assert polished.value >= raw.value - 1e-12 and polished.value >= 0.999 * exact.value
    phi = task.features(polished.inputs)
    torch.testing.assert_close(polished.psi, phi[0] - phi[1], rtol=0, atol=1e-12)


def test_the_polish_is_skipped_where_the_best_candidate_is_at_the_objectives_upper_bound(
    fd_polishes, surrogate_pool
):
    task = SmoothTask(differentiable=True)
    task.cheap_gradients = False
    objective = objectives(3, seed=31)["vr_softmax"]
    pool = surrogate_pool
    built = fd_polishes
    unpolished = synthesize_query(task, objective, pool=pool, generator=gen(33), polish=0)
    objective.upper_bound = unpolished.value + 0.5 * optim.POLISH_SKIP_GAP  # the best is already there
    at_bound = synthesize_query(task, objective, pool=pool, generator=gen(33))
    assert not built and at_bound.value == unpolished.value
    torch.testing.assert_close(at_bound.inputs, unpolished.inputs, rtol=0, atol=0)
    objective.upper_bound = unpolished.value + 2 * optim.POLISH_SKIP_GAP
    synthesize_query(task, objective, pool=pool, generator=gen(33))
    assert len(built) == 1
    # what makes skipping safe: volume removal never exceeds its bound, however sharp the samples
    W, psi = unit_rows(500, 3, seed=5, dtype=torch.float64), torch.randn(4000, 3, generator=gen(6)) * 3
    for likelihood in ("paper", "softmax"):
        for scale in (0.1, 1.0, 30.0):
            values = VolumeRemoval(W * scale, likelihood=likelihood)(psi.double())
            assert float(values.max()) <= VolumeRemoval.upper_bound
    assert InformationGain.upper_bound is None


def test_surrogate_fit_checks_its_rows():
    task = SmoothTask(differentiable=False)
    x = task.sample_inputs(30, generator=gen(27), dtype=torch.float64)
    with pytest.raises(ValueError, match="at least 20 trajectories"):
        fit_surrogate(task, x[:10], task.features(x[:10]))
    with pytest.raises(ValueError, match="surrogate features must be 30 x 3"):
        fit_surrogate(task, x, task.features(x)[:, :2])
    bad = task.features(x)
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="surrogate features"):
        fit_surrogate(task, x, bad)


# ---- optimal behaviour ------------------------------------------------------------------
def test_optimal_behaviour_on_lds_is_the_sign_of_w():
    task = envs.make("lds", dim=5)
    w = torch.tensor([0.3, -0.7, 0.05, -0.2, 0.6], dtype=torch.float64)
    result = optimal_behaviour(task, w, generator=gen(18))
    assert result.method == "autograd_lbfgs"
    torch.testing.assert_close(result.inputs, torch.sign(w), rtol=0, atol=1e-9)
    assert result.reward == pytest.approx(float(w.abs().sum()), abs=1e-9)
    torch.testing.assert_close(result.features, result.inputs)


def test_optimal_behaviour_keeps_the_state_and_beats_every_pool_side():
    task = SmoothTask()
    w = torch.tensor([1.0, -0.5, 0.25], dtype=torch.float64)
    pool = random_pool(task, 40, seed=19)
    state = torch.tensor([-0.45], dtype=torch.float64)
    result = optimal_behaviour(task, w, state=state, pool=pool, generator=gen(20), num_starts=4)
    assert result.inputs[0] == state[0]
    sides = pool.inputs.reshape(-1, 4).clone()
    sides[:, 0] = state[0]
    assert result.reward >= float((task.features(sides) @ w).max()) - 1e-12
    assert result.reward == pytest.approx(float(task.features(result.inputs[None])[0] @ w), abs=1e-12)


def test_optimal_behaviour_on_a_black_box_task_is_pool_then_local_search():
    task = SmoothTask(differentiable=False)
    w = torch.tensor([0.2, 0.9, -0.4], dtype=torch.float64)
    pool = random_pool(task, 40, seed=21)
    sides = pool.inputs.reshape(-1, 4).clone()
    sides[:, 0] = task.nominal_state[0]
    best_side = float((task.features(sides) @ w).max())
    result = optimal_behaviour(task, w, pool=pool, generator=gen(22), num_starts=8, max_iter=20)
    assert result.method == "pool_local_search"
    assert result.inputs[0] == task.nominal_state[0]
    assert result.reward > best_side  # the local search improved on the best side
    low, high = task.bounds()
    assert bool(((result.inputs >= low) & (result.inputs <= high)).all())
    again = optimal_behaviour(task, w, pool=pool, generator=gen(22), num_starts=8, max_iter=20)
    assert torch.equal(result.inputs, again.inputs)


# ---- bad input ----------------------------------------------------------------------------
def test_optimal_behaviour_asked_of_optim_names_its_module():
    # torchpref.optim is the lower module and does not import torchpref.behaviour back.
    from torchpref import optim

    with pytest.raises(AttributeError, match="from torchpref.behaviour import optimal_behaviour"):
        optim.optimal_behaviour  # noqa: B018


def test_bad_inputs_are_named():
    lds, smooth = envs.make("lds", dim=4), SmoothTask()
    objective = objectives(4)["vr_paper"]
    with pytest.raises(ValueError, match="w must have 4 entries"):
        optimal_behaviour(lds, torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="all zeros"):
        optimal_behaviour(lds, torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        optimal_behaviour(lds, torch.tensor([1.0, math.nan, 0.0, 0.0]))
    w3 = torch.ones(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="state must have 1 entries"):
        optimal_behaviour(smooth, w3, state=torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"outside the bounds \[-0.6, -0.4\]"):
        optimal_behaviour(smooth, w3, state=torch.tensor([0.3], dtype=torch.float64))
    with pytest.raises(ValueError, match="num_starts must be a positive integer"):
        optimal_behaviour(lds, torch.ones(4, dtype=torch.float64), num_starts=0)
    with pytest.raises(ValueError, match="num_starts must be a positive integer"):
        synthesize_query(lds, objective, num_starts=0)
    with pytest.raises(ValueError, match="objective has 3 features but task 'lds' has 4"):
        synthesize_query(lds, objectives(3)["vr_paper"])
    with pytest.raises(ValueError, match="unknown gradient 'exact'; known: auto, autograd"):
        synthesize_query(lds, objective, gradient="exact")
    with pytest.raises(ValueError, match="pool inputs must be K x 2 x 4"):
        synthesize_query(lds, objective, pool=random_pool(envs.make("lds", dim=3), 5, seed=0))


def test_the_surrogates_adam_steps_as_torch_optim_adam_does_under_a_schedule():
    from torchpref.adam import Adam

    def fit(make, set_lr):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.SiLU(), torch.nn.Linear(8, 2))
        x, y = torch.randn(40, 3), torch.randn(40, 2)
        opt = make(list(net.parameters()))
        for step in range(25):
            set_lr(opt, 1e-2 * 0.5 * (1 + math.cos(math.pi * step / 25)))
            opt.zero_grad()
            (net(x) - y).pow(2).mean().backward()
            opt.step()
        return [p.detach() for p in net.parameters()]

    def torch_lr(opt, lr):
        for group in opt.param_groups:
            group["lr"] = lr

    ours = fit(lambda p: Adam(p, lr=1e-2), Adam.set_lr)
    theirs = fit(lambda p: torch.optim.Adam(p, lr=1e-2), torch_lr)
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))  # the same arithmetic, bit for bit
    constant = fit(lambda p: Adam(p, lr=1e-2), lambda opt, lr: None)
    assert not torch.equal(ours[0], constant[0])  # the schedule acts
