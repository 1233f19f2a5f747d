"""A test that cannot run here says why: a skip with its reason on a developer's machine, a
failure under CI (``CI=true``), where everything a test needs is installed by ``.ci/run``, so
that no test passes there by not running."""

from __future__ import annotations

import os

import pytest

__all__ = ["unavailable"]


def unavailable(reason: str):
    """Skip with ``reason``, or under ``CI=true`` fail with it."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"cannot run under CI=true: {reason}")
    pytest.skip(reason)
