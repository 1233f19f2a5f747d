"""Foxglove channels for any system's run: plots that know its states, inputs and parameters
by name, and a layout made for the run's own agents.

===============================  ================================  ==============================
topic                            schema (JSON)                     content
===============================  ================================  ==============================
``/foxglove/<agent>/states``     ``tubempc.foxglove.SystemStates`` per state: ``x`` (measured),
                                                                   ``dx`` (its deviation from the
                                                                   reference: what X bounds),
                                                                   ``theta`` (measured)
``/foxglove/<agent>/inputs``     ``tubempc.foxglove.SystemInputs`` per command: ``u``, ``du``
``/foxglove/<agent>/bounds``     ``tubempc.foxglove.SystemBounds`` per diagnostics: the bounds of
                                                                   X and of the tightened
                                                                   ``X ⊖ R_N`` along each state,
                                                                   of U along each input, the
                                                                   tube's share of each bound
===============================  ================================  ==============================

Each value is a field named as the system names it (``x.e_y``; ``x1…`` when the file names
none; a name that is not an identifier is written with ``_`` for what is not), so a Foxglove
plot's message path reads ``/foxglove/a0/states.dx.e_y``. The JSON Schemas are the run's own
(they list its names). :func:`system_layout` is a Foxglove layout of those plots for the run's
agents. Nothing here imports Zenoh.
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

from ...analysis.layout import column, plot
from ...analysis.scene import FoxgloveOut, json_bytes
from ...wire import messages as m

__all__ = ["SystemPlots", "system_layout", "identifiers", "STATES_SCHEMA", "INPUTS_SCHEMA",
           "SYSTEM_BOUNDS_SCHEMA"]  # fmt: skip

STATES_SCHEMA = "tubempc.foxglove.SystemStates"
INPUTS_SCHEMA = "tubempc.foxglove.SystemInputs"
SYSTEM_BOUNDS_SCHEMA = "tubempc.foxglove.SystemBounds"


def identifiers(names) -> list[str]:
    """``names`` as field names a Foxglove message path reads (letters, digits, ``_``; not
    starting with a digit; unique)."""
    out: list[str] = []
    for n in names:
        ident = re.sub(r"\W", "_", str(n)) or "_"
        if ident[0].isdigit():
            ident = "_" + ident
        base, i = ident, 2
        while ident in out:
            ident, i = f"{base}_{i}", i + 1
        out.append(ident)
    return out


def _obj(props: dict[str, Any], required=()) -> dict:
    return {"type": "object", "properties": props, "required": list(required),
            "additionalProperties": False}  # fmt: skip


def _numbers(names: list[str], desc: str) -> dict:
    return {**_obj({n: {"type": "number"} for n in names}), "description": desc}


def _axis_rows(A: np.ndarray, tol: float = 1e-12) -> list[tuple[int, int, float]]:
    """``(row, axis, coefficient)`` of the rows of ``A`` that bound one coordinate."""
    out = []
    for r in range(A.shape[0]):
        nz = np.flatnonzero(np.abs(A[r]) > tol)
        if nz.size == 1:
            out.append((r, int(nz[0]), float(A[r, nz[0]])))
    return out


def _bounds(A, b, names: list[str]) -> tuple[dict, dict]:
    """``({name: upper}, {name: lower})`` of ``A x <= b`` along the axes it bounds alone."""
    hi: dict[str, float] = {}
    lo: dict[str, float] = {}
    for r, i, a in _axis_rows(np.asarray(A, float)):
        v = float(b[r]) / abs(a)
        if a > 0:
            hi[names[i]] = min(hi.get(names[i], np.inf), v)
        else:
            lo[names[i]] = max(lo.get(names[i], -np.inf), -v)
    return hi, lo


class SystemPlots:
    """The plots' channels of one system's run (:class:`tubempc.systems.System`)."""

    def __init__(self, system):
        self.system = S = system
        self.x_names = identifiers(S.names("states"))
        self.u_names = identifiers(S.names("inputs"))
        self.p_names = identifiers(S.parameter_names or [f"theta{i}" for i in range(S.p)])
        self._x_max, self._x_min = _bounds(S.X.A, S.X.b, self.x_names)
        self._u_max, self._u_min = _bounds(S.U.A, S.U.b, self.u_names)
        x, u, p = self.x_names, self.u_names, self.p_names
        self.schemas = {
            STATES_SCHEMA: _obj({
                "agent": {"type": "string"}, "k": {"type": "integer"}, "t": {"type": "number"},
                "x": _numbers(x, "the measured state"),
                "dx": _numbers(x, "its deviation from the reference (what X bounds)"),
                "theta": _numbers(p, "the measured parameters"),
            }, ["agent", "k"]),
            INPUTS_SCHEMA: _obj({
                "agent": {"type": "string"}, "k": {"type": "integer"},
                "u": _numbers(u, "the input"),
                "du": _numbers(u, "its deviation from the reference input (what U bounds)"),
            }, ["agent", "k"]),
            SYSTEM_BOUNDS_SCHEMA: _obj({
                "agent": {"type": "string"}, "k": {"type": "integer"},
                "x_max": _numbers(x, "upper bounds of X"),
                "x_min": _numbers(x, "lower bounds of X"),
                "tightened_max": _numbers(x, "upper bounds of X ⊖ R_N at this step"),
                "tightened_min": _numbers(x, "lower bounds of X ⊖ R_N at this step"),
                "u_max": _numbers(u, "upper bounds of U"),
                "u_min": _numbers(u, "lower bounds of U"),
            }, ["agent", "k"]),
        }  # fmt: skip

    def schema_bytes(self, name: str) -> bytes:
        return json.dumps(self.schemas[name], sort_keys=True).encode()

    @staticmethod
    def topics(agent: str) -> dict[str, str]:
        """The channels of one agent: topic → schema name."""
        return {f"/foxglove/{agent}/states": STATES_SCHEMA,
                f"/foxglove/{agent}/inputs": INPUTS_SCHEMA,
                f"/foxglove/{agent}/bounds": SYSTEM_BOUNDS_SCHEMA}  # fmt: skip

    scene = False
    """(plots only: no 3-D scene)"""

    @staticmethod
    def shared_channels() -> list[tuple[str, str, bytes | None]]:
        return []

    def channels(self, agent: str) -> list[tuple[str, str, bytes | None]]:
        """One agent's channels, ``(topic, schema, JSON Schema)``."""
        return [(t, s, self.schema_bytes(s)) for t, s in self.topics(agent).items()]

    def convert(self, msg: m.Message, log_ns: int) -> list[FoxgloveOut]:
        """The plots' messages of one decoded message (none for others)."""
        return [FoxgloveOut(topic, schema, json_bytes(obj), log_ns, self.schema_bytes(schema))
                for topic, schema, obj in self.objects(msg)]  # fmt: skip

    def objects(self, msg: m.Message) -> list[tuple[str, str, dict]]:
        """``(topic, schema, JSON object)`` of one decoded message (none for others)."""
        S = self.system
        if isinstance(msg, m.SystemState) and msg.x.size == S.n:
            x_ref, _ = S.reference(msg.ref_index)
            obj = {"agent": msg.robot, "k": int(msg.k), "t": float(msg.t),
                   "x": dict(zip(self.x_names, msg.x.tolist())),
                   "dx": dict(zip(self.x_names, (msg.x - x_ref).tolist())),
                   "theta": dict(zip(self.p_names, msg.theta.tolist()))}  # fmt: skip
            return [(f"/foxglove/{msg.robot}/states", STATES_SCHEMA, obj)]
        if isinstance(msg, m.SystemCommand) and msg.u.size == S.m:
            _, u_ref = S.reference(msg.k)
            obj = {"agent": msg.robot, "k": int(msg.k),
                   "u": dict(zip(self.u_names, msg.u.tolist())),
                   "du": dict(zip(self.u_names, (msg.u - u_ref).tolist()))}  # fmt: skip
            return [(f"/foxglove/{msg.robot}/inputs", INPUTS_SCHEMA, obj)]
        if isinstance(msg, m.Diagnostics):
            obj = {"agent": msg.robot, "k": int(msg.k), "x_max": self._x_max,
                   "x_min": self._x_min, "u_max": self._u_max, "u_min": self._u_min}  # fmt: skip
            if msg.tightened_x_b.size == S.X.b.size:
                hi, lo = _bounds(S.X.A, msg.tightened_x_b, self.x_names)
                obj["tightened_max"], obj["tightened_min"] = hi, lo
            return [(f"/foxglove/{msg.robot}/bounds", SYSTEM_BOUNDS_SCHEMA, obj)]
        return []


_COLORS = ("#1f77b4", "#d62728", "#d62728", "#ff7f0e", "#ff7f0e", "#2ca02c")
"""A state's series, then its bounds in pairs (X, then the tightened X)."""


def _plot(title: str, series: list[tuple[str, str]], unit: str) -> dict:
    return plot(title, series, unit, _COLORS)


def system_layout(system, agents: list[str], log_topic: str = "/foxglove/log") -> dict:
    """A Foxglove layout (Layouts → Import from file) of a system's run: for the first agent,
    a plot per state against X and the tightened X, a plot per input against U, the
    parameters, and the event log; each further agent's states in one plot per state."""
    plots = SystemPlots(system)
    S = system
    agent = agents[0] if agents else "a0"
    st, inp, bd = (f"/foxglove/{agent}/{n}" for n in ("states", "inputs", "bounds"))
    units = list(S.state_units) or [""] * S.n
    u_units = list(S.input_units) or [""] * S.m
    panels: dict[str, dict] = {}
    for i, name in enumerate(plots.x_names):
        series = [(f"{st}.dx.{name}", f"{name}" + (" − ref" if S.x_ref is not None else "")),
                  (f"{bd}.x_max.{name}", "X max"), (f"{bd}.x_min.{name}", "X min"),
                  (f"{bd}.tightened_max.{name}", "X ⊖ R_N max"),
                  (f"{bd}.tightened_min.{name}", "X ⊖ R_N min")]  # fmt: skip
        series += [(f"/foxglove/{a}/states.dx.{name}", a) for a in agents[1:8]]
        panels[f"Plot!x{i}"] = _plot(f"{agent}: {name} against X and the tightened X", series,
                                     units[i])  # fmt: skip
    for j, name in enumerate(plots.u_names):
        panels[f"Plot!u{j}"] = _plot(
            f"{agent}: {name} against U",
            [(f"{inp}.du.{name}", name), (f"{bd}.u_max.{name}", "U max"),
             (f"{bd}.u_min.{name}", "U min")], u_units[j])  # fmt: skip
    if S.p:
        panels["Plot!theta"] = _plot(f"{agent}: parameters",
                                     [(f"{st}.theta.{n}", n) for n in plots.p_names], "")
    panels["RosOut!events"] = {"searchTerms": [], "minLogLevel": 1, "topicToRender": log_topic}
    xs = [k for k in panels if k.startswith("Plot!x")]
    rest = [k for k in panels if k.startswith("Plot!") and k not in xs]
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "first": column(xs),
                   "second": {"direction": "column", "first": column(rest),
                              "second": "RosOut!events", "splitPercentage": 80},
                   "splitPercentage": 55},
    }  # fmt: skip
