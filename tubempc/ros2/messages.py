"""ROS 2 messages of the loop, serialised by ``rosbags`` (its Jazzy type store: CDR, RIHS01):
odometry in, track set-points out as a twist, any system's vector as ``Float64MultiArray``.

A robot's ``nav_msgs/msg/Odometry`` gives the pose ``(x, y, θ)`` (θ the yaw of its
quaternion); the two track set-points ``(V_R, V_L)`` of a command go out as the body's twist
``v = (V_R + V_L) / 2``, ``ω = (V_R − V_L) / b`` (``b`` the track width), and come back as
``V_R = v + ω b / 2``, ``V_L = v − ω b / 2`` (:func:`twist_of_tracks`,
:func:`tracks_of_twist`). Refusals raise :class:`~tubempc.errors.MessageError` naming the
field: a payload that is not CDR of its type, a non-finite value.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..errors import MessageError

__all__ = [
    "ODOMETRY",
    "TWIST",
    "TWIST_STAMPED",
    "FLOAT64_ARRAY",
    "TYPE_HASHES",
    "decode",
    "encode",
    "odometry",
    "pose_of_odometry",
    "tracks_of_twist",
    "twist",
    "twist_of_tracks",
    "type_hash",
    "typestore",
    "vector",
    "values_of",
]

ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"

TYPE_HASHES = {
    TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    TWIST_STAMPED: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    ODOMETRY: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    FLOAT64_ARRAY: "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
}
"""ROS 2's own type hashes of the types the bridge uses: the ``type_hashes`` of their
type-description JSON (``share/<pkg>/msg/<Type>.json``) in the Jazzy message wheels of the
package index (``ros-std-msgs`` 5.3.6, ``ros-geometry-msgs`` and ``ros-nav-msgs`` 5.5.1).
``rosbags`` gives the same four; it differs from ROS for a few other types (``std_msgs/Char``,
``rmw_dds_common``'s Gid), and ``pyzeros`` 0.1.0 differs for ``Float64MultiArray``."""


@lru_cache(maxsize=1)
def typestore():
    """``rosbags``' Jazzy type store (built once)."""
    # (heavy: rosbags' type store, only for ROS 2 messages)
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(ros_type: str) -> str:
    """The RIHS01 hash of ``ros_type``: ROS's own where :data:`TYPE_HASHES` has it, else
    ``rosbags``'."""
    if ros_type in TYPE_HASHES:
        return TYPE_HASHES[ros_type]
    try:
        return typestore().hash_rihs01(ros_type)
    except KeyError:
        raise ValueError(f"unknown ROS 2 message type {ros_type!r}") from None


def encode(msg, ros_type: str) -> bytes:
    """CDR (little-endian, with its 4-byte header) of a message of the type store."""
    return bytes(typestore().serialize_cdr(msg, ros_type))


def decode(data: bytes, ros_type: str):
    """The message of a CDR payload; raises :class:`MessageError` (field ``payload``)."""
    try:
        return typestore().deserialize_cdr(bytes(data), ros_type)
    except Exception as e:  # noqa: BLE001 - rosbags raises several kinds for bad bytes
        raise MessageError(f"not CDR of {ros_type}: {type(e).__name__}: {e}"[:300],
                           "payload") from None  # fmt: skip


def _t():
    return typestore().types


def stamp(stamp_ns: int):
    T = _t()["builtin_interfaces/msg/Time"]
    return T(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def header(stamp_ns: int, frame: str):
    H = _t()["std_msgs/msg/Header"]
    return H(stamp=stamp(stamp_ns), frame_id=frame)


def _finite(values, what: str) -> np.ndarray:
    a = np.asarray(values, float)
    if not np.all(np.isfinite(a)):
        raise MessageError("not finite", what)
    return a


def odometry(pose, stamp_ns: int, *, frame: str = "odom", child: str = "base_link",
             v: float = 0.0, omega: float = 0.0):  # fmt: skip
    """``nav_msgs/msg/Odometry`` of a planar pose ``(x, y, θ)`` and body twist."""
    T = _t()
    x, y, th = (float(p) for p in _finite(pose, "pose"))
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))
    P = T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0)
    pose_msg = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=P, orientation=q),
        covariance=np.zeros(36),
    )
    tw = T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(v, omega),
                                                     covariance=np.zeros(36))  # fmt: skip
    return T[ODOMETRY](header=header(stamp_ns, frame), child_frame_id=child, pose=pose_msg,
                       twist=tw)  # fmt: skip


def pose_of_odometry(msg) -> np.ndarray:
    """``(x, y, θ)`` of an Odometry (θ the yaw of its quaternion, in (−π, π]); raises
    :class:`MessageError` for a non-finite pose or a quaternion far from unit length."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    xyz = _finite([p.x, p.y, p.z], "pose.pose.position")
    w, qx, qy, qz = _finite([q.w, q.x, q.y, q.z], "pose.pose.orientation")
    n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if not 0.9 < n < 1.1:
        raise MessageError(f"quaternion of norm {n:.3g}, not a rotation",
                           "pose.pose.orientation")  # fmt: skip
    yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return np.array([xyz[0], xyz[1], yaw])


def twist(v: float, omega: float):
    """``geometry_msgs/msg/Twist`` of a planar body velocity."""
    V3 = _t()["geometry_msgs/msg/Vector3"]
    return _t()[TWIST](linear=V3(x=float(v), y=0.0, z=0.0), angular=V3(x=0.0, y=0.0,
                                                                      z=float(omega)))  # fmt: skip


def twist_stamped(v: float, omega: float, stamp_ns: int, frame: str = "base_link"):
    """``geometry_msgs/msg/TwistStamped`` of a planar body velocity."""
    return _t()[TWIST_STAMPED](header=header(stamp_ns, frame), twist=twist(v, omega))


def twist_of_tracks(V, b: float) -> tuple[float, float]:
    """``(v, ω)`` of the track set-points ``V = (V_R, V_L)`` and the track width ``b``."""
    VR, VL = (float(x) for x in _finite(V, "V"))
    return 0.5 * (VR + VL), (VR - VL) / float(b)


def tracks_of_twist(msg, b: float) -> np.ndarray:
    """``(V_R, V_L)`` of a Twist or TwistStamped (its ``linear.x`` and ``angular.z``)."""
    t = getattr(msg, "twist", msg)
    v, w = _finite([t.linear.x, t.angular.z], "twist")
    return np.array([v + w * b / 2.0, v - w * b / 2.0])


def vector(values):
    """``std_msgs/msg/Float64MultiArray`` of a vector (one dimension, no offset)."""
    T = _t()
    a = _finite(values, "data")
    dim = T["std_msgs/msg/MultiArrayDimension"](label="", size=a.size, stride=a.size)
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
    return T[FLOAT64_ARRAY](layout=layout, data=a)


def values_of(msg, size: int | None = None) -> np.ndarray:
    """The vector of a Float64MultiArray (its ``data`` from ``data_offset``); raises
    :class:`MessageError` when it is not ``size`` long or not finite."""
    a = np.asarray(msg.data, float)[int(msg.layout.data_offset):]
    if size is not None and a.size != size:
        raise MessageError(f"{a.size} values, not {size}", "data")
    return _finite(a, "data")
