"""What the libraries under the wire cost per message, beside tubempc's own code around them.

The issue's targets for the recorder and the controller are CPU times per message; part of
each is the libraries' own work, which no code of ours can remove: reading the bytes at all
(msgspec's parse), writing a message into MCAP (``mcap``'s writer), and, measured over the
network by ``services.netbench``, Zenoh's delivery of a sample into Python. This module
measures the in-process part on one fleet tick's real messages (the states as the plant
encodes them, the commands and diagnostics as the controller answers them) and sets each of
tubempc's own stages beside its floor, in the same process, on the same bytes:

================  ============================================================================
stage             what it times, per message
================  ============================================================================
msgpack_parse     ``msgspec.msgpack.decode`` into plain Python objects (the floor of reading)
msgpack_pack      ``msgspec.msgpack.encode`` of those plain objects (the floor of writing)
validate          :func:`tubempc.wire.messages.decode` ``arrays=False`` (the recorder's check)
decode            :func:`tubempc.wire.messages.decode` (what the controller and plant read)
encode            :func:`tubempc.wire.messages.encode` of the decoded message (its arrays
                  made lists on the way)
construct         the message built again from its fields (the checked construction)
mcap_write        ``mcap.writer.Writer.add_message`` alone, into a file, zstd chunks of 256 KiB
recording_write   :meth:`tubempc.wire.recording.RotatingRecorder.write` (the recorder's writer,
                  the same library under it), into a file
================  ============================================================================

CPU time (``time.process_time``), best of ``repeat`` passes over all the messages, the
garbage collector off during a pass (as :mod:`timeit` does). No threshold is asserted anywhere: the
numbers are judged in ``docs/performance-network.md``.
"""

from __future__ import annotations

import functools
import gc
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgspec
from mcap.writer import CompressionType, Writer

from ..wire import messages as m
from ..wire import recording as rec

__all__ = ["STAGES", "measure_floors", "format_floors"]

STAGES = ("msgpack_parse", "msgpack_pack", "validate", "decode", "encode", "construct",
          "mcap_write", "recording_write")  # fmt: skip
CHUNK_SIZE = 256 * 1024
"""The recorder's default chunk size (``tubempc recorder --chunk-size``)."""
MIN_MESSAGES = 6000
"""Messages a measurement takes at least (a tick's, over again): ~8 chunks of a writer."""


def _best(run: Callable[[], float], n: int, repeat: int) -> float:
    """The best of ``repeat`` calls of ``run`` (each returns the CPU seconds of its timed part,
    ``n`` messages) per message [µs]."""
    best = float("inf")
    for _ in range(repeat):
        was = gc.isenabled()
        gc.disable()  # (as timeit does: no pass pays for a collection of another's garbage)
        try:
            best = min(best, run())
        finally:
            if was:
                gc.enable()
    return best / n * 1e6


def measure_floors(payloads: Sequence[tuple[str, bytes]], repeat: int = 5,
                   at_least: int = MIN_MESSAGES) -> dict:  # fmt: skip
    """Per message CPU [µs] of each stage of :data:`STAGES` over ``payloads`` (``(key,
    bytes)`` of valid messages, taken over again until there are ``at_least``: a writer's
    chunks fill and are compressed as in a long recording), and the ratios of ours to the
    library's floor: ``recording_write / mcap_write`` (the writer), ``validate /
    msgpack_parse``, ``decode / msgpack_parse`` (the checks) and ``encode / msgpack_pack``. A
    writer is timed from its first message to its last, its file's start and end (rare in a
    recording) left out. Raises
    :class:`~tubempc.errors.MessageError` for a payload that is not a valid message (the
    floors are of valid traffic)."""
    items = [(str(k), bytes(p)) for k, p in payloads]
    if not items:
        raise ValueError("measure_floors needs at least one message")
    distinct = len(items)
    items = items * -(-max(1, at_least) // distinct)
    msgs = [m.decode(p) for _, p in items]
    kwargs = [(type(x), m.fields(x)) for x in msgs]
    schemas = [x.SCHEMA for x in msgs]
    seqs = [int(getattr(x, "seq", 0)) for x in msgs]
    n = len(items)
    parse, decode, clock = msgspec.msgpack.decode, m.decode, time.process_time

    def each(f: Callable[[Any], Any], xs: list) -> Callable[[], float]:
        """A timed pass of ``f`` over ``xs``."""

        def run() -> float:
            t0 = clock()
            for x in xs:
                f(x)
            return clock() - t0

        return run

    raw = [p for _, p in items]
    plain = [parse(p) for p in raw]
    parsing, encoding = each(parse, raw), each(m.encode, msgs)
    packing = each(msgspec.msgpack.encode, plain)
    validating = each(functools.partial(decode, arrays=False), raw)
    decoding = each(decode, raw)
    constructing = each(lambda ck: ck[0](**ck[1]), kwargs)

    topics = sorted({k for k, _ in items})
    out: dict = {"messages": n, "distinct": distinct}
    with tempfile.TemporaryDirectory(prefix="tubempc-floors-") as tmp:
        files: list[Path] = []

        def mcap_writing() -> float:  # (into a file too, as the recorder's writer below)
            with open(Path(tmp) / f"mcap-{len(files)}.mcap", "wb") as f:
                w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
                w.start()
                sid = w.register_schema("s", rec.JSONSCHEMA_ENCODING, b"{}")
                chan = {t: w.register_channel(t, rec.MSGPACK_ENCODING, sid) for t in topics}
                add = w.add_message
                t0 = clock()
                for i, (k, p) in enumerate(items):
                    add(channel_id=chan[k], log_time=i, data=p, publish_time=i, sequence=seqs[i])
                dt = clock() - t0
                w.finish()
            return dt

        def recording() -> float:
            files.append(Path(tmp) / f"floors-{len(files)}.mcap")
            r = rec.RotatingRecorder(files[-1], compression="zstd", chunk_size=CHUNK_SIZE)
            r.start()
            for k, schema in sorted(set(zip((k for k, _ in items), schemas))):
                r.current.channel_id(k, schema)  # registered before, as for mcap_write
            write = r.write
            t0 = clock()
            for i, (k, p) in enumerate(items):
                write(k, p, i, i, seqs[i], schema=schemas[i])
            dt = clock() - t0
            r.finish()
            return dt

        runs = {"msgpack_parse": parsing, "msgpack_pack": packing, "validate": validating,
                "decode": decoding, "encode": encoding, "construct": constructing,
                "mcap_write": mcap_writing, "recording_write": recording}  # fmt: skip
        per = {stage: round(_best(runs[stage], n, repeat), 3) for stage in STAGES}
        # what the measurement wrote reads back whole (the timed writer did the real work)
        out["written_back"] = rec.scan(files[0]).messages
    out["per_message_us"] = per
    out["ratios"] = {
        "recording_write / mcap_write": _ratio(per["recording_write"], per["mcap_write"]),
        "validate / msgpack_parse": _ratio(per["validate"], per["msgpack_parse"]),
        "decode / msgpack_parse": _ratio(per["decode"], per["msgpack_parse"]),
        "encode / msgpack_pack": _ratio(per["encode"], per["msgpack_pack"]),
    }
    out["by_type"] = dict(sorted(Counter(schemas).items()))
    return out


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 2) if b > 0 else None


def format_floors(result: dict) -> str:
    """The floors as Markdown lines."""
    per, r = result["per_message_us"], result["ratios"]
    kinds = ", ".join(f"{v} {k.rsplit('.', 1)[-1]}" for k, v in result["by_type"].items())
    lines = [
        f"CPU per message [µs], in process: one tick's {result['distinct']} messages taken "
        f"over again to {result['messages']} ({kinds})",
        "",
        "| " + " | ".join(STAGES) + " |",
        "|" + "---|" * len(STAGES),
        "| " + " | ".join(f"{per[s]:.2f}" for s in STAGES) + " |",
        "",
        "Ours against the library's floor: "
        + "; ".join(f"{k} {'—' if v is None else f'{v:.2f}'}" for k, v in r.items())
        + ".",
    ]
    return "\n".join(lines)
