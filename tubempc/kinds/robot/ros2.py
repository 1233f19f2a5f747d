"""The robot's run as ROS 2 messages (``export --format ros2``, :mod:`tubempc.ros2.bag`).

Per robot ``r`` (``/odom`` and ``/cmd_vel`` when the run has one robot, ``/<r>/odom`` and
``/<r>/cmd_vel`` for a fleet, as the bridge's default mapping): the plant's measured poses as
``nav_msgs/msg/Odometry`` (frame ``world``, child ``r``), the commands as the body's
``geometry_msgs/msg/Twist``, ``world`` → ``r`` on ``/tf``, and per step the tube as a
``visualization_msgs/msg/MarkerArray`` on ``/<r>/tube`` — the tightened set ``E ⊖ R_N``
(orange) around the reference pose and the tube ``R_N`` (cyan) around the nominal position,
drawn where the robot would be (``p_ref − R(θ) e``); the reference as a
``nav_msgs/msg/Path`` on ``/reference``, once at the start.
"""

from __future__ import annotations

import numpy as np

from ...robot.error import error_box, error_to_world
from ...ros2 import bag
from ...ros2 import messages as rm

__all__ = ["records"]

_ORANGE = (1.0, 0.55, 0.0, 0.95)
_CYAN = (0.0, 0.75, 0.85, 0.95)


def records(spec, run) -> list[bag.Ros2Record]:
    """The ROS 2 messages of a recorded robot run (``run``: a
    :class:`tubempc.analysis.load.RunLog`), in no particular order."""
    out: list[bag.Ros2Record] = []
    names = sorted(run.robots)
    ref = np.asarray(spec.ref.pose, float)
    t0 = run.t0_ns or 0
    out.append(bag.Ros2Record("/reference", "nav_msgs/msg/Path", t0, bag.path_msg(ref, t0)))
    b = spec.scenario.robot.b
    for r in names:
        log = run.robots[r]
        prefix = "" if len(names) == 1 else f"/{r}"
        theta_at: dict[int, float] = {}
        for st, log_ns in zip(log.states, log.state_log_ns):
            if log.run and st.run != log.run:
                continue  # the analysis's rule: the plant's own states only
            pose = np.asarray(st.pose, float)
            theta_at.setdefault(st.k, float(pose[2]))
            v, w = rm.twist_of_tracks(st.V_applied, b)
            out.append(bag.Ros2Record(f"{prefix}/odom", rm.ODOMETRY, log_ns,
                                      rm.odometry(pose, log_ns, frame="world", child=r,
                                                  v=v, omega=w)))  # fmt: skip
            out.append(bag.Ros2Record("/tf", "tf2_msgs/msg/TFMessage", log_ns,
                                      bag.tf_msg(log_ns, "world", r, pose)))  # fmt: skip
        for cmd, log_ns in zip(log.commands, log.command_log_ns):
            v, w = rm.twist_of_tracks(cmd.V, b)
            out.append(bag.Ros2Record(f"{prefix}/cmd_vel", rm.TWIST, log_ns, rm.twist(v, w)))
        for d in log.diags:
            k = min(int(d.k), len(ref) - 1)
            theta = theta_at.get(d.k, float(ref[k, 2]))
            markers = []
            tb = np.asarray(d.tightened_x_b, float)
            if tb.size == 6:  # E ⊖ R_N, a box in (e_x, e_y): rows +x, +y, +θ, -x, -y, -θ
                pts = error_to_world(error_box(-tb[3:5], tb[:2]), ref[k], theta)
                markers.append(bag.line_marker("tightened", 0, pts, d.stamp_ns, _ORANGE))
            h, z = np.asarray(d.tube_support, float), np.asarray(d.nominal_state, float)
            if h.size == 6 and z.size >= 2:
                pts = error_to_world(error_box(z[:2] - h[3:5], z[:2] + h[:2]), ref[k], theta)
                markers.append(bag.line_marker("tube", 1, pts, d.stamp_ns, _CYAN, 0.01))
            if markers:
                out.append(bag.Ros2Record(f"/{r}/tube", "visualization_msgs/msg/MarkerArray",
                                          d.stamp_ns, bag.marker_array(markers)))  # fmt: skip
    return out
