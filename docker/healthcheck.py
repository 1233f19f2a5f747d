#!/usr/bin/env python3
"""Container healthcheck of a tubempc service: is its liveliness token on the bus?

    tubempc-healthcheck SERVICE [--connect ENDPOINT] [--config FILE] [--timeout S]
                        [--beat-within S]

Opens a short Zenoh client session with the same ``--connect`` / ``--config`` as the service
(so the same credentials and TLS settings on a secured router), asks for the liveliness token
``tubempc/alive/<SERVICE>*`` and exits 0 if one answers within ``--timeout`` seconds, 1
otherwise. SERVICE is the service's liveliness name: ``designer`` (the design service),
``controller`` (or its ``--name``), ``plant``, ``recorder``, ``router``.

A service declares its token only once it is ready (the design artefact computed, the
controller's artefact fetched, the recorder's file open), so "healthy" means "ready", which
is what ``depends_on: condition: service_healthy`` waits for.

``--beat-within S`` also asks for the service's heartbeat (``tubempc/beat/<SERVICE>``, which
its own loop publishes every 0.5 s): a service whose loop is stuck while Zenoh's threads keep
its session and token alive is then unhealthy, as the launcher's ``--stuck-after`` sees it
(a supervisor of another host — systemd, compose — restarts it on that).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tubempc-healthcheck", description=__doc__.split("\n")[0])
    p.add_argument("service", help="liveliness name, e.g. designer, controller, plant, recorder")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--config", metavar="FILE", help="the service's Zenoh JSON5 configuration")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds (default 3)")
    p.add_argument("--beat-within", type=float, default=0.0, metavar="S",
                   help="also require a heartbeat of the service within S seconds (0: not "
                   "asked; the services beat every 0.5 s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from services import bus
    from tubempc.wire import keys

    key = keys.alive(args.service)
    conf = bus.make_config(
        None if args.config else "client", args.connect, (), args.config, real_time_queue=None
    )
    # The services wait for the router forever (connect/timeout_ms -1); a probe must not.
    timeout_ms = max(1, int(args.timeout * 1000))
    conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    deadline = time.monotonic() + args.timeout
    try:
        with bus.open_session(conf) as session:
            left = max(0.1, deadline - time.monotonic())
            beats: list[str] = []
            sub = None
            if args.beat_within > 0:  # (subscribed first: a beat during the query counts)
                sub = bus.subscribe(session, keys.beat(args.service),
                                    lambda r: beats.append(r.key))
            alive = sorted(s for s in bus.alive_services(session, timeout_s=left)
                           if s.startswith(args.service))
            if alive and sub is not None:
                until = time.monotonic() + args.beat_within
                while not beats and time.monotonic() < until:
                    time.sleep(0.02)
                bus.close(sub)
                if not beats:
                    print(f"{key}: alive, but no heartbeat within {args.beat_within:g} s "
                          "(its loop is stuck)", file=sys.stderr)
                    return 1
            if alive:
                print(f"{keys.alive(alive[0])}: alive" + (", beating" if beats else ""))
                return 0
    except Exception as e:  # noqa: BLE001 - any failure to reach the bus is "unhealthy"
        print(f"{key}: unhealthy: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(f"{key}: no liveliness token", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
