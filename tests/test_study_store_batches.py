"""A round stores its participants' batches in one transaction; a stale one is left out alone."""

from torchpref.study.store import StaleBatch, Store


def _rows(*pool_indices):
    return [{"learner_id": i, "pool_index": p, "left_side": i % 2} for i, p in enumerate(pool_indices)]


def test_add_batches_commits_once_and_leaves_out_only_the_stale_batch(tmp_path, monkeypatch):
    store = Store(tmp_path / "study.db", create=True)
    a, _ = store.add_participant("a", lambda n: n)
    b, _ = store.add_participant("b", lambda n: n)
    c, _ = store.add_participant("c", lambda n: n)
    [first] = store.add_batch(b.id, 0, _rows(3), (0, "{}", b"b0"), expected=0)  # b moved on meanwhile
    opened, transaction = [], store.transaction
    monkeypatch.setattr(store, "transaction", lambda *a, **kw: opened.append(1) or transaction(*a, **kw))
    out = store.add_batches(
        [
            (a.id, 0, _rows(5, 6), (0, "{}", b"a0"), 0),
            (b.id, 0, _rows(7, 8), (0, "{}", b"b0'"), 0),  # chosen before b's batch above
            (c.id, 0, _rows(9), (0, "{}", b"c0"), 0),
        ]
    )
    assert len(opened) == 1  # one commit for the three
    assert isinstance(out[1], StaleBatch) and "another process handed out" in str(out[1])
    assert [q.pool_index for q in out[0]] == [5, 6] and [q.pool_index for q in out[2]] == [9]
    assert [(q.pool_index, q.left_side) for q in store.queries(a.id)] == [(5, 0), (6, 1)]
    assert store.queries(b.id) == [first]  # nothing of the stale batch, not even its checkpoint
    assert store.latest_checkpoint(b.id)[3] == b"b0"
    assert store.latest_checkpoint(c.id)[3] == b"c0"
    assert store.add_batches([]) == []
