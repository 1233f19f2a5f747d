"""The router service: a Zenoh session in router mode (routing, ACL, authentication, TLS as
configured), until SIGINT/SIGTERM. Plugins (REST, storages) need ``zenohd`` instead."""

from __future__ import annotations

import sys
import threading

from . import bus

__all__ = ["main", "OPEN_WARNING"]

OPEN_WARNING = (
    "warning: this router asks no one for credentials (no transport.auth.usrpwd, no mutual "
    "TLS in its --config): any process that reaches its endpoints can publish states and "
    "commands; see docs/security.md"
)


def main(
    conf, *, stop_event: threading.Event | None = None, ready_event: threading.Event | None = None
) -> int:
    """Route until stopped (a warning on stderr when it authenticates no one)."""
    if not bus.authenticates(conf):
        print(f"tubempc router: {OPEN_WARNING}", file=sys.stderr, flush=True)
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        token = bus.declare_alive(session, "router")
        if ready_event is not None:
            ready_event.set()
        try:
            stop.wait()
        finally:
            bus.close(token)
    return 0
