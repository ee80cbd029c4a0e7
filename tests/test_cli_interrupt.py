"""Ctrl-C during ``torchpref run``: exit status 130, never an abort, the partial run written."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchpref.resources import cpu_count

INTERRUPTS = 4  # Ctrl-C 0, 0.09, 0.18 and 0.27 s after the first batch: the range the 20-point loop spanned


def _default_sigint() -> None:
    # a test runner started in the background ignores SIGINT, and its children would inherit that
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
def test_ctrl_c_during_run_exits_130_and_writes_the_partial_run(tmp_path):
    env = dict(os.environ, TORCHPREF_CACHE=str(tmp_path / "cache"), OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "torchpref.cli", "run", "--quiet", "--queries", "2000",
               "--pool-size", "20000", "--holdout", "0", "--threads", str(min(2, cpu_count()))]  # fmt: skip
    for i in range(INTERRUPTS):
        out, save = tmp_path / f"run{i}.json", tmp_path / f"run{i}.pt"
        proc = subprocess.Popen(
            [*command, "--out", str(out), "--save", str(save)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            preexec_fn=_default_sigint,
        )
        try:
            deadline = time.monotonic() + 120
            while not save.exists():  # the first batch is done: the loop is running
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "no batch within 120 s"
                time.sleep(0.02)
            time.sleep(0.03 * (3 * i % 10))  # land in sampling, scoring (worker threads) or selection
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=60)
        finally:
            proc.kill()
        # 134 / -6 would be the abort of worker threads still inside torch at exit
        assert proc.returncode == 130, (i, proc.returncode, stderr)
        assert "terminate called" not in stderr and "Aborted" not in stderr, stderr
        assert stderr.strip().splitlines()[-1] == "error: interrupted", stderr
        run = json.loads(out.read_text())
        assert run["interrupted"] is True
        assert run["batches"], "the partial run has the batches done before Ctrl-C"
        queries = run["batches"][-1]["queries"]
        assert f"interrupted after {queries} queries; the partial run is in {out}" in stderr


def test_without_out_the_partial_run_goes_to_a_named_file(tmp_path, monkeypatch, capsys):
    import torchpref.learner
    from torchpref.cli import main

    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    real_run = torchpref.learner.ActiveLearner.run

    def interrupted_run(self, user, num_queries):
        real_run(self, user, 20)  # two batches of 10, through the callbacks
        raise KeyboardInterrupt

    monkeypatch.setattr(torchpref.learner.ActiveLearner, "run", interrupted_run)
    small = ["--queries", "40", "--pool-size", "500", "--samples", "100", "--holdout", "0", "--quiet"]
    assert main(["run", *small]) == 130
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if x.startswith("interrupted after 20 queries"))
    path = line.split("the partial run is in ")[1]
    assert path.startswith(str(tmp_path / "cache" / "runs" / "torchpref-run-"))
    run = json.loads(Path(path).read_text())
    assert run["interrupted"] and [b["queries"] for b in run["batches"]] == [10, 20]
