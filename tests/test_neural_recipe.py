"""The learned-features learner is built from its recipe, reports it, and its file carries it.

``make_learner(spec, pool)`` builds either learner; a neural learner's ``spec()`` builds it again;
its file's ``config`` is that spec's dict, and the files written before it still load.
"""

import json
import shutil

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.errors import UnsupportedError, ValidationError
from torchpref.features import NeuralActiveLearner
from torchpref.learner import ActiveLearner, load_learner, make_learner, read_learner
from torchpref.spec import LearnerSpec

from .golden import cases

SMALL = dict(ensemble=2, feature_dim=2, samples=30, batch_size=3, train="epochs=20,folds=2")


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=2), 60, seed=0)


def user():
    return SimulatedUser(torch.tensor([0.6, -0.8]), seed=0)


def test_make_learner_picks_the_class_by_the_features(pool):
    assert type(make_learner(LearnerSpec(samples=30), pool)) is ActiveLearner
    learner = make_learner(LearnerSpec(features="residual", **SMALL), pool, seed=2)
    assert type(learner) is NeuralActiveLearner and learner.residual
    assert learner.train_config.epochs == 20 and learner.train_config.folds == 2
    assert learner.ensemble == 2 and learner.seed == 2 and learner.batch_size == 3


def test_every_learned_option_of_the_spec_reaches_the_learner(pool):
    spec = LearnerSpec(
        features="learned", disagreement=False, bayesian_head=False, feature_net_options="hidden=8,layers=1",
        **SMALL,
    )  # fmt: skip
    learner = make_learner(spec, pool)
    assert (learner.disagreement, learner.bayesian_head) == (False, False)
    assert learner.saved_options["net_options"] == {"hidden": 8, "layers": 1}
    assert learner.members[0].net.net[0].out_features == 8  # the net was built with them
    # the default is exactly where the term applies
    assert make_learner(LearnerSpec(features="learned", **SMALL), pool).disagreement


def test_the_learners_spec_builds_it_again(pool):
    spec = LearnerSpec(features="residual", disagreement=False, **SMALL)
    learner = make_learner(spec, pool, seed=1)
    made = learner.spec()
    # the recipe as given, with what the learner resolved (objective, beta, b, residual net)
    assert made.features == "residual" and made.train == "epochs=20,folds=2" and made.disagreement is False
    resolved = (made.objective, made.beta, made.feature_net_options)
    assert resolved == ("information_gain", 1.0, "hidden=16,layers=1")
    assert learner.config() == made.to_dict() and LearnerSpec.from_dict(learner.config()) == made
    again = make_learner(made, pool, seed=1)
    assert again.saved_options == learner.saved_options and again.spec() == made
    u1, u2 = user(), user()
    assert [r.indices for r in learner.run(u1, 6)] == [r.indices for r in again.run(u2, 6)]


def test_a_learner_with_an_unnamed_part_has_no_spec(pool):
    from torchpref.selectors import Selector

    learner = NeuralActiveLearner(pool, ensemble=2, num_samples=30, selector=Selector("greedy"))
    with pytest.raises(UnsupportedError, match="give its selector, objective and sampler as registry names"):
        learner.spec()


def test_the_file_carries_the_spec_and_loads_from_it(pool, tmp_path):
    learner = make_learner(LearnerSpec(features="learned", bayesian_head=False, **SMALL), pool, seed=4)
    learner.run(user(), 6)
    path = tmp_path / "l.safetensors"
    learner.save(path)
    meta, _ = read_learner(path)
    assert meta["config"] == learner.config() and meta["format"] == "torchpref.neural_learner/1"
    loaded, _, _ = load_learner(path, pool)
    assert loaded.spec() == learner.spec() and loaded.num_answered == 6
    assert loaded.ask().indices.tolist() == learner.ask().indices.tolist()


def test_a_file_whose_spec_breaks_a_rule_is_refused_in_one_line(pool, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    learner = make_learner(LearnerSpec(features="learned", **SMALL), pool)
    path = tmp_path / "l.safetensors"
    learner.save(path)
    with safe_open(str(path), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
        meta = json.loads(f.metadata()["torchpref"])
    meta["config"]["beta_prior"] = [1.0, 1.0]
    save_file(tensors, str(path), metadata={"torchpref": json.dumps(meta)})  # no digests: an older file
    with pytest.warns(UserWarning, match="no content digests"), pytest.raises(ValidationError) as err:
        NeuralActiveLearner.load(path, pool)
    assert "\n" not in str(err.value)
    assert 'holds a learner that cannot be built: features="learned" fix the rationality' in str(err.value)


def golden_pool():
    return QueryPool.sample(envs.make("lds", dim=4), 300, seed=0)


def test_the_file_before_the_spec_loads_as_the_file_with_it():
    """The golden file from before "config" holds the same state: it loads, reports the same
    spec as the new file carries, and asks the same next batch."""
    pool = golden_pool()
    old, _, old_records = load_learner(cases.HERE / "learner_neural.safetensors", pool)
    new, _, new_records = load_learner(cases.HERE / cases.SAVES["run_learned"], pool)
    assert "config" not in read_learner(cases.HERE / "learner_neural.safetensors")[0]
    assert old.spec().to_dict() == read_learner(cases.HERE / cases.SAVES["run_learned"])[0]["config"]
    assert [r.w_hat for r in old_records] == [r.w_hat for r in new_records]
    assert old.ask().indices.tolist() == new.ask().indices.tolist()


@pytest.mark.parametrize("name", cases.LOAD_ONLY)
def test_every_kept_older_file_loads(name):
    learner, _, _ = load_learner(cases.HERE / name, golden_pool())
    assert learner.num_answered > 0 and len(learner.ask()) > 0


def test_the_cli_resumes_the_file_before_the_spec(tmp_path, monkeypatch):
    from torchpref.cli import main

    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    outs = {}
    for name in ("learner_neural.safetensors", cases.SAVES["run_learned"]):
        saved = tmp_path / name
        shutil.copyfile(cases.HERE / name, saved)
        out = tmp_path / f"{name}.json"
        assert main(["run", "--resume", str(saved), "--queries", "15", "--quiet", "--out", str(out)]) == 0
        outs[name] = cases.strip(json.loads(out.read_text())["batches"])
    assert outs["learner_neural.safetensors"] == outs[cases.SAVES["run_learned"]]
    assert [b["queries"] for b in outs["learner_neural.safetensors"]] == [5, 10, 15]


def test_a_studys_participant_learner_has_the_configs_learned_options(pool):
    from torchpref.study import StudyConfig
    from torchpref.study.study import seeded_learner

    config = StudyConfig(
        task="lds", pool="/p", pool_identity={}, features="residual", ensemble=2, samples=30, batch_size=3,
        train="epochs=20", bayesian_head=False, disagreement=False,
    )  # fmt: skip
    learner = seeded_learner(config, pool, 7, "cpu")
    assert type(learner) is NeuralActiveLearner and learner.seed == 7
    assert learner.spec() == make_learner(config.learner_spec(), pool).spec()
    assert (learner.train_config.epochs, learner.bayesian_head, learner.disagreement) == (20, False, False)


@pytest.mark.parametrize("name", ["learner_neural.safetensors", cases.SAVES["run_learned"]])
def test_a_learned_option_given_beside_resume_is_checked_against_the_saved_run(name, tmp_path, capsys):
    """A run records the learned options only when given: one it did not give is its default."""
    from torchpref.cli import main

    saved = tmp_path / name
    shutil.copyfile(cases.HERE / name, saved)
    assert main(["run", "--resume", str(saved), "--queries", "15", "--quiet", "--no-bayesian-head"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"error: --no-bayesian-head conflicts with the run saved in {saved} (no --bayesian-head); "
        "leave --bayesian-head out to resume it"
    )


def test_either_learners_spec_makes_a_learner_of_the_same_configuration(pool):
    spec = LearnerSpec(method="dpp", samples=30, batch_size=3, prior="sphere", beta=2.0)
    learner = make_learner(spec, pool, seed=3)
    made = learner.spec()
    got = (made.method, made.prior, made.beta, made.samples, made.features)
    assert got == ("dpp", "sphere", 2.0, 30, "task")
    assert make_learner(made, pool, seed=3).config() == learner.config()
