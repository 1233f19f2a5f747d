"""MCAP recordings of the wire: writing with bounded loss, rotating, and reading damaged files.

Pure: this module uses the ``mcap`` package and never imports Zenoh.

Writing
    :class:`RecordingWriter` wraps ``mcap.writer.Writer`` with an explicit lifecycle (a context
    manager: a file is always finished, also on an exception). One channel per topic (the Zenoh
    key), message encoding ``msgpack``, one ``jsonschema`` schema per message type
    (:func:`tubempc.wire.messages.schema_json`). Loss on a kill is bounded: the chunk in progress is
    closed and handed to the OS every ``flush_interval_s`` seconds (and/or every
    ``flush_every_messages`` messages) with ``Writer.flush()``, so a SIGKILLed writer loses at
    most the messages of the last interval. :class:`RotatingRecorder` starts a new file by size
    or age, ``<stem>-0001.mcap``, ``<stem>-0002.mcap``, ... and never overwrites a file.

Reading
    :func:`read_messages` and :func:`read_decoded` read a file linearly, record by record, so a
    file that was never finished (a killed recorder) or that was truncated reads up to its last
    complete chunk. Nothing raises for damaged content: the iterator's ``report``
    (:class:`ReadReport`) says how many messages were read, whether the file was complete, and
    what stopped the reader.
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Message, Metadata, Schema, Statistics
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from .. import __version__
from ..errors import MessageError, RecordingError
from . import keys as k
from . import messages as m
from . import signing

try:  # the registry's names, when this mcap version has them
    # (optional: names of newer mcap versions)
    from mcap.well_known import MessageEncoding, SchemaEncoding

    MSGPACK_ENCODING = MessageEncoding.MessagePack
    JSONSCHEMA_ENCODING = SchemaEncoding.JSONSchema
except (ImportError, AttributeError):  # pragma: no cover - older mcap
    MSGPACK_ENCODING = "msgpack"
    JSONSCHEMA_ENCODING = "jsonschema"

try:
    from zstandard import ZstdError  # (optional: mcap's compression)
except ImportError:  # pragma: no cover - mcap depends on zstandard

    class ZstdError(Exception):  # type: ignore[no-redef]
        pass


__all__ = [
    "MSGPACK_ENCODING",
    "JSONSCHEMA_ENCODING",
    "INVALID_TOPIC",
    "INVALID_SCHEMA",
    "RECORDING_METADATA",
    "RecordingWriter",
    "RotatingRecorder",
    "RecordedMessage",
    "DecodedMessage",
    "ReadReport",
    "RecordingIterator",
    "read_messages",
    "read_decoded",
    "scan",
    "encode_invalid",
    "decode_invalid",
    "next_free_path",
]

INVALID_TOPIC = "/_invalid"
"""Topic of samples that failed validation. Not a Zenoh key (keys never start with ``/``), so
no publisher can write to it; each message wraps the original key, the reason and the bytes."""

INVALID_SCHEMA = "tubempc.InvalidSample"
RECORDING_METADATA = "tubempc.recording"
"""Name of the metadata record written at start (writer, schema version, flush interval)."""

MAX_INVALID_PAYLOAD = 64 * 1024
"""At most this many bytes of an invalid payload are kept in the recording."""

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

_INVALID_SCHEMA_JSON = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": INVALID_SCHEMA,
    "description": "A sample that failed validation, kept for forensics.",
    "type": "object",
    "properties": {
        "_t": {"const": INVALID_SCHEMA},
        "_v": {"const": m.SCHEMA_VERSION},
        "key": {"type": "string", "description": "the Zenoh key it arrived on"},
        "reason": {"type": "string", "description": "why it was refused"},
        "size": {"type": "integer", "minimum": 0, "description": "original size [bytes]"},
        "payload": {"description": f"the first {MAX_INVALID_PAYLOAD} bytes (msgpack bin)"},
    },
    "required": ["_t", "_v", "key", "reason", "size", "payload"],
}


def encode_invalid(key: str, reason: str, payload: bytes) -> bytes:
    """The msgpack record stored on :data:`INVALID_TOPIC` for a refused sample."""
    return msgpack.packb(
        {
            "_t": INVALID_SCHEMA,
            "_v": m.SCHEMA_VERSION,
            "key": str(key)[:1024],
            "reason": str(reason)[:1024],
            "size": len(payload),
            "payload": bytes(payload[:MAX_INVALID_PAYLOAD]),
        },
        use_bin_type=True,
    )


def decode_invalid(data: bytes) -> dict:
    """Read back a record written by :func:`encode_invalid`."""
    try:
        obj = msgpack.unpackb(data, raw=False)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise MessageError(f"not an invalid-sample record: {exc}", field="payload") from exc
    if not isinstance(obj, dict) or obj.get("_t") != INVALID_SCHEMA:
        raise MessageError("not an invalid-sample record", field="_t")
    return obj


def next_free_path(path: str | os.PathLike, index: int = 1) -> Path:
    """``<stem>-NNNN<suffix>`` beside ``path`` with the smallest ``NNNN >= index`` not taken."""
    path = Path(path)
    suffix = path.suffix or ".mcap"
    for i in range(index, 10_000):
        candidate = path.with_name(f"{path.stem}-{i:04d}{suffix}")
        if not candidate.exists():
            return candidate
    raise RecordingError(f"no free file name for {path.name} (10,000 parts exist)")


def _flush_writer(writer: Writer, stream: Any, *, public: bool = True) -> None:
    """Close the chunk in progress and hand every byte written so far to the OS.

    mcap >= 1.3 has ``Writer.flush()`` (finish the chunk, write, flush the stream). Older
    versions only have the name-mangled private ``__finalize_chunk``; that fallback lives here
    and only here, and is tested.
    """
    if public and hasattr(writer, "flush"):
        writer.flush()
        return
    finalize = getattr(writer, "_Writer__finalize_chunk", None)
    if finalize is None:  # pragma: no cover - neither API: fail loudly, not silently lossy
        raise RecordingError("this mcap version offers no way to flush a chunk")
    finalize()
    stream.flush()


class RecordingWriter:
    """One MCAP file: header and metadata, channels registered on first use, bounded loss.

    Parameters
    ----------
    path : the file to create. It must not exist unless ``overwrite=True``.
    chunk_size : bytes of uncompressed records after which a chunk is closed anyway.
    compression : "zstd" | "lz4" | "none".
    flush_interval_s : close the open chunk and write it to the OS at least this often
        (checked on each :meth:`write` and :meth:`maybe_flush`); ``None`` disables.
    flush_every_messages : also flush after this many messages; ``None`` disables.
    fsync : also ``os.fsync`` on each flush (survives power loss, not just a process kill).
    metadata : extra ``str → str`` entries of the :data:`RECORDING_METADATA` record.
    signing_key : sign the file (:mod:`tubempc.wire.signing`): a chained HMAC over every
        record, a signature record after each flush; ``None``: unsigned.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        flush_interval_s: float | None = 0.5,
        flush_every_messages: int | None = None,
        fsync: bool = False,
        metadata: Mapping[str, str] | None = None,
        overwrite: bool = False,
        signing_key: bytes | None = None,
    ):
        if compression not in _COMPRESSION:
            raise RecordingError(f"compression must be one of {sorted(_COMPRESSION)}")
        if chunk_size < 1:
            raise RecordingError("chunk_size must be positive")
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise RecordingError("flush_interval_s must be positive or None")
        if flush_every_messages is not None and flush_every_messages < 1:
            raise RecordingError("flush_every_messages must be positive or None")
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self.flush_interval_s = flush_interval_s
        self.flush_every_messages = flush_every_messages
        self.fsync = fsync
        self.overwrite = overwrite
        self._metadata = {str(a): str(b) for a, b in (metadata or {}).items()}
        self._signer = signing.Signer(signing_key) if signing_key is not None else None
        self._schema_of: dict[int, str] = {}  # channel id -> schema name (what is signed)
        self._stream: Any = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict = {}  # topic, or (topic, schema) -> channel id
        self._finished = False
        self._unflushed = 0
        self._last_flush = 0.0
        self.started_at = 0.0
        self.messages_written = 0
        self.flushes = 0
        self.channel_counts: Counter[str] = Counter()

    # lifecycle -----------------------------------------------------------------------------
    def __enter__(self) -> RecordingWriter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    @property
    def started(self) -> bool:
        return self._writer is not None

    @property
    def finished(self) -> bool:
        return self._finished

    def start(self) -> None:
        """Create the file, write the header and the metadata record, and flush them."""
        if self._writer is not None or self._finished:
            raise RecordingError(f"{self.path.name}: already started")
        # the owner's alone (0600), never through a symbolic link of someone else's making
        flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
        flags |= os.O_TRUNC if self.overwrite else os.O_EXCL
        try:
            self._stream = os.fdopen(os.open(self.path, flags, 0o600), "wb")
        except OSError as exc:
            raise RecordingError(f"cannot create {self.path}: {exc}") from exc
        self._writer = Writer(
            self._stream, chunk_size=self.chunk_size, compression=_COMPRESSION[self.compression]
        )
        self._writer.start(profile="", library=f"tubempc/{__version__} {LIBRARY_IDENTIFIER}")
        self.started_at = time.monotonic()
        meta = {
            "writer": f"tubempc.recording/{__version__}",
            "schema_version": str(m.SCHEMA_VERSION),
            "message_encoding": MSGPACK_ENCODING,
            "flush_interval_s": ""
            if self.flush_interval_s is None
            else repr(self.flush_interval_s),
            "flush_every_messages": str(self.flush_every_messages or ""),
            "created_ns": str(time.time_ns()),
            **self._metadata,
        }
        if self._signer is not None:
            meta[signing.KEY_ID_FIELD] = self._signer.key_id
        self.add_metadata(RECORDING_METADATA, meta)

    def finish(self) -> None:
        """Write the summary and footer and close the file. Safe to call more than once."""
        if self._finished:
            return
        if self._writer is not None and self._signer is not None and self._signer.pending:
            self.flush()  # the last records' signature
        self._finished = True
        if self._stream is None:
            return
        try:
            if self._writer is not None:
                self._writer.finish()
            self._stream.flush()
            if self.fsync:
                os.fsync(self._stream.fileno())
        finally:
            self._stream.close()

    # writing -------------------------------------------------------------------------------
    def _require_open(self) -> Writer:
        if self._writer is None or self._finished:
            raise RecordingError(f"{self.path.name}: not open for writing")
        return self._writer

    def _schema_id(self, name: str) -> int:
        if name not in self._schemas:
            if name == INVALID_SCHEMA:
                schema = _INVALID_SCHEMA_JSON
            else:
                schema = m.schema_json(m.MESSAGE_TYPES[name])
            data = json.dumps(schema, sort_keys=True).encode()
            self._schemas[name] = self._require_open().register_schema(
                name, JSONSCHEMA_ENCODING, data
            )
        return self._schemas[name]

    def channel_id(
        self,
        topic: str,
        schema: str | None = None,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """The id of the channel for ``topic``, registering it (and its schema) on first use.

        ``schema`` is a schema name (a key of :data:`tubempc.wire.messages.MESSAGE_TYPES`, or
        :data:`INVALID_SCHEMA`); by default it is inferred from the topic
        (:func:`tubempc.wire.keys.message_type_for_key`), and a topic with no known type gets
        schema id 0 (no schema).
        """
        key = topic if schema is None else (topic, schema)
        if key in self._channels:
            return self._channels[key]
        writer = self._require_open()
        if schema is None:
            if topic == INVALID_TOPIC:
                schema = INVALID_SCHEMA
            else:
                try:
                    cls = k.message_type_for_key(topic)
                except MessageError:
                    cls = None
                schema = cls.SCHEMA if cls is not None else ""
        # one channel per (topic, schema): a per-agent key carries the robot's or the
        # generic messages (tubempc.wire.keys.message_types_for_key)
        resolved = (topic, schema)
        if resolved not in self._channels:
            schema_id = self._schema_id(schema) if schema else 0
            meta = {str(a): str(b) for a, b in (metadata or {}).items()}
            self._channels[resolved] = writer.register_channel(
                topic, MSGPACK_ENCODING, schema_id, meta
            )
            self._schema_of[self._channels[resolved]] = schema
        self._channels[key] = self._channels[resolved]
        return self._channels[key]

    def write(
        self,
        topic: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
        *,
        schema: str | None = None,
    ) -> None:
        """Append one message. Times in integer ns (``publish_time_ns`` defaults to the log
        time); ``sequence`` is stored modulo 2**32 (MCAP's field is uint32)."""
        writer = self._writer
        if writer is None or self._finished:
            writer = self._require_open()  # raises
        channel = self._channels.get(topic if schema is None else (topic, schema))
        if channel is None:
            channel = self.channel_id(topic, schema)
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise RecordingError("times must be >= 0 ns")
        data = data if type(data) is bytes else bytes(data)
        sequence = int(sequence) & 0xFFFFFFFF
        writer.add_message(channel_id=channel, log_time=log_time_ns, data=data,
                           publish_time=publish_time_ns, sequence=sequence)  # fmt: skip
        if self._signer is not None:
            self._signer.message(topic, self._schema_of[channel], log_time_ns, publish_time_ns,
                                 sequence, data)  # fmt: skip
        self.messages_written += 1
        self.channel_counts[topic] += 1
        self._unflushed += 1
        self.maybe_flush()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (``str → str``), flushed at once."""
        writer = self._require_open()
        data = {str(a): str(b) for a, b in data.items()}
        if self._signer is not None:  # in the file after the records before it, as signed
            _flush_writer(writer, self._stream)
            self._signer.metadata(name, data)
        writer.add_metadata(name, data)
        self.flush()

    def maybe_flush(self, now: float | None = None) -> bool:
        """Flush if the interval or message count is due; call it when idle too."""
        if self._unflushed == 0 or self._writer is None or self._finished:
            return False
        now = time.monotonic() if now is None else now
        due = (
            self.flush_every_messages is not None and self._unflushed >= self.flush_every_messages
        ) or (self.flush_interval_s is not None and now - self._last_flush >= self.flush_interval_s)
        if due:
            self.flush()
        return due

    def flush(self) -> None:
        """Close the open chunk and write everything to the OS (``fsync`` if configured);
        a signed file's signature of the records so far follows them."""
        writer = self._require_open()
        _flush_writer(writer, self._stream)
        if self._signer is not None and self._signer.pending:
            writer.add_metadata(signing.SIGNATURE, self._signer.signature())
            self._stream.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._unflushed = 0
        self._last_flush = time.monotonic()
        self.flushes += 1

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far (the current chunk excluded until it is flushed)."""
        if self._stream is None or self._stream.closed:
            return self.path.stat().st_size if self.path.exists() else 0
        return self._stream.tell()

    @property
    def age_s(self) -> float:
        return time.monotonic() - self.started_at if self.started else 0.0


class RotatingRecorder:
    """A recording split into parts by size or age, each part a complete MCAP file.

    With neither ``rotate_bytes`` nor ``rotate_seconds`` the recording is the single file
    ``path`` (or ``<stem>-NNNN.mcap`` if ``path`` already exists: a restarted recorder never
    overwrites a file). With rotation the parts are ``<stem>-0001.mcap``, ``<stem>-0002.mcap``,
    ... (again skipping names that exist). Every part carries the metadata given here and by
    :meth:`add_metadata`, and registers its channels afresh, so each part reads on its own.
    Other keyword arguments go to :class:`RecordingWriter`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        rotate_bytes: int | None = None,
        rotate_seconds: float | None = None,
        metadata: Mapping[str, str] | None = None,
        **writer_kwargs: Any,
    ):
        if rotate_bytes is not None and rotate_bytes < 1:
            raise RecordingError("rotate_bytes must be positive or None")
        if rotate_seconds is not None and not rotate_seconds > 0:
            raise RecordingError("rotate_seconds must be positive or None")
        self.base = Path(path)
        self.rotate_bytes = rotate_bytes
        self.rotate_seconds = rotate_seconds
        self._metadata = dict(metadata or {})
        self._writer_kwargs = writer_kwargs
        self._sticky: list[tuple[str, dict[str, str]]] = []
        self._current: RecordingWriter | None = None
        self._index = 0
        self.paths: list[Path] = []
        self.messages_written = 0
        self.channel_counts: Counter[str] = Counter()

    def __enter__(self) -> RotatingRecorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    @property
    def current(self) -> RecordingWriter:
        if self._current is None:
            raise RecordingError("recorder not started")
        return self._current

    def _next_path(self) -> Path:
        rotating = self.rotate_bytes is not None or self.rotate_seconds is not None
        if not self.paths and not rotating and not self.base.exists():
            return self.base
        path = next_free_path(self.base, self._index + 1)
        self._index = int(path.stem.rsplit("-", 1)[1])
        return path

    def start(self) -> None:
        path = self._next_path()
        meta = dict(self._metadata, part=str(len(self.paths) + 1))
        if self.paths:
            meta["previous_part"] = self.paths[-1].name
        writer = RecordingWriter(path, metadata=meta, **self._writer_kwargs)
        writer.start()
        for name, data in self._sticky:
            writer.add_metadata(name, data)
        self._current = writer
        self.paths.append(path)

    def finish(self) -> None:
        if self._current is not None:
            self._current.finish()

    def rotate(self) -> None:
        """Finish the current part and start the next one."""
        self.current.finish()
        self.start()

    def _rotate_if_due(self) -> None:
        cur = self.current
        if (self.rotate_bytes is not None and cur.bytes_written >= self.rotate_bytes) or (
            self.rotate_seconds is not None and cur.age_s >= self.rotate_seconds
        ):
            self.rotate()

    def write(
        self,
        topic: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
        *,
        schema: str | None = None,
    ) -> None:
        """As :meth:`RecordingWriter.write`, then rotate if the part is full or old."""
        current = self._current
        if current is None:
            current = self.current  # raises
        current.write(topic, data, log_time_ns, publish_time_ns, sequence, schema=schema)
        self.messages_written += 1
        self.channel_counts[topic] += 1
        if self.rotate_bytes is not None or self.rotate_seconds is not None:
            self._rotate_if_due()

    def add_metadata(self, name: str, data: Mapping[str, str], *, sticky: bool = True) -> None:
        """Write a metadata record now and (if ``sticky``) into every later part."""
        data = {str(a): str(b) for a, b in data.items()}
        self.current.add_metadata(name, data)
        if sticky:
            self._sticky.append((name, data))

    def maybe_flush(self) -> bool:
        """Flush and rotate by time when idle."""
        flushed = self.current.maybe_flush()
        if self.rotate_seconds is not None and self.current.messages_written:
            self._rotate_if_due()
        return flushed

    def flush(self) -> None:
        self.current.flush()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


class RecordedMessage(NamedTuple):
    """One message as stored: topic, log time [ns], publish time [ns], payload bytes."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


class DecodedMessage(NamedTuple):
    """One message decoded with :func:`tubempc.wire.messages.decode`."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: m.Message


@dataclasses.dataclass
class ReadReport:
    """What reading a recording found. Filled while iterating; final once exhausted.

    complete : the footer was reached and the message count matches the file's statistics.
    messages : messages read (including invalid-sample records). channels : topic → count.
    error : what stopped the reader early (``None`` if nothing did).
    file_bytes : size of the file; good_bytes : offset just after the last record read intact.
    flush_interval_s : the writer's flush interval, from its metadata (``None`` if unknown);
        for an incomplete file, the messages lost after ``last_log_time_ns`` span at most this.
    expected_messages : the message count in the file's statistics (complete files only).
    invalid : records on :data:`INVALID_TOPIC`. decode_errors : payloads that failed
        :func:`tubempc.wire.messages.decode` (:func:`read_decoded` only). orphans : messages on an
        unknown channel.
    signature : what the file's signatures say (:class:`tubempc.wire.signing.Verification`
        as a dict: ``status`` verified / tampered / unsigned / unchecked, ``text``, ...),
        checked with the reader's ``key``.
    """

    path: str
    complete: bool = False
    messages: int = 0
    channels: dict[str, int] = dataclasses.field(default_factory=dict)
    error: str | None = None
    file_bytes: int = 0
    good_bytes: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    flush_interval_s: float | None = None
    expected_messages: int | None = None
    invalid: int = 0
    decode_errors: int = 0
    orphans: int = 0
    signature: dict = dataclasses.field(default_factory=lambda: signing.Verification().to_dict())

    @property
    def trailing_bytes(self) -> int:
        """Bytes after the last intact record (a partly written chunk, or the summary)."""
        return max(0, self.file_bytes - self.good_bytes)

    @property
    def loss_bound_s(self) -> float | None:
        """Upper bound of the recording time lost at the end: 0 for a complete file."""
        return 0.0 if self.complete else self.flush_interval_s

    def summary(self) -> str:
        """One line for a person."""
        state = "complete" if self.complete else "INCOMPLETE"
        text = f"{Path(self.path).name}: {state}, {self.messages} messages"
        text += f" on {len(self.channels)} channels"
        if not self.complete:
            text += f"; {self.trailing_bytes} trailing bytes unreadable"
            if self.flush_interval_s is not None:
                text += f"; loss at the end at most {self.flush_interval_s} s of messages"
            if self.error:
                text += f" ({self.error})"
        return text

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["trailing_bytes"] = self.trailing_bytes
        out["loss_bound_s"] = self.loss_bound_s
        return out


# Everything a damaged or truncated file can make the mcap stream reader raise.
_READ_ERRORS = (
    McapError,  # EndOfFile, InvalidMagic, RecordLengthLimitExceeded, unsupported compression
    ValueError,  # CRC mismatch, bad UTF-8, bad enum values
    struct.error,
    EOFError,
    OSError,
    RuntimeError,  # lz4 frame errors
    IndexError,
    KeyError,
    MemoryError,  # a damaged length inside a record (a chunk's data length): read() refuses it
    OverflowError,  # a damaged length of 2**63 or more: read() cannot even take it
    ZstdError,
)


def _describe(exc: BaseException) -> str:
    """A one-line reason for a read that stopped early."""
    if isinstance(exc, (EndOfFile, struct.error, RecordLengthLimitExceeded)):
        return "truncated: the last record runs past the end of the file"
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class RecordingIterator:
    """Iterate over a recording's messages; ``report`` holds the :class:`ReadReport`.

    The file is read linearly with ``mcap.stream_reader.StreamReader`` (what
    ``NonSeekingReader.iter_messages(log_time_order=False)`` uses), so finished, unfinished
    and truncated files take the same path: a chunk is read whole before its messages are
    yielded, hence only complete chunks are ever returned. Messages come in file order (the
    recorder writes in receive order, which is log-time order). Iterating twice re-reads.
    """

    def __init__(self, path: str | os.PathLike, *, decode: bool = False,
                 key: bytes | None = None):  # fmt: skip
        self.path = Path(path)
        self.decode = decode
        self.key = key
        if not self.path.is_file():
            raise RecordingError(f"no recording at {self.path}")
        self.report = ReadReport(path=str(self.path))

    def __iter__(self) -> Iterator[Any]:
        report = self.report = ReadReport(path=str(self.path))
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"cannot read {self.path}: {exc}") from exc
        with f:
            report.file_bytes = os.fstat(f.fileno()).st_size
            reader = StreamReader(
                f, validate_crcs=True, record_size_limit=max(1, report.file_bytes)
            )
            records = reader.records
            schemas: dict[int, Schema] = {}
            channels: dict[int, Channel] = {}
            counts: Counter[str] = Counter()
            footer = False
            stats: Statistics | None = None
            verifier = signing.Verifier(self.key)
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except _READ_ERRORS as exc:
                    at_boundary = f.tell() == report.file_bytes == report.good_bytes
                    report.error = (
                        "file ends before its footer (the writer did not finish)"
                        if at_boundary and isinstance(exc, EndOfFile)
                        else _describe(exc)
                    )
                    break
                report.good_bytes = f.tell()
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    self._metadata(record)
                    if record.name == signing.SIGNATURE:
                        verifier.signature(record.metadata)
                    else:
                        verifier.metadata(record.name, record.metadata)
                elif isinstance(record, Statistics):
                    stats = record
                elif isinstance(record, Footer):
                    footer = True
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    schema = schemas.get(channel.schema_id) if channel is not None else None
                    verifier.message(channel.topic if channel else "",
                                     schema.name if schema else "", record.log_time,
                                     record.publish_time, record.sequence, record.data)
                    if channel is None:
                        report.orphans += 1
                        continue
                    item = self._item(channel, record)
                    counts[channel.topic] += 1
                    report.messages += 1
                    report.channels = dict(counts)
                    if report.first_log_time_ns is None:
                        report.first_log_time_ns = record.log_time
                    report.last_log_time_ns = max(report.last_log_time_ns or 0, record.log_time)
                    if item is not None:
                        yield item
            report.signature = verifier.result().to_dict()
            if footer and report.error is None:
                report.good_bytes = report.file_bytes
                if stats is not None:
                    report.expected_messages = stats.message_count
                    if stats.message_count != report.messages + report.orphans:
                        report.error = (
                            f"statistics list {stats.message_count} messages, "
                            f"{report.messages} were read"
                        )
                report.complete = report.error is None
            elif report.error is None:
                report.error = "file ends before its footer"

    def _metadata(self, record: Metadata) -> None:
        self.report.metadata[record.name] = dict(record.metadata)
        if record.name == RECORDING_METADATA:
            value = record.metadata.get("flush_interval_s", "")
            try:
                self.report.flush_interval_s = float(value) if value else None
            except ValueError:
                self.report.flush_interval_s = None

    def _item(self, channel: Channel, record: Message) -> Any:
        if channel.topic == INVALID_TOPIC:
            self.report.invalid += 1
            if self.decode:
                return None
        if not self.decode:
            return RecordedMessage(channel.topic, record.log_time, record.publish_time, record.data)
        try:
            msg = m.decode(record.data)
        except MessageError:
            self.report.decode_errors += 1
            return None
        return DecodedMessage(channel.topic, record.log_time, record.publish_time, msg)


def read_messages(path: str | os.PathLike, key: bytes | None = None) -> RecordingIterator:
    """Iterate over ``(topic, log_time_ns, publish_time_ns, data)`` of a recording.

    Works on finished, unfinished and truncated files; the returned iterator's ``report`` is
    final once the iteration ends (its ``signature`` checked with ``key``). Raises
    :class:`RecordingError` only if there is no file.
    """
    return RecordingIterator(path, key=key)


def read_decoded(path: str | os.PathLike, key: bytes | None = None) -> RecordingIterator:
    """Like :func:`read_messages`, yielding :class:`DecodedMessage` with the payload decoded.

    Invalid-sample records and payloads that fail to decode are skipped and counted in the
    report (``invalid``, ``decode_errors``).
    """
    return RecordingIterator(path, decode=True, key=key)


def scan(path: str | os.PathLike, key: bytes | None = None) -> ReadReport:
    """Read a whole recording and return only its :class:`ReadReport` (its ``signature``
    checked with ``key``)."""
    it = RecordingIterator(path, key=key)
    for _ in it:
        pass
    return it.report
