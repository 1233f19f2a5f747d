"""The core's argument checks: one place that turns user input into checked arrays.

Every error names the argument (``"h_x: expected shape (4,), got (3,)"``) and is a
:class:`tubempc.errors.DimensionError` (a ``ValueError``).
"""

from __future__ import annotations

import numpy as np

from .errors import DimensionError

__all__ = ["check_array"]


def check_array(x, name: str, shape: tuple) -> np.ndarray:
    """``x`` as a finite float array of ``shape`` (``None`` entries are free)."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as e:
        raise DimensionError(f"{name}: not a numeric array") from e
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        parts = ["?" if s is None else str(s) for s in shape]
        want = "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
        raise DimensionError(f"{name}: expected shape {want}, got {a.shape}")
    if a.size == 0:
        raise DimensionError(f"{name}: empty array {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DimensionError(f"{name}: contains non-finite values")
    return a
