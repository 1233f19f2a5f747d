"""`tubempc ros2-capture`: a ROS 2 robot's samples and graph tokens recorded as they are, for
test fixtures and for a look at what a real robot sends (:mod:`tubempc.ros2.capture`).

A recipe: open a client session to the robot's router, subscribe to every sample of the
domain and watch its graph's tokens, hand each to a queue, and in this loop write them to the
capture until the time or the count is reached (or a stop signal); the file is finished
whatever ends the loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from tubempc.ros2 import graph as g
from tubempc.ros2.capture import CaptureWriter

from . import bus

__all__ = ["main"]

_log = logging.getLogger("tubempc.ros2_capture")


def main(conf, out: str, *, domain: int = 0, seconds: float = 10.0, max_samples: int = 100_000,
         stop_event: threading.Event | None = None) -> dict:  # fmt: skip
    """Capture ``domain``'s samples and tokens reached with ``conf`` into ``out`` for
    ``seconds`` or ``max_samples`` samples; returns the counts written."""
    stop = stop_event if stop_event is not None else bus.install_stop_handler()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    writer = CaptureWriter(out)
    try:
        with bus.open_session(conf) as session:
            handles = [
                bus.subscribe(session, f"{domain}/**", lambda rec: inbox.put(
                    ("sample", rec.key, rec.payload, rec.attachment, rec.put, time.time_ns()))),
                bus.watch_tokens(session, f"{g.LIVELINESS_PREFIX}/{domain}/**",
                                 lambda key, alive: inbox.put(
                                     ("token", key, None, None, alive, time.time_ns()))),
            ]  # fmt: skip
            _log.info("capturing ROS_DOMAIN_ID %d into %s for %.1f s", domain, out, seconds)
            deadline = time.monotonic() + seconds
            try:
                while not stop.is_set() and time.monotonic() < deadline \
                        and writer.counts["ros2/sample"] < max_samples:  # fmt: skip
                    try:
                        kind, key, payload, attachment, flag, log_ns = inbox.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    if kind == "sample":
                        writer.sample(key, payload, attachment, flag, log_ns)
                    else:
                        writer.token(key, flag, log_ns)
            finally:
                bus.close(*reversed(handles))
    finally:
        writer.close()
    return {"out": str(out), "samples": writer.counts["ros2/sample"],
            "tokens": writer.counts["ros2/token"]}  # fmt: skip
