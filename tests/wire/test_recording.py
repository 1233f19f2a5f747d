"""tubempc.recording: exact round trips, damaged files, other writers, rotation."""

from __future__ import annotations

import json
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tubempc.errors import MessageError, RecordingError
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec


def _state(robot: str, i: int) -> m.State:
    return m.State(
        robot=robot,
        seq=i,
        stamp_ns=1_000 + i,
        k=i,
        t=0.1 * i,
        pose=[0.01 * i, 0.0, 0.0],
        slip_measured=[0.1, 0.2],
        V_applied=[0.3, 0.3],
        status="ok",
    )


def _cmd(robot: str, i: int) -> m.Command:
    return m.Command(
        robot=robot,
        seq=i,
        stamp_ns=2_000 + i,
        k=i,
        V=[0.3, 0.31],
        u=[0.0, 0.1],
        e=[0.0, 0.0, 0.0],
        status="ok",
        step_time_ms=0.5,
        design_hash="h",
    )


def _stream(n: int):
    """n (topic, payload, log_time, publish_time, seq) rows over four channels."""
    rows = []
    for i in range(n):
        robot = ("r1", "r2")[i % 2]
        msg = _state(robot, i) if (i // 2) % 2 == 0 else _cmd(robot, i)
        topic = keys.state(robot) if isinstance(msg, m.State) else keys.cmd(robot)
        rows.append((topic, m.encode(msg), 10_000 + i, msg.stamp_ns, i))
    return rows


def _write(path, rows, **kw):
    with rec.RecordingWriter(path, **kw) as w:
        for row in rows:
            w.write(*row)
    return w


def test_round_trip_exact(tmp_path):
    rows = _stream(1000)
    path = tmp_path / "run.mcap"
    w = _write(path, rows, metadata={"scenario": "demo"})
    assert w.finished and w.messages_written == 1000
    it = rec.read_messages(path)
    got = list(it)
    assert [(g.topic, g.data, g.log_time_ns, g.publish_time_ns) for g in got] == [
        (t, d, lt, pt) for t, d, lt, pt, _ in rows
    ]
    report = it.report
    assert report.complete and report.error is None
    assert report.messages == report.expected_messages == 1000
    assert sum(report.channels.values()) == 1000 and len(report.channels) == 4
    assert report.trailing_bytes == 0 and report.loss_bound_s == 0.0
    meta = report.metadata[rec.RECORDING_METADATA]
    assert meta["scenario"] == "demo" and meta["schema_version"] == str(m.SCHEMA_VERSION)
    assert report.flush_interval_s == 0.5
    decoded = list(rec.read_decoded(path))
    assert [d.message for d in decoded] == [m.decode(d) for _, d, *_ in rows]


def test_schemas_and_channels_visible_to_the_mcap_reader(tmp_path):
    path = tmp_path / "run.mcap"
    _write(path, _stream(10))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"tubempc.State", "tubempc.Command"}
    for s in schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data) == m.schema_json(m.MESSAGE_TYPES[s.name])
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n == 10


def _flushed_copy(tmp_path, n_total, flush_every):
    """Write n_total messages flushing every flush_every; copy the file before finish()."""
    rows = _stream(n_total)
    path = tmp_path / "live.mcap"
    partial = tmp_path / "unfinished.mcap"
    with rec.RecordingWriter(
        path, flush_every_messages=flush_every, flush_interval_s=None, chunk_size=1 << 20
    ) as w:
        for row in rows:
            w.write(*row)
        shutil.copy(path, partial)
    return rows, path, partial


def test_unfinished_file_reads_every_flushed_chunk(tmp_path):
    rows, _, partial = _flushed_copy(tmp_path, 1050, 100)
    it = rec.read_messages(partial)
    got = list(it)
    assert len(got) == 1000  # 10 flushed chunks; the last 50 were in memory
    assert [g.data for g in got] == [r[1] for r in rows[:1000]]
    assert not it.report.complete
    assert "footer" in it.report.error
    assert it.report.trailing_bytes == 0


def test_unflushed_file_reads_nothing_but_says_so(tmp_path):
    path = tmp_path / "live.mcap"
    partial = tmp_path / "partial.mcap"
    with rec.RecordingWriter(path, flush_interval_s=None) as w:
        for row in _stream(100):
            w.write(*row)
        shutil.copy(path, partial)
    report = rec.scan(partial)
    assert report.messages == 0 and not report.complete
    assert report.metadata[rec.RECORDING_METADATA]["writer"].startswith("tubempc")


def test_truncated_at_random_offsets(tmp_path, rng):
    rows = _stream(600)
    path = tmp_path / "full.mcap"
    _write(path, rows, flush_every_messages=50, flush_interval_s=0.25, chunk_size=1 << 20)
    data = path.read_bytes()
    cuts = sorted({0, 1, 7, 8, 9, 30, len(data) - 1, *rng.integers(0, len(data), size=40)})
    cut_path = tmp_path / "cut.mcap"
    previous = 0
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        it = rec.read_messages(cut_path)
        got = list(it)
        report = it.report
        assert not report.complete, cut
        assert report.error, cut
        assert report.messages == len(got)
        assert len(got) % 50 == 0  # whole chunks only
        assert [g.data for g in got] == [r[1] for r in rows[: len(got)]]  # a prefix
        assert len(got) >= previous  # more bytes never read fewer messages
        previous = len(got)
        assert report.good_bytes + report.trailing_bytes == cut
        if cut > 300:
            assert report.loss_bound_s == 0.25
    assert previous == 600  # cut only in the summary: every message is there


def test_a_chunk_length_past_any_read_is_damage_not_a_raise(tmp_path):
    """Found by a fuzzer: a Chunk record declaring 2**64 - 1 bytes of records made the
    readers raise OverflowError (read() cannot take the length)."""
    def s(t: bytes) -> bytes:
        return struct.pack("<I", len(t)) + t

    header = s(b"") + s(b"x")
    chunk = struct.pack("<QQQI", 0, 0, 0, 0) + s(b"") + struct.pack("<Q", 2**64 - 1)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b"\x01" + struct.pack("<Q", len(header)) + header
                     + b"\x06" + struct.pack("<Q", len(chunk)) + chunk + b"\x00" * 16)
    report = rec.scan(path)
    assert not report.complete and report.messages == 0 and report.error
    for read in (rec.read_messages, rec.read_decoded):
        it = read(path)
        assert list(it) == [] and not it.report.complete


def test_corrupted_bytes_never_raise(tmp_path, rng):
    path = tmp_path / "full.mcap"
    _write(path, _stream(300), flush_every_messages=30, flush_interval_s=None)
    data = path.read_bytes()
    bad = tmp_path / "bad.mcap"
    for _ in range(40):
        buf = bytearray(data)
        for pos in rng.integers(0, len(buf), size=3):
            buf[pos] ^= int(rng.integers(1, 256))
        bad.write_bytes(bytes(buf))
        report = rec.scan(bad)
        assert report.messages <= 300
        if not report.complete:
            assert report.error


def test_killed_writer_process(tmp_path):
    """SIGKILL a process in the middle of writing: the file reads up to its last flush."""
    path = tmp_path / "killed.mcap"
    code = textwrap.dedent(
        f"""
        import sys, time
        from tubempc.wire import keys, messages as m, recording as rec
        w = rec.RecordingWriter({str(path)!r}, flush_interval_s=0.1)
        w.start()
        i = 0
        while True:
            s = m.State(robot="r1", seq=i, stamp_ns=i, k=i, t=0.0, pose=[0, 0, 0],
                        slip_measured=[0, 0], V_applied=[0, 0], status="ok")
            w.write(keys.state("r1"), m.encode(s), time.time_ns(), i, i)
            i += 1
            if i % 50 == 0:
                print(i, flush=True)
            time.sleep(0.001)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        written = 0
        deadline = time.monotonic() + 20
        while written < 400 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            written = int(line)
        assert written >= 400, proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    it = rec.read_decoded(path)
    got = list(it)
    report = it.report
    assert not report.complete
    assert [d.message.seq for d in got] == list(range(len(got)))
    # ~1000 messages/s; a flush every 0.1 s: at most ~0.1 s (+ scheduling) lost
    assert len(got) >= written - 400
    assert report.loss_bound_s == 0.1
    assert "INCOMPLETE" in report.summary()


def test_file_from_another_writer(tmp_path):
    """Files written by the plain mcap Writer, chunked (lz4) and unchunked, json channels."""
    for chunked in (True, False):
        path = tmp_path / f"other-{chunked}.mcap"
        with open(path, "wb") as f:
            w = Writer(f, compression=CompressionType.LZ4, use_chunking=chunked, chunk_size=512)
            w.start(profile="", library="someone-else")
            sid = w.register_schema("Pose", "jsonschema", b'{"type": "object"}')
            c1 = w.register_channel("/pose", "json", sid)
            c2 = w.register_channel("/raw", "", 0)
            for i in range(200):
                w.add_message(c1, i, json.dumps({"x": i}).encode(), i, i)
                w.add_message(c2, i, bytes([i % 256]), i)
            w.finish()
        it = rec.read_messages(path)
        got = list(it)
        assert it.report.complete, it.report.error
        assert it.report.channels == {"/pose": 200, "/raw": 200}
        assert [json.loads(g.data)["x"] for g in got if g.topic == "/pose"] == list(range(200))
        decoded = rec.read_decoded(path)
        assert list(decoded) == []  # nothing there is a tubempc message
        assert decoded.report.decode_errors == 400


def test_private_flush_fallback(tmp_path):
    """The fallback for mcap versions without Writer.flush() (isolated in _flush_writer)."""
    path = tmp_path / "a.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20)
        w.start()
        ch = w.register_channel("/x", "msgpack", 0)
        for i in range(10):
            w.add_message(ch, i, b"\x01", i)
        rec._flush_writer(w, f, public=False)
        partial = path.read_bytes()
        w.finish()
    (tmp_path / "p.mcap").write_bytes(partial)
    assert rec.scan(tmp_path / "p.mcap").messages == 10


def test_time_based_flush(tmp_path):
    path = tmp_path / "t.mcap"
    with rec.RecordingWriter(path, flush_interval_s=0.05) as w:
        w.write(*_stream(1)[0])
        size_before = path.stat().st_size
        deadline = time.monotonic() + 5
        while not w.maybe_flush() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert path.stat().st_size > size_before
        shutil.copy(path, tmp_path / "copy.mcap")
    assert rec.scan(tmp_path / "copy.mcap").messages == 1


def test_rotation_by_size(tmp_path):
    rows = _stream(2000)
    base = tmp_path / "rot.mcap"
    with rec.RotatingRecorder(
        base, rotate_bytes=20_000, chunk_size=4096, metadata={"run": "x"}
    ) as r:
        r.add_metadata("tubempc.run_info", {"robots": '["r1", "r2"]'})
        for row in rows:
            r.write(*row)
    assert len(r.paths) > 2
    assert [p.name for p in r.paths][:2] == ["rot-0001.mcap", "rot-0002.mcap"]
    assert not base.exists()
    total = []
    for i, p in enumerate(r.paths):
        it = rec.read_messages(p)
        total += [g.data for g in it]
        assert it.report.complete
        assert it.report.metadata["tubempc.run_info"] == {"robots": '["r1", "r2"]'}
        meta = it.report.metadata[rec.RECORDING_METADATA]
        assert meta["run"] == "x" and meta["part"] == str(i + 1)
    assert total == [row[1] for row in rows]
    assert r.messages_written == 2000


def test_rotation_by_time_and_no_overwrite(tmp_path):
    base = tmp_path / "run.mcap"
    base.write_bytes(b"precious")
    rows = _stream(6)
    with rec.RotatingRecorder(base, flush_interval_s=0.01) as r:
        r.write(*rows[0])
    assert base.read_bytes() == b"precious"
    assert r.paths == [tmp_path / "run-0001.mcap"]
    with rec.RotatingRecorder(base, rotate_seconds=0.05) as r2:
        for row in rows[1:]:
            r2.write(*row)
            time.sleep(0.06)
            r2.maybe_flush()
    assert r2.paths[0].name == "run-0002.mcap"  # continues after the existing part
    assert len(r2.paths) >= 3
    n = sum(rec.scan(p).messages for p in r2.paths)
    assert n == 5


def test_writer_lifecycle_and_errors(tmp_path):
    path = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with rec.RecordingWriter(path) as w:
            w.write(*_stream(3)[0])
            raise RuntimeError("boom")
    assert w.finished and rec.scan(path).complete
    with pytest.raises(RecordingError, match="cannot create"):
        rec.RecordingWriter(path).start()
    with pytest.raises(RecordingError, match="not open"):
        w.write(*_stream(1)[0])
    with pytest.raises(RecordingError, match="compression"):
        rec.RecordingWriter(path, compression="gzip")
    with rec.RecordingWriter(tmp_path / "y.mcap", compression="none") as w2:
        with pytest.raises(RecordingError, match=">= 0"):
            w2.write("/x", b"", -1)
    with pytest.raises(RecordingError, match="no recording"):
        rec.read_messages(tmp_path / "missing.mcap")


def test_invalid_channel(tmp_path):
    path = tmp_path / "inv.mcap"
    raw = b"\xff" * 100_000
    with rec.RecordingWriter(path) as w:
        w.write(rec.INVALID_TOPIC, rec.encode_invalid("tubempc/r1/state", "bad", raw), 1, 1, 1)
        w.write(keys.state("r1"), m.encode(_state("r1", 0)), 2)
    got = list(rec.read_messages(path))
    assert got[0].topic == "/_invalid"
    inv = rec.decode_invalid(got[0].data)
    assert inv["key"] == "tubempc/r1/state" and inv["size"] == 100_000
    assert inv["payload"] == raw[: rec.MAX_INVALID_PAYLOAD]
    it = rec.read_decoded(path)
    assert [d.message for d in it] == [_state("r1", 0)]
    assert it.report.invalid == 1 and it.report.decode_errors == 0
    with pytest.raises(MessageError):
        rec.decode_invalid(m.encode(_state("r1", 0)))


def test_sequence_wraps_to_uint32(tmp_path):
    path = tmp_path / "s.mcap"
    with rec.RecordingWriter(path) as w:
        w.write("/x", b"a", 1, 1, 2**40 + 5)
    with open(path, "rb") as f:
        (_, _, msg), *_ = list(make_reader(f).iter_messages())
    assert msg.sequence == 5


def test_report_to_dict_is_json(tmp_path):
    path = tmp_path / "r.mcap"
    _write(path, _stream(5))
    report = rec.scan(path)
    text = json.dumps(report.to_dict())
    assert '"complete": true' in text
    assert np.isclose(report.loss_bound_s, 0.0)


def test_write_takes_any_bytes_like(tmp_path):
    path = tmp_path / "b.mcap"
    with rec.RecordingWriter(path) as w:
        w.write("/x", bytearray(b"ab"), 1)
        w.write("/x", memoryview(b"cd"), 2)
        w.write("/x", b"ef", 3)
    assert [g.data for g in rec.read_messages(path)] == [b"ab", b"cd", b"ef"]
