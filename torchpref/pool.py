"""Query pools: K pre-simulated query pairs of a task, as tensors, built reproducibly in chunks.

A pool depends only on the task, its options, the pool size and the pool seed: chunk ``c`` is
drawn from a generator seeded with ``(pool seed, c)``, so the pool is the same whichever
process (or how many) builds it. On disk a pool is a directory holding ``manifest.json`` and
one safetensors file of plain tensors per chunk; nothing is pickled.

Two kinds of pool:

- ``independent`` (the paper's): each pair's two sides are drawn independently, uniformly
  inside the task's bounds;
- ``pairs_from``: ``N`` trajectories are simulated once and the pool holds all their
  ``N (N - 1) / 2`` pairs (or a seeded subsample), which makes large pools of expensive
  simulators cheap; its pairs share sides, so they are not independent.

Pairs whose sides give (nearly) identical features are dropped: such a pair is uninformative
and is a maximiser of volume removal under Bradley-Terry.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .checks import check_finite

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
DEFAULT_CHUNK = 10_000
MIN_PSI_NORM = 1e-6


def chunk_seed(seed: int, index: int, stream: str = "pool") -> int:
    """A 63-bit seed for chunk ``index`` of the pool with seed ``seed``."""
    words = [int(seed), int(index), *stream.encode()]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


def versions() -> dict[str, str]:
    """Versions of the packages that can change a pool's numbers."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("torchpref", "torch", "numpy", "gymnasium", "mujoco", "pytorch-kinematics"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


def simulate_chunk(task, seed: int, index: int, rows: int, sides: int = 2) -> dict[str, Tensor]:
    """Inputs and features of one chunk: ``rows`` entries of ``sides`` trajectories each.

    Returns:
        ``{"inputs": rows x sides x z, "features": rows x sides x d}`` (float32, CPU).
    """
    g = torch.Generator().manual_seed(chunk_seed(seed, index))
    inputs = task.sample_inputs(rows * sides, generator=g, dtype=torch.float32)
    features = task.features(inputs).to(torch.float32)
    return {
        "inputs": inputs.reshape(rows, sides, -1).contiguous(),
        "features": features.reshape(rows, sides, -1).contiguous(),
    }


@dataclass(frozen=True)
class PoolPlan:
    """What to build: the manifest minus the results, and the rows of every chunk."""

    spec: dict[str, Any]
    size: int | None
    seed: int
    chunk_size: int
    pairs_from: int | None

    @property
    def rows(self) -> list[int]:
        total = self.pairs_from if self.pairs_from is not None else self.size
        full, rest = divmod(total, self.chunk_size)
        return [self.chunk_size] * full + ([rest] if rest else [])

    @property
    def sides(self) -> int:
        return 1 if self.pairs_from is not None else 2

    def manifest(self) -> dict[str, Any]:
        return {
            "format": FORMAT_VERSION,
            "task": self.spec["task"],
            "options": self.spec["options"],
            "spec": self.spec,
            "kind": "pairs_from" if self.pairs_from is not None else "independent",
            "size": self.size,
            "pairs_from": self.pairs_from,
            "seed": self.seed,
            "chunk_size": self.chunk_size,
            "chunks": len(self.rows),
            "versions": versions(),
        }


def default_chunk(task) -> int:
    """Pairs per chunk for ``task``: large for torch tasks, small for slow simulators."""
    return int(getattr(task, "pool_chunk", DEFAULT_CHUNK))


def _chunk_path(directory: Path, index: int) -> Path:
    return directory / f"chunk_{index:05d}.safetensors"


def _check_size(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


class QueryPool:
    """K query pairs of one task, as tensors on a device.

    Attributes:
        inputs: ``K x 2 x z`` each side's full input (initial state, then controls).
        features: ``K x 2 x d`` each side's features.
        psi: ``K x d`` feature differences ``phi(A) - phi(B)``.
        manifest: where the pool came from (task spec, seed, sizes, versions).
    """

    def __init__(self, inputs: Tensor, features: Tensor, manifest: dict[str, Any]):
        if inputs.dim() != 3 or inputs.shape[1] != 2:
            raise ValueError(f"pool inputs must be K x 2 x z, got {tuple(inputs.shape)}")
        if features.dim() != 3 or features.shape[:2] != inputs.shape[:2]:
            raise ValueError(
                f"pool features must be K x 2 x d matching inputs {tuple(inputs.shape)}, "
                f"got {tuple(features.shape)}"
            )
        check_finite(inputs, "pool inputs")
        check_finite(features, "pool features")
        self.inputs, self.features, self.manifest = inputs, features, manifest
        self.psi = features[:, 0] - features[:, 1]

    def __len__(self) -> int:
        return self.psi.shape[0]

    def __repr__(self) -> str:
        return f"QueryPool(task={self.task_name!r}, K={len(self)}, d={self.dim}, device={self.device})"

    @property
    def task_name(self) -> str:
        return self.manifest["task"]

    @property
    def spec(self) -> dict[str, Any]:
        return self.manifest["spec"]

    @property
    def dim(self) -> int:
        return self.psi.shape[1]

    @property
    def device(self) -> torch.device:
        return self.psi.device

    def to(self, device) -> QueryPool:
        """The pool on ``device``."""
        return QueryPool(self.inputs.to(device), self.features.to(device), self.manifest)

    def make_task(self):
        """A fresh task object for this pool's spec."""
        from torchpref import envs

        return envs.make(self.task_name, **self.manifest["options"])

    # ---- building ------------------------------------------------------------------------
    @classmethod
    def sample(
        cls,
        task,
        size: int,
        seed: int = 0,
        *,
        chunk_size: int | None = None,
        device="cpu",
        progress: bool = False,
    ) -> QueryPool:
        """Build a pool of ``size`` independent pairs in memory (one process).

        Args:
            task: a ``torchpref.envs.Task``.
            size: K, the number of pairs requested (near-identical pairs are dropped).
            seed: the pool seed.
            chunk_size: pairs per chunk (part of the pool's identity).
            device: where the returned tensors live.
            progress: show a progress bar.
        """
        plan = _plan(task, size, seed, chunk_size or default_chunk(task), None)
        chunks = _run_chunks(plan, task, range(len(plan.rows)), progress=progress)
        return _assemble(plan, [chunks[i] for i in range(len(plan.rows))], device)

    @classmethod
    def build(
        cls,
        task,
        directory: str | os.PathLike,
        size: int | None = None,
        seed: int = 0,
        *,
        pairs_from: int | None = None,
        chunk_size: int | None = None,
        workers: int = 1,
        backend: str = "process",
        progress: bool = True,
        device="cpu",
    ) -> QueryPool:
        """Build a pool into ``directory``, writing each chunk as it finishes.

        A build that was stopped resumes where it stopped (finished chunks are kept); the
        result is the same whatever ``workers`` or ``backend``.

        Args:
            task: a ``torchpref.envs.Task``.
            directory: the pool directory (created; must not hold another pool).
            size: K independent pairs, or with ``pairs_from`` an optional subsample size.
            seed: the pool seed.
            pairs_from: simulate this many trajectories and form all their pairs.
            chunk_size: pairs (or trajectories) per chunk.
            workers: parallel processes (``backend="process"``) or Ray tasks in flight.
            backend: ``"process"`` (local processes) or ``"ray"`` (a Ray cluster).
            progress: show a progress bar.
            device: where the returned pool lives.
        """
        plan = _plan(task, size, seed, chunk_size or default_chunk(task), pairs_from)
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        manifest_path = directory / MANIFEST
        manifest = plan.manifest()
        if manifest_path.exists():
            old = json.loads(manifest_path.read_text())
            if _identity(old) != _identity(manifest):
                raise ValueError(
                    f"{directory} holds another pool ({_describe(old)}); "
                    f"choose another directory to build {_describe(manifest)}"
                )
        else:
            manifest["complete"] = False
            _write_json(manifest_path, manifest)
        todo = [i for i in range(len(plan.rows)) if not _chunk_path(directory, i).exists()]
        started = time.perf_counter()
        _run_chunks(
            plan, task, todo, directory=directory, workers=workers, backend=backend, progress=progress
        )
        manifest = json.loads(manifest_path.read_text())
        manifest["complete"] = True
        manifest.setdefault("build_seconds", round(time.perf_counter() - started, 3))
        _write_json(manifest_path, manifest)
        return cls.load(directory, device=device)

    # ---- disk ----------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write the pool as ``manifest.json`` plus chunk files of plain tensors."""
        from safetensors.torch import save_file

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        manifest = dict(self.manifest, kind="independent", pairs_from=None, complete=True)
        chunk = int(manifest.get("chunk_size") or DEFAULT_CHUNK)
        starts = range(0, len(self), chunk)
        manifest["chunks"] = len(starts)
        manifest["saved_rows"] = [min(chunk, len(self) - s) for s in starts]
        for i, s in enumerate(starts):
            part = {
                "inputs": self.inputs[s : s + chunk].cpu(),
                "features": self.features[s : s + chunk].cpu(),
            }
            save_file({k: v.contiguous() for k, v in part.items()}, str(_chunk_path(directory, i)))
        _write_json(directory / MANIFEST, manifest)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, spec: dict | None = None, device="cpu") -> QueryPool:
        """Read a pool directory.

        Args:
            directory: written by ``save`` or ``build``.
            spec: if given, the task spec the pool must have been built for.
            device: where the tensors go.

        Raises:
            FileNotFoundError: no pool there. ValueError: incomplete, or built for another spec.
        """
        from safetensors.torch import load_file

        directory = Path(directory)
        path = directory / MANIFEST
        if not path.exists():
            raise FileNotFoundError(f"no pool in {directory} (missing {MANIFEST})")
        manifest = json.loads(path.read_text())
        if not manifest.get("complete", True):
            raise ValueError(f"the pool in {directory} is incomplete; run the same build again to resume it")
        if spec is not None and _spec_identity(manifest["spec"]) != _spec_identity(spec):
            raise ValueError(
                f"the pool in {directory} was built for {_describe_spec(manifest['spec'])}, "
                f"not for {_describe_spec(spec)}"
            )
        chunks = [load_file(str(_chunk_path(directory, i))) for i in range(manifest["chunks"])]
        plan = PoolPlan(
            manifest["spec"],
            manifest["size"],
            manifest["seed"],
            manifest["chunk_size"],
            manifest.get("pairs_from"),
        )
        if manifest.get("kind") == "independent" and "saved_rows" in manifest:
            inputs = torch.cat([c["inputs"] for c in chunks])
            features = torch.cat([c["features"] for c in chunks])
            return cls(inputs.to(device), features.to(device), manifest)
        return _assemble(plan, chunks, device, manifest)


# ---- helpers --------------------------------------------------------------------------------
def _plan(task, size, seed, chunk_size, pairs_from) -> PoolPlan:
    _check_size("chunk size", chunk_size)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"pool seed must be a non-negative integer, got {seed!r}")
    if pairs_from is None:
        if size is None:
            raise ValueError("a pool needs a size (number of pairs)")
        _check_size("pool size", size)
    else:
        _check_size("pairs-from", pairs_from)
        if pairs_from < 2:
            raise ValueError(f"pairs-from needs at least 2 trajectories, got {pairs_from}")
        most = pairs_from * (pairs_from - 1) // 2
        if size is not None:
            _check_size("pool size", size)
            if size > most:
                raise ValueError(
                    f"pool size {size} exceeds the {most} pairs of {pairs_from} trajectories; "
                    "lower --size or raise --pairs-from"
                )
    return PoolPlan(task.spec(), size, seed, chunk_size, pairs_from)


def _run_chunks(
    plan, task, todo: Iterable[int], *, directory=None, workers=1, backend="process", progress=False
):
    """Simulate the chunks in ``todo``; write them to ``directory`` if given, else return them."""
    from tqdm.auto import tqdm

    todo = list(todo)
    _check_size("workers", workers)
    results: dict[int, dict[str, Tensor]] = {}
    bar = tqdm(
        total=sum(plan.rows[i] for i in todo),
        unit="pair" if plan.sides == 2 else "traj",
        desc=f"pool {plan.spec['task']}",
        disable=not progress,
        leave=False,
    )

    def finish(index: int, chunk: dict[str, Tensor]) -> None:
        if directory is not None:
            _write_chunk(directory, index, chunk)
        else:
            results[index] = chunk
        bar.update(plan.rows[index])

    args = [(plan.spec["task"], plan.spec["options"], plan.seed, i, plan.rows[i], plan.sides) for i in todo]
    if backend == "ray":
        _run_ray(args, workers, finish)
    elif backend != "process":
        raise ValueError(f"unknown pool backend '{backend}'; known: process, ray")
    elif workers == 1 or len(args) <= 1:
        for a in args:
            finish(a[3], simulate_chunk(task, a[2], a[3], a[4], a[5]))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init
        ) as ex:
            futures = {ex.submit(_worker_chunk, *a): a[3] for a in args}
            for fut in as_completed(futures):
                finish(futures[fut], fut.result())
    bar.close()
    return results


_WORKER_TASKS: dict[str, Any] = {}


def _worker_init() -> None:
    torch.set_num_threads(1)


def _worker_chunk(
    name: str, options: dict, seed: int, index: int, rows: int, sides: int
) -> dict[str, Tensor]:
    key = json.dumps([name, options], sort_keys=True)
    if key not in _WORKER_TASKS:
        from torchpref import envs

        _WORKER_TASKS[key] = envs.make(name, **options)
    return simulate_chunk(_WORKER_TASKS[key], seed, index, rows, sides)


def _run_ray(args: list[tuple], workers: int, finish: Callable[[int, dict], None]) -> None:
    try:
        import ray
    except ImportError:
        raise ImportError(
            'the ray backend needs Ray; install it with: pip install "torchpref[ray]"'
        ) from None
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        ray.init(
            num_cpus=max(workers, 1),
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            log_to_driver=False,
        )
    remote = ray.remote(num_cpus=1)(_worker_chunk)
    pending = {}
    queue = list(args)
    while queue or pending:
        while queue and len(pending) < workers:
            a = queue.pop(0)
            pending[remote.remote(*a)] = a[3]
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            finish(pending.pop(ref), ray.get(ref))


def _write_chunk(directory: Path, index: int, chunk: dict[str, Tensor]) -> None:
    from safetensors.torch import save_file

    final = _chunk_path(directory, index)
    tmp = final.with_suffix(".tmp")
    save_file({k: v.contiguous() for k, v in chunk.items()}, str(tmp))
    os.replace(tmp, final)  # atomic: a killed build never leaves a half-written chunk


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


def _assemble(plan: PoolPlan, chunks: list[dict[str, Tensor]], device, manifest=None) -> QueryPool:
    manifest = dict(manifest or plan.manifest())
    inputs = torch.cat([c["inputs"] for c in chunks])
    features = torch.cat([c["features"] for c in chunks])
    if plan.pairs_from is not None:
        n = inputs.shape[0]
        i, j = torch.triu_indices(n, n, offset=1)
        if plan.size is not None:
            g = torch.Generator().manual_seed(chunk_seed(plan.seed, 0, "pairs"))
            keep = torch.randperm(i.numel(), generator=g)[: plan.size].sort().values
            i, j = i[keep], j[keep]
        inputs = torch.stack([inputs[i, 0], inputs[j, 0]], 1)
        features = torch.stack([features[i, 0], features[j, 0]], 1)
    psi_norm = (features[:, 0] - features[:, 1]).norm(dim=1)
    keep = psi_norm > MIN_PSI_NORM
    dropped = int((~keep).sum())
    if dropped:
        inputs, features = inputs[keep], features[keep]
    manifest["dropped_identical"] = dropped
    return QueryPool(inputs.to(device), features.to(device), manifest)


def _identity(manifest: dict) -> tuple:
    return (
        _spec_identity(manifest["spec"]),
        manifest["size"],
        manifest.get("pairs_from"),
        manifest["seed"],
        manifest["chunk_size"],
    )


def _spec_identity(spec: dict) -> str:
    return json.dumps(spec, sort_keys=True)


def _describe_spec(spec: dict) -> str:
    opts = ", ".join(f"{k}={v}" for k, v in sorted(spec.get("options", {}).items()))
    return (
        f"task '{spec['task']}'"
        + (f" ({opts})" if opts else "")
        + f" features v{spec.get('features_version')}"
    )


def _describe(manifest: dict) -> str:
    what = (
        f"{manifest['size']} pairs"
        if manifest.get("pairs_from") is None
        else f"pairs of {manifest['pairs_from']} trajectories"
    )
    return f"{_describe_spec(manifest['spec'])}, {what}, seed {manifest['seed']}"


# ---- the cache used by `torchpref run` ------------------------------------------------------
def cache_dir() -> Path:
    """Where ``torchpref run`` keeps pools: ``$TORCHPREF_CACHE`` or ``~/.cache/torchpref``."""
    root = os.environ.get("TORCHPREF_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "torchpref"
    )
    return Path(root) / "pools"


def cache_key(
    spec: dict, size: int | None, seed: int, chunk_size: int = DEFAULT_CHUNK, pairs_from: int | None = None
) -> str:
    """A readable, collision-safe folder name for a pool's identity."""
    blob = json.dumps([spec, size, seed, chunk_size, FORMAT_VERSION, pairs_from], sort_keys=True).encode()
    kind = f"-pairs{pairs_from}" if pairs_from is not None else ""
    return f"{spec['task']}-K{size}{kind}-seed{seed}-{hashlib.sha256(blob).hexdigest()[:12]}"


def cached_pool(
    task,
    size: int | None,
    seed: int,
    *,
    pairs_from: int | None = None,
    device="cpu",
    progress: bool = True,
    chunk_size: int | None = None,
    workers: int = 1,
) -> tuple[QueryPool, Path, bool]:
    """Load the pool for ``(task, size, seed, pairs_from)`` from the cache, building it if missing.

    Returns:
        ``(pool, directory, was_cached)``.
    """
    chunk_size = chunk_size or default_chunk(task)
    directory = cache_dir() / cache_key(task.spec(), size, seed, chunk_size, pairs_from)
    manifest = directory / MANIFEST
    if manifest.exists() and json.loads(manifest.read_text()).get("complete"):
        return QueryPool.load(directory, spec=task.spec(), device=device), directory, True
    pool = QueryPool.build(
        task,
        directory,
        size,
        seed,
        pairs_from=pairs_from,
        chunk_size=chunk_size,
        workers=workers,
        progress=progress,
        device=device,
    )
    return pool, directory, False
