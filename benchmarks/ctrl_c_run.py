"""Ctrl-C during `torchpref run`, many times: how each process ended, and whether the partial run was written.

Each of ``--times`` runs is interrupted once, at spread-out moments after its first batch
(sampling, scoring on the worker threads, selection); the expected end is exit status 130
with the batches done so far in ``--out``. Prints one JSON line per run and a summary line;
exits 1 if any run aborted (status 134 / signal 6) or wrote no partial run. The suite's
tests/test_cli_interrupt.py does the same at four moments.

    python benchmarks/ctrl_c_run.py            # 20 interrupts
    python benchmarks/ctrl_c_run.py --times 50
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--times", type=int, default=20)
    a = p.parse_args()
    from torchpref.resources import cpu_count

    ends: dict[str, int] = {}
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TORCHPREF_CACHE=str(Path(tmp) / "cache"), OMP_NUM_THREADS="1")
        threads = str(min(2, cpu_count()))
        command = [sys.executable, "-m", "torchpref.cli", "run", "--quiet", "--queries", "2000",
                   "--pool-size", "20000", "--holdout", "0", "--threads", threads]  # fmt: skip
        for i in range(a.times):
            out, save = Path(tmp) / f"run{i}.json", Path(tmp) / f"run{i}.pt"
            proc = subprocess.Popen(
                [*command, "--out", str(out), "--save", str(save)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
            )  # fmt: skip
            while not save.exists() and proc.poll() is None:
                time.sleep(0.02)
            delay = 0.03 * (i % 10)
            time.sleep(delay)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=120)
            written = out.exists() and json.loads(out.read_text()).get("interrupted") is True
            end = str(proc.returncode)
            ends[end] = ends.get(end, 0) + 1
            ok = proc.returncode == 130 and written and "terminate called" not in err
            bad += not ok
            print(json.dumps({"run": i, "delay_s": delay, "status": proc.returncode, "partial_run": written}))
    print(json.dumps({"interrupts": a.times, "statuses": ends, "failures": bad}), flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
