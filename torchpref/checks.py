"""Input checks shared by the public functions: each failure names the problem."""

from __future__ import annotations

import numbers

import torch
from torch import Tensor


def check_matrix(x: Tensor, name: str, cols: int | None = None) -> Tensor:
    """Check that ``x`` is a finite floating ``N x cols`` tensor and return it."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2:
        raise ValueError(f"{name} must be 2-D (N x d), got shape {tuple(x.shape)}")
    if cols is not None and x.shape[1] != cols:
        raise ValueError(f"{name} must have {cols} columns, got shape {tuple(x.shape)}")
    check_finite(x, name)
    return x


def check_finite(x: Tensor, name: str) -> Tensor:
    """Raise if ``x`` holds NaN or infinite values (counting them)."""
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        raise ValueError(f"{name} holds {int(bad.sum())} NaN or infinite values")
    return x


def check_positive(value: int | float, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{name} must be positive, got {value!r}")


def check_integer(value, name: str, low: int | None = 1) -> int:
    """``value`` as an ``int``: a Python or NumPy integer (not a bool, not a float such as
    ``2.5``) of at least ``low``.

    Raises:
        TypeError: not an integer. ValueError: below ``low``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if low is not None and value < low:
        word = "positive" if low == 1 else f"at least {low}"
        raise ValueError(f"{name} must be {word}, got {value!r}")
    return int(value)


def check_ids(ids, name: str = "ids") -> Tensor:
    """Query ids as a flat int64 tensor; floats (``1.7``, float tensors) and bools are refused
    rather than truncated.

    Raises:
        TypeError: ids that are not integers.
    """
    t = torch.as_tensor(ids)
    if t.dtype == torch.bool or t.is_floating_point() or t.is_complex():
        shown = t.reshape(-1)[:5].tolist()
        raise TypeError(f"{name} must be integer query ids (from ask), got {t.dtype} values {shown}")
    return t.to(torch.long).reshape(-1)


def as_float32(x, name: str) -> Tensor:
    """``x`` as a finite float32 tensor; values that float32 cannot hold are an error, not inf.

    Raises:
        ValueError: NaN or infinite values, or values beyond float32's range (about 3.4e38).
    """
    t = torch.as_tensor(x)
    if t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{name} must hold real numbers, got {t.dtype}")
    if t.is_floating_point():
        check_finite(t, name)
    out = t.to(torch.float32)
    bad = ~torch.isfinite(out)
    if bool(bad.any()):
        raise ValueError(
            f"{name} holds {int(bad.sum())} values beyond float32's range (about 3.4e38), e.g. "
            f"{t[bad].reshape(-1)[0].item():g}; scale it down (only its direction matters)"
        )
    return out


def check_batch(num_candidates: int, b: int) -> None:
    """``1 <= b <= K``, with an error naming both numbers."""
    if isinstance(b, bool) or not isinstance(b, int) or b < 1:
        raise ValueError(f"batch size b must be a positive integer, got {b!r}")
    if b > num_candidates:
        raise ValueError(f"batch size b={b} is larger than the pool ({num_candidates} queries)")


def check_answers(answers: Tensor, n: int, allow_ties: bool = False) -> Tensor:
    """Answers are ``+1`` (A preferred) or ``-1`` (B preferred); ``0`` only with ties."""
    if not isinstance(answers, Tensor):
        raise TypeError(f"answers must be a torch.Tensor, got {type(answers).__name__}")
    if answers.dtype == torch.bool:
        raise TypeError("answers must be +1 (A preferred) or -1 (B preferred), got booleans")
    if answers.dim() != 1 or answers.shape[0] != n:
        raise ValueError(f"answers must have shape ({n},), got {tuple(answers.shape)}")
    allowed = (-1, 0, 1) if allow_ties else (-1, 1)
    ok = torch.zeros_like(answers, dtype=torch.bool)
    for a in allowed:
        ok |= answers == a
    if not bool(ok.all()):
        raise ValueError(f"answers must be in {allowed}, got {answers[~ok][:5].tolist()}")
    return answers


def as_unit(w: Tensor, name: str = "w") -> Tensor:
    """``w`` scaled to unit length; an all-zero or non-finite ``w`` is an error."""
    check_finite(w, name)
    norm = w.norm(dim=-1, keepdim=True)
    if bool((norm == 0).any()):
        raise ValueError(f"{name} is all zeros; it has no direction")
    return w / norm
