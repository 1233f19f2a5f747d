"""ROS 2 bags of a recording: what ``tubempc export --format ros2`` writes.

A rosbag2 directory (``metadata.yaml`` of version 9 and one MCAP file: profile ``ros2``, schema
encoding ``ros2msg``, message encoding ``cdr``), written by ``rosbags``. What goes in it is the
run's kind's (:meth:`~tubempc.loop.spec.RunSpec.ros2_records`): for the robot, its odometry, its
twist, ``/tf``, the reference as a ``nav_msgs/msg/Path`` and the tube as a
``visualization_msgs/msg/MarkerArray``; for any system, its state, parameters and input as
``std_msgs/msg/Float64MultiArray``. The helpers here build the messages the kinds need.
"""

from __future__ import annotations

import math
import shutil
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RecordingError
from . import messages as rm

__all__ = ["Ros2Record", "write_bag", "path_msg", "tf_msg", "line_marker", "marker_array"]


@dataclass(frozen=True)
class Ros2Record:
    """One message of a bag: ``msg`` (of the type store) of ``ros_type`` on ``topic`` at
    ``log_ns``."""

    topic: str
    ros_type: str
    log_ns: int
    msg: object


def _t():
    return rm.typestore().types


def _pose(x: float, y: float, theta: float):
    T = _t()
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(theta / 2),
                                                       w=math.cos(theta / 2)),  # fmt: skip
    )


def path_msg(poses, stamp_ns: int, frame: str = "world"):
    """``nav_msgs/msg/Path`` of planar poses ``(k, 3)``."""
    T = _t()
    header = rm.header(stamp_ns, frame)
    return T["nav_msgs/msg/Path"](header=header, poses=[
        T["geometry_msgs/msg/PoseStamped"](header=header, pose=_pose(*p)) for p in poses
    ])  # fmt: skip


def tf_msg(stamp_ns: int, parent: str, child: str, pose):
    """``tf2_msgs/msg/TFMessage`` of one planar transform ``parent`` → ``child``."""
    T = _t()
    x, y, th = (float(v) for v in pose)
    tr = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
        rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2),
                                                    w=math.cos(th / 2)),  # fmt: skip
    )
    ts = T["geometry_msgs/msg/TransformStamped"](header=rm.header(stamp_ns, parent),
                                                 child_frame_id=child, transform=tr)  # fmt: skip
    return T["tf2_msgs/msg/TFMessage"](transforms=[ts])


def line_marker(ns: str, marker_id: int, points, stamp_ns: int, rgba, width: float = 0.02,
                frame: str = "world"):  # fmt: skip
    """A closed ``LINE_STRIP`` marker through the planar ``points`` ``(k, 2)``."""
    T = _t()
    P = T["geometry_msgs/msg/Point"]
    pts = [P(x=float(x), y=float(y), z=0.02) for x, y in points]
    pts.append(pts[0])
    Marker = T["visualization_msgs/msg/Marker"]
    return Marker(
        header=rm.header(stamp_ns, frame), ns=ns, id=int(marker_id), type=Marker.LINE_STRIP,
        action=Marker.ADD, pose=_pose(0.0, 0.0, 0.0),
        scale=T["geometry_msgs/msg/Vector3"](x=float(width), y=0.0, z=0.0),
        color=T["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
        points=pts, colors=[], texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=rm.header(0, ""), format="",
                                                      data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False,
    )  # fmt: skip


def marker_array(markers):
    return _t()["visualization_msgs/msg/MarkerArray"](markers=list(markers))


def write_bag(records: Iterable[Ros2Record], out: str | Path) -> dict[str, int]:
    """Write ``records`` (in log-time order) as a rosbag2 directory ``out`` (MCAP); returns
    the messages per topic. The directory is written beside ``out`` and renamed when
    finished, so ``out`` is never partial; an existing ``out`` is refused."""
    from rosbags.rosbag2 import StoragePlugin, Writer  # (heavy: only when a bag is written)

    out = Path(out)
    if out.exists():
        raise RecordingError(f"{out} exists: a bag is a new directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    ts = rm.typestore()
    counts: Counter = Counter()
    ordered = sorted(records, key=lambda r: r.log_ns)
    try:
        writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            conns: dict[str, object] = {}
            for rec in ordered:
                if rec.topic not in conns:
                    conns[rec.topic] = writer.add_connection(rec.topic, rec.ros_type,
                                                             typestore=ts)  # fmt: skip
                writer.write(conns[rec.topic], int(rec.log_ns), rm.encode(rec.msg, rec.ros_type))
                counts[rec.topic] += 1
        finally:
            writer.close()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for f in tmp.iterdir():  # the storage file is named after the directory: rename it too
        if f.name.startswith(tmp.name):
            f.rename(tmp / (out.name + f.name[len(tmp.name):]))
    meta = tmp / "metadata.yaml"
    meta.write_text(meta.read_text().replace(tmp.name, out.name))
    tmp.rename(out)
    return dict(counts)
