"""The test suite's time per file: wall and CPU seconds, one table, before and after if given two.

Record a run with ``TORCHPREF_TEST_TIMES``, then print it::

    TORCHPREF_TEST_TIMES=/tmp/times make test
    python benchmarks/suite_times.py /tmp/times              # one run, the slowest files first
    python benchmarks/suite_times.py /tmp/before /tmp/after  # two runs side by side
    python benchmarks/suite_times.py --tests 30 /tmp/times   # the 30 tests that cost most CPU

Each test process (each pytest-xdist worker) writes one JSON file to the folder
(``tests/conftest.py``). CPU seconds are the test process's and those of the subprocesses and
servers it waited for; they change less than wall seconds when other jobs share the machine
(on a shared virtual machine they still grow, by up to half at a load of 4 to 5: compare runs
made at the same load).
Each test also records the whole machine's busy CPU seconds meanwhile (``/proc/stat``): in a
run on one process (``-p no:xdist``) on an idle machine, it shows what the test's own figure
misses (a Ray head's daemons, a browser, the fork server's workers, servers it does not wait for).
A module's import is not counted (it happens at collection); its module- and session-scoped
fixtures are, in the first test that uses them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def load(folder: Path) -> dict[str, dict[str, float]]:
    """Per test file, ``tests``, ``wall_s`` and ``cpu_s`` summed over the workers' files."""
    files = sorted(folder.glob("*.json"))
    if not files:
        raise SystemExit(f"error: no times in {folder} (run the tests with TORCHPREF_TEST_TIMES={folder})")
    total: dict[str, dict[str, float]] = {}
    for path in files:
        for name, row in json.loads(path.read_text()).items():
            into = total.setdefault(name, {"tests": 0, "wall_s": 0.0, "cpu_s": 0.0})
            for key in into:
                into[key] += row[key]
    return total


def costliest_tests(folder: Path, count: int) -> list[tuple]:
    """The ``count`` tests that took most CPU: ``(node id, wall s, CPU s[, machine CPU s])``,
    the most first.

    A test's module- and session-scoped fixtures count in the first test that uses them.
    """
    tests = []
    for path in sorted(folder.glob("*.json")):
        for row in json.loads(path.read_text()).values():
            for node, (wall, cpu, *machine) in row.get("per_test", {}).items():
                tests.append((node, wall, cpu, *machine))
    return sorted(tests, key=lambda t: -t[2])[:count]


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[0] == "--tests" and argv[1].isdigit():
        print("| test | wall s | CPU s | machine CPU s |\n|---|---|---|---|")
        for node, wall, cpu, *machine in costliest_tests(Path(argv[2]), int(argv[1])):
            cells = [f"{wall:.1f}", f"{cpu:.1f}", f"{machine[0]:.1f}" if machine else "-"]
            print(f"| {node} | " + " | ".join(cells) + " |")
        return 0
    if len(argv) not in (1, 2):
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        print(
            "usage: python benchmarks/suite_times.py RUN_FOLDER [SECOND_RUN_FOLDER]\n"
            "       python benchmarks/suite_times.py --tests N RUN_FOLDER",
            file=sys.stderr,
        )
        return 2
    runs = [load(Path(a)) for a in argv]
    names = sorted(set().union(*runs), key=lambda n: -max(r.get(n, {}).get("cpu_s", 0) for r in runs))
    two = "| file | tests before | wall s before | CPU s before | tests after | wall s after | CPU s after |"
    head = "| file | tests | wall s | CPU s |" if len(runs) == 1 else two
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name in names:
        cells = []
        for run in runs:
            row = run.get(name)
            cells += (
                ["-", "-", "-"]
                if row is None
                else [str(int(row["tests"])), f"{row['wall_s']:.1f}", f"{row['cpu_s']:.1f}"]
            )
        print(f"| {name} | " + " | ".join(cells) + " |")
    cells = []
    for run in runs:
        cells += [str(int(sum(r["tests"] for r in run.values()))),
                  f"{sum(r['wall_s'] for r in run.values()):.1f}",
                  f"{sum(r['cpu_s'] for r in run.values()):.1f}"]  # fmt: skip
    print("| **all** | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
