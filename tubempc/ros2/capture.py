"""A ROS 2 robot's wire as it was, for test fixtures: what ``tubempc ros2-capture`` records
(every sample under ``<domain>/**`` with its attachment, every liveliness token of
``@ros2_lv/<domain>/**`` as it appears and goes) and what ``tubempc ros2-capture --check``
reads back through the bridge's own decoders.

The file is an MCAP of two channels, each message a msgpack map (no schema):

- ``ros2/sample``: ``{"key": str, "payload": bytes, "attachment": bytes | nil, "put": bool}``
- ``ros2/token``: ``{"key": str, "alive": bool}``

each at the time it was received (``log_time``, Unix-epoch ns). Pure: no Zenoh here; the
service hands each received sample to :meth:`CaptureWriter.sample`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
from mcap.reader import make_reader
from mcap.writer import Writer

from ..errors import MessageError, RecordingError
from . import graph as g
from . import messages as rm

__all__ = ["CAPTURE_PROFILE", "Captured", "CaptureWriter", "read_capture", "check_capture"]

CAPTURE_PROFILE = "tubempc-ros2-capture"
_SAMPLE, _TOKEN = "ros2/sample", "ros2/token"


@dataclass(frozen=True, slots=True)
class Captured:
    """One record of a capture: a ``sample`` (``payload``, ``attachment``, ``put``) or a
    ``token`` (``alive``) on ``key``, received at ``log_ns``."""

    kind: str
    key: str
    log_ns: int
    payload: bytes = b""
    attachment: bytes | None = None
    put: bool = True
    alive: bool = True


class CaptureWriter:
    """Writes a capture to ``path`` (refuses an existing file); :meth:`close` finishes it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.exists():
            raise RecordingError(f"{self.path} exists: a capture is never written over")
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile=CAPTURE_PROFILE, library="tubempc")
        self._channels = {name: self._writer.register_channel(name, "msgpack", 0)
                          for name in (_SAMPLE, _TOKEN)}  # fmt: skip
        self.counts: Counter = Counter()

    def _write(self, channel: str, record: dict, log_ns: int) -> None:
        self._writer.add_message(self._channels[channel], log_time=log_ns, publish_time=log_ns,
                                 data=msgpack.packb(record), sequence=self.counts[channel])
        self.counts[channel] += 1

    def sample(self, key: str, payload: bytes, attachment: bytes | None, put: bool,
               log_ns: int) -> None:  # fmt: skip
        self._write(_SAMPLE, {"key": key, "payload": payload, "attachment": attachment,
                              "put": put}, log_ns)  # fmt: skip

    def token(self, key: str, alive: bool, log_ns: int) -> None:
        self._write(_TOKEN, {"key": key, "alive": alive}, log_ns)

    def close(self) -> None:
        if not self._file.closed:
            self._writer.finish()
            self._file.close()


def read_capture(path: str | Path) -> Iterator[Captured]:
    """The records of a capture in file order; a file that is not one raises
    :class:`RecordingError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such capture")
    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            if reader.get_header().profile != CAPTURE_PROFILE:
                raise RecordingError(f"{path} is not a ROS 2 capture (its MCAP profile is "
                                     f"{reader.get_header().profile!r})")  # fmt: skip
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                rec = msgpack.unpackb(message.data)
                if channel.topic == _SAMPLE:
                    yield Captured("sample", rec["key"], message.log_time, rec["payload"],
                                   rec["attachment"], rec["put"])  # fmt: skip
                elif channel.topic == _TOKEN:
                    yield Captured("token", rec["key"], message.log_time, alive=rec["alive"])
        except (KeyError, TypeError, ValueError, msgpack.UnpackException) as exc:
            raise RecordingError(f"{path}: not a readable capture ({exc})") from exc


def check_capture(path: str | Path) -> dict:
    """A capture read through the bridge's decoders: per topic its type, samples, those
    decoded (the type known, the CDR read, the attachment rmw_zenoh's, numbered +1 per
    publisher) and those refused by reason; the graph's nodes and entities as their tokens
    say."""
    topics: dict[str, dict] = {}
    last_seq: dict[bytes, int] = {}
    entities, nodes, other = set(), set(), 0
    for rec in read_capture(path):
        if rec.kind == "token":
            e, n = g.parse_entity_token(rec.key), g.parse_node_token(rec.key)
            if e is not None:
                entities.add((e["kind"], e["node"], e["topic"], g.ros_type_of(e["dds_type"])))
            elif n is not None:
                nodes.add(n["node"])
            continue
        fields = g.parse_data_key(rec.key)
        if fields is None or not rec.put:
            other += 1
            continue
        t = topics.setdefault(fields["topic"], {"type": fields["ros_type"], "samples": 0,
                                                "decoded": 0, "refused": Counter()})  # fmt: skip
        t["samples"] += 1
        try:
            att = g.Attachment.decode(rec.attachment)
            if att.gid in last_seq and att.seq != last_seq[att.gid] + 1:
                raise MessageError(f"sequence {att.seq} after {last_seq[att.gid]}", "attachment")
            last_seq[att.gid] = att.seq
            if fields["type_hash"] != rm.type_hash(fields["ros_type"]):
                raise MessageError("another type hash than ROS's", "type_hash")
            rm.decode(rec.payload, fields["ros_type"])
            t["decoded"] += 1
        except (MessageError, ValueError) as exc:
            t["refused"][": ".join(str(exc).split(": ")[:2])[:80]] += 1  # field: why
    for t in topics.values():
        t["refused"] = dict(t["refused"])
    return {"topics": dict(sorted(topics.items())), "nodes": sorted(nodes),
            "entities": [dict(zip(("kind", "node", "topic", "type"), e))
                         for e in sorted(entities)], "other_samples": other}  # fmt: skip
