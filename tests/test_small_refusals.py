"""Small mistakes and damaged inputs get one clear line, not silence or an internal error."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchpref import ActiveLearner, QueryPool, envs
from torchpref.cli import main
from torchpref.errors import PoolError, TorchprefTypeError, ValidationError
from torchpref.reproduce import ConfigError, load_config

CONFIG = """
title = "a small sweep"
queries = {queries}
batch_size = 10

[[tasks]]
name = "lds"

[[methods]]
method = "greedy"
"""


def one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    return err[0]


def test_quick_without_a_quick_section_is_refused(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(CONFIG.format(queries=20))
    assert load_config(path).queries == 20  # at full size it is fine
    with pytest.raises(ConfigError, match=r"has no \[quick\] section, so --quick would run it at full size"):
        load_config(path, quick=True)


def test_queries_not_a_multiple_of_the_batch_size_are_refused_when_read(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(CONFIG.format(queries=25))
    with pytest.raises(ConfigError, match="asks 25 queries in batches of 10; queries must be a multiple"):
        load_config(path)


def test_a_binary_config_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "sweep.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
    with pytest.raises(ConfigError, match="not a TOML text file"):
        load_config(path)
    assert main(["reproduce", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "not a TOML text file" in one_error_line(capsys)


def run_file(path, batches):
    path.write_text(json.dumps({"config": {"task": "lds", "method": "greedy"}, "batches": batches}))
    return path


@pytest.mark.parametrize(
    "batches, message",
    [
        ([], "the run has no batches to plot"),
        ([{"queries": 10, "alignment": float("nan")}], "batch 0's alignment is nan; only finite values"),
        (
            [{"queries": 10, "alignment": 0.5}, {"queries": 20, "alignment": float("inf")}],
            "batch 1's alignment is inf",
        ),
        ([{"queries": 10, "alignment": "0.9"}], "batch 0's alignment is '0.9', not a number"),
        ([{"queries": 10, "alignment": None}], "measured no alignment"),
    ],
)
def test_plot_refuses_what_it_cannot_draw(tmp_path, capsys, batches, message):
    path = run_file(tmp_path / "run.json", batches)
    assert main(["plot", str(path), "--out", str(tmp_path / "fig")]) == 2
    assert message in one_error_line(capsys)
    assert not list(tmp_path.glob("fig*"))


def test_features_whose_difference_overflows_float32_are_refused():
    a = np.full((4, 3), 3e38, dtype=np.float32)
    b = -a
    with pytest.raises(PoolError, match="query 0: the difference of its two sides overflows float32"):
        QueryPool.from_features(a, b)
    assert len(QueryPool.from_features(a / 10, b / 10)) == 4  # large but finite differences are fine


def test_tell_refuses_empty_and_string_input_by_name():
    pool = QueryPool.sample(envs.make("lds", dim=2), 40, seed=0)
    learner = ActiveLearner(pool, batch_size=2, num_samples=50)
    batch = learner.ask()
    with pytest.raises(ValidationError, match="ids is empty: pass the ids of the queries answered"):
        learner.tell([], [])
    with pytest.raises(TorchprefTypeError, match="ids must be integer query ids .*, got the string '1'"):
        learner.tell("1", [1])
    with pytest.raises(TorchprefTypeError, match="answers must be numbers .*, not the string '1'"):
        learner.tell(batch.ids, "1")
    with pytest.raises(TorchprefTypeError, match="ids must be integer query ids"):
        learner.tell([object()], [1])
    learner.tell(batch.ids, torch.tensor([1, -1]))
    assert learner.num_answered == 2
