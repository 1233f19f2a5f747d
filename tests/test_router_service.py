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
