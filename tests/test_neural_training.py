"""Training on every answer, residual features, the ensemble's information gain and true features."""

from __future__ import annotations

import json
import math

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.errors import UnsupportedError, ValidationError
from torchpref.features import (
    MLPFeatures,
    NeuralActiveLearner,
    Normaliser,
    Residual,
    ResidualFeatures,
    TaskFeatures,
)
from torchpref.features.training import (
    Adam,
    Member,
    TrainConfig,
    choose_steps,
    exact_head,
    extend_roles,
    fold_curves,
    train_member,
)
from torchpref.features.trajectories import RawTrajectories, TrajectorySource
from torchpref.learner.ensemble import binary_entropy, ensemble_disagreement, train_members
from torchpref.objectives import InformationGain
from torchpref.users import TrueFeaturesUser, load_true_features

from .golden import cases


def first_coordinate(states, actions, lengths):
    """A true feature for LDS tests: the first state coordinate, squared ([N, 1])."""
    return states[:, 0, :1] ** 2


def lds_source(n: int, seed: int, dim: int = 2):
    task = envs.make("lds", dim=dim)
    g = torch.Generator().manual_seed(seed)
    inputs = task.sample_inputs(n, generator=g)
    r = task.rollout(inputs)
    raw = RawTrajectories.from_rollout(r.states, r.lengths, r.actions)
    return task, inputs, TrajectorySource(None, torch.zeros(0, 2, dtype=torch.long), raw=raw)


def answered(task, inputs, w, seed, beta=10.0):
    phi = task.features(inputs).float()
    pairs = torch.arange(inputs.shape[0]).reshape(-1, 2)
    psi = phi[pairs[:, 0]] - phi[pairs[:, 1]]
    g = torch.Generator().manual_seed(seed)
    y = torch.where(torch.rand(psi.shape[0], generator=g) < torch.sigmoid(beta * psi @ w), 1, -1)
    return pairs, psi, y


def test_with_the_tasks_features_the_default_training_is_the_exact_penalised_fit():
    # the earlier default (bootstrap, held-out fifth, early stopping) lands elsewhere
    task, inputs, source = lds_source(400, 0)
    pairs, psi, y = answered(task, inputs, torch.tensor([0.6, -0.8]), 1)
    member = Member(TaskFeatures(task))
    stats = train_member(member, source, pairs, y, TrainConfig(), torch.Generator().manual_seed(0))
    decay = TrainConfig().head_decay * psi.pow(2).mean(0)
    want = exact_head(psi, y.float(), torch.ones(len(y)), decay)
    torch.testing.assert_close(member.weight.double(), want, rtol=1e-4, atol=1e-4)
    assert stats["epochs"] == 0  # no net parameters: nothing but the head to fit
    with torch.random.fork_rng(devices=[]):  # the early-stopped fit depends on the head's initialisation
        torch.manual_seed(0)
        old = Member(TaskFeatures(task))
    train_member(old, source, pairs, y, TrainConfig.legacy(), torch.Generator().manual_seed(0))
    assert (old.weight - member.weight).norm() > 0.1 * member.weight.norm()


def test_steps_are_chosen_by_k_fold_at_least_the_minimum_and_refits_start_from_the_initialisation():
    task, inputs, source = lds_source(120, 2)
    pairs, _, y = answered(task, inputs, torch.tensor([1.0, 0.0]), 3)
    torch.manual_seed(0)
    member = Member(MLPFeatures(2, 2, hidden=8, normaliser=Normaliser.fit(source.take(torch.arange(120))[0])))
    initial = {k: v.clone() for k, v in member.state_dict().items()}
    config = TrainConfig(epochs=40, min_steps=15)
    stats = train_member(member, source, pairs, y, config, torch.Generator().manual_seed(0), initial=initial)
    assert 15 <= stats["epochs"] <= 40 and not math.isnan(stats["val_loss"])
    # a given number of steps from the same initialisation gives the same member, whatever it was
    again = Member(MLPFeatures(2, 2, hidden=8, normaliser=member.net.normaliser))
    for m in (member, again):
        train_member(m, source, pairs, y, config, torch.Generator(), initial=initial, steps=7)
    for a, b in zip(member.state_dict().values(), again.state_dict().values()):
        torch.testing.assert_close(a, b)


def test_the_ensemble_chooses_its_steps_once_from_one_fold_fit_per_member():
    task, inputs, source = lds_source(60, 2)
    pairs, _, y = answered(task, inputs, torch.tensor([1.0, 0.0]), 3)
    norm = Normaliser.fit(source.take(torch.arange(60))[0])
    members = []
    for seed in (0, 1):  # two members, three folds: member 0 fits folds 0 and 2, member 1 fold 1
        torch.manual_seed(seed)
        members.append(Member(MLPFeatures(2, 2, hidden=4, normaliser=norm)))
    initial = [{k: v.clone() for k, v in m.state_dict().items()} for m in members]
    config = TrainConfig(epochs=30, min_steps=5)
    steps, steps_n, cv = [None, None], [0, 0], [{}, {}]
    streams = [torch.Generator().manual_seed(s) for s in (7, 8)]
    stats = train_members(
        members, source, pairs, y, config, "cpu", 1, streams=streams, roles=[None, None],
        initial=initial, steps=steps, steps_n=steps_n, cv_stats=cv,
    )  # fmt: skip
    g = torch.Generator().manual_seed(7)
    extend_roles(None, len(y), config, g)  # each member's roles are drawn first, then member 0's split
    order = torch.randperm(len(y), generator=g)
    curves = [*fold_curves(members[0], source, pairs, y, config, order, [0, 2], initial=initial[0]),
              *fold_curves(members[1], source, pairs, y, config, order, [1], initial=initial[1])]  # fmt: skip
    want, want_stats = choose_steps(curves, config)
    assert steps == [want, want] and steps_n == [30, 30] and cv == [want_stats, want_stats]
    assert [s["epochs"] for s in stats] == [want, want] and stats[0]["val_loss"] == want_stats["val_loss"]
    # a file saved before the shared choice keeps each member's own
    assert not TrainConfig.from_saved({"epochs": 150}).shared_folds and TrainConfig().shared_folds


def test_adam_takes_the_textbook_steps():
    w = torch.tensor([1.0, -2.0], dtype=torch.float64, requires_grad=True)
    opt = Adam([{"params": [w], "weight_decay": 0.1}], lr=0.01)
    m = v = torch.zeros(2, dtype=torch.float64)
    want = w.detach().clone()
    for t in (1, 2):
        loss = (w**3).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        g = 3 * want**2 + 0.1 * want
        m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
        want = want - 0.01 * (m / (1 - 0.9**t)) / ((v / (1 - 0.999**t)).sqrt() + 1e-8)
        assert float((w.detach() - want).abs().max()) < 1e-12


def test_the_mlp_without_gradients_is_the_same_function():
    net = MLPFeatures(
        3, 2, hidden=5, layers=3, normaliser=Normaliser(torch.tensor([1.0, 0, -1]), torch.rand(3) + 0.5)
    )
    states = torch.randn(7, 6, 3, generator=torch.Generator().manual_seed(0))
    for lengths in (None, torch.tensor([6, 1, 3, 6, 2, 5, 4])):
        with_grad = net(states, None, lengths)
        with torch.no_grad():
            assert float((net(states, None, lengths) - with_grad).abs().max()) < 1e-6


def test_the_disagreement_term_makes_the_ensembles_information_gain():
    g = torch.Generator().manual_seed(0)
    psi = torch.randn(2, 30, 3, generator=g)  # [E, K, d]
    samples = torch.nn.functional.normalize(torch.randn(2, 40, 3, generator=g), dim=-1)
    beta = 2.0
    p = torch.sigmoid(beta * torch.einsum("ekd,emd->ekm", psi, samples)).double()  # [E, K, M]
    whole = binary_entropy(p.mean((0, 2))) - binary_entropy(p).mean((0, 2))  # H[E_e E_w p] - E_e E_w H[p]
    own = torch.stack([InformationGain(s, beta=beta)(x) for x, s in zip(psi, samples)]).mean(0)
    torch.testing.assert_close(
        own + ensemble_disagreement(psi, samples, beta), whole.float(), atol=1e-5, rtol=0
    )
    same = ensemble_disagreement(psi[:1].expand(2, -1, -1), samples[:1].expand(2, -1, -1), beta)
    assert same.abs().max() < 1e-6 and ensemble_disagreement(psi, samples, beta).min() >= -1e-6


def test_residual_features_start_with_the_standardised_task_features():
    task = envs.make("lds", dim=2)
    states = task.rollout(task.sample_inputs(20, generator=torch.Generator().manual_seed(0))).states
    mean, std = torch.tensor([0.1, -0.2]), torch.tensor([2.0, 0.5])
    net = ResidualFeatures(TaskFeatures(task), MLPFeatures(2, 2), mean, std)
    out = net(states)
    assert out.shape == (20, 4) and net.task_dim == 2
    torch.testing.assert_close(out[:, :2], (TaskFeatures(task)(states) - mean) / std)


def small_run(features=None, queries=10, seed=0, **options):
    task = envs.make("lds", dim=2)
    pool = QueryPool.sample(task, 80, seed=0)
    from torchpref import ActiveLearner

    spec = features or Residual(ensemble=2, train=TrainConfig(epochs=20, min_steps=5))
    learner = ActiveLearner(
        pool, features=spec, task=task, batch_size=5, num_samples=40, seed=seed, **options
    )
    records = learner.run(SimulatedUser(torch.tensor([0.6, 0.8]), beta=5.0, seed=seed), queries)
    return learner, records


def test_a_residual_learner_reports_the_share_of_its_learned_part():
    learner, records = small_run()
    assert isinstance(learner, NeuralActiveLearner) and learner.residual and learner.disagreement
    assert learner.psi.shape == (80, 2 * 3) and learner.samples.shape == (2, 40, 3)
    share = records[-1].extra["scalars"]["features/learned_share"]
    assert 0.0 <= share <= 1.0 and share == learner.learned_share
    # a much tighter prior on the learned part leaves it less of the reward
    tight, tight_records = small_run(
        Residual(ensemble=2, train=TrainConfig(epochs=20, min_steps=5, learned_decay=1e4))
    )
    assert tight_records[-1].extra["scalars"]["features/learned_share"] < share


def test_members_rewards_are_put_on_one_scale():
    learner, _ = small_run()
    heads = [m.weight.clone() for m in learner.members]
    before = learner.reward(learner.source)
    with torch.no_grad():  # one member's reward ten times larger: the mixed reward is unchanged
        learner.members[0].log_scale += math.log(10.0)
    learner.psi_members[0] *= 10.0
    learner._reward_spread(torch.stack([learner.members[e].net(*learner.source.take(torch.arange(len(learner.source))))
                                        for e in range(2)]).detach())  # fmt: skip
    torch.testing.assert_close(learner.reward(learner.source), before, rtol=1e-4, atol=1e-4)
    assert heads[0].norm() > 0


def test_without_the_bayesian_head_each_member_scores_with_its_fitted_head():
    learner, _ = small_run(
        Residual(ensemble=2, train=TrainConfig(epochs=20, min_steps=5), bayesian_head=False)
    )
    assert learner.samples.shape == (2, 1, 3)
    torch.testing.assert_close(learner.samples.norm(dim=-1), torch.ones(2, 1))
    with pytest.raises(UnsupportedError, match="disagreement term"):
        small_run(Residual(ensemble=2, disagreement=True), objective="volume_removal", likelihood="paper")


def test_a_residual_run_saves_and_resumes_exactly(tmp_path):
    straight, straight_records = small_run(queries=15)
    half, _ = small_run(queries=10)
    half.save(tmp_path / "l.safetensors")
    task = envs.make("lds", dim=2)
    resumed = NeuralActiveLearner.load(tmp_path / "l.safetensors", QueryPool.sample(task, 80, seed=0), task)
    assert resumed.steps == half.steps and resumed.residual
    batch = resumed.ask()
    assert batch.indices.tolist() == straight_records[-1].indices


def test_the_learner_file_of_the_earlier_training_still_loads_as_it_was():
    task = envs.make("lds", dim=4)
    pool = QueryPool.sample(task, 300, seed=0)
    learner = NeuralActiveLearner.load(cases.HERE / "learner_neural_bootstrap.safetensors", pool)
    assert learner.train_config == TrainConfig(**{**json.loads(json.dumps(learner.saved_options["train"]))})
    assert learner.train_config.holdout == 0.2 and learner.train_config.bootstrap and not learner.disagreement
    assert learner.num_answered == 10 and len(learner.ask()) == 5


def test_a_user_with_true_features_of_its_own_answers_by_pool_index():
    psi_true = torch.tensor([[1.0, -2.0], [0.0, 3.0], [-1.0, 0.0]])
    user = TrueFeaturesUser(torch.tensor([0.0, 1.0]), psi_true, kind="oracle")
    from types import SimpleNamespace

    assert user.answer_batch(SimpleNamespace(indices=torch.tensor([2, 1, 0]))).tolist() == [1, 1, -1]
    with pytest.raises(ValidationError, match="psi_true"):
        TrueFeaturesUser(torch.tensor([0.0, 1.0]), torch.zeros(3, 3))
    fn = load_true_features("tests.test_neural_training:first_coordinate")
    assert fn is first_coordinate
    for bad, message in [("nocolon", "module:function"), ("no_such_module_x:f", "cannot import"),
                         ("tests.test_neural_training:nothing", "no function")]:  # fmt: skip
        with pytest.raises(ValidationError, match=message):
            load_true_features(bad)


def test_the_cli_runs_residual_features_on_true_features(tmp_path, monkeypatch):
    from .conftest import run_cli

    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run.json"
    run_cli(
        "run", "--task", "lds", "--task-dim", "2", "--pool-size", "80", "--queries", "10",
        "--batch-size", "5", "--samples", "40", "--holdout", "30", "--ensemble", "2",
        "--features", "residual", "--quiet",
        "--true-features", "tests.test_neural_training:first_coordinate", "--w-true=1", "--out", str(out),
    )  # fmt: skip
    result = json.loads(out.read_text())
    assert result["w_true"] == [1.0] and result["config"]["true_features"].endswith(":first_coordinate")
    last = result["batches"][-1]
    assert 0.0 <= last["holdout_accuracy"] <= 1.0 and "features/learned_share" in last["scalars"]
