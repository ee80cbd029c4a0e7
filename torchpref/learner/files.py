"""Learner files: one writer and one reader for every learner's file, self-checking by SHA-256.

A learner file is one safetensors file: the learner's tensors, and its JSON (configuration,
state, records, the caller's extra) as the metadata entry ``"torchpref"`` with a ``"format"``
string that says which learner wrote it; :func:`load_learner` dispatches on it.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..atomic import write_bytes
from ..errors import TorchprefWarning, UnsupportedError, ValidationError
from .records import BatchRecord


def write_learner_file(
    path: str | os.PathLike,
    tensors: dict[str, Tensor],
    meta: dict[str, Any],
    fmt: str,
    *,
    user: Any = None,
    records: Sequence[BatchRecord] = (),
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a learner's ``tensors`` and JSON ``meta`` to ``path`` atomically: one safetensors file.

    The user's state (a simulated user's ``state_dict``) goes in as ``user.*`` tensors and the
    ``"user"`` entry, ``records`` and ``extra`` into the JSON, which is the metadata entry
    ``"torchpref"`` with ``"format": fmt``. A crash mid-write leaves the previous file intact.

    Raises:
        UnsupportedError: a user without a ``state_dict``.
    """
    from safetensors.torch import save

    tensors, meta = dict(tensors), dict(meta)
    if user is not None:
        if not hasattr(user, "state_dict"):
            raise UnsupportedError(
                f"cannot save the user: {type(user).__name__} has no state_dict; save without user="
            )
        user_state = user.state_dict()
        tensors.update({f"user.{k}": v for k, v in user_state.items() if isinstance(v, Tensor)})
        meta["user"] = {k: v for k, v in user_state.items() if not isinstance(v, Tensor)}
    meta["records"] = [r.to_json() for r in records]
    meta["extra"] = extra or {}
    meta["format"] = fmt
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.contiguous() for k, v in tensors.items()}
    text = json.dumps(meta, allow_nan=True)
    digests = json.dumps(content_digests(tensors, json.loads(text)), sort_keys=True)
    data = save(tensors, metadata={"torchpref": text, DIGESTS_KEY: digests})
    write_bytes(path, data, fsync=True)


DIGESTS_KEY = "torchpref.sha256"  # the safetensors metadata entry of a learner file's content digests


def tensor_digest(name: str, t: Tensor) -> str:
    """SHA-256 of one tensor: ``name:dtype:shape;`` then its bytes (any dtype, CPU or not).

    >>> import torch
    >>> tensor_digest("x", torch.zeros(2))[:12] == tensor_digest("x", torch.zeros(2))[:12]
    True
    """
    import hashlib

    t = t.detach().cpu().contiguous()
    h = hashlib.sha256(f"{name}:{str(t.dtype).removeprefix('torch.')}:{list(t.shape)};".encode())
    if t.numel():
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()).cast("B"))
    return h.hexdigest()


def canonical_json(value: Any) -> bytes:
    """``value`` as canonical JSON bytes: sorted keys, no spaces (what a digest is taken of)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def content_digests(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """The digests that make a learner file or checkpoint self-checking.

    Every tensor by name (:func:`tensor_digest`), the JSON metadata (SHA-256 of its
    :func:`canonical_json`) and the whole (a digest over the sorted names, their digests and
    the metadata's), so that a new tensor or key a learner adds is covered without a change here.

    Args:
        tensors: the file's tensors by name (any dtype and shape).
        meta: its JSON-able metadata, as read back (JSON objects' keys are strings).

    Returns:
        ``{"tensors": {name: hex}, "meta": hex, "all": hex}``.
    """
    import hashlib

    per = {k: tensor_digest(k, tensors[k]) for k in sorted(tensors)}
    meta_digest = hashlib.sha256(canonical_json(meta)).hexdigest()
    whole = hashlib.sha256(canonical_json({"tensors": per, "meta": meta_digest})).hexdigest()
    return {"tensors": per, "meta": meta_digest, "all": whole}


def check_digests(digests: Any, tensors: dict[str, Tensor], meta: dict[str, Any], where: str) -> None:
    """Refuse ``tensors`` and ``meta`` unless they match the ``digests`` written with them.

    Raises:
        ValidationError: one line naming what differs (a tensor by name, a missing or extra
            tensor, the metadata, or the digests themselves).
    """
    if not isinstance(digests, dict) or not isinstance(digests.get("tensors"), dict):
        raise ValidationError(f"{where} is damaged: its content digests are unreadable")
    written = digests["tensors"]
    missing = sorted(set(written) - set(tensors))
    extra = sorted(set(tensors) - set(written))
    if missing or extra:
        what = f"tensor {missing[0]!r} is missing" if missing else f"tensor {extra[0]!r} is not its own"
        raise ValidationError(f"{where} is damaged: {what}")
    for name in sorted(tensors):
        if tensor_digest(name, tensors[name]) != written[name]:
            raise ValidationError(f"{where} is damaged: tensor {name!r} does not match its SHA-256")
    mine = content_digests(tensors, meta)
    if mine["meta"] != digests.get("meta"):
        raise ValidationError(f"{where} is damaged: its JSON metadata does not match its SHA-256")
    if mine["all"] != digests.get("all"):
        raise ValidationError(f"{where} is damaged: its content digests do not match each other")


def read_learner_file(
    path: str | os.PathLike, fmt: str, what: str
) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """The JSON and the tensors of a file :func:`write_learner_file` wrote with format ``fmt``.

    The file's content digests are checked first (:func:`check_digests`); a file written before
    torchpref wrote them loads with a :class:`~torchpref.errors.TorchprefWarning`.

    Raises:
        FileNotFoundError: no file there. ValidationError: a damaged file (naming the tensor or
            the metadata that does not match its SHA-256), or not such a file (``what`` names it).
    """
    from safetensors import safe_open

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no saved learner at {path}")
    try:
        with safe_open(path, framework="pt") as f:
            entries = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
    except Exception as err:  # safetensors raises its own error types for damaged files
        raise ValidationError(
            f"{path} is damaged or not a saved torchpref learner (unreadable safetensors: {err})"
        ) from err
    text, digests = entries.get("torchpref"), entries.get(DIGESTS_KEY)
    try:
        meta = json.loads(text) if text is not None else None
        digests = json.loads(digests) if digests is not None else None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValidationError(f"{path} is damaged: its JSON metadata is unreadable ({err})") from err
    if not isinstance(meta, dict):
        raise ValidationError(f"{path} is not a saved {what} (no torchpref metadata)")
    if digests is None:
        warnings.warn(
            f"{path} has no content digests (saved by an older torchpref), so damage cannot be "
            "detected; save it again to add them",
            TorchprefWarning,
            stacklevel=3,
        )
    else:
        check_digests(digests, tensors, meta, path)
    found = meta.get("format")
    if found != fmt:
        raise ValidationError(f"{path} is not a saved {what}: its format is {found!r}, not {fmt!r}")
    return meta, tensors


def saved_user(meta: dict[str, Any], tensors: dict[str, Tensor]):
    """The simulated user saved with a learner file, or None if none was."""
    if "user" not in meta:
        return None
    from ..users import SimulatedUser

    user_state = {k[len("user.") :]: v for k, v in tensors.items() if k.startswith("user.")}
    return SimulatedUser.from_state_dict({**user_state, **meta["user"]})


def file_format(path: str | os.PathLike) -> str:
    """The ``"format"`` string of a learner file (which learner wrote it), without loading it.

    Raises:
        FileNotFoundError: no file there. ValidationError: not a torchpref learner file.
    """
    from safetensors import safe_open

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no saved learner at {path}")
    try:
        with safe_open(path, framework="pt") as f:
            text = (f.metadata() or {}).get("torchpref")
        found = json.loads(text).get("format") if text is not None else None
    except Exception as err:  # safetensors raises its own error types for damaged files
        raise ValidationError(f"{path} is damaged or not a saved torchpref learner ({err})") from err
    if not isinstance(found, str):
        raise ValidationError(f"{path} is not a saved torchpref learner (no format)")
    return found
