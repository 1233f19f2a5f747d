"""The rmw_zenoh wire of tubempc.ros2 against implementations no one here wrote: keys,
liveliness tokens, GIDs, QoS strings and attachments against ``pyzeros`` (an rmw_zenoh
participant in Python, its own code); CDR payloads round-tripped through ``rosbags`` and
checked field by field; the type hashes against ROS's own (the Jazzy type-description JSON,
whose values the module ships) and ``rosbags``'."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pyzeros import node as pz_node  # the test-only oracle (the dev extra)
from pyzeros import pub as pz_pub
from pyzeros import sub as pz_sub
from pyzeros.builtin_msgs import Attachment as PzAttachment
from pyzeros.qos import QosProfile
from pyzeros.utils import rmw_zenoh_gid

from tubempc.errors import MessageError
from tubempc.ros2 import graph as g
from tubempc.ros2 import messages as rm

ZID = "1f2e3d4c5b6a79880123456789abcdef"
_SESSION = object()  # (pyzeros asks a session only for what the explicit ids already give)


@pytest.mark.parametrize("domain, topic, namespace", [(0, "/cmd_vel", "/"), (7, "odom", "/r0"),
                                                      (0, "r1/odom", "/")])  # fmt: skip
def test_data_keys_are_pyzeros(domain, topic, namespace):
    h = rm.type_hash(rm.TWIST)
    ours = g.data_key(domain, topic, rm.TWIST, h, namespace)
    theirs = pz_pub.publisher_keyexpr(topic, g.dds_type(rm.TWIST), h, namespace=namespace,
                                      domain_id=domain)  # fmt: skip
    assert ours == theirs
    assert g.data_key(0, "/cmd_vel", rm.TWIST, h) == (
        "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16fe0983d80e3cfe750d6835843d2"
        "65a9a6c46bd2e609fcddde6fb8d2a"
    )  # (the example of rmw_zenoh's design notes)


def _same_token(ours: str, theirs: str) -> bool:
    """Equal but for the QoS field, which must say the same profile as rmw_zenoh reads it
    (ours writes the durability always: test_qos_strings_are_pyzeros)."""
    a, b = ours.rsplit("/", 1), theirs.rsplit("/", 1)
    return a[0] == b[0] and g.Qos.decode(a[1]) == g.Qos.decode(b[1])


@pytest.mark.parametrize("namespace", ["/", "/r0"])
def test_node_and_entity_tokens_and_gids_are_pyzeros(namespace):
    node = g.Node("tubempc_bridge", ZID, domain=3, namespace=namespace, node_id=4)
    assert node.token == pz_node.token_keyexpr("tubempc_bridge", _SESSION, domain_id=3,
                                               namespace=namespace, _node_id=4, _zenoh_id=ZID,
                                               _entity_id=4)  # fmt: skip
    h = rm.type_hash(rm.ODOMETRY)
    sub = node.entity("MS", "odom", rm.ODOMETRY, h, g.Qos(depth=10))
    theirs = pz_sub.token_keyexpr("odom", g.dds_type(rm.ODOMETRY), h,
                                  QosProfile(depth=10), "tubempc_bridge", _SESSION,
                                  domain_id=3, namespace=namespace, _node_id=4,
                                  _zenoh_id=ZID, _entity_id=5)  # fmt: skip
    assert _same_token(sub.token, theirs)
    h = rm.type_hash(rm.TWIST_STAMPED)
    pub = node.entity("MP", "cmd_vel", rm.TWIST_STAMPED, h, g.Qos(reliability=2, depth=5))
    theirs = pz_pub.token_keyexpr("cmd_vel", g.dds_type(rm.TWIST_STAMPED), h,
                                  QosProfile(depth=5, reliability="best_effort"),
                                  "tubempc_bridge", _SESSION, domain_id=3, namespace=namespace,
                                  _node_id=4, _zenoh_id=ZID, _entity_id=6)  # fmt: skip
    assert _same_token(pub.token, theirs)
    for e in (sub, pub):
        assert e.gid == rmw_zenoh_gid(e.token) and len(e.gid) == 16
    parsed = g.parse_entity_token(pub.token)
    assert parsed["kind"] == "MP" and parsed["type_hash"] == h
    assert parsed["topic"] == ("/cmd_vel" if namespace == "/" else "/r0/cmd_vel")
    assert g.parse_entity_token(node.token) is None
    assert g.parse_node_token(node.token) == {"domain": "3", "zid": ZID, "node": "tubempc_bridge",
                                              "namespace": namespace}  # fmt: skip
    assert g.parse_node_token(pub.token) is None and g.parse_node_token("tubempc/x") is None


@pytest.mark.parametrize(
    "ours, theirs",
    [
        (g.Qos(), QosProfile(depth=10)),
        (g.Qos(depth=42), QosProfile(depth=42)),
        (g.Qos(reliability=2, depth=5), QosProfile(depth=5, reliability="best_effort")),
        (g.Qos(durability=1, depth=1), QosProfile(depth=1, durability="transient_local")),
        (g.Qos(deadline=(1, 500), lifespan=(2, 0), lease=(0, 7)),
         QosProfile(depth=10, deadline=(1, 500), lifespan=(2, 0),
                    liveliness_lease_duration=(0, 7))),
    ],
)
def test_qos_strings_are_pyzeros(ours, theirs):
    """Read as rmw_zenoh reads a token (an empty field is its default), ours and pyzeros'
    say the same profile; ours differs only in writing the durability always (an empty
    one meant transient local before rmw_zenoh PR #521, volatile since)."""
    assert g.Qos.decode(ours.encode()) == g.Qos.decode(theirs.encode()) == ours
    mine, pz = ours.encode().split(":"), theirs.encode().split(":")
    assert mine[1] == str(ours.durability) and mine[:1] + mine[2:] == pz[:1] + pz[2:]
    # an old robot's empty durability is its transient local
    assert g.Qos.decode(theirs.encode(), durability_default=1).durability == (
        1 if pz[1] == "" else int(pz[1]))


def test_qos_keep_all_depth_and_bad_fields():
    keep_all = g.Qos(history=2, depth=7)
    assert keep_all.encode().split(":")[2] == "2,7"  # the depth as given, as rmw_zenoh
    assert g.Qos.decode(keep_all.encode()) == keep_all
    assert g.Qos(history=2, depth=42).encode().split(":")[2] == "2,"
    with pytest.raises(ValueError, match="6 parts"):
        g.Qos.decode("1:2:3")
    with pytest.raises(ValueError, match="depth"):
        g.Qos.decode(":2:,x:,:,:,,")


def test_attachments_are_pyzeros_and_refused_when_wrong():
    gid = bytes(range(16))
    a = g.Attachment(seq=7, stamp_ns=1_700_000_000_123_456_789, gid=gid)
    theirs = PzAttachment(sequence_number=7, source_timestamp=1_700_000_000_123_456_789,
                          source_gid=np.frombuffer(gid, np.uint8)).serialize()[4:]  # fmt: skip
    assert a.encode() == bytes(theirs) and len(a.encode()) == 33
    assert g.Attachment.decode(bytes(theirs)) == a
    with pytest.raises(MessageError, match="no attachment"):
        g.Attachment.decode(None)
    old = (struct.pack("<I", 15) + b"sequence_number" + b"\0" * 58)[:77]
    with pytest.raises(MessageError, match="0.2.0-0.2.3"):
        g.Attachment.decode(old)
    with pytest.raises(MessageError, match="bytes, not 33"):
        g.Attachment.decode(a.encode()[:-1])
    with pytest.raises(MessageError, match="GID of 20"):
        g.Attachment.decode(a.encode()[:16] + b"\x14" + gid)


def test_type_hashes_are_ros_s_own_and_rosbags_agrees_for_these():
    for ros_type, want in rm.TYPE_HASHES.items():
        assert rm.typestore().hash_rihs01(ros_type) == want
    assert rm.type_hash(rm.FLOAT64_ARRAY).startswith("RIHS01_")
    with pytest.raises(ValueError, match="unknown"):
        rm.type_hash("nobody_msgs/msg/Nothing")


@pytest.mark.parametrize("theta", [0.0, 0.3, -1.2, math.pi - 1e-9, -math.pi + 1e-6, 3.0])
def test_odometry_round_trips_the_pose_through_cdr(theta):
    pose = np.array([1.25, -3.5, theta])
    data = rm.encode(rm.odometry(pose, 1_234_567_890_123, v=0.4, omega=-0.1), rm.ODOMETRY)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian, the header rmw_zenoh sends
    back = rm.decode(data, rm.ODOMETRY)
    np.testing.assert_allclose(rm.pose_of_odometry(back), pose, atol=1e-12)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1234, 567_890_123)
    assert back.child_frame_id == "base_link" and back.twist.twist.linear.x == 0.4


def test_tracks_and_twist_are_inverse():
    rng = np.random.default_rng(3)
    for _ in range(100):
        V, b = rng.uniform(-2, 2, 2), rng.uniform(0.2, 1.5)
        v, w = rm.twist_of_tracks(V, b)
        for msg, typ in ((rm.twist(v, w), rm.TWIST), (rm.twist_stamped(v, w, 5), rm.TWIST_STAMPED)):
            back = rm.decode(rm.encode(msg, typ), typ)
            np.testing.assert_allclose(rm.tracks_of_twist(back, b), V, atol=1e-12)


def test_vectors_and_bad_payloads():
    x = np.array([0.5, -1.0, 2.0])
    back = rm.decode(rm.encode(rm.vector(x), rm.FLOAT64_ARRAY), rm.FLOAT64_ARRAY)
    np.testing.assert_array_equal(rm.values_of(back, 3), x)
    with pytest.raises(MessageError, match="not 4"):
        rm.values_of(back, 4)
    with pytest.raises(MessageError, match="not CDR"):
        rm.decode(b"\x00\x01\x00\x00\x05", rm.ODOMETRY)
    with pytest.raises(MessageError, match="not finite"):
        rm.vector([1.0, float("nan")])
    bad = rm.odometry([0, 0, 0], 0)
    bad.pose.pose.orientation.w = 0.0  # a zero quaternion: not a rotation
    with pytest.raises(MessageError, match="quaternion"):
        rm.pose_of_odometry(rm.decode(rm.encode(bad, rm.ODOMETRY), rm.ODOMETRY))
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID"):
        g.data_key(300, "odom", rm.ODOMETRY, rm.type_hash(rm.ODOMETRY))
    with pytest.raises(ValueError, match="not a ROS 2 name"):
        g.Node("bridge", ZID).entity("MP", "odom/*", rm.ODOMETRY, rm.type_hash(rm.ODOMETRY))


def test_our_cdr_and_pyzeros_cdr_read_each_other():
    """``rosbags`` (ours) against ``cydr`` (pyzeros' own CDR), both ways, values equal."""
    from ros2_pyterfaces.cydr.geometry_msgs.msg import Twist, TwistStamped
    from ros2_pyterfaces.cydr.nav_msgs.msg import Odometry

    pose = np.array([3.0, -2.0, 2.5])
    theirs = Odometry.deserialize(rm.encode(rm.odometry(pose, 7_000_000_123), rm.ODOMETRY))
    assert (theirs.pose.pose.position.x, theirs.pose.pose.position.y) == (3.0, -2.0)
    assert theirs.child_frame_id in ("base_link", b"base_link")
    assert int(theirs.header.stamp.nanosec) == 123
    o = Odometry()
    o.pose.pose.position.x = 1.5
    o.pose.pose.orientation.z, o.pose.pose.orientation.w = math.sin(0.35), math.cos(0.35)
    o.child_frame_id = b"base_link"
    np.testing.assert_allclose(rm.pose_of_odometry(rm.decode(bytes(o.serialize()), rm.ODOMETRY)),
                               [1.5, 0.0, 0.7], atol=1e-15)  # fmt: skip
    t = Twist.deserialize(rm.encode(rm.twist(0.5, -0.25), rm.TWIST))
    assert (float(t.linear.x), float(t.angular.z)) == (0.5, -0.25)
    ts = TwistStamped.deserialize(rm.encode(rm.twist_stamped(0.5, -0.25, 3), rm.TWIST_STAMPED))
    assert (float(ts.twist.linear.x), float(ts.twist.angular.z)) == (0.5, -0.25)
    back = rm.decode(bytes(Twist(linear=t.linear, angular=t.angular).serialize()), rm.TWIST)
    assert (back.linear.x, back.angular.z) == (0.5, -0.25)


def test_mapping_files_are_checked_field_by_field(tmp_path):
    from tubempc.errors import ScenarioError
    from tubempc.ros2.plant import read_mapping

    m = read_mapping({"ros2": {"domain": 7, "node": "bridge"},
                      "robots": {"r0": {"odom": "/r0/odom", "cmd_type": rm.TWIST_STAMPED,
                                        "slip": "/r0/slip", "slip_default": [0.1, 0.2]}}})
    assert m.domain == 7 and m.topics("r0").cmd_type == rm.TWIST_STAMPED
    assert m.topics("r0").slip_default == (0.1, 0.2)
    assert m.topics("r3", fleet=4).odom == "/r3/odom"
    assert read_mapping(None).topics("r0").odom == "/odom"
    for doc, field in [
        ({"ros2": {"domain": 300}}, "ros2.domain"),
        ({"ros2": {"domian": 1}}, "domian"),
        ({"robots": {"r0": {"cmd_type": "geometry_msgs/msg/Pose"}}}, "robots.r0.cmd_type"),
        ({"robots": {"r0": {"slip_default": [1.5, 0]}}}, "robots.r0.slip_default"),
        ({"robots": {"r0": {"odom": "/o*"}}}, "robots.r0.odom"),
        ({"robots": {"r0": {"odom": 3}}}, "robots.r0.odom"),
        ({"extra": {}}, "extra"),
    ]:
        with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
            read_mapping(doc)
    with pytest.raises(ScenarioError, match="no such mapping file"):
        read_mapping(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[ros2\n")
    with pytest.raises(ScenarioError, match="bad.toml"):
        read_mapping(tmp_path / "bad.toml")


def test_the_bridge_s_robot_counts_bad_samples_and_goes_on():
    """A missing attachment, the old labelled one, a malformed CDR payload, a sample of
    another type, a NaN pose, a zero quaternion, slips out of [0, 1): each is counted with
    its reason and changes nothing; a good one after them is taken."""
    from tubempc.ros2.plant import RobotTopics, Ros2Robot

    sent = []
    robot = Ros2Robot(RobotTopics(slip="/slip"), 0.5, lockstep=False)
    robot.connect(lambda p, a: sent.append((p, a)), bytes(16))
    assert robot.subscriptions == [("/odom", rm.ODOMETRY), ("/slip", rm.FLOAT64_ARRAY)]
    assert (robot.command_topic, robot.command_type) == ("/cmd_vel", rm.TWIST)
    gid = bytes(range(16))
    att = [g.Attachment(i, 1, gid).encode() for i in range(1, 20)]
    good = rm.encode(rm.odometry([1.0, 2.0, 0.5], 1), rm.ODOMETRY)
    nan = rm.odometry([0.0, 0.0, 0.0], 1)
    nan.pose.pose.position.x = float("nan")
    zero_q = rm.odometry([0.0, 0.0, 0.0], 1)
    zero_q.pose.pose.orientation.w = 0.0
    bad = [
        (good, None),
        (good, (struct.pack("<I", 15) + b"sequence_number" + b"\0" * 58)[:77]),
        (good[:20], att[0]),
        (rm.encode(rm.twist(1.0, 0.0), rm.TWIST), att[1]),
        (rm.encode(nan, rm.ODOMETRY), att[2]),
        (rm.encode(zero_q, rm.ODOMETRY), att[3]),
    ]
    for payload, a in bad:
        robot.on_sample(0, payload, a)  # never raises
    robot.on_sample(1, rm.encode(rm.vector([0.5, 1.5]), rm.FLOAT64_ARRAY), att[4])
    robot.on_sample(1, rm.encode(rm.vector([0.5]), rm.FLOAT64_ARRAY), att[5])
    assert robot.stats.invalid == 8 and robot.stats.samples == {"/odom": 0, "/slip": 0}
    assert "/slip" in robot.stats.last_error
    with pytest.raises(MessageError, match="no sample from /odom"):
        robot.measure()
    # the robot publishing /odom as another type (the bridge subscribes to every type of
    # the topic, g.topic_keys): counted and named, never used
    wrong = g.data_key(0, "/odom", "geometry_msgs/msg/PoseStamped",
                       rm.type_hash("geometry_msgs/msg/PoseStamped"))  # fmt: skip
    robot.on_sample(0, good, att[6], key=wrong)
    assert robot.stats.invalid == 9 and "published as geometry_msgs/msg/PoseStamped" in (
        robot.stats.last_error)
    odd_hash = g.data_key(0, "/odom", rm.ODOMETRY, "RIHS01_" + "0" * 64)
    robot.on_sample(0, good, att[7], key=odd_hash)
    assert robot.stats.invalid == 10 and "another type hash" in robot.stats.last_error
    right = g.data_key(0, "/odom", rm.ODOMETRY, rm.type_hash(rm.ODOMETRY))
    import fnmatch

    assert fnmatch.fnmatch(right, g.topic_keys(0, "/odom").replace("*", "[!/]*"))
    robot.on_sample(0, good, att[10], key=right)  # (sequences 7..10 lost on the way: gaps)
    robot.on_sample(1, rm.encode(rm.vector([0.1, 0.2]), rm.FLOAT64_ARRAY), att[11])
    pose, slip = robot.measure()
    np.testing.assert_allclose(pose, [1.0, 2.0, 0.5], atol=1e-12)
    np.testing.assert_array_equal(slip, [0.1, 0.2])
    assert robot.stats.seq_gaps == 4 and robot.stats.invalid == 10
    robot.apply(np.array([0.6, 0.4]))
    (payload, a), = sent
    assert g.Attachment.decode(a).seq == 1 and g.Attachment.decode(a).gid == bytes(16)
    np.testing.assert_allclose(rm.tracks_of_twist(rm.decode(payload, rm.TWIST), 0.5), [0.6, 0.4])


@pytest.mark.parametrize("skew_s", [-30.0, 0.0, 30.0])
def test_lockstep_answers_need_no_common_clock(skew_s):
    """A simulator whose clock is 30 s behind or ahead of the bridge's: its answer to each
    command (sent after the command on its own clock) is taken at once, and a measurement it
    sent before the command, arriving after it, is not an answer (the step waits, then
    counts it late). Read on the bridge's clock by the least receive - source seen."""
    import time

    from tubempc.ros2.plant import RobotTopics, Ros2Robot

    robot = Ros2Robot(RobotTopics(), 0.5, lockstep=True, answer_timeout_s=0.3)
    robot.connect(lambda p, a: None, bytes(16))
    gid, seq = bytes(range(16)), iter(range(1, 100))

    def odom(x: float, sent_ns: int) -> None:
        stamp = sent_ns + int(skew_s * 1e9)  # its own clock
        robot.on_sample(0, rm.encode(rm.odometry([x, 0.0, 0.0], stamp), rm.ODOMETRY),
                        g.Attachment(next(seq), stamp, gid).encode())  # fmt: skip

    odom(0.0, time.time_ns())
    assert robot.measure()[0][0] == 0.0
    for k in range(1, 4):
        robot.apply(np.array([0.1, 0.1]))
        time.sleep(0.002)
        odom(float(k), time.time_ns())  # its answer
        t0 = time.monotonic()
        assert robot.measure()[0][0] == k and time.monotonic() - t0 < 0.25
    assert robot.stats.late == 0
    offset = robot.clock_offset_ns(gid)
    assert offset is not None and abs(offset + skew_s * 1e9) < 0.2e9
    before = time.time_ns()
    time.sleep(0.01)
    robot.apply(np.array([0.1, 0.1]))
    odom(9.0, before)  # sent before the command, arriving after it: not its answer
    robot.measure()
    assert robot.stats.late == 1


@pytest.mark.ros2
def test_rclpy_reads_our_cdr_and_we_read_its_and_the_type_hashes_are_ros_s():
    """ROS 2's own ``rclpy.serialization`` (the Jazzy wheels of the package index, the ros2
    tier): each message type the bridge speaks decoded by rclpy from our CDR and by us from
    rclpy's, values equal both ways; the type hashes those packages ship equal ours."""
    from _ros2 import plain, rclpy

    msgs = {
        rm.ODOMETRY: rm.odometry([1.25, -3.5, 0.3], 1_234_567_890_123, v=0.4, omega=-0.1),
        rm.TWIST: rm.twist(0.5, -0.25),
        rm.TWIST_STAMPED: rm.twist_stamped(0.5, -0.25, 7_000_000_123),
        rm.FLOAT64_ARRAY: rm.vector([0.5, -1.0, 2.0, 1e-300]),
    }
    answer = rclpy({
        "decode": [{"type": t, "cdr": rm.encode(x, t).hex()} for t, x in msgs.items()],
        "encode": [{"type": t, "fields": plain(x)} for t, x in msgs.items()],
        "hashes": list(rm.TYPE_HASHES),
    })  # fmt: skip
    for (t, x), theirs in zip(msgs.items(), answer["decoded"], strict=True):
        assert theirs == plain(x), t
    for (t, x), data in zip(msgs.items(), answer["encoded"], strict=True):
        data = bytes.fromhex(data)
        assert data[:4] == b"\x00\x01\x00\x00", t
        assert plain(rm.decode(data, t)) == plain(x), t
    assert answer["hashes"] == rm.TYPE_HASHES
    # and the values the bridge reads from rclpy's bytes: the pose, the tracks
    odom = rm.decode(bytes.fromhex(answer["encoded"][0]), rm.ODOMETRY)
    np.testing.assert_allclose(rm.pose_of_odometry(odom), [1.25, -3.5, 0.3], atol=1e-15)


@pytest.mark.parametrize("topic", ["/odom", "/r0/cmd_vel", "/a/b/c"])
def test_data_keys_and_dds_types_parse_back(topic):
    h = rm.type_hash(rm.ODOMETRY)
    assert g.parse_data_key(g.data_key(7, topic, rm.ODOMETRY, h)) == {
        "domain": 7, "topic": topic, "ros_type": rm.ODOMETRY, "type_hash": h}
    assert g.ros_type_of(g.dds_type(rm.TWIST)) == rm.TWIST
    for key in ("tubempc/r0/state", "0/odom/nav_msgs::msg::Odometry/RIHS01_x", "0/odom", "x/a/b/c"):
        assert g.parse_data_key(key) is None, key
    with pytest.raises(ValueError, match="DDS type"):
        g.ros_type_of("nav_msgs/msg/Odometry")
