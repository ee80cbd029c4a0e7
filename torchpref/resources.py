"""What this machine can give a run: memory, CPUs, and the memory a pool needs.

Torch-free, so that the command line can refuse an impossible size before torch loads.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def cpu_count() -> int:
    """CPUs this process may run on (its affinity mask, where the platform has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def available_memory_bytes() -> int:
    """Memory this process can still use: ``MemAvailable`` (or free pages), capped by a cgroup limit."""
    found = None
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                found = int(line.split()[1]) * 1024
                break
    if found is None:
        try:
            found = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            found = 1 << 62
    with contextlib.suppress(OSError, ValueError):
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            found = min(found, max(int(limit) - used, 0))
    return int(found)


def human_bytes(n: float) -> str:
    """``36 TB``, ``22 GB``: bytes in decimal units, two significant figures at most.

    >>> human_bytes(36e12), human_bytes(1500)
    ('36 TB', '1.5 kB')
    """
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if n >= 10 or unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError  # pragma: no cover


def estimate_pool_bytes(input_dim: int, feature_dim: int, size: int | None, pairs_from: int | None) -> int:
    """Peak bytes of memory a pool needs: while it is assembled from its chunks, and loaded.

    Loaded, a pool of ``K`` pairs holds float32 ``inputs [K, 2, z]``, ``features [K, 2, d]`` and
    ``psi [K, d]``. Assembling it also holds the chunks read from disk next to their
    concatenation (and the norm and mask of ``psi``). A ``pairs_from`` pool of ``N``
    trajectories holds the table ``[N, z + d]`` twice, ``pairs [K, 2]`` (int64) and, when it
    subsamples ``size`` of the ``M = N (N - 1) / 2`` pairs, the ``[2, M]`` pair indices and
    a permutation of ``M`` (int64).

    Args:
        input_dim: ``z``, the width of one trajectory's input.
        feature_dim: ``d``, the number of features.
        size: ``K`` independent pairs, or with ``pairs_from`` the subsample size (None: all).
        pairs_from: ``N`` trajectories whose pairs form the pool, or None.

    Returns:
        The estimate in bytes.

    >>> estimate_pool_bytes(4, 4, 1000, None)
    149000
    """
    z, d = int(input_dim), int(feature_dim)
    if pairs_from is None:
        k = int(size or 0)
        sides = k * 2 * (z + d) * 4
        return 2 * sides + k * (d * 4 + 5)  # chunks + their concatenation, psi, norm and mask
    n = int(pairs_from)
    m = n * (n - 1) // 2
    k = m if size is None else int(size)
    table = 2 * n * (z + d) * 4
    indices = 2 * m * 8 + (m * 8 if size is not None else 0)  # triu indices, the permutation
    expanded = k * 2 * (z + d) * 4 + k * (d * 4 + 5) + k * 2 * 8
    return table + indices + expanded
