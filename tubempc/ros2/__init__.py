"""ROS 2 for tubempc, with nothing of ROS installed: the rmw_zenoh wire
(:mod:`tubempc.ros2.graph`: keys, liveliness tokens, GIDs, the attachment) and the loop's
messages in CDR (:mod:`tubempc.ros2.messages`, serialised by ``rosbags``).

Pure like the rest of the core: no Zenoh here. See ``docs/ros2.md``.
"""

from .graph import Attachment, Entity, Node, Qos, data_key, dds_type, gid_of

__all__ = ["Attachment", "Entity", "Node", "Qos", "data_key", "dds_type", "gid_of"]
