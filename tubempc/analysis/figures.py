"""Moved to :mod:`tubempc.kinds.robot.paper_figures` (what differs between kinds lives in
the kind's package); this name works for a release, with a warning."""

import warnings

from ..kinds.robot.paper_figures import *  # noqa: F403 - the moved module's names, as they were
from ..kinds.robot.paper_figures import __all__  # noqa: F401

warnings.warn("tubempc.analysis.figures moved to tubempc.kinds.robot.paper_figures",
              DeprecationWarning, stacklevel=2)
