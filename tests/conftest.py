"""Shared fixtures: a seeded random generator (test modules may override it locally)."""

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh, seeded generator per test: reproducible and order-independent."""
    return np.random.default_rng(20240607)
