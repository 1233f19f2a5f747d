"""Analysis of runs: metrics, recorded-log reading, figures and reports.

Nothing here imports Zenoh: a recording is a file, and reading it is analysis.
"""

from .metrics import RunArrays, compute_metrics

__all__ = ["RunArrays", "compute_metrics"]
