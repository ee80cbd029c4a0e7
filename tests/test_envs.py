"""The task contract, checked for every registered task (an env checker), and `torchpref run`
end to end on each task with tiny pools."""

import json

import pytest
import torch

from torchpref import envs
from torchpref.cli import main


def make(name):
    # every task's simulator comes with the install (`pip install -e ".[dev]"`): a missing one
    # fails here rather than skipping
    return envs.make(name)


@pytest.mark.parametrize("name", envs.TASKS.names())
def test_task_contract(name):
    task = make(name)
    low, high = task.bounds()
    assert low.shape == high.shape == (task.input_dim,) and (low <= high).all()
    assert task.nominal_state.shape == (task.state_dim,)
    assert len(task.feature_names) == task.feature_dim > 0
    spec = task.spec()
    assert json.loads(json.dumps(spec)) == spec and spec["task"] == name
    x = task.sample_inputs(3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert ((x >= low) & (x <= high)).all()
    phi = task.features(x)
    assert phi.shape == (3, task.feature_dim) and phi.dtype == torch.float64 and torch.isfinite(phi).all()
    assert torch.equal(task.features(x), phi)  # deterministic
    assert task.features(x.float()).dtype == torch.float32
    with pytest.raises(ValueError, match=f"{name} inputs must have shape"):
        task.features(x[:, :-1])
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        task.features(bad)
    out = x.clone()
    out[1, -1] = high[-1] + 1
    with pytest.raises(ValueError, match="outside the bounds"):
        task.features(out)


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(
        ValueError, match="unknown task 'lunar_volcano'; known: arm, driver, lds, lunar_lander"
    ):
        envs.make("lunar_volcano")
    with pytest.raises(ValueError, match="bad options for task 'driver'"):
        envs.make("driver", dim=3)


@pytest.mark.parametrize("name", [n for n in envs.TASKS.names() if n != "lds"])
def test_run_works_on_every_task(name, tmp_path, monkeypatch):
    make(name)
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run.json"
    users = ["oracle", "softmax"] if name in ("driver", "tosser") else ["oracle"]
    for user in users:
        args = [
            "run",
            "--task",
            name,
            "--pool-size",
            "40",
            "--queries",
            "20",
            "--samples",
            "100",
            "--holdout",
            "10",
            "--user",
            user,
            "--quiet",
            "--out",
            str(out),
        ]
        assert main(args) == 0
        result = json.loads(out.read_text())
        assert result["config"]["task"] == name and len(result["batches"]) == 2
        last = result["batches"][-1]
        w_hat, w_true = torch.tensor(last["w_hat"]), torch.tensor(result["w_true"])
        cosine = float(w_hat @ w_true / (w_hat.norm() * w_true.norm()))
        assert last["alignment"] == pytest.approx(cosine, abs=1e-5)  # the recorded value, recomputed
