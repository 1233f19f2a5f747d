"""Load a recorded run (MCAP) into per-robot arrays: the notebook API.

>>> run = load("runs/demo/run.mcap")            # doctest: +SKIP
>>> run.robots["r0"].e.shape, run.metrics()     # doctest: +SKIP
>>> run = load(["runs/demo/run.mcap", "runs/demo/run-0001.mcap"])  # doctest: +SKIP

A damaged or truncated file is read up to its last complete chunk; ``run.report`` (a
:class:`RunReport`) says what was read and what was lost. A run recorded in several parts (a
restarted or rotating recorder) loads as one: give the parts in order.
:meth:`RunLog.summary` gathers what ``tubempc analyze`` prints: the
metrics (the keys of ``simulate --json``), loop latency, compute time, message counts, sequence
gaps, infeasible and fallback steps, events and the completeness of the file.
"""

from __future__ import annotations

import ast
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import kinds
from .._checks import loads_finite
from ..errors import MessageError, RecordingError, TubeMPCError
from ..loop.progress import EXTRA_STEPS_FACTOR
from ..loop.spec import RunSpec
from ..systems.description import System
from ..systems.run import SystemRun
from ..wire import keys, signing
from ..wire import messages as m
from ..wire.recording import ReadReport, read_decoded


def event_json(text: str) -> dict | None:
    """The JSON object a service wrote in an Event's text (the controller's ``started``, the
    plant's ``finished``), or ``None`` for anything else: not JSON, not an object, a number
    that is not finite (``Infinity``, ``1e400``), nested deeper than the parser goes. A
    recording holds whatever was published on a service's key: one event must not cost the
    analysis of the run."""
    try:
        value = loads_finite(text)
    except (ValueError, TypeError, RecursionError, MemoryError):
        return None
    return value if isinstance(value, dict) else None


def _count(value, default=None):
    """``value`` if it is a count (an int, not a bool, 0 to 2**63 - 1), else ``default``."""
    ok = isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= m.INT64_MAX
    return value if ok else default


def _name_of(value) -> str | None:
    """``value`` if it is a name as the wire's are (:func:`tubempc.wire.messages.check_name`)."""
    try:
        return m.check_name(value, "name", reserved=False)
    except MessageError:
        return None

if TYPE_CHECKING:  # (the robot's, for the annotations of RunLog.scenario and .run_arrays only)
    from ..robot.metrics import RunArrays
    from ..scenario import Scenario

__all__ = [
    "RobotLog",
    "RunLog",
    "RunReport",
    "load",
    "topic_matches",
    "percentiles",
    "padded_rows",
    "check_recording",
    "publisher_streams",
    "MCAP_MAGIC",
]


_DIAG_ARRAYS = ("tube_support", "tightened_x_b", "tightened_u_b", "nominal_state")


@dataclass
class RobotLog:
    """One robot's recorded messages, ordered by step, and arrays built from them.

    states, commands, diags : lists of messages (states include the final "done" state).
    run : the run nonce of the verified announcement (``""``: unknown, a version 1 recording).

    The truth is the plant's: with ``run`` known, only the states of that run count, and the
    command of a step is the one the plant says it applied (``State.applied`` of the next
    state, :func:`tubempc.wire.messages.command_digest`); every other command is not applied
    (:meth:`not_applied`), whatever the controller or anyone else published. A version 1
    recording has no such record: the first command of each step is taken.
    """

    robot: str
    states: list = field(default_factory=list)
    commands: list = field(default_factory=list)
    diags: list = field(default_factory=list)
    state_log_ns: list = field(default_factory=list)
    command_log_ns: list = field(default_factory=list)
    run: str = ""
    max_k: int | None = None
    """The last step the run can be at (the controller's own bound, when the run is known):
    a state beyond it is no step of the run."""
    _applied: tuple | None = field(default=None, repr=False, compare=False)
    """``(what it was found of, what it found)`` of :meth:`applied` (its run, bound and
    lists): every array of the robot asks it, and it digests every command."""

    def run_states(self) -> dict[int, m.State]:
        """The states of this run by step (the first of each step; with ``run`` known, only
        those carrying its nonce; with ``max_k``, none beyond it)."""
        st: dict[int, m.State] = {}
        for s in self.states:
            if (not self.run or s.run == self.run) and (self.max_k is None or s.k <= self.max_k):
                st.setdefault(s.k, s)
        return st

    def foreign_states(self) -> int:
        """States on this robot's key that are not of this run (another nonce)."""
        return sum(1 for s in self.states if self.run and s.run != self.run)

    def applied(self) -> dict[int, m.Command | None] | None:
        """Step → the command the plant applied at it (``None``: applied, but not in the
        recording), for the steps whose next state says a command was applied; ``None`` for a
        recording without the plant's record (version 1)."""
        if not self.run:
            return None
        # (the same answer while the run, its bound and the lists are the same: read only)
        of = (self.run, self.max_k, id(self.states), len(self.states), id(self.commands),
              len(self.commands))  # fmt: skip
        if self._applied is not None and self._applied[0] == of:
            return self._applied[1]
        by_digest: dict[str, m.Command] = {}
        for c in self.commands:
            by_digest.setdefault(m.command_digest(c), c)
        out: dict[int, m.Command | None] = {}
        for k, s in self.run_states().items():
            if s.applied and k >= 1:
                out[k - 1] = by_digest.get(s.applied)
        self._applied = (of, out)
        return out

    def not_applied(self) -> list[m.Command]:
        """The recorded commands the plant did not apply (refused, late, duplicated, forged,
        of another run); empty for a version 1 recording (unknown)."""
        applied = self.applied()
        if applied is None:
            return []
        ids = {id(c) for c in applied.values() if c is not None}
        return [c for c in self.commands if id(c) not in ids]

    def _sorted_commands(self) -> list:
        applied = self.applied()
        if applied is not None:
            return [applied[k] for k in sorted(applied) if applied[k] is not None]
        seen: dict[int, m.Command] = {}
        for c in self.commands:
            seen.setdefault(c.k, c)  # version 1: the first answer to a step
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
        return np.array([qp_name(by_k.get(k, "none")) for k in self.k], dtype=str)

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
        """State published → its command, per answered step [ms] (:meth:`loop_latency_by_step`)."""
        return self.loop_latency_by_step()[1]

    @property
    def loop_latency_source(self) -> str:
        """Whose clock times the loop: ``"plant"`` when the plant stamps the arrival of the
        commands it applies (``State.applied_ns``), else ``"recorder"``."""
        return _latency_clock(self.run_states())

    def loop_latency_by_step(self) -> tuple[np.ndarray, np.ndarray]:
        """``(k, latency_ms)`` per answered step: from the plant publishing the state of step
        k to the command it applied at k reaching it — both by the plant's clock, wherever
        the recording was made (the next state's ``applied_ns``) — or, for a plant that does
        not stamp, to the recorder receiving each command answering a recorded state."""
        states = self.run_states()
        if _latency_clock(states) == "plant":
            pairs = [(k, (_arrival(nxt) - s.stamp_ns) * 1e-6) for k, s in sorted(states.items())
                     if (nxt := states.get(k + 1)) is not None and nxt.applied
                     and _arrival(nxt)]  # fmt: skip
        else:
            st: dict[int, int] = {}
            for s in self.states:
                st.setdefault(s.k, s.stamp_ns)
            pairs = [(c.k, (t - st[c.k]) * 1e-6)
                     for c, t in zip(self.commands, self.command_log_ns) if c.k in st]  # fmt: skip
        if not pairs:
            return np.zeros(0, int), np.zeros(0, float)
        k, ms = zip(*pairs)
        return np.array(k, int), np.array(ms, float)

    # Arrays for figures and tables -------------------------------------------------------
    def _state_by_k(self) -> dict:
        return self.run_states()

    def _diag_by_k(self) -> dict:
        by_k: dict[int, m.Diagnostics] = {}
        for d in self.diags:
            by_k.setdefault(d.k, d)
        return by_k

    @property
    def t(self) -> np.ndarray:
        """(T,) time [s] of each commanded step (its state's ``t``; NaN if the state is lost)."""
        st = self._state_by_k()
        return np.array([st[k].t if k in st else np.nan for k in self.k], float)

    @property
    def state_k(self) -> np.ndarray:
        """(S,) steps of the recorded states, sorted (the final "done" state included)."""
        return np.array(sorted(self._state_by_k()), int)

    @property
    def state_t(self) -> np.ndarray:
        """(S,) times [s] of the recorded states, by step."""
        st = self._state_by_k()
        return np.array([st[k].t for k in sorted(st)], float)

    @property
    def V_applied(self) -> np.ndarray:
        """(S, 2) set-points the plant applied in the step before each state [m/s]."""
        st = self._state_by_k()
        return np.array([st[k].V_applied for k in sorted(st)], float).reshape(-1, 2)

    def diag_field(self, name: str) -> np.ndarray:
        """A Diagnostics field per commanded step: ``(T,)`` for scalars, ``(T, p)`` for arrays
        (padded to the longest with NaN); NaN where the step's Diagnostics is missing."""
        by_k = self._diag_by_k()
        rows = [getattr(by_k[k], name) if k in by_k else None for k in self.k]
        if name in ("qp_status", "fallback"):
            return np.array(["" if r is None else r for r in rows], dtype=str)
        if name in _DIAG_ARRAYS:
            return padded_rows(rows)
        return np.array([np.nan if r is None else float(r) for r in rows], float)

    def unanswered_steps(self) -> list[int]:
        """Steps whose state was recorded but no command for it was (status not "done")."""
        answered = {c.k for c in self.commands}
        return [k for k, s in sorted(self._state_by_k().items()) if s.status != "done"
                and k not in answered]  # fmt: skip

    def infeasible_steps(self) -> list[int]:
        """Steps whose QP status is neither "solved" nor absent."""
        return [int(k) for k, q in zip(self.k, self.qp_status) if q not in ("", "solved")]

    def fallback_steps(self) -> dict[int, str]:
        """Steps whose command status is not "ok": step → the fallback used."""
        return {int(k): str(s) for k, s in zip(self.k, self.status) if s != "ok"}

    def safe_stop_steps(self) -> list[int]:
        """Steps at whose start the plant reported ``safe_stop`` in its state."""
        return [k for k, s in sorted(self._state_by_k().items()) if s.status == "safe_stop"]


def padded_rows(values: list) -> np.ndarray:
    """``(T, width)`` of per-step arrays, as wide as the widest (``None`` or shorter: padded
    with NaN; none at all: width 0)."""
    width = max((np.size(v) for v in values if v is not None), default=0)
    out = np.full((len(values), width), np.nan)
    for i, v in enumerate(values):
        if v is not None:
            out[i, : np.size(v)] = v
    return out


def percentiles(x) -> dict:
    """``{"n", "p50", "p99", "max", "mean"}`` of a sample (zeros for an empty one)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0, "p50": 0.0, "p99": 0.0, "max": 0.0, "mean": 0.0}
    return {
        "n": int(x.size),
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
        "mean": float(x.mean()),
    }


def _argmax_step(k: np.ndarray, values: np.ndarray) -> int | None:
    return int(k[int(np.argmax(values))]) if values.size else None


def topic_matches(topic: str, patterns) -> bool:
    """Whether ``topic`` matches any of ``patterns`` (Zenoh-style key expressions,
    :func:`tubempc.wire.keys.matches`). No pattern (``None`` or empty) matches every topic."""
    if not patterns:
        return True
    if isinstance(patterns, str):
        patterns = [patterns]
    return any(keys.matches(topic, p) for p in patterns)


def qp_name(status: str) -> str:
    """A diagnostics' QP status as the metrics name it (``""`` for none)."""
    return "" if status in ("none", "") else status


# The ReadReport errors of a file whose writer stopped without finishing it (a SIGKILL, a power
# cut): it ends before its footer, at a record boundary or inside the last record.
_CUT_ERRORS = ("file ends before its footer", "truncated: ")


def _cut_short(rep: ReadReport) -> bool:
    """Whether ``rep`` is of a file that was cut short (its writer killed), not damaged."""
    return not rep.complete and any((rep.error or "").startswith(e) for e in _CUT_ERRORS)


def _signatures(reports: Sequence[ReadReport]) -> dict:
    """What the parts' signatures say together: verified if every part is; tampered if one
    is, or if a part is unsigned among signed ones (a part replaced); else unchecked or
    unsigned."""
    sigs = [r.signature for r in reports]
    if len(sigs) == 1:
        return dict(sigs[0])
    name = [Path(r.path).name for r in reports]
    status = [s["status"] for s in sigs]
    out = {"records": sum(s["records"] for s in sigs),
           "uncovered": sum(s["uncovered"] for s in sigs),
           "key_id": next((s["key_id"] for s in sigs if s["key_id"]), None),
           "signatures": sum(s["signatures"] for s in sigs), "at": None}  # fmt: skip
    if "tampered" in status:
        i = status.index("tampered")
        out.update(status="tampered", at=f"{name[i]}: {sigs[i]['at']}")
    elif "unsigned" in status and len(set(status)) > 1:
        i = status.index("unsigned")
        out.update(status="tampered", at=f"{name[i]}: an unsigned part among signed ones")
    elif set(status) == {"verified"}:
        out["status"] = "verified"
    else:
        out["status"] = "unchecked" if "unchecked" in status else "unsigned"
    v = signing.Verification(**{k: out[k] for k in ("status", "at", "records", "uncovered",
                                                   "key_id", "signatures")})  # fmt: skip
    return v.to_dict()


@dataclass
class RunReport(ReadReport):
    """The :class:`ReadReport` of a whole run, read from one or more parts (files).

    ``parts`` holds the report of each part, in order. The counts (``messages``, ``channels``,
    ``file_bytes``, ``good_bytes``, ``invalid``, ``decode_errors``, ``orphans``,
    ``expected_messages`` when every part has it) are sums over the parts, the log-time span
    covers them all, ``metadata`` is the first part's (with names only later parts carry), and
    ``path`` is the first part's. ``complete``: every part is complete, except that a part
    before the last may be cut short (its recorder was killed and a restarted one continued in
    the next part: the loss is bounded by its flush interval); ``error`` lists what made the
    run incomplete (``None`` if it is complete). For one part every field is that part's.
    """

    parts: list = field(default_factory=list)

    @classmethod
    def from_parts(cls, reports: Sequence[ReadReport]) -> RunReport:
        if not reports:
            raise RecordingError("a run needs at least one recording part")
        first, last = reports[0], len(reports) - 1
        channels: dict[str, int] = {}
        metadata = {name: dict(v) for name, v in first.metadata.items()}
        for rep in reports:
            for topic, n in rep.channels.items():
                channels[topic] = channels.get(topic, 0) + n
            for name, v in rep.metadata.items():
                metadata.setdefault(name, dict(v))
        errors = []
        for i, rep in enumerate(reports):
            if rep.complete or (i < last and _cut_short(rep)):
                continue
            reason = rep.error or "incomplete"
            errors.append(reason if len(reports) == 1 else f"{Path(rep.path).name}: {reason}")
        firsts = [r.first_log_time_ns for r in reports if r.first_log_time_ns is not None]
        lasts = [r.last_log_time_ns for r in reports if r.last_log_time_ns is not None]
        flush = [r.flush_interval_s for r in reports if r.flush_interval_s is not None]
        expected = [r.expected_messages for r in reports]
        return cls(
            path=first.path,
            complete=not errors,
            messages=sum(r.messages for r in reports),
            channels=channels,
            error="; ".join(errors) if errors else None,
            file_bytes=sum(r.file_bytes for r in reports),
            good_bytes=sum(r.good_bytes for r in reports),
            first_log_time_ns=min(firsts) if firsts else None,
            last_log_time_ns=max(lasts) if lasts else None,
            metadata=metadata,
            flush_interval_s=max(flush) if flush else None,
            expected_messages=None if None in expected else sum(expected),
            invalid=sum(r.invalid for r in reports),
            decode_errors=sum(r.decode_errors for r in reports),
            orphans=sum(r.orphans for r in reports),
            signature=_signatures(reports),
            parts=list(reports),
        )

    @property
    def paths(self) -> list[str]:
        return [r.path for r in self.parts]

    @property
    def incomplete_parts(self) -> list[str]:
        """Paths of the parts that are not complete (cut short or damaged)."""
        return [r.path for r in self.parts if not r.complete]

    @property
    def all_parts_complete(self) -> bool:
        return all(r.complete for r in self.parts)

    def summary(self) -> str:
        if len(self.parts) <= 1:
            return super().summary()
        state = "complete" if self.complete else "INCOMPLETE"
        text = f"{len(self.parts)} parts: {state}, {self.messages} messages"
        text += f" on {len(self.channels)} channels"
        return text + "".join(f"; {r.summary()}" for r in self.parts)

    def to_dict(self) -> dict:
        out = super().to_dict()
        out["parts"] = [r.to_dict() for r in self.parts]
        return out


@dataclass
class RunLog:
    """A whole recorded run."""

    path: str
    report: ReadReport
    spec: RunSpec | None
    """What the run was (its kind's :class:`~tubempc.loop.spec.RunSpec`), from its verified
    announcement or assumed (:meth:`assume`); ``None`` when the record does not say."""
    run_info: m.RunInfo | None
    robots: dict[str, RobotLog]
    events: list
    controller: str
    horizon: int
    counts: dict
    event_log_ns: list = field(default_factory=list)
    design_infos: list = field(default_factory=list)
    paths: list = field(default_factory=list)
    run_infos: list = field(default_factory=list)
    publishers: dict = field(default_factory=dict)
    foreign_agents: dict = field(default_factory=dict)
    """Ids that messages named but the run's announcement does not (id → messages): no agent
    of the run, reported in :meth:`summary`'s ``integrity``, never analysed."""
    @property
    def described(self) -> bool:
        """Does the record say what the run was? Metrics need it."""
        return self.spec is not None

    @property
    def scenario(self) -> Scenario | None:
        """The robot's scenario, for a robot's run (else ``None``)."""
        return getattr(self.spec, "scenario", None)

    @scenario.setter
    def scenario(self, scenario: Scenario | None) -> None:
        self.spec = None if scenario is None else kinds.as_spec(scenario)

    @property
    def system(self) -> System | None:
        """The system of any system's run (else ``None``)."""
        return getattr(self.spec, "system", None)

    @property
    def seed(self) -> int:
        """The disturbance seed the run's announcement names (0 if none)."""
        return int(getattr(self.spec, "seed", 0))

    def assume_system(self, system: System, seed: int = 0) -> list[str]:
        """:meth:`assume` a run of ``system`` with disturbance ``seed``."""
        return self.assume(kinds.named("system")(system, seed=seed))

    def assume(self, spec: RunSpec) -> list[str]:
        """Read a recording without a run announcement (a plant of one's own publishes no
        RunInfo) as a run of ``spec``: its metrics, figures and report then work as for an
        announced run. Each agent's run is the nonce its states carry if they all carry one
        and the same (the plant's record of the command it applied is then used); returns the
        agents for which they do not (no nonce, or several runs on one key: their commands'
        own account is used instead). A recording that announces its run is left as it is."""
        if self.described:
            return []
        self.spec = spec
        unsure = []
        _bound_steps(self.robots, spec)
        for name, r in self.robots.items():
            nonces = {s.run for s in r.states}
            if r.run or (len(nonces) == 1 and "" not in nonces):
                r.run = r.run or nonces.pop()
            else:
                unsure.append(name)
        return unsure

    def recorded_run(self, agent: str):
        """One agent's run from the plant's record, as the run's kind gives it in process
        too (:meth:`~tubempc.loop.spec.RunSpec.recorded_run`: a robot's
        :class:`~tubempc.sim.SimResult`, a system's :class:`~tubempc.systems.SystemRun`)."""
        if self.spec is None:
            raise RecordingError("the recording has no run info: what it ran is unknown")
        return self.spec.recorded_run(self, agent)

    def system_run(self, agent: str) -> SystemRun:
        """Deprecated: :meth:`recorded_run` (a system's run)."""
        warnings.warn("RunLog.system_run is deprecated: use RunLog.recorded_run",
                      DeprecationWarning, stacklevel=2)  # fmt: skip
        if self.system is None:
            raise RecordingError("not a system's recording (no system in its run info)")
        return self.recorded_run(agent)

    def run_info_conflicts(self) -> list[m.RunInfo]:
        """Every recorded RunInfo that differs from the verified one (a second announcement
        is an event of the record, never a replacement)."""
        return [ri for ri in self.run_infos if self.run_info is not None and ri != self.run_info]

    def multiple_publishers(self) -> dict[str, int]:
        """Topics that should have one publisher but whose messages come from several at once
        (overlapping sequence streams, :func:`publisher_streams`): topic → how many."""
        return {t: n for t, n in sorted(self.publishers.items()) if n > 1}

    def run_arrays(self, robot: str) -> RunArrays:
        """Deprecated: :meth:`recorded_run` (a robot's run, or the commands' own account of a
        recording that does not say what it ran: the kind's, or the fallback kind's,
        ``metric_arrays``)."""
        warnings.warn("RunLog.run_arrays is deprecated: use RunLog.recorded_run(robot)"
                      ".run_arrays()",
                      DeprecationWarning, stacklevel=2)  # fmt: skip
        spec = self.spec if self.spec is not None else kinds.fallback()
        arrays = getattr(spec, "metric_arrays", None)
        if arrays is None:
            raise RecordingError(f"a {spec.noun}'s run has no metrics' arrays: use "
                                 "RunLog.recorded_run")  # fmt: skip
        return arrays(self, robot)

    def agreement(self, agent: str) -> dict | None:
        """Do the controller's own account and the plant's states agree, for one agent
        (:meth:`~tubempc.loop.spec.RunSpec.agreement`, ``docs/analysis.md``)? ``None`` when
        there is nothing to compare."""
        return None if self.spec is None else self.spec.agreement(self, agent)

    def agreement_summary(self) -> dict:
        """:meth:`agreement` over every agent, with a line for a person."""
        per = {r: a for r in sorted(self.robots) if (a := self.agreement(r)) is not None}
        if not per:
            return {"checked": 0, "disagree": 0, "max_diff": None, "agrees": None,
                    "text": "nothing to compare"}  # fmt: skip
        checked = sum(a["checked"] for a in per.values())
        bad = {r: a for r, a in per.items() if a["disagree"]}
        worst = max(a["max_diff"] for a in per.values())
        if not bad:
            text = f"yes: {checked} steps"
        else:
            r, a = next(iter(bad.items()))
            text = (f"NO: {sum(a['disagree'] for a in bad.values())} of {checked} steps differ, "
                    f"by up to {worst:.3g} (first: {r} at k {a['first_k']})")
        return {"checked": checked, "disagree": sum(a["disagree"] for a in bad.values()),
                "max_diff": worst, "agrees": not bad, "text": text}  # fmt: skip

    def robot_metrics(self, robot: str) -> dict:
        """The metrics of one agent, as its run's kind computes them from the plant's record
        (:meth:`~tubempc.loop.spec.RunSpec.recording_metrics`)."""
        if self.spec is None:
            raise RecordingError("the recording has no run info: what it ran is unknown")
        return self.spec.recording_metrics(self, robot)

    def metrics(self) -> dict:
        """For one robot the keys of ``simulate --json``; for several a ``robots`` map."""
        names = sorted(self.robots)
        if len(names) == 1:
            return self.robot_metrics(names[0])
        return {"robots": {r: self.robot_metrics(r) for r in names}}

    # What ``tubempc analyze`` reports ------------------------------------------------------
    @property
    def t0_ns(self) -> int:
        """Log time of the first message [ns] (0 for an empty recording)."""
        return int(self.report.first_log_time_ns or 0)

    @property
    def duration_s(self) -> float:
        """Log time spanned by the messages read [s]."""
        rep = self.report
        if rep.first_log_time_ns is None or rep.last_log_time_ns is None:
            return 0.0
        return (rep.last_log_time_ns - rep.first_log_time_ns) * 1e-9

    @property
    def design_hash(self) -> str:
        for r in self.robots.values():
            for c in r.commands:
                if c.design_hash:
                    return c.design_hash
        return self.design_infos[0].design_hash if self.design_infos else ""

    def event_rows(self) -> list[dict]:
        """Every event: ``t_s`` (log time since the first message), service, kind, text."""
        t0 = self.t0_ns
        return [
            {"t_s": (t - t0) * 1e-9, "service": e.service, "kind": e.kind, "text": e.text}
            for e, t in zip(self.events, self.event_log_ns or [t0] * len(self.events))
        ]

    def plant_stats(self) -> dict | None:
        """The plant's closing statistics (its "finished" event), if recorded."""
        for e in reversed(self.events):
            if e.service.startswith("plant") and e.kind == "finished":
                value = event_json(e.text)  # (the plant writes JSON)
                if value is None:
                    try:  # (a Python literal: what older plants wrote)
                        value = ast.literal_eval(e.text)
                    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
                        return None
                return value if isinstance(value, dict) else None
        return None

    def coverage(self) -> dict:
        """Can this record vouch for the run? Only if it holds every state of the plant's
        run: per announced agent, every step from 0 to the plant's last (its closing
        statistics), in a file read whole. A recorder far from the plant misses what a cut
        link kept from it (the states reach nobody meanwhile), and a recording can be
        complete as a file and still not hold the run: then ``vouches`` is False and
        ``text`` names what is missing ("44 states of r0 missing between k 37 and 80").
        ``missing``: ``{"agent", "states", "from_k", "to_k"}`` per hole; ``reasons``: why
        the record cannot vouch for the run besides its holes."""
        plant = self.plant_stats() or {}
        last = _count(plant.get("steps"))
        reasons = []
        if not self.report.complete:
            reasons.append("the file is damaged or cut short")
        if self.run_info is None:
            reasons.append("no run announcement: which agents and steps the run had is unknown")
        if last is None:
            reasons.append("no closing statistics of the plant: the run's end is not in the "
                           "record")  # fmt: skip
        agents = list(self.run_info.robots) if self.run_info is not None else list(self.robots)
        missing = []
        for agent in sorted(agents, key=keys.robot_order):
            log = self.robots.get(agent)
            have = sorted(log.run_states()) if log is not None else []
            end = last if last is not None else (have[-1] if have else -1)
            missing += [{"agent": agent, "states": hi - lo + 1, "from_k": lo, "to_k": hi}
                        for lo, hi in _holes(have, end)]  # fmt: skip
        said = [f"{h['states']} state{'s' if h['states'] != 1 else ''} of {h['agent']} missing "
                + (f"at k {h['from_k']}" if h["from_k"] == h["to_k"]
                   else f"between k {h['from_k']} and {h['to_k']}")
                for h in missing[:5]]  # fmt: skip
        if len(missing) > 5:
            said.append(f"and {len(missing) - 5} more hole(s)")
        vouches = not missing and not reasons
        if vouches:
            text = f"every step of every agent (k 0 to {last})"
        else:
            text = "incomplete: " + "; ".join(said + reasons)
        return {"vouches": vouches, "last_k": last, "missing": missing,
                "missing_states": sum(h["states"] for h in missing), "reasons": reasons,
                "text": text}  # fmt: skip

    def recording_summary(self) -> dict:
        """Completeness of the file: what was read and, for a damaged file, what was lost."""
        rep = self.report
        writer = rep.metadata.get("tubempc.recording", {}).get("writer", "")
        return {
            "path": self.path,
            "complete": rep.complete,
            "messages": rep.messages,
            "expected_messages": rep.expected_messages,
            "error": rep.error,
            "file_bytes": rep.file_bytes,
            "good_bytes": rep.good_bytes,
            "trailing_bytes": rep.trailing_bytes,
            "loss_bound_s": rep.loss_bound_s,
            "duration_s": self.duration_s,
            "invalid": rep.invalid,
            "decode_errors": rep.decode_errors,
            "orphans": rep.orphans,
            "writer": writer or "unknown (not written by tubempc)",
            "signature": rep.signature,
            "text": rep.summary(),
            **({"parts": [_part_summary(r) for r in rep.parts]} if len(self.paths) > 1 else {}),
        }

    def robot_summary(self, robot: str) -> dict:
        """Latency, compute time, gaps and the steps that did not go as planned, of one robot."""
        r = self.robots[robot]
        latency_k, latency_ms = r.loop_latency_by_step()
        return {
            "steps": int(len(r.k)),
            "states": len(r.states),
            "commands": len(r.commands),
            "duplicate_commands": len(r.commands) - len(r.k),
            "commands_not_applied": len(r.not_applied()),
            "not_applied_steps": sorted({c.k for c in r.not_applied()}),
            "applied_not_recorded": sum(1 for c in (r.applied() or {}).values() if c is None),
            "foreign_states": r.foreign_states(),
            "diagnostics": len(r.diags),
            "loop_latency_ms": percentiles(latency_ms),
            "loop_latency_clock": r.loop_latency_source,
            "loop_latency_max_step": _argmax_step(latency_k, latency_ms),
            "compute_time_ms": {
                "step": percentiles(r.step_time_s * 1e3),
                "qp": percentiles(r.diag_field("qp_time_ms")),
                "tube": percentiles(r.diag_field("tube_time_ms")),
            },
            "qp_iterations": percentiles(r.diag_field("qp_iterations")),
            "seq_gaps": r.seq_gaps(),
            "infeasible_steps": r.infeasible_steps(),
            "fallback_steps": {str(k): v for k, v in r.fallback_steps().items()},
            "unanswered_steps": r.unanswered_steps(),
            "safe_stop_steps": r.safe_stop_steps(),
        }

    def event_summary(self) -> dict:
        kinds: dict[str, int] = {}
        for e in self.events:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        plant = self.plant_stats() or {}
        # A plant that left after it announced its end was not lost: only the losses before
        # the plant's "finished" (or "stopped") are counted as such.
        ended = min((e.stamp_ns for e in self.events
                     if e.service == "plant" and e.kind in ("finished", "stopped")),
                    default=None)  # fmt: skip
        lost = [e for e in self.events if e.kind == "peer_lost"]
        during = sum(1 for e in lost if ended is None or e.stamp_ns < ended)
        return {
            "counts": dict(sorted(kinds.items())),
            "restarts": kinds.get("restart", 0),
            "services_died": kinds.get("service_died", 0),
            "safe_stops": _count(plant.get("safe_stops"), kinds.get("safe_stop", 0)),
            "errors": kinds.get("error", 0),
            "peers_lost": during,
            "peers_left_after_end": len(lost) - during,
            "plant": plant or None,
            "list": self.event_rows(),
        }

    def summary(self) -> dict:
        """Everything ``tubempc analyze --json`` prints (JSON-able).

        ``metrics`` is :meth:`metrics` (``None`` when the recording has no run info, hence no
        scenario); ``per_robot`` holds :meth:`robot_summary`; ``channels`` the message count
        per topic; ``events`` :meth:`event_summary`; ``recording`` :meth:`recording_summary`
        (the file); ``coverage`` :meth:`coverage` (whether it holds the whole run).
        """
        names = sorted(self.robots)
        info = self.run_info
        return {
            "recording": self.recording_summary(),
            "run": {
                "kind": self.spec.kind if self.spec is not None else None,
                "noun": self.spec.noun if self.spec is not None else "scenario",
                "name": self.spec.name if self.spec is not None else None,
                "scenario": self.scenario.name if self.scenario is not None else None,
                "system": self.system.name if self.system is not None else None,
                "controller": self.controller,
                "horizon": self.horizon,
                "clock": info.clock if info is not None else None,
                "robots": list(info.robots) if info is not None else names,
                "design_hash": self.design_hash,
            },
            "metrics": self.metrics() if self.described else None,
            "coverage": self.coverage(),
            "per_robot": {r: self.robot_summary(r) for r in names},
            "channels": dict(sorted(self.report.channels.items())),
            "events": self.event_summary(),
            "integrity": {
                "run": info.run if info is not None else "",
                "run_info_conflicts": len(self.run_info_conflicts()),
                "multiple_publishers": self.multiple_publishers(),
                "commands_not_applied": sum(len(r.not_applied()) for r in self.robots.values()),
                "agreement": self.agreement_summary(),
                "foreign_agents": {
                    "ids": len(self.foreign_agents),
                    "messages": sum(self.foreign_agents.values()),
                    "first": sorted(self.foreign_agents, key=keys.robot_order)[:20],
                },
            },
        }


def _arrival(state) -> int:
    """The plant's stamp of the applied command's arrival (0: none; a kind's own state type
    may not have the field)."""
    return getattr(state, "arrival_ns", 0)


def _latency_clock(states: dict) -> str:
    """``"plant"`` if any of the run's states stamps its applied command's arrival."""
    return "plant" if any(_arrival(s) for s in states.values()) else "recorder"


def _holes(have: list[int], end: int) -> list[tuple[int, int]]:
    """The ranges ``(lo, hi)`` of ``0..end`` that the sorted steps ``have`` leave out."""
    out, expect = [], 0
    for k in have:
        if k > end:
            break
        if k > expect:
            out.append((expect, k - 1))
        expect = max(expect, k + 1)
    if end >= expect:
        out.append((expect, end))
    return out


def _part_summary(rep: ReadReport) -> dict:
    return {
        "path": rep.path,
        "complete": rep.complete,
        "messages": rep.messages,
        "error": rep.error,
        "loss_bound_s": rep.loss_bound_s,
    }


def load(path: str | os.PathLike | Sequence[str | os.PathLike],
         key: bytes | None = None) -> RunLog:  # fmt: skip
    """Read the recording at ``path`` (finished, unfinished or truncated).

    ``path`` may also be a sequence of paths: the parts of one run, in order (``run.mcap``,
    ``run-0001.mcap``... of a restarted or rotating recorder). Their messages are taken in
    part order as if they were one file; ``report`` is the :class:`RunReport` of the whole.
    ``key``: the run's signing key, to check the recording's signatures
    (``report.signature``, :mod:`tubempc.wire.signing`).
    """
    if isinstance(path, (str, os.PathLike)):
        paths = [path]
    else:
        paths = list(path)
        if not paths:
            raise RecordingError("no recording parts given")
    robots: dict[str, RobotLog] = {}
    events = []
    event_log_ns: list[int] = []
    design_infos: list = []
    run_infos: list[m.RunInfo] = []
    streams: dict[str, list] = {}  # topic -> (log_ns, seq, stamp_ns) of one-publisher keys
    counts: dict[str, int] = {}
    controller, horizon = "unknown", 0
    reports: list[ReadReport] = []
    kinds.load()  # every kind's messages known before any is read
    roles = {cls: role for role, classes in m.AGENT_TYPES.items() for cls in classes}
    for part in paths:
        it = read_decoded(part, key)
        for topic, log_ns, _pub_ns, msg in it:
            kind = type(msg).__name__
            counts[kind] = counts.get(kind, 0) + 1
            streams.setdefault(topic, []).append((log_ns, msg.seq, _fingerprint(msg)))
            role = roles.get(type(msg))
            if role is not None:  # a per-agent message: of any kind, by its role
                r = robots.setdefault(msg.robot, RobotLog(msg.robot))
                if role == "state":
                    r.states.append(msg)
                    r.state_log_ns.append(log_ns)
                elif role == "cmd":
                    r.commands.append(msg)
                    r.command_log_ns.append(log_ns)
                else:
                    r.diags.append(msg)
            elif isinstance(msg, m.RunInfo):
                run_infos.append(msg)
            elif isinstance(msg, m.DesignInfo):
                design_infos.append(msg)
            elif isinstance(msg, m.Event):
                events.append(msg)
                event_log_ns.append(log_ns)
                if msg.kind == "started" and msg.service.startswith("controller"):
                    # (one statement: taken whole or not at all)
                    info = event_json(msg.text) or {}
                    name = _name_of(info.get("controller", controller))
                    N = _count(info.get("horizon", horizon))
                    if info and name is not None and N is not None:
                        controller, horizon = name, N
        reports.append(it.report)
    run_info = _verified_run_info(run_infos, robots)
    foreign_agents: dict[str, int] = {}
    if run_info is not None and run_info.robots:
        # the run's agents are those its plant announced; messages under any other id are
        # no agent of the run (a made-up id, another run's plant): counted, never analysed
        announced = set(run_info.robots)
        for name in [n for n in robots if n not in announced]:
            r = robots.pop(name)
            foreign_agents[name] = len(r.states) + len(r.commands) + len(r.diags)
    for r in robots.values():
        r.run = run_info.run if run_info is not None else ""
    spec = None
    if run_info is not None:
        try:
            spec = kinds.from_run_info(run_info)
        except (TubeMPCError, TypeError, ValueError, KeyError):
            spec = None  # an announcement this version cannot read: metrics need one
    _bound_steps(robots, spec)
    return RunLog(
        path=str(paths[0]),
        report=RunReport.from_parts(reports),
        spec=spec,
        run_info=run_info,
        robots=robots,
        events=events,
        controller=controller,
        horizon=horizon,
        counts=counts,
        event_log_ns=event_log_ns,
        design_infos=design_infos,
        paths=[str(p) for p in paths],
        run_infos=run_infos,
        publishers={t: publisher_streams(v) for t, v in streams.items()},
        foreign_agents=foreign_agents,
    )


AGREEMENT_TOL = 1e-6
"""How far the controller's error of a step may be from the plant's (m, rad): the same
computation on the same numbers gives the same value to ~1e-15."""


def _bound_steps(robots: dict, spec) -> None:
    """Each agent's ``max_k``: the last step its run can be at, the controller's own bound
    (:data:`tubempc.loop.progress.EXTRA_STEPS_FACTOR` times the run's steps)."""
    if spec is None:
        return
    for r in robots.values():
        r.max_k = EXTRA_STEPS_FACTOR * (spec.steps + 1)


def _fingerprint(msg: m.Message) -> bytes:
    return m.encode(msg)


def _verified_run_info(run_infos: list, robots: dict) -> m.RunInfo | None:
    """The run's announcement: the RunInfo whose nonce the plant's states carry (the most
    frequent nonce among them); without nonces (version 1), the first one recorded."""
    if not run_infos:
        return None
    nonces: dict[str, int] = {}
    for r in robots.values():
        for s in r.states:
            if s.run:
                nonces[s.run] = nonces.get(s.run, 0) + 1
    for nonce in sorted(nonces, key=lambda n: -nonces[n]):
        for ri in run_infos:
            if ri.run == nonce:
                return ri
    return run_infos[0]


def publisher_streams(messages: Sequence[tuple]) -> int:
    """How many publishers sent ``(log_ns, seq, fingerprint)`` on one topic at once, as far as
    the record shows: each publisher numbers its messages ``0, 1, 2, ...``; a message joins the
    stream it continues (a higher ``seq``, or one it lacks); an exact duplicate is no new
    publisher; a publisher that starts again at a lower ``seq`` after another's last message
    (a restarted service) is a successor, not a second one. Returns the most streams alive at
    one time (1 for a single publisher, 0 for no message)."""
    open_streams: list[dict] = []  # {"seqs": {seq: fingerprint}, "last": seq, "t0", "t1"}
    for log_ns, seq, fp in sorted(messages, key=lambda x: x[0]):
        home = None
        for s in open_streams:
            if s["seqs"].get(seq) == fp:  # a duplicate
                home = s
                break
        if home is None:
            fits = [s for s in open_streams if seq > s["last"] or seq not in s["seqs"]]
            fits = [s for s in fits if seq > s["last"]] or [
                s for s in fits if s["t0"] <= log_ns and min(s["seqs"]) < seq < s["last"]
            ]
            home = max(fits, key=lambda s: s["last"]) if fits else None
        if home is None:
            home = {"seqs": {}, "last": -1, "t0": log_ns, "t1": log_ns}
            open_streams.append(home)
        home["seqs"].setdefault(seq, fp)
        home["last"] = max(home["last"], seq)
        home["t1"] = log_ns
    # most streams alive at once (a successor starts after its predecessor's last message)
    events = sorted([(s["t0"], 1) for s in open_streams] + [(s["t1"], -1) for s in open_streams],
                    key=lambda x: (x[0], -x[1]))  # fmt: skip
    alive = best = 0
    for _, d in events:
        alive += d
        best = max(best, alive)
    return best


MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_recording(path: str | Path) -> Path:
    """``path`` if it is a file that starts like an MCAP file; :class:`RecordingError` (with a
    message for a person) if it is missing, unreadable, empty or not MCAP."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"no such file: {path}")
    if not path.is_file():
        raise RecordingError(f"not a file: {path}")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from exc
    if not head:
        raise RecordingError(f"{path} is empty: not an MCAP recording")
    if head == MCAP_MAGIC[: len(head)] and len(head) < len(MCAP_MAGIC):
        raise RecordingError(f"{path} is {len(head)} bytes long: too short for an MCAP recording")
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path} is not an MCAP file (it does not start with the MCAP magic)")
    return path
