"""The router service: a Zenoh session in router mode (routing, ACL, authentication, TLS as
configured), until SIGINT/SIGTERM. Plugins (REST, storages) need ``zenohd`` instead."""

from __future__ import annotations

import threading

from . import bus

__all__ = ["main"]


def main(
    conf, *, stop_event: threading.Event | None = None, ready_event: threading.Event | None = None
) -> int:
    """Route until stopped."""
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
