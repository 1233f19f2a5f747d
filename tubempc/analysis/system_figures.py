"""Moved to :mod:`tubempc.kinds.system.paper_figures` (what differs between kinds lives in
the kind's package); this name works for a release, with a warning."""

import warnings

from ..kinds.system.paper_figures import *  # noqa: F403 - the moved module's names, as they were
from ..kinds.system.paper_figures import __all__  # noqa: F401

warnings.warn("tubempc.analysis.system_figures moved to tubempc.kinds.system.paper_figures",
              DeprecationWarning, stacklevel=2)
