"""Analysis of runs: metrics, recorded-log reading, figures and reports.

Nothing here imports Zenoh: a recording is a file, and reading it is analysis. For notebooks::

    from tubempc.analysis import load
    run = load("runs/demo/run.mcap")      # finished, unfinished or truncated
    run.metrics(), run.summary(), run.robots["r0"].e

(``tubempc.analysis.load`` is that function; the module of the same name is still imported as
``from tubempc.analysis.load import RunLog``.) Figures and the HTML report are in
:mod:`tubempc.analysis.report`, exports in :mod:`tubempc.analysis.export`.
"""

from .load import RobotLog, RunLog, load
from .metrics import RunArrays, compute_metrics

__all__ = ["RunArrays", "compute_metrics", "RobotLog", "RunLog", "load"]
