"""The robot's run metrics under their name of before: they are the robot's
(:mod:`tubempc.robot.metrics`, so that the in-process loop needs nothing of the analysis
floor), and a run's metrics are asked of its kind (``RunLog.metrics()``). This name works for
a release, with a warning."""

import warnings

from ..robot.metrics import METRIC_KEYS, RunArrays, compute_metrics

__all__ = ["RunArrays", "compute_metrics", "METRIC_KEYS"]

warnings.warn("tubempc.analysis.metrics moved to tubempc.robot.metrics", DeprecationWarning,
              stacklevel=2)
