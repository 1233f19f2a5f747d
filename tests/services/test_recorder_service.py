"""The recorder service: against a real Zenoh router on 127.0.0.1 (separate processes), and its
writer path in process (key cache, intake queue, records against plain validation)."""

from __future__ import annotations

import contextlib
import json
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter

import msgpack
import pytest
import zenoh
from _waiting import wait_until
from mcap.stream_reader import StreamReader

from services import bus
from services import recorder as recorder_service
from tubempc.errors import MessageError
from tubempc.loop.intake import ITEM_OVERHEAD, KEYS_MAX, Intake
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        yield endpoint


@pytest.fixture
def client(router):
    with bus.open_session(bus.make_config("client", connect=[router])) as session:
        yield session


def _start_recorder(endpoint, out, flush_interval_s, tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "services.recorder",
        "--mode",
        "client",
        "--connect",
        endpoint,
        "--out",
        str(out),
        "--flush-interval",
        str(flush_interval_s),
    ]
    return subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_alive(session, proc, timeout_s=30.0):
    alive = threading.Event()
    watcher = bus.watch_alive(
        session, keys.alive("recorder"), lambda name, up: alive.set() if up else None
    )
    try:
        wait_until(lambda: alive.is_set() or proc.poll() is not None, "the recorder", timeout_s)
    finally:
        watcher.undeclare()
    if proc.poll() is not None:
        raise AssertionError(f"recorder exited early: {proc.stderr.read()}")


def _stop(proc, sig=signal.SIGTERM, timeout_s=20.0):
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate(timeout=10)
        raise AssertionError(f"recorder did not stop: {err}") from None
    return out, err


def _state(robot, i):
    return m.State(
        robot=robot,
        seq=i,
        stamp_ns=time.time_ns(),
        k=i,
        t=0.1 * i,
        pose=[0.0, 0.0, 0.0],
        slip_measured=[0.0, 0.0],
        V_applied=[0.0, 0.0],
        status="ok",
    )


def _cmd(robot, i):
    return m.Command(
        robot=robot,
        seq=i,
        stamp_ns=time.time_ns(),
        k=i,
        V=[0.1, 0.1],
        u=[0.0, 0.0],
        e=[0.0, 0.0, 0.0],
        status="ok",
        step_time_ms=0.1,
        design_hash="h",
    )


def _publishers(session):
    pubs = {
        keys.state("r1"): (bus.state_publisher(session, "r1"), lambda i: _state("r1", i)),
        keys.state("r2"): (bus.state_publisher(session, "r2"), lambda i: _state("r2", i)),
        keys.cmd("r1"): (bus.command_publisher(session, "r1"), lambda i: _cmd("r1", i)),
        keys.cmd("r2"): (bus.command_publisher(session, "r2"), lambda i: _cmd("r2", i)),
    }
    for pub, _ in pubs.values():
        wait_until(lambda p=pub: p.matching_status.matching, "the recorder's subscription", 10)
    return pubs


@pytest.mark.network
def test_sigterm_records_everything(router, client, tmp_path):
    out = tmp_path / "run.mcap"
    proc = _start_recorder(router, out, 0.2, tmp_path)
    try:
        _wait_alive(client, proc)
        pubs = _publishers(client)
        n_per = 500
        # 2,000 messages at ~2 kHz (a 20-robot fleet at 10 Hz is ~600 messages/s). Bursts
        # of ~10 kHz into a Python recorder can overflow the router's DROP queue: that loss
        # shows up as seq_gaps below, not as intake drops (see docs/wire.md).
        for i in range(n_per):
            for pub, make in pubs.values():
                bus.put_message(pub, make(i))
            time.sleep(0.002)
        # Bytes any process may send: garbage, a State on a cmd key, a spoofed robot id.
        client.put(keys.state("r1"), b"\xc1garbage")
        client.put(keys.cmd("r1"), m.encode(_state("r1", 0)))
        client.put(keys.state("r2"), m.encode(_state("r1", 0)))
        client.put("tubempc/r1/odometry", m.encode(_state("r1", 0)))
        time.sleep(0.5)
        stdout, stderr = _stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 0, stderr
    stats = json.loads(stdout)
    assert stats["clean"] and stats["dropped"] == 0, stats
    assert stats["invalid"] == 4 and stats["seq_gaps"] == {}
    assert stats["paths"] == [str(out)]
    assert json.loads(recorder_service.stats_path_for(out).read_text()) == stats

    it = rec.read_decoded(out)
    got = list(it)
    report = it.report
    assert report.complete, report.error
    assert report.invalid == 4 and report.decode_errors == 0
    counts = Counter(d.topic for d in got)
    for key in pubs:
        assert counts[key] == n_per
        seqs = [d.message.seq for d in got if d.topic == key]
        assert seqs == list(range(n_per))  # all present, in order, no gap
    assert report.channels[rec.INVALID_TOPIC] == 4
    events = [d.message for d in got if d.topic == keys.events("recorder")]
    assert [e.kind for e in events] == ["started", "stopping"]
    for d in got:
        assert d.log_time_ns > 0 and d.publish_time_ns > 0
    reasons = [
        rec.decode_invalid(g.data)["reason"]
        for g in rec.read_messages(out)
        if g.topic == rec.INVALID_TOPIC
    ]
    assert any("payload" in r for r in reasons) and any("robot" in r for r in reasons)


@pytest.mark.network
def test_sigkill_loses_at_most_the_flush_interval(router, client, tmp_path):
    out = tmp_path / "killed.mcap"
    flush_s = 0.2
    proc = _start_recorder(router, out, flush_s, tmp_path)
    try:
        _wait_alive(client, proc)
        pub, make = _publishers(client)[keys.state("r1")]
        sent_at = []
        t_end = time.monotonic() + 1.5
        i = 0
        while time.monotonic() < t_end and i < 5000:
            bus.put_message(pub, make(i))
            sent_at.append(time.monotonic())
            i += 1
            time.sleep(0.001)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert not recorder_service.stats_path_for(out).exists()  # no clean stop
    it = rec.read_decoded(out)
    seqs = [d.message.seq for d in it if d.topic == keys.state("r1")]
    report = it.report
    assert not report.complete
    assert report.loss_bound_s == flush_s
    assert seqs == list(range(len(seqs)))  # a prefix, no holes
    # Everything sent more than one flush interval (plus slack for delivery) before the
    # kill is in the file.
    must_have = sum(1 for t in sent_at if t < t_kill - flush_s - 0.3)
    assert len(seqs) >= must_have > 0
    assert len(seqs) <= len(sent_at)


@pytest.mark.network
def test_drops_are_counted_and_reported(router, client, tmp_path, monkeypatch):
    """A writer that cannot keep up: the intake drops, counts, and says so in an Event."""
    original = rec.RotatingRecorder.write

    def slow_write(self, *args, **kwargs):
        time.sleep(0.002)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(rec.RotatingRecorder, "write", slow_write)
    stop, ready = threading.Event(), threading.Event()
    out = tmp_path / "slow.mcap"
    result = {}

    def run():
        conf = bus.make_config("client", connect=[router])
        result["stats"] = recorder_service.main(
            conf, out, queue_max=10, flush_interval_s=0.1, stop_event=stop, ready_event=ready
        )

    events = []
    sub = client.declare_subscriber(
        keys.events("recorder"), lambda s: events.append(m.decode(s.payload.to_bytes()))
    )
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        wait_until(ready.is_set, "the recorder", 20)
        pub, make = _publishers(client)[keys.state("r1")]
        for i in range(500):
            bus.put_message(pub, make(i))
        wait_until(lambda: any(e.kind == "dropped" for e in events), "a drop event", 10)
    finally:
        stop.set()
        thread.join(timeout=30)
        sub.undeclare()
    assert not thread.is_alive()
    stats = result["stats"]
    assert stats.dropped > 0 and stats.clean
    # 500 states plus the recorder's own events; nothing vanishes unaccounted:
    # written = received - dropped + the final "stopping" event written directly.
    assert stats.received >= 500
    assert stats.written == stats.received - stats.dropped + 1
    assert 500 - stats.dropped <= stats.channels[keys.state("r1")] < 500
    assert any(e.kind == "stopped" and '"dropped": ' in e.text for e in events)
    assert rec.scan(out).complete


# --------------------------------------------------------------- the writer path, in process
def _full_validation(key, payload):
    """Plain validation, as the recorder did before its key cache: the payload decoded as one
    of the types of the key, from the robot/service the key names."""
    classes = keys.message_types_for_key(key)
    if not classes:
        raise MessageError("no message is published on this key", field="key")
    msg = m.decode(payload, expected_type=classes[0] if len(classes) == 1 else None)
    if type(msg) not in classes:
        raise MessageError(f"{msg.SCHEMA} is not published on this key", field="_t")
    kind = keys.kind_of(key)
    if kind in keys.ROBOT_KINDS and msg.robot != keys.robot_of(key):
        raise MessageError(f"robot {msg.robot!r} published on {key!r}", field="robot")
    if kind == "events" and msg.service != keys.service_of(key):
        raise MessageError(f"service {msg.service!r} published on {key!r}", field="service")
    return msg


def _random_messages(rng, n):
    """n valid ``(key, message)`` (State, Command, Diagnostics, Event), random contents."""
    out = []
    for i in range(n):
        robot = f"r{int(rng.integers(0, 4))}"
        head = dict(seq=int(rng.integers(0, 2**63)), stamp_ns=int(rng.integers(0, 2**63)))
        k = int(rng.integers(0, m.MAX_STEP + 1))
        if i % 4 == 0:
            msg = m.State(
                robot=robot, k=k, t=float(rng.uniform(0, 1e6)), pose=rng.normal(size=3) * 10,
                slip_measured=rng.uniform(0, 1, 2), V_applied=rng.uniform(-100, 100, 2),
                status=str(rng.choice(m.STATE_STATUSES)), **head,
            )  # fmt: skip
            key = keys.state(robot)
        elif i % 4 == 1:
            msg = m.Command(
                robot=robot, k=k, V=rng.uniform(-100, 100, 2), u=rng.normal(size=2),
                e=rng.normal(size=3), status=str(rng.choice(["ok", "safe_stop", "hold_last"])),
                step_time_ms=float(rng.exponential(2)), design_hash="sha256:ab.CD-9", **head,
            )  # fmt: skip
            key = keys.cmd(robot)
        elif i % 4 == 2:
            sizes = rng.integers(0, 12, 3)
            msg = m.Diagnostics(
                robot=robot, k=k, qp_status="solved", qp_iterations=int(rng.integers(0, 99)),
                qp_time_ms=float(rng.exponential(2)), tube_time_ms=0.0, fallback="none",
                tube_support=rng.normal(size=sizes[0]), tightened_x_b=rng.normal(size=sizes[1]),
                tightened_u_b=rng.normal(size=sizes[2]), nominal_state=rng.normal(size=3),
                **head,
            )  # fmt: skip
            key = keys.diag(robot)
        else:
            service = f"svc-{robot}"
            text = str(rng.choice(["", "plain", "naïve ✓ ünïcode", "x" * 4096]))
            msg = m.Event(service=service, kind="started", text=text, **head)
            key = keys.events(service)
        out.append((key, msg))
    return out


_ODD_VALUES = [
    None, True, False, 0, -1, 2**63, 1.5, -0.0, float("nan"), float("inf"), "", "x" * 300,
    "r 1", b"bytes", [], {}, [1.0, 2.0], [1.0, float("nan"), 2.0], ["a", "b"], {"a": 1},
]  # fmt: skip


def _mutations(rng, obj):
    """Variants of a payload map (as bytes), mostly invalid, some valid."""
    names = list(obj)
    for _ in range(24):
        bad = dict(obj)
        for _ in range(int(rng.integers(1, 3))):
            bad[names[int(rng.integers(len(names)))]] = _ODD_VALUES[
                int(rng.integers(len(_ODD_VALUES)))
            ]
        yield msgpack.packb(bad, use_bin_type=True)
    for name in names:
        yield msgpack.packb({k: v for k, v in obj.items() if k != name}, use_bin_type=True)
    for extra in ("extra", b"robot", b"_t"):
        yield msgpack.packb({**obj, extra: 1}, use_bin_type=True)
    for version in (True, 1.0, 2, "1"):
        yield msgpack.packb({**obj, "_v": version}, use_bin_type=True)
    for tag in m.MESSAGE_TYPES:
        yield msgpack.packb({**obj, "_t": tag}, use_bin_type=True)
    yield msgpack.packb({**obj, "_t": obj["_t"].encode()}, use_bin_type=True)
    yield msgpack.packb(obj, use_bin_type=True, use_single_float=True)  # float32 on the wire
    yield msgpack.packb(obj, use_bin_type=False)  # strings as raw bytes
    yield msgpack.packb(list(obj.values()), use_bin_type=True)
    good = msgpack.packb(obj, use_bin_type=True)
    yield good + b"\x00"
    for _ in range(8):
        data = bytearray(good)
        data[int(rng.integers(len(data)))] = int(rng.integers(256))
        yield bytes(data)
        yield good[: int(rng.integers(len(good)))]


_reserved_service_event = msgpack.packb(  # a valid key, but "run" is no service name
    {"_t": "tubempc.Event", "_v": 1, "seq": 0, "stamp_ns": 1, "service": "run", "kind": "x",
     "text": ""},
)  # fmt: skip


def _writer_items(rng):
    """A stream as the writer gets it: valid messages of every type (with sequence gaps and
    regressions), fuzzed and spoofed payloads, foreign keys; some with a Zenoh timestamp."""
    items, seqs = [], Counter()
    messages = _random_messages(rng, 300)
    for i, (key, msg) in enumerate(messages):
        seqs[key] += 1 + (i % 37 == 0)  # a gap now and then
        seq = seqs[key] - 2 * (i % 53 == 0)  # and a regression
        payload = msgpack.packb({**msg.to_dict(), "seq": max(seq, 0)}, use_bin_type=True)
        ts = 10**18 + i if i % 3 else None  # the Zenoh time in ns (bus.sample_time_ns)
        items.append((key, payload, ts, 10**18 + 1000 + i))
        if i % 5 == 0:
            bad = list(_mutations(rng, msg.to_dict()))
            for j in rng.integers(0, len(bad), 3):
                items.append((key, bad[j], ts, 10**18 + 2000 + i))
    items += [
        (keys.state("r1"), b"\xc1garbage", None, 5),
        (keys.cmd("r1"), m.encode(_state("r1", 0)), None, 6),
        (keys.state("r2"), m.encode(_state("r1", 0)), None, 7),
        ("tubempc/r1/odometry", m.encode(_state("r1", 0)), None, 8),
        (keys.DESIGN, b"artefact bytes", None, 9),
        (keys.events("run"), _reserved_service_event, None, 10),
        (keys.RUN_INFO, m.encode(m.RunInfo(seq=0, stamp_ns=1, scenario={"a": [1, 2.5]},
                                           robots=("r1", "r2"), clock="lockstep")), None, 11),
    ]  # fmt: skip
    for i, design_hash in enumerate(("h1", "h1", "h2")):
        info = m.DesignInfo(
            seq=i, stamp_ns=1, design_hash=design_hash, problem_hash="p", schema_version=1,
            path="/d.json", n_facets=8,
        )  # fmt: skip
        items.append((keys.DESIGN_INFO, m.encode(info), 7, 12 + i))
    return items


def _run_writer(path, items):
    recorder = rec.RotatingRecorder(path, flush_interval_s=0.05, chunk_size=4096)
    recorder.start()
    intake = Intake(10)  # the writer's own puts ignore the bound
    writer = recorder_service._Writer(intake, recorder, tick_s=0.01)
    writer.start()
    for item in items:
        intake.queue.put(item)
    intake.queue.put(recorder_service._STOP)
    writer.join(timeout=60)
    recorder.finish()
    assert writer.error is None and writer.consumed_stop
    return writer, recorder


def _all_records(path):
    """(topic, log time, publish time, sequence, data) of every message, in file order."""
    out, channels = [], {}
    with open(path, "rb") as f:
        for record in StreamReader(f).records:
            if type(record).__name__ == "Channel":
                channels[record.id] = record.topic
            elif type(record).__name__ == "Message":
                out.append(
                    (
                        channels[record.channel_id],
                        record.log_time,
                        record.publish_time,
                        record.sequence,
                        record.data,
                    )
                )
    return out


def test_writer_records_exactly_what_full_validation_alone_records(tmp_path, rng, monkeypatch):
    """The writer (with its key cache) against the plain per-sample validation, on a mix of
    valid messages, foreign robots, garbage, gaps and regressions."""
    items = _writer_items(rng)
    fast_writer, fast_rec = _run_writer(tmp_path / "fast.mcap", items)
    monkeypatch.setattr(recorder_service, "_KEY_CACHE_MAX", 0)  # no key cached
    monkeypatch.setattr(recorder_service, "_KEYS", {})
    monkeypatch.setattr(recorder_service._Writer, "_validate", staticmethod(_full_validation))
    full_writer, full_rec = _run_writer(tmp_path / "full.mcap", items)

    got, want = _all_records(tmp_path / "fast.mcap"), _all_records(tmp_path / "full.mcap")
    assert len(got) == len(items) and got == want  # same records, reasons, times, sequences
    assert fast_writer.invalid == full_writer.invalid > 50
    assert fast_writer.seqs.gaps == full_writer.seqs.gaps and fast_writer.seqs.total
    assert fast_writer.seqs.regressions == full_writer.seqs.regressions > 0
    assert fast_rec.channel_counts == full_rec.channel_counts
    meta = [rec.scan(tmp_path / n).metadata for n in ("fast.mcap", "full.mcap")]
    for name in ("tubempc.run_info", "tubempc.design_info"):
        assert meta[0][name] == meta[1][name]
    assert meta[0]["tubempc.design_info"]["design_hash"] == "h2"
    reasons = [rec.decode_invalid(r[4])["reason"] for r in got if r[0] == rec.INVALID_TOPIC]
    assert any("robot" in r for r in reasons) and any("payload" in r for r in reasons)
    # and what the readers make of it
    decoded = rec.read_decoded(tmp_path / "fast.mcap")
    assert sum(1 for _ in decoded) == len(items) - fast_writer.invalid
    assert decoded.report.complete and decoded.report.decode_errors == 0


class _Sample:
    def __init__(self, key, payload=b"x", kind=None, attachment=None):
        self.kind = zenoh.SampleKind.PUT if kind is None else kind
        self.key_expr = key
        self.payload = zenoh.ZBytes(payload)
        self.timestamp = None
        self.attachment = None if attachment is None else zenoh.ZBytes(attachment)


def test_intake_bounds_counts_and_keeps_order():
    intake = Intake(3)
    for i in range(5):
        intake(bus.Received(_Sample(keys.state("r1"), bytes([i]))))
    intake(bus.Received(_Sample(keys.state("r1"), kind=zenoh.SampleKind.DELETE)))
    assert (intake.received, intake.dropped, intake.deletes) == (5, 2, 1)
    intake.queue.put(recorder_service._STOP)  # past the bound: the stop sentinel gets in
    got = [intake.queue.get(timeout=0.01) for _ in range(4)]
    assert [g[1] for g in got[:3]] == [b"\x00", b"\x01", b"\x02"]
    assert got[3] is recorder_service._STOP
    assert all(g[0] == keys.state("r1") and g[3] > 0 for g in got[:3])
    with pytest.raises(queue.Empty):
        intake.queue.get(timeout=0.01)
    unbounded = Intake(0)  # as queue.Queue(maxsize=0)
    for i in range(1000):
        unbounded(bus.Received(_Sample(keys.state("r1"), bytes([i % 256]))))
    assert unbounded.dropped == 0 and unbounded.queue.qsize() == 1000


def test_an_intake_with_extras_keeps_attachments_and_deletions_within_its_bounds():
    """What the ROS 2 capture records (every sample with its attachment, and a token or a
    sample going away), through the same bounded intake: each item carries its attachment
    and kind, the attachment's bytes are counted, and a flood past the bound is dropped."""
    intake = Intake(4, extras=True)
    key = "0/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x"
    intake(bus.Received(_Sample(key, b"\x00\x01\x00\x00", attachment=b"a" * 33)))
    intake(bus.Received(_Sample(key, b"\x00\x01")))  # no attachment
    intake(bus.Received(_Sample(key, kind=zenoh.SampleKind.DELETE)))
    intake.offer("@ros2_lv/0/x", 0, bytes, None, 7, (None, False))  # a token gone
    for _ in range(10):  # the flood: past the bound of 4 items
        intake(bus.Received(_Sample(key, b"y" * 100, attachment=b"b" * 33)))
    assert (intake.received, intake.dropped, intake.deletes) == (14, 10, 1)
    items = [intake.queue.get_nowait() for _ in range(4)]
    assert [(i[1], i[5], i[6]) for i in items] == [
        (b"\x00\x01\x00\x00", b"a" * 33, True), (b"\x00\x01", None, True), (b"", None, False),
        (b"", None, False)]  # fmt: skip
    assert items[0][4] == 4 + 33 + ITEM_OVERHEAD and items[3][3] == 7
    assert intake.queued_bytes == sum(i[4] for i in items)
    for i in items:
        intake.done(i)
    assert intake.queued_bytes == 0
    plain = Intake(4)  # without extras: as the recorder's, deletions only counted
    plain(bus.Received(_Sample(key, kind=zenoh.SampleKind.DELETE)))
    plain(bus.Received(_Sample(key, b"z", attachment=b"a")))
    assert plain.deletes == 1 and [len(plain.queue.get_nowait())] == [5]
    assert plain.queue.empty()


def test_an_intake_gives_everything_queued_at_once_and_waits_for_the_first():
    intake = Intake(0)
    assert intake.take() == [] and intake.take(0.05) == []  # nothing came: empty, bounded
    later = threading.Timer(0.05, lambda: intake(bus.Received(_Sample(keys.cmd("r0"), b"a"))))
    later.start()
    got = intake.take(10.0)  # (returns as soon as the first comes)
    later.join()
    for b in (b"b", b"c"):
        intake(bus.Received(_Sample(keys.cmd("r1"), b)))
    got += intake.take()
    assert [(g[0], g[1]) for g in got] == [(keys.cmd("r0"), b"a"), (keys.cmd("r1"), b"b"),
                                          (keys.cmd("r1"), b"c")]  # fmt: skip
    assert all(g[3] > 0 for g in got) and intake.queued_bytes == 0  # stamped, given back


def test_key_cache_is_bounded(monkeypatch):
    monkeypatch.setattr(recorder_service, "_KEYS", {})
    monkeypatch.setattr(recorder_service, "_KEY_CACHE_MAX", 5)
    for i in range(20):
        info = recorder_service._key_info(keys.state(f"k{i}"))
        assert info.owner == f"k{i}" and info.classes[:2] == (m.State, m.SystemState)
    assert len(recorder_service._KEYS) == 5
    with pytest.raises(MessageError):
        recorder_service._key_info("tubempc/r1/odometry")
    assert "tubempc/r1/odometry" not in recorder_service._KEYS


def _heavy_payload() -> bytes:
    """Just under 1 MiB that msgpack must build ~1 M objects for before the schema refuses it
    (a decode-heavy payload on a key any authenticated role may publish)."""
    row = [0] * m.MAX_ARRAY_LEN
    data = msgpack.packb({"_t": "tubempc.Diagnostics", "_v": 1, "x": [row] * 255})
    assert len(data) <= m.MAX_PAYLOAD_BYTES
    return data


def _vm_kb(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise AssertionError(f"no {field} for pid {pid}")


def test_intake_is_bounded_in_bytes_per_key_and_counts_drops_per_key():
    intake = Intake(0, queue_max_bytes=10_000, key_max_bytes=4_000)
    big = b"x" * 1_500
    for _ in range(4):
        intake(bus.Received(_Sample(keys.diag("r0"), big)))  # 2 fit in the key's 4000 bytes
    for _ in range(3):
        intake(bus.Received(_Sample(keys.state("r0"), b"y")))  # another key still gets in
    assert intake.dropped == 2 and intake.dropped_per_key == {keys.diag("r0"): 2}
    assert intake.queue.qsize() == 5
    item = intake.queue.get_nowait()
    intake.done(item)  # the writer took one: room again on that key
    intake(bus.Received(_Sample(keys.diag("r0"), big)))
    assert intake.dropped == 2 and intake.queued_bytes <= 10_000


def test_intake_admits_a_bounded_number_of_keys():
    """Trust, second round, finding 5: the recorder's keys were unbounded (each a channel, a
    counter, a parsed key). Past ``keys_max`` a new key's samples are dropped and counted;
    the keys already admitted go on."""
    intake = Intake(0, queue_max_bytes=0, key_max_bytes=0, keys_max=3)
    for i in range(10):
        intake(bus.Received(_Sample(keys.state(f"x{i}"))))
    intake(bus.Received(_Sample(keys.state("x0"))))  # an admitted key still gets in
    assert intake.queue.qsize() == 4 and intake.dropped == intake.dropped_new_keys == 7
    assert intake.dropped_per_key == {"*": 7}
    assert Intake(0).keys_max == KEYS_MAX > 4 * 1000  # a large fleet's keys fit


def test_reserved_keys_get_in_past_a_flood_and_reservations_are_bounded():
    intake = Intake(0, queue_max_bytes=0, key_max_bytes=0, keys_max=3)
    for i in range(10):
        intake(bus.Received(_Sample(keys.state(f"x{i}"))))
    intake.reserve([keys.state("r0"), keys.RUN_INFO])
    intake(bus.Received(_Sample(keys.state("r0"))))
    intake(bus.Received(_Sample(keys.state("r1"))))  # not reserved: out
    assert [item[0] for item in intake.take()][-1] == keys.state("r0")
    assert intake.dropped_new_keys == 8
    intake.reserve([keys.state(f"y{i}") for i in range(10)])  # at most keys_max in all
    intake(bus.Received(_Sample(keys.state("y0"))))
    intake(bus.Received(_Sample(keys.state("y1"))))
    assert intake.dropped_new_keys == 9


@contextlib.contextmanager
def _recorder_of_keys(router, client, tmp_path, keys_max: int = 100):
    """A recorder process bounded at ``keys_max`` keys, alive; the dict it yields holds its
    closing statistics once it stopped (SIGTERM, exit 0)."""
    cmd = [sys.executable, "-m", "services.recorder", "--mode", "client", "--connect", router,
           "--out", str(tmp_path / "keys.mcap"), "--keys-max", str(keys_max)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    stats: dict = {}
    try:
        _wait_alive(client, proc)
        time.sleep(0.5)
        yield stats
    finally:
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-2000:]
    stats.update(json.loads(stdout))


def _state_of(robot: str) -> m.State:
    return m.State(robot=robot, seq=0, stamp_ns=time.time_ns(), k=0, t=0.0,
                   pose=[0.0, 0.0, 0.0], slip_measured=[0.0, 0.0], V_applied=[0.0, 0.0],
                   status="ok")  # fmt: skip


@pytest.mark.network
def test_made_up_keys_heard_first_cannot_keep_the_run_out_of_its_record(router, client,
                                                                        tmp_path):  # fmt: skip
    """Found by an adversarial run: made-up keys filled a recorder's keys before the plant
    started, and the run's announcement, states and events were dropped as new keys (the
    demo still said ok). The run's own keys are kept: the announcement's and the services'
    events from the start, its agents' once the announcement passed."""
    with _recorder_of_keys(router, client, tmp_path) as stats:
        junk = m.encode(m.Event(seq=0, stamp_ns=time.time_ns(), service="x", kind="x", text=""))
        for i in range(500):
            client.put(f"tubempc/x{i}/state", junk,
                       congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        time.sleep(0.5)
        info = m.RunInfo(seq=0, stamp_ns=time.time_ns(), scenario={}, robots=("r0",),
                         clock="realtime")  # fmt: skip
        client.put(keys.RUN_INFO, m.encode(info))
        time.sleep(0.3)
        client.put(keys.state("r0"), m.encode(_state_of("r0")))
        ev = m.Event(seq=0, stamp_ns=time.time_ns(), service="plant", kind="finished", text="{}")
        client.put(keys.events("plant"), m.encode(ev))
        time.sleep(1.0)
    assert stats["dropped_new_keys"] >= 400
    for key in (keys.RUN_INFO, keys.state("r0"), keys.events("plant")):
        assert stats["channels"].get(key) == 1, key


@pytest.mark.network
def test_made_up_keys_cannot_grow_a_real_recorder(router, client, tmp_path):
    """5000 made-up robot ids, one valid state each, into a recorder bounded at 100 keys: it
    records 100 keys' channels, counts the rest as dropped new keys, and a key it already
    records still gets through after the flood."""
    with _recorder_of_keys(router, client, tmp_path) as stats:
        first = bus.state_publisher(client, "r0")
        bus.put_message(first, _state_of("r0"))
        time.sleep(0.3)
        for i in range(5000):
            client.put(keys.state(f"made{i}"), m.encode(_state_of(f"made{i}")),
                       congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        time.sleep(0.5)
        bus.put_message(first, _state_of("r0"))  # after the flood
        time.sleep(1.0)
    states = [k for k in stats["channels"] if k.endswith("/state")]
    assert len(stats["channels"]) <= 100 and stats["channels"][keys.state("r0")] == 2
    assert stats["dropped_new_keys"] >= 5000 - 100 and stats["keys_max"] == 100
    assert len(states) < 100


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_flood_of_large_payloads_keeps_a_real_recorder_within_its_memory_bound(
    router, client, tmp_path
):
    """600 decode-heavy 1 MiB payloads as fast as the router takes them, into a recorder
    process whose queue is bounded at 24 MiB (8 MiB per key): its peak resident memory grows
    by no more than the bound plus a fixed allowance (Zenoh's own buffers for 1 MiB messages,
    measured at ~37 MB with every sample dropped; one decode, ~8 MB), what it drops is counted
    per key, and another key still gets through. (Bounded in messages only, the same flood
    took a recorder from 55 MB to 729 MB.)"""
    bound, per_key, allowance = 24 << 20, 8 << 20, 96 << 20
    out = tmp_path / "flood.mcap"
    cmd = [sys.executable, "-m", "services.recorder", "--mode", "client", "--connect", router,
           "--out", str(out), "--queue-max-bytes", str(bound),
           "--key-max-bytes", str(per_key)]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    drops: list[int] = []

    def on_event(sample) -> None:
        ev = m.decode(sample.payload.to_bytes(), m.Event)
        if ev.kind == "dropped":
            drops.append(json.loads(ev.text)["total"])

    sub = client.declare_subscriber(keys.events("recorder"), on_event)
    try:
        _wait_alive(client, proc)
        time.sleep(0.5)
        base_kb = _vm_kb(proc.pid, "VmRSS")
        payload = _heavy_payload()
        key = keys.diag("r0")
        pub = client.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        n = 600
        for _ in range(n):
            pub.put(payload)
        marker = m.Diagnostics(robot="r1", seq=0, stamp_ns=time.time_ns(), k=0,
                               qp_status="solved", qp_iterations=1, qp_time_ms=0.1,
                               tube_time_ms=0.1, fallback="none", tube_support=[0.1],
                               tightened_x_b=[0.1], tightened_u_b=[0.1],
                               nominal_state=[0, 0, 0])  # fmt: skip
        bus.put_message(bus.diagnostics_publisher(client, "r1"), marker)  # after the flood
        wait_until(lambda: drops, "a dropped event", 30)
        for _ in range(60):  # until the drops stop growing (the flood is through)
            seen = len(drops)
            time.sleep(0.5)
            if len(drops) == seen:
                break
        peak_kb = _vm_kb(proc.pid, "VmHWM")
    finally:
        sub.undeclare()
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-2000:]
    stats = json.loads(stdout)
    growth = (peak_kb - base_kb) * 1024
    print(f"\nflood: {n} x {len(payload)} B; recorder RSS {base_kb / 1024:.0f} MB -> peak "
          f"{peak_kb / 1024:.0f} MB (+{growth / 2**20:.0f} MiB; bound {bound >> 20} MiB, "
          f"allowance {allowance >> 20} MiB); dropped {stats['dropped']} "
          f"{stats['dropped_per_key']}; queued at most {stats['queued_bytes_max'] / 2**20:.1f} "
          "MiB")  # fmt: skip
    assert stats["received"] >= n + 1
    assert stats["dropped"] > 0 and stats["dropped_per_key"] == {key: stats["dropped"]}
    assert stats["queued_bytes_max"] <= bound
    assert stats["written"] == stats["received"] - stats["dropped"] + 1  # nothing unaccounted
    assert stats["channels"].get(keys.diag("r1")) == 1  # another key still got through
    assert growth <= bound + allowance, growth


def test_a_second_run_info_is_counted_not_a_replacement(tmp_path):
    """The first RunInfo goes to the metadata; another one is kept on the record and counted
    (the service reports it as a ``run_info_conflict`` Event), never used in its place."""
    first = m.RunInfo(seq=0, stamp_ns=1, scenario={"name": "a"}, robots=("r0",),
                      clock="lockstep", run="aa")  # fmt: skip
    forged = m.RunInfo(seq=0, stamp_ns=2, scenario={"name": "b"}, robots=("r0",),
                       clock="lockstep", run="bb")  # fmt: skip
    items = [(keys.RUN_INFO, m.encode(msg), None, 10 + i)
             for i, msg in enumerate([first, first, forged])]  # fmt: skip
    writer, _ = _run_writer(tmp_path / "ri.mcap", items)
    assert writer.run_info_conflicts == 1  # (the same one again is no conflict)
    report = rec.scan(tmp_path / "ri.mcap")
    assert json.loads(report.metadata["tubempc.run_info"]["scenario"]) == {"name": "a"}
    assert report.channels[keys.RUN_INFO] == 3


def test_a_recorder_started_after_the_plant_records_the_run_s_announcement(router, client,
                                                                            tmp_path):  # fmt: skip
    """A recorder (re)started while the plant runs asks the plant's queryable for the run's
    announcement, so its file (a restart's new part) alone says what ran."""
    from tubempc.analysis.load import load
    from tubempc.kinds.robot import RobotSpec
    from tubempc.scenario import load_scenario

    info = m.RunInfo(seq=0, stamp_ns=1, scenario=RobotSpec(load_scenario("smoke")).describe(),
                     robots=("r0",), clock="lockstep", run="0123456789abcdef")  # fmt: skip
    payload = m.encode(info)
    answering = bus.serve(client, keys.RUN_INFO, lambda: payload)  # the plant's queryable
    out = tmp_path / "late.mcap"
    proc = _start_recorder(router, out, 0.2, tmp_path)
    try:
        _wait_alive(client, proc)
        wait_until(lambda: rec.scan(out).channels.get(keys.RUN_INFO), "the run info recorded", 10.0)
        _stop(proc)
    finally:
        bus.close(answering)
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert rec.scan(out).channels.get(keys.RUN_INFO) == 1
    run = load(out)  # the file alone says what ran
    assert run.described and run.spec.name == "smoke"


def test_key_expressions_match_as_zenoh_s():
    assert keys.matches("tubempc/run/info", "tubempc/**")
    assert keys.matches("tubempc/r0/state", "tubempc/*/state")
    assert keys.matches("tubempc/r12/cmd", "tubempc/r$*/cmd")
    assert not keys.matches("tubempc/run/info", "tubempc/*/state")
    assert not keys.matches("tubempc/a/b/state", "tubempc/*/state")
