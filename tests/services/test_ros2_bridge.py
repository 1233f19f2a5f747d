"""A ROS 2 robot driven by `tubempc ros2-bridge` + `tubempc controller`, over a real Zenoh router
on 127.0.0.1, the robot played by ``pyzeros`` (an rmw_zenoh participant no one here wrote:
its node, its tokens, its attachments, its own CDR) stepping the scenario's simulator on each
twist it receives. The oracle is the in-process run of the same scenario: the controller saw
the same errors and asked the same set-points, to the rounding of the twist conversion."""

from __future__ import annotations

import asyncio
import queue
import threading
import time

import numpy as np
import pytest
import zenoh
from _zclient import client_config
from pyzeros.node import Node as PzNode
from pyzeros.pub import Pub as PzPub
from pyzeros.qos import QosProfile
from pyzeros.sub import RawSub
from ros2_pyterfaces.cydr.geometry_msgs.msg import Twist
from ros2_pyterfaces.cydr.nav_msgs.msg import Odometry
from ros2_pyterfaces.cydr.std_msgs.msg import Float64MultiArray

from services.common import ServiceProcess
from services.launcher import free_port, service_argv
from tubempc.analysis.load import load
from tubempc.ros2 import graph as g
from tubempc.ros2 import messages as rm
from tubempc.scenario import load_scenario
from tubempc.sim import Plant, simulate

pytestmark = pytest.mark.network


class _Float64MultiArray(Float64MultiArray):
    """pyzeros 0.1.0's Float64MultiArray is not ROS's: another type hash than the type
    description JSON of ros-std-msgs 5.3.6 (which rosbags matches) and a CDR without the
    layout. A real ROS 2 node publishes the slip on ROS's key, in ROS's CDR: so does the robot
    played here (its publisher declared with ROS's hash, its slip serialised by rosbags; its
    odometry and twists stay pyzeros' own)."""

    @classmethod
    def hash_rihs01(cls) -> str:
        return rm.TYPE_HASHES[rm.FLOAT64_ARRAY]


class _Robot:
    """The scenario's simulator behind ROS 2 topics, as a ROS 2 robot driver would be: it
    publishes /slip then /odom (its measurement of the step), and steps once per /cmd_vel.
    The ROS 2 participant is a library no one here wrote (a subclass per library); a
    session of the test's own watches the graph and the twists' attachments."""

    def __init__(self, endpoint: str, scenario, cmd_type=Twist):
        self.scenario, self.plant = scenario, Plant(scenario)
        self.twists: queue.Queue = queue.Queue()
        self.attachments: list = []
        self.stop = threading.Event()
        # its first measurement goes out once a reader of each of its topics is on the graph
        # (the bridge's subscription tokens: it subscribes to /odom before /slip, and a slip
        # sent before its reader exists is lost), never while a twist may be on its way
        self.reader = threading.Event()
        readers: set[str] = set()

        def on_token(sample) -> None:
            e = g.parse_entity_token(str(sample.key_expr))
            if e is not None and e["kind"] == "MS" and e["topic"] in ("/odom", "/slip"):
                readers.add(e["topic"])
                if len(readers) == 2:
                    self.reader.set()

        def on_twist(sample) -> None:
            self.attachments.append(sample.attachment.to_bytes() if sample.attachment else None)

        self.watch = zenoh.open(client_config(endpoint))
        self.tokens = self.watch.liveliness().declare_subscriber("@ros2_lv/0/**", on_token,
                                                                 history=True)  # fmt: skip
        self.twist_watch = self.watch.declare_subscriber("0/cmd_vel/**", on_twist)
        self._open(endpoint, cmd_type)
        self.thread = threading.Thread(target=self._run, daemon=True)

    # what each library does its own way
    def _open(self, endpoint: str, cmd_type) -> None:
        raise NotImplementedError

    def _zenoh_publishers(self) -> list:
        raise NotImplementedError

    def _publish(self, pose, slip) -> None:
        raise NotImplementedError

    def _velocities(self, twist) -> tuple[float, float]:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def graph(self) -> dict | None:
        """The graph as the library's own discovery sees it, where it has such a view."""
        return None

    def _run(self) -> None:
        b = self.scenario.robot.b
        pose, slip = self.plant.measure()  # once per step: the noise stream is the simulation's
        while not self.reader.wait(0.1):
            if self.stop.is_set():
                return
        # and once its own publishers know of those readers: a client's publisher drops what
        # it believes no one reads, and the graph's token may reach it before the
        # subscription does (the bridge then waited out its 60 s for a slip under load)
        pubs = self._zenoh_publishers()
        deadline = time.monotonic() + 30
        while not all(p.matching_status.matching for p in pubs):
            if self.stop.is_set() or time.monotonic() > deadline:
                return
            time.sleep(0.05)
        self._publish(pose, slip)
        while not self.stop.is_set() and not self.plant.done:
            try:
                twist = self.twists.get(timeout=0.2)
            except queue.Empty:
                continue
            v, w = self._velocities(twist)
            self.plant.apply(np.array([v + w * b / 2, v - w * b / 2]))
            pose, slip = self.plant.measure()
            self._publish(pose, slip)

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(10)
        self._close()
        self.watch.close()


class _PyzerosRobot(_Robot):
    """Played by ``pyzeros``: its node, tokens, attachments and CDR (``cydr``)."""

    def _open(self, endpoint: str, cmd_type) -> None:
        # pyzeros ties its entities' lifetimes to an asyncio loop of the thread that makes them
        # (an earlier asyncio.run in this process leaves none current): one of its own
        self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        self.session = zenoh.open(client_config(endpoint))
        self.node = PzNode("robot_driver", session=self.session, domain_id=0)
        self.odom = PzPub(Odometry, "/odom", QosProfile(depth=10), session=self.node)
        self.slip = PzPub(_Float64MultiArray, "/slip", QosProfile(depth=10), session=self.node)
        self.cmd_type = cmd_type
        self.sub = RawSub(cmd_type, "/cmd_vel", self.twists.put, QosProfile(depth=10),
                          session=self.node)  # fmt: skip

    def _zenoh_publishers(self) -> list:
        return [self.odom.zenoh_pub, self.slip.zenoh_pub]

    def _publish(self, pose, slip) -> None:
        o = Odometry()
        o.pose.pose.position.x, o.pose.pose.position.y = float(pose[0]), float(pose[1])
        o.pose.pose.orientation.z = float(np.sin(pose[2] / 2))
        o.pose.pose.orientation.w = float(np.cos(pose[2] / 2))
        o.header.frame_id, o.child_frame_id = b"odom", b"base_link"
        self.slip.publish(rm.encode(rm.vector(slip), rm.FLOAT64_ARRAY))
        self.odom.publish(o)

    def _velocities(self, sample) -> tuple[float, float]:
        t = self.cmd_type.deserialize(sample.payload.to_bytes())
        return float(t.linear.x), float(t.angular.z)

    def _close(self) -> None:
        self.session.close()
        asyncio.set_event_loop(None)
        self.loop.close()


class _SdkRobot(_Robot):
    """Played by ``zenoh-ros2-sdk``: its own keys, tokens, attachments and type hashes
    (computed from the message definitions, the ``.msg`` files of ROS's own packages that
    the ros2 tier installs; it would otherwise clone them from GitHub); its CDR is rosbags'."""

    def _open(self, endpoint: str, cmd_type) -> None:
        import zenoh_ros2_sdk as sdk
        from _ros2 import ros2_share
        from zenoh_ros2_sdk import message_registry

        message_registry._registry = None  # (a module-level registry: this test's definitions)
        sdk.get_registry(str(ros2_share()))
        port = int(endpoint.rsplit(":", 1)[1])
        opts = dict(node_name="robot_driver", router_ip="127.0.0.1", router_port=port,
                    domain_id=0)  # fmt: skip
        self.odom = sdk.ROS2Publisher("/odom", rm.ODOMETRY, **opts)
        self.slip = sdk.ROS2Publisher("/slip", rm.FLOAT64_ARRAY, **opts)
        self.sub = sdk.ROS2Subscriber("/cmd_vel", rm.TWIST, self.twists.put, **opts)
        self.sdk = sdk

    def _zenoh_publishers(self) -> list:
        return [self.odom.pub, self.slip.pub]

    def _publish(self, pose, slip) -> None:
        T = self.sdk.ZenohSession.get_instance().store.types  # the sdk's own message classes
        time_ = T["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
        vec = T["geometry_msgs/msg/Vector3"]
        cov = np.zeros(36)
        self.slip.publish(layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                          data=np.asarray(slip, dtype=np.float64))  # fmt: skip
        self.odom.publish(
            header=T["std_msgs/msg/Header"](stamp=time_, frame_id="odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=float(np.sin(pose[2] / 2)), w=float(np.cos(pose[2] / 2)))),
                covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0)),
                covariance=cov),
        )  # fmt: skip

    def _velocities(self, t) -> tuple[float, float]:
        return float(t.linear.x), float(t.angular.z)

    def graph(self) -> dict:
        """The graph as the sdk's own discovery sees it (``ros2 topic info -v``)."""
        port = self.odom.session_mgr.router_port
        return {topic: self.sdk.get_topic_info(topic, domain_id=0, router_port=port,
                                               verbose=True, timeout=1.0)
                for topic in ("/odom", "/slip", "/cmd_vel")}  # fmt: skip

    def _close(self) -> None:
        for entity in (self.sub, self.odom, self.slip):
            entity.close()
        self.sdk.ZenohSession.get_instance().close()  # (a singleton: closing it forgets it)


@pytest.mark.parametrize("library", [
    # long end-to-end runs: the slow tier, which CI runs after the default
    pytest.param(_PyzerosRobot, marks=pytest.mark.slow, id="pyzeros"),
    # the sdk reads the message definitions of ROS's own packages: the ros2 tier
    pytest.param(_SdkRobot, marks=pytest.mark.ros2, id="zenoh-ros2-sdk"),
])  # fmt: skip
def test_a_ros2_robot_is_driven_through_the_scenario(tmp_path, library):
    scenario = load_scenario("smoke")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    conn = ["--connect", endpoint]
    mapping = tmp_path / "robot.toml"
    mapping.write_text('[robots.r0]\nodom = "/odom"\ncmd_vel = "/cmd_vel"\nslip = "/slip"\n')
    design = tmp_path / "design.json"
    children = []
    robot = None
    try:
        children.append(ServiceProcess("router", service_argv("router", "--listen", endpoint),
                                       tmp_path))  # fmt: skip
        children.append(ServiceProcess("design", service_argv(
            "design", "--once", "--scenario", "smoke", "--out", str(design)), tmp_path))
        deadline = time.monotonic() + 300
        while children[1].alive() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert children[1].poll() == 0, children[1].tail()
        robot = library(endpoint, scenario)
        robot.thread.start()
        children.append(ServiceProcess("recorder", service_argv(
            "recorder", *conn, "--out", str(tmp_path / "run.mcap")), tmp_path))
        children.append(ServiceProcess("controller", service_argv(
            "controller", "--scenario", "smoke", "--artefact", str(design), *conn), tmp_path))
        bridge = ServiceProcess("bridge", service_argv(
            "ros2-bridge", "--scenario", "smoke", "--clock", "lockstep", "--mapping",
            str(mapping), "--ros-connect", endpoint, *conn, "--wait-robot", "60"), tmp_path)
        children.append(bridge)
        # the ROS 2 graph as the robot's side sees it: the bridge's node and its entities
        with zenoh.open(client_config(endpoint)) as watcher:
            names: list[str] = []
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and len(names) < 4:
                names = [t for t in (str(r.ok.key_expr) for r in
                                     watcher.liveliness().get("@ros2_lv/0/**", timeout=1.0)
                                     if r.ok is not None) if "/tubempc_bridge" in t]
                time.sleep(0.2)
        seen = robot.graph()  # and as the robot's own library sees it, where it has a view
        deadline = time.monotonic() + 180
        while bridge.alive() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert bridge.poll() == 0, bridge.tail(3000)
        time.sleep(0.5)  # the last messages reach the recorder
    finally:
        if robot is not None:
            robot.close()
        for child in reversed(children):
            child.stop()
    kinds = sorted(t.split("/")[5] for t in names)
    assert kinds == ["MP", "MS", "MS", "NN"], names
    assert any(g.parse_entity_token(t) and g.parse_entity_token(t)["topic"] == "/cmd_vel"
               for t in names)  # fmt: skip
    if seen is not None:
        assert [e.node_name for e in seen["/cmd_vel"].publishers] == ["tubempc_bridge"], seen
        for topic in ("/odom", "/slip"):
            assert "tubempc_bridge" in [e.node_name for e in seen[topic].subscribers], seen
            assert seen[topic].topic_types == [rm.ODOMETRY if topic == "/odom"
                                               else rm.FLOAT64_ARRAY]  # fmt: skip
        for t in seen.values():  # every entity's QoS, theirs and ours, read as rmw_zenoh reads it
            for e in t.publishers + t.subscribers:
                assert g.Qos.decode(e.qos).depth >= 1, e
    # every twist carried rmw_zenoh's attachment, numbered from 1
    atts = [g.Attachment.decode(a) for a in robot.attachments]
    assert [a.seq for a in atts] == list(range(1, robot.plant.k + 1))
    # the controller saw what the in-process run sees, and asked the same set-points
    sim = simulate(scenario, "online")
    r0 = load(tmp_path / "run.mcap").robots["r0"]
    assert len(r0.commands) == len(sim.V_req) == robot.plant.k
    np.testing.assert_allclose(r0.e, sim.e, atol=1e-9, rtol=0)
    np.testing.assert_allclose(r0.V_req, sim.V_req, atol=1e-9, rtol=0)
    np.testing.assert_allclose(robot.plant.pose, sim.pose[-1], atol=1e-9, rtol=0)
    met = load(tmp_path / "run.mcap").metrics()
    assert met["constraint_violations"]["any"] == 0 and met["steps_without_command"] == 0


def test_a_robot_that_takes_another_command_type_is_refused_with_its_type(tmp_path, router):
    """A robot subscribing /cmd_vel as TwistStamped, a mapping that says Twist: the keys of
    the two never meet, so the bridge refuses at once, naming both types (exit 3: no
    restart cures it)."""
    from ros2_pyterfaces.cydr.geometry_msgs.msg import TwistStamped

    endpoint = router
    robot = None
    try:
        robot = _PyzerosRobot(endpoint, load_scenario("smoke"), cmd_type=TwistStamped)
        bridge = ServiceProcess("bridge", service_argv(
            "ros2-bridge", "--scenario", "smoke", "--ros-connect", endpoint, "--connect",
            endpoint, "--wait-robot", "20"), tmp_path)
        deadline = time.monotonic() + 60
        while bridge.alive() and time.monotonic() < deadline:
            time.sleep(0.2)
        code = bridge.poll()
    finally:
        if robot is not None:
            robot.close()
    log = bridge.tail(3000)
    assert code == 3, log
    assert "TwistStamped_" in log and "geometry_msgs::msg::dds_::Twist_" in log, log


@pytest.fixture(scope="module")
def native_and_ros2_demos(tmp_path_factory):
    from services.launcher import DemoOptions, run_demo

    out = {}
    for ros2 in (False, True):
        d = tmp_path_factory.mktemp("ros2" if ros2 else "native")
        out[ros2] = (d, run_demo(DemoOptions(scenario="smoke", out=str(d), ros2=ros2,
                                             report=False, timeout_s=180)))  # fmt: skip
    return out


def _flat(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_the_ros2_demo_ends_with_the_native_demo_s_metrics(native_and_ros2_demos):
    """`demo --ros2` (secured, as every demo): the simulated robot behind rmw_zenoh topics,
    the bridge as the run's plant; its analysed metrics equal the native demo's to 1e-9 (the
    twist conversion rounds), but the step times."""
    (_, native), (out, ros2) = native_and_ros2_demos[False], native_and_ros2_demos[True]
    assert native["ok"] and ros2["ok"], (native.get("error"), ros2.get("error"))
    assert ros2["secure"] is True
    a, b = dict(_flat(ros2["metrics"])), dict(_flat(native["metrics"]))
    assert set(a) == set(b)
    for key in a:
        if key.startswith("step_time"):
            continue
        if isinstance(a[key], float):
            assert abs(a[key] - b[key]) <= 1e-9, key
        else:
            assert a[key] == b[key], key
    robot = (out / "logs" / "ros2-robot.log").read_text().strip().splitlines()[-1]
    assert '"twists": 19' in robot and '"invalid": 0' in robot, robot
    assert '"cmd_vel": "/cmd_vel"' in (out / "ros2-mapping.json").read_text()


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_system_s_ros2_demo_ends_with_the_native_demo_s_metrics(tmp_path):
    """`demo --ros2 --system lpv2`: each agent's simulator publishes its state and
    parameters (Float64MultiArray) and steps on each input it receives; the bridge is the
    plant. Two agents, in a fleet's topics (/a0/state, ...). The metrics equal the native
    demo's to 1e-9."""
    from services.launcher import DemoOptions, run_demo

    results = {}
    for ros2 in (False, True):
        out = tmp_path / ("ros2" if ros2 else "native")
        results[ros2] = run_demo(DemoOptions(system="lpv2", steps=15, robots=2, ros2=ros2,
                                             out=str(out), report=False, timeout_s=180))
    native, ros2 = results[False], results[True]
    assert native["ok"] and ros2["ok"], (native.get("error"), ros2.get("error"))
    a, b = dict(_flat(ros2["metrics"])), dict(_flat(native["metrics"]))
    assert set(a) == set(b) and any(k.startswith("robots.a1.") for k in a)
    for key in a:
        if "step_time" in key:
            continue
        if isinstance(a[key], float):
            assert abs(a[key] - b[key]) <= 1e-9, key
        else:
            assert a[key] == b[key], key
    log = (tmp_path / "ros2" / "logs" / "ros2-robot.log").read_text().strip().splitlines()[-1]
    assert '"a1": {"twists": 15' in log, log


def test_demo_ros2_of_a_kind_without_ros2_agents_is_refused_up_front(tmp_path, monkeypatch):
    from services.launcher import DemoOptions, run_demo
    from tubempc.errors import ScenarioError
    from tubempc.kinds.system import SystemSpec

    monkeypatch.setattr(SystemSpec, "ros2", False)  # (a kind of one's own gives none)
    with pytest.raises(ScenarioError, match="no ROS 2 agents"):
        run_demo(DemoOptions(system="lpv2", ros2=True, out=str(tmp_path / "d")))
    assert not (tmp_path / "d").exists()
