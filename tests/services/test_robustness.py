"""Regression tests of the reviewer's robustness findings: odd msgpack keys, a recorder writer
that must survive one bad sample, plant/controller callbacks that never raise, signals while
waiting for peers, a controller serving a new plant run, malformed endpoints, OS errors in the
CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import msgpack
import pytest
from _waiting import wait_until
from hypothesis import given, settings
from hypothesis import strategies as st

from services import bus
from services import controller as controller_service
from services import plant as plant_service
from services import recorder as recorder_service
from services.common import EXIT_NO_RESTART
from services.launcher import free_port
from tubempc.errors import MessageError, RecordingError
from tubempc.loop.intake import Intake
from tubempc.scenario import load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec

CLI_TIMEOUT_S = 60


def _state(robot: str = "r0", seq: int = 0, k: int = 0, stamp_ns: int | None = None) -> m.State:
    return m.State(
        robot=robot,
        seq=seq,
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
        k=k,
        t=0.35 * k,
        pose=[0.0, 0.0, 0.0],
        slip_measured=[0.1, 0.1],
        V_applied=[0.0, 0.0],
        status="ok",
    )


def _cli(*argv: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services", *argv],
        capture_output=True,
        text=True,
        timeout=CLI_TIMEOUT_S,
        cwd=cwd,
    )


def _assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str,
                           code: int = 1) -> None:  # fmt: skip
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert lines[0].startswith("tubempc "), lines
    for needle in needles:
        assert needle in lines[0], lines


# --------------------------------------------------------------------------- 1. decode
def _state_map() -> dict:
    return msgpack.unpackb(m.encode(_state()), raw=False)


ODD_KEYS = [
    {b"extra": 1, "extra2": 2},  # bytes and str extras: sorted() mixed types
    {b"robot": "r0"},  # a bytes twin of a real field
    {b"\xff\xfe": 1},  # bytes that are not UTF-8
    {"zz": 1, b"aa": 2, b"bb": 3},
]


@pytest.mark.parametrize("extra", ODD_KEYS, ids=range(len(ODD_KEYS)))
def test_decode_mixed_key_types_raise_message_error(extra):
    obj = _state_map()
    obj.update(extra)
    with pytest.raises(MessageError) as info:
        m.decode(msgpack.packb(obj, use_bin_type=True), m.State)
    assert info.value.field


@pytest.mark.parametrize(
    "payload",
    [
        msgpack.packb({1: "x", "_t": "State"}),  # int key
        msgpack.packb({None: 1, "_t": "State"}),  # None key
        msgpack.packb({1.5: 1}),  # float key
        msgpack.packb({(1, 2): 1}),  # array key
        msgpack.packb({b"_t": b"State", b"_v": 1}, use_bin_type=True),  # all keys bytes
    ],
    ids=["int", "none", "float", "array", "bytes-only"],
)
def test_decode_non_str_keys_raise_message_error(payload):
    with pytest.raises(MessageError):
        m.decode(payload)


def test_decode_nested_bytes_keys_raise_message_error():
    info = m.RunInfo(seq=0, stamp_ns=1, scenario={}, robots=("r0",), clock="lockstep")
    obj = msgpack.unpackb(m.encode(info), raw=False)
    obj["scenario"] = {b"a": {b"b": 1}, "c": {1: 2}}
    with pytest.raises(MessageError):
        m.decode(msgpack.packb(obj, use_bin_type=True))


_odd_key = st.one_of(
    st.text(max_size=8), st.binary(max_size=8), st.integers(-(2**63), 2**64 - 1), st.none()
)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(_odd_key, st.one_of(st.integers(0, 9), st.binary(max_size=4)), max_size=4))
def test_decode_never_raises_anything_but_message_error(extra):
    obj: dict = _state_map()
    obj.update(extra)
    payload = msgpack.packb(obj, use_bin_type=True)
    try:
        m.decode(payload)
    except MessageError:
        pass


def test_decode_wraps_unexpected_check_errors(monkeypatch):
    def boom(*args):
        raise TypeError("a check that blew up")

    payload = m.encode(_state())
    monkeypatch.setattr(m, "_admit", boom)  # the rules after the field types
    with pytest.raises(MessageError) as info:
        m.decode(payload)
    assert isinstance(info.value.__cause__, TypeError)


# --------------------------------------------------------------------------- 2. recorder
def _run_writer(tmp_path, items):
    recorder = rec.RotatingRecorder(tmp_path / "w.mcap", flush_interval_s=0.1)
    recorder.start()
    intake = Intake(100)
    writer = recorder_service._Writer(intake, recorder, tick_s=0.01)
    writer.start()
    for item in items:
        intake.queue.put(item)
    intake.queue.put(recorder_service._STOP)
    writer.join(timeout=30)
    recorder.finish()
    return writer, recorder


def test_recorder_writer_survives_an_unexpected_exception(tmp_path, monkeypatch):
    real = recorder_service._Writer._validate

    def validate(key, payload):
        if key == keys.state("r1"):
            raise RuntimeError("unexpected")
        return real(key, payload)

    monkeypatch.setattr(recorder_service._Writer, "_validate", staticmethod(validate))
    now = time.time_ns()
    items = [
        (keys.state("r0"), m.encode(_state("r0", 0, 0)), None, now),
        (keys.state("r1"), m.encode(_state("r1", 0, 0)), None, now),
        (keys.state("r0"), m.encode(_state("r0", 1, 1)), None, now),
    ]
    writer, recorder = _run_writer(tmp_path, items)
    assert not writer.is_alive()
    assert writer.error is None and writer.consumed_stop
    assert writer.invalid == 1
    assert recorder.channel_counts[keys.state("r0")] == 2
    assert recorder.channel_counts[rec.INVALID_TOPIC] == 1


def test_recorder_writer_fatal_error_is_recorded(tmp_path, monkeypatch):
    def broken(self):
        raise RuntimeError("the file went away")

    monkeypatch.setattr(rec.RotatingRecorder, "maybe_flush", broken)
    recorder = rec.RotatingRecorder(tmp_path / "w.mcap", flush_interval_s=0.1)
    recorder.start()
    writer = recorder_service._Writer(Intake(10), recorder, tick_s=0.01)
    writer.start()
    writer.join(timeout=30)  # no stop sentinel: it ends only by its error
    recorder.finish()
    assert not writer.is_alive()
    assert isinstance(writer.error, RuntimeError)
    assert not writer.consumed_stop


def test_recorder_refuses_a_directory_as_out(tmp_path):
    stop = threading.Event()
    timer = threading.Timer(5.0, stop.set)  # bound: a recorder that accepted it would stop
    timer.start()
    try:
        with pytest.raises(RecordingError, match="directory"):
            recorder_service.main(_local_peer(), tmp_path, stop_event=stop)
    finally:
        timer.cancel()
    assert list(tmp_path.iterdir()) == []


def test_recorder_cli_refuses_a_directory_as_out(tmp_path):
    proc = _cli("recorder", "--mode", "peer", "--listen", "tcp/127.0.0.1:0", "--out", str(tmp_path))
    _assert_one_line_error(proc, "directory")


def _local_peer(port: int | None = None) -> object:
    return bus.make_config("peer", listen=[f"tcp/127.0.0.1:{port or free_port()}"])


@pytest.mark.network
def test_recorder_bad_key_expr_leaves_no_unfinished_file(tmp_path):
    out = tmp_path / "run.mcap"
    with pytest.raises(bus.ZenohError):
        recorder_service.main(_local_peer(), out, key_expr="a//b", stop_event=threading.Event())
    assert list(tmp_path.glob("*.mcap")) == []  # no started, never finished file


@pytest.mark.network
def test_recorder_not_clean_when_the_writer_died(tmp_path, monkeypatch):
    def broken(self):
        raise RuntimeError("the file went away")

    monkeypatch.setattr(rec.RotatingRecorder, "maybe_flush", broken)
    out = tmp_path / "run.mcap"
    stop = threading.Event()
    timer = threading.Timer(10.0, stop.set)  # bound: the loop must end without it
    timer.start()
    try:
        with pytest.raises(RecordingError, match="went away"):
            recorder_service.main(_local_peer(), out, stop_event=stop, flush_interval_s=0.1)
    finally:
        timer.cancel()
    stats = json.loads(recorder_service.stats_path_for(out).read_text())
    assert stats["clean"] is False and "went away" in stats["error"]


# --------------------------------------------------------------------------- 3. plant
class _Payload:
    def __bytes__(self):
        raise RuntimeError("a payload that cannot be read")


def test_plant_inbox_counts_any_exception_as_invalid():
    from tubempc.loop.plant import CommandInbox

    inbox = CommandInbox(["r0"])
    inbox.put(keys.cmd("r0"), _Payload())  # must not raise
    inbox.put(12345, b"\x00")  # a key that is not even a string
    invalid, stale, future, last = inbox.counts()
    assert (invalid, stale, future) == (2, 0, 0) and last


def test_plant_wait_all_returns_when_stopped():
    from tubempc.loop.plant import CommandInbox

    inbox = CommandInbox(["r0"])
    stop = threading.Event()
    # the deadline is an hour away: only the stop can end the wait within the join's bound
    waiter = threading.Thread(
        target=inbox.wait_all, args=(["r0"], 0, time.monotonic() + 3600.0, stop), daemon=True
    )
    waiter.start()
    assert waiter.is_alive()  # waiting: no command came, no stop yet
    stop.set()
    waiter.join(timeout=30)
    assert not waiter.is_alive()


@pytest.mark.network
def test_plant_stopped_while_waiting_for_peers_returns_normally():
    stop = threading.Event()
    events: list[m.Event] = []
    port = free_port()
    result: dict = {}

    def run():
        try:
            result["stats"] = plant_service.main(
                _local_peer(port),
                load_scenario("smoke"),
                require=("controller",),
                wait_peers_s=60.0,
                stop_event=stop,
            )
        except BaseException as e:  # noqa: BLE001 - reported below
            result["error"] = e

    conf = bus.make_config("peer", connect=[f"tcp/127.0.0.1:{port}"])
    with bus.open_session(conf) as session:
        sub = session.declare_subscriber(
            keys.events("plant"), lambda s: events.append(m.decode(bytes(s.payload), m.Event))
        )
        thread = threading.Thread(target=run, daemon=True)
        t0 = time.monotonic()
        thread.start()
        deadline = time.monotonic() + 20
        while not any(e.kind == "started" for e in events) and time.monotonic() < deadline:
            time.sleep(0.05)
            if time.monotonic() - t0 > 2.0:
                break
        stop.set()
        thread.join(timeout=30)
        time.sleep(0.3)
        sub.undeclare()
    assert not thread.is_alive()
    assert "error" not in result, result
    assert result["stats"].steps == 0
    assert any(e.kind == "stopped" for e in events), [e.kind for e in events]


# --------------------------------------------------------------------------- 4. controller
class _Controller:
    """A live ``lf`` controller service listening on 127.0.0.1, in a thread."""

    def __init__(self, **kwargs):
        self.port = free_port()
        self.stop, self.ready = threading.Event(), threading.Event()
        self.result: dict = {}
        self.kwargs = kwargs

    def __enter__(self):
        def run():
            try:
                self.result["stats"] = controller_service.main(
                    _local_peer(self.port),
                    load_scenario("smoke"),
                    controller="lf",
                    stop_event=self.stop,
                    ready_event=self.ready,
                    **self.kwargs,
                )
            except BaseException as e:  # noqa: BLE001 - reported by the test
                self.result["error"] = e

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert self.ready.wait(30), self.result
        return self

    def connect(self):
        return bus.make_config("peer", connect=[f"tcp/127.0.0.1:{self.port}"])

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=30)
        assert not self.thread.is_alive()

    @property
    def stats(self) -> controller_service.ControllerStats:
        assert "error" not in self.result, self.result
        return self.result["stats"]


def _commands_of(session, robot: str) -> tuple[list, object]:
    """The commands for ``robot`` as they come (a list), and the subscriber that fills it."""
    cmds: list[m.Command] = []
    sub = session.declare_subscriber(
        keys.cmd(robot), lambda s: cmds.append(m.decode(bytes(s.payload), m.Command))
    )
    return cmds, sub


def _wait_matching(pub) -> None:
    assert wait_until(lambda: pub.matching_status.matching), "no subscriber matched"


@pytest.mark.network
def test_controller_counts_any_state_exception_as_invalid(monkeypatch):
    real = keys.robot_of

    def robot_of(key):
        if key == keys.state("r9"):
            raise RuntimeError("unexpected")
        return real(key)

    monkeypatch.setattr(controller_service.keys, "robot_of", robot_of)
    with _Controller() as ctl, bus.open_session(ctl.connect()) as session:
        cmds, sub = _commands_of(session, "r0")
        bad, good = bus.state_publisher(session, "r9"), bus.state_publisher(session, "r0")
        _wait_matching(good)
        bus.put_message(bad, _state("r9"))
        time.sleep(0.3)
        bus.put_message(good, _state("r0"))
        assert wait_until(lambda: bool(cmds)), "the controller stopped answering"
        sub.undeclare()
    assert ctl.stats.invalid_states == 1 and ctl.stats.commands >= 1


@pytest.mark.network
def test_a_flood_on_one_robot_s_key_is_dropped_and_the_others_are_answered(monkeypatch):
    """The controller's intake is bounded per key: a peer that floods one robot's key (it may
    hold the run's credentials) while the loop is busy costs that key its samples beyond
    the bound, counted, and neither the controller's memory nor the other robots."""
    monkeypatch.setattr(controller_service, "INBOX_KEY_MAX_BYTES", 4096)
    real, slow = controller_service._Serving.serve, threading.Event()

    def serve(self, batch):  # the first batch takes 0.5 s: the flood comes meanwhile
        if not slow.is_set():
            slow.set()
            time.sleep(0.5)
        return real(self, batch)

    monkeypatch.setattr(controller_service._Serving, "serve", serve)
    with _Controller() as ctl, bus.open_session(ctl.connect()) as session:
        cmds, sub = _commands_of(session, "r0")
        flood, good = bus.state_publisher(session, "r9"), bus.state_publisher(session, "r0")
        _wait_matching(good)
        bus.put_message(good, _state("r0", seq=0, k=0))
        assert wait_until(slow.is_set), "the controller took nothing"
        payload = m.encode(_state("r9"))
        for _ in range(2000):
            bus.put_bytes(flood, payload)
        bus.put_message(good, _state("r0", seq=1, k=1))
        assert wait_until(lambda: [c.k for c in cmds] == [0, 1]), [c.k for c in cmds]
        sub.undeclare()
    stats = ctl.stats
    assert stats.dropped_samples >= 1900, stats  # ~4096 / (state + overhead) kept, the rest not
    assert stats.errors == 0


@pytest.mark.network
def test_a_controller_waiting_for_its_run_keeps_a_bounded_number_of_announcements(monkeypatch):
    """While a controller waits for the plant's announcement, any process may flood the key:
    what waits to be read is bounded (dropped beyond it), and the real announcement, when it
    comes, is taken."""
    made: list = []

    class Counted(Intake):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(controller_service, "Intake", Counted)
    monkeypatch.setattr(controller_service, "ANNOUNCEMENTS_MAX", 4)
    port = free_port()
    scenario = load_scenario("smoke")
    real = m.encode(m.RunInfo(seq=0, stamp_ns=time.time_ns(), scenario=scenario.to_dict(),
                              robots=("r0",), clock="lockstep", run="a" * 16))  # fmt: skip
    with bus.open_session(_local_peer(port)) as waiting, bus.open_session(
            bus.make_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as flooder:  # fmt: skip
        got: dict = {}
        thread = threading.Thread(target=lambda: got.setdefault("run", controller_service.
                                  await_run(waiting, timeout_s=30, poll_s=0.5)), daemon=True)
        thread.start()
        assert wait_until(lambda: bool(made)), "await_run subscribed to nothing"
        pub = bus.run_info_publisher(flooder)
        _wait_matching(pub)
        for _ in range(500):
            bus.put_bytes(pub, b"\x81\xa2_t\xa3bad")  # no RunInfo: refused when read
        assert wait_until(lambda: made[0].dropped > 0), "the flood was all kept"
        deadline = time.monotonic() + 20
        while thread.is_alive() and time.monotonic() < deadline:
            bus.put_bytes(pub, real)  # (the plant announces again until it is heard)
            thread.join(0.2)
    assert not thread.is_alive() and "run" in got
    spec, payload = got["run"]
    assert spec.name == "smoke" and payload == real
    assert made[0].dropped >= 400 and made[0].queue_max == 4


@pytest.mark.network
def test_controller_serves_a_new_plant_run():
    events: list[m.Event] = []
    with _Controller(robots=["r0"]) as ctl, bus.open_session(ctl.connect()) as session:
        cmds, sub = _commands_of(session, "r0")
        ev = session.declare_subscriber(
            "tubempc/events/**", lambda s: events.append(m.decode(bytes(s.payload), m.Event))
        )
        pub = bus.state_publisher(session, "r0")
        _wait_matching(pub)
        for run in range(2):  # the same plant, run twice: each starts at k = 0, seq = 0
            for k in range(4):
                n = len(cmds)
                bus.put_message(pub, _state("r0", seq=k, k=k))
                assert wait_until(lambda n=n: len(cmds) > n), (run, k, [c.k for c in cmds])
        time.sleep(0.2)
        sub.undeclare()
        ev.undeclare()
    assert [c.k for c in cmds] == [0, 1, 2, 3, 0, 1, 2, 3]
    assert ctl.stats.resets == 1
    assert any(e.kind == "new_run" for e in events), [e.kind for e in events]


@pytest.mark.network
def test_controller_reports_a_lost_plant():
    events: list[m.Event] = []
    with _Controller() as ctl, bus.open_session(ctl.connect()) as session:
        ev = session.declare_subscriber(
            "tubempc/events/**", lambda s: events.append(m.decode(bytes(s.payload), m.Event))
        )
        with bus.open_session(ctl.connect()) as fake_plant:
            token = bus.declare_alive(fake_plant, "plant")
            time.sleep(0.5)
            token.undeclare()
        assert wait_until(lambda: any(e.kind == "peer_lost" for e in events), timeout_s=15.0), [
            e.kind for e in events
        ]
        ev.undeclare()
    assert ctl.stats.plant_lost >= 1


# --------------------------------------------------------------------------- 5. endpoints
@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/300.1.1.1:1",
        "foo/bar",
        "tcp/localhost",
        "tcp/127.0.0.1:0",
        "tcp/127.0.0.1:65536",
        "tcp/127.0.0.1:x",
        "tcp/:7447",
        "tcp/::1:7447",
        "tcp/[::1]",
        "tcp",
        "",
        "tcp/bad_host!:7447",
    ],
)
def test_make_config_refuses_malformed_endpoints(endpoint):
    with pytest.raises(ValueError, match="endpoint"):
        bus.make_config("client", connect=[endpoint])


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tcp/localhost:7447",
        "tcp/[::1]:7447",
        "udp/127.0.0.1:7447",
        "tls/localhost:7447#iface=lo",
        "quic/127.0.0.1:7447",
        "ws/127.0.0.1:8080",
        "unixsock-stream/some/socket",
        # a well-formed name that does not resolve (yet): a container's router, say; services
        # must start in any order and wait for it, so names are not resolved here
        "tcp/no-such-host.invalid:7447",
    ],
)
def test_make_config_accepts_good_endpoints(endpoint):
    bus.make_config("client", connect=[endpoint])


def test_listen_allows_port_zero_connect_does_not():
    bus.make_config("peer", listen=["tcp/127.0.0.1:0"])
    with pytest.raises(ValueError):
        bus.make_config("peer", connect=["tcp/127.0.0.1:0"])


@pytest.mark.parametrize("endpoint", ["tcp/300.1.1.1:1", "foo/bar", "tcp/localhost"])
def test_controller_cli_refuses_malformed_connect(endpoint):
    proc = _cli("controller", "--scenario", "smoke", "--connect", endpoint)
    # what it was given cannot work: a supervisor is told not to restart it
    _assert_one_line_error(proc, endpoint, code=EXIT_NO_RESTART)


# --------------------------------------------------------------------------- 6. CLI OSError
def test_design_once_out_directory_is_one_line_error(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    proc = _cli("design", "--scenario", "smoke", "--once", "--out", str(out))
    _assert_one_line_error(proc, "tubempc design: error:")


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_report_output_directory_is_one_line_error(tmp_path):
    run = tmp_path / "run"
    demo = subprocess.run(
        [sys.executable, "-m", "services", "demo", "--scenario", "smoke"]
        + ["--out", str(run), "--no-report"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert demo.returncode == 0, demo.stderr[-2000:]
    target = tmp_path / "a-directory"
    target.mkdir()
    proc = _cli("report", str(run / "run.mcap"), "-o", str(target))
    _assert_one_line_error(proc, "tubempc report: error:")


def test_cli_main_turns_oserror_into_one_line(monkeypatch, capsys):
    from services import cli

    def raise_permission(args):
        raise PermissionError(13, "Permission denied", "somewhere")

    parser = cli.build_parser()
    args = parser.parse_args(["bench", "--quick"])
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    monkeypatch.setattr(parser, "parse_args", lambda argv=None: args)
    args.func = raise_permission
    assert cli.main(["bench"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["tubempc bench: error: [Errno 13] Permission denied: 'somewhere'"]
