"""Every wire message of tubempc, and the one codec that turns them into bytes and back.

The same bytes go to Zenoh and into the MCAP recording. A payload is a msgpack map::

    {"_t": "tubempc.State", "_v": 2, "robot": "r1", "seq": 7, "stamp_ns": ..., ...}

``_t`` is the message's :attr:`SCHEMA` name, ``_v`` the :data:`SCHEMA_VERSION`; arrays travel as
lists of floats. Each message is declared once, as a :class:`msgspec.Struct` whose field types
carry their constraints (type, length, range, pattern): the same declaration serves the codec,
the checks and the JSON Schema (:func:`schema_json`). :func:`decode` trusts nothing: any process
on the bus may send any bytes on any key, so every field is checked in the one pass that decodes
it, and every failure raises one :class:`~tubempc.errors.MessageError` whose ``field`` names the
offending field (its message says where, e.g. ``at $.pose[1]``). Constructing a message in
process runs the same checks (the fields are encoded and decoded once), so an invalid message
cannot exist. A NaN or an infinity fails every bound, so no float field takes one.

In memory an array field is a read-only float64 :class:`numpy.ndarray` (its declared type is
what travels: a list of floats). Times are integer nanoseconds (``stamp_ns``, int64, ``>= 0``);
``seq`` is a per-publisher counter (``0 <= seq < 2**63``). Bools are never accepted where an int
or a float is expected. A map key given twice is refused (msgpack readers differ on which one
wins).
"""

from __future__ import annotations

import hashlib
import math
import re
import threading
from collections.abc import Mapping
from typing import Annotated, Any, ClassVar, Literal, Union, get_args, get_origin

import msgpack
import msgspec
import numpy as np
from msgspec import UNSET, Meta, UnsetType

from ..errors import MessageError

__all__ = [
    "SCHEMA_VERSION",
    "MAX_PAYLOAD_BYTES",
    "MAX_ARRAY_LEN",
    "MAX_TEXT_LEN",
    "ROBOT_ID_PATTERN",
    "RESERVED_NAMES",
    "STATE_STATUSES",
    "Message",
    "floats",
    "State",
    "Command",
    "SystemState",
    "SystemCommand",
    "Diagnostics",
    "DesignInfo",
    "Event",
    "RunInfo",
    "Heartbeat",
    "MESSAGE_TYPES",
    "AGENT_TYPES",
    "register",
    "encode",
    "decode",
    "peek_type",
    "replace",
    "fields",
    "command_digest",
    "with_arrival",
    "OPTIONAL",
    "READABLE_VERSIONS",
    "schema_json",
    "check_name",
]

SCHEMA_VERSION = 2
"""Version of every message layout below; bumped on any incompatible change. Version 2 added
the run nonce (``State.run``, ``Command.run``, ``RunInfo.run``), the plant's record of the
command it applied (``State.applied``), and the generic messages of any system
(:class:`SystemState`, :class:`SystemCommand`; ``Diagnostics.nominal_state`` of any length).
:func:`decode` still reads version 1 payloads (the
fields added since take their defaults), so older recordings stay readable."""

READABLE_VERSIONS = (1, 2)
"""The ``_v`` values :func:`decode` accepts."""

ADDED_IN_V2 = frozenset({"run", "applied", "ref_k", "nominal_plan", "applied_ns"})
"""Fields a version 1 payload does not have."""

OPTIONAL = frozenset({"applied_ns"})
"""Fields added within version 2 that any payload may leave out, and that stay out of the
wire until given (a state without them has the bytes it always had): in process they read as
``UNSET`` until set (:attr:`State.arrival_ns` reads 0 then)."""

MAX_PAYLOAD_BYTES = 1 << 20
"""Largest payload :func:`decode` looks at (1 MiB); larger ones are refused unread."""

MAX_ARRAY_LEN = 4096
"""Longest variable-length array (tube supports, tightened bounds) and longest list."""

MAX_TEXT_LEN = 4096
"""Longest free text (``Event.text``, ``DesignInfo.path``)."""

MAX_TOKEN_LEN = 64
MAX_HASH_LEN = 128
MAX_ROBOTS = 1024
MAX_SCENARIO_BYTES = 64 * 1024
MAX_SCENARIO_DEPTH = 16
MAX_SET_POINT = 100.0  # |V| sanity bound [m/s]
INT64_MAX = 2**63 - 1
MAX_STEP = 2**31 - 1
"""Largest step index ``k`` (68 years at 1 s a step); a run's own bound is tighter
(:mod:`tubempc.loop.admission`)."""
MAX_ABS_VALUE = 1e6
"""Largest magnitude of a pose, an error, an input or a diagnostic array element (1000 km, 10⁶
rad): far outside what any tubempc system allows, so that a value up to 1e308 cannot pollute
the metrics."""
MAX_TIME_S = 1e9
"""Largest step time ``t`` of a State [s] (31 years)."""
MAX_DURATION_MS = 3.6e6
"""Largest reported computation time (step, QP, tube) [ms]: one hour."""
MAX_ITERATIONS = 10**6
"""Largest reported solver iteration count."""

ROBOT_ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
"""Robot ids and service names: one key-expression chunk, no wildcard characters."""

RESERVED_NAMES = frozenset({"design", "events", "run", "alive", "beat"})
"""Second-level key chunks used by tubempc itself (``tubempc/design/...``): not robot ids."""

STATE_STATUSES = ("ok", "safe_stop", "done")

_TOKEN_PATTERN = r"[a-z][a-z0-9_]{0,63}"
_HASH_PATTERN = r"[A-Za-z0-9:._-]{0,128}"
_NAME_RULE = (
    f"must match {ROBOT_ID_PATTERN} and not be reserved ({', '.join(sorted(RESERVED_NAMES))})"
)

_NAME_RE = re.compile(ROBOT_ID_PATTERN)
_TAG = "_t"
_VERSION = "_v"


# --------------------------------------------------------------------------------------------
# Field types: each carries its constraints (checked by msgspec while decoding).
# --------------------------------------------------------------------------------------------


def _ints(lo: int, hi: int, doc: str) -> Any:
    return Annotated[int, Meta(ge=lo, le=hi, description=doc)]


def _floats(lo: float, hi: float, doc: str) -> Any:
    return Annotated[float, Meta(ge=lo, le=hi, description=doc)]


def _array(doc: str, length: int | None = None, lo: float = -MAX_ABS_VALUE,
           hi: float = MAX_ABS_VALUE, *, hi_open: bool = False) -> Any:
    """A list of floats, each in ``[lo, hi]`` (``[lo, hi)`` with ``hi_open``); ``length``
    long, or at most :data:`MAX_ARRAY_LEN`. Held in memory as a read-only float64 array."""
    item = Annotated[float, Meta(ge=lo, lt=hi) if hi_open else Meta(ge=lo, le=hi)]
    size = (
        Meta(min_length=length, max_length=length, description=doc)
        if length is not None
        else Meta(max_length=MAX_ARRAY_LEN, description=doc)
    )
    return Annotated[list[item], size]


_END = r"(?!\n)$"
"""The end of a checked string: ``$`` alone also matches before a final newline (msgspec
searches with Python's ``re``), which let ``"plant\n"`` pass as a service name; the
look-ahead is read the same by JSON Schema's (ECMA-262) patterns."""


def _name(doc: str) -> Any:
    reserved = "|".join(sorted(RESERVED_NAMES))
    return Annotated[str, Meta(pattern=f"^(?!(?:{reserved})$){ROBOT_ID_PATTERN}{_END}",
                               description=doc)]


def _token(doc: str) -> Any:
    return Annotated[str, Meta(pattern=f"^{_TOKEN_PATTERN}{_END}", max_length=MAX_TOKEN_LEN,
                               description=doc)]


def _hash(doc: str) -> Any:
    return Annotated[str, Meta(pattern=f"^{_HASH_PATTERN}{_END}", max_length=MAX_HASH_LEN,
                               description=doc)]


def _text(doc: str) -> Any:
    return Annotated[str, Meta(max_length=MAX_TEXT_LEN, description=doc)]


_Seq = _ints(0, INT64_MAX, "publisher sequence number")
_Stamp = _ints(0, INT64_MAX, "publication time [ns]")
_ARRIVAL = _ints(
    0, INT64_MAX,
    "when the command applied in the last step reached the plant, by its clock [ns]; left "
    "out: not stamped",
)
_Ms = Annotated[float, Meta(ge=0.0, le=MAX_DURATION_MS)]
_Status = Annotated[Literal["ok", "safe_stop", "done"], Meta(description="ok | safe_stop | done")]
_Version = Literal[1, 2]

_DEFAULTS: dict[str, Any] = {
    "run": "",
    "applied": "",
    "ref_k": -1,
    "nominal_plan": (),
    "theta_preview": (),
    "u_applied": (),
    "status": "ok",
}
"""The value of a field declared ``... | UnsetType = UNSET`` when it is left out: in process
always; on the wire where the message's version allows (the fields added in version 2 of a
version 1 payload; the defaulted fields of the generic messages)."""


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


class _Trust(threading.local):
    """Set while :func:`decode` runs msgspec on a thread: the messages it builds skip the
    construction checks (msgspec checked them while decoding)."""

    on = False


_TRUST = _Trust()


class Message(msgspec.Struct, frozen=True, kw_only=True, eq=False, tag_field=_TAG,
              forbid_unknown_fields=True):
    """Base of every wire message: checks on construction and value equality."""

    SCHEMA: ClassVar[str] = ""

    # Set by every message built or read; a payload without it is refused (its absence
    # must be seen: a default would leave room for a key given twice).
    _v: _Version | UnsetType = UNSET

    def __post_init__(self) -> None:
        if not _TRUST.on:
            _construct(self)

    def _check(self) -> None:
        """Checks beyond the field types (none here; :class:`RunInfo` has some)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name in _spec(type(self)).names:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):  # (or a list: arrays=False)
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    def __ne__(self, other: object) -> bool:
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict:
        """The payload map (arrays as lists of floats), tag and version included."""
        return msgspec.msgpack.decode(_ENCODER.encode(self))


class State(Message, tag="tubempc.State", kw_only=True):
    """The plant's state of one robot at step k (published by the plant).

    robot : robot id. seq : publisher counter. stamp_ns : wall time of publication [ns].
    k : step index. t : time of step k [s].
    pose : (3,) measured pose (x, y, θ) [m, m, rad].
    slip_measured : (2,) measured slip (i_R, i_L), each in [0, 1).
    V_applied : (2,) track set-points (V_R, V_L) [m/s] the plant applied in the last step,
        after clipping.
    status : "ok" | "safe_stop" | "done".
    """

    SCHEMA: ClassVar[str] = "tubempc.State"

    robot: _name("robot id")
    seq: _Seq
    stamp_ns: _Stamp
    k: _ints(0, MAX_STEP, "step index")
    t: _floats(0.0, MAX_TIME_S, "time of step k [s]")
    pose: _array("(3,) measured pose (x, y, theta) [m, m, rad]", 3)
    slip_measured: _array("(2,) measured slip (i_R, i_L) in [0, 1)", 2, 0.0, 1.0, hi_open=True)
    V_applied: _array(
        "(2,) set-points (V_R, V_L) applied in the last step, after clipping [m/s]",
        2, -MAX_SET_POINT, MAX_SET_POINT,
    )
    status: _Status
    run: _hash("the run's nonce (RunInfo.run); v2") | UnsetType = UNSET
    applied: _hash(
        "command_digest of the command applied in the last step, '' if none (hold, stop); v2"
    ) | UnsetType = UNSET
    ref_k: _ints(
        -1, MAX_STEP,
        "the reference sample this step tracks (-1: k itself); the plant holds it while the "
        "robot is stopped; v2",
    ) | UnsetType = UNSET
    applied_ns: _ARRIVAL | UnsetType = UNSET

    @property
    def ref_index(self) -> int:
        """The reference sample of this state: ``ref_k``, or ``k`` when ``ref_k`` is -1."""
        return self.k if self.ref_k < 0 else self.ref_k

    @property
    def arrival_ns(self) -> int:
        """When the command applied in the last step reached the plant, by the plant's clock
        [ns]; 0 when the state does not say (none applied, or a plant that does not stamp)."""
        return 0 if self.applied_ns is UNSET else self.applied_ns


class Command(Message, tag="tubempc.Command", kw_only=True):
    """A controller's command for one robot, answering the state of step k.

    V : (2,) requested track set-points (V_R, V_L) [m/s], |V| <= 100 (sanity bound only; the
        plant clips to its own limits). u : (2,) error-system input (u1, u2). e : (3,) tracking
        error (e_x, e_y, e_θ) [m, m, rad]. status : "ok" or the fallback used.
    step_time_ms : controller computation time [ms]. design_hash : content hash of the design
        artefact that produced the command.
    """

    SCHEMA: ClassVar[str] = "tubempc.Command"

    robot: _name("robot id")
    seq: _Seq
    stamp_ns: _Stamp
    k: _ints(0, MAX_STEP, "step index of the state this command answers")
    V: _array("(2,) requested set-points (V_R, V_L) [m/s]", 2, -MAX_SET_POINT, MAX_SET_POINT)
    u: _array("(2,) error-system input (u1, u2)", 2)
    e: _array("(3,) tracking error (e_x, e_y, e_theta) [m, m, rad]", 3)
    status: _token("ok, or the name of the fallback used")
    step_time_ms: Annotated[_Ms, Meta(description="controller step time [ms]")]
    design_hash: _hash("content hash of the design artefact")
    run: _hash("the run nonce of the state answered; v2") | UnsetType = UNSET

    @property
    def input(self) -> np.ndarray:
        """What a plant applies: the set-points ``V``."""
        return self.V


class SystemState(Message, tag="tubempc.SystemState", kw_only=True):
    """The state of one agent of any system at step k (published by its plant).

    robot : the agent's id (a robot, a machine: one key chunk). seq : publisher counter.
    stamp_ns : wall time of publication [ns]. k : step index. t : time of step k [s].
    x : (n,) measured state. theta : (p,) measured scheduling parameter at k.
    theta_preview : (N*p,) the plant's own preview of the parameter over k..k+N-1, row after
        row, or empty: the controller then predicts it as the system says (``schedule`` or
        ``hold``).
    u_applied : (m,) the input the plant applied in the last step (empty before the first).
    status : "ok" | "safe_stop" | "done". run, applied, ref_k : as in :class:`State`.
    On the wire a field with a default may be left out.
    """

    SCHEMA: ClassVar[str] = "tubempc.SystemState"

    robot: _name("agent id")
    seq: _Seq
    stamp_ns: _Stamp
    k: _ints(0, MAX_STEP, "step index")
    t: _floats(0.0, MAX_TIME_S, "time of step k [s]")
    x: _array("(n,) measured state")
    theta: _array("(p,) measured scheduling parameter at step k")
    theta_preview: _array(
        "(N*p,) the plant's preview of the parameter over k..k+N-1, row after row; empty: "
        "the controller predicts it from the system"
    ) | UnsetType = UNSET
    u_applied: _array("(m,) input applied in the last step; empty before the first") | \
        UnsetType = UNSET
    status: _Status | UnsetType = UNSET
    run: _hash("the run's nonce (RunInfo.run)") | UnsetType = UNSET
    applied: _hash(
        "command_digest of the command applied in the last step, '' if none"
    ) | UnsetType = UNSET
    ref_k: _ints(-1, MAX_STEP, "the reference sample this step tracks (-1: k itself)") | \
        UnsetType = UNSET
    applied_ns: _ARRIVAL | UnsetType = UNSET

    @property
    def ref_index(self) -> int:
        """The reference sample of this state: ``ref_k``, or ``k`` when ``ref_k`` is -1."""
        return self.k if self.ref_k < 0 else self.ref_k

    arrival_ns = State.arrival_ns


class SystemCommand(Message, tag="tubempc.SystemCommand", kw_only=True):
    """A controller's input for one agent of any system, answering its state of step k.

    u : (m,) the input to apply (the reference input plus the tube MPC's (5)). status : "ok"
    or the fallback used. step_time_ms : controller computation time [ms]. design_hash :
    content hash of the design artefact. run : the nonce of the state it answers.
    """

    SCHEMA: ClassVar[str] = "tubempc.SystemCommand"

    robot: _name("agent id")
    seq: _Seq
    stamp_ns: _Stamp
    k: _ints(0, MAX_STEP, "step index of the state this command answers")
    u: _array("(m,) input to apply")
    status: _token("ok, or the name of the fallback used")
    step_time_ms: Annotated[_Ms, Meta(description="controller step time [ms]")]
    design_hash: _hash("content hash of the design artefact")
    run: _hash("the nonce of the state this command answers") | UnsetType = UNSET

    @property
    def input(self) -> np.ndarray:
        """What a plant applies: ``u``."""
        return self.u


class Diagnostics(Message, tag="tubempc.Diagnostics", kw_only=True):
    """Per-step diagnostics of the controller for one robot (step k).

    qp_status : solver status name. qp_iterations : solver iterations. qp_time_ms,
    tube_time_ms : timings [ms]. fallback : "none" or the fallback used.
    tube_support : (p,) support values of the tube, p <= MAX_ARRAY_LEN.
    tightened_x_b : (m_x,) tightened state-constraint offsets. tightened_u_b : (m_u,) tightened
    input-constraint offsets. nominal_state : (n,) nominal state z (the robot's: its error
    state [m, m, rad]).
    nominal_plan : ((N+1)*n,) the QP's nominal prediction over the horizon, flattened (v2).
    """

    SCHEMA: ClassVar[str] = "tubempc.Diagnostics"

    robot: _name("robot id")
    seq: _Seq
    stamp_ns: _Stamp
    k: _ints(0, MAX_STEP, "step index")
    qp_status: _token("QP solver status")
    qp_iterations: _ints(0, MAX_ITERATIONS, "QP iterations")
    qp_time_ms: Annotated[_Ms, Meta(description="QP solve time [ms]")]
    tube_time_ms: Annotated[_Ms, Meta(description="tube update time [ms]")]
    fallback: _token("none, or the fallback used")
    tube_support: _array("(p,) tube support values")
    tightened_x_b: _array("(m_x,) tightened state-constraint offsets")
    tightened_u_b: _array("(m_u,) tightened input-constraint offsets")
    nominal_state: _array("(n,) nominal state z_k (the robot's: error state [m, m, rad])")
    nominal_plan: _array(
        "((N+1)*n,) the nominal prediction x~_0..x~_N of the step's QP, row after row "
        "(empty when the QP was not solved); v2"
    ) | UnsetType = UNSET


class DesignInfo(Message, tag="tubempc.DesignInfo", kw_only=True):
    """Announcement of the design artefact served on ``tubempc/design/artefact``.

    design_hash : content hash of the artefact. problem_hash : hash of the design problem (the
    cache key). schema_version : the artefact's own schema version. path : where the design
    service saved it. n_facets : number of facets of Omega.
    """

    SCHEMA: ClassVar[str] = "tubempc.DesignInfo"

    seq: _Seq
    stamp_ns: _Stamp
    design_hash: _hash("content hash of the artefact")
    problem_hash: _hash("hash of the design problem")
    schema_version: _ints(0, 2**31 - 1, "artefact schema version")
    path: _text("where the artefact was saved")
    n_facets: _ints(0, 2**31 - 1, "facets of Omega")


class Event(Message, tag="tubempc.Event", kw_only=True):
    """Something a service wants on the record: started, stopped, restart, peer_lost, error...

    service : name of the service. kind : lower-case token. text : free text, at most
    MAX_TEXT_LEN characters.
    """

    SCHEMA: ClassVar[str] = "tubempc.Event"

    seq: _Seq
    stamp_ns: _Stamp
    service: _name("service name")
    kind: _token("started | stopped | restart | peer_lost | error | ...")
    text: _text("free text")


class RunInfo(Message, tag="tubempc.RunInfo", kw_only=True):
    """Published once at the start of a run, so that a recording describes itself.

    scenario : the scenario as a JSON-able map (at most 64 KiB encoded). robots : robot ids.
    clock : "lockstep" | "realtime" (free token).
    """

    SCHEMA: ClassVar[str] = "tubempc.RunInfo"

    seq: _Seq
    stamp_ns: _Stamp
    scenario: Annotated[dict[str, Any], Meta(description="scenario (JSON-able map)")]
    robots: Annotated[
        tuple[_name("robot id"), ...], Meta(max_length=MAX_ROBOTS, description="robot ids")
    ]
    clock: _token("lockstep | realtime")
    run: _hash("this run's nonce, carried by its states and commands; v2") | UnsetType = UNSET

    def _check(self) -> None:
        if not isinstance(self.scenario, Mapping):
            raise MessageError(
                f"must be a map, got {type(self.scenario).__name__}", field="scenario"
            )
        scenario = _check_json(self.scenario, "scenario")
        size = len(msgspec.msgpack.encode(scenario))
        if size > MAX_SCENARIO_BYTES:
            raise MessageError(
                f"larger than {MAX_SCENARIO_BYTES} bytes encoded ({size})", field="scenario"
            )
        msgspec.structs.force_setattr(self, "scenario", scenario)
        robots = self.robots
        if isinstance(robots, (list, tuple)) and len(set(robots)) != len(robots):
            raise MessageError("robot ids must be unique", field="robots")


class Heartbeat(Message, tag="tubempc.Heartbeat", kw_only=True):
    """A service's application heartbeat on ``tubempc/beat/<service>``: published from its
    own loop every period (``seq`` counts them), so that a loop that is stuck shows although
    the service's Zenoh session (and its liveliness token) lives on."""

    SCHEMA: ClassVar[str] = "tubempc.Heartbeat"

    seq: _ints(0, INT64_MAX, "beat counter")
    stamp_ns: _Stamp
    service: _name("service name")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.SCHEMA: cls
    for cls in (
        State, Command, Diagnostics, DesignInfo, Event, RunInfo, Heartbeat, SystemState,
        SystemCommand,
    )
}
"""Schema name → message class."""

_GENERIC = frozenset({SystemState, SystemCommand})
"""The generic messages (any system): version 2 only; on the wire a field with a default may
be left out (an outside plant need not send what it has not got: ``theta_preview``,
``u_applied``, ``run``, ``applied``, ``ref_k``, ``status``)."""


def _check_json(value: Any, name: str, depth: int = 0) -> Any:
    """A JSON-able value: None, bool, int (int64), finite float, str, list, str-keyed dict."""
    if depth > MAX_SCENARIO_DEPTH:
        raise MessageError(f"nested deeper than {MAX_SCENARIO_DEPTH}", field=name)
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise MessageError("not valid UTF-8 text", field=name) from exc
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, np.bool_):
        if not -(2**63) <= int(value) <= INT64_MAX:
            raise MessageError(f"must be in [{-(2**63)}, {INT64_MAX}], got {value}", field=name)
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise MessageError(f"must be finite, got {value}", field=name)
        return float(value)
    if isinstance(value, (list, tuple)):
        if len(value) > MAX_ARRAY_LEN:
            raise MessageError(f"list longer than {MAX_ARRAY_LEN}", field=name)
        return [_check_json(v, f"{name}[{i}]", depth + 1) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if len(value) > MAX_ARRAY_LEN:
            raise MessageError(f"map larger than {MAX_ARRAY_LEN}", field=name)
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise MessageError(f"keys must be strings, got {type(k).__name__}", field=name)
            out[k] = _check_json(v, f"{name}.{k}", depth + 1)
        return out
    raise MessageError(f"must be JSON-able, got {type(value).__name__}", field=name)


def check_name(value: Any, name: str, *, reserved: bool = True) -> str:
    """Check a robot id or service name against :data:`ROBOT_ID_PATTERN`.

    ``reserved=True`` also refuses the names in :data:`RESERVED_NAMES`, which would make
    ``tubempc/<robot>/...`` collide with tubempc's own keys.
    """
    if not isinstance(value, str):
        raise MessageError(f"must be a string, got {type(value).__name__}", field=name)
    if _NAME_RE.fullmatch(value) is None:
        raise MessageError(f"must match {ROBOT_ID_PATTERN}, got {value[:80]!r}", field=name)
    if reserved and value in RESERVED_NAMES:
        raise MessageError(f"{value!r} is reserved", field=name)
    return value


# --------------------------------------------------------------------------------------------
# What each class's rules need, computed once
# --------------------------------------------------------------------------------------------


class _Spec:
    """Per message class: its field names, which are arrays, which may be left out, how many
    keys a payload with every field has."""

    __slots__ = ("names", "arrays", "scalars", "defaulted", "added", "n_keys", "decoder",
                 "nested", "checked")

    def __init__(self, cls: type[Message]) -> None:
        infos = [f for f in msgspec.structs.fields(cls) if f.name != _VERSION]
        self.names = tuple(f.name for f in infos)
        self.arrays = tuple(f.name for f in infos if _is_array(f.type))
        self.scalars = tuple(n for n in self.names if n not in self.arrays)
        self.defaulted = tuple(f.name for f in infos if f.default is UNSET)
        self.added = tuple(n for n in self.defaulted if n in ADDED_IN_V2)
        self.n_keys = len(self.names) + 2  # + _t, _v
        self.decoder = msgspec.msgpack.Decoder(cls)
        self.nested = any(get_origin(_bare(f.type)) is dict for f in infos)
        self.checked = cls._check is not Message._check


def _bare(tp: Any) -> Any:
    """``tp`` without ``Annotated`` and without ``| UnsetType``."""
    while True:
        if get_origin(tp) is Annotated:
            tp = get_args(tp)[0]
            continue
        args = get_args(tp)
        if get_origin(tp) is Union and UnsetType in args:
            tp = next(a for a in args if a is not UnsetType)
            continue
        return tp


def _is_array(tp: Any) -> bool:
    tp = _bare(tp)
    return get_origin(tp) is list and _bare(get_args(tp)[0]) is float


_SPECS: dict[type, _Spec] = {}


def _spec(cls: type) -> _Spec:
    try:
        return _SPECS[cls]
    except KeyError:
        spec = _SPECS[cls] = _Spec(cls)
        return spec


AGENT_TYPES: dict[str, list[type[Message]]] = {
    "state": [State, SystemState],
    "cmd": [Command, SystemCommand],
    "diag": [Diagnostics],
}
"""The message classes a per-agent key ``tubempc/<agent>/<role>`` may carry, per role: the
robot's, any system's, and those of the kinds registered since (:func:`register`)."""


def _union() -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(Union[tuple(MESSAGE_TYPES.values())])  # noqa: UP007


_UNION = _union()


def register(cls: type[Message], role: str | None = None) -> type[Message]:
    """Make a kind's own message class known to :func:`decode` (and, with ``role`` "state",
    "cmd" or "diag", to the per-agent keys of that role). ``cls`` is a :class:`Message`
    subclass with its own ``SCHEMA`` and ``tag``; registering it again changes nothing."""
    global _UNION
    if not (isinstance(cls, type) and issubclass(cls, Message)) or not cls.SCHEMA:
        raise MessageError(f"not a message class with a SCHEMA: {cls!r}", field=_TAG)
    if cls.__struct_config__.tag != cls.SCHEMA:
        raise MessageError(f"{cls.__name__}: its tag must be its SCHEMA {cls.SCHEMA!r}",
                           field=_TAG)  # fmt: skip
    plain = [f.name for f in msgspec.structs.fields(cls) if f.name != _VERSION and (
        f.default is not msgspec.NODEFAULT or f.default_factory is not msgspec.NODEFAULT
    ) and not (f.default is UNSET and (f.name in _DEFAULTS or f.name in OPTIONAL))]  # fmt: skip
    if plain:  # a default would hide a key left out or given twice (see _admit)
        raise MessageError(
            f"{cls.__name__}: every field must be required (or default to UNSET with a value "
            f"in the wire's defaults), not {plain[0]!r}", field=plain[0],
        )  # fmt: skip
    known = MESSAGE_TYPES.get(cls.SCHEMA)
    if known is not None and known is not cls:
        raise MessageError(f"{cls.SCHEMA} is already another class's", field=_TAG)
    if known is None:
        MESSAGE_TYPES[cls.SCHEMA] = cls
        _UNION = _union()
    if role is not None:
        if role not in AGENT_TYPES:
            raise ValueError(f"role must be one of {sorted(AGENT_TYPES)}, not {role!r}")
        if cls not in AGENT_TYPES[role]:
            AGENT_TYPES[role].append(cls)
    return cls


# --------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):  # numpy scalars in process: their Python value
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def floats(a: Any) -> list:
    """``a`` flattened as a list of plain floats: what a message's array field is built from
    fastest. A list is taken as it is (the message's construction checks it: a nested list
    or a value that is not a number is refused there, with the field's name)."""
    if type(a) is list:
        return a
    return np.asarray(a, float).ravel().tolist()


def encode(msg: Message) -> bytes:
    """Encode a message as a msgpack map (see the module docstring)."""
    cls = type(msg)
    if not isinstance(msg, Message) or MESSAGE_TYPES.get(cls.SCHEMA) is not cls:
        raise MessageError(f"not a tubempc message: {cls.__name__}", field=_TAG)
    return _ENCODER.encode(msg)


def with_arrival(state: Message, arrived_ns: int) -> Message:
    """Set on ``state`` (of a class with ``applied_ns``: :class:`State`, :class:`SystemState`;
    a fresh message of the plant's, not yet sent) the arrival of the command applied in the
    last step, by the plant's clock, and return it; ``arrived_ns`` 0 leaves it out. A state
    of a class without the field is returned as it is."""
    if not arrived_ns or "applied_ns" not in _spec(type(state)).names:
        return state
    if not (isinstance(arrived_ns, int) and 0 < arrived_ns <= INT64_MAX):
        raise MessageError(f"not a time in ns: {arrived_ns!r}", field="applied_ns")
    msgspec.structs.force_setattr(state, "applied_ns", arrived_ns)  # (an int of ours, checked)
    return state


def command_digest(cmd: Command) -> str:
    """A short digest (16 hex digits) of a command's canonical encoding: what the plant
    records in ``State.applied`` for the command it applied, so that a recording tells which
    of the commands for a step moved the robot."""
    return hashlib.blake2b(encode(cmd), digest_size=8).hexdigest()


def fields(msg: Message) -> dict[str, Any]:
    """The fields of a message as keyword arguments of its class (``_v`` left out)."""
    return {name: getattr(msg, name) for name in _spec(type(msg)).names}


def replace(msg: Message, **changes: Any) -> Message:
    """A copy of ``msg`` with ``changes``, checked as a new message is."""
    return type(msg)(**{**fields(msg), **changes})


def _map_header_len(data: Any) -> int | None:
    """The entry count in the header of the top-level msgpack map of ``data``; ``None`` when
    ``data`` does not start with a map."""
    b = data[0]
    if 0x80 <= b <= 0x8F:  # fixmap
        return b & 0x0F
    if b == 0xDE and len(data) >= 3:  # map 16
        return int.from_bytes(bytes(data[1:3]), "big")
    if b == 0xDF and len(data) >= 5:  # map 32
        return int.from_bytes(bytes(data[1:5]), "big")
    return None


def _not_a_map(data: Any) -> MessageError:
    try:
        obj = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, ValueError, TypeError) as exc:
        return MessageError(f"not a msgpack document: {exc}", field="payload")
    return MessageError(f"must be a msgpack map, got {type(obj).__name__}", field="payload")


def _refusal(
    exc: msgspec.MsgspecError, cls: type[Message] | None = None, data: Any = None
) -> MessageError:
    """msgspec's error as a :class:`MessageError` naming the top-level field; with the
    refused value where ``data`` (the payload) shows it."""
    text = str(exc)
    if not isinstance(exc, msgspec.ValidationError):  # (a ValidationError is a DecodeError)
        return MessageError(f"not a msgpack document: {text}", field="payload")
    what, _, where = text.partition(" - at `")
    where = where.rstrip("`")
    schema = f" in {cls.SCHEMA}" if cls is not None else ""
    if what.startswith("Object missing required field `"):
        name = what.split("`")[1]
        if name == _TAG:
            return MessageError("unknown message type None", field=_TAG)
        return MessageError("missing", field=name)
    if what.startswith("Object contains unknown field `"):
        name = what.split("`")[1]
        return MessageError(f"unexpected field{schema}", field=name[:64])
    if where.startswith("key`"):
        return MessageError(f"map keys must be strings: {what}", field="payload")
    if where == "$":
        return MessageError(f"must be a msgpack map: {what}", field="payload")
    path = where[2:] if where.startswith("$.") else where
    name = path.split("[", 1)[0].split(".", 1)[0]
    if name == _TAG:
        return MessageError(f"unknown message type: {what}", field=_TAG)
    if name == _VERSION:
        return MessageError(
            f"unsupported schema version: {what} (expected {SCHEMA_VERSION})", field=_VERSION
        )
    if "matching regex" in what:  # the rule in words, not the regex that encodes it
        rule = re.search(r"regex '\^(.*?)(?:\(\?!\\\\n\))?\$'", what)  # (_END)
        what = (
            _NAME_RULE if name in ("robot", "service", "robots")
            else f"must match {rule.group(1) if rule else what}"
        )
    found, value = _value_at(data, path)
    if found and isinstance(value, float) and not math.isfinite(value):
        what = f"must be finite (no NaN or inf), got {value}: {what}"
    elif found and ", got `" not in what and not isinstance(value, (list, dict)):
        what = f"{what}, got {value!r:.80}"
    return MessageError(f"{what} (at {where})", field=name)


def _value_at(data: Any, path: str) -> tuple[bool, Any]:
    """``(True, value)`` of the element at ``path`` (``pose[1]``, ``scenario.x``) of the
    payload ``data``, ``(False, None)`` where it cannot be read. Only for the wording of a
    refusal."""
    try:
        obj = msgspec.msgpack.decode(data)
        for part in re.findall(r"[^.\[\]]+|\[\d+\]", path):
            obj = obj[int(part[1:-1])] if part.startswith("[") else obj[part]
    except Exception:  # noqa: BLE001 - no value to show
        return False, None
    return True, obj


def peek_type(data: Any) -> type[Message]:
    """The message class named by a payload's tag, without validating its fields."""
    _check_payload(data)
    try:
        obj = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, RecursionError) as exc:  # (a nesting past the parser)
        raise MessageError(f"not a msgpack document: {exc}", field="payload") from exc
    if not isinstance(obj, dict):
        raise MessageError(f"must be a msgpack map, got {type(obj).__name__}", field="payload")
    tag = obj.get(_TAG)
    if not isinstance(tag, str) or tag not in MESSAGE_TYPES:
        raise MessageError(f"unknown message type {tag!r:.80}", field=_TAG)
    return MESSAGE_TYPES[tag]


def _check_payload(data: Any) -> int:
    """The checks before anything is read: bytes, size, a map; its header's entry count."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(data).__name__}", field="payload")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(
            f"payload larger than {MAX_PAYLOAD_BYTES} bytes ({len(data)})", field="payload"
        )
    if not len(data):
        raise MessageError("not a msgpack document: empty payload", field="payload")
    count = _map_header_len(data)
    if count is None:
        raise _not_a_map(data)
    return count


def decode(data: Any, expected_type: type[Message] | None = None, *,
           arrays: bool = True) -> Message:  # fmt: skip
    """Decode and validate a payload; raise :class:`MessageError` naming the field on any fault.

    ``expected_type``, if given, is the only class accepted (``field="_t"`` otherwise).
    Any malformed input raises :class:`MessageError` only: an unexpected exception of a field
    check is wrapped (its cause kept). ``arrays=False`` checks the same and leaves the array
    fields the decoded lists of floats, not float64 arrays: for a reader that validates and
    reads no array (the recorder), one conversion fewer per message.
    """
    try:
        count = _check_payload(data)
        _TRUST.on = True
        try:
            msg = _UNION.decode(data)
        except msgspec.MsgspecError as exc:
            raise _refusal(exc, _tagged_class(data), data) from None
        finally:
            _TRUST.on = False
        cls = type(msg)
        if expected_type is not None and cls is not expected_type:
            raise MessageError(f"expected {expected_type.SCHEMA}, got {cls.SCHEMA}", field=_TAG)
        _admit(msg, _spec(cls), count, data, arrays)
        return msg
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - callers rely on MessageError only
        raise MessageError(
            f"malformed payload: {type(exc).__name__}: {exc}"[:300], field="payload"
        ) from exc


def _tagged_class(data: Any) -> type[Message] | None:
    """The class a refused payload names, for the wording of its refusal (best effort)."""
    try:
        tag = msgspec.msgpack.decode(data).get(_TAG)
    except Exception:  # noqa: BLE001 - only for the wording
        return None
    return MESSAGE_TYPES.get(tag) if isinstance(tag, str) else None


def _admit(msg: Message, spec: _Spec, count: int | None, data: Any,
           arrays: bool = True) -> None:  # fmt: skip
    """The rules of a decoded message beyond its field types: the version's fields, no key
    twice; then its defaults, its arrays (``arrays``: as float64 arrays, else the lists as
    decoded), its own checks. ``count`` is ``None`` for a message built in process (its bytes
    are ours)."""
    set_ = msgspec.structs.force_setattr
    unset = [name for name in spec.defaulted if getattr(msg, name) is UNSET]
    missing = [name for name in unset if name not in OPTIONAL]
    if count is not None:
        cls = type(msg)
        if msg._v is UNSET:  # (a default would leave room for a key given twice)
            raise MessageError("missing", field=_VERSION)
        if msg._v != SCHEMA_VERSION:
            if cls in _GENERIC:
                raise MessageError(f"{cls.SCHEMA} exists since version 2", field=_VERSION)
            present = [n for n in spec.added if n not in unset]
            if present:
                raise MessageError(
                    f"unsupported schema version {msg._v} with the version 2 field "
                    f"{present[0]!r} (expected {SCHEMA_VERSION})",
                    field=_VERSION,
                )
        elif missing and cls not in _GENERIC:
            raise MessageError("missing", field=missing[0])
        # Every key is a field (unknown ones are refused) and every field present once counts
        # once: a header with more entries than that names a key twice.
        if count != spec.n_keys - len(unset):
            raise MessageError("a map key appears more than once", field="payload")
        if spec.nested:
            _no_nested_duplicates(data)
        set_(msg, _VERSION, SCHEMA_VERSION)  # in memory every message is of this version
    for name in missing:
        default = _DEFAULTS[name]  # (an array's: a list of its own, as a decoded one is)
        set_(msg, name, [] if type(default) is tuple else default)
    if arrays:
        _set_arrays(msg, spec, msg)
    if spec.checked:
        msg._check()


def _set_arrays(msg: Message, spec: _Spec, source: Message) -> None:
    """Every array field of ``msg`` a read-only view of one float64 array made of
    ``source``'s lists (one conversion per message)."""
    if not spec.arrays:
        return
    set_ = msgspec.structs.force_setattr
    flat: list = []
    ends = []
    for name in spec.arrays:
        flat += getattr(source, name)
        ends.append(len(flat))
    whole = np.array(flat, dtype=np.float64)
    whole.setflags(write=False)
    start = 0
    for name, end in zip(spec.arrays, ends):
        set_(msg, name, whole[start:end])
        start = end


def _no_nested_duplicates(data: Any) -> None:
    """Refuse a map key given twice in a nested map (``RunInfo.scenario``)."""

    def pairs(items: list) -> dict:
        out = dict(items)
        if len(out) != len(items):
            raise MessageError("a map key appears more than once", field="payload")
        return out

    # msgpack: the reader here that hands over a map's pairs as they are
    msgpack.unpackb(data, raw=False, strict_map_key=False, object_pairs_hook=pairs,
                    max_ext_len=0)


def _construct(msg: Message) -> None:
    """The checks of a message built in process: its fields encoded and decoded once, so the
    same rules as :func:`decode`'s hold; the message keeps the decoded (normalised) values."""
    set_ = msgspec.structs.force_setattr
    cls = type(msg)
    spec = _spec(cls)
    set_(msg, _VERSION, SCHEMA_VERSION)
    for name in spec.defaulted:
        if getattr(msg, name) is UNSET and name not in OPTIONAL:
            set_(msg, name, _DEFAULTS[name])
    if cls is RunInfo or isinstance(msg, RunInfo):
        msg._check()  # the scenario's own checks name the element
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, ValueError, OverflowError, NotImplementedError) as exc:
        raise _unencodable(msg, spec, exc) from exc
    _TRUST.on = True
    try:
        valid = spec.decoder.decode(data)
    except msgspec.MsgspecError as exc:
        raise _refusal(exc, cls, data) from None
    finally:
        _TRUST.on = False
    # The decoded (normalised) values into the message itself: its scalars as decoded, its
    # arrays read-only views of one float64 array (as _admit does for a decoded message).
    get = getattr
    for name in spec.scalars:
        set_(msg, name, get(valid, name))
    _set_arrays(msg, spec, valid)
    if spec.checked:
        msg._check()


def _unencodable(msg: Message, spec: _Spec, exc: Exception) -> MessageError:
    """The field whose value could not be encoded at all."""
    for name in spec.names:
        try:
            _ENCODER.encode(getattr(msg, name))
        except UnicodeEncodeError:
            return MessageError("not valid UTF-8 text", field=name)
        except (TypeError, ValueError, OverflowError, NotImplementedError) as e:
            return MessageError(f"cannot be sent: {e}", field=name)
    return MessageError(f"cannot be sent: {exc}", field="payload")


def schema_json(cls: type[Message]) -> dict:
    """The JSON Schema (draft 2020-12) of a message class's payload map.

    Used as the MCAP schema record (encoding ``jsonschema``). Made from the same declaration
    as the codec (:func:`msgspec.json.schema`). It describes the map that msgpack carries;
    numeric bounds are included, finiteness is implied (msgpack floats may be NaN, JSON numbers
    cannot). Every field is listed as required (:func:`encode` always writes every one)
    but the :data:`OPTIONAL` ones, written only once given.
    """
    if not (isinstance(cls, type) and MESSAGE_TYPES.get(getattr(cls, "SCHEMA", None)) is cls):
        raise MessageError(f"not a tubempc message class: {cls!r}", field=_TAG)
    body = msgspec.json.schema(cls)["$defs"][cls.__name__]
    props: dict[str, Any] = {}
    for key, prop in body["properties"].items():
        prop = dict(prop)
        prop.pop("default", None)
        if key == _TAG:
            prop = {"const": cls.SCHEMA}
        elif key == _VERSION:
            prop = {"const": SCHEMA_VERSION}
        elif "enum" in prop:
            prop["type"] = "string"
        props[key] = prop
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"urn:tubempc:{cls.SCHEMA}:v{SCHEMA_VERSION}",
        "title": cls.SCHEMA,
        "description": (cls.__doc__ or "").strip().splitlines()[0],
        "type": "object",
        "properties": props,
        "required": [key for key in props if key not in OPTIONAL],
        "additionalProperties": False,
    }

