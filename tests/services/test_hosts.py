"""A deployment across two routers (``services.hosts``): a robot host (its router, the plant,
the recorder) and an edge host (its router, the design service, the controller), the routers
linked by mutual TLS plus a password, each router's access control holding its own roles and,
for the link, only what the roles of the two sides may send.

On 127.0.0.1 (two routers, two ports): the run equals ``simulate`` bit for bit; the designer's
credentials see no state and move nothing; a stranger without the CA's certificate, or with
a certificate of another CA, opens no link; a role's credentials of one host are refused by
the other's router. In network namespaces (slow): the same with the link cut for 3 s and for
15 s (past the 10 s lease), each ending with 0 violations and commands back within 2 s."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from _netns import namespaces, stop
from _require import unavailable

import tubempc
from services import bus
from services.hosts import Host, read_topology, router_user, write_hosts
from services.launcher import free_port, service_argv
from tubempc import access
from tubempc.analysis.load import load
from tubempc.errors import ScenarioError
from tubempc.scenario import load_scenario
from tubempc.sim import simulate
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec

MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "security" / "make-certs.sh"
ROBOT_ROLES = ("plant", "recorder", "observer")
MARK = [-1.25, 1.25]  # the set-points of a command that must not be applied
EDGE_ROLES = ("designer", "controller")


# ---------------------------------------------------------------------------- the rules
def _rules(link: str, here, there) -> dict[tuple[str, str], set[str]]:
    out: dict[tuple[str, str], set[str]] = {}
    for r in access.link_rules(link, here, there):
        for msg in r["messages"]:
            out.setdefault((r["flows"][0], msg), set()).update(r["key_exprs"])
    return out


def test_a_link_carries_what_its_two_sides_may_send_and_nothing_else():
    robot = _rules("edge-router", ROBOT_ROLES, EDGE_ROLES)  # the robot router's link rules
    assert robot[("egress", "put")] >= {"tubempc/*/state", "tubempc/run/info"}
    assert not any("cmd" in k for k in robot[("egress", "put")])  # no command leaves it
    assert robot[("ingress", "put")] >= {"tubempc/*/cmd", "tubempc/*/diag", "tubempc/design/info"}
    assert not any("state" in k for k in robot[("ingress", "put")])  # no state comes in
    assert robot[("ingress", "query")] == {keys.DESIGN, keys.RUN_INFO}
    assert robot[("egress", "reply")] == {"tubempc/run/info"}  # the plant's announcement
    assert ("ingress", "reply") not in robot or "tubempc/run/info" not in robot[("ingress",
                                                                                "reply")]
    edge = _rules("robot-router", EDGE_ROLES, ROBOT_ROLES)
    assert edge[("ingress", "put")] == robot[("egress", "put")]  # the two ends agree
    assert edge[("egress", "put")] == robot[("ingress", "put")]
    # a controller bound to its robots: only its robots' commands cross
    bound = access.link_rules("robot-router", ["designer"], ROBOT_ROLES,
                              here_fleet={"controller0": ["r0", "r1"]})  # fmt: skip
    puts = {k for r in bound if r["flows"] == ["egress"] and "put" in r["messages"]
            for k in r["key_exprs"]}  # fmt: skip
    assert {"tubempc/r0/cmd", "tubempc/r1/cmd"} <= puts and "tubempc/*/cmd" not in puts


def _certs(tmp: Path, *names: str, routers=("robot-router", "edge-router")) -> Path:
    if shutil.which("openssl") is None:
        unavailable("openssl is needed to make the test's certificates")
    out = tmp / "certs"
    subprocess.run(["sh", str(MAKE_CERTS), str(out), *names],
                   env={**os.environ, "ROUTERS": " ".join(routers), "CLIENTS": "stranger"},
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    return out


def _hosts(robot_ip: str, edge_ip: str, ports: tuple[int, int, int]) -> list[Host]:
    pr, pl, pe = ports
    return [
        Host("robot", ROBOT_ROLES, f"tcp/{robot_ip}:{pr}", link_listen=f"tls/{robot_ip}:{pl}"),
        Host("edge", EDGE_ROLES, f"tcp/{edge_ip}:{pe}",
             connect={"robot": f"tls/{robot_ip}:{pl}"}),  # fmt: skip
    ]


def test_every_host_gets_its_own_secrets_and_no_fixed_path(tmp_path):
    certs = _certs(tmp_path, "10.0.0.1")
    files = write_hosts(tmp_path / "out", _hosts("10.0.0.1", "10.0.0.2", (7447, 7448, 7447)),
                        certs)  # fmt: skip
    assert set(files) == {"robot", "edge"}
    assert set(files["robot"]) == {"router", *ROBOT_ROLES}
    assert set(files["edge"]) == {"router", *EDGE_ROLES}
    robot = json.loads(files["robot"]["router"].read_text())
    edge = json.loads(files["edge"]["router"].read_text())
    assert robot["listen"]["endpoints"] == ["tcp/10.0.0.1:7447", "tls/10.0.0.1:7448"]
    assert edge["connect"]["endpoints"] == ["tls/10.0.0.1:7448"]
    dictionary = files["robot"]["router"].parent / robot["transport"]["auth"]["usrpwd"][
        "dictionary_file"]  # (named relative to the configuration)
    users = {line.split(":")[0] for line in dictionary.read_text().split()}
    assert users == {*ROBOT_ROLES, router_user("edge")}  # (no edge role may log in here)
    assert edge["transport"]["auth"]["usrpwd"]["user"] == router_user("edge")
    subjects = {s["id"]: s for s in robot["access_control"]["subjects"]}
    assert subjects["edge-router"] == {"id": "edge-router", "cert_common_names": ["edge-router"],
                                       "usernames": ["edge-router"]}  # fmt: skip
    tls = edge["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "ca.pem"
    for host in files:
        for path in (tmp_path / "out" / host / "secrets").iterdir():
            assert path.stat().st_mode & 0o777 == 0o600
            assert str(tmp_path) not in path.read_text()  # no path of the machine that made it
    with pytest.raises(ScenarioError, match="no certificate .*make-certs") as e:
        write_hosts(tmp_path / "again", _hosts("10.0.0.1", "10.0.0.2", (7447, 7448, 7447)),
                    tmp_path / "nowhere")  # fmt: skip
    assert e.value.field == "certs"


# ---------------------------------------------------------------------------- a real run
class _Deployment:
    """The two hosts' routers and services as processes (``wrap``: the command prefix that
    runs a process on a host, e.g. ``ip netns exec``)."""

    def __init__(self, tmp: Path, files: dict, wrap=None):
        self.tmp, self.files = tmp, files
        self.wrap = wrap or {"robot": [], "edge": []}
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        (tmp / "logs").mkdir(exist_ok=True)

    def start(self, name: str, host: str, *argv: str, role: str | None = None) -> None:
        conf = ["--config", str(self.files[host][role])] if role else []
        self.argv[name] = [*self.wrap[host], *service_argv(argv[0], *conf, *argv[1:])]
        self._spawn(name)

    def _spawn(self, name: str) -> None:
        log = self.tmp / "logs" / f"{name}.log"
        self.procs[name] = subprocess.Popen(self.argv[name], stdout=subprocess.PIPE,
                                            stderr=open(log, "a"), text=True)  # fmt: skip

    def kill(self, name: str) -> None:
        self.procs[name].kill()
        self.procs[name].wait(10)

    def restart(self, name: str) -> None:
        self._spawn(name)

    def routers(self) -> None:
        for host in ("robot", "edge"):
            self.start(f"router-{host}", host, "router", "--config",
                       str(self.files[host]["router"]))  # fmt: skip

    def services(self, scenario: str, *plant_args: str) -> None:
        out = self.tmp
        self.start("design", "edge", "design", "--scenario", scenario, "--out",
                   str(out / "design.json"), "--cache-dir", str(out / "cache"), role="designer")
        self.start("controller", "edge", "controller", "--scenario", scenario, role="controller")
        self.start("recorder", "robot", "recorder", "--out", str(out / "run.mcap"),
                   "--flush-interval", "0.2", role="recorder")  # fmt: skip
        self.start("plant", "robot", "plant", "--scenario", scenario, "--require",
                   "controller,recorder,designer", "--wait-peers", "60", *plant_args,
                   role="plant")  # fmt: skip

    def log(self, name: str) -> str:
        return (self.tmp / "logs" / f"{name}.log").read_text(errors="replace")[-3000:]

    def stop(self) -> None:
        for proc in reversed(list(self.procs.values())):
            stop(proc)


def _session_conf(files, host: str, role: str, endpoint: str | None = None):
    doc = json.loads(files[host][role].read_text())
    auth = doc["transport"]["auth"]["usrpwd"]
    return bus.make_config("client", connect=[endpoint or doc["connect"]["endpoints"][0]],
                           credentials=(auth["user"], auth["password"]),
                           connect_timeout_ms=3000)  # fmt: skip


def _tls_client(certs: Path, endpoint: str, name: str | None):
    """A client of the link's TLS port: with the certificate ``name`` of ``certs`` (or none)."""
    doc = {"mode": "client", "connect": {"endpoints": [endpoint], "timeout_ms": 3000},
           "scouting": {"multicast": {"enabled": False}},
           "transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem")}}}}
    if name:
        doc["transport"]["link"]["tls"].update(
            enable_mtls=True, connect_certificate=str(certs / f"{name}.pem"),
            connect_private_key=str(certs / f"{name}.key"))  # fmt: skip
    path = certs.parent / f"client-{name or 'none'}-{uuid.uuid4().hex[:6]}.json"
    path.write_text(json.dumps(doc))
    return bus.make_config(config_file=str(path))


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_two_routers_linked_run_the_loop_and_keep_their_rules(tmp_path):
    certs = _certs(tmp_path, "127.0.0.1", "localhost")
    ports = (free_port(), free_port(), free_port())
    files = write_hosts(tmp_path / "out", _hosts("127.0.0.1", "127.0.0.1", ports), certs)
    dep = _Deployment(tmp_path, files)
    seen: list[str] = []
    try:
        dep.routers()
        time.sleep(1.0)
        # the designer's credentials, on its own (edge) router: they may read no state
        # the designer's credentials, on its own (edge) router: they may read no state and
        # command nothing (a command of theirs for every step, all through the run)
        with bus.open_session(_session_conf(files, "edge", "designer")) as spy, \
                bus.open_session(_session_conf(files, "edge", "designer")) as forger:
            sub = bus.subscribe(spy, "tubempc/**", lambda r: seen.append(r.key))
            dep.services("smoke")
            plant = dep.procs["plant"]
            deadline = time.monotonic() + 120
            while plant.poll() is None and time.monotonic() < deadline:
                for k in range(25):
                    forger.put(keys.cmd("r0"), m.encode(m.Command(
                        robot="r0", seq=k, stamp_ns=time.time_ns(), k=k, V=MARK, u=[0.0, 0.0],
                        e=[0.0, 0.0, 0.0], status="ok", step_time_ms=0.1, design_hash="x")))
                time.sleep(0.05)
            assert plant.wait(timeout=5) == 0, dep.log("plant") + dep.log("controller")
            bus.close(sub)
        stats = json.loads(plant.stdout.read().strip().splitlines()[-1])
        # a role of one host is no user of the other host's router
        with pytest.raises(bus.ZenohError):
            with bus.open_session(_session_conf(files, "edge", "designer",
                                                f"tcp/127.0.0.1:{ports[0]}")):  # fmt: skip
                pass
        # a stranger on the link's port: no certificate, or one of another CA
        link = f"tls/127.0.0.1:{ports[1]}"
        with pytest.raises(bus.ZenohError):
            with bus.open_session(_tls_client(certs, link, None)):
                pass
        other = _certs(tmp_path / "other", "127.0.0.1", routers=("edge-router",))
        with pytest.raises(bus.ZenohError):
            with bus.open_session(_tls_client(other, link, "edge-router")):
                pass
    finally:
        dep.stop()
    assert stats["safe_stops"] == 0 and stats["commands_applied"] == stats["steps"], stats
    # none of the designer's commands reached the plant (refused where its session landed)
    assert stats["invalid_commands"] == stats["foreign_commands"] == 0, stats
    assert stats["stale_commands"] == stats["future_commands"] == 0, stats
    assert not [k for k in seen if k.endswith("/state") or k.endswith("/cmd")], seen[:10]
    sc = load_scenario("smoke")
    sim = simulate(sc, "online")
    r0 = load(tmp_path / "run.mcap").robots["r0"]
    assert np.array_equal(r0.V_req, sim.V_req) and np.array_equal(r0.e, sim.e)
    robot_log = dep.log("router-robot")
    assert "link opened   session" in robot_log and "(router)" in robot_log, robot_log
    assert "link refused" in robot_log, robot_log  # the strangers


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_second_controller_host_serves_its_shard_through_the_edge(tmp_path):
    """Four hosts' worth on 127.0.0.1: the robot's (plant of 2 robots named by shard, the
    recorder), the edge (design, controller0 bound to shard p0), a shard host behind the edge
    (controller1 bound to shard p1). Every step of both robots is answered, each by its own
    shard's controller, and robot p0r0 equals ``simulate`` bit for bit."""
    certs = _certs(tmp_path, "127.0.0.1", routers=("robot-router", "edge-router",
                                                   "shard-router"))  # fmt: skip
    pr, pl, pe, ple, ps = (free_port() for _ in range(5))
    hosts = [
        Host("robot", ("plant", "recorder"), f"tcp/127.0.0.1:{pr}",
             link_listen=f"tls/127.0.0.1:{pl}"),
        Host("edge", ("designer", "controller"), f"tcp/127.0.0.1:{pe}",
             link_listen=f"tls/127.0.0.1:{ple}", connect={"robot": f"tls/127.0.0.1:{pl}"},
             fleet={"controller0": ["p0*"]}),
        Host("shard", ("controller",), f"tcp/127.0.0.1:{ps}",
             connect={"edge": f"tls/127.0.0.1:{ple}"}, fleet={"controller1": ["p1*"]}),
    ]  # fmt: skip
    files = write_hosts(tmp_path / "out", hosts, certs)
    assert set(files["shard"]) == {"router", "controller1"}
    dep = _Deployment(tmp_path, files, {"robot": [], "edge": [], "shard": []})
    try:
        dep.routers()
        dep.start("router-shard", "shard", "router", "--config", str(files["shard"]["router"]))
        time.sleep(1.0)
        dep.start("design", "edge", "design", "--scenario", "smoke", "--out",
                  str(tmp_path / "design.json"), "--cache-dir", str(tmp_path / "cache"),
                  role="designer")  # fmt: skip
        for i, host in ((0, "edge"), (1, "shard")):
            dep.start(f"controller{i}", host, "controller", "--scenario", "smoke", "--name",
                      f"controller{i}", "--fleet-prefix", f"p{i}r",
                      role=f"controller{i}")  # fmt: skip
        dep.start("recorder", "robot", "recorder", "--out", str(tmp_path / "run.mcap"),
                  "--flush-interval", "0.2", role="recorder")  # fmt: skip
        dep.start("plant", "robot", "plant", "--scenario", "smoke", "--robots", "2",
                  "--shards", "2", "--require", "controller0,controller1,recorder,designer",
                  "--wait-peers", "60", role="plant")  # fmt: skip
        plant = dep.procs["plant"]
        assert plant.wait(timeout=120) == 0, dep.log("plant") + dep.log("controller1")
        stats = json.loads(plant.stdout.read().strip().splitlines()[-1])
    finally:
        dep.stop()
    assert stats["safe_stops"] == 0 and stats["commands_applied"] == 2 * stats["steps"], stats
    run = load(tmp_path / "run.mcap")
    assert sorted(run.robots) == ["p0r0", "p1r1"]
    sim = simulate(load_scenario("smoke"), "online")
    p0 = run.robots["p0r0"]
    assert np.array_equal(p0.V_req, sim.V_req) and np.array_equal(p0.e, sim.e)
    served = {e.service for e in run.events if e.kind == "started"}
    assert {"controller0", "controller1"} <= served


# ---------------------------------------------------------------------------- namespaces
def _sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=20)


def _hosts_ns(with_ops: bool):
    """Namespaces ``robot`` (10.201.0.1) and ``edge`` (10.201.0.2) on one veth pair and,
    ``with_ops``, ``ops`` (10.202.0.2) on a second one to the edge (10.202.0.1)."""
    links = [("robot", "edge", "10.201.0.1/24", "10.201.0.2/24")]
    if with_ops:
        links.append(("ops", "edge", "10.202.0.2/24", "10.202.0.1/24"))
    return namespaces(["robot", "edge", *(["ops"] if with_ops else [])], links)


def _scenario(tmp: Path, steps: int) -> Path:
    text = (Path(tubempc.__file__).parent / "scenarios" / "smoke.toml").read_text()
    path = tmp / f"smoke{steps}.toml"
    path.write_text(text.replace("steps = 20", f"steps = {steps}"))
    return path


FAULTS = {
    "link cut 3 s": ("cut", 3.0),  # the sessions hold
    "link cut 15 s": ("cut", 15.0),  # past the 10 s lease: torn down, opened again
    "edge router killed": ("edge-router", 2.0),  # killed, started again 2 s later
    "controller killed": ("controller", 2.0),
}


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_fault_between_the_hosts_ends_back_on_the_path(tmp_path, fault):
    """The link between the robot's router and the edge router cut (3 s; 15 s, past the
    lease), the edge router or the controller killed and started again 2 s later: the plant
    holds, safe-stops, and is served again within 2 s of the link's or the service's return;
    0 violations; the robot-side recording vouches for the whole run."""
    what, cut_s = FAULTS[fault]
    # the long cut also has an ops host behind the edge, with a recorder of its own: it
    # misses what the cut kept from it, and says so
    ops = what == "cut" and cut_s > 10
    certs = _certs(tmp_path, "10.201.0.1", "10.202.0.1",
                   routers=("robot-router", "edge-router", "ops-router"))  # fmt: skip
    steps = 150 if cut_s > 10 else 90
    scenario = str(_scenario(tmp_path, steps))
    with _hosts_ns(ops) as (ns, ifaces):
        robot_if = ifaces["robot", "edge"]
        hosts = [
            Host("robot", ROBOT_ROLES, "tcp/10.201.0.1:7447", link_listen="tls/10.201.0.1:7448"),
            Host("edge", EDGE_ROLES, "tcp/10.201.0.2:7447",
                 link_listen="tls/10.202.0.1:7448" if ops else None,
                 connect={"robot": "tls/10.201.0.1:7448"}),
        ]  # fmt: skip
        if ops:
            hosts.append(Host("ops", ("recorder",), "tcp/10.202.0.2:7447",
                              connect={"edge": "tls/10.202.0.1:7448"}))  # fmt: skip
        files = write_hosts(tmp_path / "out", hosts, certs)
        wrap = {h: ["ip", "netns", "exec", ns[h]] for h in ns}
        dep = _Deployment(tmp_path, files, wrap)
        try:
            dep.routers()
            if ops:
                dep.start("router-ops", "ops", "router", "--config", str(files["ops"]["router"]))
                dep.start("recorder-ops", "ops", "recorder", "--out", str(tmp_path / "ops.mcap"),
                          "--flush-interval", "0.2", role="recorder")  # fmt: skip
            time.sleep(1.0)
            dep.services(scenario, "--clock", "realtime", "--speed", "2")
            out = tmp_path / "run.mcap"
            deadline = time.monotonic() + 90
            while not (out.exists() and _commands(out) >= 8):
                assert dep.procs["plant"].poll() is None, dep.log("plant")
                assert time.monotonic() < deadline, dep.log("plant") + dep.log("router-edge")
                time.sleep(0.2)
            cut_at = time.time_ns()
            if what == "cut":
                _sh("ip", "-n", ns["robot"], "link", "set", robot_if, "down")
                time.sleep(cut_s)
                _sh("ip", "-n", ns["robot"], "link", "set", robot_if, "up")
            else:
                name = {"edge-router": "router-edge", "controller": "controller"}[what]
                dep.kill(name)
                time.sleep(cut_s)
                dep.restart(name)
            back_at = time.time_ns()
            assert dep.procs["plant"].wait(timeout=240) == 0, dep.log("plant")
        finally:
            dep.stop()
    run = load(tmp_path / "run.mcap")
    r0 = run.robots["r0"]
    states = sorted(r0.run_states().values(), key=lambda s: s.k)
    met = run.metrics()
    assert met["constraint_violations"]["state"] == 0, met
    assert states[-1].status == "done"
    assert any(s.status == "safe_stop" for s in states if cut_at < s.stamp_ns < back_at)
    applied_after = [s.arrival_ns for s in states if s.arrival_ns > back_at]
    assert applied_after, "no command applied after the link came back"
    recovery_s = (min(applied_after) - back_at) * 1e-9
    cov = run.coverage()
    print(f"\n{fault}: commands back {recovery_s:.2f} s after its return; "
          f"{sum(s.status == 'safe_stop' for s in states)} safe-stop steps; "
          f"coverage: {cov['text']}")  # fmt: skip
    assert recovery_s <= 2.0, recovery_s
    assert cov["vouches"], cov
    if ops:  # the far recording: intact as a file, not the whole run, and says which steps
        far = load(tmp_path / "ops.mcap")
        far_cov = far.coverage()
        print(f"ops recording: {far_cov['text']}")
        assert far.report.complete and not far_cov["vouches"], far_cov
        lost = {k for h in far_cov["missing"] for k in range(h["from_k"], h["to_k"] + 1)}
        cut_steps = {s.k for s in states if cut_at < s.stamp_ns < back_at}
        assert lost and lost <= {s.k for s in states} and len(lost & cut_steps) >= len(lost) // 2
        assert far_cov["text"].startswith(f"incomplete: {len(lost)} states of r0 missing")
        # the loop latency is the plant's, wherever recorded
        near_k, near_ms = r0.loop_latency_by_step()
        far_k, far_ms = far.robots["r0"].loop_latency_by_step()
        near = dict(zip(near_k.tolist(), near_ms.tolist()))
        both = [(near[k], v) for k, v in zip(far_k.tolist(), far_ms.tolist()) if k in near]
        assert len(both) > steps // 2 and max(abs(a - b) for a, b in both) <= 1.0


def _commands(path: Path) -> int:
    return rec.scan(path).channels.get(keys.cmd("r0"), 0)



# ---------------------------------------------------------------------------- the file
SHIPPED = Path(__file__).resolve().parents[2] / "deploy" / "hosts" / "robot-edge-ops.toml"


def test_the_shipped_topology_makes_three_hosts_linked_in_a_chain(tmp_path):
    from services.cli import main

    hosts = read_topology(SHIPPED)
    assert [(h.name, h.roles, dict(h.connect)) for h in hosts] == [
        ("robot", ("plant", "recorder"), {}),
        ("edge", ("designer", "controller"), {"robot": "tls/robot.example:7448"}),
        ("ops", ("recorder", "observer"), {"edge": "tls/edge.example:7448"}),
    ]
    certs = _certs(tmp_path, "robot.example", "edge.example",
                   routers=("robot-router", "edge-router", "ops-router"))  # fmt: skip
    out = tmp_path / "out"
    assert main(["hosts", str(SHIPPED), "--certs", str(certs), "--out", str(out),
                 "--json"]) == 0  # fmt: skip
    edge = json.loads((out / "edge" / "secrets" / "router.json").read_text())
    # its files named relative to it, each host holding its own router's key only
    assert edge["transport"]["auth"]["usrpwd"]["dictionary_file"] == "credentials.txt"
    assert edge["transport"]["link"]["tls"]["listen_private_key"] == "router.key"
    assert (out / "edge" / "secrets" / "router.key").read_bytes() == \
        (certs / "edge-router.key").read_bytes()  # fmt: skip
    assert (out / "edge" / "secrets" / "router.key").stat().st_mode & 0o777 == 0o600
    # the edge forwards to ops what the robot's roles send (a chain): the states
    rules = {r["id"]: r for r in edge["access_control"]["rules"]}
    assert "tubempc/*/state" in rules["ops-router_egress_put"]["key_exprs"]
    assert "tubempc/*/state" in rules["robot-router_ingress_put"]["key_exprs"]
    assert "tubempc/*/state" not in rules["robot-router_egress_put"]["key_exprs"]


@pytest.mark.parametrize("text, field, match", [
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:7447"\nport = 1\n', "a.port", "unknown"),
    ('[a]\nroles = ["pilot"]\nlisten = "tcp/0.0.0.0:7447"\n', "a.roles", "roles among"),
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:99999"\n', "a.listen", "port"),
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:7447"\nlink_listen = "tcp/0.0.0.0:7448"\n',
     "a.link_listen", "TLS"),
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:7447"\nconnect = { b = "tls/b:7448" }\n',
     "topology", "no link_listen"),
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:7447"\n[b]\nroles = ["designer"]\n'
     'listen = "tcp/0.0.0.0:7447"\n', "topology", "must form a tree"),
    ("", "topology", "no host"),
    ("[a\n", "topology", "cannot read"),
    ('[a]\nroles = ["controller"]\nlisten = "tcp/0.0.0.0:7447"\n'
     'fleet = { c0 = ["p0r*", "r1"] }\n', "a.fleet.c0", "one prefix"),
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:7447"\nrate_limit = { agents = [] }\n',
     "a.rate_limit", "period_s"),
    ('[a]\nroles = ["plant"]\nlisten = "tcp/0.0.0.0:7447"\n'
     'rate_limit = { agents = ["r/0"], period_s = 0.35 }\n', "a.rate_limit.agents", "must match"),
])  # fmt: skip
def test_a_bad_topology_is_refused_by_field(tmp_path, text, field, match):
    from tubempc.errors import ScenarioError

    path = tmp_path / "hosts.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=match) as info:
        read_topology(path)
    assert info.value.field == field


@pytest.mark.network
def test_a_host_s_rate_limit_bounds_each_session_at_its_router(tmp_path):
    """``rate_limit = { agents, period_s }`` gives the host's router the realtime demo's rate
    bound: a session with the plant's credentials putting 2000 states of r0 as fast as it can
    gets a few per period through to a subscriber with the recorder's, and every state of
    another key it may not bound passes (the router opens with the section, as Zenoh reads
    it)."""
    certs = _certs(tmp_path, "127.0.0.1")
    port = free_port()
    hosts = [Host("robot", ROBOT_ROLES, f"tcp/127.0.0.1:{port}",
                  rate_limit=(("r0",), 0.35))]  # fmt: skip
    files = write_hosts(tmp_path / "out", hosts, certs)
    router_doc = json.loads(files["robot"]["router"].read_text())
    assert [r["key_expr"] for r in router_doc["downsampling"][0]["rules"]] == [
        "tubempc/r0/state", "tubempc/r0/cmd", "tubempc/r0/diag"]
    router = subprocess.Popen(service_argv("router", "--config", str(files["robot"]["router"])),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    got: dict[str, int] = {}
    try:
        with bus.open_session(_session_conf(files, "robot", "recorder")) as rec, \
                bus.open_session(_session_conf(files, "robot", "plant")) as plant:  # fmt: skip
            def count(r) -> None:
                got[r.key] = got.get(r.key, 0) + 1

            sub = bus.subscribe(rec, "tubempc/*/state", count)
            time.sleep(0.5)
            t0 = time.monotonic()
            for key in ("tubempc/r0/state", "tubempc/r1/state"):
                pub = bus.open_publisher(plant, key)
                for _ in range(2000):
                    bus.put_bytes(pub, b"x")
                bus.close(pub)
            elapsed = time.monotonic() - t0
            time.sleep(0.5)
            bus.close(sub)
    finally:
        stop(router)
    allowed = (elapsed / 0.35 + 1) * access.RATE_PER_PERIOD
    assert 1 <= got.get("tubempc/r0/state", 0) <= allowed + 2, (got, elapsed)
    assert got.get("tubempc/r1/state", 0) == 2000, got  # (no bound on it: all through)
