"""What a new contributor waits for: `.ci/run` (so `make test`) on a fresh clone, timed.

For each commit (several are run in turn, ``--rounds`` times, so that an A/B shares its
hour), it clones the checkout into a new folder, runs ``CI=true bash .ci/run`` there (the
install, ruff, the whole suite on every core) and prints one JSON line and a table row:

- ``pytest_s``: pytest's own time, from its summary line; ``ci_run_s``: the whole `.ci/run`;
- ``busy``, ``idle`` and ``steal`` CPU seconds of the whole machine meanwhile (``/proc/stat``;
  busy includes ``--busy``'s competitors). Steal is time the host gave this virtual machine's
  CPUs to others: a run with much of it is slower for no reason in the code, so compare runs
  with little steal.

``--busy N`` runs N competing busy processes throughout (the CPU shared). Each run's per-file
times are kept under ``--out`` (``TORCHPREF_TEST_TIMES``): print them with
``python benchmarks/suite_times.py OUT/COMMIT-ROUND/times``. Needs git, bash and Linux.

    python benchmarks/suite_fresh_clone.py HEAD
    python benchmarks/suite_fresh_clone.py --rounds 2 c07619b HEAD
    python benchmarks/suite_fresh_clone.py --busy 1 HEAD
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import competitors  # noqa: E402

SUMMARY = re.compile(r"^=*\s*(\d+ (?:passed|failed|errors?)\b.*?) in ([\d.]+)s")


def machine_cpu() -> dict[str, float]:
    """The machine's busy, idle and steal CPU seconds since boot (all CPUs)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = fields[:8]
    tick = os.sysconf("SC_CLK_TCK")
    return {
        "busy": (user + nice + system + irq + softirq) / tick,
        "idle": (idle + iowait) / tick,
        "steal": steal / tick,
    }


def short_commit(repo: Path, rev: str) -> str | None:
    """``rev``'s abbreviated commit in ``repo``, or None where it names no commit."""
    command = ["git", "-C", str(repo), "rev-parse", "-q", "--verify", "--short", f"{rev}^{{commit}}"]
    out = subprocess.run(command, capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else None


def run_once(repo: Path, commit: str, folder: Path) -> dict:
    """Clone ``repo`` at ``commit`` into ``folder`` and time its `.ci/run` there."""
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    clone = folder / "clone"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
    subprocess.run(["git", "-C", str(clone), "checkout", "-q", commit], check=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "TORCHPREF"))}
    env.update(CI="true", TORCHPREF_TEST_TIMES=str(folder / "times"))
    before, start = machine_cpu(), time.perf_counter()
    with open(folder / "ci.log", "w") as log:
        done = subprocess.run(["bash", ".ci/run"], cwd=clone, env=env, stdout=log, stderr=subprocess.STDOUT)
    seconds, after = time.perf_counter() - start, machine_cpu()
    summary = next(
        (m for m in map(SUMMARY.match, reversed((folder / "ci.log").read_text().splitlines())) if m), None
    )
    shutil.rmtree(clone)  # its .venv is 2 GB; the log and the times stay
    return {
        "commit": commit,
        "rc": done.returncode,
        "pytest_s": float(summary.group(2)) if summary else None,
        "tests": summary.group(1) if summary else None,
        "ci_run_s": round(seconds, 1),
        **{k: round(after[k] - before[k], 1) for k in after},
        "log": str(folder / "ci.log"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("revs", nargs="+", help="commits to run, in turn (e.g. an old one and HEAD)")
    p.add_argument("--rounds", type=int, default=1, help="times to run each commit (interleaved)")
    p.add_argument("--busy", type=int, default=0, help="competing busy processes during the runs")
    here = Path(__file__).resolve().parents[1]
    p.add_argument("--repo", type=Path, default=here, help="the checkout to clone (default: this one)")
    p.add_argument("--out", type=Path, default=Path("/tmp/torchpref-suite-fresh"), help="logs and times")
    a = p.parse_args(argv)
    if not Path("/proc/stat").exists():
        p.error("this benchmark reads /proc/stat: Linux only")
    if a.rounds < 1 or a.busy < 0:
        p.error("--rounds must be at least 1 and --busy at least 0")
    commits = [short_commit(a.repo, rev) for rev in a.revs]
    for rev, commit in zip(a.revs, commits):
        if commit is None:
            p.error(f"{rev!r} is not a commit of {a.repo}")
    rows = []
    with competitors(a.busy):
        for r in range(1, a.rounds + 1):
            for rev, commit in zip(a.revs, commits):
                row = {"round": r, "rev": rev, "busy_processes": a.busy}
                row.update(run_once(a.repo, commit, a.out / f"{commit}-{r}"))
                print(json.dumps(row), flush=True)
                rows.append(row)
    columns = ["round", "commit", "exit", "pytest s", ".ci/run s", "busy CPU s", "idle CPU s", "steal CPU s"]
    print("\n| " + " | ".join([*columns, "tests"]) + " |\n" + "|---" * (len(columns) + 1) + "|")
    for x in rows:
        print(f"| {x['round']} | {x['commit']} | {x['rc']} | {x['pytest_s']} | {x['ci_run_s']} | {x['busy']} "
              f"| {x['idle']} | {x['steal']} | {x['tests']} |")  # fmt: skip
    return max(x["rc"] for x in rows)


if __name__ == "__main__":
    sys.exit(main())
