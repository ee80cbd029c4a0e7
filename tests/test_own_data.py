"""Pools of features computed elsewhere: ``QueryPool.from_features`` and ``pool --from-file``."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchpref.cli import main
from torchpref.errors import PoolError, UnsupportedError
from torchpref.pool import QueryPool, read_feature_file, read_manifest, verify_pool

W = "--w-true=0.5,-0.3,0.7,0.1"


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def sides(K=200, d=4, seed=0):
    g = np.random.default_rng(seed)
    return g.normal(size=(K, d)), g.normal(size=(K, d))


def test_a_pool_of_features_saves_loads_and_verifies_without_a_task(tmp_path):
    a, b = sides()
    b[5] = a[5]  # identical sides: dropped, as in every pool, and listed
    pool = QueryPool.from_features(a, b, ids=[f"q{i}" for i in range(200)], meta={"source": "a test"})
    assert len(pool) == 199 and pool.manifest["dropped_rows"] == [5] and not pool.has_task
    assert pool.manifest["task"] is None and pool.manifest["source"] == "a test"
    pool.save(tmp_path / "p")
    assert verify_pool(tmp_path / "p")["hashed"]
    back = QueryPool.load(tmp_path / "p")
    assert torch.equal(back.psi, pool.psi) and back.manifest["ids"][5] == "q6"
    assert back.spec["sha256"] == pool.spec["sha256"]


def test_the_spec_identity_includes_a_content_digest(tmp_path):
    # two pools of other features must never pass for each other (QueryPool.load(spec=...))
    a, b = sides()
    one, other = QueryPool.from_features(a, b), QueryPool.from_features(a, b + 1e-3)
    assert one.spec["sha256"] != other.spec["sha256"]
    one.save(tmp_path / "p")
    with pytest.raises(PoolError, match="features from"):
        QueryPool.load(tmp_path / "p", spec=other.spec)


def test_psi_alone_is_a_pool_of_differences():
    psi = torch.randn(30, 3)
    assert torch.equal(QueryPool.from_features(psi=psi).psi, psi)


def test_phi_with_pairs_is_saved_in_the_pairs_from_format(tmp_path):
    phi = torch.randn(12, 3)
    pairs = torch.tensor([[0, 1], [2, 3], [4, 11], [1, 7]])
    pool = QueryPool.from_features(phi=phi, pairs=pairs, inputs=torch.randn(12, 5))
    pool.save(tmp_path / "p")
    report = verify_pool(tmp_path / "p")
    assert report["kind"] == "pairs_from" and report["rows"] == 12
    back = QueryPool.load(tmp_path / "p")
    assert torch.equal(back.pairs, pairs) and torch.equal(back.psi, phi[pairs[:, 0]] - phi[pairs[:, 1]])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"phi_a": [[1.0, 2.0], [3.0]], "phi_b": [[1.0, 2.0], [3.0, 4.0]]}, "phi_a is ragged"),
        ({"phi_a": [[1.0, 2.0], [3.0, float("nan")]], "phi_b": [[0.0, 2.0], [3.0, 4.0]]}, "phi_a row 1 "),
        ({"phi_a": [[1.0, 2.0]], "phi_b": [[1.0, 2.0], [3.0, 4.0]]}, "phi_a has 1 rows but phi_b has 2"),
        ({"phi_a": [[1.0, 2.0]], "phi_b": [[1.0, 2.0, 3.0]]}, "phi_a has 2 features per row but phi_b has 3"),
        ({"phi": [[1.0, 2.0], [3.0, 4.0]], "pairs": [[0, 1], [0, 2]]}, "pairs row 1 is .0, 2., outside"),
        ({"phi": [[1.0, 2.0], [3.0, 4.0]], "pairs": [[1, 1]]}, "pairs row 0 pairs trajectory 1 with itself"),
        ({"phi_a": [[1.0]], "phi_b": [[2.0]], "ids": ["x", "y"]}, "ids has 2 entries but there are 1"),
        ({"phi_a": [[1.0]]}, "give phi_a and phi_b"),
    ],
)
def test_bad_features_name_the_key_and_the_row(kwargs, message):
    with pytest.raises(PoolError, match=message):
        QueryPool.from_features(**kwargs)


def test_a_pool_without_a_task_refuses_to_make_one():
    pool = QueryPool.from_features(psi=torch.randn(5, 2), meta={"source": "my lab"})
    with pytest.raises(UnsupportedError, match="no task .its features come from my lab.*cannot render"):
        pool.make_task("render a query")


def write_npz(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def test_pool_from_file_writes_a_pool_every_subcommand_accepts(tmp_path, capsys):
    a, b = sides()
    src = write_npz(
        tmp_path / "trajectories.npz", phi_a=a, phi_b=b, ids=np.array([f"q{i}" for i in range(200)])
    )
    out = str(tmp_path / "pool")
    assert main(["pool", "--from-file", src, "--out", out]) == 0
    line = json.loads(capsys.readouterr().out)
    assert line["pairs"] == 200 and line["task"] is None
    assert read_manifest(out)["task"] is None and read_manifest(out)["source"] == "file trajectories.npz"
    assert main(["pool", "--verify", out]) == 0
    for user in ("softmax", "oracle"):
        run = str(tmp_path / f"{user}.json")
        args = ["run", "--pool", out, W, "--user", user, "--queries", "20", "--quiet", "--out", run]
        assert main(args) == 0
        result = json.loads(Path(run).read_text())
        assert result["config"]["task"] is None and result["batches"][-1]["alignment"] > 0.5
    capsys.readouterr()
    refusals = [
        ["run", "--pool", out, "--method", "nonbatch", "--queries", "5"],
        ["render", "--pool", out, "--query", "0", "--out", str(tmp_path / "c.gif")],
        ["optimize", "--task", "lds", "--w=1,0,0,0", "--pool", out],
    ]
    for args in refusals:
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "has no task" in err, err


def test_pool_from_a_csv_file(tmp_path, capsys):
    a, b = sides(K=20, d=3)
    header = "id," + ",".join([f"a_{i}" for i in range(3)] + [f"b_{i}" for i in range(3)])
    rows = [f"r{k}," + ",".join(f"{v:.6f}" for v in [*a[k], *b[k]]) for k in range(20)]
    (tmp_path / "f.csv").write_text("\n".join([header, *rows]) + "\n")
    assert main(["pool", "--from-file", str(tmp_path / "f.csv"), "--out", str(tmp_path / "p")]) == 0
    pool = QueryPool.load(tmp_path / "p")
    assert pool.manifest["ids"][3] == "r3"
    assert torch.allclose(pool.psi, torch.tensor(a - b, dtype=torch.float32), atol=1e-5)


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"phi_a": np.ones((3, 2))}, "lacks key 'phi_b'"),
        ({"phi_a": np.ones((3, 2)), "phi_b": np.zeros((2, 2))}, "phi_a has 3 rows but phi_b has 2"),
        ({"phi_a": np.array([[1.0, np.nan]]), "phi_b": np.zeros((1, 2))}, "phi_a row 0 holds NaN"),
        (
            {"phi_a": np.ones((1, 2)), "phi_b": np.zeros((1, 2)), "weights": np.ones(2)},
            "unknown key 'weights'",
        ),
    ],
)
def test_bad_npz_files_are_one_line_naming_the_key(tmp_path, capsys, arrays, message):
    src = write_npz(tmp_path / "bad.npz", **arrays)
    assert main(["pool", "--from-file", src, "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "bad.npz" in err, err


def test_a_bad_csv_row_is_named(tmp_path):
    (tmp_path / "f.csv").write_text("a_0,a_1,b_0,b_1\n1,2,3,4\n1,2,x,4\n")
    with pytest.raises(PoolError, match=r"column 'b_0' row 1 \(line 3\) is 'x'"):
        read_feature_file(tmp_path / "f.csv")
    (tmp_path / "g.csv").write_text("a_0,a_1,b_0\n1,2,3\n")
    with pytest.raises(PoolError, match="lacks column 'b_1'"):
        read_feature_file(tmp_path / "g.csv")
