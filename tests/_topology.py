"""Three hosts of a deployment on 127.0.0.1 (robot, edge, ops; free ports), their files made
by ``tubempc hosts`` as a user makes them: shared by the units' test and the docker tier's
per-host compose test."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from _require import unavailable

from services.launcher import free_port

MAKE_CERTS = Path(__file__).resolve().parents[1] / "deploy" / "security" / "make-certs.sh"
HOSTS = ("robot", "edge", "ops")

ENV = ("TUBEMPC_SCENARIO=smoke\n"
       "TUBEMPC_PLANT_ARGS=--clock lockstep --robots 1 --require controller,recorder "
       "--wait-peers 300\n")  # fmt: skip
"""A host's ``tubempc.env`` for a lockstep run of the smoke scenario."""


def topology(tmp: Path) -> Path:
    p = {k: free_port() for k in ("robot", "robot_link", "edge", "edge_link", "ops")}
    path = tmp / "hosts.toml"
    path.write_text(f"""
[robot]
roles = ["plant", "recorder"]
listen = "tcp/127.0.0.1:{p['robot']}"
link_listen = "tls/127.0.0.1:{p['robot_link']}"

[edge]
roles = ["designer", "controller"]
listen = "tcp/127.0.0.1:{p['edge']}"
link_listen = "tls/127.0.0.1:{p['edge_link']}"
connect = {{ robot = "tls/127.0.0.1:{p['robot_link']}" }}

[ops]
roles = ["recorder", "observer"]
listen = "tcp/127.0.0.1:{p['ops']}"
connect = {{ edge = "tls/127.0.0.1:{p['edge_link']}" }}
""")
    return path


def generate(tmp: Path, tubempc: str) -> Path:
    """``tubempc hosts`` on :func:`topology` with certificates for 127.0.0.1: ``out/<host>/``."""
    from services.cli import main

    if shutil.which("openssl") is None:
        unavailable("openssl is needed to make the test's certificates")
    certs = tmp / "certs"
    subprocess.run(["sh", str(MAKE_CERTS), str(certs), "127.0.0.1"],
                   env={**os.environ, "ROUTERS": "robot-router edge-router ops-router",
                        "CLIENTS": "stranger"},
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    out = tmp / "out"
    assert main(["hosts", str(topology(tmp)), "--certs", str(certs), "--out", str(out),
                 "--exec", tubempc, "--json"]) == 0  # fmt: skip
    return out
