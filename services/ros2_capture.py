"""`tubempc ros2-capture`: a ROS 2 robot's samples and graph tokens recorded as they are, for
test fixtures and for a look at what a real robot sends (:mod:`tubempc.ros2.capture`).

A recipe: open a client session to the robot's router, subscribe to every sample of the
domain and watch its graph's tokens, both into one bounded intake (:class:`tubempc.loop.intake.
Intake`, attachments and deletions kept: a flood faster than the file is written is dropped
and counted, never queued without end), and in this loop write them to the capture until the
time or the count is reached (or a stop signal); the file is finished whatever ends the loop.
"""

from __future__ import annotations

import logging
import threading
import time

from tubempc.loop.intake import Intake
from tubempc.ros2 import graph as g
from tubempc.ros2.capture import CaptureWriter

from . import bus

__all__ = ["main", "QUEUE_MAX"]

QUEUE_MAX = 10_000
"""Samples and token changes waiting to be written, at most (and the intake's default bounds
in bytes): beyond them what comes is dropped and counted (``dropped`` in the result)."""
_log = logging.getLogger("tubempc.ros2_capture")


def main(conf, out: str, *, domain: int = 0, seconds: float = 10.0, max_samples: int = 100_000,
         queue_max: int = QUEUE_MAX,
         stop_event: threading.Event | None = None) -> dict:  # fmt: skip
    """Capture ``domain``'s samples and tokens reached with ``conf`` into ``out`` for
    ``seconds`` or ``max_samples`` samples; returns the counts written and dropped."""
    stop = stop_event if stop_event is not None else bus.install_stop_handler()
    intake = Intake(queue_max, extras=True)
    tokens = f"{g.LIVELINESS_PREFIX}/"
    writer = CaptureWriter(out)
    try:
        with bus.open_session(conf) as session:
            handles = [
                bus.subscribe(session, f"{domain}/**", intake),
                bus.watch_tokens(session, f"{tokens}{domain}/**", lambda key, alive: intake.offer(
                    key, 0, bytes, None, time.time_ns(), (None, alive))),
            ]  # fmt: skip
            _log.info("capturing ROS_DOMAIN_ID %d into %s for %.1f s", domain, out, seconds)
            deadline = time.monotonic() + seconds
            try:
                while not stop.is_set() and time.monotonic() < deadline \
                        and writer.counts["ros2/sample"] < max_samples:  # fmt: skip
                    item = intake.get(0.1)
                    if item is None:
                        continue
                    key, payload, _, log_ns, _, attachment, put = item
                    if key.startswith(tokens):
                        writer.token(key, put, log_ns)
                    else:
                        writer.sample(key, payload, attachment, put, log_ns)
            finally:
                bus.close(*reversed(handles))
    finally:
        writer.close()
    return {"out": str(out), "samples": writer.counts["ros2/sample"],
            "tokens": writer.counts["ros2/token"], "dropped": intake.dropped}  # fmt: skip
