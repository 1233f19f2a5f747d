"""Any system's run as ROS 2 messages (``export --format ros2``, :mod:`tubempc.ros2.bag`):
per agent ``a``, its measured state on ``/<a>/state``, its parameters on ``/<a>/theta`` and
its input on ``/<a>/input``, each a ``std_msgs/msg/Float64MultiArray`` whose one dimension is
labelled with the system's names (``x1…`` when the file names none)."""

from __future__ import annotations

from ...ros2 import bag
from ...ros2 import messages as rm

__all__ = ["records"]


def _labelled(values, label: str):
    msg = rm.vector(values)
    msg.layout.dim[0].label = label
    return msg


def records(spec, run) -> list[bag.Ros2Record]:
    """The ROS 2 messages of a recorded system run (``run``: a
    :class:`tubempc.analysis.load.RunLog`)."""
    S = spec.system
    xs, us = ",".join(S.names("states")), ",".join(S.names("inputs"))
    ps = ",".join(S.parameter_names or [f"theta{i}" for i in range(S.p)])
    out: list[bag.Ros2Record] = []
    for a in sorted(run.robots):
        log = run.robots[a]
        for st, log_ns in zip(log.states, log.state_log_ns):
            if log.run and st.run != log.run:
                continue
            out.append(bag.Ros2Record(f"/{a}/state", rm.FLOAT64_ARRAY, log_ns,
                                      _labelled(st.x, xs)))  # fmt: skip
            out.append(bag.Ros2Record(f"/{a}/theta", rm.FLOAT64_ARRAY, log_ns,
                                      _labelled(st.theta, ps)))  # fmt: skip
        for cmd, log_ns in zip(log.commands, log.command_log_ns):
            out.append(bag.Ros2Record(f"/{a}/input", rm.FLOAT64_ARRAY, log_ns,
                                      _labelled(cmd.u, us)))  # fmt: skip
    return out
