"""The design service: computes (or loads from its cache) the design artefact of a run (the
robot's scenario, or any system), writes it to disk, serves it on the
``tubempc/design/artefact`` queryable and announces it on ``tubempc/design/info`` every
``announce_s`` seconds."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from tubempc import kinds
from tubempc.artefact import save, to_bytes
from tubempc.loop.spec import RunSpec
from tubempc.scenario import Scenario
from tubempc.wire import keys
from tubempc.wire import messages as m

from . import bus
from .common import BEAT_PERIOD_S, EventLog, Heartbeat, declare_ready

__all__ = ["main", "compute_once"]

SERVICE = "designer"  # "design" is a reserved key chunk (tubempc/design/...)


def compute_once(spec: RunSpec | Scenario, out: str | Path | None, cache_dir=None):
    """Compute or load the artefact of ``spec`` (a run, or a robot scenario) and write it to
    ``out``; returns ``(artefact, from_cache)``."""
    art, cached = kinds.as_spec(spec).design(cache_dir)
    if out is not None:
        save(art, out)
    return art, cached


def main(
    conf,
    spec: RunSpec | Scenario,
    *,
    out: str | Path | None = None,
    cache_dir: str | Path | None = None,
    announce_s: float = 1.0,
    stop_event: threading.Event | None = None,
    ready_event: threading.Event | None = None,
) -> str:
    """Serve the artefact until stopped; returns its content hash."""
    art, cached = compute_once(spec, out, cache_dir)
    payload = to_bytes(art)
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        log = EventLog(session, SERVICE)

        queryable = bus.serve(session, keys.DESIGN, lambda: payload)
        info_pub = bus.design_info_publisher(session)
        token = declare_ready(session, SERVICE)
        heart = Heartbeat(session, SERVICE)
        log(
            "started",
            f"artefact {art.content_hash[:12]} ({'cache' if cached else 'computed'}), "
            f"Omega {art.Omega.A.shape[0]} facets",
        )
        if ready_event is not None:
            ready_event.set()
        seq = 0
        next_info = 0.0
        try:
            while True:
                heart.beat()
                if time.monotonic() < next_info:
                    if stop.wait(BEAT_PERIOD_S):
                        break
                    continue
                next_info = time.monotonic() + announce_s
                bus.put_message(
                    info_pub,
                    m.DesignInfo(
                        seq=seq,
                        stamp_ns=time.time_ns(),
                        design_hash=art.content_hash,
                        problem_hash=art.problem_hash,
                        schema_version=art.schema_version,
                        path=str(out or ""),
                        n_facets=int(art.Omega.A.shape[0]),
                    ),
                )
                seq += 1
                if stop.wait(min(announce_s, BEAT_PERIOD_S)):
                    break
        finally:
            bus.close(queryable)
            log("stopped", "")
            bus.close(token)
            time.sleep(0.05)
    return art.content_hash
