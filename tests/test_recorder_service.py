"""The recorder service against a real Zenoh router on 127.0.0.1 (separate processes)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest

from services import bus
from services import recorder as recorder_service
from tubempc import keys
from tubempc import messages as m
from tubempc import recording as rec

pytestmark = pytest.mark.network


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


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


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
        _wait(lambda: alive.is_set() or proc.poll() is not None, timeout_s, "the recorder")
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
        _wait(lambda p=pub: p.matching_status.matching, 10, "the recorder's subscription")
    return pubs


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
        _wait(ready.is_set, 20, "the recorder")
        pub, make = _publishers(client)[keys.state("r1")]
        for i in range(500):
            bus.put_message(pub, make(i))
        _wait(lambda: any(e.kind == "dropped" for e in events), 10, "a drop event")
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
