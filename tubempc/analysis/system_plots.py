"""Moved to :mod:`tubempc.kinds.system.foxglove` (what differs between kinds lives in
the kind's package); this name works for a release, with a warning."""

import warnings

from ..kinds.system.foxglove import *  # noqa: F403 - the moved module's names, as they were
from ..kinds.system.foxglove import __all__  # noqa: F401

warnings.warn("tubempc.analysis.system_plots moved to tubempc.kinds.system.foxglove",
              DeprecationWarning, stacklevel=2)
