"""A ROS 2 robot as the plant of a run: what the bridge (``tubempc ros2-bridge``) maps between
the robot's topics and the loop, without a network.

:class:`Ros2Robot` stands where the simulated plant of the robot's kind stands
(:meth:`~tubempc.kinds.robot.RobotSpec.make_plant`): ``measure()`` is the pose of the robot's
newest ``nav_msgs/msg/Odometry`` (and its slip: the newest of a configured topic, else the
mapping's default), ``apply(V)`` sends the track set-points as a twist on its command topic.
Every sample the robot sends is checked before it counts: its attachment (rmw_zenoh's, 33
bytes), its CDR, a finite pose; a bad one is counted and dropped, never raised.

In the ``lockstep`` clock the robot is expected to answer each command with its odometry of
the next step (a simulator stepping on each command): ``measure()`` after ``apply()`` waits
for that odometry — the first one sent (its attachment's source time) after the twist was —
and for the slip's (when the mapping names a slip topic: the two arrive in any order), at
most ``answer_timeout_s``, then takes the newest ones (counted ``late``). That needs the
robot's clock and the bridge's in step (one host, or synchronised). In ``realtime`` it takes
the newest one.

:class:`Mapping` is the mapping file (``docs/ros2.md``), checked like the system files: a
wrong field is refused with its name.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MessageError, ScenarioError
from . import graph as g
from . import messages as rm

__all__ = ["Mapping", "RobotTopics", "Ros2Robot", "COMMAND_TYPES", "read_mapping"]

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
class Mapping:
    """The bridge's mapping: its node (``node`` in ``namespace`` on ``domain``) and each
    robot's :class:`RobotTopics` (``robots``; a robot not listed gets ``/<robot>/odom`` and
    ``/<robot>/cmd_vel``, and the only one of a run ``/odom`` and ``/cmd_vel``)."""

    domain: int = 0
    namespace: str = "/"
    node: str = "tubempc_bridge"
    robots: dict[str, RobotTopics] = field(default_factory=dict)

    def topics(self, robot: str, fleet: int = 1) -> RobotTopics:
        if robot in self.robots:
            return self.robots[robot]
        if fleet == 1:
            return RobotTopics()
        return RobotTopics(odom=f"/{robot}/odom", cmd_vel=f"/{robot}/cmd_vel")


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


def read_mapping(source: str | Path | dict | None) -> Mapping:
    """The :class:`Mapping` of a TOML file (or of its parsed dict; ``None``: the defaults).
    Raises :class:`~tubempc.errors.ScenarioError` naming the field for anything wrong."""
    if source is None:
        return Mapping()
    if isinstance(source, dict):
        doc = source
    else:
        import tomllib

        path = Path(source)
        try:
            doc = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ScenarioError(f"{path}: no such mapping file") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ScenarioError(f"{path}: {e}") from None
    unknown = set(doc) - {"ros2", "robots"}
    if unknown:
        raise ScenarioError(f"mapping: unknown table(s) {sorted(unknown)} (ros2, robots)")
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
    table = doc.get("robots", {})
    if not isinstance(table, dict):
        raise ScenarioError("robots: expected a table of robots")
    for name, t in table.items():
        where = f"robots.{name}"
        if not isinstance(t, dict):
            raise ScenarioError(f"{where}: expected a table")
        bad = set(t) - {"odom", "cmd_vel", "cmd_type", "slip", "slip_default"}
        if bad:
            raise ScenarioError(f"{where}: unknown field(s) {sorted(bad)}")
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
        topics = RobotTopics(
            odom=_field(t, "odom", str, where, d.odom),
            cmd_vel=_field(t, "cmd_vel", str, where, d.cmd_vel),
            cmd_type=cmd_type,
            slip=_field(t, "slip", str, where, ""),
            slip_default=(float(slip_default[0]), float(slip_default[1])),
        )
        for name_ in ("odom", "cmd_vel", "slip"):
            value = getattr(topics, name_)
            if value:
                try:
                    g.qualified(value)
                except ValueError as e:
                    raise ScenarioError(f"{where}.{name_}: {e}") from None
        robots[str(name)] = topics
    return Mapping(domain=domain, namespace=namespace, node=node, robots=robots)


class _Slip:
    """``at(k)``: the slip the robot measured last (what a ``done`` state reports)."""

    def __init__(self, robot: Ros2Robot):
        self._robot = robot

    def at(self, k: int) -> np.ndarray:
        return self._robot.slip_now()


@dataclass
class Ros2RobotStats:
    """What the bridge took from one robot: ``odometry`` samples used, ``invalid`` ones
    (bad CDR, a non-finite pose, no or a wrong attachment: ``last_error``), ``late`` answers
    (lockstep: no odometry within the timeout after a command), ``seq_gaps`` (the robot's
    attachment sequence skipped: samples lost), ``twists`` sent."""

    odometry: int = 0
    slips: int = 0
    invalid: int = 0
    late: int = 0
    seq_gaps: int = 0
    twists: int = 0
    last_error: str = ""


class Ros2Robot:
    """One robot on ROS 2 as a plant (module docstring). ``send(payload, attachment)``
    publishes on its command topic; ``gid`` is that publisher's GID; ``b`` the track width."""

    def __init__(self, topics: RobotTopics, b: float, send, gid: bytes, *,
                 lockstep: bool = True, answer_timeout_s: float = 5.0):  # fmt: skip
        self.topics = topics
        self.b = float(b)
        self._send = send
        self._gid = bytes(gid)
        self.lockstep = bool(lockstep)
        self.answer_timeout_s = float(answer_timeout_s)
        self.k = 0
        self.V_applied = np.zeros(2)
        self.stats = Ros2RobotStats()
        self.slip = _Slip(self)
        self._cond = threading.Condition()
        self._pose: np.ndarray | None = None
        self._answers = 0  # odometry sent after the last twist
        self._answered = 0  # ... as counted when it was sent
        self._slip_answers = 0  # the same for the slip (lockstep waits for both)
        self._slip_answered = 0
        self._sent_ns = 0
        self._slip = np.asarray(topics.slip_default, float)
        self._seq_out = 0
        self._seq_in: dict[bytes, int] = {}

    # ------------------------------------------------------------------ the robot's samples
    def _attachment(self, attachment: bytes | None) -> g.Attachment:
        a = g.Attachment.decode(attachment)
        last = self._seq_in.get(a.gid)
        if last is not None and a.seq > last + 1:
            self.stats.seq_gaps += a.seq - last - 1
        if len(self._seq_in) < 64 or a.gid in self._seq_in:
            self._seq_in[a.gid] = a.seq
        return a

    def on_odometry(self, payload: bytes, attachment: bytes | None) -> None:
        """An odometry sample (on a Zenoh thread): never raises."""
        try:
            with self._cond:
                a = self._attachment(attachment)
            pose = rm.pose_of_odometry(rm.decode(payload, rm.ODOMETRY))
        except Exception as e:  # noqa: BLE001 - counted; the bridge goes on
            with self._cond:
                self.stats.invalid += 1
                self.stats.last_error = f"{self.topics.odom}: {e}"[:300]
            return
        with self._cond:
            self._pose = pose
            if a.stamp_ns >= self._sent_ns:  # (lockstep: sent after the last twist)
                self._answers += 1
            self.stats.odometry += 1
            self._cond.notify_all()

    def on_slip(self, payload: bytes, attachment: bytes | None) -> None:
        """A slip sample ``[i_R, i_L]`` (on a Zenoh thread): never raises."""
        try:
            with self._cond:
                a = self._attachment(attachment)
            slip = rm.values_of(rm.decode(payload, rm.FLOAT64_ARRAY), 2)
            if not np.all((slip >= 0) & (slip < 1)):
                raise MessageError("slips outside [0, 1)", "data")
        except Exception as e:  # noqa: BLE001
            with self._cond:
                self.stats.invalid += 1
                self.stats.last_error = f"{self.topics.slip}: {e}"[:300]
            return
        with self._cond:
            self._slip = slip
            if a.stamp_ns >= self._sent_ns:
                self._slip_answers += 1
            self.stats.slips += 1
            self._cond.notify_all()

    # ------------------------------------------------------------------ the plant's side
    def wait_first(self, timeout_s: float, stop=None) -> bool:
        """Wait for the robot's first odometry; True once it came."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._pose is None:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(min(left, 0.1))
            return True

    def slip_now(self) -> np.ndarray:
        with self._cond:
            return self._slip.copy()

    @property
    def pose(self) -> np.ndarray:
        with self._cond:
            return np.zeros(3) if self._pose is None else self._pose.copy()

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """The pose of the newest odometry and the slip (lockstep: the odometry that
        answered the last command, waited for)."""
        with self._cond:
            if self.lockstep and self.k > 0:
                deadline = time.monotonic() + self.answer_timeout_s
                while self._answers <= self._answered or (
                    self.topics.slip and self._slip_answers <= self._slip_answered
                ):
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.stats.late += 1
                        break
                    self._cond.wait(left)
            if self._pose is None:
                raise MessageError(f"no odometry from {self.topics.odom} yet", "odom")
            return self._pose.copy(), self._slip.copy()

    def apply(self, V) -> None:
        """Send the set-points ``V = (V_R, V_L)`` as the robot's twist."""
        V = np.asarray(V, float)
        v, w = rm.twist_of_tracks(V, self.b)
        stamp = time.time_ns()
        if self.topics.cmd_type == rm.TWIST_STAMPED:
            msg = rm.twist_stamped(v, w, stamp)
        else:
            msg = rm.twist(v, w)
        self._seq_out += 1
        attachment = g.Attachment(self._seq_out, stamp, self._gid).encode()
        with self._cond:
            self._answered, self._sent_ns = self._answers, stamp
            self._slip_answered = self._slip_answers
        self._send(rm.encode(msg, self.topics.cmd_type), attachment)
        self.stats.twists += 1
        self.V_applied = V.copy()
        self.k += 1
