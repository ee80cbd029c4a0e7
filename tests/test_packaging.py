"""The package installs as the README says: envs/ becomes torchpref.envs, in editable and wheel form."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from .conftest import run_fresh

ROOT = Path(__file__).resolve().parents[1]


def tree_packages() -> set[str]:
    """Every folder of the package as an importable name: envs/ is torchpref.envs."""
    names = set()
    for base, prefix in ((ROOT / "torchpref", "torchpref"), (ROOT / "envs", "torchpref.envs")):
        for folder in [base, *base.rglob("*")]:
            if folder.is_dir() and folder.name != "__pycache__" and any(folder.iterdir()):
                names.add(".".join([prefix, *folder.relative_to(base).parts]))
    return names


def test_pyproject_lists_every_folder_of_the_package():
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert set(listed) == tree_packages()  # a folder left out is missing from a wheel install


def test_editable_install_maps_envs():
    import torchpref.envs

    assert Path(torchpref.envs.__file__).resolve().parent == ROOT / "envs"


def test_import_is_light():
    code = (
        "import sys, torchpref, torchpref.envs, torchpref.objectives, torchpref.selectors; "
        "print([m for m in ('pyro', 'mujoco', 'gymnasium', 'tensorboard', 'Box2D') if m in sys.modules])"
    )
    out = run_fresh(code)  # a fork of a process that has imported torch and nothing else
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr


@pytest.mark.slow
def test_wheel_contains_envs_and_imports(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
    )
    shutil.rmtree(ROOT / "build", ignore_errors=True)  # setuptools' in-tree build folder
    wheel = next(tmp_path.glob("torchpref-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "torchpref/envs/__init__.py" in names and "torchpref/envs/lds.py" in names
    assert "torchpref/py.typed" in names  # PEP 561: the type hints ship
    assert not any(n.startswith("envs/") for n in names)
    folders = {n.rsplit("/", 1)[0].replace("/", ".") for n in names if n.startswith("torchpref/")}
    assert folders == tree_packages()
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
    )
    # a process of its own with only the installed wheel on its path (run_fresh: a fork of one
    # that has imported torch and nothing else, so PYTHONPATH goes on sys.path here, where a new
    # interpreter would put it)
    code = (
        "import os, sys; sys.path.insert(0, os.environ['PYTHONPATH']); "
        "import torchpref.envs as e; from torchpref.learner import ActiveLearner; "
        "print(e.__file__); print(e.make('lds', dim=2).feature_dim)"
    )
    out = run_fresh(code, cwd=tmp_path, env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    path, dim = out.stdout.split()
    assert path.startswith(str(target)) and dim == "2"
