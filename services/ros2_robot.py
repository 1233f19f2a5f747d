"""`tubempc ros2-robot`: the run's simulated robots as ROS 2 robots on rmw_zenoh — what a ROS 2
simulator or robot driver is to the bridge (`tubempc demo --ros2` runs it).

A recipe: open a client session, declare the node and each robot's odometry and slip
publishers and command subscription as the ROS 2 graph's tokens, hand every twist (and every
new reader of an odometry) to the one bounded intake (:class:`tubempc.loop.intake.Intake`: a
flood of twists is dropped and counted, never queued without end), and in this service's loop
step the robot it is for (:class:`tubempc.ros2.robot.SimulatedRobot`)
and publish what it returns. A robot's first measurement is sent once a subscriber of its
odometry appears on the graph (the bridge's token), and again for each new one (a restarted
bridge): never while a twist may be on its way, so a lockstep bridge cannot mistake a
repeated measurement for the answer to its command.
"""

from __future__ import annotations

import logging
import threading
import time

from tubempc import kinds
from tubempc.loop.intake import Intake
from tubempc.ros2 import graph as g
from tubempc.ros2.plant import Mapping, read_mapping

from . import bus
from .common import Heartbeat, declare_ready
from .plant import robot_names

__all__ = ["SERVICE", "main"]

SERVICE = "ros2-robot"
QUEUE_MAX = 10_000
"""Twists and new readers waiting for the loop, at most (beyond them: dropped, counted)."""
_log = logging.getLogger("tubempc.ros2_robot")


def _declare(session, sim, intake: Intake, pubs: dict, handles: list):
    """One simulated robot's entities on the graph: a publisher and token per output, its
    command subscription (each twist to ``intake``) and token; returns ``sim``."""
    for e in sim.outputs:
        pubs[e.key] = bus.open_publisher(session, e.key)
        handles += [pubs[e.key], bus.declare_token(session, e.token)]
    handles.append(bus.subscribe(session, sim.cmd.key, intake))
    handles.append(bus.declare_token(session, sim.cmd.token))
    return sim


def main(conf, spec, *, mapping: Mapping | str | None = None, robots: int = 1,
         node_name: str = "tubempc_robot", linger_s: float = 1.0,
         stop_event: threading.Event | None = None) -> dict:  # fmt: skip
    """Serve ``robots`` simulated robots of ``spec`` on the ROS 2 graph reached with
    ``conf`` until each reached the end of its run (or ``stop_event``); returns per robot the
    twists taken and the samples refused."""
    spec = kinds.as_spec(spec)
    if not isinstance(mapping, Mapping):
        mapping = read_mapping(mapping)
    names = robot_names(robots, spec.agent_prefix)
    stop = stop_event if stop_event is not None else bus.install_stop_handler()
    intake = Intake(QUEUE_MAX, extras=True)
    tokens = f"{g.LIVELINESS_PREFIX}/"
    with bus.open_session(conf) as session:
        node = g.Node(node_name, bus.zid(session), mapping.domain, "/")
        handles = [bus.declare_token(session, node.token)]
        sims, pubs = {}, {}
        try:
            for i, r in enumerate(names):
                sims[r] = _declare(session, spec.ros2_robot(i, node, mapping, r, len(names)),
                                   intake, pubs, handles)  # fmt: skip
            robot_of = {s.cmd.key: r for r, s in sims.items()}  # a twist's key: its robot
            # the subscribers of each robot's odometry: its first measurement for each new one
            odom_of = {g.qualified(s.watch_topic): r for r, s in sims.items()}

            def on_token(sample_key: str, alive: bool) -> None:
                e = g.parse_entity_token(sample_key)
                if alive and e is not None and e["kind"] == "MS" and e["topic"] in odom_of:
                    intake.offer(sample_key, 0, bytes, None, time.time_ns(),
                                 (odom_of[e["topic"]], True))  # fmt: skip

            handles.append(bus.watch_tokens(session, f"{g.LIVELINESS_PREFIX}/{mapping.domain}/**",
                                            on_token))  # fmt: skip
            _log.info("%d simulated robot(s) on ROS_DOMAIN_ID %d", len(sims), mapping.domain)
            # ready, and beating from this loop: a supervisor restarts it when it hangs
            heart = Heartbeat(session, SERVICE)
            handles.append(declare_ready(session, SERVICE))
            while not stop.is_set() and not all(s.done for s in sims.values()):
                heart.beat()
                item = intake.get(0.1)
                if item is None:
                    continue
                key, payload, _, _, _, extra, put = item
                if key.startswith(tokens):  # a new reader of robot ``extra``'s odometry
                    sim = sims[extra]  # (a stepping robot answers its twists only)
                    out = sim.measurement(time.time_ns()) if sim.twists == 0 else []
                elif put and key in robot_of:  # a twist (with its attachment)
                    out = sims[robot_of[key]].on_twist(payload, extra, time.time_ns())
                else:
                    continue
                for o in out:
                    bus.put_bytes(pubs[o.key], o.payload, o.attachment)
            stop.wait(linger_s)  # the last measurement leaves before the session closes
        finally:
            bus.close(*reversed(handles))
    return {r: {"twists": s.twists, "invalid": s.invalid, "last_error": s.last_error,
                "steps": int(s.plant.k)} for r, s in sims.items()}  # fmt: skip
