"""`tubempc router`: a real router process on 127.0.0.1 says so when it asks no one for
credentials, and is silent about it when it authenticates (the per-run secrets of the demo)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest

from services.launcher import run_secrets
from services.router import OPEN_WARNING

pytestmark = pytest.mark.network


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _router_stderr(*args: str) -> tuple[str, int | None]:
    """Start the router, wait until it listens (at most 20 s), stop it: its stderr."""
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services", "router", "--listen", f"tcp/127.0.0.1:{port}", *args],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and proc.poll() is None:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        running = proc.poll()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    return err, running


def test_an_open_router_warns(tmp_path):
    err, running = _router_stderr()
    assert running is None, err
    assert OPEN_WARNING in err


def test_a_router_that_authenticates_does_not_warn(tmp_path):
    secrets = run_secrets(tmp_path, "tcp/127.0.0.1:7447")
    err, running = _router_stderr("--config", str(secrets["router"]))
    assert running is None, err
    assert "warning" not in err


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_the_router_logs_links_refusals_and_denials(tmp_path):
    """A secured router process at the default ``--log-level info``: a wrong password is a
    refused link with its address, the controller's credentials putting a state (its role
    may not) a denial naming user, action and key; the sessions' links opened and closed."""
    import json

    from services import bus

    port = _free_port()
    secrets = run_secrets(tmp_path, f"tcp/127.0.0.1:{port}")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services", "router", "--listen", f"tcp/127.0.0.1:{port}",
         "--config", str(secrets["router"])],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip

    def conf(role: str, password: str | None = None) -> object:
        auth = json.loads(secrets[role].read_text())["transport"]["auth"]["usrpwd"]
        return bus.make_config("client", connect=[f"tcp/127.0.0.1:{port}"],
                               credentials=(auth["user"], password or auth["password"]),
                               connect_timeout_ms=3000)  # fmt: skip

    got: list[str] = []
    try:
        deadline = time.monotonic() + 20.0
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline and proc.poll() is None, "router did not listen"
            time.sleep(0.05)
        with pytest.raises(bus.ZenohError):
            with bus.open_session(conf("controller", password="guessed")):
                pass
        with bus.open_session(conf("recorder")) as rec:
            sub = bus.subscribe(rec, "tubempc/**", lambda r: got.append(r.key))
            with bus.open_session(conf("controller")) as ctl:
                time.sleep(0.3)
                ctl.put("tubempc/r0/state", b"x")  # (a session's put: no publisher's
                ctl.put("tubempc/r0/cmd", b"x")  # matching filter)
                time.sleep(0.5)
            bus.close(sub)
        time.sleep(0.3)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert got == ["tubempc/r0/cmd"], got  # (the denial is real)
    lines = [line.split(" ", 3)[3] for line in err.splitlines()
             if line.startswith("tubempc router: 20")]  # fmt: skip
    refused = [x for x in lines if x.startswith("link refused") and "handshake" not in x]
    # (the test's own probe of the port: a connection closed before the handshake)
    assert any(x.endswith("closed before the handshake") for x in lines), err
    # (the client tries again within its connect timeout: one refusal a try)
    assert refused and all(x.endswith(": wrong password") for x in refused), err
    assert all("from 127.0.0.1:" in x for x in refused)
    denied = [x for x in lines if x.startswith("denied")]
    assert len(denied) == 1, err
    assert denied[0].startswith("denied        controller (session ")
    assert denied[0].endswith(" Put (ingress) on tubempc/r0/state")
    opened = [x for x in lines if x.startswith("link opened")]
    closed = [x for x in lines if x.startswith("link closed")]
    assert len(opened) == 2 and len(closed) == 2, err
