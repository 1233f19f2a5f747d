"""Load a recorded run (MCAP) into per-robot arrays: the notebook API.

>>> run = load("runs/demo/run.mcap")            # doctest: +SKIP
>>> run.robots["r0"].e.shape, run.metrics()     # doctest: +SKIP

A damaged or truncated file is read up to its last complete chunk; ``run.report`` says what
was read and what was lost.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import messages as m
from ..errors import RecordingError, ScenarioError
from ..recording import ReadReport, read_decoded
from ..scenario import Scenario, build_reference, scenario_from_dict
from .metrics import RunArrays, compute_metrics

__all__ = ["RobotLog", "RunLog", "load"]


@dataclass
class RobotLog:
    """One robot's recorded messages, ordered by step, and arrays built from them.

    states, commands, diags : lists of messages (states include the final "done" state).
    """

    robot: str
    states: list = field(default_factory=list)
    commands: list = field(default_factory=list)
    diags: list = field(default_factory=list)
    state_log_ns: list = field(default_factory=list)
    command_log_ns: list = field(default_factory=list)

    def _sorted_commands(self) -> list:
        seen: dict[int, m.Command] = {}
        for c in self.commands:
            seen.setdefault(c.k, c)  # the first answer to a step is the one the plant applied
        return [seen[k] for k in sorted(seen)]

    @property
    def k(self) -> np.ndarray:
        return np.array([c.k for c in self._sorted_commands()], int)

    @property
    def e(self) -> np.ndarray:
        """(T, 3) tracking errors seen by the controller."""
        return np.array([c.e for c in self._sorted_commands()], float).reshape(-1, 3)

    @property
    def V_req(self) -> np.ndarray:
        return np.array([c.V for c in self._sorted_commands()], float).reshape(-1, 2)

    @property
    def u(self) -> np.ndarray:
        return np.array([c.u for c in self._sorted_commands()], float).reshape(-1, 2)

    @property
    def status(self) -> np.ndarray:
        return np.array([c.status for c in self._sorted_commands()], dtype=str)

    @property
    def step_time_s(self) -> np.ndarray:
        return np.array([c.step_time_ms for c in self._sorted_commands()], float) * 1e-3

    @property
    def qp_status(self) -> np.ndarray:
        by_k = {}
        for d in self.diags:
            by_k.setdefault(d.k, d.qp_status)
        return np.array([_qp_name(by_k.get(k, "none")) for k in self.k], dtype=str)

    @property
    def pose(self) -> np.ndarray:
        """(S, 3) measured poses of the states, by step (the final state included)."""
        st = {s.k: s for s in self.states}
        return np.array([st[k].pose for k in sorted(st)], float).reshape(-1, 3)

    @property
    def slip_measured(self) -> np.ndarray:
        st = {s.k: s for s in self.states}
        return np.array([st[k].slip_measured for k in sorted(st)], float).reshape(-1, 2)

    def seq_gaps(self) -> dict:
        """Missing sequence numbers per stream: {"state": n, "cmd": n, "diag": n}."""
        out = {}
        for name, msgs in (("state", self.states), ("cmd", self.commands), ("diag", self.diags)):
            seqs = sorted({x.seq for x in msgs})
            out[name] = int(seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0
        return out

    def loop_latency_ms(self) -> np.ndarray:
        """State published → command received (recorder's log time), per answered step [ms]."""
        st = {}
        for s in self.states:
            st.setdefault(s.k, s.stamp_ns)
        out = []
        for c, t in zip(self.commands, self.command_log_ns):
            if c.k in st:
                out.append((t - st[c.k]) * 1e-6)
        return np.array(out, float)


def _qp_name(status: str) -> str:
    return "" if status in ("none", "") else status


@dataclass
class RunLog:
    """A whole recorded run."""

    path: str
    report: ReadReport
    scenario: Scenario | None
    run_info: m.RunInfo | None
    robots: dict[str, RobotLog]
    events: list
    controller: str
    horizon: int
    counts: dict

    def distance_m(self, robot: str) -> np.ndarray:
        if self.scenario is None:
            return np.zeros(len(self.robots[robot].k))
        ref = build_reference(self.scenario)
        k = np.minimum(self.robots[robot].k, len(ref) - 1)
        return ref.distance_m[k]

    def run_arrays(self, robot: str) -> RunArrays:
        r = self.robots[robot]
        return RunArrays(
            controller=self.controller,
            horizon=self.horizon,
            e=r.e,
            V_req=r.V_req,
            distance_m=self.distance_m(robot),
            status=r.status,
            qp_status=r.qp_status,
            step_time_s=r.step_time_s,
        )

    def robot_metrics(self, robot: str) -> dict:
        if self.scenario is None:
            raise RecordingError("the recording has no run info: its scenario is unknown")
        met = compute_metrics(
            self.run_arrays(robot),
            e_max=self.scenario.E_half,
            v_max=self.scenario.robot.v_track_max,
        )
        met["scenario"] = self.scenario.name
        return met

    def metrics(self) -> dict:
        """For one robot the keys of ``simulate --json``; for several a ``robots`` map."""
        names = sorted(self.robots)
        if len(names) == 1:
            return self.robot_metrics(names[0])
        return {"robots": {r: self.robot_metrics(r) for r in names}}


def load(path: str | Path) -> RunLog:
    """Read the recording at ``path`` (finished, unfinished or truncated)."""
    it = read_decoded(path)
    robots: dict[str, RobotLog] = {}
    events = []
    run_info = None
    counts: dict[str, int] = {}
    controller, horizon = "unknown", 0
    for _topic, log_ns, _pub_ns, msg in it:
        kind = type(msg).__name__
        counts[kind] = counts.get(kind, 0) + 1
        if isinstance(msg, (m.State, m.Command, m.Diagnostics)):
            r = robots.setdefault(msg.robot, RobotLog(msg.robot))
            if isinstance(msg, m.State):
                r.states.append(msg)
                r.state_log_ns.append(log_ns)
            elif isinstance(msg, m.Command):
                r.commands.append(msg)
                r.command_log_ns.append(log_ns)
            else:
                r.diags.append(msg)
        elif isinstance(msg, m.RunInfo):
            run_info = run_info or msg
        elif isinstance(msg, m.Event):
            events.append(msg)
            if msg.kind == "started" and msg.service.startswith("controller"):
                try:
                    info = json.loads(msg.text)
                    controller = str(info.get("controller", controller))
                    horizon = int(info.get("horizon", horizon))
                except (ValueError, TypeError):
                    pass
    scenario = None
    if run_info is not None:
        try:
            scenario = scenario_from_dict(dict(run_info.scenario))
        except ScenarioError:
            scenario = None
    return RunLog(
        path=str(path),
        report=it.report,
        scenario=scenario,
        run_info=run_info,
        robots=robots,
        events=events,
        controller=controller,
        horizon=horizon,
        counts=counts,
    )
