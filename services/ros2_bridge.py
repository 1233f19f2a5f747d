"""`tubempc ros2-bridge`: a ROS 2 robot as the run's plant, over rmw_zenoh, with nothing of ROS
installed.

A recipe: open a session to the robot's Zenoh router (client mode, as an outside participant
of ``rmw_zenohd`` must), declare the bridge's node, subscription and publisher as the ROS 2
graph's liveliness tokens (``ros2 node list`` / ``ros2 topic list`` on the robot's side see
them), check that the robot subscribes to its command topic with the command type of the
mapping (a ``Twist`` and a ``TwistStamped`` never meet: refused with a message naming both),
wait for its first odometry, then run the plant's own loop (:func:`services.plant.main`)
with each robot's :class:`tubempc.ros2.plant.Ros2Robot` in place of the simulator: the bridge
*is* the run's plant on the tubempc bus (its states, its record, its role's credentials).
What a sample means is the core's (:mod:`tubempc.ros2`); this module only wires it.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict

from tubempc import kinds
from tubempc.errors import ScenarioError, TubeMPCError
from tubempc.ros2 import graph as g
from tubempc.ros2 import messages as rm
from tubempc.ros2.plant import COMMAND_TYPES, Mapping, read_mapping

from . import bus
from . import plant as plant_service
from .plant import robot_names

__all__ = ["SERVICE", "main", "check_command_type"]

SERVICE = "ros2-bridge"
_log = logging.getLogger("tubempc.ros2_bridge")


def check_command_type(session, domain: int, topic: str, ros_type: str, timeout_s: float,
                       stop: threading.Event | None = None) -> str:  # fmt: skip
    """Wait (at most ``timeout_s``) for the agent's subscription of its command ``topic``
    among the graph's tokens; return ``ros_type`` if it subscribes with that type. Raises
    :class:`TubeMPCError` when it subscribes with another type, or when none appears."""
    want = g.dds_type(ros_type)
    topic = g.qualified(topic)
    deadline = time.monotonic() + timeout_s
    seen: set[str] = set()
    while True:
        prefix = f"{g.LIVELINESS_PREFIX}/{domain}/**"
        for token in bus.tokens(session, prefix, timeout_s=min(1.0, max(0.1, timeout_s))):
            e = g.parse_entity_token(token)
            if e is None or e["kind"] != "MS" or e["topic"] != topic:
                continue
            if e["dds_type"] == want and e["type_hash"] == rm.type_hash(ros_type):
                return ros_type
            seen.add(f"{e['dds_type']} ({e['type_hash'][:20]}...)")
        if seen:
            raise ScenarioError(
                f"the robot subscribes to {topic} as {', '.join(sorted(seen))}, not {want}: "
                "set the command's type in the mapping (a robot's cmd_type: one of "
                f"{', '.join(COMMAND_TYPES)})",
                field="cmd_type",
            )
        if time.monotonic() > deadline or (stop is not None and stop.is_set()):
            raise TubeMPCError(f"no subscriber of {topic} on ROS_DOMAIN_ID {domain} "
                               f"within {timeout_s} s: is the robot's router reachable "
                               "(client mode) and its driver running?")  # fmt: skip
        time.sleep(0.2)


def main(conf, spec, *, ros_conf, mapping: Mapping | str | None = None, robots: int = 1,
         clock: str = "realtime", wait_robot_s: float = 30.0, answer_timeout_s: float = 5.0,
         stop_event: threading.Event | None = None, **plant_options) -> dict:  # fmt: skip
    """Run the agents of ``spec`` that are on ROS 2, reached with ``ros_conf`` (their topics
    from ``mapping``: a :class:`~tubempc.ros2.plant.Mapping`, a file, or None for the
    defaults; what they are the kind says, :meth:`~tubempc.loop.spec.RunSpec.ros2_plant`), as
    the plant of the run on the bus of ``conf``. Returns the plant's statistics and, per
    agent, the bridge's (``robots``)."""
    spec = kinds.as_spec(spec)
    if not isinstance(mapping, Mapping):
        mapping = read_mapping(mapping)
    names = robot_names(robots, spec.agent_prefix)
    stop = stop_event if stop_event is not None else bus.install_stop_handler()
    made: dict = {}
    with bus.open_session(ros_conf) as ros:
        node = g.Node(mapping.node, bus.zid(ros), mapping.domain, mapping.namespace)
        handles = [bus.declare_token(ros, node.token)]
        try:
            for r in names:
                plant = spec.ros2_plant(mapping, r, len(names), lockstep=clock == "lockstep",
                                        answer_timeout_s=answer_timeout_s)  # fmt: skip
                check_command_type(ros, mapping.domain, plant.command_topic, plant.command_type,
                                   wait_robot_s, stop)  # fmt: skip
                pub = node.entity("MP", plant.command_topic, plant.command_type,
                                  rm.type_hash(plant.command_type))  # fmt: skip
                publisher = bus.open_publisher(ros, pub.key)
                handles += [publisher, bus.declare_token(ros, pub.token)]
                plant.connect(lambda payload, att, p=publisher: bus.put_bytes(p, payload, att),
                              pub.gid)  # fmt: skip
                for i, (topic, typ) in enumerate(plant.subscriptions):
                    sub = node.entity("MS", topic, typ, rm.type_hash(typ))
                    # every type of the topic: a robot publishing another is counted, named
                    handles.append(bus.subscribe(
                        ros, g.topic_keys(mapping.domain, topic, mapping.namespace),
                        lambda rec, i=i, p=plant: p.on_sample(i, rec.payload, rec.attachment,
                                                              rec.key),
                    ))  # fmt: skip
                    handles.append(bus.declare_token(ros, sub.token))
                made[r] = plant
            for r, plant in made.items():
                if not plant.wait_first(wait_robot_s, stop):
                    raise TubeMPCError(f"{r}: nothing on {plant.first_missing} within "
                                       f"{wait_robot_s} s ({plant.stats.invalid} refused: "
                                       f"{plant.stats.last_error or 'none'})")  # fmt: skip
            _log.info("bridging %d robot(s) on ROS_DOMAIN_ID %d", len(made), mapping.domain)
            stats = plant_service.main(conf, spec, robots=robots, clock=clock,
                                       stop_event=stop, plants=lambda _names: made,
                                       **plant_options)  # fmt: skip
        finally:
            bus.close(*reversed(handles))
    return {"plant": dict(stats.__dict__), "robots": {r: asdict(x.stats) for r, x in made.items()}}
