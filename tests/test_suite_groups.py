"""The suite's scheduling (tests/conftest.py) names real files, and every file that shares a
costly process is in the group that starts it once per xdist worker."""

import re
from pathlib import Path

from .conftest import GROUPS, LONGEST_FIRST

TESTS = Path(__file__).resolve().parent
USES = {  # group -> what its files call or ask for
    "fresh": re.compile(r"\brun_fresh\("),
    "ray": re.compile(r"\bray_head\b"),
    "browser": re.compile(r"\bdef test_\w+\([^)]*\bbrowser\b"),
}


def test_every_scheduled_file_exists():
    missing = sorted(name for name in {*LONGEST_FIRST, *GROUPS} if not (TESTS / name).is_file())
    assert not missing, missing


def test_every_file_that_shares_a_costly_process_is_in_its_group():
    for group, use in USES.items():
        users = {p.name for p in TESTS.glob("test_*.py") if use.search(p.read_text(encoding="utf-8"))}
        members = {name for name, g in GROUPS.items() if g == group}
        assert users, group  # the pattern still finds its files
        assert users <= members, (group, sorted(users - members))
