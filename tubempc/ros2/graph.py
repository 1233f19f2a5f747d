"""The rmw_zenoh wire, as a participant that is not ROS speaks it: data keys, liveliness tokens
of the ROS 2 graph, entity GIDs, QoS strings and the attachment every sample carries.

What is built here follows ``ros2/rmw_zenoh``'s ``docs/design.md`` and its
``liveliness_utils.cpp`` / ``attachment_helpers.cpp`` (Jazzy >= 0.2.4, Kilted, Rolling):

- a data key ``<domain>/<topic without outer slashes>/<pkg>::msg::dds_::<Type>_/RIHS01_<hex>``
  (:func:`data_key`): the type hash is part of the key, so a ``Twist`` publisher and a
  ``TwistStamped`` subscriber never meet;
- liveliness tokens ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>`` for a node
  and ``…/<nid>/<eid>/MP|MS/<enclave>/<ns>/<node>/<mangled topic>/<dds type>/<hash>/<qos>`` for
  its publishers and subscriptions (:class:`Node`, :meth:`Node.entity`), ``%`` standing for
  ``/`` inside a field and for an empty or root namespace or enclave;
- an entity's GID: XXH3-128 of its token, low 64 bits then high 64 bits, little-endian
  (:func:`gid_of`);
- the 33-byte attachment ``int64 sequence | int64 source time [ns] | 0x10 | gid[16]``
  (:class:`Attachment`; a subscriber of rmw_zenoh drops a sample without one). The labelled
  77-byte form of Jazzy 0.2.0-0.2.3 is recognised and refused with a message.

Pure: nothing here opens a session (:mod:`services.bus` declares the keys and tokens).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import xxhash

from ..errors import MessageError

__all__ = [
    "LIVELINESS_PREFIX",
    "Attachment",
    "Entity",
    "Node",
    "Qos",
    "data_key",
    "dds_type",
    "gid_of",
    "mangle",
    "parse_data_key",
    "parse_entity_token",
    "parse_node_token",
    "ros_type_of",
    "topic_keys",
]

LIVELINESS_PREFIX = "@ros2_lv"
"""The key prefix of the ROS 2 graph's liveliness tokens."""
_ATTACHMENT = struct.Struct("<qqB16s")
OLD_ATTACHMENT_SIZE = 77
"""The labelled attachment of rmw_zenoh Jazzy 0.2.0-0.2.3 (PR #601 changed it)."""


def dds_type(ros_type: str) -> str:
    """``pkg/msg/Type`` → ``pkg::msg::dds_::Type_`` (the type's name on the wire)."""
    parts = ros_type.strip("/").split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv", "action") or not all(parts):
        raise ValueError(f"expected a ROS type 'pkg/msg/Type', got {ros_type!r}")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def ros_type_of(dds: str) -> str:
    """``pkg::msg::dds_::Type_`` → ``pkg/msg/Type`` (:func:`dds_type` undone)."""
    parts = str(dds).split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or not all(parts):
        raise ValueError(f"expected a DDS type 'pkg::msg::dds_::Type_', got {dds!r}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def parse_data_key(key: str) -> dict | None:
    """The fields of a sample's key (``domain``, ``topic``, ``ros_type``, ``type_hash``), or
    None for a key that is not a ROS 2 topic's (:func:`data_key` undone)."""
    parts = str(key).split("/")
    if len(parts) < 4 or not parts[0].isdigit() or not parts[-1].startswith("RIHS01_"):
        return None
    try:
        ros_type = ros_type_of(parts[-2])
    except ValueError:
        return None
    return {"domain": int(parts[0]), "topic": "/" + "/".join(parts[1:-2]),
            "ros_type": ros_type, "type_hash": parts[-1]}  # fmt: skip


def _check_domain(domain) -> None:
    if not (isinstance(domain, int) and 0 <= domain <= 232):
        raise ValueError(f"ROS_DOMAIN_ID must be an integer in [0, 232], got {domain!r}")


def _check_name(text: str, what: str) -> str:
    text = str(text)
    if not text or any(c in text for c in "*$?#") or " " in text:
        raise ValueError(f"{what} {text!r} is not a ROS 2 name")
    return text


def qualified(topic: str, namespace: str = "/") -> str:
    """The fully qualified name of ``topic`` in ``namespace`` (``cmd_vel`` in ``/r0`` →
    ``/r0/cmd_vel``; an absolute topic is left as it is)."""
    topic = _check_name(topic, "topic").rstrip("/")
    if topic.startswith("/"):
        return topic
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{topic}"


def data_key(domain: int, topic: str, ros_type: str, type_hash: str, namespace: str = "/") -> str:
    """The Zenoh key of a ROS 2 topic's samples (module docstring)."""
    _check_domain(domain)
    if not type_hash.startswith("RIHS01_") or len(type_hash) != 7 + 64:
        raise ValueError(f"expected a type hash RIHS01_<64 hex>, got {type_hash!r}")
    name = qualified(topic, namespace).strip("/")
    return f"{domain}/{name}/{dds_type(ros_type)}/{type_hash}"


def topic_keys(domain: int, topic: str, namespace: str = "/") -> str:
    """The key expression of a topic's samples of every type (its :func:`data_key` with the
    type and hash as wildcards): a subscriber that sees a robot publish the wrong type."""
    _check_domain(domain)
    return f"{domain}/{qualified(topic, namespace).strip('/')}/*/*"


def mangle(name: str) -> str:
    """A name inside one token field: ``/`` → ``%``; empty or ``/`` → ``%``."""
    return "%" if name in ("", "/") else name.replace("/", "%")


def gid_of(token: str) -> bytes:
    """The entity GID rmw_zenoh derives from its liveliness token (16 bytes)."""
    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


@dataclass(frozen=True)
class Qos:
    """A QoS profile as rmw_zenoh writes it into a token. Policies by their rmw values:
    reliability 1 reliable, 2 best effort; durability 1 transient local, 2 volatile;
    history 1 keep last, 2 keep all; liveliness 1 automatic. Durations in (s, ns); ``None``
    is infinite."""

    reliability: int = 1
    durability: int = 2
    history: int = 1
    depth: int = 10
    deadline: tuple[int, int] | None = None
    lifespan: tuple[int, int] | None = None
    liveliness: int = 1
    lease: tuple[int, int] | None = None

    DEFAULTS = {"reliability": 1, "durability": 2, "history": 1, "depth": 42, "liveliness": 1}
    """rmw_zenoh's defaults (an empty field in a token means the default). Its default
    durability was transient local (1) before March 2025 (rmw_zenoh PR #521), volatile (2)
    since: an empty durability means one or the other by the robot's version, so
    :meth:`encode` always writes it."""

    def encode(self) -> str:
        """``rel:dur:hist,depth:dl_s,dl_ns:life_s,life_ns:liv,lease_s,lease_ns``, a value
        equal to rmw_zenoh's default left empty as rmw_zenoh does, but the durability, written
        always (:attr:`DEFAULTS`). A ``KEEP_ALL`` history's depth is written as given, as
        rmw_zenoh writes it (its ``qos_to_keyexpr``)."""

        def v(name: str) -> str:
            value = getattr(self, name)
            if name != "durability" and value == self.DEFAULTS[name]:
                return ""
            return str(int(value))

        def d(value) -> str:
            return "," if value is None else f"{int(value[0])},{int(value[1])}"

        return (f"{v('reliability')}:{v('durability')}:{v('history')},{v('depth')}:"
                f"{d(self.deadline)}:{d(self.lifespan)}:{v('liveliness')},"
                f"{d(self.lease)}")  # fmt: skip

    @classmethod
    def decode(cls, text: str, *, durability_default: int = 2) -> Qos:
        """The profile of a token's QoS field, read as rmw_zenoh reads it (an empty field is
        the default; ``durability_default`` 1 for a robot's rmw_zenoh before PR #521).
        Raises ``ValueError`` naming the field for one that is not a number."""
        defaults = dict(cls.DEFAULTS, durability=durability_default)
        parts = str(text).split(":")
        if len(parts) != 6:
            raise ValueError(f"a QoS field has 6 parts separated by ':', not {len(parts)}")

        def num(field: str, name: str, default: int | None) -> int | None:
            if field == "":
                return default
            if not field.isdigit():
                raise ValueError(f"QoS {name}: {field!r} is not a number")
            return int(field)

        def duration(field: str, name: str) -> tuple[int, int] | None:
            sec, _, nsec = field.partition(",")
            if sec == "" and nsec == "":
                return None
            return (num(sec, name, 9_223_372_036), num(nsec, name, 854_775_807))

        history, _, depth = parts[2].partition(",")
        liveliness, _, lease = parts[5].partition(",")
        return cls(reliability=num(parts[0], "reliability", defaults["reliability"]),
                   durability=num(parts[1], "durability", defaults["durability"]),
                   history=num(history, "history", defaults["history"]),
                   depth=num(depth, "depth", defaults["depth"]),
                   deadline=duration(parts[3], "deadline"),
                   lifespan=duration(parts[4], "lifespan"),
                   liveliness=num(liveliness, "liveliness", defaults["liveliness"]),
                   lease=duration(lease, "lease"))  # fmt: skip


@dataclass(frozen=True)
class Entity:
    """A publisher (``MP``) or subscription (``MS``) of a :class:`Node`: its token, GID and
    data key."""

    kind: str
    topic: str
    ros_type: str
    type_hash: str
    token: str
    key: str
    gid: bytes


@dataclass
class Node:
    """A ROS 2 node as the graph sees it: ``name`` in ``namespace`` on ``domain``, of the
    Zenoh session ``zid`` (32 hex characters), node id ``node_id``; its entities numbered
    from ``node_id + 1``."""

    name: str
    zid: str
    domain: int = 0
    namespace: str = "/"
    enclave: str = "/"
    node_id: int = 0
    _next: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        _check_name(self.name, "node name")
        if "/" in self.name:
            raise ValueError(f"a node name has no '/': {self.name!r}")
        z = str(self.zid).lower()
        if len(z) > 32 or not z or any(c not in "0123456789abcdef" for c in z):
            raise ValueError(f"a Zenoh id is up to 32 hex characters, got {self.zid!r}")
        self.zid = z
        if not (isinstance(self.domain, int) and 0 <= self.domain <= 232):
            raise ValueError(f"ROS_DOMAIN_ID must be an integer in [0, 232], got {self.domain!r}")
        self._next = self.node_id + 1

    def _head(self, entity_id: int, kind: str) -> str:
        return "/".join([LIVELINESS_PREFIX, str(self.domain), self.zid, str(self.node_id),
                         str(entity_id), kind, mangle(self.enclave), mangle(self.namespace),
                         self.name])  # fmt: skip

    @property
    def token(self) -> str:
        """The node's own liveliness token (``NN``)."""
        return self._head(self.node_id, "NN")

    def entity(self, kind: str, topic: str, ros_type: str, type_hash: str,
               qos: Qos | None = None) -> Entity:  # fmt: skip
        """A new publisher (``"MP"``) or subscription (``"MS"``) of ``topic``."""
        if kind not in ("MP", "MS"):
            raise ValueError(f"an entity is MP (publisher) or MS (subscription), not {kind!r}")
        eid, self._next = self._next, self._next + 1
        name = qualified(topic, self.namespace)
        token = "/".join([self._head(eid, kind), mangle(name), dds_type(ros_type), type_hash,
                          (qos or Qos()).encode()])  # fmt: skip
        key = data_key(self.domain, name, ros_type, type_hash)
        return Entity(kind, name, ros_type, type_hash, token, key, gid_of(token))


def parse_entity_token(token: str) -> dict | None:
    """The fields of a publisher's or subscription's token (``kind``, ``domain``, ``zid``,
    ``node``, ``namespace``, ``topic``, ``dds_type``, ``type_hash``, ``qos``), or None for a
    token that is not one (a node's, or not rmw_zenoh's)."""
    parts = str(token).split("/")
    if len(parts) != 13 or parts[0] != LIVELINESS_PREFIX or parts[5] not in ("MP", "MS"):
        return None
    return {
        "kind": parts[5],
        "domain": parts[1],
        "zid": parts[2],
        "node": parts[8],
        "namespace": parts[7].replace("%", "/"),
        "topic": parts[9].replace("%", "/"),
        "dds_type": parts[10],
        "type_hash": parts[11],
        "qos": parts[12],
    }


def parse_node_token(token: str) -> dict | None:
    """The fields of a node's token (``domain``, ``zid``, ``namespace``, ``node``), or None for
    a token that is not one (an entity's, or not rmw_zenoh's)."""
    parts = str(token).split("/")
    if len(parts) != 9 or parts[0] != LIVELINESS_PREFIX or parts[5] != "NN":
        return None
    return {"domain": parts[1], "zid": parts[2], "namespace": parts[7].replace("%", "/"),
            "node": parts[8]}  # fmt: skip


@dataclass(frozen=True)
class Attachment:
    """The attachment of one sample: its sequence number (from 1, +1 a message), its source
    time [ns] and the publisher's GID."""

    seq: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != 16:
            raise ValueError(f"a GID has 16 bytes, not {len(self.gid)}")
        return _ATTACHMENT.pack(int(self.seq), int(self.stamp_ns), 16, bytes(self.gid))

    @classmethod
    def decode(cls, data: bytes | None) -> Attachment:
        """Raises :class:`MessageError` (field ``attachment``) for a sample without one, of
        the old labelled form, or of another size."""
        if data is None:
            raise MessageError("no attachment: rmw_zenoh samples carry one", "attachment")
        data = bytes(data)
        if len(data) == OLD_ATTACHMENT_SIZE or b"sequence_number" in data:
            raise MessageError("the labelled attachment of rmw_zenoh Jazzy 0.2.0-0.2.3: "
                               "not supported (use 0.2.4 or later)", "attachment")  # fmt: skip
        if len(data) != _ATTACHMENT.size:
            raise MessageError(f"{len(data)} bytes, not {_ATTACHMENT.size}", "attachment")
        seq, stamp, n, gid = _ATTACHMENT.unpack(data)
        if n != 16:
            raise MessageError(f"a GID of {n} bytes, not 16", "attachment")
        return cls(seq, stamp, gid)
