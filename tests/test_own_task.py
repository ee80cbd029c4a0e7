"""GymnasiumTask, tasks by import path and register, and the docs/own_task.md walk-through."""

import doctest
import json
import re
from pathlib import Path

import gymnasium  # noqa: F401  (the envs extra: a missing package fails, never skips)
import numpy as np
import pytest
import torch

from torchpref import envs
from torchpref.cli import main
from torchpref.envs import GymnasiumTask
from torchpref.errors import TorchprefTypeError, UnknownNameError, ValidationError
from torchpref.pool import QueryPool

DOC = Path(__file__).resolve().parents[1] / "docs" / "own_task.md"
MARKER = "# mytasks.py ends here"


def walkthrough() -> str:
    return re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)


def car_features(states, actions, lengths):
    return torch.stack([states[..., 0].max(1).values, actions.abs().mean((1, 2)), lengths.double()], 1)


def car_task(**kw):
    kw.setdefault("feature_names", ["max_position", "effort", "steps"])
    return GymnasiumTask("MountainCarContinuous-v0", car_features, horizon=30, segments=3, **kw)


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def test_the_module_examples_run():
    import torchpref.envs.gymnasium_task as module

    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted >= 4


def test_inputs_are_the_action_box_repeated_per_segment_and_the_spec_names_what_matters():
    task = car_task()
    assert (task.input_dim, task.state_dim, task.feature_dim) == (3, 0, 3)
    low, high = task.bounds()
    assert low.tolist() == [-1.0] * 3 and high.tolist() == [1.0] * 3
    options = task.spec()["options"]
    assert options["env"] == "MountainCarContinuous-v0" and options["horizon"] == 30
    assert options["segments"] == 3 and options["features"] == f"{__name__}.car_features"
    assert task.spec()["features_version"] == "1"
    assert car_task(features_version="2").spec() != task.spec()  # a cached pool is refused


def test_rollout_records_each_segments_action_and_the_features_see_it():
    task = car_task()
    x = torch.tensor([[1.0, -0.5, 0.25]], dtype=torch.float64)
    r = task.rollout(x)
    assert r.states.shape == (1, 30, 2) and r.actions.shape == (1, 30, 1) and int(r.lengths[0]) == 30
    assert r.actions[0, :10, 0].eq(1.0).all() and r.actions[0, 10:20, 0].eq(-0.5).all()
    assert r.actions[0, 20:, 0].eq(0.25).all()
    phi = task.features(x)
    assert phi.dtype == torch.float64 and phi[0, 2] == 30


def test_an_early_end_gives_lengths_and_pads_with_the_last_state_and_zero_actions():
    task = GymnasiumTask("InvertedPendulum-v5", car_features, horizon=50, segments=2, feature_names="abc")
    r = task.rollout(torch.tensor([[3.0, 3.0]]))  # full force: the pole falls within a few steps
    n = int(r.lengths[0])
    assert 0 < n < 50
    assert torch.equal(r.states[0, n:], r.states[0, n - 1].expand(50 - n, -1))
    assert r.actions[0, n:].eq(0).all() and r.actions[0, :n].eq(3.0).all()


def test_a_two_argument_feature_function_is_refused_when_an_episode_ends_early():
    task = GymnasiumTask(
        "InvertedPendulum-v5", lambda s, a: s[:, -1], horizon=50, segments=2, feature_names="abcd"
    )
    with pytest.raises(ValidationError, match="takes no lengths; give it a third argument"):
        task.features(torch.tensor([[3.0, 3.0]]))
    # where nothing ends early it is called as (states, actions)
    two = GymnasiumTask(
        "MountainCarContinuous-v0", lambda s, a: s[:, -1], horizon=10, segments=1, feature_names="pv"
    )
    assert two.features(torch.zeros(2, 1)).shape == (2, 2)


def test_an_nn_module_is_a_feature_function_and_names_its_features_by_probing():
    class Last(torch.nn.Module):
        def forward(self, states, actions, lengths):
            return states[:, -1]

    task = GymnasiumTask("MountainCarContinuous-v0", Last(), horizon=10, segments=2)
    assert task.feature_names == ("feature_0", "feature_1")
    assert task.spec()["options"]["features"].endswith("Last")


def test_a_given_initial_state_is_written_by_the_hook():
    def set_state(env, x):
        env.unwrapped.state = np.array(x, dtype=np.float64)

    task = car_task(state_low=[-0.6, 0.0], state_high=[-0.4, 0.0], set_state=set_state)
    assert task.state_dim == 2 and task.nominal_state.tolist() == [-0.5, 0.0]
    a, b = task.rollout(
        torch.tensor([[-0.6, 0.0, 0, 0, 0], [-0.4, 0.0, 0, 0, 0]], dtype=torch.float64)
    ).states
    assert a[0, 0] < b[0, 0]
    with pytest.raises(ValidationError, match="needs set_state"):
        car_task(state_low=[-0.6, 0.0], state_high=[-0.4, 0.0])


def test_truncation_before_the_horizon_is_an_error():
    task = GymnasiumTask(
        lambda render_mode=None: gymnasium.make("MountainCarContinuous-v0", max_episode_steps=5),
        car_features,
        horizon=10,
        segments=1,
        feature_names="abc",
    )
    with pytest.raises(ValidationError, match="truncated the episode after 5 steps, before the horizon"):
        task.features(torch.zeros(1, 1))


def test_discrete_actions_and_bad_counts_are_refused():
    with pytest.raises(ValidationError, match="needs a Box action space"):
        GymnasiumTask("CartPole-v1", car_features, horizon=10, segments=1)
    with pytest.raises(ValidationError, match="segments .* must not exceed the horizon"):
        GymnasiumTask("MountainCarContinuous-v0", car_features, horizon=3, segments=4)


def test_register_and_load_task():
    name = "test_own_task_car"
    if name not in envs.TASKS:
        envs.register(name, car_task)
    assert envs.make(name).feature_names == ("max_position", "effort", "steps")
    task = envs.load_task(f"{__name__}:car_task")
    assert task.name == f"{__name__}:car_task"
    with pytest.raises(UnknownNameError, match="cannot import module 'no_such_module'"):
        envs.load_task("no_such_module:make")
    with pytest.raises(UnknownNameError, match="has no 'nothing'"):
        envs.load_task(f"{__name__}:nothing")
    with pytest.raises(TorchprefTypeError, match="not a torchpref.envs.Task"):
        envs.load_task(f"{__name__}:walkthrough")
    with pytest.raises(UnknownNameError, match="unknown task"):  # a manifest's name never imports
        envs.make(f"{__name__}:car_task")


# The walk-through itself runs in tests/test_docs_examples.py (own_task.md[0]): in a fresh process
# with a user's environment (no MUJOCO_GL), writing pendulum_best.gif to its temporary folder.


def test_an_import_path_task_works_in_every_subcommand(tmp_path, monkeypatch, capsys):
    (tmp_path / "mytasks.py").write_text(walkthrough().split(MARKER)[0])
    monkeypatch.syspath_prepend(str(tmp_path))
    path, pool_dir = "mytasks:make_pendulum", str(tmp_path / "pool")
    assert main(["pool", "--task", path, "--size", "30", "--out", pool_dir]) == 0
    manifest = json.loads((tmp_path / "pool" / "manifest.json").read_text())
    assert manifest["task"] == path and manifest["spec"]["options"]["features"] == "mytasks.pendulum_features"
    capsys.readouterr()

    small = ["--queries", "10", "--samples", "100", "--holdout", "0", "--quiet"]
    assert main(["run", "--pool", pool_dir, *small]) == 2
    err = capsys.readouterr().err
    assert f"built for the task '{path}', imported from code; pass --task {path}" in err
    out = tmp_path / "run.json"
    assert main(["run", "--pool", pool_dir, "--task", path, *small, "--out", str(out)]) == 0
    assert json.loads(out.read_text())["batches"][-1]["queries"] == 10
    assert main(["run", "--pool", pool_dir, "--task", "mytasks:other", *small]) == 2
    assert "conflicts with the pool" in capsys.readouterr().err
    assert main(["run", "--task", path, "--pool-size", "30", *small]) == 0  # the cached pool

    assert main(["render", "--pool", pool_dir, "--query", "0", "--out", str(tmp_path / "q.gif")]) == 2
    assert f"pass --task {path} to render it" in capsys.readouterr().err
    clip = tmp_path / "q.gif"
    args = ["--pool", pool_dir, "--query", "0", "--out", str(clip), "--frames", "2"]
    assert main(["render", "--task", path, *args]) == 0 and clip.stat().st_size > 0

    best = tmp_path / "best.gif"
    w = "--w=1,-0.3,-0.3,-0.5"
    assert main(["optimize", "--task", path, "--pool", pool_dir, w, "--out", str(best)]) == 0
    assert best.stat().st_size > 0
    assert QueryPool.load(pool_dir).task_name == path
