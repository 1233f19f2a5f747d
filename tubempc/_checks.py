"""The core's argument checks: one place that turns user input into checked arrays.

Every error names the argument (``"h_x: expected shape (4,), got (3,)"``) and is a
:class:`tubempc.errors.DimensionError` (a ``ValueError``).
"""

from __future__ import annotations

import json
import math

import numpy as np

from .errors import DimensionError

__all__ = ["check_array", "loads_finite"]


def _non_finite(token: str):
    raise ValueError(f"non-finite number {token!r}")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # (a literal past float: 1e400)
        _non_finite(text)
    return value


def loads_finite(text: str | bytes):
    """``json.loads`` of a document whose numbers must all be finite: ``NaN``,
    ``Infinity`` and a literal past float (``1e400``) raise ``ValueError`` ("non-finite
    number ..."), as any malformed JSON does."""
    return json.loads(text, parse_constant=_non_finite, parse_float=_finite_float)


def _shape_text(shape: tuple) -> str:
    parts = ["..." if s is Ellipsis else "?" if s is None else str(s) for s in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_array(
    x,
    name: str,
    shape: tuple,
    *,
    finite: bool = True,
    nonempty: bool = False,
    copy: bool = False,
) -> np.ndarray:
    """``x`` as a float array of ``shape``.

    ``shape`` entries are sizes, ``None`` (any size), or a leading ``...`` (any number of
    leading axes, at least none: ``(..., 3)``). ``finite``: refuse NaN and inf;
    ``nonempty``: refuse a zero-size array; ``copy``: always return a fresh array.
    """
    try:
        a = np.array(x, dtype=float) if copy else np.asarray(x, dtype=float)
    except (TypeError, ValueError) as e:
        raise DimensionError(f"{name}: not a numeric array") from e
    if shape and shape[0] is Ellipsis:
        tail = shape[1:]
        ok = a.ndim >= len(tail) and all(
            s is None or s == d for s, d in zip(tail, a.shape[a.ndim - len(tail) :])
        )
    else:
        ok = a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))
    if not ok:
        raise DimensionError(f"{name}: expected shape {_shape_text(shape)}, got {a.shape}")
    if nonempty and a.size == 0:
        raise DimensionError(f"{name}: empty array {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise DimensionError(f"{name}: contains NaN or inf")
    return a
