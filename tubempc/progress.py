"""Moved to :mod:`tubempc.loop.progress`; this name works for a release, with a warning."""

import warnings

from .loop.progress import *  # noqa: F403 - the moved module's names, as they were
from .loop.progress import __all__  # noqa: F401

warnings.warn(
    "tubempc.progress moved to tubempc.loop.progress", DeprecationWarning, stacklevel=2
)
