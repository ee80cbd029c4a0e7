"""Participant links work as printed: study serve listens on the port the links point at."""

import json
import socket
import subprocess
import sys
import time
import urllib.request

import pytest

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")

from torchpref.cli import main  # noqa: E402
from torchpref.cli.study import link_port  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, proc, seconds: float = 60.0) -> int:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            with urllib.request.urlopen(url, timeout=2) as reply:
                return reply.status
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing answered {url} within {seconds} s")


def test_link_port_reads_the_public_url():
    assert link_port("http://127.0.0.1:8123") == 8123
    assert link_port("http://localhost:9000/") == 9000
    assert link_port("https://study.invalid") == 8000  # a proxy in front: the usual local port


def test_the_printed_link_is_the_served_one(tmp_path, capsys):
    pool, study = str(tmp_path / "pool"), str(tmp_path / "study")
    assert main(["pool", "--task", "driver", "--pairs-from", "8", "--out", pool]) == 0
    port = _free_port()
    create = ["study", "create", study, "--task", "driver", "--pool", pool, "--queries", "4",
              "--batch-size", "2", "--samples", "50", "--no-clips", "--quiet",
              "--public-url", f"http://127.0.0.1:{port}"]  # fmt: skip
    assert main(create) == 0
    capsys.readouterr()
    assert main(["study", "add-participant", study]) == 0
    link = json.loads(capsys.readouterr().out)["url"]
    assert link.startswith(f"http://127.0.0.1:{port}/?token=")
    proc = subprocess.Popen([sys.executable, "-m", "torchpref.cli", "study", "serve", study],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert _get(link, proc) == 200  # no --port: the links' port
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert "note: participant links" not in err
