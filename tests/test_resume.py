"""Saving and resuming a learner: the records of a resumed run equal an uninterrupted run's."""

import functools
import json
import signal
import textwrap
import time
from pathlib import Path

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.cli import main
from torchpref.errors import PoolError, UnsupportedError, ValidationError
from torchpref.learner import ActiveLearner, load_checkpoint, read_checkpoint
from torchpref.objectives import VolumeRemoval

from .conftest import SHORT_SAMPLER, forked, run_fresh

W_TRUE = [0.3, -0.5, 0.2, 0.7]
SMALL_RUN = ["--task", "lds", "--pool-size", "500", "--samples", "100", "--holdout", "0", "--queries", "60"]


def make_pool(size: int = 300, seed: int = 0) -> QueryPool:
    return QueryPool.sample(envs.make("lds", dim=4), size, seed=seed)


def make_learner(pool: QueryPool, **options) -> ActiveLearner:
    options = {"batch_size": 5, "num_samples": 100, "w_true": torch.tensor(W_TRUE), "seed": 1,
               "sampler_options": SHORT_SAMPLER, **options}  # fmt: skip
    return ActiveLearner(pool, **options)


def numbers(batches) -> str:
    """The records as JSON without their timings (JSON, so that NaN equals NaN)."""
    rows = [b.to_json() if hasattr(b, "to_json") else b for b in batches]
    return json.dumps([{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in rows])


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def test_five_batches_saved_and_loaded_in_a_new_process_continue_exactly(tmp_path):
    # The acceptance test: 5 batches, save, load elsewhere, 5 more == 10 in one go.
    pool = make_pool()
    whole = make_learner(pool).run(SimulatedUser(torch.tensor(W_TRUE), seed=5), 50)
    learner, user = make_learner(pool), SimulatedUser(torch.tensor(W_TRUE), seed=5)
    first = learner.run(user, 25)
    path, out = tmp_path / "learner.safetensors", tmp_path / "rest.json"
    learner.save(path, user=user, records=first)
    script = textwrap.dedent(
        f"""
        import json, torch
        torch.set_num_threads(1)
        from torchpref import QueryPool, envs
        from torchpref.learner import load_checkpoint
        pool = QueryPool.sample(envs.make("lds", dim=4), 300, seed=0)
        saved = load_checkpoint({str(path)!r}, pool)
        rest = saved.learner.run(saved.user, 50)
        json.dump([r.to_json() for r in saved.records + rest], open({str(out)!r}, "w"))
        """
    )
    done = run_fresh(script)  # elsewhere: a process that has imported torch and nothing else
    assert done.returncode == 0, done.stderr
    assert numbers(json.loads(out.read_text())) == numbers(whole)


def test_pending_queries_and_the_posterior_survive_a_save(tmp_path):
    pool = make_pool()
    learner, user = make_learner(pool), SimulatedUser(torch.tensor(W_TRUE), seed=2)
    learner.run(user, 10)
    batch = learner.ask()
    path = tmp_path / "learner.safetensors"
    learner.save(path)
    loaded = ActiveLearner.load(path, pool)
    assert loaded.num_pending == 5 and loaded.num_answered == 10
    assert torch.equal(loaded.posterior().samples, learner.posterior().samples)
    answers = user.answer(batch.psi)
    for each in (learner, loaded):
        each.tell(batch.ids, answers)
    assert torch.equal(loaded.ask().indices, learner.ask().indices)


def test_the_file_is_safetensors_with_its_json_in_the_metadata(tmp_path):
    pool = make_pool()
    learner = make_learner(pool)
    learner.run(SimulatedUser(torch.tensor(W_TRUE), seed=0), 5)
    path = tmp_path / "learner.safetensors"
    learner.save(path, extra={"note": 1})
    meta, tensors = read_checkpoint(path)
    assert meta["config"]["selector"]["name"] == "successive_elimination" and meta["extra"] == {"note": 1}
    assert meta["pool"]["spec"] == pool.spec and len(meta["pool"]["digest"]) == 64
    assert tensors["rng.sampler"].dtype == torch.uint8 and tensors["answered.psi"].shape == (5, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["learner.safetensors"]  # no temporary left


def test_a_pool_of_another_spec_or_content_is_refused(tmp_path):
    pool = make_pool()
    learner = make_learner(pool)
    path = tmp_path / "learner.safetensors"
    learner.save(path)
    with pytest.raises(PoolError, match="another pool"):
        ActiveLearner.load(path, make_pool(seed=1))
    with pytest.raises(PoolError, match="task 'lds'"):
        ActiveLearner.load(path, QueryPool.sample(envs.make("lds", dim=3), 300, seed=0))


def test_a_part_that_cannot_be_named_makes_save_raise(tmp_path):
    learner = make_learner(make_pool(), objective=functools.partial(VolumeRemoval, chunk=512))
    with pytest.raises(UnsupportedError, match="objective"):
        learner.save(tmp_path / "learner.safetensors")
    assert not list(tmp_path.iterdir())


def test_sigkilled_run_resumes_to_the_uninterrupted_result(tmp_path):
    whole, cut, resumed = tmp_path / "whole.json", tmp_path / "cut.json", tmp_path / "resumed.json"
    save = tmp_path / "run.safetensors"
    assert main(["run", *SMALL_RUN, "--quiet", "--out", str(whole)]) == 0  # also builds the cached pool
    # the run that is killed is a fork of this process (no second import of torch), the same
    # command line; killed on an event, not a clock: as soon as the saved file holds two batches
    proc = forked(main, ["run", *SMALL_RUN, "--quiet", "--save", str(save), "--out", str(cut)])
    deadline = time.monotonic() + 60

    def saved_batches() -> int:
        try:
            return len(read_checkpoint(save)[0]["records"])
        except (OSError, ValueError):  # not written yet
            return 0

    while saved_batches() < 2 and proc.is_alive() and time.monotonic() < deadline:
        time.sleep(0.001)
    proc.kill()
    proc.join(30)
    assert proc.exitcode == -signal.SIGKILL and 2 <= len(read_checkpoint(save)[0]["records"]) < 6  # mid-run
    assert main(["run", "--resume", str(save), "--quiet", "--out", str(resumed)]) == 0
    expected, got = json.loads(whole.read_text()), json.loads(resumed.read_text())
    assert got["w_true"] == expected["w_true"] and len(got["batches"]) == 6
    assert numbers(got["batches"]) == numbers(expected["batches"])


def test_resume_refuses_a_conflicting_flag(tmp_path, capsys):
    save = tmp_path / "run.safetensors"
    small = [*SMALL_RUN[:-1], "20"]
    assert main(["run", *small, "--quiet", "--save", str(save)]) == 0
    assert main(["run", "--resume", str(save), "--method", "greedy", "--quiet"]) == 2
    assert "--method greedy conflicts with the run saved in" in capsys.readouterr().err
    saved = load_checkpoint(save, make_pool_like_cli())
    assert len(saved.records) == 2 and saved.learner.num_answered == 20


def make_pool_like_cli() -> QueryPool:
    from torchpref.pool import cached_pool

    return cached_pool(envs.make("lds"), 500, 0, progress=False)[0]


# ---- damaged files -------------------------------------------------------------------------------
OLD_FILE = Path(__file__).parent / "data" / "learner_without_digests.safetensors"


def old_file_pool() -> QueryPool:
    """The pool the old-format fixture was saved with (tests/data, written before content digests)."""
    return QueryPool.sample(envs.make("lds", dim=4), 60, seed=0)


def flip_tensor_byte(path, name: str) -> None:
    """Flip one bit in the middle of tensor ``name``'s bytes in the safetensors file ``path``."""
    data = bytearray(Path(path).read_bytes())
    size = int.from_bytes(data[:8], "little")
    start, end = json.loads(data[8 : 8 + size])[name]["data_offsets"]
    assert end > start, f"{name} is empty"
    data[8 + size + (start + end) // 2] ^= 0x10
    Path(path).write_bytes(bytes(data))


def rewrite_metadata(src, dst, edit, digests: bool = False) -> None:
    """Copy a learner file with its JSON edited (the digests dropped unless ``digests``)."""
    from safetensors import safe_open
    from safetensors.torch import save

    with safe_open(src, framework="pt") as f:
        entries = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    meta = json.loads(entries["torchpref"])
    edit(meta)
    entries["torchpref"] = json.dumps(meta)
    if not digests:
        entries.pop("torchpref.sha256", None)
    Path(dst).write_bytes(save(tensors, metadata=entries))


@pytest.fixture(scope="module")
def saved_learner(tmp_path_factory):
    pool = make_pool()
    learner = make_learner(pool)
    learner.run(SimulatedUser(torch.tensor(W_TRUE), seed=3), 10)
    path = tmp_path_factory.mktemp("saved") / "learner.safetensors"
    learner.save(path)
    return pool, path


@pytest.mark.parametrize(
    "name", ["posterior.samples", "answered.psi", "chain.psi", "chain.answers", "w_true", "rng.sampler"]
)
def test_a_bit_flip_in_any_tensor_is_refused_naming_it(saved_learner, tmp_path, name):
    pool, path = saved_learner
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(path.read_bytes())
    flip_tensor_byte(damaged, name)
    with pytest.raises(ValidationError, match=f"damaged: tensor '{name}' does not match its SHA-256"):
        ActiveLearner.load(damaged, pool)
    assert ActiveLearner.load(path, pool).num_answered == 10  # the undamaged file still loads


@pytest.mark.parametrize(
    "edit",
    [
        lambda m: m.update(format="torchpref.neural_learner/1"),
        lambda m: m.update(state={}),
        lambda m: m["config"].update(num_samples=float(m["config"]["num_samples"])),
        lambda m: m["config"].update(batch_size=7),
    ],
)
def test_an_edit_of_the_metadata_is_refused(saved_learner, tmp_path, edit):
    pool, path = saved_learner
    damaged = tmp_path / "damaged.safetensors"
    rewrite_metadata(path, damaged, edit, digests=True)
    with pytest.raises(ValidationError, match="damaged: its JSON metadata does not match its SHA-256"):
        ActiveLearner.load(damaged, pool)


def test_resume_refuses_a_damaged_file_in_one_line(tmp_path, capsys):
    save = tmp_path / "run.safetensors"
    assert main(["run", *SMALL_RUN[:-1], "20", "--quiet", "--save", str(save)]) == 0
    flip_tensor_byte(save, "posterior.samples")
    capsys.readouterr()
    assert main(["run", "--resume", str(save), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tensor 'posterior.samples' does not match its SHA-256" in err


def test_a_file_saved_before_content_digests_loads_with_a_warning():
    # tests/data: a learner file exactly as torchpref wrote it before content digests
    from torchpref.errors import TorchprefWarning

    with pytest.warns(TorchprefWarning, match="no content digests"):
        learner = ActiveLearner.load(OLD_FILE, old_file_pool())
    assert learner.num_answered == 10


@pytest.fixture
def undigested(tmp_path):
    """A saved learner (a fixed beta = 2) without its digests, as an older torchpref wrote them."""
    pool = make_pool()
    learner = make_learner(pool, beta=2.0)
    learner.run(SimulatedUser(torch.tensor(W_TRUE), seed=3), 10)
    learner.save(tmp_path / "new.safetensors")
    old = tmp_path / "old.safetensors"
    rewrite_metadata(tmp_path / "new.safetensors", old, lambda m: None)
    return pool, old


def test_a_file_without_digests_loads_with_a_warning(undigested):
    from torchpref.errors import TorchprefWarning

    pool, old = undigested
    with pytest.warns(TorchprefWarning, match="has no content digests .* damage cannot be detected"):
        assert ActiveLearner.load(old, pool).num_answered == 10


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m.update(format="torchpref.learnr/1"), "its format is 'torchpref.learnr/1'"),
        (lambda m: m.update(state={}), "is malformed: no entry 'next_id'"),
        (lambda m: m["config"].update(beta=int(m["config"]["beta"])), r"differs in: beta\)"),
    ],
)
def test_a_file_without_digests_edited_is_refused_naming_the_edit(undigested, tmp_path, edit, message):
    from torchpref.errors import TorchprefWarning

    pool, old = undigested
    damaged = tmp_path / "edited.safetensors"
    rewrite_metadata(old, damaged, edit)
    with pytest.warns(TorchprefWarning), pytest.raises(ValidationError, match=message):
        ActiveLearner.load(damaged, pool)


def test_answered_psi_must_be_rows_the_learner_asked(undigested):
    # without digests only the pool can tell that a row was damaged
    from torchpref.errors import TorchprefWarning

    pool, old = undigested
    flip_tensor_byte(old, "answered.psi")
    refused = pytest.raises(ValidationError, match=r"answered.psi row \d+ is not a row of the pool")
    with pytest.warns(TorchprefWarning), refused:
        ActiveLearner.load(old, pool)


def test_a_damaged_learned_features_file_is_refused(tmp_path):
    from torchpref.features import NeuralActiveLearner

    task = envs.make("driver")
    pool = QueryPool.sample(task, 60, seed=0)
    learner = NeuralActiveLearner(pool, task, ensemble=2, batch_size=5, num_samples=20, seed=0)
    learner.run(SimulatedUser(torch.tensor([0.5, -0.5, 0.5, -0.5]), seed=0), 5)
    path = tmp_path / "neural.safetensors"
    learner.save(path)
    assert NeuralActiveLearner.load(path, pool, task).num_answered == 5
    name = next(k for k in read_learner_tensors(path) if k.startswith("member.0."))
    flip_tensor_byte(path, name)
    with pytest.raises(ValidationError, match=f"tensor '{name}' does not match"):
        NeuralActiveLearner.load(path, pool, task)


def read_learner_tensors(path) -> list[str]:
    from safetensors import safe_open

    with safe_open(path, framework="pt") as f:
        return [k for k in f.keys() if f.get_slice(k).get_shape()]  # noqa: SIM118 (non-empty ones)
