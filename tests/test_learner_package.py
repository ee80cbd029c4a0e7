"""The learner package: one interface both learners satisfy, one loop, one loader of their files."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.callbacks import Callback
from torchpref.errors import ValidationError
from torchpref.features import Learned, NeuralActiveLearner
from torchpref.learner import Learner, Streams, file_format, load_learner, run_batches
from torchpref.learner.ledger import Ledger
from torchpref.likelihood import make_noise_model

GOLDEN = Path(__file__).parent / "golden"


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=4), 300, seed=0)  # the golden files' pool


def test_both_learners_satisfy_the_one_interface(pool):
    active = ActiveLearner(pool, batch_size=5, num_samples=50)
    neural = ActiveLearner(pool, features=Learned(ensemble=2, feature_dim=2), batch_size=5, num_samples=50)
    assert isinstance(neural, NeuralActiveLearner) and not isinstance(neural, ActiveLearner)
    for learner in (active, neural):
        assert isinstance(learner, Learner)
        batch = learner.ask()
        assert (learner.num_pending, learner.pending_ids) == (5, batch.ids.tolist())
        learner.tell(batch.ids[:2], [1, -1])  # part of a batch now, the rest later
        assert (learner.num_answered, learner.pending_ids) == (2, batch.ids[2:].tolist())
    assert not isinstance(object(), Learner)


class Calls(Callback):
    def __init__(self):
        super().__init__()
        self.seen = []

    def on_start(self, learner):
        self.seen.append(("start", learner.num_answered))

    def on_batch(self, record):
        self.seen.append(("batch", record.queries))

    def on_end(self, records):
        self.seen.append(("end", len(records)))


@pytest.mark.parametrize("features", ["task", "learned"])
def test_one_loop_runs_either_learner_with_its_callbacks(pool, features):
    calls = Calls()
    options = {"features": Learned(ensemble=2, feature_dim=2)} if features == "learned" else {}
    learner = ActiveLearner(pool, batch_size=5, num_samples=50, callbacks=[calls], seed=1, **options)
    user = SimulatedUser(torch.tensor([1.0, -0.5, 0.2, 0.0]), seed=2)
    records = run_batches(learner, user, 10)
    assert [r.queries for r in records] == [5, 10]
    assert calls.seen == [("start", 0), ("batch", 5), ("batch", 10), ("end", 2)]
    with pytest.raises(ValidationError, match="num_queries 12 is not a multiple of batch_size 5"):
        run_batches(learner, user, 12)


def test_load_learner_opens_a_file_of_either_kind(pool, tmp_path):
    active, _, records = load_learner(GOLDEN / "learner_active.safetensors", pool)
    assert type(active) is ActiveLearner and active.num_answered == 10 and len(records) == 2
    neural, _, _ = load_learner(GOLDEN / "learner_neural.safetensors", pool)
    assert type(neural) is NeuralActiveLearner and neural.num_answered == 10
    assert file_format(GOLDEN / "learner_neural.safetensors") == "torchpref.neural_learner/1"
    with pytest.raises(FileNotFoundError, match="no saved learner"):
        load_learner(tmp_path / "none.safetensors", pool)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a learner")
    with pytest.raises(ValidationError, match="damaged or not a saved torchpref learner"):
        load_learner(bad, pool)


def test_the_named_streams_are_seeded_per_name_and_round_trip():
    a, b = Streams.for_seed(3), Streams.for_seed(3)
    assert torch.equal(a.sampler.get_state(), b.sampler.get_state())
    assert not torch.equal(a.sampler.get_state(), a.selector.get_state())
    saved = a.state_tensors()
    assert sorted(saved) == ["rng.sampler", "rng.scoring", "rng.selector", "rng.synth"]
    first = torch.rand(3, generator=a.scoring)
    a.load_state_tensors(saved)
    assert torch.equal(torch.rand(3, generator=a.scoring), first)


def test_the_ledger_hands_out_ids_and_checks_answers():
    ledger = Ledger(6, 2, torch.device("cpu"))
    psi, inputs = torch.randn(3, 2), torch.zeros(3, 2, 1)
    ids = ledger.hand_out(torch.tensor([4, 1, -1]), psi, inputs)  # -1: a synthesised query
    assert ids.tolist() == [0, 1, 2] and ledger.asked.nonzero().flatten().tolist() == [1, 4]
    noise = make_noise_model("softmax", 1.0)
    with pytest.raises(ValidationError, match="not awaiting answers"):
        ledger.take([7], [1], noise)
    with pytest.raises(ValidationError, match="the same query id twice"):
        ledger.take([0, 0], [1, 1], noise)
    ledger.take([1], [-1], noise)
    got_psi, got_answers = ledger.data()
    assert torch.equal(got_psi, psi[1:2]) and got_answers.tolist() == [-1]
    assert ledger.pending_ids == [0, 2]
    assert ledger.excluded(allow_repeats=True).nonzero().flatten().tolist() == [4]  # only pending
    assert ledger.excluded(allow_repeats=False).nonzero().flatten().tolist() == [1, 4]
    again = Ledger(6, 2, torch.device("cpu"))
    again.load_state_tensors(ledger.state_tensors(1), ledger.next_id)
    assert again.pending_ids == [0, 2] and again.next_id == 3 and torch.equal(again.data()[0], got_psi)


def test_read_learner_reads_either_file_and_refuses_a_foreign_format(tmp_path, pool):
    from safetensors.torch import save_file

    from torchpref.learner import read_learner

    for name, fmt in [
        ("learner_active", "torchpref.learner/1"),
        ("learner_neural", "torchpref.neural_learner/1"),
    ]:
        meta, tensors = read_learner(GOLDEN / f"{name}.safetensors")
        assert meta["format"] == fmt and tensors
    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(1)}, str(foreign), metadata={"torchpref": '{"format": "someone.else/1"}'})
    for reader in (read_learner, lambda path: load_learner(path, pool)):
        with pytest.raises(
            ValidationError, match="has format 'someone.else/1'; known: 'torchpref.learner/1'"
        ):
            reader(foreign)
