"""Waiting in a test, bounded: :func:`wait_until` polls a condition and fails naming it."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["wait_until"]


def wait_until(cond: Callable[[], object], what: str = "the condition", timeout_s: float = 10.0,
               step_s: float = 0.01) -> bool:  # fmt: skip
    """True once ``cond()`` is; an AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(step_s)
    return True
