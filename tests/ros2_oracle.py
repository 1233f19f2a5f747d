"""ROS 2's own serialisation, as an oracle for the ``ros2`` test tier: run by the Python of
``.venv-ros2`` (``scripts/setup-ros2``: rclpy and the Jazzy message packages from the
package index), never imported by the tests. It reads one JSON request on stdin and writes
one JSON answer on stdout:

- ``decode``: ``[{"type": "nav_msgs/msg/Odometry", "cdr": HEX}, ...]`` → ``decoded``, each
  message as nested JSON values, by ``rclpy.serialization.deserialize_message``;
- ``encode``: ``[{"type": ..., "fields": {...}}, ...]`` → ``encoded``, HEX of
  ``rclpy.serialization.serialize_message`` of the message those fields make;
- ``hashes``: ``["nav_msgs/msg/Odometry", ...]`` → ``hashes``, the RIHS01 type hash of each
  from its package's type-description JSON (``share/<pkg>/msg/<Type>.json``, found by
  ament's index as ROS finds it).

It imports nothing of tubempc."""

import array
import importlib
import json
import os
import sys

from ament_index_python.packages import get_package_share_directory
from rclpy.serialization import deserialize_message, serialize_message
from rosidl_parser.definition import AbstractNestedType, NamespacedType


def _cls(ros_type: str):
    pkg, kind, name = ros_type.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _plain(value):
    if hasattr(value, "get_fields_and_field_types"):
        return {f: _plain(getattr(value, f)) for f in value.get_fields_and_field_types()}
    if isinstance(value, (list, tuple, array.array)) or type(value).__name__ == "ndarray":
        return [_plain(v) for v in value]
    if isinstance(value, bytes):
        return list(value)
    if type(value).__module__ == "numpy":  # numpy scalars of fixed-size arrays
        return value.item()
    return value


def _nested_cls(slot):
    ns = slot.value_type if isinstance(slot, AbstractNestedType) else slot
    if isinstance(ns, NamespacedType):
        return _cls("/".join((*ns.namespaces, ns.name)))
    return None


def _build(cls, fields: dict):
    msg = cls()
    for (name, slot) in zip(cls.get_fields_and_field_types(), cls.SLOT_TYPES):
        if name not in fields:
            continue
        value, sub = fields[name], _nested_cls(slot)
        if sub is not None and isinstance(slot, AbstractNestedType):
            value = [_build(sub, v) for v in value]
        elif sub is not None:
            value = _build(sub, value)
        setattr(msg, name, value)
    return msg


def _hash(ros_type: str) -> str:
    # the environment's prefix is ament's index, as ROS's setup script would say
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    pkg, kind, name = ros_type.split("/")
    with open(f"{get_package_share_directory(pkg)}/{kind}/{name}.json") as f:
        described = json.load(f)
    return next(h["hash_string"] for h in described["type_hashes"] if h["type_name"] == ros_type)


def main() -> None:
    request = json.load(sys.stdin)
    answer = {
        "decoded": [_plain(deserialize_message(bytes.fromhex(d["cdr"]), _cls(d["type"])))
                    for d in request.get("decode", [])],
        "encoded": [serialize_message(_build(_cls(e["type"]), e["fields"])).hex()
                    for e in request.get("encode", [])],
        "hashes": {t: _hash(t) for t in request.get("hashes", [])},
    }
    json.dump(answer, sys.stdout)


if __name__ == "__main__":
    main()
