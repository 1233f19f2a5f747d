"""A robot's run read back from a recording: the arrays of its metrics (a
:class:`~tubempc.robot.metrics.RunArrays`, what an in-process run gives too), the distance
along the reference at each step, and whether the controller's own errors agree with the
plant's states. :class:`~tubempc.analysis.load.RunLog` holds the messages; the reference and
the tracking error are the robot's, so they are read here (``RobotSpec.recorded_run``,
``RobotSpec.agreement``)."""

from __future__ import annotations

import numpy as np

from ...analysis.load import AGREEMENT_TOL, RunLog, padded_rows, qp_name
from ...robot.error import tracking_error
from ...robot.metrics import RunArrays
from .run import SimResult

__all__ = ["reference", "distance_m", "run_arrays", "robot_run", "agreement"]


UNKNOWN_RUN = "unknown run"
"""The scenario name of a robot's view of a recording that does not say what it ran."""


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
        return robot_run(run, robot).run_arrays()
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


def _plant_errors(ref, pose: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``(T, 3)``: the tracking error of each step's published pose ``(T, 3)`` against the
    reference sample ``j`` it names."""
    if not len(j):
        return np.zeros((0, 3))
    return tracking_error(pose, ref.pose[j])


def robot_run(run: RunLog, robot: str) -> SimResult:
    """One robot's recorded run as a :class:`~tubempc.sim.SimResult` (``source =
    "recording"``), the view an in-process run gives too, which the robot's figures draw.

    With the plant's record (a version 2 recording and its scenario) one row per step the
    plant ran, as :func:`run_arrays`: ``pose`` the plant's published poses (its final one
    included), the error from them against the reference sample each state names, the
    command the plant applied (``status`` ``"no_command"`` and the set-points it applied
    instead when none was), ``V_applied`` what the next state says was applied, the
    diagnostics of the applied command. Otherwise a row per step that has a state or a
    command: the commands' own errors, the reference unknown (NaN) when it is. ``slip_true``
    and ``e_true`` are not on the wire: NaN."""
    r = run.robots[robot]
    ref = reference(run)
    sc = run.scenario
    states = r.run_states()
    plant = bool(r.run) and ref is not None
    applied = r.applied()
    if applied is None:  # a version 1 recording: the first command of each step
        applied = {}
        for c in r.commands:
            applied.setdefault(c.k, c)
    steps = [k for k in sorted(states) if states[k].status != "done"]
    if not plant:
        steps = sorted(set(steps) | {k for k, c in applied.items() if c is not None})
    diags: dict = {}
    for d in r.diags:
        diags.setdefault((d.k, d.seq), d)
        diags.setdefault(d.k, d)
    Ts = sc.robot.Ts if sc is not None else np.nan
    nan3, nan2 = np.full(3, np.nan), np.full(2, np.nan)
    last = len(ref) - 1 if ref is not None else 0
    rows = {name: [] for name in ("t", "pose", "j", "e", "V", "Va", "u", "slip", "status",
                                  "qp", "time", "iters", "qp_time", "tube_time", "hx", "hu")}
    for k in steps:
        st, nxt, c = states.get(k), states.get(k + 1), applied.get(k)
        d = (diags.get((c.k, c.seq)) or (None if plant else diags.get(k))) if c else None
        rows["t"].append(st.t if st is not None else k * Ts)
        rows["pose"].append(st.pose if st is not None else nan3)
        rows["j"].append(min(st.ref_index if st is not None else k, last))
        rows["e"].append(c.e if c is not None and getattr(c, "e", None) is not None else nan3)
        if c is not None:
            rows["V"].append(c.V)
        else:  # what the plant applied instead (a hold or a stop), as the metrics count it
            rows["V"].append(nxt.V_applied if nxt is not None else np.zeros(2))
        rows["Va"].append(nxt.V_applied if nxt is not None else nan2)
        rows["u"].append(c.u if c is not None else nan2)
        rows["slip"].append(st.slip_measured if st is not None else nan2)
        rows["status"].append(c.status if c is not None else "no_command")
        rows["qp"].append(qp_name(d.qp_status) if d is not None else "")
        rows["time"].append(c.step_time_ms * 1e-3 if c is not None else np.nan)
        rows["iters"].append(d.qp_iterations if d is not None else np.nan)
        rows["qp_time"].append(d.qp_time_ms * 1e-3 if d is not None else np.nan)
        rows["tube_time"].append(d.tube_time_ms * 1e-3 if d is not None else np.nan)
        rows["hx"].append(d.tightened_x_b if d is not None else None)
        rows["hu"].append(d.tightened_u_b if d is not None else None)
    T = len(steps)
    final = states.get(steps[-1] + 1) if steps else None
    pose = np.array(rows["pose"], float).reshape(T, 3)
    j = np.array(rows["j"], int)
    j_end = np.append(j, min(final.ref_index, last) if final is not None else
                      (min(j[-1] + 1, last) if T else 0))  # fmt: skip
    if ref is not None:
        ref_pose = ref.pose[j_end]
        v_ref = np.stack([ref.v_r[j], ref.v_l[j]], axis=1)
        distance = ref.distance_m[j] if T else np.zeros(0)
    else:
        ref_pose, v_ref = np.full((T + 1, 3), np.nan), np.full((T, 2), np.nan)
        distance = np.zeros(T)
    e = _plant_errors(ref, pose, j) if plant else np.array(rows["e"], float).reshape(T, 3)
    end_pose = final.pose if final is not None else np.full(3, np.nan)
    return SimResult(
        scenario=run.spec.name if run.spec is not None else UNKNOWN_RUN,
        controller=run.controller,
        horizon=run.horizon,
        Ts=float(Ts),
        t=np.array(rows["t"], float),
        pose=np.vstack([pose, np.asarray(end_pose, float).reshape(1, 3)]) if T else
        np.asarray(end_pose, float).reshape(1, 3),
        pose_measured=pose,
        ref_pose=np.asarray(ref_pose, float).reshape(T + 1, 3),
        e=np.asarray(e, float).reshape(T, 3),
        e_true=np.full((T + 1, 3), np.nan),
        V_req=np.array(rows["V"], float).reshape(T, 2),
        V_applied=np.array(rows["Va"], float).reshape(T, 2),
        u=np.array(rows["u"], float).reshape(T, 2),
        slip_true=np.full((T, 2), np.nan),
        slip_measured=np.array(rows["slip"], float).reshape(T, 2),
        v_ref=np.asarray(v_ref, float).reshape(T, 2),
        distance_m=np.asarray(distance, float),
        status=np.array(rows["status"], dtype=str),
        qp_status=np.array(rows["qp"], dtype=str),
        step_time_s=np.array(rows["time"], float),
        qp_iterations=np.array(rows["iters"], float),
        tightened_x_b=padded_rows(rows["hx"]),
        tightened_u_b=padded_rows(rows["hu"]),
        qp_time_s=np.array(rows["qp_time"], float),
        tube_time_s=np.array(rows["tube_time"], float),
        source="recording",
    )  # fmt: skip


def agreement(run: RunLog, robot: str) -> dict | None:
    """Do the controller's own errors agree with the plant's states? For each step whose
    applied command carries the error the controller saw (``e``), that error against the
    one computed from the plant's state and the announced reference: they are the same
    numbers in any run (the controller answers that state), so a difference beyond
    :data:`~tubempc.analysis.load.AGREEMENT_TOL` means states or commands were changed after
    the fact, with or without a key to tell (``docs/analysis.md``). ``None`` when there is
    nothing to compare (no plant's record, no reference, commands without ``e``)."""
    r = run.robots[robot]
    ref = reference(run)
    if not (r.run and ref is not None):
        return None
    states = r.run_states()
    steps = [k for k in sorted(states) if states[k].status != "done"]
    pose = np.array([states[k].pose for k in steps], float).reshape(-1, 3)
    j = np.array([min(states[k].ref_index, len(ref) - 1) for k in steps], int)
    plant_e = _plant_errors(ref, pose, j)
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
