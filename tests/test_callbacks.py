"""The callback contract: a base class whose hooks do nothing by default, driven by ``run``."""

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.callbacks import Callback, ProgressCallback, TensorBoardCallback


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=2), 60, seed=0)


def run(pool, callbacks, queries=4):
    learner = ActiveLearner(pool, batch_size=2, num_samples=50, callbacks=callbacks)
    return learner, learner.run(SimulatedUser(torch.tensor([1.0, 0.0]), seed=0), queries)


def test_a_subclass_overriding_only_on_batch_works(pool):
    class Seen(Callback):
        def __init__(self):
            self.queries = []

        def on_batch(self, record):
            self.queries.append(record.queries)

    seen = Seen()
    _, records = run(pool, [seen])
    assert seen.queries == [2, 4] == [r.queries for r in records]


def test_hooks_are_called_in_order_with_their_arguments(pool):
    calls = []

    class Every(Callback):
        def on_start(self, learner):
            calls.append(("start", learner))

        def on_batch(self, record):
            calls.append(("batch", record.queries))

        def on_end(self, records):
            calls.append(("end", [r.queries for r in records]))

    learner, _ = run(pool, (Every(),))
    assert calls == [("start", learner), ("batch", 2), ("batch", 4), ("end", [2, 4])]


def test_the_base_hooks_do_nothing():
    cb = Callback()
    assert cb.on_start(None) is None and cb.on_batch(None) is None and cb.on_end([]) is None


def test_the_shipped_callbacks_are_callbacks():
    assert issubclass(TensorBoardCallback, Callback) and issubclass(ProgressCallback, Callback)


def test_objects_without_the_base_are_refused_naming_callbacks(pool):
    class DuckTyped:  # has the hook, but not the contract
        def on_batch(self, record):
            pass

    with pytest.raises(TypeError, match=r"callbacks\[1\] is a DuckTyped.*Callback"):
        ActiveLearner(pool, callbacks=[Callback(), DuckTyped()])
    with pytest.raises(TypeError, match="callbacks must be a list"):
        ActiveLearner(pool, callbacks=Callback())  # one callback, not a list of them
    with pytest.raises(TypeError, match="callbacks must be a list"):
        ActiveLearner(pool, callbacks="progress")


def test_import_of_the_learner_does_not_load_tensorboard():
    from .conftest import run_fresh

    code = "import sys, torchpref.learner; print('tensorboard' in sys.modules)"
    out = run_fresh(code)  # a process that has imported torch and nothing else
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
