"""An agent on ROS 2 as the plant of a run: what the bridge (``tubempc ros2-bridge``) maps
between the agent's topics and the loop, without a network.

A :class:`Ros2Plant` stands where the kind's simulator stands
(:meth:`~tubempc.loop.spec.RunSpec.make_plant`; the kind makes it,
:meth:`~tubempc.loop.spec.RunSpec.ros2_plant`): :class:`Ros2Robot` measures the pose of the
robot's newest ``nav_msgs/msg/Odometry`` (and its slip: the newest of a configured topic,
else the mapping's default) and sends the track set-points as a twist; :class:`Ros2System`
measures a system's state and parameters and sends its input, each a
``std_msgs/msg/Float64MultiArray``. Every sample is checked before it counts: its attachment
(rmw_zenoh's, 33 bytes), its CDR, finite values of the right size; a bad one is counted and
dropped, never raised.

In the ``lockstep`` clock the agent is expected to answer each command with its inputs of
the next step (a simulator stepping on each command): ``measure()`` after a command waits
for every input sent (its attachment's source time) after the command was — they arrive in
any order — at most ``answer_timeout_s``, then takes the newest ones (counted ``late``).
The agent's clock need not be the bridge's: each publisher's source times are read on the
bridge's clock by the smallest ``receive - source`` seen from it (its clock's offset plus
the shortest delivery; it only decreases as samples come), so an answer is one sent no
earlier than the command less that shortest delivery (:meth:`Ros2Plant.clock_offset_ns`).
In ``realtime`` it takes the newest ones.

:class:`Mapping` is the mapping file (``docs/ros2.md``), checked like the system files: a
wrong field is refused with its name.
"""

from __future__ import annotations

import json
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MessageError, ScenarioError
from . import graph as g
from . import messages as rm

__all__ = ["Mapping", "RobotTopics", "SystemTopics", "Ros2Plant", "Ros2Robot", "Ros2System",
           "COMMAND_TYPES", "read_mapping"]

COMMAND_TYPES = (rm.TWIST, rm.TWIST_STAMPED)
"""The command types a robot's ``cmd_vel`` may take (they have different keys: a publisher
of one never meets a subscriber of the other)."""


@dataclass(frozen=True)
class RobotTopics:
    """One robot's topics: ``odom`` in, ``cmd_vel`` out (of ``cmd_type``), ``slip`` in
    (``std_msgs/msg/Float64MultiArray`` ``[i_R, i_L]``; empty: none) or ``slip_default``."""

    odom: str = "/odom"
    cmd_vel: str = "/cmd_vel"
    cmd_type: str = rm.TWIST
    slip: str = ""
    slip_default: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SystemTopics:
    """One agent of any system: its measured ``state`` and parameters ``theta`` in, its
    ``input`` out, each a ``std_msgs/msg/Float64MultiArray``."""

    state: str = "/state"
    theta: str = "/theta"
    input: str = "/input"


@dataclass(frozen=True)
class Mapping:
    """The bridge's mapping: its node (``node`` in ``namespace`` on ``domain``), each robot's
    :class:`RobotTopics` (``robots``) and each system agent's :class:`SystemTopics`
    (``agents``); one not listed gets the defaults of :meth:`topics` and
    :meth:`system_topics`."""

    domain: int = 0
    namespace: str = "/"
    node: str = "tubempc_bridge"
    robots: dict[str, RobotTopics] = field(default_factory=dict)
    agents: dict[str, SystemTopics] = field(default_factory=dict)

    def topics(self, robot: str, fleet: int = 1) -> RobotTopics:
        """A robot's topics (``[robots.<id>]``)."""
        if robot in self.robots:
            return self.robots[robot]
        if fleet == 1:
            return RobotTopics()
        return RobotTopics(odom=f"/{robot}/odom", cmd_vel=f"/{robot}/cmd_vel")

    def system_topics(self, agent: str, fleet: int = 1) -> SystemTopics:
        """A system's agent's topics (``[agents.<id>]``; ``/state``, ``/theta``, ``/input``,
        under ``/<agent>/`` in a fleet)."""
        if agent in self.agents:
            return self.agents[agent]
        if fleet == 1:
            return SystemTopics()
        return SystemTopics(f"/{agent}/state", f"/{agent}/theta", f"/{agent}/input")


def _field(table: dict, name: str, kind, where: str, default):
    if name not in table:
        return default
    value = table[name]
    if kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    if not ok:
        raise ScenarioError(f"{where}.{name}: expected {kind.__name__}, got {value!r}")
    return value


def _tables(doc: dict, section: str, fields: tuple[str, ...], hint: str = ""):
    """``(name, where, table)`` of each entry of the mapping's ``section`` (robots, agents),
    each a table of the ``fields`` only (:class:`~tubempc.errors.ScenarioError` otherwise)."""
    table = doc.get(section, {})
    if not isinstance(table, dict):
        raise ScenarioError(f"{section}: expected a table of {section}")
    for name, t in table.items():
        where = f"{section}.{name}"
        if not isinstance(t, dict):
            raise ScenarioError(f"{where}: expected a table")
        bad = set(t) - set(fields)
        if bad:
            raise ScenarioError(f"{where}: unknown field(s) {sorted(bad)}{hint}")
        yield name, where, t


def _topic(table: dict, name: str, where: str, default: str) -> str:
    """A topic field of a mapping's table (a string that names a ROS 2 topic, or empty)."""
    value = _field(table, name, str, where, default)
    if value:
        try:
            g.qualified(value)
        except ValueError as e:
            raise ScenarioError(f"{where}.{name}: {e}") from None
    return value


def read_mapping(source: str | Path | dict | None) -> Mapping:
    """The :class:`Mapping` of a TOML file (``.json``: the same tables in JSON), or of its
    parsed dict (``None``: the defaults).
    Raises :class:`~tubempc.errors.ScenarioError` naming the field for anything wrong."""
    if source is None:
        return Mapping()
    if isinstance(source, dict):
        doc = source
    else:
        path = Path(source)
        try:
            text = path.read_text()
            doc = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except FileNotFoundError:
            raise ScenarioError(f"{path}: no such mapping file") from None
        except (OSError, UnicodeDecodeError, ValueError) as e:  # (TOML's and JSON's errors)
            raise ScenarioError(f"{path}: {e}") from None
        if not isinstance(doc, dict):
            raise ScenarioError(f"{path}: a mapping is a table")
    unknown = set(doc) - {"ros2", "robots", "agents"}
    if unknown:
        raise ScenarioError(f"mapping: unknown table(s) {sorted(unknown)} (ros2, robots, "
                            "agents)")  # fmt: skip
    top = doc.get("ros2", {})
    if not isinstance(top, dict):
        raise ScenarioError("ros2: expected a table")
    bad = set(top) - {"domain", "namespace", "node"}
    if bad:
        raise ScenarioError(f"ros2: unknown field(s) {sorted(bad)} (domain, namespace, node)")
    domain = _field(top, "domain", int, "ros2", 0)
    if not 0 <= domain <= 232:
        raise ScenarioError(f"ros2.domain: ROS_DOMAIN_ID in [0, 232], got {domain}")
    node = _field(top, "node", str, "ros2", "tubempc_bridge")
    namespace = _field(top, "namespace", str, "ros2", "/")
    try:
        g.Node(node, "0", domain, namespace)
    except ValueError as e:
        raise ScenarioError(f"ros2.node: {e}") from None
    robots = {}
    for name, where, t in _tables(doc, "robots",
                                  ("odom", "cmd_vel", "cmd_type", "slip", "slip_default")):
        d = RobotTopics()
        cmd_type = _field(t, "cmd_type", str, where, d.cmd_type)
        if cmd_type not in COMMAND_TYPES:
            raise ScenarioError(f"{where}.cmd_type: one of {list(COMMAND_TYPES)}, not "
                                f"{cmd_type!r}")  # fmt: skip
        slip_default = _field(t, "slip_default", list, where, list(d.slip_default))
        if len(slip_default) != 2 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1
            for v in slip_default
        ):
            raise ScenarioError(f"{where}.slip_default: two slips in [0, 1), got {slip_default}")
        robots[str(name)] = RobotTopics(
            odom=_topic(t, "odom", where, d.odom),
            cmd_vel=_topic(t, "cmd_vel", where, d.cmd_vel),
            cmd_type=cmd_type,
            slip=_topic(t, "slip", where, ""),
            slip_default=(float(slip_default[0]), float(slip_default[1])),
        )
    agents = {}
    for name, where, t in _tables(doc, "agents", ("state", "theta", "input"),
                                  hint=" (state, theta, input)"):
        d = SystemTopics(f"/{name}/state", f"/{name}/theta", f"/{name}/input")
        agents[str(name)] = SystemTopics(
            **{f: _topic(t, f, where, getattr(d, f)) for f in ("state", "theta", "input")}
        )
    return Mapping(domain=domain, namespace=namespace, node=node, robots=robots, agents=agents)


@dataclass
class Ros2PlantStats:
    """What the bridge took from one agent: ``samples`` used per topic, ``invalid`` ones
    (bad CDR, a non-finite value, no or a wrong attachment: ``last_error``), ``late`` answers
    (lockstep: not every input within the timeout after a command), ``seq_gaps`` (the
    publishers' attachment sequences skipped: samples lost), ``commands`` sent."""

    samples: dict = field(default_factory=dict)
    invalid: int = 0
    late: int = 0
    seq_gaps: int = 0
    commands: int = 0
    last_error: str = ""


class _Input:
    """One input topic of a :class:`Ros2Plant`: its newest value and how many arrived sent
    after the last command (the lockstep answer)."""

    __slots__ = ("topic", "ros_type", "parse", "value", "answers", "answered", "_keys")

    def __init__(self, topic: str, ros_type: str, parse, value=None):
        self.topic, self.ros_type, self.parse = topic, ros_type, parse
        self.value, self.answers, self.answered = value, 0, 0
        self._keys: set[str] = set()  # the keys of this type seen (checked once each)

    def check_key(self, key: str) -> None:
        """Raise :class:`MessageError` for a sample of the topic published as another type
        (or with another type hash) than the input's."""
        if key in self._keys:
            return
        fields = g.parse_data_key(key)
        if fields is None or fields["ros_type"] != self.ros_type:
            theirs = "another key" if fields is None else fields["ros_type"]
            raise MessageError(f"published as {theirs}, not {self.ros_type}", "type")
        if fields["type_hash"] != rm.type_hash(self.ros_type):
            raise MessageError(f"{self.ros_type} of another type hash than ROS's "
                               f"({fields['type_hash'][:20]}...)", "type")  # fmt: skip
        if len(self._keys) < 16:
            self._keys.add(key)


class Ros2Plant:
    """An agent on ROS 2 as the plant of a run (module docstring): the inputs it subscribes
    to (:attr:`subscriptions`, each parsed into a value; every one must come), the command it
    publishes (:attr:`command_topic` of :attr:`command_type`, built by
    :meth:`_command`). :meth:`connect` gives it the publisher (``send(payload,
    attachment)``) and its GID; :meth:`on_sample` takes a sample of input ``i`` (on a Zenoh
    thread: never raises)."""

    command_topic: str
    command_type: str

    def __init__(self, inputs: list[_Input], *, lockstep: bool = True,
                 answer_timeout_s: float = 5.0):  # fmt: skip
        self._inputs = inputs
        self.lockstep = bool(lockstep)
        self.answer_timeout_s = float(answer_timeout_s)
        self.k = 0
        self.stats = Ros2PlantStats(samples={i.topic: 0 for i in inputs})
        self._cond = threading.Condition()
        self._send = None
        self._gid = bytes(16)
        self._seq_out = 0
        self._seq_in: dict[bytes, int] = {}
        self._lag_ns: dict[bytes, int] = {}  # per publisher: the least receive - source
        self._sent_ns = 0

    @property
    def subscriptions(self) -> list[tuple[str, str]]:
        """``(topic, ros_type)`` of each input, in :meth:`on_sample`'s numbering."""
        return [(i.topic, i.ros_type) for i in self._inputs]

    def connect(self, send, gid: bytes) -> None:
        self._send, self._gid = send, bytes(gid)

    def _attachment(self, attachment: bytes | None, received_ns: int) -> g.Attachment:
        a = g.Attachment.decode(attachment)
        last = self._seq_in.get(a.gid)
        if last is not None and a.seq > last + 1:
            self.stats.seq_gaps += a.seq - last - 1
        if len(self._seq_in) < 64 or a.gid in self._seq_in:
            self._seq_in[a.gid] = a.seq
            lag = received_ns - a.stamp_ns
            self._lag_ns[a.gid] = min(lag, self._lag_ns.get(a.gid, lag))
        return a

    def clock_offset_ns(self, gid: bytes) -> int | None:
        """How far publisher ``gid``'s source times are behind the bridge's clock, at most:
        the least ``receive - source`` seen from it (None before its first sample)."""
        with self._cond:
            return self._lag_ns.get(bytes(gid))

    def on_sample(self, index: int, payload: bytes, attachment: bytes | None,
                  key: str | None = None) -> None:  # fmt: skip
        """``key``: the sample's key, where the subscription takes every type of the topic
        (:func:`~tubempc.ros2.graph.topic_keys`): one of another type is counted, not used."""
        inp = self._inputs[index]
        received = time.time_ns()
        try:
            if key is not None:
                inp.check_key(key)
            with self._cond:
                a = self._attachment(attachment, received)
            value = inp.parse(rm.decode(payload, inp.ros_type))
        except Exception as e:  # noqa: BLE001 - counted; the bridge goes on
            with self._cond:
                self.stats.invalid += 1
                self.stats.last_error = f"{inp.topic}: {e}"[:300]
            return
        with self._cond:
            inp.value = value
            # lockstep: sent after the last command, read on the bridge's clock
            if a.stamp_ns + self._lag_ns.get(a.gid, received - a.stamp_ns) >= self._sent_ns:
                inp.answers += 1
            self.stats.samples[inp.topic] += 1
            self._cond.notify_all()

    def wait_first(self, timeout_s: float, stop=None) -> bool:
        """Wait for a first value of every input; True once they came."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while any(i.value is None for i in self._inputs):
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(min(left, 0.1))
            return True

    @property
    def first_missing(self) -> str:
        """The first input with no value yet (for a message)."""
        with self._cond:
            return next((i.topic for i in self._inputs if i.value is None), "")

    def _values(self) -> list:
        """The inputs' newest values (lockstep, after a command: the ones that answered it,
        waited for)."""
        with self._cond:
            if self.lockstep and self.k > 0:
                deadline = time.monotonic() + self.answer_timeout_s
                while any(i.answers <= i.answered for i in self._inputs):
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.stats.late += 1
                        break
                    self._cond.wait(left)
            missing = [i.topic for i in self._inputs if i.value is None]
            if missing:
                raise MessageError(f"no sample from {missing[0]} yet", "input")
            return [np.array(i.value, copy=True) for i in self._inputs]

    def _command(self, u: np.ndarray, stamp_ns: int):
        raise NotImplementedError

    def send_command(self, u) -> None:
        """Publish the input ``u`` as the agent's command; the step advances."""
        u = np.asarray(u, float)
        stamp = time.time_ns()
        msg = self._command(u, stamp)
        self._seq_out += 1
        attachment = g.Attachment(self._seq_out, stamp, self._gid).encode()
        with self._cond:
            self._sent_ns = stamp
            for i in self._inputs:
                i.answered = i.answers
        self._send(rm.encode(msg, self.command_type), attachment)
        self.stats.commands += 1
        self.k += 1


class _Slip:
    """``at(k)``: the slip the robot measured last (what a ``done`` state reports)."""

    def __init__(self, robot: Ros2Robot):
        self._robot = robot

    def at(self, k: int) -> np.ndarray:
        return self._robot.measure_now()[1]


class Ros2Robot(Ros2Plant):
    """A tracked robot on ROS 2: its odometry (and slip, from a topic or the mapping's
    default) in, its twist out (``b`` the track width)."""

    def __init__(self, topics: RobotTopics, b: float, *, lockstep: bool = True,
                 answer_timeout_s: float = 5.0):  # fmt: skip
        self.topics, self.b = topics, float(b)
        inputs = [_Input(topics.odom, rm.ODOMETRY, rm.pose_of_odometry)]
        if topics.slip:
            inputs.append(_Input(topics.slip, rm.FLOAT64_ARRAY, _slips))
        super().__init__(inputs, lockstep=lockstep, answer_timeout_s=answer_timeout_s)
        self._default_slip = np.asarray(topics.slip_default, float)
        self.command_topic, self.command_type = topics.cmd_vel, topics.cmd_type
        self.V_applied = np.zeros(2)
        self.slip = _Slip(self)

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """``(pose, slip)``: the newest odometry's pose and the slip (lockstep: those that
        answered the last command, waited for)."""
        values = self._values()
        return values[0], (values[1] if len(values) > 1 else self._default_slip.copy())

    def measure_now(self) -> tuple[np.ndarray, np.ndarray]:
        with self._cond:
            pose = self._inputs[0].value
            slip = self._inputs[1].value if len(self._inputs) > 1 else self._default_slip
            return (np.zeros(3) if pose is None else np.array(pose),
                    np.array(slip if slip is not None else self._default_slip))  # fmt: skip

    @property
    def pose(self) -> np.ndarray:
        return self.measure_now()[0]

    def _command(self, V: np.ndarray, stamp_ns: int):
        v, w = rm.twist_of_tracks(V, self.b)
        if self.command_type == rm.TWIST_STAMPED:
            return rm.twist_stamped(v, w, stamp_ns)
        return rm.twist(v, w)

    def apply(self, V) -> None:
        """Send the set-points ``V = (V_R, V_L)`` as the robot's twist."""
        self.send_command(V)
        self.V_applied = np.asarray(V, float).copy()


def _slips(msg) -> np.ndarray:
    slip = rm.values_of(msg, 2)
    if not np.all((slip >= 0) & (slip < 1)):
        raise MessageError("slips outside [0, 1)", "data")
    return slip


class Ros2System(Ros2Plant):
    """An agent of any system on ROS 2: its state ``x`` and parameters ``θ`` in, its input
    ``u`` out, each a ``Float64MultiArray`` (sizes checked against ``system``)."""

    def __init__(self, topics: SystemTopics, system, *, lockstep: bool = True,
                 answer_timeout_s: float = 5.0):  # fmt: skip
        self.topics, self.system = topics, system
        n, p = system.n, system.p
        inputs = [_Input(topics.state, rm.FLOAT64_ARRAY, lambda msg: rm.values_of(msg, n)),
                  _Input(topics.theta, rm.FLOAT64_ARRAY, lambda msg: rm.values_of(msg, p))]
        super().__init__(inputs, lockstep=lockstep, answer_timeout_s=answer_timeout_s)
        self.command_topic, self.command_type = topics.input, rm.FLOAT64_ARRAY
        self.u_applied = np.empty(0)

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        x, theta = self._values()
        return x, theta

    def safe_input(self, ref_k: int | None = None) -> np.ndarray:
        return np.asarray(self.system.reference(self.k if ref_k is None else ref_k)[1], float)

    def _command(self, u: np.ndarray, stamp_ns: int):
        return rm.vector(u)

    def apply(self, u) -> None:
        self.send_command(u)
        self.u_applied = np.asarray(u, float).copy()
