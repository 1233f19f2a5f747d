"""A system's run read back from a recording: the plant's record of one agent as a
:class:`~tubempc.systems.SystemRun`, what ``simulate --system`` returns in process
(``SystemSpec.recorded_run``). :class:`~tubempc.analysis.load.RunLog` holds the messages."""

from __future__ import annotations

import numpy as np

from ...analysis.load import RunLog, qp_name
from ...errors import RecordingError
from ...systems.run import SystemRun

__all__ = ["system_run"]


def system_run(run: RunLog, agent: str) -> SystemRun:
    """The plant's record of one agent of a system as a
    :class:`~tubempc.systems.SystemRun` (what ``simulate --system`` returns): ``x`` the
    states the plant published (its final one included), ``u`` the inputs it says it
    applied (the next state's ``u_applied``), each step's status that of the command it
    applied (``"no_command"`` when none was), the QP status and the tightening from that
    command's diagnostics. ``flags`` are not on the wire (empty), ``feasible_start`` is
    whether the first step needed no fallback."""
    S = run.system
    if S is None:
        raise RecordingError("not a system's recording (no system in its run info)")
    r = run.robots[agent]
    states = r.run_states()
    steps = [k for k in sorted(states) if states[k].status != "done"]
    T = len(steps)
    applied = r.applied() or {}
    diags = {(d.k, d.seq): d for d in r.diags}
    last = states.get(steps[-1] + 1) if steps else None
    x = [states[k].x for k in steps] + ([last.x] if last is not None else [])
    u, status, qp, t, tight, nominal = [], [], [], [], [], []
    for k in steps:
        nxt = states.get(k + 1)
        u.append(nxt.u_applied if nxt is not None and nxt.u_applied.size == S.m
                 else np.full(S.m, np.nan))  # fmt: skip
        c = applied.get(k)
        d = diags.get((c.k, c.seq)) if c is not None else None
        status.append(c.status if c is not None else "no_command")
        qp.append(qp_name(d.qp_status) if d is not None else "")
        t.append(c.step_time_ms * 1e-3 if c is not None else np.nan)
        hx = d.tightened_x_b if d is not None else np.empty(0)
        tight.append(S.X.b - hx if hx.size == S.X.b.size else np.full(S.X.b.size, np.nan))
        xn = d.nominal_state if d is not None else np.empty(0)
        nominal.append(xn if xn.size == S.n else np.full(S.n, np.nan))
    j = np.array([states[k].ref_index for k in steps] + ([last.ref_index] if last else []))
    x_ref, u_ref = S.reference(j.astype(int))
    return SystemRun(
        system=S,
        horizon=run.horizon or S.horizon,
        seed=run.seed,
        x=np.array(x, float).reshape(-1, S.n),
        u=np.array(u, float).reshape(T, S.m),
        theta=np.array([states[k].theta for k in steps], float).reshape(T, S.p),
        x_ref=x_ref.reshape(-1, S.n),
        u_ref=u_ref[:T].reshape(T, S.m),
        status=np.array(status, dtype=str),
        qp_status=np.array(qp, dtype=str),
        flags=np.array([""] * T, dtype=str),
        step_time_s=np.array(t, float),
        tightening=np.array(tight, float).reshape(T, S.X.b.size),
        feasible_start=bool(T and status[0] == "ok"),
        # (the controller's own 'started' event names it; a recording without one: online)
        controller=run.controller if run.controller != "unknown" else "online",
        x_nominal=np.array(nominal, float).reshape(T, S.n),
    )
