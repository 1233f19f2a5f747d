"""A simulated robot behind ROS 2 topics, as a robot's driver would be: what ``tubempc
ros2-robot`` (and so ``tubempc demo --ros2``) runs in place of a real ROS 2 robot.

:class:`SimulatedRobot` holds one agent's simulator (the kind's, :meth:`RunSpec.make_plant`)
and speaks the rmw_zenoh wire of :mod:`tubempc.ros2.graph`: it publishes its measurement of
the step — the slip (``std_msgs/msg/Float64MultiArray`` ``[i_R, i_L]``) then the odometry
(``nav_msgs/msg/Odometry``) — and steps once per twist it receives on its command topic,
then publishes the next step's measurement: the lockstep of a simulator. Each measurement is
drawn once per step (the simulator's noise stream does not depend on how often it is sent),
so a run through the bridge sees what the in-process run sees. Pure: the service sends what
it returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import MessageError, ScenarioError
from . import graph as g
from . import messages as rm
from .plant import RobotTopics

__all__ = ["SimulatedRobot", "Outgoing"]


@dataclass(frozen=True)
class Outgoing:
    """One sample to publish: its data ``key``, ``payload`` and ``attachment``."""

    key: str
    payload: bytes
    attachment: bytes


class SimulatedRobot:
    """One simulated robot on ROS 2 (module docstring): ``plant`` the kind's simulator, ``b``
    its track width, its entities declared on ``node`` for ``topics``."""

    def __init__(self, plant, b: float, node: g.Node, topics: RobotTopics):
        if not topics.slip:
            raise ScenarioError("a simulated robot publishes its slip: the mapping needs a "
                                "slip topic for it", field="slip")  # fmt: skip
        self.plant, self.b, self.topics = plant, float(b), topics
        self.odom = node.entity("MP", topics.odom, rm.ODOMETRY, rm.type_hash(rm.ODOMETRY))
        self.slip = node.entity("MP", topics.slip, rm.FLOAT64_ARRAY,
                                rm.type_hash(rm.FLOAT64_ARRAY))  # fmt: skip
        self.cmd = node.entity("MS", topics.cmd_vel, topics.cmd_type,
                               rm.type_hash(topics.cmd_type))  # fmt: skip
        self._seq = {self.odom.key: 0, self.slip.key: 0}
        self._measured: tuple[bytes, bytes] | None = None
        self._last_in: dict[bytes, int] = {}
        self.twists = 0
        self.invalid = 0
        self.last_error = ""

    @property
    def entities(self) -> list[g.Entity]:
        return [self.odom, self.slip, self.cmd]

    @property
    def done(self) -> bool:
        return bool(self.plant.done)

    def _attach(self, entity: g.Entity, stamp_ns: int) -> bytes:
        self._seq[entity.key] += 1
        return g.Attachment(self._seq[entity.key], stamp_ns, entity.gid).encode()

    def _measure(self, stamp_ns: int) -> tuple[bytes, bytes]:
        pose, slip = self.plant.measure()
        odom = rm.encode(rm.odometry(pose, stamp_ns), rm.ODOMETRY)
        return rm.encode(rm.vector(np.clip(slip, 0.0, 0.999)), rm.FLOAT64_ARRAY), odom

    def measurement(self, stamp_ns: int) -> list[Outgoing]:
        """The step's measurement to publish (drawn at the first call of a step, the same
        values when sent again): the slip, then the odometry."""
        if self._measured is None:
            self._measured = self._measure(stamp_ns)
        slip, odom = self._measured
        return [Outgoing(self.slip.key, slip, self._attach(self.slip, stamp_ns)),
                Outgoing(self.odom.key, odom, self._attach(self.odom, stamp_ns))]  # fmt: skip

    def on_twist(self, payload: bytes, attachment: bytes | None, stamp_ns: int) -> list[Outgoing]:
        """A twist received: step the simulator with its set-points and return the next
        step's measurement. A bad sample (no attachment, not CDR of the command type, not
        finite) is counted and changes nothing (``[]``)."""
        if self.done:
            return []
        try:
            a = g.Attachment.decode(attachment)
            msg = rm.decode(payload, self.topics.cmd_type)
            V = rm.tracks_of_twist(msg, self.b)
            if self._last_in.get(a.gid, 0) >= a.seq:
                raise MessageError(f"sequence {a.seq} again (or behind)", "attachment")
        except MessageError as e:
            self.invalid += 1
            self.last_error = f"{self.topics.cmd_vel}: {e}"[:300]
            return []
        self._last_in[a.gid] = a.seq
        self.plant.apply(V)
        self.twists += 1
        self._measured = None
        return self.measurement(stamp_ns)
