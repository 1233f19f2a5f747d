"""The metrics of a run, computed one way for every source (in-process simulation, recording).

``compute_metrics`` is the single definition behind ``tubempc simulate --json``,
``tubempc demo --json`` and ``tubempc analyze --json``: the same arrays give the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RunArrays", "compute_metrics", "METRIC_KEYS"]

METRIC_KEYS = (
    "controller",
    "horizon",
    "steps",
    "distance_m",
    "max_abs_error",
    "rms_error",
    "constraint_violations",
    "infeasible_steps",
    "fallback_steps",
    "steps_without_command",
    "step_time_ms",
)


@dataclass(frozen=True)
class RunArrays:
    """The per-step record of one robot's run (T steps).

    e : (T, 3) tracking error (e_x, e_y, e_θ) [m, m, rad] seen by the controller at each step.
    V_req : (T, 2) requested track set-points [m/s] (before the plant's clipping).
    distance_m : (T,) distance travelled along the reference at each step.
    status : (T,) controller status per step ("ok" or a fallback name; "no_command" for a step
        the plant ran without applying any command: held or stopped).
    qp_status : (T,) QP status per step ("solved", "infeasible", ..., or "" for no QP).
    step_time_s : (T,) controller compute time per step.
    """

    controller: str
    horizon: int
    e: np.ndarray
    V_req: np.ndarray
    distance_m: np.ndarray
    status: np.ndarray
    qp_status: np.ndarray
    step_time_s: np.ndarray


def _err_dict(v: np.ndarray) -> dict:
    return {
        "longitudinal_m": float(v[0]),
        "lateral_m": float(v[1]),
        "orientation_deg": float(np.rad2deg(v[2])),
    }


def compute_metrics(run: RunArrays, *, e_max: np.ndarray, v_max: float, tol: float = 1e-9) -> dict:
    """Metrics of one run.

    Parameters
    ----------
    e_max : (3,) half-widths of the state set E [m, m, rad]; v_max : track limit [m/s].

    ``constraint_violations`` counts steps whose error leaves E (``state``), whose requested
    track velocity exceeds the limit (``track_velocity``), and either (``any``).
    ``max_abs_error`` is the maximum absolute value; ``rms_error`` the root mean square.
    """
    e = np.asarray(run.e, float)
    V = np.asarray(run.V_req, float)
    T = e.shape[0]
    state_bad = np.any(np.abs(e) > np.asarray(e_max) + tol, axis=1)
    track_bad = np.any(np.abs(V) > v_max + tol, axis=1)
    t_ms = np.asarray(run.step_time_s, float) * 1e3
    t_ms = t_ms[np.isfinite(t_ms)]  # (a step without a command has no compute time)
    qp = np.asarray(run.qp_status).astype(str)
    status = np.asarray(run.status).astype(str)
    return {
        "controller": run.controller,
        "horizon": int(run.horizon),
        "steps": int(T),
        "distance_m": float(run.distance_m[-1]) if T else 0.0,
        "max_abs_error": _err_dict(np.abs(e).max(axis=0) if T else np.zeros(3)),
        "rms_error": _err_dict(np.sqrt((e**2).mean(axis=0)) if T else np.zeros(3)),
        "constraint_violations": {
            "state": int(state_bad.sum()),
            "track_velocity": int(track_bad.sum()),
            "any": int((state_bad | track_bad).sum()),
        },
        "infeasible_steps": int(np.sum((qp != "solved") & (qp != ""))),
        "fallback_steps": int(np.sum((status != "ok") & (status != "no_command"))),
        "steps_without_command": int(np.sum(status == "no_command")),
        "step_time_ms": {
            "median": float(np.median(t_ms)) if t_ms.size else 0.0,
            "p99": float(np.percentile(t_ms, 99)) if t_ms.size else 0.0,
            "max": float(t_ms.max()) if t_ms.size else 0.0,
        },
    }
