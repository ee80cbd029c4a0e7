"""Features computed elsewhere: files of them read, checked and made into task-less pools.

:func:`read_feature_file` reads a ``.npz`` or ``.csv`` file; :func:`feature_pool` checks the arrays
and builds the manifest that :meth:`torchpref.pool.QueryPool.from_features` uses;
:func:`save_feature_pairs` saves a pool of ``phi`` and ``pairs`` in the ``pairs_from`` format.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ..checks import all_finite
from ..errors import PoolError
from .assemble import identical_rows
from .format import (
    DEFAULT_CHUNK,
    FORMAT_VERSION,
    MANIFEST,
    PAIRS_FILE,
    content_hash,
    file_metadata,
    one_line,
    remove_chunks_beyond,
    write_chunk,
    write_json,
    write_tensors,
)
from .plan import versions
from .trajectories import Trajectories

if TYPE_CHECKING:
    from .query_pool import QueryPool


FEATURE_FILE_KEYS = ("phi_a", "phi_b", "psi", "phi", "pairs", "inputs", "ids")


def read_feature_file(path: str | os.PathLike) -> dict[str, Any]:
    """The arrays of a file of features computed elsewhere, for :meth:`QueryPool.from_features`.

    Two formats, told apart by the file's ending:

    - ``.npz`` (``numpy.savez``): ``phi_a`` and ``phi_b`` (``[K, d]`` each), or ``psi``
      (``[K, d]``) alone, or ``phi`` (``[N, d]``) with ``pairs`` (``[K, 2]`` integers);
      optional ``inputs`` and ``ids`` (``K`` strings or integers). Nothing pickled is read.
    - ``.csv``: a header row naming the columns ``a_0 .. a_{d-1}`` and ``b_0 .. b_{d-1}``
      (side A's and side B's features), and optionally ``id``; one row per query.

    Returns:
        The keyword arguments of ``from_features`` the file holds.

    Raises:
        PoolError: an unreadable file, a missing or unknown key, ragged rows or a value that is
            not a number (one line naming the key or column and the row).
    """
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return _read_feature_csv(path)
    if path.suffix.lower() != ".npz":
        raise PoolError(f"{path}: unknown feature file type '{path.suffix}'; give a .npz or a .csv file")
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise PoolError(f"{path}: not a readable .npz file ({one_line(err)})") from None
    with archive:
        keys = set(archive.files)
        unknown = sorted(keys - set(FEATURE_FILE_KEYS))
        if unknown:
            raise PoolError(f"{path}: unknown key '{unknown[0]}'; known keys: {', '.join(FEATURE_FILE_KEYS)}")
        for need, partner in (("phi_a", "phi_b"), ("phi_b", "phi_a"), ("phi", "pairs"), ("pairs", "phi")):
            if need in keys and partner not in keys:
                raise PoolError(f"{path}: lacks key '{partner}' (it has '{need}')")
        if not keys & {"phi_a", "psi", "phi"}:
            raise PoolError(f"{path}: lacks key 'phi_a' (give phi_a and phi_b, or psi, or phi with pairs)")
        out: dict[str, Any] = {}
        for key in sorted(keys):
            try:
                value = archive[key]
            except ValueError:
                raise PoolError(
                    f"{path}: key '{key}' is ragged or holds Python objects; store a numeric array"
                    + (" (ids: strings or integers)" if key == "ids" else "")
                ) from None
            if key == "ids":
                if value.ndim != 1 or value.dtype.kind not in "iuU":
                    raise PoolError(f"{path}: key 'ids' must be a 1-d array of strings or integers")
                value = value.tolist()
            out[key] = value
    return out


def _read_feature_csv(path: Path) -> dict[str, Any]:
    import csv

    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise PoolError(f"{path}: not a readable .csv file ({one_line(err)})") from None
    if not rows:
        raise PoolError(f"{path}: is empty; it needs a header row a_0,..,b_0,.. and one row per query")
    header = [h.strip() for h in rows[0]]
    a_cols = sorted((int(h[2:]), i) for i, h in enumerate(header) if re.fullmatch(r"a_\d+", h))
    b_cols = sorted((int(h[2:]), i) for i, h in enumerate(header) if re.fullmatch(r"b_\d+", h))
    unknown = [h for h in header if not re.fullmatch(r"[ab]_\d+", h) and h != "id"]
    if unknown:
        raise PoolError(f"{path}: unknown column '{unknown[0]}'; columns are a_0.., b_0.. and optionally id")
    if len(set(header)) != len(header):
        raise PoolError(f"{path}: the header names a column twice")
    d = max([j + 1 for j, _ in a_cols + b_cols], default=1)
    for side in ("a", "b"):
        for j in range(d):
            if f"{side}_{j}" not in header:
                raise PoolError(
                    f"{path}: lacks column '{side}_{j}' (the header needs a_0..a_{{d-1}} and b_0..b_{{d-1}})"
                )
    data = rows[1:]
    if not data:
        raise PoolError(f"{path}: has a header but no rows")
    id_col = header.index("id") if "id" in header else None
    a = np.empty((len(data), len(a_cols)), np.float64)
    b = np.empty_like(a)
    ids = []
    for r, row in enumerate(data):
        if len(row) != len(header):
            raise PoolError(f"{path}: row {r} (line {r + 2}) has {len(row)} values, the header {len(header)}")
        for target, cols in ((a, a_cols), (b, b_cols)):
            for j, c in cols:
                try:
                    target[r, j] = float(row[c])
                except ValueError:
                    raise PoolError(
                        f"{path}: column '{header[c]}' row {r} (line {r + 2}) is {row[c]!r}, not a number"
                    ) from None
        if id_col is not None:
            ids.append(row[id_col])
    out: dict[str, Any] = {"phi_a": a, "phi_b": b}
    if id_col is not None:
        out["ids"] = ids
    return out


def _as_float32(x, name: str) -> Tensor:
    """``x`` (a tensor, an array or nested lists of numbers) as a CPU float32 tensor."""
    if isinstance(x, Tensor):
        t = x.detach().cpu()
    else:
        try:
            arr = np.asarray(x)
        except ValueError:
            raise PoolError(f"{name} is ragged (its rows have different lengths)") from None
        if arr.dtype == object:
            raise PoolError(f"{name} is ragged (its rows have different lengths) or not numeric")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise PoolError(f"{name} must hold numbers, got dtype {arr.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.is_complex():
        raise PoolError(f"{name} must hold real numbers, got {t.dtype}")
    return t.to(torch.float32).contiguous()


def _check_rows_finite(x: Tensor, name: str) -> None:
    if not all_finite(x):
        row = int((~torch.isfinite(x.reshape(x.shape[0], -1)).all(1)).nonzero()[0, 0])
        raise PoolError(f"{name} row {row} holds NaN or infinity")


def _feature_matrix(x, name: str, rows: int | None = None) -> Tensor:
    """``x`` as a finite ``[rows, d]`` float32 matrix; errors name ``name`` and the row."""
    t = _as_float32(x, name)
    if t.dim() != 2 or t.shape[0] == 0 or t.shape[1] == 0:
        raise PoolError(f"{name} must be a non-empty 2-d array [rows, d], got shape {tuple(t.shape)}")
    if rows is not None and t.shape[0] != rows:
        raise PoolError(f"{name} has {t.shape[0]} rows, expected {rows}")
    _check_rows_finite(t, name)
    return t


def _same_shape(a: Tensor, a_name: str, b: Tensor, b_name: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise PoolError(
            f"{a_name} has {a.shape[0]} rows but {b_name} has {b.shape[0]}; give one row per query"
        )
    if a.shape[1] != b.shape[1]:
        raise PoolError(f"{a_name} has {a.shape[1]} features per row but {b_name} has {b.shape[1]}")


def _pair_matrix(pairs, n: int) -> Tensor:
    """``pairs`` as an int64 ``[K, 2]`` tensor of distinct row indices into ``n`` trajectories."""
    t = pairs.detach().cpu() if isinstance(pairs, Tensor) else None
    if t is None:
        try:
            arr = np.asarray(pairs)
        except ValueError:
            raise PoolError("pairs is ragged (its rows have different lengths)") from None
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise PoolError("pairs must be integers [K, 2]")
        t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.dim() != 2 or t.shape[1] != 2 or t.shape[0] == 0:
        raise PoolError(f"pairs must be [K, 2] with K >= 1, got shape {tuple(t.shape)}")
    if t.is_floating_point() and (not all_finite(t) or bool((t != t.round()).any())):
        row = int((~torch.isfinite(t) | (t != t.round())).any(1).nonzero()[0, 0])
        raise PoolError(f"pairs row {row} holds a value that is not an integer")
    t = t.to(torch.int64)
    bad = ((t < 0) | (t >= n)).any(1)
    if bool(bad.any()):
        row = int(bad.nonzero()[0, 0])
        raise PoolError(f"pairs row {row} is {t[row].tolist()}, outside the rows 0..{n - 1} of phi")
    same = t[:, 0] == t[:, 1]
    if bool(same.any()):
        row = int(same.nonzero()[0, 0])
        raise PoolError(f"pairs row {row} pairs trajectory {int(t[row, 0])} with itself")
    return t.contiguous()


def save_feature_pairs(pool: QueryPool, directory: Path) -> Path:
    """Save a task-less pool of ``phi`` and ``pairs`` in the ``pairs_from`` format."""
    m = dict(pool.manifest)
    table = pool.trajectories
    chunk = int(m.get("chunk_size") or DEFAULT_CHUNK)
    n = len(table)
    with contextlib.suppress(FileNotFoundError):
        (directory / MANIFEST).unlink()
    infos = []
    for i, s in enumerate(range(0, n, chunk)):
        part = {"features": table.features[s : s + chunk, None].cpu()}
        if table.inputs is not None:
            part["inputs"] = table.inputs[s : s + chunk, None].cpu()
        infos.append(write_chunk(directory, i, part, seed=m["seed"], kind="pairs_from", task=None))
    remove_chunks_beyond(directory, len(infos))
    metadata = file_metadata(m["seed"], None, "pairs", None)
    m.update(
        format=FORMAT_VERSION,
        kind="pairs_from",
        pairs_from=n,
        chunk_size=chunk,
        chunks=len(infos),
        chunk_info=infos,
        pairs_info=write_tensors(directory / PAIRS_FILE, {"pairs": pool.pairs.cpu()}, metadata),
        complete=True,
    )
    m.pop("saved_rows", None)
    write_json(directory / MANIFEST, m)
    return directory


def feature_pool(
    phi_a: Tensor | np.ndarray | None = None,
    phi_b: Tensor | np.ndarray | None = None,
    *,
    psi: Tensor | np.ndarray | None = None,
    phi: Tensor | np.ndarray | None = None,
    pairs: Tensor | np.ndarray | None = None,
    inputs: Tensor | np.ndarray | None = None,
    ids: list | None = None,
    meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checked tensors and manifest of a pool of features computed elsewhere (on the CPU).

    See :meth:`torchpref.pool.QueryPool.from_features`, which makes the pool from them.

    Returns:
        The keyword arguments of :class:`~torchpref.pool.QueryPool`: ``inputs``, ``features``,
        ``manifest`` and, given ``phi`` with ``pairs``, ``pairs`` and ``trajectories``.

    Raises:
        PoolError: a wrong combination, shape, length, index or a NaN (naming the row).
    """
    meta = dict(meta or {})
    given = {k for k, v in (("phi_a", phi_a), ("phi_b", phi_b), ("psi", psi), ("phi", phi)) if v is not None}
    if given == {"phi_a", "phi_b"}:
        a, b = _feature_matrix(phi_a, "phi_a"), _feature_matrix(phi_b, "phi_b")
        _same_shape(a, "phi_a", b, "phi_b")
        features, kind = torch.stack([a, b], 1), "independent"
    elif given == {"psi"}:
        p = _feature_matrix(psi, "psi")
        features, kind = torch.stack([p, torch.zeros_like(p)], 1), "independent"
    elif given == {"phi"}:
        if pairs is None:
            raise PoolError("phi needs pairs [K, 2] (row indices into phi)")
        table, kind = _feature_matrix(phi, "phi"), "pairs_from"
    else:
        raise PoolError(
            "give phi_a and phi_b, or psi alone, or phi with pairs; got "
            + (", ".join(sorted(given)) or "none")
        )
    if pairs is not None and kind != "pairs_from":
        raise PoolError("pairs index phi; give phi [N, d] with pairs [K, 2]")
    if kind == "pairs_from":
        index = _pair_matrix(pairs, len(table))
        k = len(index)
        traj_inputs = None if inputs is None else _feature_matrix(inputs, "inputs", rows=len(table))
    else:
        k = features.shape[0]
        if inputs is not None:
            inputs = _as_float32(inputs, "inputs")
            if inputs.dim() != 3 or tuple(inputs.shape[:2]) != (k, 2):
                raise PoolError(
                    f"inputs must be [{k}, 2, z] to match the features, got {tuple(inputs.shape)}"
                )
            _check_rows_finite(inputs, "inputs")
    if ids is not None:
        ids = list(ids)
        if len(ids) != k:
            raise PoolError(f"ids has {len(ids)} entries but there are {k} queries")
        bad = next(
            (i for i, v in enumerate(ids) if not isinstance(v, (str, int)) or isinstance(v, bool)), None
        )
        if bad is not None:
            raise PoolError(f"ids row {bad} is {ids[bad]!r}, not a string or an integer")
    if kind == "pairs_from":
        diff = table[index[:, 0]] - table[index[:, 1]]
    else:
        diff = features[:, 0] - features[:, 1]
    overflow = ~torch.isfinite(diff).all(-1)
    if bool(overflow.any()):
        row = int(overflow.nonzero()[0])
        raise PoolError(
            f"query {row}: the difference of its two sides overflows float32 (beyond about 3.4e38); "
            "rescale the features"
        )
    same = identical_rows(diff)
    if bool(same.all()):
        raise PoolError(f"all {k} queries have two sides with identical features; a pool needs a difference")
    dropped = same.nonzero()[:, 0].tolist()
    keep = ~same
    tensors: dict[str, Tensor]
    if kind == "pairs_from":
        index = index[keep]
        tensors = {"features": table, "pairs": index}
        if traj_inputs is not None:
            tensors["inputs"] = traj_inputs
    else:
        features = features[keep]
        inputs = None if inputs is None else inputs[keep].contiguous()
        tensors = {"features": features.contiguous()}
        if inputs is not None:
            tensors["inputs"] = inputs
    if ids is not None and dropped:
        ids = [v for v, s in zip(ids, same.tolist()) if not s]
    digest = hashlib.sha256(
        (content_hash(tensors) + json.dumps(ids, separators=(",", ":"))).encode()
    ).hexdigest()
    d = int(tensors["features"].shape[-1])
    names = meta.get("feature_names") or [f"phi_{i}" for i in range(d)]
    if not isinstance(names, list) or len(names) != d or not all(isinstance(n, str) for n in names):
        raise PoolError(f"meta['feature_names'] must be a list of {d} strings")
    source = str(meta.get("source") or "features given to QueryPool.from_features")
    z = tensors["inputs"].shape[-1] if "inputs" in tensors else None
    spec = {"task": None, "options": {}, "source": source, "sha256": digest, "feature_names": names}
    manifest = {
        "format": FORMAT_VERSION,
        "task": None,
        "options": {},
        "spec": spec,
        "source": source,
        "kind": kind,
        "size": k,
        "pairs_from": len(table) if kind == "pairs_from" else None,
        "seed": 0,
        "chunk_size": DEFAULT_CHUNK,
        "input_dim": None if z is None else int(z),
        "feature_dim": d,
        "dropped_identical": len(dropped),
        "dropped_rows": dropped,
        "ids": ids,
        "meta": meta,
        "versions": versions(),
    }
    try:
        json.dumps(manifest)
    except (TypeError, ValueError) as err:
        raise PoolError(f"meta must be JSON-able: {err}") from None
    if kind == "pairs_from":
        traj = Trajectories(table, tensors.get("inputs"))
        sides = torch.stack([table[index[:, 0]], table[index[:, 1]]], 1)
        pair_inputs = (
            None
            if traj.inputs is None
            else torch.stack([traj.inputs[index[:, 0]], traj.inputs[index[:, 1]]], 1)
        )
        return {
            "inputs": pair_inputs,
            "features": sides,
            "manifest": manifest,
            "pairs": index,
            "trajectories": traj,
        }
    return {"inputs": inputs, "features": features, "manifest": manifest}
