"""Shared test set-up: one torch thread, headless rendering, small fixtures."""

import contextlib
import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def unit_rows(M: int, d: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(M, d, generator=g, dtype=dtype)
    return w / w.norm(dim=1, keepdim=True)


def random_pool(K: int = 500, d: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``psi [K, d]`` and objective-like ``values [K]`` for selector tests."""
    g = torch.Generator().manual_seed(seed)
    psi = torch.rand(K, d, generator=g) * 2 - 1
    values = torch.rand(K, generator=g)
    return psi, values


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(0)


ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def script_module(relative_path: str, name: str):
    """A script of the repository (``benchmarks/...``, ``experiments/...``) imported as ``name``.

    It is registered in ``sys.modules`` while in use (dataclasses look their module up there).
    """
    spec = importlib.util.spec_from_file_location(name, ROOT / relative_path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(name, None)
