"""The recorder service: everything on ``tubempc/**`` into MCAP, without ever slowing the bus.

Recipe
    1. The Zenoh callback only enqueues ``(key, payload bytes, Zenoh time in ns, receive ns)``
       into a queue bounded in messages, in bytes (``queue_max_bytes``) and in bytes per key
       (``key_max_bytes``): a sample that would overflow a bound is dropped and counted, per
       key (``dropped_per_key``), so a flood of large payloads on one key neither grows the
       recorder's memory past its bound nor crowds out the other keys.
    2. A writer thread validates each payload (:func:`tubempc.wire.messages.decode` with the type
       its key implies, and the robot/service in the payload must match the key) and
       writes it with :class:`tubempc.wire.recording.RotatingRecorder`: one channel per key,
       message encoding ``msgpack``, log time = receive time, publish time = the Zenoh
       timestamp if the sample has one, else the payload's ``stamp_ns``. A refused sample is
       kept on the ``/_invalid`` channel (its key, the reason, its first 64 KiB) and counted.
    3. The open chunk is flushed to the OS every ``flush_interval_s``: a SIGKILL loses at most
       that much. SIGINT/SIGTERM (or ``stop_event``) drain the queue and finish the file; the
       counts go to an ``Event`` on ``tubempc/events/<service>`` and to ``<stem>.stats.json``
       beside the first file.

:func:`main` takes a ``zenoh.Config`` and keyword arguments; the ``tubempc`` CLI parses its
command line with :func:`add_arguments` / :func:`from_args`. ``python -m services.recorder`` is
a minimal stand-alone entry point.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import queue
import sys
import threading
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

from services import bus
from services.common import (
    EventLog,
    Heartbeat,
    add_zenoh_arguments,
    config_from_args,
    declare_ready,
)
from tubempc.errors import MessageError, RecordingError
from tubempc.loop.intake import KEY_MAX_BYTES, KEYS_MAX, QUEUE_MAX_BYTES, Intake, SequenceGaps
from tubempc.wire import keys, signing
from tubempc.wire import messages as m
from tubempc.wire import recording as rec

__all__ = ["RecorderOptions", "RecorderStats", "main", "add_arguments", "from_args",
           "stats_path_for"]

SERVICE = "recorder"
_STOP = object()


@dataclasses.dataclass
class RecorderStats:
    """What one recorder run saw. ``received`` = samples the callback got; ``dropped`` = lost
    to a full queue; ``written`` = messages in the files (valid + invalid + own events);
    ``seq_gaps`` = missing sequence numbers per key (lost before reaching the recorder);
    ``seq_regressions`` = duplicated or reordered samples; ``dropped_per_key`` = the drops of
    each key (the first :data:`DROP_KEYS_MAX` keys by name, any further ones under ``"*"``);
    ``queue_max_bytes`` / ``key_max_bytes`` = the byte bounds of the queue, in all and per
    key; ``queued_bytes_max`` = the most bytes it held at once; ``keys_max`` = the keys it
    admits samples of, ``dropped_new_keys`` = the samples of keys beyond them (made-up keys
    of a flood)."""

    paths: list[str]
    received: int = 0
    dropped: int = 0
    deletes: int = 0
    written: int = 0
    invalid: int = 0
    channels: dict[str, int] = dataclasses.field(default_factory=dict)
    seq_gaps: dict[str, int] = dataclasses.field(default_factory=dict)
    seq_regressions: int = 0
    run_info_conflicts: int = 0
    started_ns: int = 0
    stopped_ns: int = 0
    flush_interval_s: float = 0.0
    queue_max: int = 0
    queue_max_bytes: int = 0
    key_max_bytes: int = 0
    queued_bytes_max: int = 0
    keys_max: int = 0
    dropped_new_keys: int = 0
    dropped_per_key: dict[str, int] = dataclasses.field(default_factory=dict)
    clean: bool = False
    error: str | None = None

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)


def stats_path_for(recording: str | os.PathLike) -> Path:
    """``run.mcap`` → ``run.stats.json``."""
    path = Path(recording)
    return path.with_name(f"{path.stem}.stats.json")


_KEY_CACHE_MAX = 1 << 16
"""Keys parsed once and kept (a fleet has a few keys per robot); any further ones every time."""


class _KeyInfo:
    """What a concrete key implies (:func:`_key_info`)."""

    __slots__ = ("classes", "kind", "owner")

    def __init__(self, key: str):
        self.classes = keys.message_types_for_key(key)  # MessageError for a foreign key
        self.kind = keys.kind_of(key)
        self.owner: str | None = None
        if self.kind in keys.ROBOT_KINDS:
            self.owner = keys.robot_of(key)
        elif self.kind in ("events", "beat"):
            self.owner = keys.service_of(key)


_KEYS: dict[str, _KeyInfo] = {}


def _key_info(key: str) -> _KeyInfo:
    """The parsed key; raises MessageError for a key outside tubempc's. Parsed once per key
    (for the first ``_KEY_CACHE_MAX`` valid keys; any further ones every time)."""
    info = _KEYS.get(key)
    if info is None:
        info = _KeyInfo(key)
        if len(_KEYS) < _KEY_CACHE_MAX:
            _KEYS[key] = info
    return info


class _Writer(threading.Thread):
    """Drains the queue into the recording; flushes on time when idle."""

    def __init__(
        self, intake: Intake, recorder: rec.RotatingRecorder, tick_s: float, beat=None
    ):
        super().__init__(name="recorder-writer", daemon=True)
        self.beat = beat  # the service's heartbeat, beaten from this loop (the one that works)
        self.intake = intake
        self.recorder = recorder
        self.tick_s = tick_s
        self.invalid = 0
        self.seqs = SequenceGaps()  # per key
        self.error: BaseException | None = None
        self.consumed_stop = False
        """True once the stop sentinel was taken: the queue was drained to the end."""
        self._design_hash: str | None = None
        self._run_info_seen: m.RunInfo | None = None
        self.run_info_conflicts = 0
        """RunInfos other than the first (a second announcement is an event, never a
        replacement: the metadata keeps the first; the analysis takes the one the plant's
        states name)."""

    def run(self) -> None:
        try:
            while True:
                if self.beat is not None:
                    self.beat()
                try:
                    item = self.intake.queue.get(timeout=self.tick_s)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    self.consumed_stop = True
                    return
                if item is None:
                    self.recorder.maybe_flush()  # (each write checks the flush itself)
                    continue
                if len(item) == 5:  # offered to the bounded queue: its bytes are free again
                    self.intake.done(item)
                    item = item[:4]
                try:
                    self.process(*item)
                except Exception as exc:  # noqa: BLE001 - one bad sample must not stop us
                    self._refuse(item, exc)
        except Exception as exc:  # noqa: BLE001 - disk full, file gone...: the writer stops
            self.error = exc

    def _refuse(self, item: Any, exc: Exception) -> None:
        """Count ``item`` as invalid and keep it on the invalid channel. Raises only if that
        write fails too (then the recording itself is broken)."""
        self.invalid += 1
        key, payload, recv_ns = "?", b"", time.time_ns()
        try:
            key, payload, _, recv_ns = item
            key, payload, recv_ns = str(key), bytes(payload), int(recv_ns)
        except Exception:  # noqa: BLE001 - keep whatever could be read
            pass
        reason = exc if isinstance(exc, MessageError) else f"{type(exc).__name__}: {exc}"
        self.recorder.write(
            rec.INVALID_TOPIC,
            rec.encode_invalid(key, str(reason), payload),
            recv_ns,
            recv_ns,
            self.invalid,
        )

    def process(self, key: str, payload: bytes, ts_ns: int | None, recv_ns: int) -> None:
        """Validate and write one sample (``ts_ns``: its Zenoh timestamp, or None)."""
        try:
            msg = self._validate(key, payload)
        except MessageError as exc:
            self.invalid += 1
            self.recorder.write(
                rec.INVALID_TOPIC,
                rec.encode_invalid(key, str(exc), payload),
                recv_ns,
                ts_ns if ts_ns is not None else recv_ns,
                self.invalid,
            )
            return
        self.seqs.observe(key, msg.seq)
        publish_ns = ts_ns if ts_ns is not None else msg.stamp_ns
        self.recorder.write(key, payload, recv_ns, publish_ns, msg.seq, schema=msg.SCHEMA)
        if isinstance(msg, m.RunInfo) and self._run_info_seen is not None:
            if msg != self._run_info_seen:
                self.run_info_conflicts += 1
        elif isinstance(msg, m.RunInfo):
            self._run_info_seen = msg
            self.recorder.add_metadata(
                "tubempc.run_info",
                {
                    "scenario": json.dumps(msg.scenario, sort_keys=True),
                    "robots": json.dumps(list(msg.robots)),
                    "clock": msg.clock,
                },
            )
        elif isinstance(msg, m.DesignInfo) and msg.design_hash != self._design_hash:
            self._design_hash = msg.design_hash
            self.recorder.add_metadata(
                "tubempc.design_info",
                {
                    "design_hash": msg.design_hash,
                    "problem_hash": msg.problem_hash,
                    "schema_version": str(msg.schema_version),
                    "path": msg.path,
                    "n_facets": str(msg.n_facets),
                },
            )

    @staticmethod
    def _validate(key: str, payload: bytes) -> m.Message:
        """Raise :class:`MessageError` unless ``payload`` is a valid message of the type ``key``
        implies, from the robot/service it names; returns the decoded message."""
        info = _key_info(key)
        if not info.classes:
            raise MessageError("no message is published on this key", field="key")
        msg = m.decode(payload, expected_type=info.classes[0] if len(info.classes) == 1 else None,
                       arrays=False)  # (validated, written as received: no array is read)
        if type(msg) not in info.classes:
            raise MessageError(f"{msg.SCHEMA} is not published on this key", field="_t")
        if info.kind in keys.ROBOT_KINDS and msg.robot != info.owner:
            raise MessageError(f"robot {msg.robot!r} published on {key!r}", field="robot")
        if info.kind in ("events", "beat") and msg.service != info.owner:
            raise MessageError(f"service {msg.service!r} published on {key!r}", field="service")
        return msg


@dataclasses.dataclass
class RecorderOptions:
    """How :func:`main` records (each field as the ``tubempc recorder`` option of the same
    name says): the parts' rotation, the flush interval, the intake's bounds (samples,
    bytes in all and per key, keys), what it subscribes to, its service name, the MCAP
    compression and chunk size, the GIL switch interval while recording, the signing key.

    ``switch_interval_s`` shortens the interpreter's GIL switch interval while recording
    (restored on return), so the Zenoh callback thread is not kept waiting ~5 ms behind the
    writer thread; with the default, bursts into the recorder overflowed the router's queue.
    ``signing_key``: sign every part (:mod:`tubempc.wire.signing`)."""

    rotate_bytes: int | None = None
    rotate_seconds: float | None = None
    flush_interval_s: float = 0.5
    queue_max: int = 100_000
    queue_max_bytes: int = QUEUE_MAX_BYTES
    key_max_bytes: int = KEY_MAX_BYTES
    keys_max: int = KEYS_MAX
    key_expr: str = keys.ALL
    service: str = SERVICE
    compression: str = "zstd"
    chunk_size: int = 256 * 1024
    switch_interval_s: float | None = 0.0002
    signing_key: bytes | None = None


def main(conf, out_path: str | os.PathLike, opts: RecorderOptions | None = None, *,
         stop_event: threading.Event | None = None, ready_event: threading.Event | None = None,
         **options) -> RecorderStats:  # fmt: skip
    """Record ``opts.key_expr`` until ``stop_event`` is set (or SIGINT/SIGTERM if it is
    ``None``); ``opts`` (or its fields as keywords): :class:`RecorderOptions`.

    Writes ``out_path`` (or, if it exists or rotation is on, ``<stem>-NNNN.mcap`` parts, never
    overwriting), then ``<stem>.stats.json`` beside the first file. ``ready_event`` is set once
    the subscriber is declared. Returns the :class:`RecorderStats`; raises
    :class:`~tubempc.errors.RecordingError` if the file cannot be written.
    """
    opts = opts if opts is not None else RecorderOptions(**options)
    opts = dataclasses.replace(opts, service=m.check_name(opts.service, "service",
                                                          reserved=False))  # fmt: skip
    if Path(out_path).is_dir():
        raise RecordingError(
            f"--out {str(out_path)[:200]} is a directory: give the MCAP file to write, "
            "e.g. DIR/run.mcap"
        )
    previous_switch = sys.getswitchinterval()
    if opts.switch_interval_s is not None:
        sys.setswitchinterval(opts.switch_interval_s)
    try:
        return _record(conf, out_path, opts, stop_event, ready_event)
    finally:
        sys.setswitchinterval(previous_switch)


def _the_run_s_keys_kept(intake: Intake):
    """The subscriber's callback: ``intake``, with the run's own keys reserved
    (:func:`tubempc.wire.keys.run_keys`): its announcement's, the design's and the services'
    events from the start, and its agents' as soon as an announcement passes, before their
    first state — a flood of made-up keys heard first cannot keep the run out of its record."""
    intake.reserve(keys.run_keys())

    def on_sample(r: bus.Received) -> None:  # a Zenoh thread: never raises
        if r.key == keys.RUN_INFO:
            with suppress(MessageError):
                intake.reserve(keys.run_keys(m.decode(r.payload, m.RunInfo).robots, ()))
        intake(r)

    return on_sample


def _record(conf, out_path, opts: RecorderOptions, stop_event, ready_event) -> RecorderStats:
    """The recipe: subscribe into the bounded intake, open the recording, run the writer
    thread, report drops and conflicting announcements while it runs; at the end drain the
    queue, finish the file and write the counts."""
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)  # bind mounts start empty
        intake = Intake(opts.queue_max, opts.queue_max_bytes, opts.key_max_bytes, opts.keys_max)
        # Declared before the file is started: a key expression Zenoh refuses leaves no
        # unfinished MCAP behind. Samples wait in the queue until the writer runs.
        subscriber = bus.subscribe(session, opts.key_expr, _the_run_s_keys_kept(intake))
        try:
            recorder = _open_recording(out_path, opts)
        except BaseException:
            bus.close(subscriber)
            raise
        stats = RecorderStats(
            paths=[str(recorder.paths[0])], started_ns=time.time_ns(),
            flush_interval_s=opts.flush_interval_s, queue_max=opts.queue_max,
            queue_max_bytes=opts.queue_max_bytes, key_max_bytes=opts.key_max_bytes,
            keys_max=opts.keys_max,
        )  # fmt: skip
        heart = Heartbeat(session, opts.service)
        writer = _Writer(intake, recorder, tick_s=min(0.05, opts.flush_interval_s / 4),
                         beat=heart.beat)  # fmt: skip
        writer.start()
        log = EventLog(session, opts.service)
        token = None
        try:
            token = declare_ready(session, opts.service)
            log("started", f"recording {opts.key_expr} to {stats.paths[0]}")
            if ready_event is not None:
                ready_event.set()
            threading.Thread(target=_ask_run_info, args=(session, opts.key_expr, intake),
                             name="ask-run-info", daemon=True).start()  # fmt: skip
            reports = _Reports(log)
            while not stop.wait(0.2) and writer.is_alive():
                reports.check(writer, intake)
        finally:
            bus.close(subscriber)
            _drain(intake, writer, log, opts.service, stats)
            try:
                recorder.finish()
            finally:
                _close(recorder, writer, stats, log, token)
    if writer.error is not None:
        raise RecordingError(f"recorder failed: {writer.error}") from writer.error
    return stats


def _open_recording(out_path, opts: RecorderOptions) -> rec.RotatingRecorder:
    recorder = rec.RotatingRecorder(
        out_path, rotate_bytes=opts.rotate_bytes, rotate_seconds=opts.rotate_seconds,
        metadata={"service": opts.service, "key_expr": opts.key_expr},
        flush_interval_s=opts.flush_interval_s, compression=opts.compression,
        chunk_size=opts.chunk_size, signing_key=opts.signing_key,
    )  # fmt: skip
    recorder.start()
    return recorder


class _Reports:
    """The events of a running recorder: samples dropped (the worst keys), announcements
    other than the first."""

    def __init__(self, log: EventLog):
        self.log, self.drops, self.conflicts = log, 0, 0

    def check(self, writer: _Writer, intake: Intake) -> None:
        if writer.run_info_conflicts > self.conflicts:
            self.conflicts = writer.run_info_conflicts
            self.log("run_info_conflict",
                     f"{self.conflicts} run info(s) other than the first recorded")  # fmt: skip
        if intake.dropped > self.drops:
            n, self.drops = intake.dropped - self.drops, intake.dropped
            with intake._lock:
                worst = intake.dropped_per_key.most_common(3)
            self.log("dropped", json.dumps({"dropped": n, "total": self.drops,
                                            "keys": dict(worst)}))  # fmt: skip


def _drain(intake: Intake, writer: _Writer, log: EventLog, service: str,
           stats: RecorderStats) -> None:  # fmt: skip
    """The intake's counts into ``stats``; the writer given the queue's last samples, then
    the file's last record (the counts: the subscriber is gone), then stopped."""
    stats.received, stats.dropped = intake.received, intake.dropped
    stats.deletes = intake.deletes
    with intake._lock:
        stats.dropped_per_key = dict(intake.dropped_per_key)
        stats.queued_bytes_max = intake.queued_bytes_max
        stats.dropped_new_keys = intake.dropped_new_keys
    if writer.is_alive():
        counts = {"received": stats.received, "dropped": stats.dropped}
        last = log.make("stopping", json.dumps(counts, sort_keys=True))
        intake.queue.put((keys.events(service), m.encode(last), None, time.time_ns()))
        intake.queue.put(_STOP)
        writer.join(timeout=120.0)


def _close(recorder: rec.RotatingRecorder, writer: _Writer, stats: RecorderStats,
           log: EventLog, token) -> None:  # fmt: skip
    """What the files hold into ``stats``, the counts beside the first file, the last event
    published, the token withdrawn."""
    stats.stopped_ns = time.time_ns()
    stats.paths = [str(p) for p in recorder.paths]
    stats.written = recorder.messages_written
    stats.channels = dict(recorder.channel_counts)
    stats.invalid = writer.invalid
    stats.seq_gaps = dict(writer.seqs.gaps)
    stats.seq_regressions = writer.seqs.regressions
    stats.run_info_conflicts = writer.run_info_conflicts
    stats.error = None if writer.error is None else str(writer.error)
    stats.clean = writer.error is None and writer.consumed_stop and not writer.is_alive()
    _write_stats(stats)
    text = json.dumps({k: v for k, v in dataclasses.asdict(stats).items() if k != "channels"})
    try:
        log("stopped" if stats.clean else "error", text)
    finally:
        bus.close(token)


def _write_stats(stats: RecorderStats) -> None:
    path = stats_path_for(stats.paths[0])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(stats.to_json() + "\n")
    os.replace(tmp, path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The recorder's own options (not the Zenoh ones, which the CLI adds for every service)."""
    parser.add_argument("--out", required=True, help="MCAP file to write (never overwritten)")
    parser.add_argument(
        "--rotate-bytes", type=int, default=None, help="start a new part at N bytes"
    )
    parser.add_argument(
        "--rotate-seconds", type=float, default=None, help="start a new part after S seconds"
    )
    parser.add_argument(
        "--flush-interval", type=float, default=0.5, help="seconds between chunk flushes"
    )
    parser.add_argument("--queue-max", type=int, default=100_000, help="intake queue bound")
    parser.add_argument(
        "--queue-max-bytes",
        type=int,
        default=QUEUE_MAX_BYTES,
        help="intake queue bound in payload bytes (0: none)",
    )
    parser.add_argument(
        "--key-max-bytes",
        type=int,
        default=KEY_MAX_BYTES,
        help="intake queue bound in payload bytes per key (0: none)",
    )
    parser.add_argument(
        "--keys-max",
        type=int,
        default=KEYS_MAX,
        help=f"keys recorded at most (default {KEYS_MAX}: a few per robot of a large fleet); "
        "samples of further keys are dropped and counted (dropped_new_keys; 0: no bound)",
    )
    parser.add_argument("--key-expr", default=keys.ALL, help="what to record")
    parser.add_argument(
        "--signing-key",
        metavar="FILE",
        help="sign the recording with this key (64 hex digits; `tubempc demo` makes one per "
        "run in OUT/secrets/recording.key): `analyze --key` then says verified or tampered",
    )


def from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :func:`main` (besides ``conf``) from :func:`add_arguments`."""
    return {
        "out_path": args.out,
        "rotate_bytes": args.rotate_bytes,
        "rotate_seconds": args.rotate_seconds,
        "flush_interval_s": args.flush_interval,
        "queue_max": args.queue_max,
        "queue_max_bytes": args.queue_max_bytes,
        "key_max_bytes": args.key_max_bytes,
        "keys_max": args.keys_max,
        "key_expr": args.key_expr,
        "signing_key": signing.read_key(args.signing_key) if args.signing_key else None,
    }


RUN_INFO_ASK_S = 3.0
"""How long a starting recorder keeps asking the running plant about the run [s] (its
session's routes are not known at once: it asks every 0.3 s until an answer or this)."""


def _ask_run_info(session, key_expr: str, intake: Intake) -> None:
    """Record the run's announcement as the plant answers it now: a recorder that (re)starts
    after the plant did — a restart writes a new part — would otherwise hold no ``RunInfo``,
    and its part would be read as a run of nothing. Queued like a received sample (the same
    bounds; an answer is recorded as it came, as any put would be: the analysis takes the
    announcement whose nonce the plant's states carry). Nothing when no plant answers. On a
    thread of its own: it never delays the recording."""
    if not keys.matches(keys.RUN_INFO, key_expr):
        return
    deadline = time.monotonic() + RUN_INFO_ASK_S
    try:
        while time.monotonic() < deadline:
            answers = [r.payload for r in bus.ask(session, keys.RUN_INFO, timeout_s=0.5)
                       if r.payload is not None]  # fmt: skip
            for payload in answers:
                intake.offer(keys.RUN_INFO, len(payload), lambda p=payload: p, None,
                             time.time_ns())  # fmt: skip
            if answers:
                return
            time.sleep(0.3)
    except Exception:  # noqa: BLE001 - a convenience of a restart: never the recorder's end
        return


def _standalone(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.recorder", description=__doc__)
    add_arguments(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    conf = config_from_args(args)
    try:
        stats = main(conf, **from_args(args))
    except RecordingError as exc:
        print(f"recorder: {exc}", file=sys.stderr)
        return 1
    print(stats.to_json())
    return 0


if __name__ == "__main__":
    sys.exit(_standalone())
