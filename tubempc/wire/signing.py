"""Tamper evidence for recordings: a chained HMAC-SHA256 over every record, keyed per run.

A recording written with a key (:class:`~tubempc.wire.recording.RecordingWriter`'s
``signing_key``; ``tubempc demo`` makes one per run in ``OUT/secrets/recording.key``) carries
a **chain**: every message and metadata record, in file order, extends a running digest

    h₀ = HMAC(key, "tubempc-recording-v1")
    hᵢ = HMAC(key, hᵢ₋₁ ‖ the record's fields)

(a message: its channel's topic and schema name, log and publish time, sequence, payload; a
metadata record: its name and entries). Each time the writer hands a chunk to the file it
appends a **signature** metadata record (:data:`SIGNATURE`): how many records the chain has
covered, its digest, the key's id, and a 4-byte tag (the head of hᵢ) per record since the
previous signature — so a reader holding the key names the *first* record that differs, not
just the chunk. The file's opening metadata names the key's id, so signatures that were cut
out are missed.

What it proves: a reader with the key knows that every record up to the last signature is
what the recorder wrote, in that order, none added or removed ("verified"), or which record
is the first that is not ("tampered at …"). Records after the last signature (a file cut
short mid-interval, or appended to) are reported as not covered. What it does not prove:
that the recorder was told the truth (that is the plant's and the bus's business), or
anything to a reader without the key; whoever holds the key can sign anything.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import RecordingError

__all__ = ["SIGNATURE", "KEY_ID_FIELD", "Signer", "Verifier", "Verification", "make_key",
           "read_key", "key_id"]  # fmt: skip

SIGNATURE = "tubempc.signature"
"""The name of the signature metadata records."""

KEY_ID_FIELD = "signing_key_id"
"""The field of the opening metadata record that names the key a file is signed with."""

TAG_BYTES = 4
_START = b"tubempc-recording-v1"
_HEADER = struct.Struct("<QQI")


def make_key() -> bytes:
    """A fresh 32-byte key."""
    return secrets.token_bytes(32)


def read_key(path: str | Path) -> bytes:
    """A key file: 64 hex digits (what :func:`write_key` writes) on one line."""
    try:
        text = Path(path).read_text().strip()
        key = bytes.fromhex(text)
    except OSError as e:
        raise RecordingError(f"cannot read the signing key {path}: {e.strerror}") from e
    except ValueError as e:
        raise RecordingError(f"{path} is not a signing key (64 hex digits)") from e
    if len(key) < 16:
        raise RecordingError(f"{path}: a signing key has at least 16 bytes, not {len(key)}")
    return key


def key_id(key: bytes) -> str:
    """Which key (not the key): the head of its SHA-256."""
    return hashlib.sha256(key).hexdigest()[:16]


def _message_bytes(topic: str, schema: str, log_time: int, publish_time: int, sequence: int,
                   data: bytes) -> bytes:  # fmt: skip
    t, s = topic.encode(), schema.encode()
    return b"".join((b"m", struct.pack("<HH", len(t), len(s)), t, s,
                     _HEADER.pack(log_time, publish_time, sequence), data))  # fmt: skip


def _metadata_bytes(name: str, entries: Mapping[str, str]) -> bytes:
    parts = [b"d", name.encode(), b"\0"]
    for k in sorted(entries):
        parts += [k.encode(), b"\0", str(entries[k]).encode(), b"\0"]
    return b"".join(parts)


class _Chain:
    def __init__(self, key: bytes):
        self.key = key
        self.digest = hmac.digest(key, _START, "sha256")
        self.records = 0

    def extend(self, record: bytes) -> bytes:
        self.digest = hmac.digest(self.key, self.digest + record, "sha256")
        self.records += 1
        return self.digest


class Signer:
    """The writer's side: :meth:`message` / :meth:`metadata` for each record as it is written,
    :meth:`signature` when the records so far are in the file."""

    def __init__(self, key: bytes):
        self._chain = _Chain(key)
        self.key_id = key_id(key)
        self._tags: list[bytes] = []

    def message(self, topic: str, schema: str, log_time: int, publish_time: int,
                sequence: int, data: bytes) -> None:  # fmt: skip
        d = self._chain.extend(_message_bytes(topic, schema, log_time, publish_time,
                                              sequence, data))  # fmt: skip
        self._tags.append(d[:TAG_BYTES])

    def metadata(self, name: str, entries: Mapping[str, str]) -> None:
        self._tags.append(self._chain.extend(_metadata_bytes(name, entries))[:TAG_BYTES])

    @property
    def pending(self) -> int:
        return len(self._tags)

    def signature(self) -> dict[str, str]:
        """The signature record's entries for everything since the last one."""
        out = {"records": str(self._chain.records), "chain": self._chain.digest.hex(),
               "key_id": self.key_id, "tags": base64.b64encode(b"".join(self._tags)).decode()}
        self._tags = []
        return out


@dataclass
class Verification:
    """What the signatures of one file say.

    status : ``verified`` (every record up to the last signature is the recorder's),
        ``tampered`` (``at`` names the first record that is not, or what is wrong),
        ``unsigned`` (no signature and no key named), ``unchecked`` (signed, but no key was
        given, or another key than the file's: ``at`` says which).
    records : records covered by a matching signature. uncovered : records after the last
        signature (a file cut short mid-interval, or appended to).
    """

    status: str = "unsigned"
    at: str | None = None
    records: int = 0
    uncovered: int = 0
    key_id: str | None = None
    signatures: int = 0

    @property
    def text(self) -> str:
        if self.status == "verified":
            tail = f"; {self.uncovered} records after the last signature" if self.uncovered else ""
            return f"verified: {self.records} records signed{tail}"
        if self.status == "tampered":
            return f"tampered at {self.at}"
        if self.status == "unchecked":
            return f"not checked: {self.at or f'signed with key {self.key_id}, no key given'}"
        return "unsigned"

    @property
    def vouches(self) -> bool:
        return self.status == "verified" and self.uncovered == 0

    def to_dict(self) -> dict:
        return {"status": self.status, "at": self.at, "records": self.records,
                "uncovered": self.uncovered, "key_id": self.key_id,
                "signatures": self.signatures, "text": self.text}  # fmt: skip


@dataclass
class Verifier:
    """The reader's side, fed every record in file order (:meth:`message`, :meth:`metadata`,
    :meth:`signature`); :meth:`result` at the end. Without a key it only tells signed from
    unsigned."""

    key: bytes | None = None
    result_: Verification = field(default_factory=Verification)
    _pending: list[tuple[bytes, str]] = field(default_factory=list)
    _chain: _Chain | None = None
    _declared: str | None = None
    _index: int = 0
    _other: str | None = None  # the key given, when the file is signed with another

    def __post_init__(self):
        if self.key is not None:
            self._chain = _Chain(self.key)

    def _tamper(self, at: str) -> None:
        if self.result_.status != "tampered":
            self.result_.status, self.result_.at = "tampered", at

    def _record(self, data: bytes, what: str) -> None:
        self._index += 1
        if self._chain is not None and self.result_.status != "tampered":
            self._pending.append((self._chain.extend(data)[:TAG_BYTES], what))
        else:
            self._pending.append((b"", what))

    def message(self, topic: str, schema: str, log_time: int, publish_time: int,
                sequence: int, data: bytes) -> None:  # fmt: skip
        what = f"record {self._index + 1} ({topic}, log time {log_time})"
        self._record(_message_bytes(topic, schema, log_time, publish_time, sequence, data),
                     what)  # fmt: skip

    def metadata(self, name: str, entries: Mapping[str, str]) -> None:
        if self._index == 0 and KEY_ID_FIELD in entries:
            self._declared = entries[KEY_ID_FIELD]
        self._record(_metadata_bytes(name, entries), f"record {self._index + 1} (metadata {name})")

    def signature(self, entries: Mapping[str, str]) -> None:
        r = self.result_
        r.signatures += 1
        r.key_id = entries.get("key_id")
        pending, self._pending = self._pending, []
        if self._chain is None or r.status == "tampered":
            return
        if self._declared is None:
            return self._tamper("the opening record: it names no signing key, yet the file "
                                "is signed")  # fmt: skip
        if r.key_id != key_id(self.key):  # not checkable with this key: not verified
            self._chain, self._other = None, key_id(self.key)
            return
        try:
            tags = base64.b64decode(entries.get("tags", ""), validate=True)
            count = int(entries["records"])
        except (ValueError, KeyError):
            return self._tamper(f"signature {r.signatures}: not a signature record")
        expected = [tags[i:i + TAG_BYTES] for i in range(0, len(tags), TAG_BYTES)]
        for (tag, what), want in zip(pending, expected, strict=False):
            if tag != want:
                return self._tamper(f"{what}: it is not the record the recorder signed")
        if len(pending) != len(expected):
            more = len(pending) > len(expected)
            what = pending[len(expected)][1] if more else (pending[-1][1] if pending else
                                                           "the file's start")  # fmt: skip
            return self._tamper(f"{what}: records were {'added' if more else 'removed'} "
                                f"{'here' if more else 'after it'}")  # fmt: skip
        if count != self._chain.records or entries.get("chain") != self._chain.digest.hex():
            return self._tamper(f"signature {r.signatures}: its chain does not match")
        r.records = self._chain.records

    def result(self) -> Verification:
        r = self.result_
        if r.signatures == 0:
            if self._declared is not None:
                self._tamper("the file's end: it names a signing key but holds no signature")
            else:
                r.status = "unsigned"
            return r
        if self._chain is None:
            r.status = "unchecked"
            if self._other is not None:
                r.at = f"signed with key {r.key_id}, not the key given ({self._other})"
            return r
        if r.status != "tampered":
            r.status = "verified"
            r.uncovered = len(self._pending)
        return r
