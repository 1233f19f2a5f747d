"""The router service: a Zenoh session in router mode (routing, ACL, authentication, TLS as
configured), until SIGINT/SIGTERM. Plugins (REST, storages) need ``zenohd`` instead.

Its log (standard error) says who came and what was refused: links opened and closed,
links refused (no credentials, an unknown user, a wrong password), messages the access
control denied (:mod:`tubempc.router_log`, at ``log_level`` ``info``, the default)."""

from __future__ import annotations

import sys
import threading
import time

from tubempc.router_log import RouterLog, zenoh_filter

from . import bus
from .common import declare_ready

__all__ = ["main", "OPEN_WARNING"]

OPEN_WARNING = (
    "warning: this router asks no one for credentials (no transport.auth.usrpwd, no mutual "
    "TLS in its --config): any process that reaches its endpoints can publish states and "
    "commands; see docs/security.md"
)


def main(
    conf,
    *,
    log_level: str | None = None,
    stop_event: threading.Event | None = None,
    ready_event: threading.Event | None = None,
) -> int:
    """Route until stopped (a warning on stderr when it authenticates no one). ``log_level``
    (:data:`tubempc.router_log.LEVELS`) turns the router's log on, written to stderr: once
    per process (Zenoh's log cannot be set twice); ``None`` leaves Zenoh's log as it is."""
    if log_level is not None:
        events = RouterLog(log_level)

        def write(line: str) -> None:
            for out in events.feed(line, time.monotonic()):
                print(f"tubempc router: {out}", file=sys.stderr, flush=True)

        bus.route_zenoh_log(zenoh_filter(log_level), write)
    if not bus.authenticates(conf):
        print(f"tubempc router: {OPEN_WARNING}", file=sys.stderr, flush=True)
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        token = declare_ready(session, "router")
        if ready_event is not None:
            ready_event.set()
        try:
            stop.wait()
        finally:
            bus.close(token)
    return 0
