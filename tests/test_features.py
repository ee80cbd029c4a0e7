"""Feature maps over raw trajectories: hand-crafted ones, learned ones, and the learner using them."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.errors import UnknownNameError, UnsupportedError, ValidationError
from torchpref.features import (
    HeldOut,
    MLPFeatures,
    NeuralActiveLearner,
    Normaliser,
    RawTrajectories,
    TaskFeatures,
    TrajectorySource,
    make_feature_net,
    simulate_raw,
)
from torchpref.features.training import (
    Member,
    TrainConfig,
    bradley_terry_loss,
    embed,
    extend_roles,
    train_member,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


TASKS = [("driver", {}), ("lds", {"dim": 3}), ("mountain_car", {"backend": "torch"})]
if importlib.util.find_spec("pytorch_kinematics") is not None:
    TASKS.append(("arm", {}))


@pytest.mark.parametrize(("name", "options"), TASKS)
def test_task_features_equal_the_tasks_features_on_its_rollouts(name, options):
    task = envs.make(name, **options)
    inputs = task.sample_inputs(16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    rollout = task.rollout(inputs)
    fmap = TaskFeatures(task)
    assert not list(fmap.parameters())  # hand-crafted: parameter-free
    got = fmap(rollout.states, rollout.actions, rollout.lengths)
    torch.testing.assert_close(got, task.features(inputs), rtol=1e-6, atol=1e-7)


def test_driver_reference_values_through_the_module():
    task = envs.make("driver")
    x = torch.zeros(1, 10, dtype=torch.float64)
    got = TaskFeatures(task)(task.rollout(x).states)
    torch.testing.assert_close(
        got[0], torch.tensor([1.0, 0.870384, 1.0, 0.183128], dtype=torch.float64), atol=1e-6, rtol=0
    )


def test_unknown_feature_net_and_task_name_the_known_ones():
    with pytest.raises(UnknownNameError, match="known: conv, mlp"):
        make_feature_net("gru", 4, 2)
    task = envs.make("lds", dim=2)
    task.name = "mystery"
    with pytest.raises(UnsupportedError, match="driver"):
        TaskFeatures(task)


@pytest.mark.parametrize("net", ["mlp", "conv"])
def test_learned_maps_respect_lengths(net):
    # steps after a trajectory's length must not change its features
    fmap = make_feature_net(net, 3, 2)
    s = torch.randn(2, 12, 3, generator=torch.Generator().manual_seed(0))
    lengths = torch.tensor([12, 5])
    other = s.clone()
    other[1, 5:] = 100.0
    if net == "mlp":
        torch.testing.assert_close(fmap(s, lengths=lengths), fmap(other, lengths=lengths))
    else:  # padding steps are masked to zero before the convolution
        torch.testing.assert_close(fmap(s, lengths=lengths)[1], fmap(other, lengths=lengths)[1])


def test_normaliser_is_fixed_buffers():
    x = torch.randn(50, 7, 3) * 4 + 2
    norm = Normaliser.fit(x)
    assert {n for n, _ in norm.named_buffers()} == {"mean", "std"} and not list(norm.parameters())
    z = norm(x)
    torch.testing.assert_close(z.mean((0, 1)), torch.zeros(3), atol=1e-4, rtol=0)


def toy(n: int, seed: int):
    """Trajectories [n, 10, 2] whose true reward is the mean over time of channel 0."""
    g = torch.Generator().manual_seed(seed)
    states = torch.rand(n, 10, 2, generator=g) * 2 - 1
    return states, states[..., 0].mean(1)


class ToySource(TrajectorySource):
    def __init__(self, states):
        raw = RawTrajectories.from_rollout(states, torch.full((states.shape[0],), states.shape[1]))
        super().__init__(None, torch.zeros(0, 2, dtype=torch.long), raw=raw)


def test_training_drives_the_loss_near_zero_on_a_separable_problem():
    states, reward = toy(200, 0)
    source = ToySource(states)
    pairs = torch.arange(200).reshape(100, 2)
    answers = torch.where(reward[pairs[:, 0]] >= reward[pairs[:, 1]], 1, -1)
    torch.manual_seed(0)
    member = Member(MLPFeatures(2, 2, normaliser=Normaliser.fit(states)))
    # 200 epochs reach a loss of 8e-6 (1500: 1e-6); untrained (lr 0) the member's loss stays 0.35
    config = TrainConfig(lr=3e-2, weight_decay=0.0, folds=0, min_steps=200, exact_head=False)
    stats = train_member(member, source, pairs, answers, config, torch.Generator().manual_seed(0))
    assert stats["loss"] < 0.05


def test_bootstrap_weights_count_answers_like_repeating_them():
    diff, answers = torch.tensor([0.5, -1.0, 2.0]), torch.tensor([1, 1, -1])
    weighted = bradley_terry_loss(diff, answers, torch.tensor([2.0, 0.0, 1.0]))
    repeated = bradley_terry_loss(diff[[0, 0, 2]], answers[[0, 0, 2]])
    torch.testing.assert_close(weighted, repeated)


def test_answer_roles_are_drawn_once_and_kept_as_answers_arrive():
    config = TrainConfig(holdout=0.3, bootstrap=True)
    g = torch.Generator().manual_seed(0)
    held, weight = extend_roles(None, 40, config, g)
    assert held.dtype == torch.bool and held.shape == weight.shape == (40,)
    assert 0 < int(held.sum()) < 40 and set(weight.unique().tolist()) >= {0.0, 1.0, 2.0}  # Poisson(1)
    held2, weight2 = extend_roles((held, weight), 60, config, g)
    assert torch.equal(held2[:40], held) and torch.equal(weight2[:40], weight)  # the old ones stay
    before = g.get_state()
    assert torch.equal(extend_roles((held, weight), 40, config, g)[0], held)
    assert torch.equal(g.get_state(), before)  # no new answers: nothing drawn
    assert torch.equal(extend_roles(None, 10, TrainConfig(bootstrap=False), g)[1], torch.ones(10))


def test_a_warm_started_member_is_never_scored_on_answers_it_trained_on():
    learner, _ = run_learner(3)
    for held, weight in learner.roles:
        assert held.numel() == learner.num_answered == weight.numel()
    first = [(h.clone(), w.clone()) for h, w in learner.roles]
    learner.run(SimulatedUser(torch.tensor([1.0, 0.0, 0.0, 0.0]), beta=10.0, seed=3), 25)
    for (h0, w0), (h1, w1) in zip(first, learner.roles):
        assert torch.equal(h1[: h0.numel()], h0) and torch.equal(w1[: w0.numel()], w0)


def test_the_ensemble_disagrees_more_far_from_the_answered_data():
    states, reward = toy(200, 1)
    source = ToySource(states)
    pairs = torch.arange(200).reshape(100, 2)
    answers = torch.where(reward[pairs[:, 0]] >= reward[pairs[:, 1]], 1, -1)
    norm = Normaliser.fit(states)
    near, _ = toy(100, 2)
    far = near * 6.0
    near_r, far_r = [], []
    for e in range(5):
        torch.manual_seed(e)
        m = Member(MLPFeatures(2, 2, normaliser=norm))
        config = TrainConfig(folds=0, min_steps=200)  # every answer, 200 steps
        train_member(m, source, pairs, answers, config, torch.Generator().manual_seed(e))
        with torch.no_grad():
            scale = m.reward(states).std()  # put members on one scale; queries are differences
            near_r.append((m.reward(near[0::2]) - m.reward(near[1::2])) / scale)
            far_r.append((m.reward(far[0::2]) - m.reward(far[1::2])) / scale)
    spread = lambda r: torch.stack(r).std(0).mean()  # noqa: E731
    assert spread(far_r) > 1.4 * spread(near_r)  # measured 1.7x with these seeds


def test_raw_trajectories_store_the_other_car_once_and_rebuild_the_states():
    task = envs.make("driver")
    inputs = task.sample_inputs(30, generator=torch.Generator().manual_seed(0))
    raw = simulate_raw(task, inputs, chunk=7)
    assert raw.varying.shape == (30, 50, 4) and raw.constant.shape == (50, 4)  # the other car, once
    states, actions, lengths = raw.take(torch.arange(30))
    torch.testing.assert_close(states, task.rollout(inputs).states.float())
    assert actions is None and lengths.tolist() == [50] * 30


def small_pool(task, n=300):
    return QueryPool.sample(task, n, seed=0)


def test_re_embedding_does_not_depend_on_the_chunk_size():
    task = envs.make("driver")
    pool = small_pool(task, 100)
    source = TrajectorySource.from_pool(pool, task)
    net = MLPFeatures(8, 3)
    torch.testing.assert_close(embed(net, source, chunk=7), embed(net, source, chunk=1000))
    stored = TrajectorySource(None, source.pairs, raw=simulate_raw(task, source.inputs))
    torch.testing.assert_close(embed(net, stored, chunk=13), embed(net, source, chunk=1000))


def test_net_calls_split_into_rows_that_stay_in_cache(monkeypatch):
    from torchpref.features import training

    task = envs.make("driver")
    source = TrajectorySource.from_pool(small_pool(task, 100), task)
    nets = [MLPFeatures(8, 3), MLPFeatures(8, 3)]
    whole = training.embed_many(nets, source, chunk=1000)
    monkeypatch.setattr(training, "NET_ROWS", 16)
    torch.testing.assert_close(training.embed_many(nets, source, chunk=1000), whole)
    torch.testing.assert_close(whole[1], embed(nets[1], source, chunk=1000))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_re_embedding_on_cuda_equals_cpu():
    task = envs.make("driver")
    source = TrajectorySource.from_pool(small_pool(task, 100), task)
    net = MLPFeatures(8, 3)
    gpu = embed(net.cuda(), source, device="cuda", chunk=33)
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), embed(net.cpu(), source, chunk=1000), rtol=1e-4, atol=1e-5)


# the default training with a shorter K-fold curve (the tests' pools are small)
FAST = TrainConfig(epochs=40)


def run_learner(seed: int, pool_size: int = 300, **options):
    task = envs.make("driver")
    pool = small_pool(task, pool_size)
    w = torch.tensor([0.5, -0.5, 0.5, -0.5])
    learner = NeuralActiveLearner(
        pool, task, ensemble=2, batch_size=5, num_samples=50, w_true=w, seed=seed,
        holdout=HeldOut.sample(task, 50, seed=9), **{"train": FAST, **options},
    )  # fmt: skip
    records = learner.run(SimulatedUser(w, beta=10.0, seed=seed), 15)
    return learner, records


@pytest.fixture(scope="module")
def seed_3_run():
    """``run_learner(3, workers=1)``, READ-ONLY (a test that runs the learner further makes its own)."""
    return run_learner(3, workers=1)


def test_seeded_runs_repeat_on_any_number_of_workers_and_records_carry_the_learning_scalars(seed_3_run):
    # the same seed twice, once on one worker thread and once on two: the same run
    a, ra = seed_3_run
    b, rb = run_learner(3, workers=2)
    assert [r.indices for r in ra] == [r.indices for r in rb]
    assert torch.equal(a.psi, b.psi) and torch.equal(a.samples, b.samples)
    scalars = ra[-1].extra["scalars"]
    assert {"features/train_loss", "features/val_accuracy", "features/spearman"} <= set(scalars)
    assert 0.0 <= ra[-1].holdout_accuracy <= 1.0
    assert a.psi.shape == (300, 2 * 4) and a.samples.shape == (2, 50, 4)
    json.dumps([r.to_json() for r in ra])


def test_active_learner_with_learned_features_is_the_neural_learner(seed_3_run):
    from torchpref import ActiveLearner
    from torchpref.features import Learned

    task = envs.make("driver")
    w = torch.tensor([0.5, -0.5, 0.5, -0.5])
    learner = ActiveLearner(
        small_pool(task), features=Learned(ensemble=2, train=FAST), task=task, batch_size=5, num_samples=50,
        w_true=w, seed=3, holdout=HeldOut.sample(task, 50, seed=9),
    )  # fmt: skip
    assert isinstance(learner, NeuralActiveLearner) and learner.ensemble == 2
    records = learner.run(SimulatedUser(w, beta=10.0, seed=3), 15)
    direct, direct_records = seed_3_run  # its run on one worker thread (the same on any number)
    assert [r.indices for r in records] == [r.indices for r in direct_records]
    torch.testing.assert_close(learner.psi, direct.psi)
    assert isinstance(ActiveLearner(small_pool(task), features="task"), ActiveLearner)


@pytest.mark.parametrize(
    ("options", "error", "message"),
    [
        ({"features": "neural"}, UnknownNameError, "known: learned, residual, task"),
        ({"features": 3}, ValidationError, "features must be"),
        ({"features": "learned", "scoring": "two_stage"}, UnsupportedError, "score exactly"),
        ({"features": "learned", "holdout": torch.zeros(3, 4)}, UnsupportedError, "HeldOut"),
    ],
)
def test_bad_feature_options_are_named(options, error, message):
    from torchpref import ActiveLearner

    with pytest.raises(error, match=message):
        ActiveLearner(small_pool(envs.make("driver")), **options)


def test_dpp_conv_and_pretraining_run(monkeypatch):
    # A pool of 100 and 40 pre-training steps (of 200): pre-training the conv net is what costs.
    import functools

    import torchpref.learner.neural as learner_module
    from torchpref.features.training import pretrain

    steps = []

    def short_pretrain(*args, **kwargs):
        steps.append(1)
        return functools.partial(pretrain, epochs=40)(*args, **kwargs)

    monkeypatch.setattr(learner_module, "pretrain_net", short_pretrain)
    learner, records = run_learner(0, 100, selector="dpp", net="conv", pretrain=True, feature_dim=3)
    assert learner.pretrain_loss is not None and len(records) == 3 and len(steps) == 2  # per member


def test_pretraining_lowers_its_loss():
    task = envs.make("driver")
    source = TrajectorySource.from_pool(small_pool(task, 100), task)
    from torchpref.features.training import pretrain

    losses = []
    for epochs in (1, 100):
        torch.manual_seed(0)
        net = MLPFeatures(8, 3)  # as the other Driver nets of this file
        losses.append(pretrain(net, source, torch.Generator().manual_seed(0), epochs=epochs))
    assert losses[1] < 0.5 * losses[0], losses


def test_the_cli_stores_a_black_box_simulators_trajectories_with_the_pool(tmp_path, capsys):
    import Box2D  # noqa: F401  (the envs extra: a missing package fails, never skips)

    from torchpref.cli import main
    from torchpref.pool import cached_pool

    args = ["run", "--task", "lunar_lander", "--pairs-from", "20", "--pool-size", "60", "--queries", "20"]
    args += ["--samples", "50", "--holdout", "0", "--quiet", "--features", "learned", "--ensemble", "2"]
    assert main(args) == 0
    pool, _, cached = cached_pool(envs.make("lunar_lander"), 60, 0, pairs_from=20, progress=False)
    assert cached and pool.raw_trajectories is not None and len(pool.raw_trajectories) == 20


def test_a_saved_learned_run_resumes_exactly(tmp_path, capsys, monkeypatch):
    import functools

    import torchpref.learner.neural as learner_module
    from torchpref.cli import main
    from torchpref.features.training import pretrain

    # 40 pre-training epochs (of 200) in every run: what is saved and resumed is the same
    monkeypatch.setattr(learner_module, "pretrain_net", functools.partial(pretrain, epochs=40))
    base = ["run", "--task", "driver", "--pool-size", "100", "--batch-size", "10", "--samples", "50"]
    base += ["--holdout", "40", "--quiet", "--features", "learned", "--ensemble", "2", "--pretrain"]
    assert main([*base, "--queries", "20", "--out", str(tmp_path / "straight.json")]) == 0
    saved = str(tmp_path / "run.safetensors")
    assert main([*base, "--queries", "10", "--save", saved]) == 0
    assert (
        main(
            ["run", "--resume", saved, "--queries", "20", "--quiet", "--out", str(tmp_path / "resumed.json")]
        )
        == 0
    )
    straight, resumed = (
        json.loads((tmp_path / f).read_text())["batches"] for f in ("straight.json", "resumed.json")
    )
    assert [b["indices"] for b in resumed] == [b["indices"] for b in straight]
    assert [b["holdout_accuracy"] for b in resumed] == [b["holdout_accuracy"] for b in straight]
    learner, user, records = NeuralActiveLearner.resume(saved, small_pool(envs.make("driver"), 100))
    assert learner.num_answered == 10 and user is not None and len(records) == 1
    with pytest.raises(ValidationError, match="another pool"):
        NeuralActiveLearner.resume(saved, QueryPool.sample(envs.make("driver"), 100, seed=1))


def test_the_cli_learns_features(tmp_path, capsys):
    from torchpref.cli import main

    out = tmp_path / "run.json"
    args = ["run", "--task", "lds", "--pool-size", "200", "--queries", "20", "--batch-size", "10"]
    args += [
        "--samples",
        "50",
        "--holdout",
        "50",
        "--quiet",
        "--out",
        str(out),
        "--logdir",
        str(tmp_path / "tb"),
    ]
    args += [
        "--features",
        "learned",
        "--ensemble",
        "2",
        "--feature-net",
        "mlp",
        "--feature-dim",
        "2",
        "--pretrain",
    ]
    assert main(args) == 0
    result = json.loads(out.read_text())
    assert result["config"]["features"] == "learned" and len(result["batches"]) == 2
    assert "features/train_loss" in result["batches"][-1]["scalars"]
    assert main([*args[:-9], "--features", "learned", "--ensemble", "0"]) == 2


def test_the_quick_experiment_runs(tmp_path, monkeypatch):
    from torchpref.reproduce import neural_features

    from .conftest import script_module

    args = ["--quick", "--targets", "T2", "--learners", "hand", "residual", "--out", str(tmp_path)]
    with script_module("experiments/neural_features.py", "neural_features_script") as module:
        result = module.main(args)
        names = {"T2 hand active", "T2 hand random", "T2 residual active", "T2 residual random"}
        assert set(result["summary"]) == names
        for run in result["runs"]:
            assert run["queries"] == [10, 20] and all(0.0 <= a <= 1.0 for a in run["accuracy"])
            assert all(-1.0 <= s <= 1.0 for s in run["spearman"]) and all(b <= 1.0 for b in run["best"])
        shares = [s for r in result["runs"] if r["learner"] == "residual" for s in r["learned_share"]]
        assert shares and all(0.0 <= s <= 1.0 for s in shares)
        assert (tmp_path / "accuracy_T2.png").stat().st_size > 0 and (tmp_path / "table.md").exists()
        # a second run reads the finished runs back instead of repeating them; its report asks
        # for the same plots (recorded here, not drawn again: the first run's are checked above)
        drawn = sorted(p.name for p in tmp_path.glob("*.png"))
        asked = []
        monkeypatch.setattr(neural_features, "plot", lambda summary, path, *a, **kw: asked.append(path.name))
        again = module.main(args)
    assert [r["accuracy"] for r in again["runs"]] == [r["accuracy"] for r in result["runs"]]
    assert sorted(asked) == drawn


def test_the_offline_fit_experiment_runs(capsys):
    from .conftest import script_module

    with script_module("experiments/neural_features_fit.py", "neural_features_fit") as module:
        out = module.main(["--quick"])
    assert set(out) >= {"capacity", "answers", "variants"}
    assert 0.0 <= out["capacity"]["holdout_accuracy"] <= 1.0 and out["capacity"]["r2"] <= 1.0
    assert set(out["answers"]) == {"20", "40"}
    for row in out["answers"].values():
        keys = ("learned", "task_features", "learned_wide_pairs", "task_features_wide_pairs")
        assert all(0.0 <= row[k]["mean"] <= 1.0 for k in keys)
    assert {"default", "no bootstrap"} < set(out["variants"])
