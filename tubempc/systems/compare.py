"""Moved to :mod:`tubempc.kinds.system.compare` (what differs between kinds lives in
the kind's package); this name works for a release, with a warning."""

import warnings

from ..kinds.system.compare import *  # noqa: F403 - the moved module's names, as they were
from ..kinds.system.compare import __all__  # noqa: F401

warnings.warn("tubempc.systems.compare moved to tubempc.kinds.system.compare",
              DeprecationWarning, stacklevel=2)
