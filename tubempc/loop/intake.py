"""The one intake of a subscriber: a bounded, counted queue between a callback on the bus's
thread and the service's own loop, and the one counter of sequence gaps per key.

The callback hands a sample over and returns: it never blocks and never raises. The queue is
bounded in samples, in bytes, in bytes per key and in keys (each 0: no bound); what does not
fit is dropped and counted (per key, the first :data:`DROP_KEYS_MAX` keys by name). A sample is
whatever has ``key``, ``put``, ``size``, ``payload`` and ``time_ns`` (``services.bus.Received``;
``attachment`` too for an intake that keeps it), or what a service notes itself
(:meth:`Intake.note`: a liveliness token's change, a heartbeat); nothing here imports the bus.
The recorder and the live viewer use both; the controller (states, announcements, its plants'
tokens), the launcher (its services' tokens and heartbeats), the ROS 2 capture (attachments and
deletions kept) and the network benchmark's plant the intake.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter

__all__ = ["Intake", "SequenceGaps", "QUEUE_MAX_BYTES", "KEY_MAX_BYTES", "ITEM_OVERHEAD",
           "DROP_KEYS_MAX", "KEYS_MAX"]

QUEUE_MAX_BYTES = 64 << 20
"""Default bound of the intake queue in payload bytes (``--queue-max-bytes``)."""
KEY_MAX_BYTES = 16 << 20
"""Default bound of the intake queue per key (``--key-max-bytes``)."""
ITEM_OVERHEAD = 256
"""Bytes counted per queued sample besides its payload (the tuple, the key, the timestamp)."""
KEYS_MAX = 16384
"""Default bound of the keys an intake admits samples of (``--keys-max``): a fleet has a few
keys per robot (4096 robots' worth), while any process may publish on any number of made-up
keys — each would be a channel of the recording, a sequence counter and a parsed key kept
(trust review, second round, finding 5). Samples of a key beyond the bound are dropped,
counted in ``dropped_new_keys`` with the first :data:`DROP_KEYS_MAX` of those keys' names
summarised under ``"*"``."""
DROP_KEYS_MAX = 1024
"""Keys whose drops are counted by name; the drops of any further key are counted under
``"*"`` (any process may publish on any number of keys)."""


class Intake:
    """The subscriber callback: hand over and return. Never blocks, never raises.

    The queue is bounded in samples (``queue_max``), in bytes (``queue_max_bytes``), in
    bytes per key (``key_max_bytes``) and in the keys it admits at all (``keys_max``); 0: no
    bound. The writer calls :meth:`done` for every sample it took, which gives its bytes
    back.

    An item on :attr:`queue` is ``(key, payload, ts_ns, recv_ns, size)``; an intake made with
    ``extras=True`` keeps a sample's attachment and kind as well, ``(key, payload, ts_ns,
    recv_ns, size, attachment, put)``, and queues deletions (an empty payload, ``put`` False)
    instead of only counting them: what a capture of someone else's wire needs (rmw_zenoh
    carries an attachment on every sample, and a token going away is a deletion)."""

    def __init__(
        self,
        queue_max: int,
        queue_max_bytes: int = QUEUE_MAX_BYTES,
        key_max_bytes: int = KEY_MAX_BYTES,
        keys_max: int = KEYS_MAX,
        *,
        extras: bool = False,
    ):
        # SimpleQueue (C, unbounded, never blocks) with the bounds kept here, under the lock
        # that also keeps the counts: cheaper per item than queue.Queue(maxsize).
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.queue_max = queue_max
        self.queue_max_bytes = queue_max_bytes
        self.key_max_bytes = key_max_bytes
        self._lock = threading.Lock()
        self.received = 0
        self.dropped = 0
        self.deletes = 0
        self.queued_bytes = 0
        self.queued_bytes_max = 0
        self._key_bytes: dict[str, int] = {}  # keys with samples in the queue only
        self.dropped_per_key: Counter[str] = Counter()
        self.keys_max = keys_max
        self._keys: set[str] = set()  # the keys admitted (at most keys_max)
        self.dropped_new_keys = 0  # samples of keys beyond keys_max
        self._reserved: set[str] = set()  # keys admitted beyond keys_max (reserve())
        self.extras = extras

    def reserve(self, keys) -> None:
        """Admit ``keys`` whatever ``keys_max`` says: the keys a service knows to be its own
        (the launcher's services, the run's agents once the recorder knows them), so that a
        flood of made-up keys that came first cannot keep them out. Their bytes are bounded
        as any key's, and at most ``keys_max`` keys are reserved."""
        with self._lock:
            for key in keys:
                if 0 < self.keys_max <= len(self._reserved):
                    return  # (reservations are bounded as the keys heard are)
                self._reserved.add(key)

    def __call__(self, r) -> None:  # a services.bus.Received, on the bus's thread
        try:
            recv_ns = time.time_ns()
            if not r.put:
                with self._lock:
                    self.deletes += 1
                if self.extras:
                    self.offer(r.key, 0, bytes, r.time_ns, recv_ns, (None, False))
                return
            # sized before it is copied: a dropped sample costs no copy of its payload
            if self.extras:
                self.offer(r.key, r.size, lambda: r.payload, r.time_ns, recv_ns,
                           lambda: (r.attachment, True))  # fmt: skip
            else:
                self.offer(r.key, r.size, lambda: r.payload, r.time_ns, recv_ns)
        except Exception:  # noqa: BLE001 - a Zenoh callback must never raise: a drop
            with self._lock:
                self.received += 1
                self.dropped += 1
                self.dropped_per_key["*"] += 1

    def offer(self, key: str, n_bytes: int, payload, ts_ns: int | None, recv_ns: int,
              extra=()) -> bool:  # fmt: skip
        """Queue ``(key, payload(), ts_ns, recv_ns, size, *extra)`` unless a bound is reached
        (then count the drop); True if queued. ``payload`` makes the bytes (``n_bytes``);
        ``extra`` is a tuple, or what makes one when the sample is queued (an attachment is
        copied only then, and its bytes are counted with the payload's)."""
        size = n_bytes + ITEM_OVERHEAD
        with self._lock:
            self.received += 1
            if key not in self._keys:
                if 0 < self.keys_max <= len(self._keys) and key not in self._reserved:
                    self.dropped += 1
                    self.dropped_new_keys += 1
                    self.dropped_per_key["*"] += 1
                    return False
                self._keys.add(key)
            held = self._key_bytes.get(key, 0)
            if (
                (0 < self.queue_max <= self.queue.qsize())
                or (0 < self.queue_max_bytes < self.queued_bytes + size)
                or (0 < self.key_max_bytes < held + size)
            ):
                self.dropped += 1
                name = key if key in self.dropped_per_key else None
                if name is None and len(self.dropped_per_key) < DROP_KEYS_MAX:
                    name = key
                self.dropped_per_key[name or "*"] += 1
                return False
            data = payload()
            if extra:
                if callable(extra):
                    extra = extra()
                size += sum(len(x) for x in extra if type(x) is bytes)  # an attachment's
            size += len(data) - n_bytes  # (0: a payload's size cannot change; kept exact)
            self._key_bytes[key] = held + size
            queued = self.queued_bytes = self.queued_bytes + size
            if queued > self.queued_bytes_max:
                self.queued_bytes_max = queued
            # (counted; the writer gives their bytes back with done())
            self.queue.put((key, data, ts_ns, recv_ns, size, *extra) if extra
                           else (key, data, ts_ns, recv_ns, size))  # fmt: skip
            return True

    def note(self, key: str, data: bytes = b"", at_ns: int | None = None) -> bool:
        """Queue a small item of the service's own making under the same bounds (a liveliness
        token's change, a heartbeat heard): ``(key, data, None, at_ns, size)``, ``at_ns`` now
        (``time.time_ns()``) unless given; True if queued."""
        return self.offer(key, len(data), lambda: data, None,
                          time.time_ns() if at_ns is None else int(at_ns))  # fmt: skip

    def get(self, timeout_s: float = 0.0) -> tuple | None:
        """The next item, after waiting up to ``timeout_s`` for it (``None`` if none came),
        given back (:meth:`done`): for a reader that takes one at a time."""
        try:
            item = self.queue.get(timeout=timeout_s) if timeout_s > 0 else self.queue.get_nowait()
        except queue.Empty:
            return None
        self.done(item)
        return item

    def take(self, timeout_s: float = 0.0) -> list[tuple]:
        """Everything queued, after waiting up to ``timeout_s`` for the first item (``[]`` if
        none came), each given back (:meth:`done`): for a reader that takes all at once."""
        items = []
        item = self.get(timeout_s)
        while item is not None:
            items.append(item)
            item = self.get()
        return items

    def done(self, item: tuple) -> None:
        """The writer has taken ``item`` (offered) off the queue: its bytes are free again."""
        key, size = item[0], item[4]
        with self._lock:
            self.queued_bytes -= size
            left = self._key_bytes.get(key, 0) - size
            if left > 0:
                self._key_bytes[key] = left
            else:
                self._key_bytes.pop(key, None)


class SequenceGaps:
    """Missing sequence numbers per key: ``gaps[key]`` counts the numbers skipped (lost before
    they arrived), ``regressions`` the duplicated or reordered samples (a sequence number not
    above the last one of its key, which is kept)."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.gaps: Counter[str] = Counter()
        self.regressions = 0

    def observe(self, key: str, seq: int) -> None:
        last = self.last.get(key)
        if last is not None:
            if seq > last + 1:
                self.gaps[key] += seq - last - 1
            elif seq <= last:
                self.regressions += 1
                return
        self.last[key] = seq

    @property
    def total(self) -> int:
        return sum(self.gaps.values())
