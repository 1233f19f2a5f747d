"""`export --format ros2`: a rosbag2 directory read back by readers no one here wrote —
``rosbags`` (the directory, and its MCAP file on its own through ``AnyReader``) and
``mcap-ros2-support`` (the MCAP file, its ``ros2msg`` schemas and CDR) — with the recorded
values: the plant's poses as odometry and ``/tf``, the commands as twists, the reference
path, the tube per step; a system's state and input with the system's names."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

from services.launcher import service_argv
from tubempc.analysis.export import export_ros2
from tubempc.errors import RecordingError
from tubempc.kinds.robot import RobotSpec
from tubempc.ros2 import messages as rm
from tubempc.scenario import load_scenario
from tubempc.wire import messages as m
from tubempc.wire.recording import RecordingWriter

T0 = 1_700_000_000_000_000_000
RUN = "c" * 16


@pytest.fixture
def robot_recording(tmp_path, rng):
    path = tmp_path / "run.mcap"
    scenario = load_scenario("smoke")
    with RecordingWriter(path) as w:
        info = m.RunInfo(seq=0, stamp_ns=T0, scenario=scenario.to_dict(), robots=("r0",),
                         clock="lockstep", run=RUN)  # fmt: skip
        w.write("tubempc/run/info", m.encode(info), T0)
        for k in range(10):
            st = m.State(robot="r0", seq=k, stamp_ns=T0 + k * 10**6, k=k, t=0.35 * k,
                         pose=rng.normal(size=3), slip_measured=rng.uniform(0, 0.3, 2),
                         V_applied=rng.uniform(-2, 2, 2), status="ok", run=RUN)  # fmt: skip
            w.write("tubempc/r0/state", m.encode(st), st.stamp_ns + 500, sequence=k)
            cmd = m.Command(robot="r0", seq=k, stamp_ns=st.stamp_ns + 700, k=k,
                            V=rng.uniform(-2, 2, 2), u=rng.normal(size=2), e=rng.normal(size=3),
                            status="ok", step_time_ms=0.5, design_hash="ab" * 32, run=RUN)
            w.write("tubempc/r0/cmd", m.encode(cmd), st.stamp_ns + 800, sequence=k)
            d = m.Diagnostics(robot="r0", seq=k, stamp_ns=st.stamp_ns + 700, k=k,
                              qp_status="solved", qp_iterations=6, qp_time_ms=0.1,
                              tube_time_ms=0.05, fallback="none",
                              tube_support=rng.uniform(0, 0.1, 6),
                              tightened_x_b=rng.uniform(0.3, 0.5, 6),
                              tightened_u_b=rng.uniform(size=4), nominal_state=rng.normal(size=3),
                              nominal_plan=np.zeros(0))  # fmt: skip
            w.write("tubempc/r0/diag", m.encode(d), st.stamp_ns + 900, sequence=k)
        # a state of another run on the same key: not the plant's, not in the bag
        other = m.State(robot="r0", seq=0, stamp_ns=T0, k=3, t=1.0, pose=np.full(3, 9.0),
                        slip_measured=np.zeros(2), V_applied=np.zeros(2), status="ok",
                        run="f" * 16)  # fmt: skip
        w.write("tubempc/r0/state", m.encode(other), T0 + 5 * 10**6, sequence=99)
    return path, scenario


def _recorded(path):
    from tubempc.analysis.load import load

    return load(path)


def test_the_robot_s_bag_reads_back_in_rosbags_and_mcap_ros2(robot_recording, tmp_path):
    path, scenario = robot_recording
    out = tmp_path / "bag"
    result = export_ros2(path, out)
    assert result.channels == {"/odom": 10, "/tf": 10, "/cmd_vel": 10, "/r0/tube": 10,
                               "/reference": 1}  # fmt: skip
    assert (out / "metadata.yaml").exists() and [p.name for p in out.glob("*.mcap")] == ["bag.mcap"]
    run = _recorded(path)
    states = [s for s in run.robots["r0"].states if s.run == RUN]
    cmds = run.robots["r0"].commands
    b = scenario.robot.b
    # rosbags, the directory
    got: dict[str, list] = {}
    with Reader(out) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, _t, raw in reader.messages():
            got.setdefault(conn.topic, []).append(rm.decode(raw, conn.msgtype))
    assert types["/odom"] == rm.ODOMETRY and types["/cmd_vel"] == rm.TWIST
    poses = np.array([rm.pose_of_odometry(o) for o in got["/odom"]])
    np.testing.assert_allclose(poses[:, :2], [s.pose[:2] for s in states], atol=0, rtol=0)
    np.testing.assert_allclose(np.unwrap(poses[:, 2]), np.unwrap([s.pose[2] for s in states]),
                               atol=1e-12)  # fmt: skip
    V = np.array([rm.tracks_of_twist(t, b) for t in got["/cmd_vel"]])
    np.testing.assert_allclose(V, [c.V for c in cmds], atol=1e-12)
    tf = got["/tf"][0].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("world", "r0")
    assert len(got["/reference"][0].poses) == len(RobotSpec(scenario).ref.pose)
    tubes = got["/r0/tube"]
    assert all([mk.ns for mk in t.markers] == ["tightened", "tube"] for t in tubes)
    assert all(len(mk.points) == 5 for t in tubes for mk in t.markers)  # a closed box
    # rosbags' AnyReader on the MCAP file alone
    mcap_file = next(out.glob("*.mcap"))
    with AnyReader([mcap_file]) as reader:
        n = sum(1 for _ in reader.messages())
    assert n == result.messages
    # mcap-ros2-support: the schemas (ros2msg) and the CDR, decoded by their own code
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        decoded = [(ch.topic, msg) for _s, ch, _m, msg in reader.iter_decoded_messages()]
    assert header.profile == "ros2"
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    odom = [msg for t, msg in decoded if t == "/odom"]
    assert [o.pose.pose.position.x for o in odom] == [float(s.pose[0]) for s in states]
    twists = [msg for t, msg in decoded if t == "/cmd_vel"]
    assert [tw.linear.x for tw in twists] == [0.5 * (c.V[0] + c.V[1]) for c in cmds]


def test_a_system_s_bag_has_its_names(tmp_path, rng):
    from tubempc.systems import load_system

    system = load_system("vehicle")
    from tubempc.kinds.system import SystemSpec

    spec = SystemSpec(system, steps=5)
    path = tmp_path / "run.mcap"
    with RecordingWriter(path) as w:
        info = m.RunInfo(seq=0, stamp_ns=T0, scenario=spec.describe(), robots=("a0",),
                         clock="lockstep", run=RUN)  # fmt: skip
        w.write("tubempc/run/info", m.encode(info), T0)
        for k in range(5):
            st = m.SystemState(robot="a0", seq=k, stamp_ns=T0 + k, k=k, t=0.02 * k,
                               x=rng.normal(size=4), theta=rng.uniform(12, 28, system.p),
                               status="ok", run=RUN)  # fmt: skip
            w.write("tubempc/a0/state", m.encode(st), T0 + k * 10, sequence=k)
            cmd = m.SystemCommand(robot="a0", seq=k, stamp_ns=T0 + k, k=k, u=rng.normal(size=2),
                                  status="ok", step_time_ms=0.2, design_hash="ab" * 32, run=RUN)
            w.write("tubempc/a0/cmd", m.encode(cmd), T0 + k * 10 + 5, sequence=k)
    out = tmp_path / "bag"
    result = export_ros2(path, out)
    assert result.channels == {"/a0/state": 5, "/a0/theta": 5, "/a0/input": 5}
    with Reader(out) as reader:
        msgs = [(c.topic, rm.decode(raw, c.msgtype)) for c, _t, raw in reader.messages()]
    states = [x for t, x in msgs if t == "/a0/state"]
    assert states[0].layout.dim[0].label == "e_y,de_y,e_psi,de_psi"
    assert [x for t, x in msgs if t == "/a0/input"][0].layout.dim[0].label == "delta,M_z"


def test_the_command_writes_a_new_bag_and_refuses_an_existing_one(robot_recording, tmp_path):
    path, _ = robot_recording
    out = tmp_path / "bag"
    proc = subprocess.run(service_argv("export", str(path), "--format", "ros2", "--out",
                                       str(out)), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "/odom" in proc.stdout and (out / "metadata.yaml").exists()
    with pytest.raises(RecordingError, match="exists"):
        export_ros2(path, out)
    assert not Path(str(out) + ".partial").exists()


def test_foxglove_s_own_decoders_read_the_bag(robot_recording, tmp_path):
    """@mcap/core with @foxglove/rosmsg and @foxglove/rosmsg2-serialization (what the
    Foxglove app decodes a ROS 2 MCAP with), under node: the profile, the schemas, and the
    values of the odometry and the twists."""
    import json
    import shutil

    from _require import unavailable

    js = Path(__file__).resolve().parents[1] / "js"
    node = shutil.which("node")
    if node is None:
        unavailable("node is not installed (Debian: nodejs, npm; then scripts/setup)")
    assert (js / "node_modules" / "@foxglove" / "rosmsg2-serialization").is_dir(), (
        "run scripts/setup (npm ci)"
    )
    path, scenario = robot_recording
    out = tmp_path / "bag"
    export_ros2(path, out)
    proc = subprocess.run([node, str(js / "read_ros2_bag.mjs"), str(next(out.glob("*.mcap")))],
                          capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    got = json.loads(proc.stdout)
    assert got["profile"] == "ros2"
    assert got["channels"]["/odom"] == {"schema": rm.ODOMETRY, "schemaEncoding": "ros2msg",
                                        "messageEncoding": "cdr"}  # fmt: skip
    run = _recorded(path)
    states = [s for s in run.robots["r0"].states if s.run == RUN]
    xs = [o["pose"]["pose"]["position"]["x"] for o in got["messages"]["/odom"]]
    assert xs == [float(s.pose[0]) for s in states]
    b = scenario.robot.b
    V = [rm.tracks_of_twist(_Twist(t), b) for t in got["messages"]["/cmd_vel"]]
    np.testing.assert_allclose(V, [c.V for c in run.robots["r0"].commands], atol=1e-12)
    markers = got["messages"]["/r0/tube"][0]["markers"]
    assert [mk["ns"] for mk in markers] == ["tightened", "tube"] and len(markers[0]["points"]) == 5


class _Twist:
    """A decoded JSON twist, read as the bridge reads a twist."""

    def __init__(self, d):
        ns = type("V", (), {})
        self.linear, self.angular = ns(), ns()
        self.linear.x, self.angular.z = d["linear"]["x"], d["angular"]["z"]


@pytest.mark.ros2
def test_rclpy_decodes_every_message_of_the_bag(robot_recording, tmp_path):
    """ROS 2's own ``rclpy.serialization`` (the ros2 tier) decodes every message the robot's
    bag holds, values equal to what the export wrote, and each topic's type hash in the
    bag's metadata is the one ROS's own package ships; ``tf2_msgs`` is not among the
    package index's Jazzy wheels, so ``/tf`` is left to the readers above."""
    import yaml
    from _ros2 import plain, rclpy

    path, _ = robot_recording
    out = tmp_path / "bag"
    export_ros2(path, out)
    with Reader(out) as reader:
        raw = [(c.topic, c.msgtype, bytes(data)) for c, _t, data in reader.messages()]
    checked = [(topic, t, data) for topic, t, data in raw if not t.startswith("tf2_msgs/")]
    types = sorted({t for _topic, t, _d in checked})
    assert types == [rm.TWIST, "nav_msgs/msg/Odometry", "nav_msgs/msg/Path",
                     "visualization_msgs/msg/MarkerArray"]  # fmt: skip
    answer = rclpy({"decode": [{"type": t, "cdr": d.hex()} for _topic, t, d in checked],
                    "hashes": types})  # fmt: skip
    assert len(answer["decoded"]) == len(checked) == 31
    for (topic, t, data), theirs in zip(checked, answer["decoded"], strict=True):
        assert theirs == plain(rm.decode(data, t)), topic
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    declared = {tm["topic_metadata"]["type"]: tm["topic_metadata"].get("type_description_hash")
                for tm in meta["topics_with_message_count"]}  # fmt: skip
    assert {t: declared[t] for t in types} == answer["hashes"]
