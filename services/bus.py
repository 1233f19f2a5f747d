"""The Zenoh adapter: configuration, sessions, the QoS of each key, publishing, subscribing,
queries, liveliness, stop signals.

The only module of the project that imports ``zenoh``, and the only code that touches a Zenoh
object: a service holds the handles this module returns (a session, a publisher, a
subscription) and hands them back to it (:func:`put_bytes`, :func:`close`); what arrives is a
:class:`Received` (key, payload, size, time), what a query answers a :class:`Reply`. Thin on
purpose: key expressions come from :mod:`tubempc.wire.keys`, payloads from
:mod:`tubempc.wire.messages`; the QoS table below is explained in ``docs/wire.md``.

Rule of the table: every publication uses congestion control ``DROP``. With ``BLOCK`` a
subscriber that cannot keep up (a slow recorder) back-pressures the router and, after
``congestion_control/block/wait_before_close``, gets its transport closed; either way one slow
reader would slow or break the control loop. Rare announcements (design info, run info) are
re-published by their owners instead, and the design artefact itself travels by query.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

import zenoh

from tubempc.errors import ScenarioError
from tubempc.wire import keys
from tubempc.wire import messages as m

__all__ = [
    "QoS",
    "QOS",
    "MSGPACK",
    "ZenohError",
    "make_config",
    "check_endpoint",
    "open_session",
    "declare_publisher",
    "state_publisher",
    "command_publisher",
    "diagnostics_publisher",
    "design_info_publisher",
    "events_publisher",
    "run_info_publisher",
    "beat_publisher",
    "put_message",
    "put_bytes",
    "Received",
    "Reply",
    "subscribe",
    "serve",
    "ask",
    "close",
    "has_subscribers",
    "latest_channel",
    "subscribe_latest",
    "subscribe_queued",
    "INTAKE_CAPACITY",
    "declare_alive",
    "alive_services",
    "watch_alive",
    "sample_time_ns",
    "install_stop_handler",
    "route_zenoh_log",
]

ZenohError = zenoh.ZError
"""What Zenoh raises (a refused configuration, a session that cannot open): callers outside
this module catch it by this name."""

MSGPACK = "application/msgpack"
"""Zenoh encoding of every tubempc payload (informational; the payload carries its type)."""


@dataclass(frozen=True)
class QoS:
    """Quality of service of one kind of key."""

    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool


_DROP = zenoh.CongestionControl.DROP

QOS: dict[str, QoS] = {
    # The control loop: highest priority, never blocks. States leave the plant as one burst per
    # tick (every robot), so they are batched: an express message takes a whole slot of the
    # 16-batch REAL_TIME queue and a burst of more than ~16-28 robots was dropped (measured:
    # 200 robots × 10 ticks lost 29 of 2000 express, none batched). A fleet controller answers
    # a tick's states as one batch, so its commands leave as a burst too: batched as well.
    "state": QoS(zenoh.Priority.REAL_TIME, _DROP, express=False),
    "cmd": QoS(zenoh.Priority.REAL_TIME, _DROP, express=False),
    # Observability: below the loop, batched for throughput, dropped under congestion.
    "diag": QoS(zenoh.Priority.DATA, _DROP, express=False),
    "events": QoS(zenoh.Priority.DATA, _DROP, express=False),
    # Rare announcements, re-published by their owner; above bulk data.
    "design_info": QoS(zenoh.Priority.DATA_HIGH, _DROP, express=False),
    "run_info": QoS(zenoh.Priority.DATA_HIGH, _DROP, express=False),
    # Application heartbeats: small, rare (2 Hz per service), and their lateness is the signal.
    "beat": QoS(zenoh.Priority.DATA_HIGH, _DROP, express=True),
    # Replies of the design queryable (used by Query.reply and Session.get).
    "design": QoS(zenoh.Priority.DATA_HIGH, _DROP, express=False),
}
"""QoS per key kind (:func:`tubempc.wire.keys.kind_of`); see ``docs/wire.md``."""


PROTOCOLS = frozenset(
    {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock"}
)
"""Link protocols of zenoh 1.10 an endpoint may name."""
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOST_NAME = re.compile(rf"^(?=.{{1,253}}$){_LABEL}(?:\.{_LABEL})*\.?$")
_NUMERIC_HOST = re.compile(r"^[0-9.]+$")


def check_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """Check one Zenoh endpoint ``<proto>/<address>[?<metadata>][#<config>]`` and return it
    unchanged; raise :class:`~tubempc.errors.ScenarioError` (a ``ValueError``) naming it.

    Zenoh's configuration accepts endpoints it can never connect to (with
    ``connect/timeout_ms: -1`` a service would then wait forever): an unknown protocol, a
    missing or out-of-range port, a host that does not resolve. For tcp/udp/tls/quic/ws the
    address is ``host:port`` (IPv6 in brackets), port 1..65535 (0 only to listen on any).
    """
    option = "--listen" if listen else "--connect"

    def bad(why: str) -> ScenarioError:
        return ScenarioError(f"invalid endpoint {str(endpoint)[:200]!r}: {why}", field=option)

    if not isinstance(endpoint, str) or not endpoint.strip():
        raise bad("empty")
    if any(c.isspace() for c in endpoint):
        raise bad("contains white space")
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    proto, sep, address = locator.partition("/")
    if not sep or not proto:
        raise bad("expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if proto not in PROTOCOLS:
        raise bad(f"unknown protocol {proto!r} (known: {', '.join(sorted(PROTOCOLS))})")
    if not address:
        raise bad("no address after the protocol")
    if proto not in _HOST_PORT_PROTOCOLS:
        return endpoint
    if address.startswith("["):
        host, bracket, rest = address[1:].partition("]")
        if not bracket or not rest.startswith(":"):
            raise bad("an IPv6 address needs brackets and a port, e.g. tcp/[::1]:7447")
        port_text = rest[1:]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise bad(f"{host!r} is not an IPv6 address") from None
    else:
        host, colon, port_text = address.rpartition(":")
        if not colon:
            raise bad("no port: expected host:port, e.g. tcp/127.0.0.1:7447")
        if not host:
            raise bad("no host before the port")
        if ":" in host:
            raise bad("an IPv6 address needs brackets, e.g. tcp/[::1]:7447")
        if _NUMERIC_HOST.match(host):
            try:
                ipaddress.IPv4Address(host)
            except ValueError:
                raise bad(f"{host!r} is not an IPv4 address") from None
    if not port_text.isdigit() or not port_text.isascii():
        raise bad(f"port {port_text!r} is not a number")
    port = int(port_text)
    if not (0 if listen else 1) <= port <= 65535:
        raise bad(f"port {port} out of range {0 if listen else 1}..65535")
    # A name is checked for its form only, not resolved: in a container network (or before a
    # DNS entry exists) the router's name may resolve only later, and services must be able to
    # start in any order and wait for it.
    if not address.startswith("[") and not _NUMERIC_HOST.match(host):
        if not _HOST_NAME.match(host):
            raise bad(f"{host!r} is not a host name")
    return endpoint


MAX_MESSAGE_BYTES = 4 << 20
"""The largest message a tubempc session or router reassembles [bytes]: above the wire's 1 MiB
payloads (and the design artefact a controller asks for: ~9 KB for the robot), far below
Zenoh's 1 GiB default, which let two 100 MB samples take a controller from 121 to 383 MB."""


ACCEPT_PENDING = 4096
ACCEPT_TIMEOUT_MS = 2000
"""A router's bounds on links that connect but do not finish Zenoh's handshake
(``transport/unicast/accept_pending`` and ``accept_timeout``; Zenoh's defaults: 100 and
10 s). With the defaults, 150 half-open TCP links by a stranger with no credentials kept
every new session out for 10.6 s — a controller killed meanwhile was served again after
11-28 s instead of 1.25 s (trust review, second round, finding 3); with these, a session with
credentials opened in 4 ms beside them. Each pending link costs a socket; a stranger must now
hold more than 4096 at once, each for at most 2 s, and a network-level limit (a firewall's
connection rate per source) is still the defence beyond that (``docs/security.md``)."""


FILE_KEYS = tuple(f"transport/link/tls/{k}" for k in (
    "root_ca_certificate", "listen_certificate", "listen_private_key",
    "connect_certificate", "connect_private_key",
)) + ("transport/auth/usrpwd/dictionary_file",)  # fmt: skip
"""The configuration's keys that name files. In a configuration file, a relative one is
relative to the file's own directory (Zenoh's own rule would be the working directory): a
host's secrets, copied as one directory or loaded as a systemd unit's credentials, keep
working wherever they land."""


def make_config(
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool | None = None,
    *,
    timestamping: bool | None = None,
    lease_ms: int | None = None,
    retry_max_ms: int = 1000,
    real_time_queue: int | None = 16,
    connect_timeout_ms: int = -1,
    credentials: tuple[str, str] | None = None,
    max_message_bytes: int | None = MAX_MESSAGE_BYTES,
) -> zenoh.Config:
    """Build a ``zenoh.Config``: the file (JSON5) if given, then the explicit arguments. The
    file's relative paths (:data:`FILE_KEYS`) are taken relative to its directory.

    mode : "peer" | "client" | "router"; ``None`` keeps the file's mode (else "peer").
    connect, listen : endpoints such as ``tcp/127.0.0.1:7447``.
    multicast : UDP multicast scouting; ``None`` keeps the file's setting, and without a file
        means off (explicit endpoints only: containers and CI have no multicast).
    timestamping : ``timestamping/enabled`` (so samples carry a timestamp in peer mode).
    lease_ms : ``transport/link/tx/lease`` (how soon a silent peer counts as lost).

    real_time_queue : batches in the REAL_TIME transmit queue (``transport/link/tx/queue/
        size/real_time``, Zenoh's default 2, maximum 16). An express message is a batch of its
        own, so with 2 a burst (one plant publishing the states of many robots in one tick)
        overflows the queue and DROP loses messages: measured on 127.0.0.1, 2000 express
        messages at ~10 kHz lost 20-60 through a router with the default, none with 16 on
        every node. An external router (zenohd) needs the same setting. ``None`` keeps the
        file's/default value.

    credentials : ``(user, password)`` for a router that authenticates
        (``transport/auth/usrpwd``), on top of the file's.

    A router also gets :data:`ACCEPT_PENDING` and :data:`ACCEPT_TIMEOUT_MS` (half-open links
    keep no session out).

    max_message_bytes : the largest message this session (or router) reassembles
        (``transport/link/rx/max_message_size``; Zenoh's default is 1 GiB): a larger one is
        dropped by the transport before any byte of it reaches a service, so the wire's 1 MiB
        rule (:data:`tubempc.wire.messages.MAX_PAYLOAD_BYTES`, checked by ``decode``) also
        bounds memory. :data:`MAX_MESSAGE_BYTES` by default; ``None`` keeps the file's.

    Every endpoint is checked first (:func:`check_endpoint`): a malformed one raises
    :class:`~tubempc.errors.ScenarioError` (a ``ValueError``) naming it.

    With ``connect`` endpoints, ``connect/timeout_ms`` is ``connect_timeout_ms`` (default
    ``-1``: forever) and ``exit_on_failure`` is false, and the retry period is capped at
    ``retry_max_ms``: services can start in any order.
    Checked with zenoh 1.10.2: a client's ``open()`` then waits until the router appears
    (with the default ``timeout_ms: 0`` it raises "Unable to connect" at once); a peer's
    ``open()`` returns and connects in the background (with ``timeout_ms: 0`` it gave up).
    """
    if mode not in (None, "peer", "client", "router"):
        raise ValueError(f"mode must be peer, client or router, got {mode!r}")
    for endpoint in listen:
        check_endpoint(endpoint, listen=True)
    for endpoint in connect:
        check_endpoint(endpoint)
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()

    def put(key: str, value: object) -> None:
        conf.insert_json5(key, json.dumps(value))

    if config_file:  # its files named relative to it: where it is (a systemd credential)
        for key in FILE_KEYS:
            try:
                value = json.loads(conf.get_json(key))
            except Exception:  # noqa: BLE001 - a key this version of Zenoh does not know
                continue
            if isinstance(value, str) and value and not Path(value).is_absolute():
                put(key, str(Path(config_file).resolve().parent / value))

    if mode is not None or not config_file:
        put("mode", mode or "peer")
    if multicast is not None or not config_file:
        put("scouting/multicast/enabled", bool(multicast))
    if listen:
        put("listen/endpoints", list(listen))
    if connect:
        put("connect/endpoints", list(connect))
        put("connect/timeout_ms", int(connect_timeout_ms))
        put("connect/exit_on_failure", False)
        put(
            "connect/retry",
            {
                "period_init_ms": 100,
                "period_max_ms": int(retry_max_ms),
                "period_increase_factor": 2,
            },
        )
    router = (mode or json.loads(conf.get_json("mode") or '"peer"')) == "router"
    if router:  # half-open links by a stranger keep no one out (ACCEPT_PENDING)
        put("transport/unicast/accept_pending", ACCEPT_PENDING)
        put("transport/unicast/accept_timeout", ACCEPT_TIMEOUT_MS)
    if real_time_queue is not None:
        put("transport/link/tx/queue/size/real_time", int(real_time_queue))
    if max_message_bytes is not None:
        put("transport/link/rx/max_message_size", int(max_message_bytes))
    if timestamping is not None:
        put("timestamping/enabled", bool(timestamping))
    if lease_ms is not None:
        put("transport/link/tx/lease", int(lease_ms))
    if credentials is not None:
        user, password = credentials
        put("transport/auth/usrpwd/user", str(user))
        put("transport/auth/usrpwd/password", str(password))
    return conf


def authenticates(conf: zenoh.Config) -> bool:
    """Does ``conf`` make its session (a router) ask who connects: a user/password dictionary
    or mutual TLS?"""

    def value(key: str):
        try:
            return json.loads(conf.get_json(key))
        except Exception:  # noqa: BLE001 - a key this version of Zenoh does not know
            return None

    return bool(value("transport/auth/usrpwd/dictionary_file")
                or value("transport/link/tls/enable_mtls"))  # fmt: skip


@contextmanager
def open_session(conf: zenoh.Config) -> Iterator[zenoh.Session]:
    """``with open_session(conf) as session:`` — the session is always closed (a session left
    open with a callback subscriber hangs the interpreter at exit)."""
    session = zenoh.open(conf)
    try:
        yield session
    finally:
        session.close()


def declare_publisher(session: zenoh.Session, key: str, qos: str | None = None) -> zenoh.Publisher:
    """A publisher on a concrete tubempc key with the QoS of its kind (``qos``: the QoS of that
    kind instead, for a key outside tubempc's key space, e.g. the benchmark's pings)."""
    qos = QOS[qos if qos is not None else keys.kind_of(key)]
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding(MSGPACK),
        priority=qos.priority,
        congestion_control=qos.congestion_control,
        express=qos.express,
    )


def state_publisher(session: zenoh.Session, robot: str) -> zenoh.Publisher:
    return declare_publisher(session, keys.state(robot))


def command_publisher(session: zenoh.Session, robot: str) -> zenoh.Publisher:
    return declare_publisher(session, keys.cmd(robot))


def diagnostics_publisher(session: zenoh.Session, robot: str) -> zenoh.Publisher:
    return declare_publisher(session, keys.diag(robot))


def design_info_publisher(session: zenoh.Session) -> zenoh.Publisher:
    return declare_publisher(session, keys.DESIGN_INFO)


def events_publisher(session: zenoh.Session, service: str) -> zenoh.Publisher:
    return declare_publisher(session, keys.events(service))


def run_info_publisher(session: zenoh.Session) -> zenoh.Publisher:
    return declare_publisher(session, keys.RUN_INFO)


def beat_publisher(session: zenoh.Session, service: str) -> zenoh.Publisher:
    return declare_publisher(session, keys.beat(service))


def put_message(publisher: zenoh.Publisher, msg: m.Message) -> None:
    """Encode and publish one message."""
    publisher.put(m.encode(msg))


def put_bytes(publisher: zenoh.Publisher, payload: bytes,
              attachment: bytes | None = None) -> None:  # fmt: skip
    """Publish an already encoded payload (with ``attachment``, if given)."""
    if attachment is None:
        publisher.put(payload)
    else:
        publisher.put(payload, attachment=attachment)


# ------------------------------------------------------------------ outside key spaces (ROS 2)
def open_publisher(session: zenoh.Session, key: str, *, reliable: bool = True,
                   drop: bool = True) -> zenoh.Publisher:  # fmt: skip
    """A publisher on a key outside tubempc's key space (a ROS 2 topic's data key, whose
    QoS is the ROS side's: rmw_zenoh publishes with congestion DROP but for RELIABLE with
    KEEP_ALL)."""
    return session.declare_publisher(
        key,
        reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
        congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK,
    )


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token on any key (a ROS 2 graph entity's)."""
    return session.liveliness().declare_token(key)


def tokens(session: zenoh.Session, key_expr: str, timeout_s: float = 1.0) -> list[str]:
    """The liveliness tokens matching ``key_expr`` declared right now (a query: blocks for up
    to ``timeout_s``)."""
    out = []
    for reply in session.liveliness().get(key_expr, timeout=timeout_s):
        if reply.ok is not None:
            out.append(str(reply.ok.key_expr))
    return out


def watch_tokens(session: zenoh.Session, key_expr: str,
                 on_change: Callable[[str, bool], None]) -> zenoh.Subscriber:  # fmt: skip
    """Call ``on_change(key, alive)`` when a liveliness token on ``key_expr`` appears (True;
    those present already too) or goes away (False), on a Zenoh thread: keep it short."""
    return session.liveliness().declare_subscriber(
        key_expr, lambda sample: on_change(str(sample.key_expr),
                                           sample.kind == zenoh.SampleKind.PUT),
        history=True,
    )  # fmt: skip


def zid(session: zenoh.Session) -> str:
    """The session's Zenoh id, as 32 hex characters at most (ROS 2's tokens carry it)."""
    return str(session.zid())


class Received:
    """One sample as a service sees it: ``key`` (str), ``size`` of its payload [bytes] (known
    before the payload is copied), ``put`` (False for a deletion), ``time_ns`` (the router's
    stamp as Unix-epoch ns, or ``None``), and :attr:`payload` (the bytes, copied when read:
    read it once)."""

    __slots__ = ("_sample", "key")

    def __init__(self, sample: zenoh.Sample):
        self._sample = sample
        self.key = str(sample.key_expr)

    @property
    def payload(self) -> bytes:
        return self._sample.payload.to_bytes()

    @property
    def size(self) -> int:
        return len(self._sample.payload)

    @property
    def attachment(self) -> bytes | None:
        """The sample's attachment (bytes), or ``None`` (rmw_zenoh's carries one on each)."""
        a = self._sample.attachment
        return None if a is None else a.to_bytes()

    @property
    def put(self) -> bool:
        return self._sample.kind == zenoh.SampleKind.PUT

    @property
    def time_ns(self) -> int | None:
        return sample_time_ns(self._sample)


@dataclass(frozen=True, slots=True)
class Reply:
    """One answer to :func:`ask`: ``payload`` (bytes), or ``None`` with ``error`` saying why."""

    payload: bytes | None
    error: str = ""


def subscribe(session: zenoh.Session, key_expr: str,
              on_message: Callable[[Received], None]) -> zenoh.Subscriber:  # fmt: skip
    """Call ``on_message(received)`` on a Zenoh thread for every sample on ``key_expr`` (keep
    it short: put on a queue; it must not raise)."""
    return session.declare_subscriber(key_expr, lambda sample: on_message(Received(sample)))


def serve(session: zenoh.Session, key: str, answer: Callable[[], bytes]) -> zenoh.Queryable:
    """Answer every query on ``key`` with ``answer()`` (called on a Zenoh thread)."""
    return session.declare_queryable(key, lambda query: query.reply(key, answer()))


def ask(session: zenoh.Session, key_expr: str, timeout_s: float) -> Iterator[Reply]:
    """The answers to a query on ``key_expr``, as they come, for up to ``timeout_s``."""
    for reply in session.get(key_expr, timeout=timeout_s):
        if reply.ok is not None:
            yield Reply(reply.ok.payload.to_bytes())
        else:
            yield Reply(None, reply.err.payload.to_string() if reply.err else "error reply")


def has_subscribers(publisher: zenoh.Publisher) -> bool:
    """Does a subscriber match ``publisher`` now? (True where Zenoh cannot say.)"""
    try:
        return bool(publisher.matching_status.matching)
    except (AttributeError, RuntimeError):  # an older zenoh without matching status
        return True


def close(*handles) -> None:
    """Undeclare what this module declared (subscriptions, publishers, queryables, liveliness
    tokens); ``None`` is skipped. Each is undeclared even if another fails."""
    for h in handles:
        if h is not None:
            with suppress(zenoh.ZError):
                h.undeclare()


def latest_channel() -> zenoh.handlers.RingChannel:
    """A handler that keeps only the newest sample (``RingChannel(1)``): "latest state"."""
    return zenoh.handlers.RingChannel(1)


def subscribe_latest(session: zenoh.Session, key_expr: str) -> zenoh.Subscriber:
    """A subscriber whose ``try_recv()`` / ``recv()`` give the newest sample only."""
    return session.declare_subscriber(key_expr, latest_channel())


INTAKE_CAPACITY = 1 << 16
"""Samples :func:`subscribe_queued` lets wait in Zenoh's queue (beyond: the oldest dropped)."""


def subscribe_queued(
    session: zenoh.Session,
    key_expr: str,
    on_sample: Callable[[Received], None],
    *,
    capacity: int = INTAKE_CAPACITY,
    name: str = "zenoh-intake",
) -> zenoh.Subscriber:
    """A subscriber whose samples wait in Zenoh's own queue, taken by a thread of ours that
    calls ``on_sample(received)`` for each (a :class:`Received`), as :func:`subscribe` would:
    Zenoh's receiving threads never wait for Python. With a callback every sample needs the
    interpreter lock on Zenoh's thread, and code that holds the lock in C for milliseconds
    (PIQP's solve does)
    stalls the transport meanwhile; here the samples keep coming in and are handed over in a
    run, one thread switch for many samples.

    ``on_sample`` runs on that thread (keep it short: put on a queue) and must not raise (an
    exception ends the thread). The queue is a ring of ``capacity`` samples: beyond it the
    oldest are dropped (a controller answers the newest state of each robot), never Zenoh's
    receiving blocked. Undeclaring the subscriber (or closing the session) ends the thread."""
    sub = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(int(capacity)))
    handler = sub.handler  # (taken apart from the subscriber: undeclaring it ends recv())

    def pump() -> None:
        with suppress(zenoh.ZError):  # "channel is empty and closed": undeclared
            while True:
                sample = handler.recv()  # (waits without the interpreter lock)
                while sample is not None:
                    on_sample(Received(sample))
                    sample = handler.try_recv()

    threading.Thread(target=pump, name=name, daemon=True).start()
    return sub


def declare_alive(session: zenoh.Session, service: str) -> zenoh.LivelinessToken:
    """Declare ``tubempc/alive/<service>``; it disappears when the session ends or dies."""
    return session.liveliness().declare_token(keys.alive(service))


def alive_services(session: zenoh.Session, timeout_s: float = 1.0) -> set[str]:
    """The services whose ``tubempc/alive/<service>`` token is declared right now (a liveliness
    query: blocks for up to ``timeout_s``; to confirm what :func:`watch_alive` reported, not
    for a hot loop). Empty also when this session reaches no router."""
    out = set()
    for reply in session.liveliness().get(keys.all_alive(), timeout=timeout_s):
        if reply.ok is not None:
            with suppress(m.MessageError):
                out.add(keys.service_of(str(reply.ok.key_expr)))
    return out


def watch_alive(
    session: zenoh.Session,
    pattern: str | None,
    on_change: Callable[[str, bool], None],
    *,
    history: bool = True,
) -> zenoh.Subscriber:
    """Call ``on_change(service, alive)`` when a liveliness token matching ``pattern``
    (default ``tubempc/alive/*``) appears (True) or goes away (False). With ``history`` the
    tokens already present are reported at once. The callback runs on a Zenoh thread: keep
    it short (set an Event, put on a queue)."""

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            name = keys.service_of(key)
        except m.MessageError:
            name = key
        on_change(name, sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(
        pattern or keys.all_alive(), callback, history=history
    )


def is_put(sample: zenoh.Sample) -> bool:
    """A sample that carries a value (not a deletion)."""
    return sample.kind == zenoh.SampleKind.PUT


def sample_time_ns(sample: zenoh.Sample) -> int | None:
    """The sample's Zenoh timestamp as Unix-epoch ns, or ``None`` if it has none (peer mode
    without timestamping; a router stamps the samples it routes)."""
    ts = sample.timestamp
    if ts is None:
        return None
    return int(ts.get_time_as_ntp64().as_nanos())


def install_stop_handler(
    signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM),
) -> threading.Event:
    """Return an Event set on SIGINT/SIGTERM, so a service finishes its files and closes its
    session instead of dying (Python's default SIGTERM exits without cleanup).

    Call it from the main thread, after the session is open: a client's ``open()`` may wait
    for the router, and until then the default handlers let a stop signal end the process.
    """
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    for sig in signals:
        signal.signal(sig, handler)
    return stop


def route_zenoh_log(directive: str, on_line: Callable[[str], None]) -> None:
    """Turn Zenoh's own log on (``directive``: a ``tracing`` filter in ``RUST_LOG`` syntax;
    ``RUST_LOG``, when set, wins) and hand each of its lines to ``on_line``, on a thread of
    ours. Zenoh writes its log to the process's standard output: file descriptor 1 becomes a
    pipe read by that thread, and ``sys.stdout`` a copy of the original output (what the
    process prints still goes there). Once per process, before the first session."""
    out = os.dup(1)
    read_end, write_end = os.pipe()
    sys.stdout.flush()
    os.dup2(write_end, 1)
    os.close(write_end)
    sys.stdout = os.fdopen(out, "w", buffering=1)

    def pump() -> None:
        with os.fdopen(read_end, encoding="utf-8", errors="replace") as lines:
            for line in lines:
                with suppress(Exception):  # a sink's failure costs that line only
                    on_line(line)

    threading.Thread(target=pump, name="zenoh-log", daemon=True).start()
    zenoh.init_log_from_env_or(directive)
