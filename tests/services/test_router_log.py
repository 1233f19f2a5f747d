"""The router's events from Zenoh's own log lines (tubempc.router_log): lines as Zenoh 1.10
writes them (colour codes included), in, one line per event out."""

from __future__ import annotations

import pytest

from tubempc.router_log import DENIED_EVERY_S, LEVELS, RouterLog, zenoh_filter

Z = "\x1b[2m2026-12-23T20:42:20.25{0:04d}Z\x1b[0m \x1b[34m{1}\x1b[0m {2} ThreadId({3:02d}) {4}"
ACC = "acc-0"
RX = "rx-0"
ZID = "7df827f012f4dcc0f016df53f7e28d60"
SUBJ = f"Interface(lo)+Username(controller)+Transport(Tcp)+{ZID}"
ACL = "zenoh::net::routing::interceptor::access_control"


def _line(i: int, level: str, thread: str, rest: str) -> str:
    return Z.format(i, level, thread, 5 if thread == ACC else 8, rest)


def _accepted(i: int, port: int) -> str:
    return _line(i, "DEBUG", ACC, "zenoh_link_tcp::unicast: Accepted TCP connection on "
                                  f"127.0.0.1:7447: 127.0.0.1:{port}")  # fmt: skip


def _decision(i: int, verdict: str, action: str, key: str, span: str = "") -> str:
    return _line(i, "TRACE", RX, f"demux{{zid=e62f5aa7 src=south:0:client/7df827f0:2}}{span}: "
                                 f"{ACL}: {ZID} on {SUBJ} is {verdict} to {action} (ingress) on "
                                 f"{key}")  # fmt: skip


SESSION = [
    _accepted(1, 53908),
    _line(2, "DEBUG", ACC, "zenoh_transport::unicast::manager: Will use Universal transport!"),
    _line(3, "DEBUG", ACC, f"zenoh_transport::unicast::manager: New transport opened between "
                           f"5109e2702ca7ae9e51efb69b8ac1c698 and {ZID} - whatami: client, sn "
                           "resolution: U32, initial sn: 87734106, qos: true"),  # fmt: skip
    _line(4, "DEBUG", ACC, f"zenoh_transport::unicast::establishment::accept: New transport "
                           f"link accepted from {ZID} to 5109e270: TransportLinkUnicast {{ link: "
                           "Link { src: tcp/127.0.0.1:7447, dst: tcp/127.0.0.1:53908 } }"),
    _accepted(5, 53924),
    _line(6, "DEBUG", ACC, "zenoh_transport::unicast::establishment::accept: UsrPwd extension - "
                           "Recv OpenSyn. Invalid password. at /root/.cargo/git/checkouts/zenoh/"
                           "io/zenoh-transport/src/unicast/establishment/ext/auth/usrpwd.rs:424."),
    _accepted(7, 53932),
    _line(8, "DEBUG", ACC, "zenoh_transport::unicast::establishment::accept: UsrPwd extension - "
                           "Recv OpenSyn. Invalid user. at /x/usrpwd.rs:418."),
    _accepted(9, 53944),
    _line(10, "DEBUG", ACC, "zenoh_transport::unicast::establishment::accept: UsrPwd extension - "
                            "Recv InitSyn. Expected extension. at /x/usrpwd.rs:380."),
    # Zenoh's evaluation of every action for a key it sees first: not attempts
    _line(11, "TRACE", RX, f"demux{{}}: {ACL}: ACL (ingress): caching permissions for "
                           "`tubempc` ..."),
    _decision(12, "unauthorized", "Query", "tubempc"),
    _decision(13, "unauthorized", "Put", "tubempc"),
    _decision(14, "authorized", "Declare Subscriber", "tubempc"),
    # the real traffic
    _decision(15, "authorized", "Put", "tubempc/r0/cmd"),
    _decision(16, "unauthorized", "Put", "tubempc/r0/state"),
    _line(17, "DEBUG", RX, "zenoh_transport::unicast::universal::link: RX task failed: Read error "
                           "on TCP link 127.0.0.1:7447 => 127.0.0.1:53908: early eof"),
    _line(18, "DEBUG", RX, "zenoh_transport::unicast::universal::transport: [5109e270] Closing "
                           f"transport with peer: {ZID}"),
]  # fmt: skip


def test_a_session_refusals_and_a_denial_one_line_each():
    log = RouterLog("info")
    out = [line for raw in SESSION for line in log.feed(raw, 0.0)]
    assert [line.split(" ", 1)[1] for line in out] == [
        "link opened   session 7df827f0 (client) from 127.0.0.1:53908",
        "link refused  from 127.0.0.1:53924: wrong password",
        "link refused  from 127.0.0.1:53932: unknown user",
        "link refused  from 127.0.0.1:53944: no credentials (the router asks for a user and "
        "password)",
        "denied        controller (session 7df827f0) Put (ingress) on tubempc/r0/state",
        "link closed   session 7df827f0",
    ]
    assert out[0].startswith("2026-12-23T20:42:20.250003Z ")  # Zenoh's own time stamp
    assert all("\x1b" not in line for line in out)


def test_a_flood_of_denials_is_reported_at_most_once_per_interval_with_its_count():
    log = RouterLog("info")
    denied = _decision(1, "unauthorized", "Put", "tubempc/r0/state")
    out = [log.feed(denied, t * 0.01) for t in range(1000)]  # 1000 in 10 s
    said = [(t, lines[0]) for t, lines in enumerate(out) if lines]
    every = int(DENIED_EVERY_S / 0.01)
    assert [t for t, _ in said] == [0, every]
    assert said[1][1].endswith(f"(and {every - 1} more since)")
    other = _decision(2, "unauthorized", "Put", "tubempc/r1/state")
    assert log.feed(other, 9.995)  # another key: its own first report


def test_warnings_always_and_the_whole_log_at_debug():
    warn = _line(1, "WARN", "net-0", "zenoh::net::runtime::orchestrator: Unable to open "
                                            "listener tcp/127.0.0.1:7447")  # fmt: skip
    chatter = _line(2, "DEBUG", RX, "zenoh::net::routing::dispatcher::resource: Register resource")
    assert RouterLog("warn").feed(warn, 0) and not RouterLog("warn").feed(SESSION[2], 0)
    assert RouterLog("info").feed(warn, 0) and not RouterLog("info").feed(chatter, 0)
    assert RouterLog("debug").feed(chatter, 0) == [chatter.replace("\x1b[2m", "")
                                                   .replace("\x1b[0m", "")
                                                   .replace("\x1b[34m", "")]  # fmt: skip


def test_levels_and_their_filters():
    assert LEVELS == ("error", "warn", "info", "debug", "trace")
    info = zenoh_filter("info").split(",")
    assert info[0] == "warn" and f"{ACL}=trace" in info
    assert "zenoh_transport::unicast::establishment=debug" in info
    assert zenoh_filter("debug") == "debug"
    with pytest.raises(ValueError, match="log level 'loud'"):
        RouterLog("loud")
