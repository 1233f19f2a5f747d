"""Moved to :mod:`tubempc.loop.admission`; this name works for a release, with a warning."""

import warnings

from .loop.admission import *  # noqa: F403 - the moved module's names, as they were
from .loop.admission import __all__  # noqa: F401

warnings.warn(
    "tubempc.admission moved to tubempc.loop.admission", DeprecationWarning, stacklevel=2
)
