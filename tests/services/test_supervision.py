"""Supervision per host (``services.supervisors``, ``tubempc hosts``): the systemd units and
the compose file of each host of a topology.

The units are checked by systemd's own parser (``systemd-analyze verify``: a setting it does
not know, a command that is not there, fail), then *run*: the three hosts of a topology on
127.0.0.1, each unit started as systemd starts it (``tests/_units.py``: its credentials, its
environment file, ``$NOTIFY_SOCKET``, its watchdog) — the run equals ``simulate`` bit for
bit, every service says it is ready once its token is declared and pings its watchdog from
its own loop; a controller whose loop is stuck is killed by the watchdog, restarted, and the
run ends with 0 violations (slow). The compose files are read by compose itself in the
docker tier (``tests/test_docker.py``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _require import unavailable
from _topology import ENV, HOSTS, MAKE_CERTS, generate
from _units import Manager, read_unit

from services.common import notify_systemd
from tubempc.analysis.load import load
from tubempc.scenario import load_scenario
from tubempc.sim import simulate

TUBEMPC = str(Path(sys.executable).parent / "tubempc")


def test_every_host_gets_a_unit_per_service_and_a_compose_file(tmp_path):
    out = generate(tmp_path, TUBEMPC)
    names = {h: sorted(p.name for p in (out / h / "systemd").iterdir())
             for h in ("robot", "edge", "ops")}  # fmt: skip
    assert names == {
        "robot": ["tubempc-plant.service", "tubempc-recorder.service", "tubempc-router.service"],
        "edge": ["tubempc-controller.service", "tubempc-design.service",
                 "tubempc-router.service"],
        "ops": ["tubempc-recorder.service", "tubempc-router.service"],
    }  # fmt: skip
    controller = read_unit(out / "edge" / "systemd" / "tubempc-controller.service")
    # its own credentials only, its own user, restarted unless it stopped on its input
    assert controller["LoadCredential"] == [
        "controller.json:%E/tubempc/secrets/controller.json"]
    assert controller["DynamicUser"] == ["yes"] and controller["WatchdogSec"] == ["5"]
    assert controller["RestartPreventExitStatus"] == ["3"]
    router = read_unit(out / "edge" / "systemd" / "tubempc-router.service")
    assert sorted(v.split(":")[0] for v in router["LoadCredential"]) == [
        "ca.pem", "credentials.txt", "router.json", "router.key", "router.pem"]
    assert "WatchdogSec" not in router  # (no loop of its own to beat)
    for host in ("robot", "edge", "ops"):
        for unit in (out / host / "systemd").iterdir():
            assert str(tmp_path) not in unit.read_text()  # the credentials by specifier
        doc = json.loads((out / host / "compose.yaml").read_text().split("\n", 2)[2])
        assert set(doc["services"]) == {u.name.removeprefix("tubempc-").removesuffix(".service")
                                        for u in (out / host / "systemd").iterdir()}  # fmt: skip
        for name, svc in doc["services"].items():
            assert svc["network_mode"] == "host"
            if name != "router":
                assert "--beat-within" in svc["healthcheck"]["test"] or name == "router"


def test_the_units_pass_systemds_own_checks(tmp_path):
    if shutil.which("systemd-analyze") is None:
        unavailable("systemd-analyze (Debian: apt-get install systemd) checks the units")
    out = generate(tmp_path, TUBEMPC)
    units = sorted((out).glob("*/systemd/*.service"))
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, units)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    # and it does fail on what it should: an unknown restart rule, a command not there
    bad = tmp_path / "tubempc-bad.service"
    bad.write_text(units[0].read_text().replace("Restart=on-failure", "Restart=sometimes")
                   .replace(TUBEMPC, "/nonexistent/tubempc"))  # fmt: skip
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", str(bad)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode != 0 and "not executable" in done.stderr
    assert "restart specifier" in done.stderr


def test_systemd_is_told_ready_and_pinged(tmp_path, monkeypatch):
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    assert notify_systemd("READY=1") and sock.recv(64) == b"READY=1"
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "gone"))
    assert not notify_systemd("WATCHDOG=1")  # never raises: the service goes on
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not notify_systemd("READY=1")
    sock.close()


def _install(out: Path, tmp: Path, host: str, env: str) -> Path:
    """A host's /etc/tubempc as the docs say: its secrets and its tubempc.env."""
    etc = tmp / "hosts" / host / "etc"
    shutil.copytree(out / host / "secrets", etc / "tubempc" / "secrets")
    (etc / "tubempc" / "tubempc.env").write_text(env)
    return etc


def _run_units(tmp: Path, env: str, during=None, out: Path | None = None, hosts=HOSTS,
               wrap: dict | None = None) -> dict:  # fmt: skip
    """Every host's units of ``out`` (default: :func:`generate`'s three on 127.0.0.1), each
    host's started as systemd would (``wrap``: host → the command prefix that puts a process
    on it), until the robot host's plant ends."""
    out = out if out is not None else generate(tmp, TUBEMPC)
    managers = {}
    try:
        for host in hosts:
            etc = _install(out, tmp, host, env)
            managers[host] = Manager(tmp / "hosts" / host, etc, (wrap or {}).get(host, ()))
            managers[host].start(out / host / "systemd" / "tubempc-router.service")
        for host in [h for h in hosts if h != "robot"] + ["robot"]:
            for unit in sorted((out / host / "systemd").iterdir()):
                if unit.name != "tubempc-router.service":
                    managers[host].start(unit)
        plant = managers["robot"].units["tubempc-plant"]
        deadline = time.monotonic() + 240
        while plant.proc.poll() is None and time.monotonic() < deadline:
            if during is not None:
                during(managers)
            time.sleep(0.2)
        assert plant.proc.poll() == 0, plant.log.read_text()[-3000:]
    finally:
        for m in managers.values():
            m.stop()
    return managers


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_three_hosts_run_by_their_units_equal_simulate(tmp_path):
    managers = _run_units(tmp_path, ENV)
    units = {u.name: u for m in managers.values() for u in m.units.values()}
    for name, u in units.items():
        said = [n for _, n in u.notices]
        assert "READY=1" in said, (name, u.log.read_text()[-2000:])
        if name != "tubempc-router":
            assert "WATCHDOG=1" in said, name  # from its own loop
        assert u.watchdog_kills == 0 and u.starts == 1, (name, u.exit_codes)
    robot = tmp_path / "hosts" / "robot" / "state" / "tubempc-recorder" / "run.mcap"
    run = load(robot)
    sim = simulate(load_scenario("smoke"), "online")
    r0 = run.robots["r0"]
    assert np.array_equal(r0.V_req, sim.V_req) and np.array_equal(r0.e, sim.e)
    assert run.coverage()["vouches"]
    ops = load(tmp_path / "hosts" / "ops" / "state" / "tubempc-recorder" / "run.mcap")
    assert np.array_equal(ops.robots["r0"].e, sim.e)  # the ops host saw it all too


@pytest.mark.slow
@pytest.mark.network
def test_a_stuck_controller_is_restarted_by_its_watchdog(tmp_path):
    """The controller's loop blocked for good (SIGUSR1: its session and token live on) in a
    realtime run: no ping for 5 s, SIGABRT, restarted; the plant safe-stops meanwhile and
    the run ends with 0 violations."""
    env = ENV.replace("--clock lockstep", "--clock realtime --speed 2").replace(
        "TUBEMPC_SCENARIO=smoke", f"TUBEMPC_SCENARIO={_long_smoke(tmp_path)}")
    blocked = []

    def during(managers):
        c = managers["edge"].units["tubempc-controller"]
        if not blocked and c.ready_at is not None and time.monotonic() - c.ready_at > 3:
            os.kill(c.proc.pid, signal.SIGUSR1)
            blocked.append(time.monotonic())

    managers = _run_units(tmp_path, env, during)
    c = managers["edge"].units["tubempc-controller"]
    assert blocked and c.watchdog_kills == 1 and c.starts == 2, c.exit_codes
    assert c.exit_codes[0] == -signal.SIGABRT
    run = load(tmp_path / "hosts" / "robot" / "state" / "tubempc-recorder" / "run.mcap")
    met = run.metrics()
    assert met["constraint_violations"]["state"] == 0, met
    states = run.robots["r0"].run_states().values()
    assert any(s.status == "safe_stop" for s in states)
    assert max(states, key=lambda s: s.k).status == "done" and run.coverage()["vouches"]


def _long_smoke(tmp: Path) -> Path:
    import tubempc

    text = (Path(tubempc.__file__).parent / "scenarios" / "smoke.toml").read_text()
    path = tmp / "smoke120.toml"
    path.write_text(text.replace("steps = 20", "steps = 120"))
    return path


FOUR_HOSTS = """
[robot]
roles = ["plant", "recorder"]
listen = "tcp/127.0.0.1:7447"
link_listen = "tls/10.201.0.1:7448"

[edge]
roles = ["designer", "controller"]
listen = "tcp/127.0.0.1:7447"
link_listen = "tls/0.0.0.0:7448"
connect = { robot = "tls/10.201.0.1:7448" }
fleet = { controller0 = ["p0r*"] }

[ops]
roles = ["recorder", "observer"]
listen = "tcp/127.0.0.1:7447"
connect = { edge = "tls/10.202.0.1:7448" }

[shard]
roles = ["controller"]
listen = "tcp/127.0.0.1:7447"
connect = { edge = "tls/10.203.0.1:7448" }
fleet = { controller1 = ["p1r*"] }
"""


@pytest.mark.network
@pytest.mark.slow  # network namespaces: the slow tier
def test_four_hosts_in_namespaces_run_by_their_units(tmp_path):
    """The robot, edge, ops and second-shard hosts, each a network namespace with its own
    loopback (every router listens on its host's 127.0.0.1:7447, as the shipped topology), the
    edge joined to each other host by a link of its own; each host runs the units
    ``tubempc hosts`` made for it, secured, as systemd runs them. The plant's two robots are
    named by shard; each is served by its shard's controller (``controller0`` on the edge,
    ``controller1`` one more link away), both recordings hold every step, and robot p0r0
    equals ``simulate`` bit for bit."""
    from _netns import namespaces

    from services.cli import main

    if shutil.which("openssl") is None:
        unavailable("openssl is needed to make the test's certificates")
    certs = tmp_path / "certs"
    subprocess.run(["sh", str(MAKE_CERTS), str(certs), "10.201.0.1", "10.202.0.1",
                    "10.203.0.1"],
                   env={**os.environ, "ROUTERS": "robot-router edge-router ops-router "
                        "shard-router", "CLIENTS": "stranger"},
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    topology = tmp_path / "four.toml"
    topology.write_text(FOUR_HOSTS)
    out = tmp_path / "out"
    assert main(["hosts", str(topology), "--certs", str(certs), "--out", str(out), "--exec",
                 TUBEMPC]) == 0  # fmt: skip
    assert sorted(p.name for p in (out / "shard" / "systemd").iterdir()) == [
        "tubempc-controller1.service", "tubempc-router.service"]
    env = ("TUBEMPC_SCENARIO=smoke\nTUBEMPC_PLANT_ARGS=--clock lockstep --robots 2 --shards 2 "
           "--require controller0,controller1,recorder --wait-peers 120\n")
    links = [("robot", "edge", "10.201.0.1/24", "10.201.0.2/24"),
             ("ops", "edge", "10.202.0.2/24", "10.202.0.1/24"),
             ("shard", "edge", "10.203.0.2/24", "10.203.0.1/24")]
    hosts = ("robot", "edge", "ops", "shard")
    with namespaces(list(hosts), links) as (ns, _):
        wrap = {h: ("ip", "netns", "exec", ns[h]) for h in hosts}
        managers = _run_units(tmp_path, env, out=out, hosts=hosts, wrap=wrap)
    for m in managers.values():
        for u in m.units.values():
            assert u.starts == 1 and "READY=1" in [n for _, n in u.notices], u.name
    sim = simulate(load_scenario("smoke"), "online")
    for where in ("robot", "ops"):
        run = load(tmp_path / "hosts" / where / "state" / "tubempc-recorder" / "run.mcap")
        assert sorted(run.robots) == ["p0r0", "p1r1"], where
        assert run.coverage()["vouches"], (where, run.coverage())
        p0 = run.robots["p0r0"]
        assert np.array_equal(p0.V_req, sim.V_req) and np.array_equal(p0.e, sim.e), where
    served = {e.service for e in run.events if e.kind == "started"}
    assert {"controller0", "controller1"} <= served
