"""What a pool is: its plan (spec, sizes, seed, chunks), its identity, and the checks before a build.

:func:`make_plan` checks the sizes and that the pool fits in memory before anything is simulated;
:func:`spec_identity` and :func:`describe_spec` are how a pool's task spec is compared and named
(a pool is refused for another spec).
"""

from __future__ import annotations

import contextlib
import functools
import json
import platform
from dataclasses import dataclass
from typing import Any

from ..checks import check_integer
from ..errors import PoolError, TorchprefError
from ..resources import available_memory_bytes, estimate_pool_bytes, human_bytes
from .format import FORMAT_VERSION
from .simulate import trajectory_bytes


def versions() -> dict[str, str]:
    """Versions of the packages that can change a pool's numbers (a new dict each call)."""
    return dict(_installed_versions())


@functools.lru_cache(maxsize=1)
def _installed_versions() -> dict[str, str]:
    # looked up once per process: each metadata.version() reads and parses a METADATA file again
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("torchpref", "torch", "numpy", "gymnasium", "mujoco", "pytorch-kinematics"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


@dataclass(frozen=True)
class PoolPlan:
    """What to build: the manifest minus the results; the rows of chunk ``i`` in O(1)."""

    spec: dict[str, Any]
    size: int | None
    seed: int
    chunk_size: int
    pairs_from: int | None
    trajectories: bool = False

    @property
    def total(self) -> int:
        """Rows over all chunks: pairs, or with ``pairs_from`` trajectories."""
        return self.pairs_from if self.pairs_from is not None else self.size

    @property
    def num_chunks(self) -> int:
        """Chunks in the plan (the last may be shorter)."""
        return -(-self.total // self.chunk_size)

    def chunk_rows(self, index: int) -> int:
        """Rows of chunk ``index``: ``chunk_size``, except a shorter last chunk."""
        if not 0 <= index < self.num_chunks:
            raise IndexError(f"chunk {index} is outside the plan's {self.num_chunks} chunks")
        return min(self.chunk_size, self.total - index * self.chunk_size)

    @property
    def sides(self) -> int:
        """Trajectories per row: 1 for a ``pairs_from`` plan, 2 for independent pairs."""
        return 1 if self.pairs_from is not None else 2

    @property
    def kind(self) -> str:
        """``"pairs_from"`` or ``"independent"``."""
        return "pairs_from" if self.pairs_from is not None else "independent"

    def manifest(self) -> dict[str, Any]:
        """The plan's part of the pool manifest (before any results)."""
        return {
            "format": FORMAT_VERSION,
            "task": self.spec["task"],
            "options": self.spec["options"],
            "spec": self.spec,
            "kind": self.kind,
            "size": self.size,
            "pairs_from": self.pairs_from,
            "seed": self.seed,
            "chunk_size": self.chunk_size,
            "chunks": self.num_chunks,
            "input_dim": len(self.spec["low"]) if "low" in self.spec else None,
            "feature_dim": len(self.spec["feature_names"]) if "feature_names" in self.spec else None,
            "trajectories": self.trajectories,
            "versions": versions(),
        }


def check_size(name: str, value: int) -> int:
    """``value`` checked as a positive integer, else a :class:`PoolError` naming ``name``."""
    try:
        return check_integer(value, name)
    except TorchprefError as err:
        raise PoolError(str(err)) from None


def make_plan(task, size, seed, chunk_size, pairs_from, trajectories: bool = False) -> PoolPlan:
    """The plan of a pool of ``task``, its sizes checked and refused if it would not fit in memory."""
    check_size("chunk size", chunk_size)
    per_trajectory = trajectory_bytes(task) if trajectories else 0
    try:
        check_integer(seed, "pool seed", low=0)
    except TorchprefError as err:
        raise PoolError(str(err)) from None
    if pairs_from is None:
        if size is None:
            raise PoolError("a pool needs a size (number of pairs)")
        check_size("pool size", size)
    else:
        check_size("pairs_from", pairs_from)
        if pairs_from < 2:
            raise PoolError(f"pairs_from needs at least 2 trajectories, got {pairs_from}")
        most = pairs_from * (pairs_from - 1) // 2
        if size is not None:
            check_size("pool size", size)
            if size > most:
                raise PoolError(
                    f"pool size {size} exceeds the {most} pairs of {pairs_from} trajectories; "
                    "lower size or raise pairs_from"
                )
    check_memory(task.input_dim, task.feature_dim, size, pairs_from, per_trajectory)
    return PoolPlan(task.spec(), size, seed, chunk_size, pairs_from, bool(trajectories))


def check_memory(
    input_dim: int, feature_dim: int, size: int | None, pairs_from: int | None, per_trajectory: int = 0
) -> None:
    """Refuse a pool larger than the memory available (``per_trajectory``: stored trajectory bytes)."""
    stored = per_trajectory * (pairs_from if pairs_from is not None else 2 * size)
    need = estimate_pool_bytes(input_dim, feature_dim, size, pairs_from) + stored
    have = available_memory_bytes()
    if need <= have:
        return
    with_them = " with trajectories" if per_trajectory else ""
    if pairs_from is None:
        what, param = f"a pool of {size} pairs{with_them}", "size"
    else:
        m = pairs_from * (pairs_from - 1) // 2
        what = f"a pool of {size if size is not None else m} pairs of {pairs_from} trajectories{with_them}"
        # name size only when a smaller subsample alone would make it fit
        fits_subsampled = estimate_pool_bytes(input_dim, feature_dim, 1, pairs_from) + stored <= have
        param = "size" if size is not None and fits_subsampled else "pairs_from"
        if size is None and fits_subsampled:
            param = "pairs_from, or give a size to subsample its pairs"
    raise PoolError(
        f"{what} needs about {human_bytes(need)} of memory, more than the {human_bytes(have)} "
        f"available; lower {param}"
    )


def pool_identity(manifest: dict) -> tuple:
    """What makes two manifests the same pool: spec, size, pairs_from, seed and chunk size."""
    return (
        spec_identity(manifest["spec"]),
        manifest["size"],
        manifest.get("pairs_from"),
        manifest["seed"],
        manifest["chunk_size"],
    )


def spec_identity(spec: dict) -> str:
    """A task spec as canonical JSON: equal strings mean the same spec."""
    return json.dumps(spec, sort_keys=True)


def describe_spec(spec: dict) -> str:
    """A task spec in words for errors: task, options and features version (or the features' source)."""
    if spec.get("task") is None:
        return f"features from {spec.get('source', 'elsewhere')} (sha256 {str(spec.get('sha256'))[:12]})"
    opts = ", ".join(f"{k}={v}" for k, v in sorted(spec.get("options", {}).items()))
    return (
        f"task '{spec['task']}'"
        + (f" ({opts})" if opts else "")
        + f" features v{spec.get('features_version')}"
    )


def describe_pool(manifest: dict) -> str:
    """A pool in words, for errors: its spec, size and seed."""
    what = (
        f"{manifest['size']} pairs"
        if manifest.get("pairs_from") is None
        else f"pairs of {manifest['pairs_from']} trajectories"
    )
    return f"{describe_spec(manifest['spec'])}, {what}, seed {manifest['seed']}"
