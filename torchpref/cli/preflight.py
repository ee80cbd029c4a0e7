"""Checks a subcommand makes before any work, so that a run fails in a second, not after it.

Each check raises :class:`~torchpref.cli.common.UsageError` with one line naming the flag.
The memory estimates are rough upper bounds of what the big tensors take; they refuse sizes
that cannot work on this machine, not sizes that are merely slow. Nothing here imports torch
at module level (``check_device`` imports it when called).
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
import time
from pathlib import Path

from torchpref.resources import available_memory_bytes, cpu_count, estimate_pool_bytes, human_bytes

from .common import UsageError

FLOAT = 4  # bytes of a float32
FLOAT32_MAX = 3.4028234663852886e38
SEED_LIMIT = 2**63  # seeds go through 64-bit generators (and an offset), so stay below this
DEFAULT_CHAINS = 100  # AdaptiveMetropolis' num_chains
DEFAULT_THIN = 30  # AdaptiveMetropolis' thin: acceptance flags kept per sample and chain


# ---- sizes ------------------------------------------------------------------------------------
def pool_bytes(input_dim: int, feature_dim: int, size: int | None, pairs_from: int | None = None) -> int:
    """Peak bytes of a pool of ``size`` pairs (or all pairs of ``pairs_from`` trajectories)."""
    return estimate_pool_bytes(input_dim, feature_dim, size, pairs_from)


def samples_bytes(num_samples: int, feature_dim: int, workers: int = 1) -> int:
    """Bytes the sampler and the scoring need for ``M`` samples of ``d`` weights.

    The sampler keeps ``[ceil(M / C), C, d]`` states (stacked, reshaped and normalised: four
    copies) and ``thin`` acceptance flags per sample; the objective holds ``[M, d]`` samples and
    each scoring worker keeps three ``[rows, M]`` buffers (``rows = max(16, 262144 / M)``).
    """
    M, d = num_samples, feature_dim
    C = min(max(M // 10, 2), DEFAULT_CHAINS)
    states = math.ceil(M / C) * C
    sampler = 4 * states * d * FLOAT + DEFAULT_THIN * states * (1 + FLOAT)
    rows = max(16, 262_144 // max(M, 1))
    scoring = 2 * M * d * FLOAT + 3 * max(workers, 1) * rows * M * FLOAT
    return sampler + scoring


def check_memory(
    needs: dict[str, tuple[str, int]],
    what: str = "this run",
    *,
    floor: bool = False,
    blame: str | None = None,
) -> None:
    """Refuse when a part, or all parts together, need more memory than is available.

    Args:
        needs: ``flag -> (its value as typed, bytes it needs)``, e.g.
            ``{"--pool-size": ("1000000", 44_000_000)}``.
        what: the name of the whole, for the message about the total.
        floor: the estimates are lower bounds (made before the task is known): say "at least".
        blame: the flag to name when only the total does not fit (default: the largest part's).

    Raises:
        UsageError: naming the flag whose part alone does not fit, else the largest part.
    """
    available = available_memory_bytes()
    if available is None or not needs:
        return
    have = f"this machine has {human_bytes(available)} available"
    about = "at least" if floor else "about"
    if blame is None:
        for flag, (value, need) in needs.items():
            if need > available:
                raise UsageError(
                    f"{flag} {value} needs {about} {human_bytes(need)} of memory; {have}; lower {flag}"
                )
    total = sum(need for _, need in needs.values())
    if total > available:
        if blame is None:
            blame = max(needs.items(), key=lambda item: item[1][1])[0]
        parts = ", ".join(f"{f} {v}: {human_bytes(n)}" for f, (v, n) in needs.items())
        raise UsageError(
            f"{what} needs {about} {human_bytes(total)} of memory ({parts}); {have}; lower {blame}"
        )


def check_memory_by_dims(
    needs_at,
    dims: tuple[int, int],
    default_dims: tuple[int, int],
    task_dim: int | None,
    what: str,
    *,
    floor: bool = False,
) -> None:
    """``check_memory`` of ``needs_at(z, d)``, naming ``--task-dim`` where it matters.

    The error names ``--task-dim`` when the parts would fit at the default dimensions but not
    at ``dims``.

    Args:
        needs_at: ``(input_dim, feature_dim) -> needs`` as ``check_memory`` takes them.
        dims: ``(z, d)`` of the task asked for.
        default_dims: ``(z, d)`` at the default ``--task-dim``.
        task_dim: the ``--task-dim`` given (None: not given, never blamed).
        what: the name of the whole.
        floor: the estimates are lower bounds.
    """
    needs = needs_at(*dims)
    if task_dim is not None and dims[1] > default_dims[1]:
        try:
            check_memory(needs_at(*default_dims), what, floor=floor)
        except UsageError:
            pass
        else:
            check_memory(needs, f"--task-dim {task_dim}", floor=floor, blame="--task-dim")
    check_memory(needs, what, floor=floor)


# ---- values -----------------------------------------------------------------------------------
def check_int(value: int | None, flag: str, *, low: int = 1, high: int | None = None, why: str = "") -> None:
    """``low <= value < high`` (None passes), with a message naming ``flag``."""
    if value is None:
        return
    if value < low:
        word = "positive" if low == 1 else f"{low} or more" if low else "0 or positive"
        raise UsageError(f"{flag} must be {word}, got {value}")
    if high is not None and value >= high:
        raise UsageError(f"{flag} {value} is too large (it must be below {high}{why})")


def check_threads(threads: int, flag: str = "--threads") -> None:
    """Between 1 and the number of CPUs."""
    check_int(threads, flag)
    cpus = cpu_count()
    if threads > cpus:
        raise UsageError(f"{flag} {threads} is more than the {cpus} CPUs of this machine; use at most {cpus}")


def check_float32(values: list[float] | None, flag: str) -> None:
    """Every value finite and within float32 range (weights are float32 tensors)."""
    if values is None:
        return
    for v in values:
        if not math.isfinite(v):
            raise UsageError(f"{flag} holds {v}, which is not a finite number")
        if abs(v) > FLOAT32_MAX:
            raise UsageError(
                f"{flag} holds {v:g}, which overflows float32 (largest about 3.4e38); "
                "scale the weights down (only their direction matters)"
            )


def check_positive_float(value: float, flag: str) -> None:
    """A finite number above 0."""
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{flag} must be a positive finite number, got {value}")


def check_device(text: str, flag: str = "--device"):
    """The ``torch.device`` for ``text``, if torch knows it and this machine has it.

    Raises:
        UsageError: an unknown device string, or a device this machine lacks.
    """
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError, TypeError):
        raise UsageError(
            f"{flag} {text!r} is not a device torch knows; use cpu, cuda, cuda:N or mps"
        ) from None
    if device.type == "cpu":
        return device
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"{flag} {text} asked for, but CUDA is not available here; use {flag} cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise UsageError(
                f"{flag} {text}: this machine has {count} CUDA device{'s' if count != 1 else ''} "
                f"(cuda:0 to cuda:{count - 1})"
            )
        return device
    if device.type == "mps":
        if not torch.backends.mps.is_available():
            raise UsageError(f"{flag} {text} asked for, but MPS is not available here; use {flag} cpu")
        return device
    raise UsageError(f"{flag} {text} is not supported by torchpref; use cpu, cuda, cuda:N or mps")


# ---- files ------------------------------------------------------------------------------------
def check_writable(path: str, flag: str, *, directory: bool = False) -> None:
    """Check that a run can save to ``path`` before it starts.

    Creates ``path``'s folder (or ``path`` itself with ``directory``) and a temporary file in
    it, so that a run does not find out at its end that it cannot save.

    Raises:
        UsageError: naming ``flag`` and why the place cannot be written.
    """
    target = Path(path)
    folder = target if directory else target.parent
    if not directory and target.is_dir():
        raise UsageError(f"{flag} {path} is a folder; give a file name, e.g. {flag} {target / 'run.json'}")
    for parent in [folder, *folder.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{flag} {path} cannot be written: {parent} is a file, not a folder")
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".torchpref-write-test-"):
            pass
        if not directory and target.exists():
            with open(target, "a"):
                pass
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise UsageError(f"{flag} {path} cannot be written ({reason}); choose another path") from None


def fallback_path(stamp: float | None = None) -> list[Path]:
    """Places to save a run whose ``--out`` failed, best first.

    The torchpref cache, the current directory, the temporary directory; each file is named
    ``torchpref-run-<time>-<pid>.json``.
    """
    name = f"torchpref-run-{time.strftime('%Y%m%d-%H%M%S', time.localtime(stamp))}-{os.getpid()}.json"
    cache = os.environ.get("TORCHPREF_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "torchpref"
    )
    return [Path(cache) / "runs" / name, Path.cwd() / name, Path(tempfile.gettempdir()) / name]


# ---- time -------------------------------------------------------------------------------------
CALIBRATION_PAIRS = 50_000  # the small LDS pool whose build times the writing and hashing


@functools.cache
def store_seconds_per_byte() -> float:
    """Seconds a pool build spends per byte besides simulating: assembling, writing, hashing.

    Timed here, once per process, by building a small LDS pool in a temporary folder: LDS
    simulates so fast that nearly all of that time is assembling, writing and hashing (the
    rest, about a tenth, makes the estimate slightly high, never low).
    """
    from torchpref import envs
    from torchpref.pool import QueryPool

    task = envs.make("lds", dim=4)
    with tempfile.TemporaryDirectory(prefix="torchpref-estimate-") as folder:
        start = time.perf_counter()
        QueryPool.build(task, Path(folder) / "pool", CALIBRATION_PAIRS, 0, progress=False)
        seconds = time.perf_counter() - start
    stored = estimate_pool_bytes(task.input_dim, task.feature_dim, CALIBRATION_PAIRS, None)
    return seconds / stored


def build_seconds(task, size: int | None, *, pairs_from: int | None = None, seed: int = 0) -> float:
    """Seconds one process would take to build a pool: simulation, then writing and hashing.

    The simulation is extrapolated from a few timed trajectories
    (:func:`torchpref.pool.estimate_build_seconds`), the rest from the pool's bytes at the rate
    :func:`store_seconds_per_byte` measured.
    """
    from torchpref.pool import estimate_build_seconds

    simulate = estimate_build_seconds(task, size, pairs_from=pairs_from, seed=seed)
    stored = estimate_pool_bytes(task.input_dim, task.feature_dim, size, pairs_from)
    return simulate + stored * store_seconds_per_byte()
