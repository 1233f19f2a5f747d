"""The live viewer service: the project's keys on Zenoh, served to Foxglove over its WebSocket
protocol (``foxglove.websocket.v1``, the ``foxglove-sdk`` server).

A recipe like the recorder's: open a session, subscribe to ``tubempc/**`` with a callback that
only hands each sample to a bounded queue (a sample that finds the queue full is dropped and
counted: the bus, and so the control loop, never waits for a viewer), start the WebSocket
server, and in this service's own loop feed every sample to
:class:`tubempc.analysis.scene.SceneConverter` (the conversion of the export) and log what it
returns on the server's channels. A viewer that reads slowly loses messages inside the server
(its per-client backlog keeps the newest), one that is absent costs only the conversion.

Binds to 127.0.0.1 unless told otherwise. With ``robots`` known (the demo passes them) every
channel is advertised at start, so a client can subscribe before the first step; with
``wait_viewer_s`` the service declares its liveliness token (which the demo's plant waits for)
only once a client subscribed, or that long has passed: a viewer then sees the run from its
first step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import foxglove

from tubempc.analysis.scene import FoxgloveSink, SceneConverter
from tubempc.errors import MessageError
from tubempc.loop.intake import Intake, SequenceGaps
from tubempc.loop.spec import RunSpec
from tubempc.wire import keys
from tubempc.wire import messages as m

from . import bus
from .common import EventLog, declare_ready

__all__ = ["SERVICE", "ViewerOptions", "ViewerStats", "main", "parse_host_port"]

SERVICE = "foxglove"
_log = logging.getLogger("tubempc.foxglove")
REPORT_S = 1.0
"""Shortest interval between two ``dropped`` Events [s]."""


def parse_host_port(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"[HOST:]PORT"`` → ``(host, port)``; the host defaults to 127.0.0.1 (``[::1]:P`` for
    IPv6). Raises ValueError for anything else."""
    host, sep, port = str(text).rpartition(":")
    if not sep:
        host = default_host
    host = host.strip("[]") if host.startswith("[") else host
    if not port.isdigit() or not 0 <= int(port) <= 65535 or (sep and not host):
        raise ValueError(f"expected [HOST:]PORT with PORT in 0..65535, got {text!r}")
    return host, int(port)


@dataclass
class ViewerStats:
    """What one run of the service did.

    received : samples the Zenoh callback got. dropped : samples it dropped because the queue
    held ``queue_max`` (the service's loop was behind). seq_gaps : samples missing before the
    service got them (the publishers' ``seq`` skipped: lost on the way, e.g. dropped by the
    router for a link that fell behind, or by the intake). invalid : samples that did not decode.
    converted : samples converted. sent : Foxglove messages logged to the server (a slow
    client may still lose some inside the server, which keeps its newest ``backlog``).
    subscriptions : client subscriptions seen. cpu_s : CPU time of the process (every thread:
    Zenoh's, the server's, the loop) [s]. channels : messages logged per topic.
    """

    host: str = ""
    port: int = 0
    queue_max: int = 0
    received: int = 0
    dropped: int = 0
    seq_gaps: int = 0
    invalid: int = 0
    converted: int = 0
    sent: int = 0
    subscriptions: int = 0
    waited_for_viewer_s: float = 0.0
    cpu_s: float = 0.0
    started_ns: int = 0
    stopped_ns: int = 0
    channels: dict = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


class _Listener:
    """The server's callbacks (on its threads): count subscriptions, note the first."""

    def __init__(self) -> None:
        self.subscribed = threading.Event()
        self.subscriptions = 0
        self._lock = threading.Lock()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.subscriptions += 1
        self.subscribed.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


def _declare_channels(sink: FoxgloveSink, conv: SceneConverter, robots: Sequence[str]) -> None:
    """Advertise the channels of a run of ``robots`` now (else each appears with its first
    message, too late for a client to subscribe before it), as far as ``conv`` knows the run."""
    for topic, schema, json_schema in conv.channels(robots):
        sink.declare(topic, schema, json_schema)


@dataclass
class ViewerOptions:
    """What :func:`main` serves and how (each field as the ``tubempc foxglove`` option of the
    same name says; ``defer_s`` is ``--defer-ms`` in s).

    ``spec`` is the run (of any kind: :mod:`tubempc.kinds`) until its RunInfo arrives (a
    viewer started mid-run): its channels (the robot's scene, a system's named plots) are
    advertised at start for ``robots``; without it only the wire's JSON channels are.
    ``wait_viewer_s``: wait this long at most for a client to subscribe before declaring the
    liveliness token. ``backlog``: messages the server keeps per client before it drops the
    oldest. ``nice``: added to the process's nice value before any thread starts (Zenoh's
    and the server's inherit it), so that on a busy machine the scheduler serves the control
    loop's processes first; 0 leaves it. ``defer_s``: a sample is converted once it is this
    old, so that the conversion of a state does not run while the controller answers it."""

    host: str = "127.0.0.1"
    port: int = 8765
    spec: RunSpec | None = None
    robots: Sequence[str] = ()
    queue_max: int = 1000
    wait_viewer_s: float = 0.0
    backlog: int = 1024
    nice: int = 10
    defer_s: float = 0.01
    service: str = SERVICE


def main(conf: Any, opts: ViewerOptions | None = None, *,
         stop_event: threading.Event | None = None, ready_event: threading.Event | None = None,
         **options) -> ViewerStats:  # fmt: skip
    """Serve ``tubempc/**`` to Foxglove clients on ``ws://host:port`` until ``stop_event`` is
    set (or SIGINT/SIGTERM when it is ``None``); returns the :class:`ViewerStats`. ``opts``
    (or its fields as keywords): :class:`ViewerOptions`. ``ready_event`` is set when the
    liveliness token is declared.

    The recipe: open a session, start the server with the run's channels, subscribe into a
    bounded intake, declare the token (after the first viewer, if asked to wait), then
    convert each sample (once it is ``defer_s`` old) and send what it gives."""
    opts = opts if opts is not None else ViewerOptions(**options)
    service = m.check_name(opts.service, "service", reserved=False)
    robots = [keys.check_robot(r) for r in opts.robots]
    if opts.nice:
        with contextlib.suppress(OSError):
            os.nice(int(opts.nice))
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        server, sink, conv, listener = _serve(opts, robots)
        stats = ViewerStats(host=opts.host, port=server.port, queue_max=int(opts.queue_max),
                            started_ns=time.time_ns())  # fmt: skip
        # bounded in samples only (a viewer keeps no bytes bound of its own)
        intake = Intake(opts.queue_max, queue_max_bytes=0, key_max_bytes=0)
        pump = _Pump(conv, sink, stats, int(max(0.0, float(opts.defer_s)) * 1e9))
        log = EventLog(session, service)
        subscriber = token = None
        try:
            subscriber = bus.subscribe(session, keys.ALL, intake)
            stats.waited_for_viewer_s = _wait_for_viewer(listener, opts.wait_viewer_s, stop)
            token = declare_ready(session, service)
            url = f"ws://{opts.host}:{stats.port}"
            log("started", f"serving Foxglove on {url} (queue {opts.queue_max})")
            _log.info("serving Foxglove on %s", url)
            if ready_event is not None:
                ready_event.set()
            reported, last_report = 0, 0.0
            while not stop.is_set():
                item = intake.get(0.1)
                if item is not None:
                    pump.convert(item, stop)
                now = time.monotonic()
                if intake.dropped > reported and now - last_report >= REPORT_S:
                    n, reported, last_report = intake.dropped - reported, intake.dropped, now
                    log("dropped", f"{n} samples dropped (queue of {opts.queue_max} full)")
                    _log.warning("%d samples dropped (queue full)", n)
        finally:
            bus.close(subscriber)
            _finish(stats, intake, pump, listener, sink)
            server.stop()
            sink.close()
            text = {k: v for k, v in dataclasses.asdict(stats).items() if k != "channels"}
            log("stopped", json.dumps(text, sort_keys=True))
            bus.close(token)
    return stats


def _serve(opts: ViewerOptions, robots: list[str]):
    """The server, its sink and converter, the run's channels declared before it starts (a
    client's first advertisement lists them all), and its listener."""
    ctx = foxglove.Context()
    sink = FoxgloveSink(ctx)
    conv = SceneConverter()
    if opts.spec is not None:
        conv.know(opts.spec)
    _declare_channels(sink, conv, robots)
    listener = _Listener()
    try:
        server = foxglove.start_server(name="tubempc", host=opts.host, port=int(opts.port),
                                       context=ctx, server_listener=listener,
                                       message_backlog_size=int(opts.backlog))  # fmt: skip
    except RuntimeError as e:  # the SDK's error: a port in use, an address not here
        sink.close()
        raise OSError(f"cannot serve Foxglove on {opts.host}:{opts.port}: {e}") from e
    return server, sink, conv, listener


def _wait_for_viewer(listener: _Listener, wait_s: float, stop: threading.Event) -> float:
    """Wait at most ``wait_s`` for a client to subscribe; the seconds waited."""
    if wait_s <= 0:
        return 0.0
    t0 = time.monotonic()
    deadline = t0 + float(wait_s)
    while not listener.subscribed.wait(0.05):
        if time.monotonic() > deadline or stop.is_set():
            break
    if listener.subscribed.is_set():
        stop.wait(0.3)  # a client subscribes to its channels in a burst
    return round(time.monotonic() - t0, 3)


class _Pump:
    """One sample at a time, from the intake to the viewers: converted once it is
    ``defer_ns`` old (converting the moment a state arrives would compete for the CPU with
    the controller stepping on that very state; the loop's answer has gone by then, and a
    viewer does not notice), counted, its sequence gaps observed."""

    def __init__(self, conv: SceneConverter, sink: FoxgloveSink, stats: ViewerStats,
                 defer_ns: int):  # fmt: skip
        self.conv, self.sink, self.stats, self.defer_ns = conv, sink, stats, defer_ns
        self.seqs = SequenceGaps()

    def convert(self, item, stop: threading.Event) -> None:
        key, payload, _ts, recv_ns, _size = item
        wait_ns = recv_ns + self.defer_ns - time.time_ns()
        if wait_ns > 0:
            stop.wait(wait_ns * 1e-9)
        try:
            outs = self.conv.convert(key, payload, recv_ns)
        except MessageError:
            self.stats.invalid += 1
            return
        self.stats.converted += 1
        if self.conv.last is not None:
            self.seqs.observe(key, self.conv.last.seq)
        for o in outs:
            self.sink.log(o)
        self.stats.sent += len(outs)


def _finish(stats: ViewerStats, intake: Intake, pump: _Pump, listener: _Listener,
            sink: FoxgloveSink) -> None:  # fmt: skip
    stats.received, stats.dropped = intake.received, intake.dropped
    stats.seq_gaps = pump.seqs.total
    stats.subscriptions = listener.subscriptions
    stats.channels = {t: n for t, n in sink.counts.items() if n}
    stats.stopped_ns = time.time_ns()
    stats.cpu_s = round(time.process_time(), 3)
