"""A robot's run read back from a recording: the arrays of its metrics (a
:class:`~tubempc.robot.metrics.RunArrays`, what an in-process run gives too), the distance
along the reference at each step, and whether the controller's own errors agree with the
plant's states. :class:`~tubempc.analysis.load.RunLog` holds the messages; the reference and
the tracking error are the robot's, so they are read here (``RobotSpec.recorded_run``,
``RobotSpec.agreement``)."""

from __future__ import annotations

import numpy as np

from ...analysis.load import AGREEMENT_TOL, RobotLog, RunLog, qp_name
from ...robot.error import tracking_error
from ...robot.metrics import RunArrays

__all__ = ["reference", "distance_m", "run_arrays", "agreement"]


def reference(run: RunLog):
    """The announced (or assumed) scenario's reference, or ``None`` for a recording that does
    not say what it ran (built once per run description: :class:`RobotSpec` holds it)."""
    return getattr(run.spec, "ref", None)


def distance_m(run: RunLog, robot: str) -> np.ndarray:
    """The distance along the reference at each recorded step of ``robot`` (zeros when the
    reference is unknown)."""
    ref = reference(run)
    if ref is None:
        return np.zeros(len(run.robots[robot].k))
    k = np.minimum(run.robots[robot].k, len(ref) - 1)
    return ref.distance_m[k]


def run_arrays(run: RunLog, robot: str) -> RunArrays:
    """The metrics' arrays of one robot. With the plant's record (a version 2 recording and
    its scenario): one row per step the plant ran, the error from the plant's own state
    against the reference of the verified announcement (the sample the state names), and
    the command the plant applied (``status`` ``"no_command"``, the set-points it applied
    instead, when none was). Otherwise the commands' own account."""
    r = run.robots[robot]
    if r.run and reference(run) is not None:
        return _plant_arrays(run, r)
    return RunArrays(
        controller=run.controller,
        horizon=run.horizon,
        e=r.e,
        V_req=r.V_req,
        distance_m=distance_m(run, robot),
        status=r.status,
        qp_status=r.qp_status,
        step_time_s=r.step_time_s,
    )


def _plant_arrays(run: RunLog, r: RobotLog) -> RunArrays:
    ref = reference(run)
    states = r.run_states()
    steps = [k for k in sorted(states) if states[k].status != "done"]
    applied = r.applied() or {}
    diags = {(d.k, d.seq): d for d in r.diags}
    j = np.array([min(states[k].ref_index, len(ref) - 1) for k in steps], int)
    poses = np.array([states[k].pose for k in steps], float).reshape(-1, 3)
    e = tracking_error(poses, ref.pose[j]) if steps else np.zeros((0, 3))
    V, status, qp, t = [], [], [], []
    for k in steps:
        c = applied.get(k)
        if c is None:
            nxt = states.get(k + 1)
            V.append(nxt.V_applied if nxt is not None else np.zeros(2))
            status.append("no_command")
            qp.append("")
            t.append(np.nan)
            continue
        V.append(c.V)
        status.append(c.status)
        d = diags.get((c.k, c.seq))
        qp.append(qp_name(d.qp_status) if d is not None else "")
        t.append(c.step_time_ms * 1e-3)
    return RunArrays(
        controller=run.controller,
        horizon=run.horizon,
        e=np.asarray(e, float).reshape(-1, 3),
        V_req=np.array(V, float).reshape(-1, 2),
        distance_m=ref.distance_m[j] if steps else np.zeros(0),
        status=np.array(status, dtype=str),
        qp_status=np.array(qp, dtype=str),
        step_time_s=np.array(t, float),
    )


def agreement(run: RunLog, robot: str) -> dict | None:
    """Do the controller's own errors agree with the plant's states? For each step whose
    applied command carries the error the controller saw (``e``), that error against the
    one computed from the plant's state and the announced reference: they are the same
    numbers in any run (the controller answers that state), so a difference beyond
    :data:`~tubempc.analysis.load.AGREEMENT_TOL` means states or commands were changed after
    the fact, with or without a key to tell (``docs/analysis.md``). ``None`` when there is
    nothing to compare (no plant's record, no reference, commands without ``e``)."""
    r = run.robots[robot]
    if not (r.run and reference(run) is not None):
        return None
    states = r.run_states()
    steps = [k for k in sorted(states) if states[k].status != "done"]
    plant_e = _plant_arrays(run, r).e
    applied = r.applied() or {}
    diffs = []
    for i, k in enumerate(steps):
        c = applied.get(k)
        if c is None or getattr(c, "e", None) is None:
            continue
        d = np.asarray(c.e, float) - plant_e[i]
        d[2] = (d[2] + np.pi) % (2 * np.pi) - np.pi  # an angle's difference
        diffs.append((k, float(np.max(np.abs(d)))))
    if not diffs:
        return None
    bad = [(k, d) for k, d in diffs if not d <= AGREEMENT_TOL]
    return {"checked": len(diffs), "disagree": len(bad),
            "max_diff": max(d for _, d in diffs),
            "first_k": bad[0][0] if bad else None}  # fmt: skip
