"""The run metrics, as :mod:`tubempc.analysis` offers them: the robot's metrics live with the
robot (:mod:`tubempc.robot.metrics`, so that the in-process loop needs nothing of the analysis
floor); this module is their name here."""

from __future__ import annotations

from ..robot.metrics import METRIC_KEYS, RunArrays, compute_metrics

__all__ = ["RunArrays", "compute_metrics", "METRIC_KEYS"]
