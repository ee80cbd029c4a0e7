import threading

import pytest
import torch

from torchpref.parallel import Scratch, default_workers, intra_op_threads, map_rows, run_tasks


def square_sum(part: torch.Tensor, scratch: Scratch, out: torch.Tensor) -> None:
    buf = scratch.get(0, part.shape[0], part.shape[1], part)
    torch.sum(torch.mul(part, part, out=buf), -1, out=out[0])


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_every_chunk_is_computed_once_in_order(workers):
    x = torch.arange(1000 * 3, dtype=torch.float64).reshape(1000, 3)
    got = map_rows(square_sum, x, chunk=7, workers=workers)
    torch.testing.assert_close(got, (x * x).sum(-1)[None], rtol=0, atol=0)


def test_results_are_bit_identical_for_any_worker_count():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5000, 50, generator=g)
    one = map_rows(square_sum, x, chunk=64, workers=1)
    for workers in (2, 4):
        assert torch.equal(map_rows(square_sum, x, chunk=64, workers=workers), one)


def test_a_worker_error_reaches_the_caller():
    def boom(part, scratch, out):
        if part[0, 0] > 500:
            raise RuntimeError("chunk failed")
        torch.sum(part, -1, out=out[0])

    x = torch.arange(1000.0).reshape(1000, 1)
    with pytest.raises(RuntimeError, match="chunk failed"):
        map_rows(boom, x, chunk=10, workers=2)
    # the pool still works afterwards
    assert map_rows(square_sum, x, chunk=10, workers=2).shape == (1, 1000)


def test_workers_run_one_intra_op_thread_and_leave_the_callers_setting_alone():
    seen = []

    def record(part, scratch, out):
        seen.append(torch.get_num_threads())
        out.zero_()

    with intra_op_threads(2):
        map_rows(record, torch.zeros(100, 2), chunk=10, workers=2)
        assert torch.get_num_threads() == 2
        fresh = []
        t = threading.Thread(target=lambda: fresh.append(torch.get_num_threads()))
        t.start()
        t.join()
        assert fresh == [2]  # threads started later inherit the caller's setting, not the workers'
    assert set(seen) == {1}
    assert torch.get_num_threads() == 1  # the suite's setting, restored


def test_default_workers_follows_torch_threads():
    with intra_op_threads(1):
        assert default_workers() == 1
    with intra_op_threads(2):
        assert 1 <= default_workers() <= 2


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_bad_worker_counts_are_named(bad):
    with pytest.raises((TypeError, ValueError), match="workers must be a positive integer"):
        map_rows(square_sum, torch.zeros(4, 2), chunk=2, workers=bad)


def test_scratch_buffers_are_reused_across_calls():
    scratch = Scratch()
    like = torch.zeros(1)
    a = scratch.get(0, 10, 20, like)
    b = scratch.get(0, 5, 20, like)
    assert a.data_ptr() == b.data_ptr() and b.shape == (5, 20)
    assert scratch.get(1, 10, 20, like).data_ptr() != a.data_ptr()


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_run_tasks_returns_results_in_order_each_single_threaded(workers):
    def task(i):
        return i, torch.get_num_threads(), threading.current_thread().name

    with intra_op_threads(2):
        got = run_tasks([lambda i=i: task(i) for i in range(7)], workers=workers)
    assert [r[0] for r in got] == list(range(7))
    assert {r[1] for r in got} == {1}
    if workers == 1:  # no workers: the calling thread runs them
        assert {r[2] for r in got} == {threading.current_thread().name}
    assert run_tasks([], workers=2) == []


def test_run_tasks_re_raises_a_tasks_error_and_stays_usable():
    def boom():
        raise ValueError("task failed")

    with pytest.raises(ValueError, match="task failed"):
        run_tasks([lambda: 1, boom, lambda: 3], workers=2)
    assert run_tasks([lambda: 1, lambda: 2], workers=2) == [1, 2]


def test_training_like_tasks_give_the_same_numbers_for_any_worker_count():
    # the library's own Adam (what its training steps with; torch.optim.Adam's arithmetic, checked
    # in test_optim): a torch.optim optimiser would import torch._dynamo here (1.8 CPU s)
    from torchpref.adam import Adam

    def fit(seed):
        g = torch.Generator().manual_seed(seed)
        x, w = torch.randn(300, 20, generator=g), torch.zeros(20, requires_grad=True)
        y = x @ torch.randn(20, generator=g)
        opt = Adam([w], lr=0.05)
        for _ in range(50):
            loss = ((x @ w - y) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        return w.detach()

    one = run_tasks([lambda s=s: fit(s) for s in range(4)], workers=1)
    two = run_tasks([lambda s=s: fit(s) for s in range(4)], workers=2)
    assert all(torch.equal(a, b) for a, b in zip(one, two))
