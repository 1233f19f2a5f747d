"""A simulated agent behind ROS 2 topics, as a robot's driver would be: what ``tubempc
ros2-robot`` (and so ``tubempc demo --ros2``) runs in place of a real ROS 2 robot.

A :class:`SimulatedAgent` holds one agent's simulator (the kind's, :meth:`RunSpec.make_plant`)
and speaks the rmw_zenoh wire of :mod:`tubempc.ros2.graph`: it publishes its measurement of
the step — :class:`SimulatedRobot`: the slip (``std_msgs/msg/Float64MultiArray``
``[i_R, i_L]``) then the odometry (``nav_msgs/msg/Odometry``); :class:`SimulatedSystem`: the
parameters then the state — and steps once per command it receives on its command topic,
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

__all__ = ["SimulatedAgent", "SimulatedRobot", "SimulatedSystem", "Outgoing"]


@dataclass(frozen=True)
class Outgoing:
    """One sample to publish: its data ``key``, ``payload`` and ``attachment``."""

    key: str
    payload: bytes
    attachment: bytes


class SimulatedAgent:
    """One simulated agent on ROS 2 (module docstring): ``plant`` the kind's simulator; its
    measurement published on :attr:`outputs` (entities of ``node``, in the order they are
    sent: the step's answer is complete with the last), its command taken on :attr:`cmd`.
    A kind's agent says how a measurement becomes payloads (:meth:`_payloads`) and a command
    an input (:meth:`_input`)."""

    def __init__(self, plant, node: g.Node, outputs: list[tuple[str, str]],
                 command: tuple[str, str]):  # fmt: skip
        self.plant = plant
        self.outputs = [node.entity("MP", t, typ, rm.type_hash(typ)) for t, typ in outputs]
        topic, typ = command
        self.cmd_type = typ
        self.cmd = node.entity("MS", topic, typ, rm.type_hash(typ))
        self._seq = {e.key: 0 for e in self.outputs}
        self._measured: list[bytes] | None = None
        self._last_in: dict[bytes, int] = {}
        self.twists = 0
        self.invalid = 0
        self.last_error = ""

    @property
    def entities(self) -> list[g.Entity]:
        return [*self.outputs, self.cmd]

    @property
    def watch_topic(self) -> str:
        """The topic whose subscribers get this agent's first measurement."""
        return self.outputs[-1].topic

    @property
    def done(self) -> bool:
        return bool(self.plant.done)

    def _attach(self, entity: g.Entity, stamp_ns: int) -> bytes:
        self._seq[entity.key] += 1
        return g.Attachment(self._seq[entity.key], stamp_ns, entity.gid).encode()

    def _payloads(self, stamp_ns: int) -> list[bytes]:
        raise NotImplementedError

    def _input(self, msg) -> np.ndarray:
        raise NotImplementedError

    def measurement(self, stamp_ns: int) -> list[Outgoing]:
        """The step's measurement to publish (drawn at the first call of a step, the same
        values when sent again)."""
        if self._measured is None:
            self._measured = self._payloads(stamp_ns)
        return [Outgoing(e.key, p, self._attach(e, stamp_ns))
                for e, p in zip(self.outputs, self._measured)]  # fmt: skip

    def on_twist(self, payload: bytes, attachment: bytes | None, stamp_ns: int) -> list[Outgoing]:
        """A command received: step the simulator with it and return the next step's
        measurement. A bad sample (no attachment, not CDR of the command type, not finite,
        a sequence again) is counted and changes nothing (``[]``)."""
        if self.done:
            return []
        try:
            a = g.Attachment.decode(attachment)
            u = self._input(rm.decode(payload, self.cmd_type))
            if self._last_in.get(a.gid, 0) >= a.seq:
                raise MessageError(f"sequence {a.seq} again (or behind)", "attachment")
        except MessageError as e:
            self.invalid += 1
            self.last_error = f"{self.cmd.topic}: {e}"[:300]
            return []
        self._last_in[a.gid] = a.seq
        self.plant.apply(u)
        self.twists += 1
        self._measured = None
        return self.measurement(stamp_ns)


class SimulatedRobot(SimulatedAgent):
    """The tracked robot's simulator (``b`` its track width): its slip then its odometry out,
    its twist in."""

    def __init__(self, plant, b: float, node: g.Node, topics: RobotTopics):
        if not topics.slip:
            raise ScenarioError("a simulated robot publishes its slip: the mapping needs a "
                                "slip topic for it", field="slip")  # fmt: skip
        self.b, self.topics = float(b), topics
        super().__init__(plant, node, [(topics.slip, rm.FLOAT64_ARRAY), (topics.odom, rm.ODOMETRY)],
                         (topics.cmd_vel, topics.cmd_type))  # fmt: skip

    def _payloads(self, stamp_ns: int) -> list[bytes]:
        pose, slip = self.plant.measure()  # once per step: the simulation's noise stream
        return [rm.encode(rm.vector(np.clip(slip, 0.0, 0.999)), rm.FLOAT64_ARRAY),
                rm.encode(rm.odometry(pose, stamp_ns), rm.ODOMETRY)]  # fmt: skip

    def _input(self, msg) -> np.ndarray:
        return rm.tracks_of_twist(msg, self.b)


class SimulatedSystem(SimulatedAgent):
    """A system's simulator: its parameters then its state out, its input in
    (``Float64MultiArray`` each)."""

    def __init__(self, plant, node: g.Node, topics):
        self.topics = topics
        super().__init__(plant, node, [(topics.theta, rm.FLOAT64_ARRAY),
                                       (topics.state, rm.FLOAT64_ARRAY)],
                         (topics.input, rm.FLOAT64_ARRAY))  # fmt: skip

    def _payloads(self, stamp_ns: int) -> list[bytes]:
        x, theta = self.plant.measure()
        return [rm.encode(rm.vector(theta), rm.FLOAT64_ARRAY),
                rm.encode(rm.vector(x), rm.FLOAT64_ARRAY)]  # fmt: skip

    def _input(self, msg) -> np.ndarray:
        return rm.values_of(msg, self.plant.system.m)
