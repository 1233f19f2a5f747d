"""The deployment files (deploy/, docker/): what can be checked without a Docker engine.

- every Zenoh JSON5 file parses with ``zenoh.Config.from_file``; a router opens with
  ``deploy/zenoh/router.json5`` (listen endpoint moved to a free 127.0.0.1 port);
- ``deploy/docker-compose.yml`` is well-formed YAML (PyYAML if installed, else a strict parser
  of the subset the file uses) with the expected services; every ``command`` is a ``tubempc``
  sub-command with options the CLI's parser accepts; every healthcheck names a service's
  liveliness name; every mounted file exists; every ``${VAR}`` has a default and is
  documented; the Dockerfile's sources exist in the build context;
- the compose demo as local processes: the same command lines (router replaced by
  ``tubempc router --config deploy/zenoh/router.json5`` on 127.0.0.1, container paths by
  temporary directories), started in ``depends_on`` order with the healthchecks as gates, on
  the smoke scenario: the plant finishes and the recording holds every command.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh
from _netns import stop

from services import bus
from services.cli import build_parser
from services.launcher import free_port, service_argv

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
DOCKER = ROOT / "docker"
COMPOSE = DEPLOY / "docker-compose.yml"
ROUTER_OVERRIDE = DEPLOY / "docker-compose.tubempc-router.yml"
ROUTER_JSON5 = DEPLOY / "zenoh" / "router.json5"
CLIENT_JSON5 = DEPLOY / "zenoh" / "client.json5"
DOCS = ROOT / "docs" / "deployment.md"

TUBEMPC_SERVICES = {"design", "recorder", "controller", "plant"}
ROUTER_ENDPOINT = "tcp/router:7447"  # the router's name on the compose network
IMAGE = "${TUBEMPC_IMAGE:-tubempc:latest}"
BUILD = {
    "context": "..",
    "dockerfile": "docker/Dockerfile",
    "args": {
        "PYTHON_IMAGE": "${TUBEMPC_PYTHON_IMAGE:-python:3.11-slim}",
        "TUBEMPC_WHEELHOUSE": "${TUBEMPC_WHEELHOUSE:-}",
    },
}
# The healthcheck keys of Docker Engine 20.10 (start_interval needs Engine 25, and compose v2
# refuses to create the container on an older engine).
HEALTHCHECK_KEYS_ENGINE_20_10 = {"test", "interval", "timeout", "retries", "start_period"}


# --------------------------------------------------------------------------- YAML
_AMBIGUOUS = {"yes", "no", "on", "off", "y", "n", "null", "~"}
"""Plain scalars that YAML 1.1 and 1.2 readers read differently (compose's reader is YAML
1.2, PyYAML's 1.1): the committed files quote them."""


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a mapping key given twice (it keeps the last)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise ValueError(f"line {key_node.start_mark.line + 1}: duplicate key {key!r}")
            seen.add(key)
        return super().construct_mapping(node, deep)


def parse_yaml_strict(text: str):
    """A committed YAML file read by PyYAML (``yaml.safe_load``), with the rules the files
    keep on top: no anchors or aliases, no ambiguous plain scalars, no key twice; any fault
    (a tab, bad indentation, ...) a ValueError naming its line."""
    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            line = event.start_mark.line + 1
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None):
                raise ValueError(f"line {line}: anchors and aliases are not used here")
            if (isinstance(event, yaml.ScalarEvent) and event.style is None
                    and event.value.lower() in _AMBIGUOUS):  # fmt: skip
                raise ValueError(f"line {line}: ambiguous plain scalar {event.value!r}: quote it")
        return yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as exc:
        raise ValueError(str(exc)) from None


def load_compose(path: Path = COMPOSE) -> dict:
    return parse_yaml_strict(path.read_text())


_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(:?-)?([^}]*)\}")


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR:-default}`` interpolation (the only form the file may use)."""

    def sub(m: re.Match) -> str:
        name, op, default = m.groups()
        if op != ":-":
            raise ValueError(f"${{{name}}} without a ':-' default")
        return env.get(name) or default

    return _VAR.sub(sub, value)


def _commands(compose: dict) -> dict[str, list[str]]:
    return {name: svc["command"] for name, svc in compose["services"].items()}


# --------------------------------------------------------------------------- Zenoh configs
def test_every_zenoh_json5_file_parses():
    files = sorted(DEPLOY.rglob("*.json5"))
    assert ROUTER_JSON5 in files and CLIENT_JSON5 in files
    for f in files:
        conf = zenoh.Config.from_file(str(f))
        assert json.loads(conf.get_json("mode")) in ("router", "client"), f


def test_router_json5_settings():
    conf = zenoh.Config.from_file(str(ROUTER_JSON5))
    get = lambda key: json.loads(conf.get_json(key))  # noqa: E731
    assert get("mode") == "router"
    assert get("listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert get("scouting/multicast/enabled") is False
    assert get("timestamping/enabled") is True
    assert get("transport/link/tx/queue/size/real_time") == 16  # as services/bus.py sets it
    assert get("transport/unicast/accept_pending") == bus.ACCEPT_PENDING  # and these
    assert get("transport/unicast/accept_timeout") == bus.ACCEPT_TIMEOUT_MS
    assert get("transport/link/rx/max_message_size") == bus.MAX_MESSAGE_BYTES
    for name in ("router-auth.json5", "router-tls.json5", "router-mtls.json5"):
        sec = zenoh.Config.from_file(str(DEPLOY / "security" / name))
        assert json.loads(sec.get_json("transport/unicast/accept_pending")) == bus.ACCEPT_PENDING
        assert json.loads(sec.get_json("transport/link/rx/max_message_size")) == \
            bus.MAX_MESSAGE_BYTES


def test_client_json5_settings():
    conf = zenoh.Config.from_file(str(CLIENT_JSON5))
    get = lambda key: json.loads(conf.get_json(key))  # noqa: E731
    assert get("mode") == "client"
    assert get("connect/endpoints") == [ROUTER_ENDPOINT]
    assert get("connect/timeout_ms") == -1  # wait for the router: any start order
    assert get("scouting/multicast/enabled") is False
    assert get("transport/link/tx/queue/size/real_time") == 16


@pytest.mark.network
def test_a_router_opens_with_router_json5_and_routes():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config.from_file(str(ROUTER_JSON5))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    client = zenoh.Config.from_file(str(CLIENT_JSON5))
    client.insert_json5("connect/endpoints", json.dumps([endpoint]))
    client.insert_json5("connect/timeout_ms", "5000")
    got = []
    with zenoh.open(conf), zenoh.open(client) as a, zenoh.open(client) as b:
        sub = b.declare_subscriber("tubempc/test/ping", lambda s: got.append(s))
        pub = a.declare_publisher("tubempc/test/ping")
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            pub.put(b"ping")
            time.sleep(0.05)
        sub.undeclare()
    assert got, "no sample through the router of router.json5"
    assert got[0].timestamp is not None  # timestamping: the router stamps what it routes


# --------------------------------------------------------------------------- compose file
@pytest.mark.parametrize("bad, why", [
    ("a: &x 1\nb: *x\n", "anchors"),
    ("a:\n\tb: 1\n", "cannot start any token"),  # a tab
    ("a: 1\na: 2\n", "duplicate key 'a'"),
    ("a:\n  b: 1\n c: 2\n", "line 3"),
    ("a: no\n", "ambiguous plain scalar 'no'"),
])  # fmt: skip
def test_the_yaml_reader_keeps_the_files_rules(bad, why):
    assert parse_yaml_strict('a:\n  b: ["x", "y"]\n  c: 3 # note\n  d: "no"\n') == {
        "a": {"b": ["x", "y"], "c": 3, "d": "no"}
    }
    with pytest.raises(ValueError, match=why):
        parse_yaml_strict(bad)


def test_compose_file_is_well_formed_yaml():
    compose = load_compose()
    assert set(compose["services"]) == {"router", *TUBEMPC_SERVICES}
    assert set(compose["volumes"]) == {"recordings", "design"}


def test_router_is_the_official_image_pinned_to_the_python_minor_version():
    router = load_compose()["services"]["router"]
    image, _, tag = router["image"].partition(":")
    assert image == "eclipse/zenoh"
    major_minor = ".".join(importlib.metadata.version("eclipse-zenoh").split(".")[:2])
    assert tag.split(".")[:2] == major_minor.split("."), (tag, major_minor)
    assert router["command"][0] in ("-c", "--config")
    mounted = {v.split(":")[1]: v.split(":")[0] for v in router["volumes"]}
    assert (DEPLOY / mounted[router["command"][1]]).resolve() == ROUTER_JSON5


def test_every_command_is_a_tubempc_subcommand_the_cli_accepts():
    compose = load_compose()
    parser = build_parser()
    for name in TUBEMPC_SERVICES:
        svc = compose["services"][name]
        cmd = [interpolate(a, {}) for a in svc["command"]]
        assert cmd[0] == "tubempc", name
        try:
            args = parser.parse_args(cmd[1:])
        except SystemExit as e:  # argparse exits on an unknown option
            pytest.fail(f"{name}: the CLI refuses {cmd[1:]} ({e})")
        assert args.command == name
        assert args.connect == [ROUTER_ENDPOINT], f"{name}: explicit endpoint expected"
        assert args.mode is None and args.config == "/etc/tubempc/zenoh/client.json5"
        assert svc["image"] == IMAGE
        assert svc["build"] == BUILD
        assert svc.get("init") is True, f"{name}: PID 1 must forward SIGTERM"


def test_every_healthcheck_names_the_liveliness_of_its_service():
    spec = importlib.util.spec_from_file_location("tubempc_healthcheck", DOCKER / "healthcheck.py")
    health = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(health)
    from services import controller, design, plant, recorder

    alive_name = {
        "design": design.SERVICE,
        "controller": controller.SERVICE,
        "plant": plant.SERVICE,
        "recorder": recorder.SERVICE,
    }
    compose = load_compose()
    for name in TUBEMPC_SERVICES:
        test = compose["services"][name]["healthcheck"]["test"]
        assert test[:2] == ["CMD", "tubempc-healthcheck"], name
        args = health.build_parser().parse_args(test[2:])
        assert args.service == alive_name[name]
        command = [interpolate(a, {}) for a in compose["services"][name]["command"]]
        cmd = build_parser().parse_args(command[1:])
        assert args.connect == cmd.connect and args.config == cmd.config


def test_depends_on_conditions_are_satisfiable_and_acyclic():
    services = load_compose()["services"]
    for name, svc in services.items():
        for dep, cond in (svc.get("depends_on") or {}).items():
            assert dep in services, (name, dep)
            assert cond["condition"] in ("service_started", "service_healthy")
            if cond["condition"] == "service_healthy":
                assert "healthcheck" in services[dep], (name, dep)
    _start_order(services)  # raises on a cycle


def test_every_mounted_file_and_config_exists():
    compose = load_compose()
    named = set(compose["volumes"])
    for name, svc in compose["services"].items():
        targets = []
        for vol in svc.get("volumes", []):
            src, dst, *mode = vol.split(":")
            targets.append(dst)
            if src.startswith("."):
                assert (DEPLOY / src).exists(), f"{name}: {src} does not exist"
                assert mode == ["ro"], f"{name}: configuration mounted writable"
            else:
                assert src in named, f"{name}: undeclared volume {src}"
        for i, arg in enumerate(svc["command"][:-1]):
            if arg in ("--config", "-c"):
                path = svc["command"][i + 1]
                assert path in targets, f"{name}: {path} is not mounted"


def test_every_variable_has_a_default_and_is_documented():
    text = COMPOSE.read_text() + ROUTER_OVERRIDE.read_text()
    docs = DOCS.read_text()
    names = set()
    for m in _VAR.finditer(text):
        name, op, _ = m.groups()
        assert op == ":-", f"${{{name}}} needs a default"
        names.add(name)
    assert {"TUBEMPC_SCENARIO", "TUBEMPC_ROBOTS", "TUBEMPC_CLOCK"} <= names
    for name in names:
        assert name in docs, f"{name} is not documented in docs/deployment.md"
    assert "$" not in _VAR.sub("", text), "a variable not in ${VAR:-default} form"


def test_dockerfile_sources_exist_in_the_build_context():
    dockerfile = (DOCKER / "Dockerfile").read_text()
    context = (DEPLOY / "..").resolve()
    assert context == ROOT
    froms = re.findall(r"^FROM\s+(\S+)", dockerfile, re.M)
    assert froms and all(f in ("${PYTHON_IMAGE}",) for f in froms)
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim$", dockerfile, re.M)
    assert "build-essential" in dockerfile
    users = re.findall(r"^USER\s+(\S+)", dockerfile, re.M)
    assert users and users[-1] not in ("root", "0")
    for line in re.findall(r"^COPY\s+(?!--from)(.+)$", dockerfile, re.M):
        *sources, _dest = line.split()
        for src in sources:
            assert (context / src).exists(), f"COPY {src}: not in the build context"
    assert "/usr/local/bin/tubempc-healthcheck" in dockerfile


def test_build_arguments_are_the_dockerfiles():
    dockerfile = (DOCKER / "Dockerfile").read_text()
    args = dict(re.findall(r"^ARG\s+([A-Z_]+)=?(\S*)$", dockerfile, re.M))
    assert set(BUILD["args"]) <= set(args), set(BUILD["args"]) - set(args)
    # the compose default is the Dockerfile's default: `docker build` and `compose up` agree
    default = interpolate(BUILD["args"]["PYTHON_IMAGE"], {})
    assert default == args["PYTHON_IMAGE"] == "python:3.11-slim"
    assert interpolate(BUILD["args"]["TUBEMPC_WHEELHOUSE"], {}) == args["TUBEMPC_WHEELHOUSE"] == ""
    assert "--no-index --find-links /src/wheelhouse" in dockerfile  # the wheelhouse route
    assert (DOCKER / "wheelhouse" / ".gitignore").exists()  # a built wheel is never committed


def test_compose_files_need_no_engine_newer_than_20_10():
    """Docker Engine 20.10 (Debian 12's docker.io) with compose v2: no healthcheck key that
    it lacks (compose refuses start_interval below Engine 25), and a Dockerfile that the classic
    builder and the engine's own BuildKit build without fetching a frontend image."""
    for path in (COMPOSE, ROUTER_OVERRIDE):
        for name, svc in load_compose(path)["services"].items():
            keys = set(svc.get("healthcheck") or {})
            assert keys <= HEALTHCHECK_KEYS_ENGINE_20_10, (path.name, name, keys)
    dockerfile = (DOCKER / "Dockerfile").read_text()
    assert not re.search(r"^#\s*syntax\s*=", dockerfile, re.M), "a BuildKit frontend to pull"
    for flag in ("--mount", "--link", "--chmod", "--network", "--security", "<<"):
        assert not re.search(rf"^(RUN|COPY|ADD)\s.*{flag}", dockerfile, re.M), flag


def test_router_override_runs_tubempc_router_on_router_json5():
    base = load_compose()
    text = ROUTER_OVERRIDE.read_text()
    override = parse_yaml_strict(text)
    try:
        import yaml
    except ImportError:
        yaml = None
    if yaml is not None:
        assert yaml.safe_load(text) == override
    assert set(override) == {"services"} and set(override["services"]) == {"router"}
    router = override["services"]["router"]
    assert router["image"] == IMAGE and router["build"] == BUILD  # the services' own image
    assert router["command"][:2] == ["tubempc", "router"]
    args = build_parser().parse_args(router["command"][1:])
    assert args.command == "router" and not args.listen  # router.json5's listen endpoint
    mounted = {v.split(":")[1]: v.split(":")[0] for v in base["services"]["router"]["volumes"]}
    assert (DEPLOY / mounted[args.config]).resolve() == ROUTER_JSON5
    spec = importlib.util.spec_from_file_location("tubempc_healthcheck", DOCKER / "healthcheck.py")
    health = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(health)
    test = router["healthcheck"]["test"]
    assert test[:2] == ["CMD", "tubempc-healthcheck"]
    hc = health.build_parser().parse_args(test[2:])
    assert hc.service == "router"  # services/router.py declares tubempc/alive/router
    published = base["services"]["router"]["ports"][0].rsplit(":", 1)[1]
    assert hc.connect == [f"tcp/127.0.0.1:{published.split('/')[0]}"]


# --------------------------------------------------------------------------- local run
def _start_order(services: dict) -> list[str]:
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in order:
            return
        if name in visiting:
            raise ValueError(f"depends_on cycle through {name}")
        visiting.add(name)
        for dep in services[name].get("depends_on") or {}:
            visit(dep)
        visiting.discard(name)
        order.append(name)

    for name in services:
        visit(name)
    return order


class _LocalCompose:
    """The compose services as local processes on 127.0.0.1 (no Docker)."""

    def __init__(self, compose: dict, tmp: Path, env: dict[str, str]):
        self.services = compose["services"]
        self.tmp, self.env = tmp, env
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.procs: dict[str, subprocess.Popen] = {}
        self.volumes = {v: tmp / "volumes" / v for v in compose["volumes"]}
        for path in self.volumes.values():
            path.mkdir(parents=True)

    def mounts(self, name: str) -> list[tuple[str, Path]]:
        out = []
        for vol in self.services[name].get("volumes", []):
            src, dst = vol.split(":")[:2]
            host = (DEPLOY / src).resolve() if src.startswith(".") else self.volumes[src]
            out.append((dst, host))
        return sorted(out, key=lambda m: -len(m[0]))

    def local(self, name: str, argv: list[str]) -> list[str]:
        out = []
        for arg in argv:
            arg = interpolate(arg, self.env).replace(ROUTER_ENDPOINT, self.endpoint)
            for dst, host in self.mounts(name):
                if arg == dst or arg.startswith(dst + "/"):
                    arg = str(host) + arg[len(dst) :]
                    break
            out.append(arg)
        return out

    def start(self, name: str) -> None:
        if name == "router":
            argv = service_argv("router", "--config", str(ROUTER_JSON5), "--listen", self.endpoint)
        else:
            cmd = self.local(name, self.services[name]["command"])
            argv = service_argv(cmd[1], *cmd[2:])
        log = open(self.tmp / f"{name}.log", "wb")
        out = subprocess.PIPE if name == "plant" else log
        self.procs[name] = subprocess.Popen(
            argv, stdout=out, stderr=log, stdin=subprocess.DEVNULL, text=name == "plant"
        )
        log.close()

    def healthy(self, name: str) -> bool:
        test = self.local(name, self.services[name]["healthcheck"]["test"])
        argv = [sys.executable, str(DOCKER / "healthcheck.py"), *test[2:], "--timeout", "2"]
        return subprocess.run(argv, capture_output=True, timeout=30).returncode == 0

    def wait_healthy(self, name: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.procs[name].poll() is not None:
                pytest.fail(f"{name} exited with {self.procs[name].returncode}: {self.log(name)}")
            if self.healthy(name):
                return
            time.sleep(0.2)
        pytest.fail(f"{name} not healthy within {timeout_s} s: {self.log(name)}")

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace")[-2000:] if path.exists() else ""

    def stop(self) -> dict[str, int | None]:
        codes = {}
        for name, proc in reversed(list(self.procs.items())):
            codes[name] = stop(proc)
        return codes


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_compose_demo_as_local_processes(tmp_path):
    from tubempc.analysis.load import load

    compose = load_compose()
    env = {"TUBEMPC_SCENARIO": "smoke"}
    local = _LocalCompose(compose, tmp_path, env)
    codes: dict = {}
    try:
        for name in _start_order(compose["services"]):
            for dep, cond in (compose["services"][name].get("depends_on") or {}).items():
                if cond["condition"] == "service_healthy":
                    local.wait_healthy(dep, timeout_s=90)
            local.start(name)
        plant = local.procs["plant"]
        try:
            out, _ = plant.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the plant did not finish: {local.log('plant')}")
        assert plant.returncode == 0, local.log("plant")
        stats = json.loads(out.strip().splitlines()[-1])
        time.sleep(0.3)  # the recorder receives the last messages
    finally:
        codes = local.stop()
    assert all(codes[n] == 0 for n in ("design", "controller", "recorder")), {
        n: (codes[n], local.log(n)) for n in codes
    }
    assert stats["safe_stops"] == 0
    recording = local.volumes["recordings"] / "run.mcap"
    run = load(recording)
    assert run.report.complete
    r0 = run.robots["r0"]
    assert stats["steps"] == stats["commands_applied"] == len(r0.commands) > 0
    assert len(r0.states) == len(r0.commands) + 1  # + the final state
    assert r0.seq_gaps() == {"state": 0, "cmd": 0, "diag": 0}
    assert (local.volumes["design"] / "design.json").exists()
    assert sorted(os.listdir(local.volumes["recordings"])) == ["run.mcap", "run.stats.json"]


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
@pytest.mark.parametrize("service, alive", [("design", "designer"),
                                            ("ros2-robot", "ros2-robot")])  # fmt: skip
def test_the_healthcheck_sees_a_stuck_loop_by_its_heartbeat(tmp_path, service, alive):
    """``--beat-within``: a service beating is healthy — the design service, and the ROS 2
    robots' simulators (``ros2-robot``) —; its loop blocked (the fault injection of
    ``services.common.Heartbeat``) while its session and token live on, it is not, though
    the token alone still answers."""
    from services.common import BLOCK_SIGNAL

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [subprocess.Popen(service_argv("router", "--listen", endpoint, "--log-level", "warn"),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]  # fmt: skip
    mapping = tmp_path / "robot.toml"  # (a simulated robot publishes its slip too)
    mapping.write_text('[robots.r0]\nodom = "/odom"\ncmd_vel = "/cmd_vel"\nslip = "/slip"\n')
    own = (["--out", str(tmp_path / "design.json"), "--cache-dir", str(tmp_path / "cache")]
           if service == "design" else ["--mapping", str(mapping)])  # fmt: skip
    procs.append(subprocess.Popen(
        service_argv(service, "--connect", endpoint, "--scenario", "smoke", *own),
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "design.log", "w")))  # fmt: skip

    def check(*extra: str) -> subprocess.CompletedProcess:
        argv = [sys.executable, str(DOCKER / "healthcheck.py"), alive, "--connect",
                endpoint, "--timeout", "2", *extra]  # fmt: skip
        return subprocess.run(argv, capture_output=True, text=True, timeout=30)

    try:
        deadline = time.monotonic() + 120
        while check().returncode != 0:
            assert time.monotonic() < deadline, (tmp_path / "design.log").read_text()[-2000:]
            assert procs[1].poll() is None, (tmp_path / "design.log").read_text()[-2000:]
            time.sleep(0.5)
        beating = check("--beat-within", "2")
        assert beating.returncode == 0 and "beating" in beating.stdout, beating
        procs[1].send_signal(BLOCK_SIGNAL)  # its loop is stuck from its next beat on
        time.sleep(1.5)
        stuck = check("--beat-within", "2")
        assert stuck.returncode == 1 and "no heartbeat within 2 s" in stuck.stderr, stuck
        assert check().returncode == 0  # (the token alone does not tell)
    finally:
        for proc in reversed(procs):
            proc.kill()
            proc.wait(10)
