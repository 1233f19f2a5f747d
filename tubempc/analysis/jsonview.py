"""The JSON view of a recorded message: what an export writes and the live viewer sends on a
message's JSON channel (every wire message as its payload map; a refused sample as its key,
reason, size and base64 bytes)."""

from __future__ import annotations

import base64

from ..wire import messages as m
from ..wire.recording import INVALID_SCHEMA, INVALID_TOPIC, decode_invalid

__all__ = ["INVALID_JSON_SCHEMA", "to_json_object"]

INVALID_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": INVALID_SCHEMA,
    "description": "A sample the recorder refused, kept for forensics (payload in base64).",
    "type": "object",
    "properties": {
        "_t": {"const": INVALID_SCHEMA},
        "_v": {"const": m.SCHEMA_VERSION},
        "key": {"type": "string", "description": "the Zenoh key it arrived on"},
        "reason": {"type": "string", "description": "why it was refused"},
        "size": {"type": "integer", "minimum": 0, "description": "original size [bytes]"},
        "payload_base64": {"type": "string", "description": "the kept bytes, base64"},
    },
    "required": ["_t", "_v", "key", "reason", "size", "payload_base64"],
    "additionalProperties": False,
}
"""JSON Schema of the ``/_invalid`` records in an export (the bytes become base64 text)."""



def to_json_object(topic: str, data: bytes) -> tuple[str, dict]:
    """``(schema name, JSON-able payload map)`` of one recorded message.

    Raises :class:`~tubempc.errors.MessageError` if the payload does not decode.
    """
    if topic == INVALID_TOPIC:
        rec = decode_invalid(data)
        return INVALID_SCHEMA, {
            "_t": INVALID_SCHEMA,
            "_v": m.SCHEMA_VERSION,
            "key": str(rec.get("key", "")),
            "reason": str(rec.get("reason", "")),
            "size": int(rec.get("size", 0)),
            "payload_base64": base64.b64encode(bytes(rec.get("payload", b""))).decode("ascii"),
        }
    msg = m.decode(data)
    return msg.SCHEMA, msg.to_dict()
