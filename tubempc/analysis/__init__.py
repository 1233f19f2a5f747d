"""Analysis of runs: metrics, recorded-log reading, figures and reports.

Nothing here imports Zenoh: a recording is a file, and reading it is analysis. For notebooks::

    from tubempc.analysis import load
    run = load("runs/demo/run.mcap")      # finished, unfinished or truncated
    run.metrics(), run.summary(), run.robots["r0"].e

(``tubempc.analysis.load`` is that function; the module of the same name is still imported as
``from tubempc.analysis.load import RunLog``.) Figures and the HTML report are in
:mod:`tubempc.analysis.report`, exports in :mod:`tubempc.analysis.export`.
"""

from .._moved import moved_names
from .load import RobotLog, RunLog, load

__all__ = ["RobotLog", "RunLog", "load"]


# the robot's metrics, offered here before a run's metrics were its kind's
__getattr__ = moved_names(__name__, dict.fromkeys(("RunArrays", "compute_metrics"),
                                                  "tubempc.robot.metrics"))  # fmt: skip
