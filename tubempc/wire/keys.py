"""Every Zenoh key expression of tubempc, built and parsed in one place (see ``docs/wire.md``).

Plain strings only: this module does not import Zenoh. The key space is::

    tubempc/<robot>/state | cmd | diag     per-agent control loop (a robot's or any system's)
    tubempc/design/artefact                queryable: the design artefact bytes
    tubempc/design/info                    DesignInfo announcement
    tubempc/events/<service>               Event
    tubempc/run/info                       RunInfo
    tubempc/alive/<service>                liveliness tokens (no payload)
    tubempc/beat/<service>                 Heartbeat (a service's loop is alive)

Robot ids and service names match :data:`tubempc.wire.messages.ROBOT_ID_PATTERN`; robot ids may not
be one of :data:`tubempc.wire.messages.RESERVED_NAMES` (``design``, ``events``, ``run``, ``alive``),
so a robot key never collides with tubempc's own keys.
"""

from __future__ import annotations

import fnmatch
import re

from ..errors import MessageError
from . import messages as m

__all__ = [
    "robot_order",
    "matches",
    "PREFIX",
    "ALL",
    "DESIGN",
    "DESIGN_INFO",
    "RUN_INFO",
    "ROBOT_KINDS",
    "KINDS",
    "state",
    "cmd",
    "diag",
    "events",
    "alive",
    "beat",
    "all_beats",
    "all_states",
    "all_cmds",
    "all_diags",
    "all_events",
    "all_alive",
    "robot_of",
    "kind_of",
    "service_of",
    "message_type_for_key",
    "message_types_for_key",
    "check_robot",
]

PREFIX = "tubempc"
ALL = f"{PREFIX}/**"
DESIGN = f"{PREFIX}/design/artefact"
DESIGN_INFO = f"{PREFIX}/design/info"
RUN_INFO = f"{PREFIX}/run/info"

ROBOT_KINDS = ("state", "cmd", "diag")
"""Kinds of the per-robot keys ``tubempc/<robot>/<kind>``."""

KINDS = (*ROBOT_KINDS, "design", "design_info", "events", "run_info", "alive", "beat")
"""Every value :func:`kind_of` can return."""

_PREFIX_RE = re.compile(r"[A-Za-z0-9_-]{1,63}")

_TYPE_OF_KIND: dict[str, type[m.Message] | None] = {
    "state": m.State,
    "cmd": m.Command,
    "diag": m.Diagnostics,
    "design": None,  # the artefact's own format (tubempc.artefact), served by a queryable
    "design_info": m.DesignInfo,
    "events": m.Event,
    "run_info": m.RunInfo,
    "alive": None,  # liveliness tokens carry no payload
    "beat": m.Heartbeat,
}


def check_robot(robot: str) -> str:
    """Return ``robot`` if it is a valid robot id, else raise :class:`MessageError`."""
    return m.check_name(robot, "robot")


def robot_order(robot: str) -> list:
    """Sort key of robot ids in natural order (``r2`` before ``r10``):
    ``sorted(robots, key=robot_order)``."""
    return [int(t) if t.isascii() and t.isdigit() else t
            for t in re.split(r"([0-9]+)", robot)]  # fmt: skip


def _robot_key(robot: str, kind: str) -> str:
    return f"{PREFIX}/{check_robot(robot)}/{kind}"


def state(robot: str) -> str:
    """``tubempc/<robot>/state`` (:class:`~tubempc.wire.messages.State`, plant → controller)."""
    return _robot_key(robot, "state")


def cmd(robot: str) -> str:
    """``tubempc/<robot>/cmd`` (:class:`~tubempc.wire.messages.Command`, controller → plant)."""
    return _robot_key(robot, "cmd")


def diag(robot: str) -> str:
    """``tubempc/<robot>/diag`` (:class:`~tubempc.wire.messages.Diagnostics`, controller →
    recorder)."""
    return _robot_key(robot, "diag")


def events(service: str) -> str:
    """``tubempc/events/<service>`` (:class:`~tubempc.wire.messages.Event`)."""
    return f"{PREFIX}/events/{m.check_name(service, 'service', reserved=False)}"


def run_keys(robots=(), services=("plant", "launcher", "design", "recorder")) -> list[str]:
    """The keys a run is made of: its announcement, the design's, the events of its
    ``services``, and every one of its agents' ``robots`` (``RunInfo.robots``) three keys —
    what a recorder reserves (``Intake.reserve``) so that made-up keys cannot crowd them
    out."""
    out = [RUN_INFO, DESIGN_INFO, *(events(s) for s in services)]
    for r in robots:
        out += [state(r), cmd(r), diag(r)]
    return out


def alive(service: str) -> str:
    """``tubempc/alive/<service>``: the liveliness token of a service instance."""
    return f"{PREFIX}/alive/{m.check_name(service, 'service', reserved=False)}"


def beat(service: str) -> str:
    """``tubempc/beat/<service>`` (:class:`~tubempc.wire.messages.Heartbeat`)."""
    return f"{PREFIX}/beat/{m.check_name(service, 'service', reserved=False)}"


def all_beats() -> str:
    """``tubempc/beat/*``: every service's heartbeat."""
    return f"{PREFIX}/beat/*"


def _all_robot(kind: str, fleet_prefix: str | None) -> str:
    if fleet_prefix is None:
        return f"{PREFIX}/*/{kind}"
    if not isinstance(fleet_prefix, str) or _PREFIX_RE.fullmatch(fleet_prefix) is None:
        raise MessageError(
            f"must match {_PREFIX_RE.pattern}, got {fleet_prefix!r:.80}", field="fleet_prefix"
        )
    # `$*` matches any characters inside one chunk: robots whose id starts with the prefix.
    return f"{PREFIX}/{fleet_prefix}$*/{kind}"


def all_states(fleet_prefix: str | None = None) -> str:
    """``tubempc/*/state``, or ``tubempc/<prefix>$*/state`` for the robots whose id starts
    with ``fleet_prefix`` (how several controller processes split a fleet)."""
    return _all_robot("state", fleet_prefix)


def all_cmds(fleet_prefix: str | None = None) -> str:
    """``tubempc/*/cmd`` (see :func:`all_states`)."""
    return _all_robot("cmd", fleet_prefix)


def all_diags(fleet_prefix: str | None = None) -> str:
    """``tubempc/*/diag`` (see :func:`all_states`)."""
    return _all_robot("diag", fleet_prefix)


def all_events() -> str:
    """``tubempc/events/*``."""
    return f"{PREFIX}/events/*"


def all_alive() -> str:
    """``tubempc/alive/*``: every service's liveliness token."""
    return f"{PREFIX}/alive/*"


def _parse(key: str) -> tuple[str, str | None]:
    """(kind, name) of a concrete tubempc key; ``name`` is the robot or service, if any."""
    if not isinstance(key, str):
        raise MessageError(f"must be a string, got {type(key).__name__}", field="key")
    parts = key.split("/")
    if len(parts) != 3 or parts[0] != PREFIX:
        raise MessageError(f"not a tubempc key: {key[:120]!r}", field="key")
    _, second, third = parts
    if second == "design":
        if third == "artefact":
            return "design", None
        if third == "info":
            return "design_info", None
    elif second == "run":
        if third == "info":
            return "run_info", None
    elif second in ("events", "alive", "beat"):
        m.check_name(third, "key", reserved=False)
        return second, third
    elif third in ROBOT_KINDS:
        m.check_name(second, "key")
        return third, second
    raise MessageError(f"not a tubempc key: {key[:120]!r}", field="key")


def kind_of(key: str) -> str:
    """The kind of a concrete key, one of :data:`KINDS`; :class:`MessageError` otherwise."""
    return _parse(key)[0]


def robot_of(key: str) -> str:
    """The robot id of ``tubempc/<robot>/state|cmd|diag``; :class:`MessageError` otherwise."""
    kind, name = _parse(key)
    if kind not in ROBOT_KINDS:
        raise MessageError(f"not a per-robot key: {key[:120]!r}", field="key")
    return str(name)


def service_of(key: str) -> str:
    """The service name of ``tubempc/events|alive|beat/<service>``."""
    kind, name = _parse(key)
    if kind not in ("events", "alive", "beat"):
        raise MessageError(f"not a per-service key: {key[:120]!r}", field="key")
    return str(name)


def message_type_for_key(key: str) -> type[m.Message] | None:
    """The message class published on a concrete key (on a per-agent key, the robot's: see
    :func:`message_types_for_key`), or ``None`` for keys that carry no
    :mod:`tubempc.wire.messages` payload (the design artefact, liveliness tokens).

    Raises :class:`MessageError` for a key outside the tubempc key space.
    """
    return _TYPE_OF_KIND[kind_of(key)]


def message_types_for_key(key: str) -> tuple[type[m.Message], ...]:
    """Every message class a concrete key may carry: a per-agent ``state`` key carries a
    robot's :class:`~tubempc.wire.messages.State` or any system's
    :class:`~tubempc.wire.messages.SystemState` (``cmd`` likewise); other keys one class, or none
    (``()``). :class:`MessageError` for a key outside the tubempc key space."""
    kind = kind_of(key)
    if kind in m.AGENT_TYPES:  # per-agent keys: the robot's, any system's, a kind's own
        return tuple(m.AGENT_TYPES[kind])
    cls = _TYPE_OF_KIND[kind]
    return () if cls is None else (cls,)


def matches(key: str, pattern: str) -> bool:
    """Whether ``key`` matches the key expression ``pattern``: ``*`` one chunk
    (``tubempc/*/state``), ``**`` any number of chunks (``tubempc/**``), ``$*`` or ``*``
    inside a chunk any characters of that chunk (``tubempc/r$*/cmd``). In time
    ``len(key chunks) × len(pattern chunks)``, however many ``**`` the pattern has."""
    chunks, pat = key.split("/"), pattern.split("/")
    # match[j]: whether chunks[i:] match pat[j:], for the current i (from the end back)
    match = [False] * len(pat) + [True]  # i = len(chunks): only a tail of "**" matches
    for j in range(len(pat) - 1, -1, -1):
        match[j] = pat[j] == "**" and match[j + 1]
    for i in range(len(chunks) - 1, -1, -1):
        nxt = match  # (chunks[i + 1:])
        match = [False] * len(pat) + [False]
        for j in range(len(pat) - 1, -1, -1):
            head = pat[j]
            if head == "**":  # none of the chunks from i, or chunk i and more
                match[j] = match[j + 1] or nxt[j]
            else:
                glob = head.replace("$*", "*")
                ok = chunks[i] == head or ("*" in glob and fnmatch.fnmatchcase(chunks[i], glob))
                match[j] = ok and nxt[j + 1]
    return match[0]
