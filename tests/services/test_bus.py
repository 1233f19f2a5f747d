"""The Zenoh adapter's own rules (services.bus), on a real Zenoh session in one process."""

from __future__ import annotations

import threading
import time

import pytest
from _waiting import wait_until

from services import bus

pytestmark = pytest.mark.network


def test_a_queued_subscriber_hands_over_every_sample_in_order_on_its_own_thread():
    got, threads = [], set()

    def on_sample(r: bus.Received) -> None:
        got.append((r.key, r.payload))
        threads.add(threading.current_thread().name)

    with bus.open_session(bus.make_config("peer")) as session:
        sub = bus.subscribe_queued(session, "tubempc/*/state", on_sample, name="test-intake")
        pub = session.declare_publisher("tubempc/r1/state")
        other = session.declare_publisher("tubempc/r1/cmd")
        for i in range(500):
            pub.put(i.to_bytes(2, "little"))
            other.put(b"not mine")
        assert wait_until(lambda: len(got) == 500), len(got)
        assert got == [("tubempc/r1/state", i.to_bytes(2, "little")) for i in range(500)]
        assert threads == {"test-intake"}
        sub.undeclare()  # ends the thread
        assert wait_until(lambda: "test-intake" not in {t.name for t in threading.enumerate()})


def test_a_queued_subscriber_keeps_the_newest_samples_while_its_taker_is_busy():
    """While ``on_sample`` is held up the samples wait in Zenoh's ring; beyond its capacity
    the oldest go, and Zenoh's receiving never waits for Python."""
    release, got = threading.Event(), []

    def on_sample(r: bus.Received) -> None:
        got.append(int.from_bytes(r.payload, "little"))
        release.wait(10)

    with bus.open_session(bus.make_config("peer")) as session:
        sub = bus.subscribe_queued(session, "tubempc/*/state", on_sample, capacity=4)
        pub = session.declare_publisher("tubempc/r1/state")
        pub.put((0).to_bytes(2, "little"))
        assert wait_until(lambda: got == [0])
        for i in range(1, 11):  # (a put that waited for the taker would never end: it is
            pub.put(i.to_bytes(2, "little"))  # released only after this loop)
        release.set()
        assert wait_until(lambda: len(got) == 5), got
        assert got == [0, 7, 8, 9, 10]
        sub.undeclare()


def _peak_rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


@pytest.mark.network
def test_a_sample_beyond_the_message_bound_is_dropped_by_the_transport(tmp_path):
    """Trust, second round, finding 5: Zenoh reassembled a sample up to its default 1 GiB
    before `decode` looked at its size. A router and a subscriber made by `make_config` drop
    a 100 MB sample (put with BLOCK by a plain Zenoh client holding no limit of its own)
    before it reaches any service: it never arrives, the router's peak memory stays within
    tens of MB, and a sample within the bound still passes."""
    import zenoh

    from services.common import ServiceProcess
    from services.launcher import free_port, service_argv

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ServiceProcess("router", service_argv("router", "--listen", endpoint), tmp_path)
    got: list[int] = []
    try:
        conf = bus.make_config("client", [endpoint], connect_timeout_ms=20_000)
        with bus.open_session(conf) as session:
            sub = bus.subscribe(session, "tubempc/r0/state", lambda r: got.append(r.size))
            raw = zenoh.Config()
            raw.insert_json5("mode", '"client"')
            raw.insert_json5("connect/endpoints", f'["{endpoint}"]')
            raw.insert_json5("scouting/multicast/enabled", "false")
            with zenoh.open(raw) as attacker:
                time.sleep(0.5)
                before = _peak_rss_mb(router.proc.pid)
                pub = attacker.declare_publisher("tubempc/r0/state",
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(b"\x00" * (100 << 20))
                pub.put(b"\x01" * (512 << 10))  # within the bound
                deadline = time.monotonic() + 10
                while not got and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(0.5)
                after = _peak_rss_mb(router.proc.pid)
            bus.close(sub)
    finally:
        router.stop()
    assert got == [512 << 10], got
    assert after - before < 40, (before, after)


@pytest.mark.network
def test_half_open_links_by_a_stranger_keep_no_session_out():
    """Trust, second round, finding 3: 150 TCP links to the router that never start Zenoh's
    handshake (a stranger with no credentials) filled Zenoh's 100 pending slots, and every
    new session waited until the router gave up on them (10 s). A router made by
    ``make_config`` lets a session in while all 150 are still pending: none of them has been
    closed by the router when the session opens."""
    import socket

    from services.launcher import free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        time.sleep(0.3)
        links = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(150)]
        try:
            time.sleep(0.2)
            with bus.open_session(bus.make_config("client", [endpoint])) as session:
                assert bus.zid(session)

                def closed(s) -> bool:
                    s.setblocking(False)
                    try:
                        return s.recv(1) == b""
                    except BlockingIOError:
                        return False

                assert sum(closed(s) for s in links) == 0  # it got in beside them all
        finally:
            for s in links:
                s.close()


def test_a_configuration_file_names_its_files_relative_to_itself(tmp_path, monkeypatch):
    """A router's dictionary and certificates named relative to its configuration file are
    found beside it, whatever the working directory (a host's secrets copied anywhere, or
    loaded as a systemd unit's credentials); absolute paths stay as they are."""
    import json

    d = tmp_path / "secrets"
    d.mkdir()
    (d / "router.json").write_text(json.dumps({
        "mode": "router",
        "transport": {"auth": {"usrpwd": {"dictionary_file": "credentials.txt"}},
                      "link": {"tls": {"root_ca_certificate": "/abs/ca.pem",
                                       "listen_private_key": "router.key"}}},
    }))  # fmt: skip
    monkeypatch.chdir(tmp_path)
    conf = bus.make_config(config_file=str(d / "router.json"))

    def get(key):
        return json.loads(conf.get_json(key))

    assert get("transport/auth/usrpwd/dictionary_file") == str(d / "credentials.txt")
    assert get("transport/link/tls/listen_private_key") == str(d / "router.key")
    assert get("transport/link/tls/root_ca_certificate") == "/abs/ca.pem"
    assert get("transport/unicast/accept_pending") == bus.ACCEPT_PENDING  # a router's bound
