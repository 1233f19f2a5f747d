"""`tubempc ros2-capture`: a ROS 2 participant no one here wrote (``pyzeros``) publishing
odometry and subscribing twists, and a stranger's samples on the same key, recorded by the
capture process over a router on 127.0.0.1; `--check` reads the file back through the
bridge's decoders: the graph as its tokens said, each topic's samples decoded or refused by
reason."""

from __future__ import annotations

import asyncio
import json
import subprocess

import pytest
import zenoh
from _waiting import wait_until
from _zclient import client_config
from pyzeros.node import Node as PzNode
from pyzeros.pub import Pub as PzPub
from pyzeros.qos import QosProfile
from pyzeros.sub import RawSub
from ros2_pyterfaces.cydr.geometry_msgs.msg import Twist
from ros2_pyterfaces.cydr.nav_msgs.msg import Odometry

from services.common import ServiceProcess
from services.launcher import service_argv
from tubempc.errors import RecordingError
from tubempc.ros2 import graph as g
from tubempc.ros2 import messages as rm
from tubempc.ros2.capture import CaptureWriter, check_capture, read_capture

pytestmark = pytest.mark.network


def test_a_robot_s_wire_is_captured_and_read_back(tmp_path, router):
    endpoint = router
    out = tmp_path / "robot.capture.mcap"
    capture = None
    loop = asyncio.new_event_loop()  # (pyzeros' entities live on an asyncio loop of their own)
    asyncio.set_event_loop(loop)
    try:
        session = zenoh.open(client_config(endpoint))
        node = PzNode("robot_driver", session=session, domain_id=0)
        capture = ServiceProcess("capture", service_argv(
            "ros2-capture", "--ros-connect", endpoint, "--out", str(out), "--seconds", "60",
            "--max-samples", "7"), tmp_path)  # fmt: skip
        odom = PzPub(Odometry, "/odom", QosProfile(depth=10), session=node)
        _cmd = RawSub(Twist, "/cmd_vel", lambda s: None, QosProfile(depth=10), session=node)
        wait_until(lambda: odom.zenoh_pub.matching_status.matching, "capture subscribed")
        for k in range(5):
            o = Odometry()
            o.pose.pose.position.x, o.pose.pose.orientation.w = float(k), 1.0
            odom.publish(o)
        # a stranger on the same key: one sample without an attachment, one that is not CDR
        key = g.data_key(0, "/odom", rm.ODOMETRY, rm.type_hash(rm.ODOMETRY))
        raw = session.declare_publisher(key)
        wait_until(lambda: raw.matching_status.matching, "capture subscribed (raw)")
        raw.put(b"\x00\x01\x00\x00" + bytes(12))
        raw.put(b"\x00\x01", attachment=g.Attachment(1, 0, b"\x07" * 16).encode())
        wait_until(lambda: not capture.alive(), "capture ended at 7 samples")
        assert capture.poll() == 0, capture.tail()
        session.close()
    finally:
        if capture is not None:
            capture.stop()
        asyncio.set_event_loop(None)
        loop.close()
    records = list(read_capture(out))
    assert sum(r.kind == "sample" for r in records) == 7
    # the capture's summary, from the command a user runs
    proc = subprocess.run(service_argv("ros2-capture", "--check", str(out), "--json"),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["nodes"] == ["robot_driver"]
    ents = {(e["kind"], e["topic"], e["type"]) for e in summary["entities"]
            if e["node"] == "robot_driver"}  # fmt: skip
    assert ents == {("MP", "/odom", rm.ODOMETRY), ("MS", "/cmd_vel", rm.TWIST)}
    odom_t = summary["topics"]["/odom"]
    assert (odom_t["type"], odom_t["samples"], odom_t["decoded"]) == (rm.ODOMETRY, 7, 5)
    assert odom_t["refused"] == {"attachment: no attachment": 1, "payload: not CDR of "
                                 "nav_msgs/msg/Odometry": 1}, odom_t  # fmt: skip
    # the human summary says the same
    text = subprocess.run(service_argv("ros2-capture", "--check", str(out)),
                          capture_output=True, text=True, timeout=120).stdout  # fmt: skip
    assert "/odom [nav_msgs/msg/Odometry]: 7 sample(s), 5 decoded" in text


def test_a_capture_is_never_written_over_and_a_foreign_file_is_named(tmp_path):
    path = tmp_path / "c.mcap"
    w = CaptureWriter(path)
    w.token("@ros2_lv/0/x/0/0/NN/%/%/n", True, 1)
    w.close()
    with pytest.raises(RecordingError, match="never written over"):
        CaptureWriter(path)
    assert [r.kind for r in read_capture(path)] == ["token"]
    assert check_capture(path)["nodes"] == ["n"]
    from tubempc.wire.recording import RecordingWriter

    with RecordingWriter(tmp_path / "run.mcap"):
        pass
    with pytest.raises(RecordingError, match="not a ROS 2 capture"):
        list(read_capture(tmp_path / "run.mcap"))
    with pytest.raises(RecordingError, match="no such capture"):
        list(read_capture(tmp_path / "none.mcap"))
