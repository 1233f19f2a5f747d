"""Moved to :mod:`tubempc.bench.burst` (the benchmarks are one package now); this name keeps
working for a release, with a :class:`DeprecationWarning`."""

import warnings

from .bench.burst import *  # noqa: F403 - the old module's names, as they were
from .bench.burst import __all__  # noqa: F401

warnings.warn("tubempc.bench_burst moved to tubempc.bench.burst", DeprecationWarning,
              stacklevel=2)
