"""Pools on disk are verified and never silently wrong (pool format 2)."""

import json
import os
import random
import shutil
import signal
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from torchpref import envs
from torchpref.atomic import temporary_path
from torchpref.envs.lds import LDS
from torchpref.errors import PoolError, TorchprefError
from torchpref.pool import (
    PoolPlan,
    QueryPool,
    cached_pool,
    content_hash,
    verify_pool,
)
from torchpref.pool.assemble import assemble
from torchpref.resources import available_memory_bytes, estimate_pool_bytes

from .conftest import fork_server, forked, worker_processes


@pytest.fixture
def lds():
    return envs.make("lds", dim=3)


@pytest.fixture
def pool_dir(tmp_path, lds):
    """A 3-chunk independent pool (150 pairs, chunks of 50), seed 0."""
    QueryPool.build(lds, tmp_path / "p", 150, seed=0, chunk_size=50, progress=False)
    return tmp_path / "p"


def chunk(directory, i):
    return directory / f"chunk_{i:05d}.safetensors"


def manifest_of(directory):
    return json.loads((directory / "manifest.json").read_text())


def write_manifest(directory, manifest):
    (directory / "manifest.json").write_text(json.dumps(manifest))


def resave(path, change):
    """Rewrite a chunk file's tensors through ``change``, keeping its metadata."""
    with safe_open(str(path), "pt") as f:
        metadata = f.metadata()
    tensors = change(load_file(str(path)))
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(path), metadata=metadata)


def refused(directory, *fragments):
    """Loading and verifying both refuse with one line holding every fragment."""
    for read in (QueryPool.load, verify_pool):
        with pytest.raises(PoolError) as info:
            read(directory)
        message = str(info.value)
        assert "\n" not in message and all(f in message for f in fragments), message
    return message


# ---- format 2 ---------------------------------------------------------------------------------
def test_manifest_records_rows_and_content_hash_of_every_chunk(pool_dir):
    m = manifest_of(pool_dir)
    assert m["format"] == 2 and m["chunks"] == 3 and (m["input_dim"], m["feature_dim"]) == (3, 3)
    assert [e["rows"] for e in m["chunk_info"]] == [50, 50, 50]
    for i, entry in enumerate(m["chunk_info"]):
        # the hash is of the tensors (sorted keys, name:dtype:shape line, raw bytes), not the file
        assert entry["sha256"] == content_hash(load_file(str(chunk(pool_dir, i))))
        with safe_open(str(chunk(pool_dir, i)), "pt") as f:
            md = f.metadata()
        assert (md["format"], md["seed"], md["chunk"], md["rows"]) == ("2", "0", str(i), "50")
        assert md["sha256"] == entry["sha256"]
    report = verify_pool(pool_dir)
    assert report["chunks"] == 3 and report["rows"] == 150 and report["hashed"]
    assert report["bytes"] == sum(chunk(pool_dir, i).stat().st_size for i in range(3))


def test_pairs_from_pool_keeps_its_pairs_and_trajectory_table(tmp_path, lds):
    pool = QueryPool.build(lds, tmp_path / "pf", pairs_from=20, seed=0, chunk_size=8, progress=False)
    table = pool.trajectories
    assert pool.pairs.shape == (190, 2) and pool.pairs.dtype == torch.int64
    assert table.features.shape == (20, 3) and table.inputs.shape == (20, 3) and len(table) == 20
    assert (pool.pairs[:, 0] < pool.pairs[:, 1]).all()
    assert torch.equal(pool.features, table.features[pool.pairs])
    assert torch.equal(pool.inputs, table.inputs[pool.pairs])
    assert (tmp_path / "pf" / "pairs.safetensors").exists()
    assert manifest_of(tmp_path / "pf")["pairs_info"]["rows"] == 190
    again = QueryPool.load(tmp_path / "pf")
    assert torch.equal(again.pairs, pool.pairs) and torch.equal(again.psi, pool.psi)
    # stored pairs are what a load uses: editing them is refused
    pairs_file = tmp_path / "pf" / "pairs.safetensors"
    resave(pairs_file, lambda t: {"pairs": t["pairs"].flip(0)})
    refused(tmp_path / "pf", "pairs.safetensors does not match its sha256")
    independent = QueryPool.sample(lds, 20, seed=0)
    assert independent.pairs is None and independent.trajectories is None


def test_a_pool_of_features_alone(tmp_path):
    features = torch.rand(30, 2, 4, generator=torch.Generator().manual_seed(0))
    pool = QueryPool(None, features, {"task": "lds", "spec": {"task": "lds"}, "seed": 0, "size": 30})
    assert pool.inputs is None and torch.equal(pool.psi, features[:, 0] - features[:, 1])
    pool.save(tmp_path / "f")
    back = QueryPool.load(tmp_path / "f")
    assert back.inputs is None and torch.equal(back.features, features)
    assert verify_pool(tmp_path / "f")["rows"] == 30 and back.to("cpu").inputs is None


def test_save_removes_chunks_of_an_earlier_bigger_pool(tmp_path, lds):
    QueryPool.sample(lds, 300, seed=0, chunk_size=50).save(tmp_path / "s")
    small = QueryPool.sample(lds, 60, seed=1, chunk_size=50)
    small.save(tmp_path / "s")
    assert torch.equal(QueryPool.load(tmp_path / "s").inputs, small.inputs)


# ---- format 1 still loads -------------------------------------------------------------------
def write_v1(directory, task, size, seed, chunk_size, pairs_from=None):
    """A pool the way format 1 wrote it: plain chunks, a manifest without chunk_info."""
    from torchpref.pool import simulate_chunk

    directory.mkdir(parents=True)
    plan = PoolPlan(task.spec(), size, seed, chunk_size, pairs_from)
    for i in range(plan.num_chunks):
        save_file(simulate_chunk(task, seed, i, plan.chunk_rows(i), plan.sides), str(chunk(directory, i)))
    manifest = {
        "format": 1,
        "task": task.name,
        "options": task.options,
        "spec": task.spec(),
        "kind": plan.kind,
        "size": size,
        "pairs_from": pairs_from,
        "seed": seed,
        "chunk_size": chunk_size,
        "chunks": plan.num_chunks,
        "versions": {},
        "complete": True,
    }
    write_manifest(directory, manifest)


def test_format_1_pools_still_load(tmp_path, lds):
    write_v1(tmp_path / "v1", lds, 130, 2, 50)
    pool = QueryPool.load(tmp_path / "v1", spec=lds.spec())
    assert torch.equal(pool.inputs, QueryPool.sample(lds, 130, seed=2, chunk_size=50).inputs)
    report = verify_pool(tmp_path / "v1")
    assert (report["format"], report["hashed"], report["rows"], report["chunks"]) == (1, False, 130, 3)
    write_v1(tmp_path / "v1pf", lds, 50, 0, 8, pairs_from=20)
    old = QueryPool.load(tmp_path / "v1pf")
    new = QueryPool.build(lds, tmp_path / "v2pf", 50, seed=0, pairs_from=20, chunk_size=8, progress=False)
    assert torch.equal(old.pairs, new.pairs) and torch.equal(old.features, new.features)
    # structure is still checked without hashes
    chunk(tmp_path / "v1", 1).write_bytes(chunk(tmp_path / "v1", 1).read_bytes()[:100])
    refused(tmp_path / "v1", "chunk_00001.safetensors is truncated")


# ---- damage is refused with one line naming the file and the difference ---------------------
def _flip_last_bit(d):
    data = bytearray(chunk(d, 1).read_bytes())
    data[-1] ^= 1
    chunk(d, 1).write_bytes(bytes(data))


def _from_other_seed(d):
    other = d.parent / "other"
    QueryPool.build(envs.make("lds", dim=3), other, 150, seed=1, chunk_size=50, progress=False)
    shutil.copy(chunk(other, 1), chunk(d, 1))


def _hundred_rows(d):
    other = d.parent / "big"
    QueryPool.build(envs.make("lds", dim=3), other, 300, seed=0, chunk_size=100, progress=False)
    shutil.copy(chunk(other, 1), chunk(d, 1))


def _edit(d, key, **change):
    m = manifest_of(d)
    if key is None:
        m.update(change)
    else:
        del m[key]
    write_manifest(d, m)


def _swap(d):
    a, b = chunk(d, 0).read_bytes(), chunk(d, 1).read_bytes()
    chunk(d, 0).write_bytes(b)
    chunk(d, 1).write_bytes(a)


def _edit_features(t):
    t["features"][3, 0, 1] += 0.5
    return t


DAMAGE = {
    "missing key": (lambda d: _edit(d, "seed"), ["manifest.json lacks 'seed'"]),
    "json list": (lambda d: (d / "manifest.json").write_text("[1, 2]"), ["holds a JSON list"]),
    "invalid json": (lambda d: (d / "manifest.json").write_text('{"format": 2,'), ["not valid JSON"]),
    "manifest is a directory": (
        lambda d: ((d / "manifest.json").unlink(), (d / "manifest.json").mkdir()),
        ["manifest.json is a directory"],
    ),
    "newer format": (lambda d: _edit(d, None, format=3), ["format 3", "upgrade torchpref"]),
    "empty chunk": (lambda d: chunk(d, 1).write_bytes(b""), ["chunk_00001.safetensors is empty"]),
    "truncated chunk": (
        lambda d: chunk(d, 1).write_bytes(chunk(d, 1).read_bytes()[:-40]),
        ["chunk_00001.safetensors is truncated"],
    ),
    "chunk is a directory": (
        lambda d: (chunk(d, 1).unlink(), chunk(d, 1).mkdir()),
        ["chunk_00001.safetensors is a directory"],
    ),
    "missing chunk": (lambda d: chunk(d, 2).unlink(), ["chunk_00002.safetensors is missing"]),
    "wrong shape": (
        lambda d: resave(chunk(d, 1), lambda t: {**t, "features": torch.zeros(50, 2, 4)}),
        ["chunk_00001.safetensors has features of shape (50, 2, 4), expected (50, 2, 3)"],
    ),
    "int64 chunk": (
        lambda d: resave(chunk(d, 1), lambda t: {**t, "features": t["features"].long()}),
        ["chunk_00001.safetensors has features of dtype int64, expected float32"],
    ),
    "lowered chunks": (lambda d: _edit(d, None, chunks=2), ["manifest.json lists 2 chunks"]),
    "lowered chunks and chunk_info": (
        lambda d: _edit(d, None, chunks=2, chunk_info=manifest_of(d)["chunk_info"][:2]),
        ["lists 2 chunks, but its size 150 and chunk size 50 make 3"],
    ),
    "edited rows": (
        lambda d: _edit(
            d,
            None,
            chunk_info=[
                {**e, "rows": 40} if i == 1 else e for i, e in enumerate(manifest_of(d)["chunk_info"])
            ],
        ),
        ["says chunk_00001.safetensors has 40 rows"],
    ),
    "extra chunk": (
        lambda d: shutil.copy(chunk(d, 0), chunk(d, 3)),
        ["chunk_00003.safetensors, beyond the 3 chunks"],
    ),
    "duplicated chunk": (
        lambda d: shutil.copy(chunk(d, 0), chunk(d, 1)),
        ["chunk_00001.safetensors has chunk number 0 in its metadata, expected 1"],
    ),
    "reordered chunks": (_swap, ["chunk_00000.safetensors has chunk number 1 in its metadata, expected 0"]),
    "one-bit flip": (_flip_last_bit, ["chunk_00001.safetensors does not match its sha256"]),
    "100-row chunk": (_hundred_rows, ["chunk_00001.safetensors holds 100 rows, the manifest says 50"]),
    "chunk of another seed": (
        _from_other_seed,
        ["chunk_00001.safetensors has seed 1 in its metadata, the manifest says 0"],
    ),
    "edited features": (
        lambda d: resave(chunk(d, 2), _edit_features),
        ["chunk_00002.safetensors does not match its sha256"],
    ),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_damaged_pools_are_refused_in_one_line(pool_dir, case):
    damage, fragments = DAMAGE[case]
    damage(pool_dir)
    message = refused(pool_dir, *fragments)
    assert message.startswith(f"pool {pool_dir}") or "upgrade torchpref" in message
    assert isinstance(PoolError(message), ValueError) and isinstance(PoolError(message), TorchprefError)


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_the_command_line_refuses_a_damaged_pool_with_one_line_and_status_2(pool_dir, case, capsys):
    from torchpref.cli import main

    DAMAGE[case][0](pool_dir)
    for argv in (
        ["pool", "--verify", str(pool_dir)],
        ["run", "--pool", str(pool_dir), "--queries", "10", "--samples", "50", "--holdout", "0", "--quiet"],
    ):
        assert main(argv) == 2, argv
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
        assert all(f in lines[0] for f in DAMAGE[case][1]), lines[0]
        assert "Traceback" not in captured.err + captured.out


def test_every_flipped_bit_is_refused(tmp_path):
    # every byte of the header (length, JSON, padding) and a sample of the tensor bytes
    d = tmp_path / "p"
    QueryPool.build(envs.make("lds", dim=2), d, 60, seed=0, chunk_size=20, progress=False)
    original = chunk(d, 1).read_bytes()
    header = 8 + int.from_bytes(original[:8], "little")
    rng = random.Random(0)
    positions = [(i, i % 8) for i in range(header)]
    positions += [(rng.randrange(header, len(original)), rng.randrange(8)) for _ in range(64)]
    for at, bit in positions:
        data = bytearray(original)
        data[at] ^= 1 << bit
        chunk(d, 1).write_bytes(bytes(data))
        with pytest.raises(PoolError, match="chunk_00001.safetensors"):
            verify_pool(d)
    chunk(d, 1).write_bytes(original)
    verify_pool(d)


def test_verify_false_skips_only_the_hash(pool_dir):
    resave(chunk(pool_dir, 2), _edit_features)
    assert len(QueryPool.load(pool_dir, verify=False)) == 150
    with pytest.raises(PoolError, match="does not match its sha256"):
        QueryPool.load(pool_dir)
    shutil.copy(chunk(pool_dir, 0), chunk(pool_dir, 1))
    with pytest.raises(PoolError, match="chunk number 0"):  # metadata is always checked
        QueryPool.load(pool_dir, verify=False)


# ---- resumed builds keep what verifies and rebuild the rest ----------------------------------
def test_a_build_over_chunks_of_another_seed_rebuilds_them(tmp_path, lds):
    d = tmp_path / "p"
    QueryPool.build(lds, d, 150, seed=1, chunk_size=50, progress=False)
    (d / "manifest.json").unlink()
    pool = QueryPool.build(lds, d, 150, seed=0, chunk_size=50, progress=False)
    assert torch.equal(pool.inputs, QueryPool.sample(lds, 150, seed=0, chunk_size=50).inputs)
    assert verify_pool(d)["chunks"] == 3
    for i in range(3):
        with safe_open(str(chunk(d, i)), "pt") as f:
            assert f.metadata()["seed"] == "0"


def test_a_resumed_build_rebuilds_damaged_chunks_and_clears_leftovers(pool_dir, lds):
    fresh = QueryPool.sample(lds, 150, seed=0, chunk_size=50)
    _flip_last_bit(pool_dir)
    m = manifest_of(pool_dir)
    m["complete"] = False
    del m["chunk_info"]  # a killed build never wrote it
    write_manifest(pool_dir, m)
    chunk(pool_dir, 2).write_bytes(b"half a chunk")
    (pool_dir / "chunk_00000.safetensors.999.abcd.tmp").write_bytes(b"left by a killed writer")
    shutil.copy(chunk(pool_dir, 0), chunk(pool_dir, 7))
    pool = QueryPool.build(lds, pool_dir, 150, seed=0, chunk_size=50, progress=False)
    assert torch.equal(pool.inputs, fresh.inputs) and torch.equal(pool.features, fresh.features)
    names = sorted(p.name for p in pool_dir.iterdir())
    assert names == [".lock", *(chunk(pool_dir, i).name for i in range(3)), "manifest.json"]
    # a complete pool with a damaged chunk: building it again repairs it
    resave(chunk(pool_dir, 1), _edit_features)
    pool = QueryPool.build(lds, pool_dir, 150, seed=0, chunk_size=50, progress=False)
    assert torch.equal(pool.features, fresh.features)


def test_a_build_refuses_a_damaged_manifest_and_says_what_to_do(pool_dir, lds):
    (pool_dir / "manifest.json").write_text("{")
    with pytest.raises(PoolError, match="has a damaged manifest.json .*remove .*manifest.json and run"):
        QueryPool.build(lds, pool_dir, 150, seed=0, chunk_size=50, progress=False)


def test_the_cache_repairs_a_damaged_entry(tmp_path, monkeypatch, lds):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path))
    pool, directory, cached = cached_pool(lds, 60, 0, progress=False, chunk_size=20)
    (directory / "manifest.json").write_text("[]")
    again, _, cached = cached_pool(lds, 60, 0, progress=False, chunk_size=20)
    assert not cached and torch.equal(again.inputs, pool.inputs)
    _flip_last_bit(directory)
    again, _, cached = cached_pool(lds, 60, 0, progress=False, chunk_size=20)
    assert not cached and torch.equal(again.inputs, pool.inputs)
    assert cached_pool(lds, 60, 0, progress=False, chunk_size=20)[2]


# ---- non-finite features ----------------------------------------------------------------------
class Spiky(LDS):
    """An LDS whose third chunk's row 17 (second side) has a NaN feature."""

    name = "spiky"

    def __init__(self, bad=float("nan")):
        super().__init__(dim=2)
        self.calls, self.bad = 0, bad

    def _features(self, inputs):
        out = inputs.clone()
        if self.calls == 2:
            out[17 * 2 + 1, 0] = self.bad
        self.calls += 1
        return out


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_features_are_refused_naming_task_chunk_and_row(tmp_path, bad):
    with pytest.raises(PoolError, match=r"task 'spiky' chunk 2 row 17 has NaN or infinite features"):
        QueryPool.build(Spiky(bad), tmp_path / "p", 100, chunk_size=20, progress=False)
    assert not manifest_of(tmp_path / "p")["complete"]
    with pytest.raises(PoolError, match="chunk 2 row 17"):
        QueryPool.sample(Spiky(bad), 100, chunk_size=20)


def test_a_nan_pair_is_not_counted_as_identical(lds):
    inputs = torch.rand(10, 2, 3)
    features = inputs.clone()
    features[3, 1] = features[3, 0]  # identical: dropped
    features[5, :, 0] = float("nan")  # identical and NaN: not dropped, refused
    plan = PoolPlan(lds.spec(), 10, 0, 10, None)
    with pytest.raises(PoolError, match="pool features holds 2 NaN"):
        QueryPool(**assemble(plan, [{"inputs": inputs, "features": features}], "cpu"))
    features[5, :, 0] = 0.5
    parts = assemble(plan, [{"inputs": inputs, "features": features}], "cpu")
    assert QueryPool(**parts).manifest["dropped_identical"] == 1


# ---- memory -----------------------------------------------------------------------------------
def test_a_pool_too_big_for_memory_is_refused_at_once(tmp_path, lds, monkeypatch):
    import torchpref.pool.simulate

    def refuse(*args, **kwargs):  # "at once": before any simulation, whatever the machine's load
        raise AssertionError("a chunk was simulated before the refusal")

    monkeypatch.setattr(torchpref.pool.simulate, "simulate_chunk", refuse)
    with pytest.raises(
        PoolError,
        match=r"a pool of 1000000000000 pairs needs about .* TB of memory, more "
        r"than the .* available; lower size",
    ):
        QueryPool.build(lds, tmp_path / "huge", 1_000_000_000_000, progress=False)
    with pytest.raises(PoolError, match=r"lower pairs_from"):
        QueryPool.build(lds, tmp_path / "huge", pairs_from=10_000_000, progress=False)
    with pytest.raises(PoolError, match=r"lower pairs_from"):  # the pair indices alone do not fit
        QueryPool.build(lds, tmp_path / "huge", 100, pairs_from=10_000_000, progress=False)
    with pytest.raises(PoolError, match=r"lower size"):
        QueryPool.sample(lds, 1_000_000_000_000)
    assert not (tmp_path / "huge").exists()


def test_memory_estimate_covers_the_loaded_pool(lds):
    pool = QueryPool.sample(lds, 1000, seed=0)
    loaded = sum(t.numel() * t.element_size() for t in (pool.inputs, pool.features, pool.psi))
    assert loaded <= estimate_pool_bytes(3, 3, 1000, None) <= 3 * loaded
    assert estimate_pool_bytes(3, 3, None, 100) > estimate_pool_bytes(3, 3, 10, 100)
    assert 0 < available_memory_bytes() < 1 << 62


# ---- concurrency ------------------------------------------------------------------------------
def _builder(root: Path, me: int) -> None:
    """One of the concurrent builders: the same 20 pools and 20 cache entries as the others."""
    os.environ["TORCHPREF_CACHE"] = str(root / "cache")
    task = envs.make("lds", dim=2)
    (root / f"ready{me}").touch()
    while not (root / "go").exists():
        time.sleep(0.005)
    for r in range(20):
        QueryPool.build(task, root / f"p{r}", 90, seed=r, chunk_size=30, progress=False)
        cached_pool(task, 40, r, chunk_size=20, progress=False)


def test_concurrent_builders_of_one_pool_share_it(tmp_path):
    # 4 processes build the same 20 pools (and 20 cache entries) at once: forks of this one, so
    # that they start together without importing torch four times
    procs = [forked(_builder, tmp_path, k) for k in range(4)]
    try:
        deadline = time.time() + 60
        while len(list(tmp_path.glob("ready*"))) < 4 and time.time() < deadline:
            time.sleep(0.01)
        (tmp_path / "go").touch()
        for p in procs:
            p.join(60)
    finally:
        for p in procs:
            p.kill()
            p.join()
    assert [p.exitcode for p in procs] == [0] * 4  # a builder's traceback is on stderr
    task = envs.make("lds", dim=2)
    for r in range(20):
        d = tmp_path / f"p{r}"
        verify_pool(d)
        reference = QueryPool.sample(task, 90, seed=r, chunk_size=30)
        chunks = torch.cat([load_file(str(chunk(d, i)))["inputs"] for i in range(3)])
        assert torch.equal(chunks, reference.inputs)
        assert not list(d.glob("*.tmp"))
    entries = sorted((tmp_path / "cache" / "pools").iterdir())
    assert len(entries) == 20
    for entry in entries:
        verify_pool(entry)


def test_temporary_files_are_unique_per_writer(tmp_path):
    target = tmp_path / "chunk_00003.safetensors"
    a, b = temporary_path(target), temporary_path(target)
    assert a != b and a.name.startswith(f"chunk_00003.safetensors.{os.getpid()}.") and a.suffix == ".tmp"


# ---- workers die with their parent ------------------------------------------------------------
def _slow_build(out: Path) -> None:
    """A build of two workers that would run for minutes (a fork of this process)."""
    QueryPool.build(envs.make("lds", dim=2), out, 5_000_000, chunk_size=2_000, workers=2, progress=False)


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _start_build_and_wait_for_workers(out):
    # The building process is a fork of this one (its torch is imported already); its two
    # workers are started by the pool as in any run, from this process's fork server, which the
    # fork shares (this process runs no pool meanwhile: the server's workers are the build's).
    fork_server()
    proc = forked(_slow_build, out)
    deadline = time.time() + 60
    workers = []
    while time.time() < deadline and proc.is_alive():
        workers = [pid for pid, _ in worker_processes(os.getpid())]
        if len(workers) == 2 and list(out.glob("chunk_*.safetensors")):
            break
        time.sleep(0.02)
    assert len(workers) == 2 and proc.is_alive(), f"the build ended with exit code {proc.exitcode}"
    return proc, workers


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_die_with_their_parent(tmp_path, sig):
    proc, workers = _start_build_and_wait_for_workers(tmp_path / "p")
    try:
        os.kill(proc.pid, sig)
        proc.join(20)
        # SIGTERM: the build raises SystemExit(143) and stops its workers (a traceback, if any,
        # is on stderr); SIGKILL: the kernel ends the workers (PR_SET_PDEATHSIG)
        expected = -signal.SIGKILL if sig == signal.SIGKILL else 128 + signal.SIGTERM
        assert proc.exitcode == expected
        deadline = time.time() + 10
        while any(_alive(w) for w in workers) and time.time() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers)
        if sig == signal.SIGTERM:  # a clean stop leaves no temporary file
            assert not list((tmp_path / "p").glob("*.tmp"))
    finally:
        proc.kill()
        proc.join()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
