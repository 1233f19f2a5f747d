"""What a Zenoh router's own log says about who came, who was refused and what was denied.

Zenoh logs through Rust's ``tracing``: links and authentication at ``debug`` level of its
transport, every access-control decision at ``trace`` level of its interceptor. Neither is
worth reading raw on a router that routes a fleet, and at ``info`` Zenoh says none of it. So
``tubempc router --log-level info`` asks Zenoh for exactly those targets
(:func:`zenoh_filter`) and :class:`RouterLog` turns their lines into one line per event:

``link opened``   a session's transport accepted (its id, what it is, its address);
``link closed``   that transport closed;
``link refused``  an attempt that did not authenticate (no credentials, an unknown user, a
                  wrong password, a connection closed before the handshake — a port probe —,
                  or another failure of the handshake), with its address;
``denied``        a message of an authenticated session that the access control refused:
                  user, session, action, key. The same (user, action, key) is reported once,
                  then at most once per :data:`DENIED_EVERY_S` with how many more there were
                  (a peer that floods with denied puts does not flood the log).

Zenoh evaluates every action once for each key it first sees ("caching permissions"); those
evaluations are not attempts and are not reported. Pure text in, text out: no Zenoh here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

__all__ = ["LEVELS", "DENIED_EVERY_S", "zenoh_filter", "RouterLog"]

LEVELS = ("error", "warn", "info", "debug", "trace")
"""The router's log levels: ``error``/``warn`` Zenoh's own problems only; ``info`` also
links, refusals and denials (:class:`RouterLog`); ``debug``/``trace`` Zenoh's whole log at
that level, as it writes it."""

DENIED_EVERY_S = 5.0
"""Shortest interval between two reports of the same denial [s]."""

_TARGETS_INFO = (
    "zenoh_link_tcp=debug",
    "zenoh_link_tls=debug",
    "zenoh_link_quic=debug",
    "zenoh_transport::unicast::establishment=debug",
    "zenoh_transport::unicast::manager=debug",
    "zenoh_transport::unicast::universal::transport=debug",
    "zenoh::net::routing::interceptor::access_control=trace",
)


def zenoh_filter(level: str) -> str:
    """The ``tracing`` filter (``RUST_LOG`` syntax) that gives ``level``'s lines."""
    if level not in LEVELS:
        raise ValueError(f"log level {level!r}: one of {', '.join(LEVELS)}")
    if level == "info":
        return ",".join(("warn", *_TARGETS_INFO))
    return level


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# "2026-12-23T20:42:20.257949Z TRACE  rx-0 ThreadId(08) span...: target: message"
_LINE = re.compile(
    r"^(?P<time>\S+)\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?P<thread>.*?ThreadId\(\d+\))"
    r"\s+(?P<rest>.*)$"
)
_ACCEPTED = re.compile(r"Accepted \w+ connection on \S+: (?P<addr>\S+)")
_OPENED = re.compile(
    r"New transport opened between \w+ and (?P<peer>\w+) - whatami: (?P<what>\w+)"
)
_CLOSING = re.compile(r"Closing transport with peer: (?P<peer>\w+)")
_REFUSED = re.compile(r"establishment::accept: (?P<why>.*?)(?: at \S+:\d+\.?)?$")
_CACHING = re.compile(r"caching permissions for `(?P<key>[^`]*)`")
_DECISION = re.compile(
    r"(?P<zid>\w+) on (?P<subject>\S+) is (?P<verdict>authorized|unauthorized) to "
    r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)$"
)
_USER = re.compile(r"Username\(([^)]*)\)")

_REASONS = (
    ("Invalid password", "wrong password"),
    ("Invalid user", "unknown user"),
    ("Expected extension", "no credentials (the router asks for a user and password)"),
    ("early eof", "closed before the handshake"),
)


def _reason(text: str) -> str:
    for needle, reason in _REASONS:
        if needle in text:
            return reason
    return text.strip()[:200]


@dataclass
class _Denied:
    last_s: float
    more: int = 0


@dataclass
class RouterLog:
    """Zenoh's log lines in (:meth:`feed`), the router's events out, one line each.

    ``level`` ``info`` keeps the events (and Zenoh's own warnings and errors); ``debug`` and
    ``trace`` pass every line on as Zenoh wrote it (without colour codes)."""

    level: str = "info"
    _addr: dict = field(default_factory=dict)  # thread → the address it accepted last
    _caching: dict = field(default_factory=dict)  # thread → key being cached
    _denied: dict = field(default_factory=dict)  # (user, action, key) → _Denied

    def __post_init__(self) -> None:
        zenoh_filter(self.level)  # (an unknown level refused here)

    def feed(self, line: str, now_s: float) -> list[str]:
        """The lines to write for one of Zenoh's (``now_s``: a monotonic clock, for the
        denials' rate)."""
        line = _ANSI.sub("", line).rstrip("\n")
        if not line.strip():
            return []
        if self.level in ("debug", "trace"):
            return [line]
        match = _LINE.match(line)
        if match is None:  # (a continuation, or not Zenoh's)
            return [line] if self.level == "info" else []
        lvl, thread, rest = match["level"], match["thread"], match["rest"]
        stamp = match["time"]
        if lvl in ("WARN", "ERROR"):
            return [line]
        if self.level != "info":
            return []
        event = self._event(thread, rest, now_s)
        return [f"{stamp} {event}"] if event else []

    def _event(self, thread: str, rest: str, now_s: float) -> str | None:
        if m := _CACHING.search(rest):
            self._caching[thread] = m["key"]
            return None
        if m := _DECISION.search(rest):
            return self._decision(thread, m, now_s)
        self._caching.pop(thread, None)
        if m := _ACCEPTED.search(rest):
            self._addr[thread] = m["addr"].rstrip(".")
            return None
        if m := _OPENED.search(rest):
            came = self._addr.pop(thread, None)
            where = f"from {came}" if came else "(a link this router opened)"
            return f"link opened   session {m['peer'][:8]} ({m['what']}) {where}"
        if m := _CLOSING.search(rest):
            return f"link closed   session {m['peer'][:8]}"
        if "establishment::accept:" in rest and "New transport" not in rest:
            why = _REFUSED.search(rest)
            reason = _reason(why["why"] if why else rest)
            return f"link refused  from {self._addr.get(thread, '?')}: {reason}"
        return None

    def _decision(self, thread: str, m: re.Match, now_s: float) -> str | None:
        if self._caching.get(thread) == m["key"]:
            return None  # Zenoh evaluating every action for a key it first sees
        self._caching.pop(thread, None)
        if m["verdict"] != "unauthorized":
            return None
        user = _USER.search(m["subject"])
        who = user.group(1) if user else "(no user)"
        what = (who, m["action"], m["flow"], m["key"])
        seen = self._denied.get(what)
        if seen is not None and now_s - seen.last_s < DENIED_EVERY_S:
            seen.more += 1
            return None
        more = f" (and {seen.more} more since)" if seen is not None and seen.more else ""
        self._denied[what] = _Denied(now_s)
        if len(self._denied) > 10_000:  # (bounded: the oldest forgotten)
            self._denied.pop(next(iter(self._denied)))
        return (f"denied        {who} (session {m['zid'][:8]}) {m['action']} ({m['flow']}) "
                f"on {m['key']}{more}")  # fmt: skip
