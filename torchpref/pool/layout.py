"""Verification: a pool directory's manifest checked, and every chunk checked against it.

:class:`Layout` reads ``manifest.json``, checks it field by field and knows what each file must
hold (rows, dtypes, shapes, metadata and content hash); :func:`read_manifest` and
:func:`verify_pool` are its public faces. Every failure is one :class:`~torchpref.errors.PoolError`
line naming the file and what differs.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..checks import all_finite
from ..errors import PoolError
from .format import (
    CHUNK_RE,
    DTYPES,
    FIX,
    FORMAT_VERSION,
    MANIFEST,
    PAIRS_FILE,
    TRAJECTORY_KEYS,
    Damage,
    SafeTensors,
    chunk_name,
    chunk_path,
    file_metadata,
    is_int,
    read_manifest_file,
    read_safetensors,
)
from .plan import PoolPlan

_HEX64 = re.compile(r"^[0-9a-f]{64}$")


@dataclass
class Layout:
    """A pool directory's manifest, checked, and what every file in it must hold."""

    directory: Path
    manifest: dict[str, Any]
    fmt: int
    kind: str  # "independent", "pairs_from" or "saved"
    plan: PoolPlan | None
    rows: list[int]  # per chunk
    hashes: list[str] | None  # per chunk, format 2
    input_dim: int | None  # None: no inputs; -1: unknown yet (format 1 without a spec)
    feature_dim: int  # -1: unknown yet
    trajectories: bool = False  # the chunks hold recorded trajectories
    trajectory_shape: dict[str, Any] | None = None  # None while a build is in progress

    @property
    def chunks(self) -> int:
        """Chunk files the manifest lists."""
        return len(self.rows)

    @property
    def sides(self) -> int:
        """Trajectories per chunk row: 1 for a ``pairs_from`` pool, else 2."""
        return 1 if self.kind == "pairs_from" else 2

    def damaged(self, what: str) -> PoolError:
        """The error for a damaged pool: ``what`` is wrong, and the way out."""
        return PoolError(f"pool {self.directory} is damaged: {what}; {FIX}")

    # -- the manifest ---------------------------------------------------------------------
    @classmethod
    def read(cls, directory: Path) -> Layout:
        """The layout of the complete pool in ``directory``, its manifest and file list checked."""
        manifest = read_manifest_file(directory)
        layout = cls._check(directory, manifest)
        if not manifest.get("complete", True):
            raise PoolError(f"the pool in {directory} is incomplete; run the same build again to resume it")
        layout.check_files()
        return layout

    @classmethod
    def for_plan(cls, directory: Path, manifest: dict[str, Any]) -> Layout:
        """The layout of a build in progress (its manifest may lack chunk_info)."""
        return cls._check(directory, manifest, partial=True)

    @classmethod
    def _check(cls, directory: Path, m: dict[str, Any], partial: bool = False) -> Layout:
        def bad(what: str) -> PoolError:
            return PoolError(f"pool {directory} is damaged: {MANIFEST} {what}; {FIX}")

        if "format" in m and not is_int(m["format"], 1):
            raise bad(f"has format {m['format']!r}, not a positive integer")
        fmt = m.get("format", 1)
        if fmt > FORMAT_VERSION:
            raise PoolError(
                f"the pool in {directory} has format {fmt}, newer than this torchpref reads "
                f"({FORMAT_VERSION}); upgrade torchpref"
            )
        need = ["spec", "seed", "chunk_size", "chunks", "size"]
        if fmt >= 2:
            need += ["kind", "feature_dim", "input_dim"] + ([] if partial else ["chunk_info"])
        missing = [k for k in need if k not in m]
        if missing:
            raise bad("lacks " + ", ".join(f"'{k}'" for k in missing))
        spec = m["spec"]
        if (
            not isinstance(spec, dict)
            or not (isinstance(spec.get("task"), str) or (spec.get("task") is None and "sha256" in spec))
            or not isinstance(spec.get("options", {}), dict)
        ):
            raise bad("has a malformed 'spec'")
        m.setdefault("task", spec["task"])
        m.setdefault("options", spec.get("options", {}))
        for key, low in (("seed", 0), ("chunk_size", 1), ("chunks", 0)):
            if not is_int(m[key], low):
                raise bad(f"has {key} {m[key]!r}, expected an integer of at least {low}")
        if m["size"] is not None and not is_int(m["size"], 1):
            raise bad(f"has size {m['size']!r}, expected a positive integer or null")
        pairs_from = m.get("pairs_from")
        if pairs_from is not None and not is_int(pairs_from, 2):
            raise bad(f"has pairs_from {pairs_from!r}, expected an integer of at least 2 or null")
        kind = m.get("kind", "pairs_from" if pairs_from is not None else "independent")
        if kind not in ("independent", "pairs_from") or (kind == "pairs_from") != (pairs_from is not None):
            raise bad(f"has kind {kind!r} with pairs_from {pairs_from!r}")
        if not isinstance(m.get("complete", True), bool):
            raise bad("has a 'complete' that is not true or false")
        plan = None
        if kind == "independent" and "saved_rows" in m:
            kind = "saved"
            rows = m["saved_rows"]
            if not isinstance(rows, list) or not all(is_int(r, 1) for r in rows):
                raise bad("has malformed saved_rows")
            if m["chunks"] != len(rows):
                raise bad(f"lists {m['chunks']} chunks but saved_rows has {len(rows)}")
        else:
            traj = m.get("trajectories") is True
            plan = PoolPlan(spec, m["size"], m["seed"], m["chunk_size"], pairs_from, traj)
            if plan.total is None:
                raise bad("has neither size nor pairs_from")
            if m["chunks"] != plan.num_chunks:
                what = f"pairs_from {pairs_from}" if pairs_from is not None else f"size {m['size']}"
                raise bad(
                    f"lists {m['chunks']} chunks, but its {what} and chunk size {m['chunk_size']} "
                    f"make {plan.num_chunks}"
                )
            rows = [plan.chunk_rows(i) for i in range(plan.num_chunks)]
        hashes = None
        info = m.get("chunk_info")
        if fmt >= 2 and info is not None:
            if not isinstance(info, list) or not all(
                isinstance(e, dict) and is_int(e.get("rows"), 1) and isinstance(e.get("sha256"), str)
                for e in info
            ):
                raise bad("has malformed chunk_info (expected [{rows, sha256}, ...])")
            if len(info) != m["chunks"]:
                raise bad(f"lists {m['chunks']} chunks but describes {len(info)} in chunk_info")
            for i, (e, r) in enumerate(zip(info, rows)):
                if e["rows"] != r:
                    raise bad(f"says {chunk_name(i)} has {e['rows']} rows, its sizes make {r}")
                if not _HEX64.match(e["sha256"]):
                    raise bad(f"has a malformed sha256 for {chunk_name(i)}")
            hashes = [e["sha256"] for e in info]
        if fmt >= 2:
            if not is_int(m["feature_dim"], 1) or not (m["input_dim"] is None or is_int(m["input_dim"], 1)):
                raise bad("has a malformed input_dim or feature_dim")
            input_dim, feature_dim = m["input_dim"], m["feature_dim"]
            if kind != "saved" and input_dim is None and spec["task"] is not None:
                raise bad("has input_dim null for a built pool")
            if kind == "pairs_from" and not partial:
                p, dropped = m.get("pairs_info"), m.get("dropped_identical")
                if not (isinstance(p, dict) and is_int(p.get("rows")) and _HEX64.match(str(p.get("sha256")))):
                    raise bad("lacks a well-formed 'pairs_info'")
                if not is_int(dropped):
                    raise bad("lacks a well-formed 'dropped_identical'")
                drawn = m["size"] if m["size"] is not None else pairs_from * (pairs_from - 1) // 2
                if p["rows"] + dropped != drawn:
                    raise bad(f"lists {p['rows']} pairs and {dropped} dropped, not the {drawn} drawn")
        else:
            input_dim = len(spec["low"]) if isinstance(spec.get("low"), list) else -1
            feature_dim = len(spec["feature_names"]) if isinstance(spec.get("feature_names"), list) else -1
        names = spec.get("feature_names")
        if feature_dim != -1 and isinstance(names, list) and len(names) != feature_dim:
            raise bad(f"has feature_dim {feature_dim} but its spec names {len(names)} features")
        trajectories, shape = m.get("trajectories", False), m.get("trajectory_shape")
        if not isinstance(trajectories, bool) or (trajectories and fmt < 2):
            raise bad(f"has trajectories {trajectories!r}, expected true or false (format 2)")
        if trajectories and (shape is not None or not partial):
            a = shape.get("action_dim", "?") if isinstance(shape, dict) else "?"
            if not (
                isinstance(shape, dict)
                and set(shape) == {"steps", "state_dim", "action_dim"}
                and is_int(shape["steps"], 1)
                and is_int(shape["state_dim"], 1)
                and (a is None or is_int(a, 1))
            ):
                raise bad("lacks a well-formed 'trajectory_shape' ({steps, state_dim, action_dim})")
        shape = shape if trajectories else None
        return cls(directory, m, fmt, kind, plan, rows, hashes, input_dim, feature_dim, trajectories, shape)

    def check_files(self) -> None:
        """The chunk files present are exactly ``chunk_00000`` to the last the manifest lists."""
        try:
            names = os.listdir(self.directory)
        except OSError as err:
            raise PoolError(f"pool {self.directory} cannot be listed ({err.strerror or err})") from None
        present = {int(mt.group(1)) for mt in map(CHUNK_RE.match, names) if mt}
        missing = [i for i in range(self.chunks) if i not in present]
        if missing:
            raise self.damaged(f"{chunk_name(missing[0])} is missing")
        extra = sorted(i for i in present if i >= self.chunks)
        if extra:
            raise self.damaged(
                f"it holds {chunk_name(extra[0])}, beyond the {self.chunks} chunks its {MANIFEST} lists"
            )

    # -- the chunks -----------------------------------------------------------------------
    def _parse_chunk(self, index: int) -> SafeTensors:
        """Chunk ``index`` read and checked but for its hash; raises ``Damage``."""
        st = read_safetensors(chunk_path(self.directory, index))
        if self.fmt >= 2:
            md = st.metadata
            seed, want_seed = md.get("seed"), str(self.manifest["seed"])
            if seed != want_seed:
                raise Damage(f"has seed {seed} in its metadata, the manifest says {want_seed}")
            if md.get("chunk") != str(index):
                raise Damage(f"has chunk number {md.get('chunk')} in its metadata, expected {index}")
        keys = {"features"} if self.input_dim is None else {"features", "inputs"}
        if self.trajectories != ("states_varying" in st.entries):
            raise Damage(
                "holds no trajectories (it was built without them)"
                if self.trajectories
                else "holds trajectories, but the manifest lists none"
            )
        if self.trajectories:
            keys |= set(TRAJECTORY_KEYS)
            shape = self.trajectory_shape
            if shape is None:  # a build in progress: the chunk decides whether it has actions
                keys |= {"actions"} & set(st.entries)
            elif shape["action_dim"] is not None:
                keys.add("actions")
        if set(st.entries) != keys:
            lacking, extra = sorted(keys - set(st.entries)), sorted(set(st.entries) - keys)
            raise Damage(
                f"lacks the '{lacking[0]}' tensor" if lacking else f"holds an unexpected '{extra[0]}' tensor"
            )
        for key in sorted(keys & {"features", "inputs"}):
            code, shape, _, _ = st.entries[key]
            if code != "F32":
                raise Damage(f"has {key} of dtype {DTYPES[code][0]}, expected float32")
            dim = self.feature_dim if key == "features" else self.input_dim
            if len(shape) == 3 and shape[0] != self.rows[index] and shape[1] == self.sides:
                raise Damage(f"holds {shape[0]} rows, the manifest says {self.rows[index]}")
            if dim == -1 and len(shape) == 3:  # format 1 without a spec: the first chunk decides
                dim = shape[2]
                if key == "features":
                    self.feature_dim = dim
                else:
                    self.input_dim = dim
            expected = (self.rows[index], self.sides, dim)
            if shape != expected:
                raise Damage(f"has {key} of shape {shape}, expected {expected}")
        if self.trajectories:
            self._check_trajectory_entries(st, index)
        if self.fmt >= 2:
            md = st.metadata
            want = file_metadata(self.manifest["seed"], index, self.kind, self.manifest["task"])
            want.update(rows=str(self.rows[index]), sha256=md.get("sha256", "?"))
            if md != want or not _HEX64.match(md["sha256"]):
                diff = sorted(k for k in set(md) | set(want) if md.get(k) != want.get(k)) or ["sha256"]
                shown = ", ".join(f"{k} {md.get(k)!r} (expected {want.get(k)!r})" for k in diff[:2])
                raise Damage(f"has unexpected metadata: {shown}")
        return st

    def _check_trajectory_entries(self, st: SafeTensors, index: int) -> None:
        """Dtypes and shapes of a chunk's trajectory tensors; raises ``Damage``."""
        e = {k: st.entries[k][:2] for k in (*TRAJECTORY_KEYS, "actions") if k in st.entries}
        varying, columns = e["states_varying"][1], e["states_columns"][1]
        if len(varying) != 4 or len(columns) != 1:
            raise Damage(f"has states_varying of shape {varying}, expected (rows, sides, steps, columns)")
        steps, v, s = varying[2], varying[3], columns[0]
        r, sides = self.rows[index], self.sides
        want = {
            "states_varying": ("F32", (r, sides, steps, v)),
            "states_constant": ("F32", (steps, s - v)),
            "states_columns": ("I64", (s,)),
            "lengths": ("I64", (r, sides)),
        }
        if "actions" in e:
            a = e["actions"][1][-1] if e["actions"][1] else 0
            want["actions"] = ("F32", (r, sides, steps, a))
        for key, (code, shape) in want.items():
            if e[key] != (code, shape):
                raise Damage(
                    f"has {key} of dtype {DTYPES[e[key][0]][0]} and shape {e[key][1]}, "
                    f"expected {DTYPES[code][0]} {shape}"
                )
        if self.trajectory_shape is not None:
            a_dim = want["actions"][1][3] if "actions" in want else None
            got = {"steps": steps, "state_dim": s, "action_dim": a_dim}
            if got != self.trajectory_shape:
                raise Damage(f"holds trajectories of shape {got}, the manifest says {self.trajectory_shape}")

    def verified(self, index: int, verify: bool = True) -> tuple[SafeTensors, dict[str, Tensor]]:
        """Chunk ``index`` checked (its hash too if ``verify``): the file and its tensors."""
        name = chunk_name(index)
        try:
            st = self._parse_chunk(index)
        except Damage as err:
            raise self.damaged(f"{name} {err}") from None
        if self.hashes is not None:
            if st.metadata["sha256"] != self.hashes[index]:
                raise self.damaged(f"{name} has another content hash in its metadata than in the manifest")
            if verify and st.digest() != self.hashes[index]:
                raise self.damaged(f"{name} does not match its sha256 in the manifest (its tensors changed)")
        out = {key: st.tensor(key) for key in st.entries}
        for key, t in out.items():
            if not all_finite(t):
                if t.dim() < 3:  # states_constant: one table for the chunk
                    raise self.damaged(f"{name} has NaN or infinite {key}")
                row = int((~torch.isfinite(t.reshape(self.rows[index], -1)).all(1)).nonzero()[0, 0])
                raise self.damaged(f"{name} row {row} has NaN or infinite {key}")
        if "states_columns" in out:
            cols, v = out["states_columns"], out["states_varying"].shape[-1]
            where = torch.where(cols >= 0, cols, v - 1 - cols).sort().values
            steps = out["states_varying"].shape[2]
            if not torch.equal(where, torch.arange(cols.numel())):
                raise self.damaged(f"{name} has states_columns that do not map each state column once")
            if bool(((out["lengths"] < 0) | (out["lengths"] > steps)).any()):
                raise self.damaged(f"{name} has lengths outside 0..{steps}")
        return st, out

    def read_chunk(self, index: int, verify: bool = True) -> dict[str, Tensor]:
        """Chunk ``index``'s tensors, checked: ``features [r, sides, d]`` (and ``inputs``)."""
        return self.verified(index, verify)[1]

    def check_kept_chunk(self, index: int) -> dict[str, Any]:
        """A chunk file found by a resumed build, checked against itself; raises ``Damage``.

        Returns:
            Its ``chunk_info`` entry ``{"rows", "sha256"}``.
        """
        st = self._parse_chunk(index)
        if st.digest() != st.metadata["sha256"]:
            raise Damage("does not match the sha256 in its own metadata (its tensors changed)")
        return {"rows": self.rows[index], "sha256": st.metadata["sha256"]}

    def read_pairs(self, verify: bool = True) -> Tensor:
        """``pairs [K, 2]`` (int64) of a format 2 ``pairs_from`` pool, checked."""
        info = self.manifest["pairs_info"]
        try:
            st = read_safetensors(self.directory / PAIRS_FILE)
        except Damage as err:
            raise self.damaged(f"{PAIRS_FILE} {err}") from None
        want = file_metadata(self.manifest["seed"], None, "pairs", self.manifest["task"])
        want.update(rows=str(info["rows"]), sha256=info["sha256"])
        if st.metadata != want:
            raise self.damaged(f"{PAIRS_FILE} has metadata that does not match the manifest")
        if set(st.entries) != {"pairs"} or st.entries["pairs"][:2] != ("I64", (info["rows"], 2)):
            raise self.damaged(f"{PAIRS_FILE} does not hold int64 pairs of shape ({info['rows']}, 2)")
        if verify and st.digest() != info["sha256"]:
            raise self.damaged(
                f"{PAIRS_FILE} does not match its sha256 in the manifest (its tensors changed)"
            )
        pairs = st.tensor("pairs")
        n = self.plan.total
        if pairs.numel() and (
            int(pairs.min()) < 0 or int(pairs.max()) >= n or bool((pairs[:, 0] == pairs[:, 1]).any())
        ):
            raise self.damaged(f"{PAIRS_FILE} holds indices outside 0..{n - 1} or pairs of one trajectory")
        return pairs


def read_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a complete pool, its structure checked (the chunks are not read).

    Raises:
        PoolNotFoundError: no pool there. PoolError: incomplete, or a damaged manifest (one line).
    """
    return Layout.read(Path(directory)).manifest


def verify_pool(directory: str | os.PathLike) -> dict[str, Any]:
    """Check a pool directory completely without assembling it (one chunk in memory at a time).

    Checks the manifest, that the chunk files present are the ones it lists, and every chunk's
    content hash, metadata (format, seed, chunk number), rows, dtype, shapes and finiteness,
    and a ``pairs_from`` pool's pair indices.

    Args:
        directory: a pool directory.

    Returns:
        ``{"pool", "format", "kind", "chunks", "rows", "bytes", "seconds", "hashed",
        "trajectories", "trajectory_bytes"}``: rows over all chunks (pairs, or trajectories of a
        ``pairs_from`` pool), bytes of the files read, whether content hashes were checked
        (format 1 pools have none), whether the pool stores raw trajectories and the bytes of
        their tensors.

    Raises:
        PoolNotFoundError: no pool there. PoolError: incomplete or damaged (one line).

    >>> import tempfile; from torchpref import envs; from torchpref.pool import QueryPool
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = QueryPool.build(envs.make("lds", dim=2), d, 30, chunk_size=10, progress=False)
    ...     verify_pool(d)["chunks"]
    3
    """
    started = time.perf_counter()
    layout = Layout.read(Path(directory))
    size = traj_bytes = 0
    for i in range(layout.chunks):
        st, _ = layout.verified(i)
        size += len(st.buf)
        traj_bytes += sum(e[3] - e[2] for k, e in st.entries.items() if k in (*TRAJECTORY_KEYS, "actions"))
        del st
    if layout.fmt >= 2 and layout.kind == "pairs_from":
        layout.read_pairs()
        size += (layout.directory / PAIRS_FILE).stat().st_size
    return {
        "pool": str(layout.directory),
        "format": layout.fmt,
        "kind": layout.kind,
        "chunks": layout.chunks,
        "rows": sum(layout.rows),
        "bytes": size,
        "seconds": round(time.perf_counter() - started, 4),
        "hashed": layout.fmt >= 2,
        "trajectories": layout.trajectories,
        "trajectory_bytes": traj_bytes,
    }
