"""Analysis of runs: metrics, recorded-log reading, figures and reports.

Nothing here imports Zenoh: a recording is a file, and reading it is analysis. For notebooks::

    from tubempc.analysis import load
    run = load("runs/demo/run.mcap")      # finished, unfinished or truncated
    run.metrics(), run.summary(), run.robots["r0"].e

(``tubempc.analysis.load`` is that function; the module of the same name is still imported as
``from tubempc.analysis.load import RunLog``.) Figures and the HTML report are in
:mod:`tubempc.analysis.report`, exports in :mod:`tubempc.analysis.export`.
"""

import warnings

from .load import RobotLog, RunLog, load

__all__ = ["RobotLog", "RunLog", "load"]


def __getattr__(name: str):
    # the robot's metrics, offered here before a run's metrics were its kind's: for a release
    if name in ("RunArrays", "compute_metrics"):
        warnings.warn(f"tubempc.analysis.{name} is tubempc.robot.metrics.{name}",
                      DeprecationWarning, stacklevel=2)  # fmt: skip
        from ..robot import metrics  # (the robot's: only for the old name)

        return getattr(metrics, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
