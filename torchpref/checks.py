"""Input checks shared by the public functions: each failure names the problem."""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

from .errors import NotAnIntegerError, TorchprefTypeError, ValidationError


def check_matrix(x: Tensor, name: str, cols: int | None = None) -> Tensor:
    """Check that ``x`` is a finite floating ``[N, cols]`` tensor and return it."""
    if not isinstance(x, Tensor):
        raise TorchprefTypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2:
        raise ValidationError(f"{name} must be 2-D (N x d), got shape {tuple(x.shape)}")
    if cols is not None and x.shape[1] != cols:
        raise ValidationError(f"{name} must have {cols} columns, got shape {tuple(x.shape)}")
    check_finite(x, name)
    return x


def all_finite(x: Tensor) -> bool:
    """Whether ``x`` holds no NaN or infinity: min and max in one pass (NaN propagates).

    Much faster than ``torch.isfinite(x).all()`` on CPU (``docs/results.md``), which matters
    for pools and candidate sets of hundreds of thousands of rows.
    """
    if x.numel() == 0:
        return True
    low, high = torch.aminmax(x)
    return bool(torch.isfinite(low) & torch.isfinite(high))


def check_finite(x: Tensor, name: str) -> Tensor:
    """Raise if ``x`` holds NaN or infinite values (counting them)."""
    if not x.is_floating_point():
        raise TorchprefTypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    if all_finite(x):
        return x
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        raise ValidationError(f"{name} holds {int(bad.sum())} NaN or infinite values")
    return x


def check_number(value: int | float, name: str, *, allow_zero: bool = False) -> float:
    """``value`` as a ``float``, checked to be a finite real number (not a bool) above zero.

    With ``allow_zero``, zero is allowed too.

    Raises:
        ValidationError: anything else, naming ``name``.
    """
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (value >= 0 if allow_zero else value > 0):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValidationError(f"{name} must be a finite number {bound}, got {value!r}")
    return float(value)


def check_positive(value: int | float, name: str) -> None:
    """Raise unless ``value`` is a finite number (not a bool) greater than zero."""
    try:
        check_number(value, name)
    except ValidationError:
        raise ValidationError(f"{name} must be positive, got {value!r}") from None


def check_integer(value, name: str, low: int | None = 1, high: int | None = None) -> int:
    """``value`` as an ``int``, checked to lie in ``[low, high]``.

    ``value`` must be a Python or NumPy integer (not a bool, not a float such as ``2.5``);
    ``None`` for ``low`` or ``high`` is no bound on that side.

    The one integer check: the message says what was wanted, e.g. ``k must be an integer in
    [1, 5], got 7`` or ``seed must be a non-negative integer, got float 1.5``.

    Raises:
        NotAnIntegerError: not an integer (a ``TypeError`` and a ``ValueError``).
        ValidationError: outside ``[low, high]``.
    """
    if low is not None and high is not None:
        wanted = f"an integer in [{low}, {high}]"
    elif low == 1:
        wanted = "a positive integer"
    elif low == 0:
        wanted = "a non-negative integer"
    elif low is not None:
        wanted = f"an integer >= {low}"
    elif high is not None:
        wanted = f"an integer <= {high}"
    else:
        wanted = "an integer"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise NotAnIntegerError(f"{name} must be {wanted}, got {type(value).__name__} {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValidationError(f"{name} must be {wanted}, got {value!r}")
    return int(value)


def check_ids(ids, name: str = "ids") -> Tensor:
    """Query ids as a flat int64 tensor.

    Floats (``1.7``, float tensors) and bools are refused rather than truncated.

    Raises:
        TypeError: ids that are not integers.
    """
    if isinstance(ids, (str, bytes)):
        raise TorchprefTypeError(f"{name} must be integer query ids (from ask), got the string {ids!r}")
    try:
        t = torch.as_tensor(ids)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TorchprefTypeError(
            f"{name} must be integer query ids (from ask), got {type(ids).__name__} ({err})"
        ) from None
    if t.numel() == 0:
        raise ValidationError(f"{name} is empty: pass the ids of the queries answered (from ask)")
    if t.dtype == torch.bool or t.is_floating_point() or t.is_complex():
        shown = t.reshape(-1)[:5].tolist()
        raise TorchprefTypeError(f"{name} must be integer query ids (from ask), got {t.dtype} values {shown}")
    return t.to(torch.long).reshape(-1)


def check_answer_values(answers, name: str = "answers") -> Tensor:
    """Answers as a flat CPU tensor of numbers (their values are the noise model's to check).

    Raises:
        TypeError: a string, or anything that is not numbers.
    """
    if isinstance(answers, (str, bytes)):
        raise TorchprefTypeError(f"{name} must be numbers (+1, -1, 0 for a tie), not the string {answers!r}")
    try:
        return torch.as_tensor(answers).reshape(-1).cpu()
    except (TypeError, ValueError, RuntimeError) as err:
        raise TorchprefTypeError(
            f"{name} must be numbers (+1, -1, or 0 for a tie), got {type(answers).__name__} ({err})"
        ) from None


def as_float32(x, name: str) -> Tensor:
    """``x`` as a finite float32 tensor; values that float32 cannot hold are an error, not inf.

    Raises:
        ValueError: NaN or infinite values, or values beyond float32's range (about 3.4e38).
    """
    t = torch.as_tensor(x)
    if t.dtype == torch.bool or t.is_complex():
        raise TorchprefTypeError(f"{name} must hold real numbers, got {t.dtype}")
    if t.is_floating_point():
        check_finite(t, name)
    out = t.to(torch.float32)
    bad = ~torch.isfinite(out)
    if bool(bad.any()):
        raise ValidationError(
            f"{name} holds {int(bad.sum())} values beyond float32's range (about 3.4e38), e.g. "
            f"{t[bad].reshape(-1)[0].item():g}; scale it down (only its direction matters)"
        )
    return out


def check_batch(num_candidates: int, b: int) -> None:
    """``1 <= b <= K``, with an error naming both numbers."""
    check_integer(b, "batch size b")
    if b > num_candidates:
        raise ValidationError(f"batch size b={b} is larger than the pool ({num_candidates} queries)")


def check_answers(answers: Tensor, n: int, allow_ties: bool = False) -> Tensor:
    """Answers are ``+1`` (A preferred) or ``-1`` (B preferred); ``0`` only with ties."""
    if not isinstance(answers, Tensor):
        raise TorchprefTypeError(f"answers must be a torch.Tensor, got {type(answers).__name__}")
    if answers.dtype == torch.bool:
        raise TorchprefTypeError("answers must be +1 (A preferred) or -1 (B preferred), got booleans")
    if answers.dim() != 1 or answers.shape[0] != n:
        raise ValidationError(f"answers must have shape ({n},), got {tuple(answers.shape)}")
    allowed = (-1, 0, 1) if allow_ties else (-1, 1)
    ok = torch.zeros_like(answers, dtype=torch.bool)
    for a in allowed:
        ok |= answers == a
    if not bool(ok.all()):
        raise ValidationError(f"answers must be in {allowed}, got {answers[~ok][:5].tolist()}")
    return answers


def as_unit(w: Tensor, name: str = "w") -> Tensor:
    """``w`` scaled to unit length; an all-zero or non-finite ``w`` is an error."""
    check_finite(w, name)
    norm = w.norm(dim=-1, keepdim=True)
    if bool((norm == 0).any()):
        raise ValidationError(f"{name} is all zeros; it has no direction")
    return w / norm
