"""Every wire message of tubempc, and the one codec that turns them into bytes and back.

The same bytes go to Zenoh and into the MCAP recording. A payload is a msgpack map::

    {"_t": "tubempc.State", "_v": 1, "robot": "r1", "seq": 7, "stamp_ns": ..., ...}

``_t`` is the message's :attr:`SCHEMA` name, ``_v`` the :data:`SCHEMA_VERSION`; arrays travel as
lists of floats. :func:`decode` trusts nothing: any process on the bus may send any bytes on any
key, so every field is checked (type, shape, finiteness, range, size) and every failure raises one
:class:`~tubempc.errors.MessageError` whose ``field`` names the offending field. Constructing a
message in process runs the same checks, so an invalid message cannot exist.

Times are integer nanoseconds (``stamp_ns``, int64, ``>= 0``); ``seq`` is a per-publisher counter
(``0 <= seq < 2**63``). Bools are never accepted where an int or a float is expected.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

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
    "encode",
    "decode",
    "peek_type",
    "command_digest",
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

ADDED_IN_V2 = frozenset({"run", "applied", "ref_k", "nominal_plan"})
"""Fields a version 1 payload does not have."""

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
(:mod:`tubempc.admission`)."""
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

_NAME_RE = re.compile(ROBOT_ID_PATTERN)
_TOKEN_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")
_HASH_RE = re.compile(r"[A-Za-z0-9:._-]{0,128}")

_TAG = "_t"
_VERSION = "_v"


# --------------------------------------------------------------------------------------------
# Field checks. Each returns the normalised value or raises MessageError naming the field.
# --------------------------------------------------------------------------------------------


# Largest array the fast path of the array checks takes (see _array_check).
_SMALL_ARRAY = 64
_FLOATS = frozenset((float,))  # exact type: np.float64 etc. (subclasses) take the full path


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    return _is_int(value) or (isinstance(value, (float, np.floating)))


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


def _check_int(value: Any, name: str, lo: int = 0, hi: int = INT64_MAX) -> int:
    if not _is_int(value):
        raise MessageError(f"must be an int, got {type(value).__name__}", field=name)
    value = int(value)
    if not lo <= value <= hi:
        raise MessageError(f"must be in [{lo}, {hi}], got {value}", field=name)
    return value


def _check_float(
    value: Any, name: str, lo: float = -math.inf, hi: float = math.inf, *, hi_open: bool = False
) -> float:
    if not _is_real(value):
        raise MessageError(f"must be a number, got {type(value).__name__}", field=name)
    try:
        value = float(value)
    except OverflowError as exc:
        raise MessageError("too large for a float", field=name) from exc
    if not math.isfinite(value):
        raise MessageError(f"must be finite, got {value}", field=name)
    if value < lo or value > hi or (hi_open and value >= hi):
        bracket = ")" if hi_open else "]"
        raise MessageError(f"must be in [{lo}, {hi}{bracket}, got {value}", field=name)
    return value


def _check_str(value: Any, name: str, max_len: int, pattern: re.Pattern | None = None) -> str:
    if not isinstance(value, str):
        raise MessageError(f"must be a string, got {type(value).__name__}", field=name)
    if len(value) > max_len:
        raise MessageError(f"longer than {max_len} characters ({len(value)})", field=name)
    if pattern is not None and pattern.fullmatch(value) is None:
        raise MessageError(f"must match {pattern.pattern}, got {value[:80]!r}", field=name)
    if not value.isascii():  # ASCII is always valid UTF-8; isascii() is O(1)
        _check_utf8(value, name)
    return value


def _check_utf8(value: str, name: str) -> None:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise MessageError("not valid UTF-8 text", field=name) from exc


def _check_array(
    value: Any,
    name: str,
    *,
    length: int | None = None,
    max_len: int = MAX_ARRAY_LEN,
    lo: float = -math.inf,
    hi: float = math.inf,
    hi_open: bool = False,
) -> np.ndarray:
    """A 1-D float64 array, read-only; a fixed ``length`` or at most ``max_len`` elements."""
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise MessageError(f"must be 1-D, got shape {value.shape}", field=name)
        if value.dtype.kind not in "iuf":
            raise MessageError(f"must hold numbers, got dtype {value.dtype}", field=name)
        n = value.shape[0]
    elif isinstance(value, (list, tuple)):
        n = len(value)
    else:
        raise MessageError(f"must be a list of numbers, got {type(value).__name__}", field=name)
    # Sizes are checked before anything is converted.
    if length is not None and n != length:
        raise MessageError(f"must have shape ({length},), got ({n},)", field=name)
    if n > max_len:
        raise MessageError(f"longer than {max_len} elements ({n})", field=name)
    if not isinstance(value, np.ndarray):
        for i, item in enumerate(value):
            if not _is_real(item):
                raise MessageError(
                    f"element {i} must be a number, got {type(item).__name__}", field=name
                )
    try:
        arr = np.array(value, dtype=np.float64)
    except (OverflowError, ValueError, TypeError) as exc:
        raise MessageError(f"not convertible to float64: {exc}", field=name) from exc
    if not np.all(np.isfinite(arr)):
        raise MessageError("must be finite (no NaN or inf)", field=name)
    if n and (arr.min() < lo or arr.max() > hi or (hi_open and arr.max() >= hi)):
        bracket = ")" if hi_open else "]"
        raise MessageError(f"elements must be in [{lo}, {hi}{bracket}", field=name)
    arr.setflags(write=False)
    return arr


def _array_check(
    length: int | None, max_len: int, lo: float, hi: float, hi_open: bool
) -> Callable[[Any, str], np.ndarray]:
    """The check of one array kind: :func:`_check_array`, with a fast path in front.

    The fast path only accepts, and only what :func:`_check_array` accepts, returning the same
    fresh read-only float64 copy: a list of exact floats (what msgpack yields) or a 1-D numeric
    ndarray, small enough that Python comparisons beat numpy reductions (~1 µs each), all
    finite, in bounds. Anything else, including every invalid value, takes the full check,
    which words the error.
    """
    n_min = 0 if length is None else length
    n_max = min(max_len if length is None else length, _SMALL_ARRAY)
    bounded = lo != -math.inf or hi != math.inf
    kwargs = dict(length=length, max_len=max_len, lo=lo, hi=hi, hi_open=hi_open)

    def check(value: Any, name: str) -> np.ndarray:
        tv = type(value)
        if tv is list and n_min <= len(value) <= n_max and _FLOATS.issuperset(map(type, value)):
            arr = np.array(value, dtype=np.float64)
        elif (
            tv is np.ndarray
            and value.ndim == 1
            and n_min <= len(value) <= n_max
            and value.dtype.kind in "iuf"
        ):
            arr = value.astype(np.float64)  # always a copy, native float64
        else:
            return _check_array(value, name, **kwargs)
        # Check the copy that the message keeps, as Python floats (the same float64 values).
        vals = arr.tolist()
        # A sum of floats is finite only if every term is (inf and NaN propagate).
        if not math.isfinite(sum(vals)):
            return _check_array(value, name, **kwargs)
        if bounded:
            for x in vals:
                if x < lo or x > hi or (hi_open and x >= hi):
                    return _check_array(value, name, **kwargs)
        arr.setflags(write=False)
        return arr

    return check


def _check_json(value: Any, name: str, depth: int = 0) -> Any:
    """A JSON-able value: None, bool, int (int64), finite float, str, list, str-keyed dict."""
    if depth > MAX_SCENARIO_DEPTH:
        raise MessageError(f"nested deeper than {MAX_SCENARIO_DEPTH}", field=name)
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        _check_utf8(value, name)
        return value
    if _is_int(value):
        return _check_int(value, name, -(2**63), INT64_MAX)
    if isinstance(value, (float, np.floating)):
        return _check_float(value, name)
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


# --------------------------------------------------------------------------------------------
# Field kinds: each carries its check and its JSON Schema.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Kind:
    check: Any  # (value, name) -> normalised value
    schema: dict
    is_array: bool = False


# The per-kind checks below accept the common case (a plain value of the exact type, in range)
# inline and hand everything else to the general check, which accepts or refuses exactly as
# before and words the error.


def _k_int(lo: int = 0, hi: int = INT64_MAX) -> _Kind:
    def check(v: Any, n: str) -> int:
        if type(v) is int and lo <= v <= hi:  # type(True) is bool: bools take the slow path
            return v
        return _check_int(v, n, lo, hi)

    return _Kind(check, {"type": "integer", "minimum": lo, "maximum": hi})


def _k_float(lo: float = -math.inf, hi: float = math.inf, *, hi_open: bool = False) -> _Kind:
    schema: dict = {"type": "number"}
    if math.isfinite(lo):
        schema["minimum"] = lo
    if math.isfinite(hi):
        schema["exclusiveMaximum" if hi_open else "maximum"] = hi

    def check(v: Any, n: str) -> float:
        if type(v) is float and lo <= v <= hi and math.isfinite(v) and not (hi_open and v >= hi):
            return v
        return _check_float(v, n, lo, hi, hi_open=hi_open)

    return _Kind(check, schema)


def _k_array(
    length: int | None = None,
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    hi_open: bool = False,
    max_len: int = MAX_ARRAY_LEN,
) -> _Kind:
    items: dict = {"type": "number"}
    if math.isfinite(lo):
        items["minimum"] = lo
    if math.isfinite(hi):
        items["exclusiveMaximum" if hi_open else "maximum"] = hi
    schema: dict = {"type": "array", "items": items}
    if length is not None:
        schema.update(minItems=length, maxItems=length)
    else:
        schema["maxItems"] = max_len
    return _Kind(_array_check(length, max_len, lo, hi, hi_open), schema, is_array=True)


def _k_str(max_len: int, pattern: re.Pattern | None = None) -> _Kind:
    schema: dict = {"type": "string", "maxLength": max_len}
    if pattern is not None:
        schema["pattern"] = f"^{pattern.pattern}$"
    return _Kind(lambda v, n: _check_str(v, n, max_len, pattern), schema)


def _k_enum(choices: Sequence[str]) -> _Kind:
    def check(v: Any, n: str) -> str:
        if not isinstance(v, str) or v not in choices:
            raise MessageError(f"must be one of {list(choices)}, got {v!r:.80}", field=n)
        return v

    return _Kind(check, {"type": "string", "enum": list(choices)})


_K_NAME = _Kind(check_name, {"type": "string", "pattern": f"^{ROBOT_ID_PATTERN}$"})
_K_SEQ = _k_int()
_K_STAMP = _k_int()
_K_TOKEN = _k_str(MAX_TOKEN_LEN, _TOKEN_RE)
_K_HASH = _k_str(MAX_HASH_LEN, _HASH_RE)
_K_MS = _k_float(0.0, MAX_DURATION_MS)
_K_STEP = _k_int(0, MAX_STEP)


def _K_BOUNDED(length: int | None) -> _Kind:  # noqa: N802 - a kind, like the constants
    """An array of values of magnitude at most :data:`MAX_ABS_VALUE`."""
    return _k_array(length, -MAX_ABS_VALUE, MAX_ABS_VALUE)


def _check_robots(value: Any, name: str) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)):
        raise MessageError(f"must be a list of robot ids, got {type(value).__name__}", field=name)
    if len(value) > MAX_ROBOTS:
        raise MessageError(f"more than {MAX_ROBOTS} robots ({len(value)})", field=name)
    out = tuple(check_name(v, f"{name}[{i}]") for i, v in enumerate(value))
    if len(set(out)) != len(out):
        raise MessageError("robot ids must be unique", field=name)
    return out


def _check_scenario(value: Any, name: str) -> dict:
    if not isinstance(value, Mapping):
        raise MessageError(f"must be a map, got {type(value).__name__}", field=name)
    out = _check_json(value, name)
    size = len(msgpack.packb(out, use_bin_type=True))
    if size > MAX_SCENARIO_BYTES:
        raise MessageError(f"larger than {MAX_SCENARIO_BYTES} bytes encoded ({size})", field=name)
    return out


_K_ROBOTS = _Kind(
    _check_robots,
    {
        "type": "array",
        "items": {"type": "string", "pattern": f"^{ROBOT_ID_PATTERN}$"},
        "maxItems": MAX_ROBOTS,
        "uniqueItems": True,
    },
)
_K_SCENARIO = _Kind(_check_scenario, {"type": "object"})


def _f(kind: _Kind, doc: str, **default: Any) -> Any:
    return field(metadata={"kind": kind, "doc": doc}, **default)


_K_NONCE = _k_str(MAX_HASH_LEN, _HASH_RE)


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


class Message:
    """Base of every wire message: validation on construction and value equality."""

    __slots__ = ()
    SCHEMA: ClassVar[str] = ""

    def __post_init__(self) -> None:
        setattr_ = object.__setattr__
        for name, check, _ in _table(type(self)):
            setattr_(self, name, check(getattr(self, name), name))

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name, _, _ in _table(type(self)):
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict:
        """The payload map (arrays as lists of floats), tag and version included."""
        out: dict[str, Any] = {_TAG: self.SCHEMA, _VERSION: SCHEMA_VERSION}
        for name, _, _ in _table(type(self)):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                value = value.tolist()
            elif isinstance(value, tuple):
                value = list(value)
            out[name] = value
        return out


_TABLES: dict[type, tuple[tuple[str, Any, bool], ...]] = {}


def _table(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """``(name, check, is_array)`` per field of ``cls``, in order; computed once per class
    (``dataclasses.fields`` costs a few µs per call)."""
    try:
        return _TABLES[cls]
    except KeyError:
        pass
    table = tuple(
        (f.name, f.metadata["kind"].check, f.metadata["kind"].is_array)
        for f in dataclasses.fields(cls)
    )
    _TABLES[cls] = table
    return table


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class State(Message):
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

    robot: str = _f(_K_NAME, "robot id")
    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    k: int = _f(_K_STEP, "step index")
    t: float = _f(_k_float(0.0, MAX_TIME_S), "time of step k [s]")
    pose: np.ndarray = _f(
        _k_array(3, -MAX_ABS_VALUE, MAX_ABS_VALUE), "(3,) measured pose (x, y, theta) [m, m, rad]"
    )
    slip_measured: np.ndarray = _f(
        _k_array(2, 0.0, 1.0, hi_open=True), "(2,) measured slip (i_R, i_L) in [0, 1)"
    )
    V_applied: np.ndarray = _f(
        _k_array(2, -MAX_SET_POINT, MAX_SET_POINT),
        "(2,) set-points (V_R, V_L) applied in the last step, after clipping [m/s]",
    )
    status: str = _f(_k_enum(STATE_STATUSES), "ok | safe_stop | done")
    run: str = _f(_K_NONCE, "the run's nonce (RunInfo.run); v2", default="")
    applied: str = _f(
        _K_NONCE,
        "command_digest of the command applied in the last step, '' if none (hold, stop); v2",
        default="",
    )
    ref_k: int = _f(
        _k_int(-1, MAX_STEP),
        "the reference sample this step tracks (-1: k itself); the plant holds it while the "
        "robot is stopped; v2",
        default=-1,
    )

    @property
    def ref_index(self) -> int:
        """The reference sample of this state: ``ref_k``, or ``k`` when ``ref_k`` is -1."""
        return self.k if self.ref_k < 0 else self.ref_k


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Command(Message):
    """A controller's command for one robot, answering the state of step k.

    V : (2,) requested track set-points (V_R, V_L) [m/s], |V| <= 100 (sanity bound only; the
        plant clips to its own limits). u : (2,) error-system input (u1, u2). e : (3,) tracking
        error (e_x, e_y, e_θ) [m, m, rad]. status : "ok" or the fallback used.
    step_time_ms : controller computation time [ms]. design_hash : content hash of the design
        artefact that produced the command.
    """

    SCHEMA: ClassVar[str] = "tubempc.Command"

    robot: str = _f(_K_NAME, "robot id")
    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    k: int = _f(_K_STEP, "step index of the state this command answers")
    V: np.ndarray = _f(
        _k_array(2, -MAX_SET_POINT, MAX_SET_POINT), "(2,) requested set-points (V_R, V_L) [m/s]"
    )
    u: np.ndarray = _f(_K_BOUNDED(2), "(2,) error-system input (u1, u2)")
    e: np.ndarray = _f(_K_BOUNDED(3), "(3,) tracking error (e_x, e_y, e_theta) [m, m, rad]")
    status: str = _f(_K_TOKEN, "ok, or the name of the fallback used")
    step_time_ms: float = _f(_K_MS, "controller step time [ms]")
    design_hash: str = _f(_K_HASH, "content hash of the design artefact")
    run: str = _f(_K_NONCE, "the run nonce of the state answered; v2", default="")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class SystemState(Message):
    """The state of one agent of any system at step k (published by its plant).

    robot : the agent's id (a robot, a machine: one key chunk). seq : publisher counter.
    stamp_ns : wall time of publication [ns]. k : step index. t : time of step k [s].
    x : (n,) measured state. theta : (p,) measured scheduling parameter at k.
    theta_preview : (N*p,) the plant's own preview of the parameter over k..k+N-1, row after
        row, or empty: the controller then predicts it as the system says (``schedule`` or
        ``hold``).
    u_applied : (m,) the input the plant applied in the last step (empty before the first).
    status : "ok" | "safe_stop" | "done". run, applied, ref_k : as in :class:`State`.
    """

    SCHEMA: ClassVar[str] = "tubempc.SystemState"

    robot: str = _f(_K_NAME, "agent id")
    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    k: int = _f(_K_STEP, "step index")
    t: float = _f(_k_float(0.0, MAX_TIME_S), "time of step k [s]")
    x: np.ndarray = _f(_K_BOUNDED(None), "(n,) measured state")
    theta: np.ndarray = _f(_K_BOUNDED(None), "(p,) measured scheduling parameter at step k")
    theta_preview: np.ndarray = _f(
        _K_BOUNDED(None),
        "(N*p,) the plant's preview of the parameter over k..k+N-1, row after row; empty: "
        "the controller predicts it from the system",
        default_factory=lambda: np.empty(0),
    )
    u_applied: np.ndarray = _f(
        _K_BOUNDED(None), "(m,) input applied in the last step; empty before the first",
        default_factory=lambda: np.empty(0),
    )
    status: str = _f(_k_enum(STATE_STATUSES), "ok | safe_stop | done", default="ok")
    run: str = _f(_K_NONCE, "the run's nonce (RunInfo.run)", default="")
    applied: str = _f(
        _K_NONCE, "command_digest of the command applied in the last step, '' if none",
        default="",
    )
    ref_k: int = _f(
        _k_int(-1, MAX_STEP),
        "the reference sample this step tracks (-1: k itself)",
        default=-1,
    )

    @property
    def ref_index(self) -> int:
        """The reference sample of this state: ``ref_k``, or ``k`` when ``ref_k`` is -1."""
        return self.k if self.ref_k < 0 else self.ref_k


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class SystemCommand(Message):
    """A controller's input for one agent of any system, answering its state of step k.

    u : (m,) the input to apply (the reference input plus the tube MPC's (5)). status : "ok"
    or the fallback used. step_time_ms : controller computation time [ms]. design_hash :
    content hash of the design artefact. run : the nonce of the state it answers.
    """

    SCHEMA: ClassVar[str] = "tubempc.SystemCommand"

    robot: str = _f(_K_NAME, "agent id")
    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    k: int = _f(_K_STEP, "step index of the state this command answers")
    u: np.ndarray = _f(_K_BOUNDED(None), "(m,) input to apply")
    status: str = _f(_K_TOKEN, "ok, or the name of the fallback used")
    step_time_ms: float = _f(_K_MS, "controller step time [ms]")
    design_hash: str = _f(_K_HASH, "content hash of the design artefact")
    run: str = _f(_K_NONCE, "the nonce of the state this command answers", default="")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Diagnostics(Message):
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

    robot: str = _f(_K_NAME, "robot id")
    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    k: int = _f(_K_STEP, "step index")
    qp_status: str = _f(_K_TOKEN, "QP solver status")
    qp_iterations: int = _f(_k_int(0, MAX_ITERATIONS), "QP iterations")
    qp_time_ms: float = _f(_K_MS, "QP solve time [ms]")
    tube_time_ms: float = _f(_K_MS, "tube update time [ms]")
    fallback: str = _f(_K_TOKEN, "none, or the fallback used")
    tube_support: np.ndarray = _f(_K_BOUNDED(None), "(p,) tube support values")
    tightened_x_b: np.ndarray = _f(_K_BOUNDED(None), "(m_x,) tightened state-constraint offsets")
    tightened_u_b: np.ndarray = _f(_K_BOUNDED(None), "(m_u,) tightened input-constraint offsets")
    nominal_state: np.ndarray = _f(
        _K_BOUNDED(None), "(n,) nominal state z_k (the robot's: error state [m, m, rad])"
    )
    nominal_plan: np.ndarray = _f(
        _K_BOUNDED(None),
        "((N+1)*n,) the nominal prediction x~_0..x~_N of the step's QP, row after row "
        "(empty when the QP was not solved); v2",
        default_factory=lambda: np.empty(0),
    )


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class DesignInfo(Message):
    """Announcement of the design artefact served on ``tubempc/design/artefact``.

    design_hash : content hash of the artefact. problem_hash : hash of the design problem (the
    cache key). schema_version : the artefact's own schema version. path : where the design
    service saved it. n_facets : number of facets of Omega.
    """

    SCHEMA: ClassVar[str] = "tubempc.DesignInfo"

    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    design_hash: str = _f(_K_HASH, "content hash of the artefact")
    problem_hash: str = _f(_K_HASH, "hash of the design problem")
    schema_version: int = _f(_k_int(0, 2**31 - 1), "artefact schema version")
    path: str = _f(_k_str(MAX_TEXT_LEN), "where the artefact was saved")
    n_facets: int = _f(_k_int(0, 2**31 - 1), "facets of Omega")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Event(Message):
    """Something a service wants on the record: started, stopped, restart, peer_lost, error...

    service : name of the service. kind : lower-case token. text : free text, at most
    MAX_TEXT_LEN characters.
    """

    SCHEMA: ClassVar[str] = "tubempc.Event"

    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    service: str = _f(_K_NAME, "service name")
    kind: str = _f(_K_TOKEN, "started | stopped | restart | peer_lost | error | ...")
    text: str = _f(_k_str(MAX_TEXT_LEN), "free text")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class RunInfo(Message):
    """Published once at the start of a run, so that a recording describes itself.

    scenario : the scenario as a JSON-able map (at most 64 KiB encoded). robots : robot ids.
    clock : "lockstep" | "realtime" (free token).
    """

    SCHEMA: ClassVar[str] = "tubempc.RunInfo"

    seq: int = _f(_K_SEQ, "publisher sequence number")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    scenario: dict = _f(_K_SCENARIO, "scenario (JSON-able map)")
    robots: tuple = _f(_K_ROBOTS, "robot ids")
    clock: str = _f(_K_TOKEN, "lockstep | realtime")
    run: str = _f(_K_NONCE, "this run's nonce, carried by its states and commands; v2", default="")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Heartbeat(Message):
    """A service's application heartbeat on ``tubempc/beat/<service>``: published from its
    own loop every period (``seq`` counts them), so that a loop that is stuck shows although
    the service's Zenoh session (and its liveliness token) lives on."""

    SCHEMA: ClassVar[str] = "tubempc.Heartbeat"

    seq: int = _f(_K_SEQ, "beat counter")
    stamp_ns: int = _f(_K_STAMP, "publication time [ns]")
    service: str = _f(_K_NAME, "service name")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.SCHEMA: cls
    for cls in (
        State, Command, Diagnostics, DesignInfo, Event, RunInfo, Heartbeat, SystemState,
        SystemCommand,
    )
}
"""Schema name → message class."""


def _compile_post_init(cls: type[Message]) -> Callable[[Message], None]:
    """``Message.__post_init__`` unrolled for ``cls``: the same checks in the same order, minus
    the loop's per-field overhead (~0.15 µs a field, 2 µs for a Diagnostics). A subclass of
    ``cls`` may have more fields: it gets the generic loop."""
    ns: dict[str, Any] = {
        "_set": object.__setattr__,
        "_cls": cls,
        "_generic": Message.__post_init__,
    }
    lines = [
        "def __post_init__(self):",
        "    if type(self) is not _cls:",
        "        return _generic(self)",
    ]
    for i, (name, check, _) in enumerate(_table(cls)):
        ns[f"_check{i}"] = check
        lines.append(f"    _set(self, {name!r}, _check{i}(self.{name}, {name!r}))")
    exec("\n".join(lines), ns)  # the text is built from the class's field names only
    fn = ns["__post_init__"]
    fn.__qualname__ = f"{cls.__qualname__}.__post_init__"
    return fn


for _cls in MESSAGE_TYPES.values():
    _cls.__post_init__ = _compile_post_init(_cls)  # type: ignore[method-assign]
del _cls


# --------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    """Encode a message as a msgpack map (see the module docstring)."""
    cls = type(msg)
    if cls not in _ENCODE_TABLES:  # not one of ours exactly: the general path
        if not isinstance(msg, Message) or cls.SCHEMA not in MESSAGE_TYPES:
            raise MessageError(f"not a tubempc message: {cls.__name__}", field="_t")
        return msgpack.packb(msg.to_dict(), use_bin_type=True)
    # Same map as ``to_dict`` (same key order, so the same bytes), from a precomputed table.
    # The fields were validated on construction and are immutable: nothing to re-check.
    out: dict[str, Any] = {_TAG: cls.SCHEMA, _VERSION: SCHEMA_VERSION}
    for name, is_array in _ENCODE_TABLES[cls]:
        value = getattr(msg, name)
        out[name] = value.tolist() if is_array else value
    return msgpack.packb(out, use_bin_type=True)


# For the exact message classes: (name, is_array) per field, where every value of an is_array
# field is an ndarray (the checks make sure). RunInfo.robots (a tuple) keeps the general path.
_ENCODE_TABLES: dict[type, tuple[tuple[str, bool], ...]] = {
    cls: tuple((name, is_array) for name, _, is_array in _table(cls))
    for cls in MESSAGE_TYPES.values()
    if cls is not RunInfo
}

def command_digest(cmd: Command) -> str:
    """A short digest (16 hex digits) of a command's canonical encoding: what the plant
    records in ``State.applied`` for the command it applied, so that a recording tells which
    of the commands for a step moved the robot."""
    return hashlib.blake2b(encode(cmd), digest_size=8).hexdigest()


# Exact key set of each message's payload map, for decode's fast path.
_PAYLOAD_KEYS: dict[type, frozenset[str]] = {
    cls: frozenset((_TAG, _VERSION, *(name for name, _, _ in _table(cls))))
    for cls in MESSAGE_TYPES.values()
}


_NEW_IN_V2 = frozenset({SystemState, SystemCommand})
"""The generic messages (any system): version 2 only; on the wire a field with a default may
be left out (an outside plant need not send what it has not got: ``theta_preview``,
``u_applied``, ``run``, ``applied``, ``ref_k``, ``status``)."""

_DEFAULTED: dict[type, frozenset[str]] = {
    cls: frozenset(
        f.name
        for f in dataclasses.fields(cls)
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
    )
    for cls in _NEW_IN_V2
}

# The classes whose version 1 payload has the same keys as version 2 (nothing was added).
_SAME_IN_V1 = frozenset(
    cls for cls, ks in _PAYLOAD_KEYS.items() if not ks & ADDED_IN_V2 and cls not in _NEW_IN_V2
)


def _unpack(data: Any) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(data).__name__}", field="payload")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(
            f"payload larger than {MAX_PAYLOAD_BYTES} bytes ({len(data)})", field="payload"
        )
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=MAX_PAYLOAD_BYTES,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_ARRAY_LEN,
            max_ext_len=0,
        )
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise MessageError(f"not a msgpack document: {exc}", field="payload") from exc
    if not isinstance(obj, dict):
        raise MessageError(f"must be a msgpack map, got {type(obj).__name__}", field="payload")
    # A key given twice is kept once by msgpack (the last wins): other readers of the same
    # bytes may keep the first, so such a payload means different things to different readers.
    if len(obj) != _map_header_len(data):
        raise MessageError("a map key appears more than once", field="payload")
    if any(type(v) is dict for v in obj.values()):  # nested maps (RunInfo.scenario): a 2nd pass
        msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=MAX_PAYLOAD_BYTES,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_ARRAY_LEN,
            max_ext_len=0,
            object_pairs_hook=_unique_pairs,
        )
    return obj


def _map_header_len(data: Any) -> int:
    """The entry count written in the header of the top-level msgpack map of ``data``."""
    b = data[0]
    if 0x80 <= b <= 0x8F:  # fixmap
        return b & 0x0F
    if b == 0xDE:  # map 16
        return int.from_bytes(bytes(data[1:3]), "big")
    return int.from_bytes(bytes(data[1:5]), "big")  # map 32 (0xDF): nothing else is a map


def _unique_pairs(pairs: list) -> dict:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise MessageError("a map key appears more than once", field="payload")
    return out


def _type_of(obj: dict) -> type[Message]:
    tag = obj.get(_TAG)
    if not isinstance(tag, str) or tag not in MESSAGE_TYPES:
        raise MessageError(f"unknown message type {tag!r:.80}", field=_TAG)
    return MESSAGE_TYPES[tag]


def peek_type(data: Any) -> type[Message]:
    """The message class named by a payload's tag, without validating its fields."""
    return _type_of(_unpack(data))


def decode(data: Any, expected_type: type[Message] | None = None) -> Message:
    """Decode and validate a payload; raise :class:`MessageError` naming the field on any fault.

    ``expected_type``, if given, is the only class accepted (``field="_t"`` otherwise).
    Any malformed input raises :class:`MessageError` only: an unexpected exception of a field
    check is wrapped (its cause kept).
    """
    try:
        return _decode(data, expected_type)
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - callers rely on MessageError only
        raise MessageError(
            f"malformed payload: {type(exc).__name__}: {exc}"[:300], field="payload"
        ) from exc


def _decode(data: Any, expected_type: type[Message] | None) -> Message:
    obj = _unpack(data)
    tag = obj.get(_TAG)
    cls = MESSAGE_TYPES.get(tag) if type(tag) is str else None
    if cls is not None and obj.keys() == _PAYLOAD_KEYS[cls]:
        # Fast path: exactly the expected keys (so all are str, none missing, none extra); the
        # remaining checks run in the same order as below.
        if expected_type is not None and cls is not expected_type:
            raise MessageError(f"expected {expected_type.SCHEMA}, got {cls.SCHEMA}", field=_TAG)
        version = obj.pop(_VERSION)
        # msgpack yields only exact ints (never bools or subclasses), so this is _is_int().
        if type(version) is not int or not (
            version == SCHEMA_VERSION or (version == 1 and cls in _SAME_IN_V1)
        ):
            raise MessageError(
                f"unsupported schema version {version!r:.40} (expected {SCHEMA_VERSION})",
                field=_VERSION,
            )
        del obj[_TAG]
        return cls(**obj)
    for key in obj:
        if not isinstance(key, str):
            raise MessageError(
                f"map keys must be strings, got {type(key).__name__} {key!r:.40}",
                field=f"key {key!r:.40}",
            )
    cls = _type_of(obj)
    if expected_type is not None and cls is not expected_type:
        raise MessageError(f"expected {expected_type.SCHEMA}, got {cls.SCHEMA}", field=_TAG)
    version = obj.get(_VERSION)
    if not _is_int(version) or version not in READABLE_VERSIONS:
        raise MessageError(
            f"unsupported schema version {version!r:.40} (expected {SCHEMA_VERSION})",
            field=_VERSION,
        )
    if version != SCHEMA_VERSION and cls in _NEW_IN_V2:
        raise MessageError(f"{cls.SCHEMA} exists since version 2", field=_VERSION)
    names = [f.name for f in dataclasses.fields(cls)]
    if version != SCHEMA_VERSION:  # version 1: the fields added since take their defaults
        names = [n for n in names if n not in ADDED_IN_V2]
    if cls in _NEW_IN_V2:  # the generic messages: a field with a default may be left out
        names = [n for n in names if n in obj or n not in _DEFAULTED[cls]]
    for name in names:
        if name not in obj:
            raise MessageError("missing", field=name)
    extra = sorted(set(obj) - set(names) - {_TAG, _VERSION})
    if extra:
        raise MessageError(f"unexpected field in {cls.SCHEMA}", field=str(extra[0])[:64])
    return cls(**{name: obj[name] for name in names})


def schema_json(cls: type[Message]) -> dict:
    """The JSON Schema (draft 2020-12) of a message class's payload map.

    Used as the MCAP schema record (encoding ``jsonschema``). It describes the map that msgpack
    carries; numeric bounds are included, finiteness is implied (msgpack floats may be NaN,
    JSON numbers cannot).
    """
    if not (isinstance(cls, type) and cls.SCHEMA in MESSAGE_TYPES):
        raise MessageError(f"not a tubempc message class: {cls!r}", field="_t")
    props: dict[str, Any] = {
        _TAG: {"const": cls.SCHEMA},
        _VERSION: {"const": SCHEMA_VERSION},
    }
    for f in dataclasses.fields(cls):
        props[f.name] = dict(f.metadata["kind"].schema, description=f.metadata["doc"])
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"urn:tubempc:{cls.SCHEMA}:v{SCHEMA_VERSION}",
        "title": cls.SCHEMA,
        "description": (cls.__doc__ or "").strip().splitlines()[0],
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


# --------------------------------------------------------------------------------------------
# Bursts: many messages of one type at once (a fleet controller's tick)
# --------------------------------------------------------------------------------------------
#
# The same validation as :func:`decode` / the constructors, done column by column over the
# burst (one numpy check per array field instead of one per message), and the same bytes as
# :func:`encode`. They only *accept* on their own: whatever a column check does not accept as
# is goes through the per-message path, which accepts or refuses exactly as it always did and
# words the error.

_UNPACK_KW = dict(
    raw=False,
    strict_map_key=True,
    use_list=True,
    max_str_len=MAX_PAYLOAD_BYTES,
    max_bin_len=MAX_PAYLOAD_BYTES,
    max_array_len=MAX_ARRAY_LEN,
    max_map_len=MAX_ARRAY_LEN,
    max_ext_len=0,
)
_INTS = frozenset((int,))  # exact type: bools (and int subclasses) take the per-message path
_VALID_TEXT: dict[str, dict[str, bool]] = {"name": {}, "hash": {}, "token": {}}
"""Strings already checked by a column check, per kind (a fleet sends the same robot ids,
run nonce and statuses at every tick); bounded, emptied when full."""


_VALID_SET: dict[str, set[str]] = {"name": set(), "hash": set(), "token": set()}
"""The accepted strings of :data:`_VALID_TEXT`, as sets (a column is checked in one call)."""


def _texts_valid(kind: str, column: Sequence[Any]) -> bool:
    """Would the per-message check of ``kind`` accept every value of ``column``?"""
    return _VALID_SET[kind].issuperset(column) or all(_valid_text(kind, v) for v in column)


def _valid_text(kind: str, value: Any) -> bool:
    """Would the per-message check of ``kind`` accept ``value`` unchanged? (cached)"""
    cache = _VALID_TEXT[kind]
    ok = cache.get(value) if type(value) is str else False
    if ok is None:
        try:
            if kind == "name":
                check_name(value, "x")
            elif kind == "hash":
                _check_str(value, "x", MAX_HASH_LEN, _HASH_RE)
            else:
                _check_str(value, "x", MAX_TOKEN_LEN, _TOKEN_RE)
            ok = True
        except MessageError:
            ok = False
        if len(cache) >= 100_000:
            cache.clear()
            _VALID_SET[kind].clear()
        cache[value] = ok
        if ok:
            _VALID_SET[kind].add(value)
    return bool(ok)


def _int_column(col: list, lo: int, hi: int) -> bool:
    return _INTS.issuperset(map(type, col)) and (not col or (min(col) >= lo and max(col) <= hi))


def _ms_column(col: list) -> bool:
    return _FLOATS.issuperset(map(type, col)) and (
        not col or (math.isfinite(sum(col)) and min(col) >= 0.0 and max(col) <= MAX_DURATION_MS)
    )


def _float_rows(rows: list, width: int, lo: float, hi: float, hi_open: bool = False):
    """``rows`` (lists of exact floats, each ``width`` long, finite, in bounds) as one
    ``(len(rows), width)`` float64 array, or ``None`` when any row is not such a list."""
    if not rows:
        return np.empty((0, width))
    if not (_LIST_ONLY.issuperset(map(type, rows)) and set(map(len, rows)) == {width}):
        return None
    flat = list(_chain(rows))
    if not _FLOATS.issuperset(map(type, flat)):
        return None
    a = np.array(flat, dtype=np.float64).reshape(len(rows), width)
    if not np.isfinite(a).all() or a.min() < lo or a.max() > hi or (hi_open and a.max() >= hi):
        return None
    return a


_LIST_ONLY = frozenset((list,))
_STATUS_SET = frozenset(STATE_STATUSES)
_chain = itertools.chain.from_iterable
_STATE_KEYS_V2 = None  # set below, after _PAYLOAD_KEYS


def decode_states(payloads: Sequence[Any]) -> list[State | MessageError]:
    """Decode a burst of ``State`` payloads: one :class:`State` per payload, or the
    :class:`MessageError` :func:`decode` raises for it (in its place, not raised).

    The same states and the same refusals as ``decode(p, State)`` for each ``p``; what the
    burst's column checks do not accept (another version, a bool or an int where a float is
    expected, any invalid value) is decoded payload by payload. The array fields of the
    states are read-only rows of one array per field.
    """
    out: list[Any] = [None] * len(payloads)
    objs: list[dict] = []
    where: list[int] = []
    unpackb = msgpack.unpackb
    for j, data in enumerate(payloads):
        obj = None
        if type(data) is bytes and len(data) <= MAX_PAYLOAD_BYTES and data[:1] and (
            0x80 <= data[0] <= 0x8F or data[0] in (0xDE, 0xDF)
        ):
            try:
                obj = unpackb(data, **_UNPACK_KW)
            except Exception:  # noqa: BLE001 - the per-message path words it
                obj = None
            if (
                type(obj) is not dict
                or obj.keys() != _STATE_KEYS_V2
                or len(obj) != (data[0] & 0x0F if data[0] <= 0x8F else _map_header_len(data))
                or obj[_TAG] != State.SCHEMA
                or obj[_VERSION] != SCHEMA_VERSION
                or type(obj[_VERSION]) is not int
            ):
                obj = None
        if obj is None:
            out[j] = _decode_or_error(data)
        else:
            objs.append(obj)
            where.append(j)
    if not objs:
        return out
    states = _states_of_columns(objs)
    if states is None:  # a column the burst checks do not accept: message by message
        for j in where:
            out[j] = _decode_or_error(payloads[j])
        return out
    for j, st in zip(where, states):
        out[j] = st
    return out


def _decode_or_error(data: Any) -> State | MessageError:
    try:
        return decode(data, State)  # type: ignore[return-value]
    except MessageError as e:
        return e


def _states_of_columns(objs: list[dict]) -> list[State] | None:
    """The states of unpacked maps with exactly the State keys, every field checked column by
    column; ``None`` if a column is not accepted as is (then the caller decodes one by one)."""
    col = {name: [o[name] for o in objs] for name in ("robot", "status", "run", "applied")}
    if not (
        _texts_valid("name", col["robot"])
        and _STATUS_SET.issuperset(col["status"])
        and _texts_valid("hash", col["run"])
        and _texts_valid("hash", col["applied"])
    ):
        return None
    seq = [o["seq"] for o in objs]
    stamp = [o["stamp_ns"] for o in objs]
    k = [o["k"] for o in objs]
    ref_k = [o["ref_k"] for o in objs]
    t = [o["t"] for o in objs]
    if not (
        _int_column(seq, 0, INT64_MAX)
        and _int_column(stamp, 0, INT64_MAX)
        and _int_column(k, 0, MAX_STEP)
        and _int_column(ref_k, -1, MAX_STEP)
        and _FLOATS.issuperset(map(type, t))
        and math.isfinite(sum(t))
        and min(t) >= 0.0
        and max(t) <= MAX_TIME_S
    ):
        return None
    pose = _float_rows([o["pose"] for o in objs], 3, -MAX_ABS_VALUE, MAX_ABS_VALUE)
    slip = _float_rows([o["slip_measured"] for o in objs], 2, 0.0, 1.0, hi_open=True)
    V = _float_rows([o["V_applied"] for o in objs], 2, -MAX_SET_POINT, MAX_SET_POINT)
    if pose is None or slip is None or V is None:
        return None
    for a in (pose, slip, V):
        a.setflags(write=False)
    new, put = object.__new__, object.__setattr__
    out = []
    for j, o in enumerate(objs):
        st = new(State)
        put(st, "robot", o["robot"])
        put(st, "seq", o["seq"])
        put(st, "stamp_ns", o["stamp_ns"])
        put(st, "k", o["k"])
        put(st, "t", o["t"])
        put(st, "pose", pose[j])
        put(st, "slip_measured", slip[j])
        put(st, "V_applied", V[j])
        put(st, "status", o["status"])
        put(st, "run", o["run"])
        put(st, "applied", o["applied"])
        put(st, "ref_k", o["ref_k"])
        out.append(st)
    return out


_STATE_KEYS_V2 = _PAYLOAD_KEYS[State]


def _rows_ok(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Per row of ``a`` (2-D): every entry finite and in ``[lo, hi]``."""
    if a.shape[1] == 0:
        return np.ones(a.shape[0], bool)
    with np.errstate(invalid="ignore"):
        return np.isfinite(a).all(axis=1) & (a >= lo).all(axis=1) & (a <= hi).all(axis=1)


def encode_commands(
    robot: Sequence[str],
    seq: Sequence[int],
    stamp_ns: int,
    k: Sequence[int],
    V: np.ndarray,
    u: np.ndarray,
    e: np.ndarray,
    status: Sequence[str],
    step_time_ms: float,
    design_hash: str,
    run: Sequence[str],
) -> list[bytes | MessageError]:
    """``encode(Command(...))`` of many commands at once (row ``j`` of every column; one
    ``stamp_ns``, ``step_time_ms`` and ``design_hash`` for all): the same bytes, or in a row's
    place the :class:`MessageError` its ``Command`` raises."""
    V, u, e = (np.asarray(a, np.float64) for a in (V, u, e))
    M = len(robot)
    good = (
        _rows_ok(V, -MAX_SET_POINT, MAX_SET_POINT)
        & _rows_ok(u, -MAX_ABS_VALUE, MAX_ABS_VALUE)
        & _rows_ok(e, -MAX_ABS_VALUE, MAX_ABS_VALUE)
    )
    scalars_ok = (
        type(stamp_ns) is int
        and 0 <= stamp_ns <= INT64_MAX
        and type(step_time_ms) is float
        and 0.0 <= step_time_ms <= MAX_DURATION_MS
        and _valid_text("hash", design_hash)
        and V.shape[1:] == (2,)
        and u.shape[1:] == (2,)
        and e.shape[1:] == (3,)
    )
    Vl, ul, el = V.tolist(), u.tolist(), e.tolist()
    columns_ok = (
        scalars_ok
        and _int_column(list(seq), 0, INT64_MAX)
        and _int_column(list(k), 0, MAX_STEP)
        and _texts_valid("name", robot)
        and _texts_valid("token", status)
        and _texts_valid("hash", run)
    )
    good = good.tolist()
    packb = msgpack.Packer(use_bin_type=True).pack
    out: list[Any] = []
    for j in range(M):
        r, s, kj, st, rn = robot[j], seq[j], k[j], status[j], run[j]
        if good[j] and (
            columns_ok
            or (
                scalars_ok
                and _valid_text("name", r)
                and type(s) is int
                and 0 <= s <= INT64_MAX
                and type(kj) is int
                and 0 <= kj <= MAX_STEP
                and _valid_text("token", st)
                and _valid_text("hash", rn)
            )
        ):
            out.append(
                packb(
                    {
                        _TAG: "tubempc.Command",
                        _VERSION: SCHEMA_VERSION,
                        "robot": r,
                        "seq": s,
                        "stamp_ns": stamp_ns,
                        "k": kj,
                        "V": Vl[j],
                        "u": ul[j],
                        "e": el[j],
                        "status": st,
                        "step_time_ms": step_time_ms,
                        "design_hash": design_hash,
                        "run": rn,
                    }
                )
            )
            continue
        try:  # the constructor's checks word the refusal
            out.append(
                encode(
                    Command(
                        robot=r, seq=s, stamp_ns=stamp_ns, k=kj, V=V[j], u=u[j], e=e[j],
                        status=st, step_time_ms=step_time_ms, design_hash=design_hash, run=rn,
                    )
                )
            )
        except MessageError as exc:
            out.append(exc)
    return out


def encode_diagnostics(
    robot: Sequence[str],
    seq: Sequence[int],
    stamp_ns: int,
    k: Sequence[int],
    qp_status: Sequence[str],
    qp_iterations: Sequence[int],
    qp_time_ms: Sequence[float],
    tube_time_ms: Sequence[float],
    fallback: Sequence[str],
    tube_support: np.ndarray,
    tightened_x_b: np.ndarray,
    tightened_u_b: np.ndarray,
    nominal_state: np.ndarray,
    nominal_plan: np.ndarray,
    has_plan: Sequence[bool],
) -> list[bytes | MessageError]:
    """``encode(Diagnostics(...))`` of many at once, as :func:`encode_commands`: the array
    columns are 2-D (a row per message); row ``j`` of ``nominal_plan`` is sent only where
    ``has_plan[j]`` (elsewhere the QP was not solved: an empty plan)."""
    arrays = [
        np.asarray(a, np.float64)
        for a in (tube_support, tightened_x_b, tightened_u_b, nominal_plan)
    ]
    ns = np.asarray(nominal_state, np.float64)
    good = _rows_ok(ns, -MAX_ABS_VALUE, MAX_ABS_VALUE) if ns.shape[1:] == (3,) else None
    for i, a in enumerate(arrays):
        if a.ndim != 2 or a.shape[1] > MAX_ARRAY_LEN or a.shape[0] != ns.shape[0]:
            good = None
        elif good is not None:
            ok = _rows_ok(a, -MAX_ABS_VALUE, MAX_ABS_VALUE)
            good &= ok | ~np.asarray(has_plan, bool) if i == 3 else ok
    scalars_ok = type(stamp_ns) is int and 0 <= stamp_ns <= INT64_MAX and good is not None
    lists = [a.tolist() for a in arrays] + [ns.tolist()] if scalars_ok else None
    columns_ok = (
        scalars_ok
        and _int_column(list(seq), 0, INT64_MAX)
        and _int_column(list(k), 0, MAX_STEP)
        and _int_column(list(qp_iterations), 0, MAX_ITERATIONS)
        and _ms_column(list(qp_time_ms))
        and _ms_column(list(tube_time_ms))
        and _texts_valid("name", robot)
        and _texts_valid("token", qp_status)
        and _texts_valid("token", fallback)
    )
    good = good.tolist() if good is not None else None
    packb = msgpack.Packer(use_bin_type=True).pack
    out: list[Any] = []
    empty: list = []
    for j in range(len(robot)):
        r, s, kj, qs, it, fb = robot[j], seq[j], k[j], qp_status[j], qp_iterations[j], fallback[j]
        qt, tt = qp_time_ms[j], tube_time_ms[j]
        if scalars_ok and good[j] and (
            columns_ok
            or (
                _valid_text("name", r)
                and type(s) is int
                and 0 <= s <= INT64_MAX
                and type(kj) is int
                and 0 <= kj <= MAX_STEP
                and _valid_text("token", qs)
                and type(it) is int
                and 0 <= it <= MAX_ITERATIONS
                and type(qt) is float
                and 0.0 <= qt <= MAX_DURATION_MS
                and type(tt) is float
                and 0.0 <= tt <= MAX_DURATION_MS
                and _valid_text("token", fb)
            )
        ):
            out.append(
                packb(
                    {
                        _TAG: "tubempc.Diagnostics",
                        _VERSION: SCHEMA_VERSION,
                        "robot": r,
                        "seq": s,
                        "stamp_ns": stamp_ns,
                        "k": kj,
                        "qp_status": qs,
                        "qp_iterations": it,
                        "qp_time_ms": qt,
                        "tube_time_ms": tt,
                        "fallback": fb,
                        "tube_support": lists[0][j],
                        "tightened_x_b": lists[1][j],
                        "tightened_u_b": lists[2][j],
                        "nominal_state": lists[4][j],
                        "nominal_plan": lists[3][j] if has_plan[j] else empty,
                    }
                )
            )
            continue
        try:
            out.append(
                encode(
                    Diagnostics(
                        robot=r, seq=s, stamp_ns=stamp_ns, k=kj, qp_status=qs,
                        qp_iterations=it, qp_time_ms=qt, tube_time_ms=tt, fallback=fb,
                        tube_support=arrays[0][j], tightened_x_b=arrays[1][j],
                        tightened_u_b=arrays[2][j], nominal_state=ns[j],
                        nominal_plan=arrays[3][j] if has_plan[j] else np.empty(0),
                    )
                )
            )
        except MessageError as exc:
            out.append(exc)
    return out
