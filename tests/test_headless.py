"""Headless MuJoCo rendering without MUJOCO_GL: the backend's choice and the CLI's drawing commands.

tests/conftest.py sets MUJOCO_GL for the suite, so the commands run in processes of their own
(conftest.run_fresh: forks of one that has imported torch and nothing else) whose environment
has it removed, as a new user's shell would. The own_task walk-through, which renders
a clip the same way, runs in such a process in tests/test_docs_examples.py (own_task.md[0], where
MUJOCO_GL must end as egl or osmesa).
"""

import os
import sys
from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

from torchpref.envs.mujoco_util import headless_backend  # noqa: E402

from .conftest import run_cli, run_fresh  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "own_task.md"
MARKER = "# mytasks.py ends here"


def _bare_env(tmp_path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    return dict(env, TORCHPREF_CACHE=str(tmp_path / "cache"), OMP_NUM_THREADS="1")


# `python -m torchpref.cli ARGS` in a process of its own without MUJOCO_GL (a fork of one that has
# imported torch only: MuJoCo's backend is chosen there, as in a new interpreter)
CLI = "import runpy\nrunpy.run_module('torchpref.cli', run_name='__main__', alter_sys=True)\n"


def _run(args, tmp_path, timeout=300):
    out = run_fresh(CLI, *args, cwd=tmp_path, env=_bare_env(tmp_path), timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_headless_backend_prefers_egl_then_osmesa(monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    assert headless_backend(lambda name: f"lib{name}.so") == "egl"
    assert headless_backend(lambda name: "libOSMesa.so" if name == "OSMesa" else None) == "osmesa"
    assert headless_backend(lambda name: None) is None
    monkeypatch.setattr(sys, "platform", "darwin")
    assert headless_backend(lambda name: f"lib{name}.so") is None


@pytest.mark.slow
def test_render_and_optimize_commands_draw_a_gymnasium_task_without_mujoco_gl(tmp_path, monkeypatch):
    (tmp_path / "mytasks.py").write_text(DOC.read_text().split("```python\n")[1].split(MARKER)[0])
    task = ["--task", "mytasks:make_pendulum"]
    pool = str(tmp_path / "pool")
    monkeypatch.syspath_prepend(str(tmp_path))  # the pool is only simulated: built in this process
    run_cli("pool", *task, "--size", "4", "--out", pool)
    sys.modules.pop("mytasks", None)
    out = _run(["render", *task, "--pool", pool, "--query", "0", "--out", "q.gif", "--frames", "4"],
               tmp_path)  # fmt: skip
    assert "wrote q.gif (4 frames)" in out and (tmp_path / "q.gif").stat().st_size > 0
    optimize = ["optimize", *task, "--w=1,-0.3,-0.3,-0.5", "--pool", pool, "--out", "best.gif"]
    out = _run(optimize, tmp_path)
    assert "wrote best.gif" in out and (tmp_path / "best.gif").stat().st_size > 0
