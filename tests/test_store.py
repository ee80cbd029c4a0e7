"""The counts the study scheduler reads come from Store methods (the SQL stays in store.py)."""

from torchpref.study.store import Store


def _rows(*pool_indices, repeat_of=None):
    return [
        {"learner_id": -1 if repeat_of else i, "pool_index": p, "left_side": 0, "repeat_of": repeat_of}
        for i, p in enumerate(pool_indices)
    ]


def test_learning_count_leaves_out_the_planted_repeats(tmp_path):
    store = Store(tmp_path / "study.db", create=True)
    p, _ = store.add_participant("a", lambda n: n)
    other, _ = store.add_participant("b", lambda n: n)
    assert store.learning_count(p.id) == 0
    first = store.add_batch(p.id, 0, _rows(4, 7), (0, "{}", b""), expected=0)
    for q in first:
        store.record_answer(p.id, q.id, "left")
    store.add_batch(p.id, 1, _rows(9) + _rows(4, repeat_of=first[0].id), (2, "{}", b""), expected=2)
    assert store.counts(p.id) == (2, 4)  # four asked, one of them a repeat
    assert store.learning_count(p.id) == 3
    assert store.learning_count(other.id) == 0


def test_checkpointed_answers_is_the_most_any_checkpoint_was_told(tmp_path):
    store = Store(tmp_path / "study.db", create=True)
    p, _ = store.add_participant(None, lambda n: n)
    assert store.checkpointed_answers(p.id) == 0  # no checkpoint yet
    queries = store.add_batch(p.id, 0, _rows(1, 2), (0, "{}", b""), expected=0)
    assert store.checkpointed_answers(p.id) == 0
    for q in queries:
        store.record_answer(p.id, q.id, "right")
    store.put_checkpoint(p.id, 1, (2, "{}", b"x"))  # the final checkpoint, told both answers
    assert store.checkpointed_answers(p.id) == 2


def test_full_counts_reads_each_participants_rows_without_the_indexes(tmp_path):
    import pytest

    store = Store(tmp_path / "study.db", create=True)
    p, _ = store.add_participant("a", lambda n: n)
    other, _ = store.add_participant("b", lambda n: n)
    queries = store.add_batch(p.id, 0, _rows(3, 5, 8), (0, "{}", b""), expected=0)
    store.record_answer(p.id, queries[0].id, "left")
    assert store.full_counts("queries") == {p.id: 3}  # a participant with no rows is absent
    assert store.full_counts("answers") == {p.id: 1}
    assert other.id not in store.full_counts("queries")
    with pytest.raises(ValueError, match="counts answers or queries, not 'tokens'"):
        store.full_counts("tokens")
