"""The secured deployment (deploy/security/) against a real Zenoh router on 127.0.0.1.

The router runs in this process (a zenoh session in router mode: it applies authentication,
access control and TLS exactly as zenohd does) with the committed configurations; only the
listen endpoint and the secret paths are moved to the test's temporary directory. The
secrets are made at run time by the committed scripts (``make-credentials.sh``,
``make-certs.sh``, which needs ``openssl``): no password or private key is in the repository.

1. Authentication: no credentials, a wrong password, an unknown user: the link is refused.
2. Access control: an authenticated user without the right (``intruder``, the recorder, the
   controller for states) publishes commands and states that reach nobody, while the
   controller's commands and the plant's states do arrive; the real services run the smoke
   scenario through the secured router with their per-role configurations.
3. TLS: a client that trusts the CA connects and exchanges messages, one that does not is
   refused; with mTLS a client without a certificate is refused, and the certificate's CN is
   the identity the access control checks.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _require import unavailable

from services.launcher import free_port, service_argv
from tubempc.wire import messages as m

pytestmark = pytest.mark.network

ROOT = Path(__file__).resolve().parents[2]
SECURITY = ROOT / "deploy" / "security"
SECRETS_IN_CONFIGS = "/etc/tubempc/secrets"  # where the committed configs expect secrets
ROLES = ("plant", "controller", "designer", "recorder", "launcher")
ALL_ROLES = (*ROLES, "observer", "foxglove", "ros2")  # the committed files have every role
WAIT_S = 0.5  # how long a message that should not arrive is waited for


# --------------------------------------------------------------------------- secrets
@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    """credentials.txt + clients/*.json5 from make-credentials.sh, plus a user ``intruder``
    who authenticates but has no role."""
    out = tmp_path_factory.mktemp("secrets")
    subprocess.run(
        ["sh", str(SECURITY / "make-credentials.sh"), str(out)],
        check=True,
        capture_output=True,
        timeout=30,
    )
    with open(out / "credentials.txt", "a") as f:
        f.write("intruder:intruder-password\n")
    return out


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    if shutil.which("openssl") is None:
        unavailable("openssl is needed to make the test certificates")
    out = tmp_path_factory.mktemp("certs")
    env = dict(os.environ, CLIENTS="plant controller designer recorder launcher", DAYS="2")
    subprocess.run(
        ["sh", str(SECURITY / "make-certs.sh"), str(out), "127.0.0.1", "localhost"],
        check=True,
        capture_output=True,
        timeout=60,
        env=env,
    )
    return out


def _password(secrets: Path, user: str) -> str:
    for line in (secrets / "credentials.txt").read_text().splitlines():
        name, _, pw = line.partition(":")
        if name == user:
            return pw
    raise KeyError(user)


def _put(conf: zenoh.Config, key: str, value) -> None:
    conf.insert_json5(key, json.dumps(value))


def _retarget(conf: zenoh.Config, key: str, secrets: Path, certs: Path | None) -> None:
    """Point a path of the committed configuration at the test's secrets."""
    value = json.loads(conf.get_json(key))
    if value is None:
        return
    if value.startswith(f"{SECRETS_IN_CONFIGS}/certs/"):
        assert certs is not None
        _put(conf, key, str(certs / value.rsplit("/", 1)[1]))
    else:
        assert value.startswith(f"{SECRETS_IN_CONFIGS}/"), value
        _put(conf, key, str(secrets / value[len(SECRETS_IN_CONFIGS) + 1 :]))


_TLS_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key")
_TLS_CLIENT_KEYS = ("root_ca_certificate", "connect_certificate", "connect_private_key")


def router_config(variant: str, port: int, secrets: Path, certs: Path | None) -> zenoh.Config:
    """deploy/security/router-<variant>.json5 on 127.0.0.1:<port> with the test's secrets."""
    conf = zenoh.Config.from_file(str(SECURITY / f"router-{variant}.json5"))
    proto = json.loads(conf.get_json("listen/endpoints"))[0].split("/")[0]
    _put(conf, "listen/endpoints", [f"{proto}/127.0.0.1:{port}"])
    _retarget(conf, "transport/auth/usrpwd/dictionary_file", secrets, certs)
    for key in _TLS_KEYS:
        _retarget(conf, f"transport/link/tls/{key}", secrets, certs)
    return conf


def client_config(
    role: str, variant: str, port: int, secrets: Path, certs: Path | None = None
) -> zenoh.Config:
    """The generated clients/<role>[-variant].json5 of ``secrets``, aimed at 127.0.0.1:<port>,
    with a bounded connection timeout (the committed one waits forever)."""
    suffix = "" if variant == "auth" else f"-{variant}"
    conf = zenoh.Config.from_file(str(secrets / "clients" / f"{role}{suffix}.json5"))
    proto = json.loads(conf.get_json("connect/endpoints"))[0].split("/")[0]
    _put(conf, "connect/endpoints", [f"{proto}/127.0.0.1:{port}"])
    _put(conf, "connect/timeout_ms", 3000)
    for key in _TLS_CLIENT_KEYS:
        _retarget(conf, f"transport/link/tls/{key}", secrets, certs)
    return conf


def anonymous_config(port: int, proto: str = "tcp", **tls) -> zenoh.Config:
    conf = zenoh.Config()
    _put(conf, "mode", "client")
    _put(conf, "scouting/multicast/enabled", False)
    _put(conf, "connect/endpoints", [f"{proto}/127.0.0.1:{port}"])
    _put(conf, "connect/timeout_ms", 1000)
    for key, value in tls.items():
        _put(conf, f"transport/link/tls/{key}", value)
    return conf


@contextmanager
def router(variant: str, secrets: Path, certs: Path | None = None) -> Iterator[int]:
    port = free_port()
    with zenoh.open(router_config(variant, port, secrets, certs)):
        yield port


@pytest.fixture(scope="module")
def auth_router(secrets) -> Iterator[int]:
    with router("auth", secrets) as port:
        yield port


# --------------------------------------------------------------------------- messages
def _command(seq: int) -> bytes:
    return m.encode(
        m.Command(
            robot="r0",
            seq=seq,
            stamp_ns=time.time_ns(),
            k=seq,
            V=np.array([0.5, 0.5]),
            u=np.zeros(2),
            e=np.zeros(3),
            status="ok",
            step_time_ms=1.0,
            design_hash="0" * 64,
        )
    )


def _state(seq: int) -> bytes:
    return m.encode(
        m.State(
            robot="r0",
            seq=seq,
            stamp_ns=time.time_ns(),
            k=seq,
            t=0.1 * seq,
            pose=np.zeros(3),
            slip_measured=np.zeros(2),
            V_applied=np.zeros(2),
            status="ok",
        )
    )


class Inbox:
    """Counts the samples of a subscriber by the publisher's tag (the attachment)."""

    def __init__(self):
        self.by_sender: dict[str, int] = {}

    def __call__(self, sample) -> None:
        tag = sample.attachment.to_string() if sample.attachment is not None else "?"
        self.by_sender[tag] = self.by_sender.get(tag, 0) + 1

    def count(self, sender: str) -> int:
        return self.by_sender.get(sender, 0)

    def wait_for(self, sender: str, timeout_s: float = 5.0, n: int = 1) -> int:
        """The count of ``sender``'s samples once it reaches ``n`` (or at ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while self.count(sender) < n and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.count(sender)


def _publish(session: zenoh.Session, key: str, tag: str, payload, n: int = 5) -> None:
    pub = session.declare_publisher(key)
    # Writer-side filtering: a publisher sends only once it knows of a matching subscriber.
    # Wait for that (bounded) when the rules allow one; a denied key never matches.
    deadline = time.monotonic() + 2.0
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.05)
    for i in range(n):
        pub.put(payload(i), attachment=tag)
    pub.undeclare()


# --------------------------------------------------------------------------- 1. auth
def test_a_session_without_credentials_cannot_connect(auth_router):
    with pytest.raises(zenoh.ZError):
        zenoh.open(anonymous_config(auth_router))


@pytest.mark.parametrize("user, password", [("plant", "wrong"), ("nobody", "whatever")])
def test_a_wrong_password_or_unknown_user_is_refused(auth_router, user, password):
    conf = anonymous_config(auth_router)
    _put(conf, "transport/auth/usrpwd", {"user": user, "password": password})
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_peer_without_credentials_opens_but_is_never_connected(auth_router):
    conf = anonymous_config(auth_router)
    _put(conf, "mode", "peer")
    with zenoh.open(conf) as s:
        time.sleep(0.3)
        assert list(s.info.routers_zid()) == [] and list(s.info.peers_zid()) == []


def test_every_role_authenticates(auth_router, secrets):
    for role in ALL_ROLES:
        with zenoh.open(client_config(role, "auth", auth_router, secrets)) as s:
            assert len(list(s.info.routers_zid())) == 1, role


# --------------------------------------------------------------------------- 2. ACL
def _intruder(port: int, secrets: Path) -> zenoh.Config:
    conf = anonymous_config(port)
    _put(conf, "transport/auth/usrpwd", {"user": "intruder", "password": "intruder-password"})
    return conf


def test_only_the_controller_commands_the_plant(auth_router, secrets):
    port = auth_router
    with ExitStack() as stack:
        opened = {
            role: stack.enter_context(zenoh.open(client_config(role, "auth", port, secrets)))
            for role in ("plant", "controller", "recorder", "designer", "launcher")
        }
        intruder = stack.enter_context(zenoh.open(_intruder(port, secrets)))
        inbox = Inbox()
        opened["plant"].declare_subscriber("tubempc/*/cmd", inbox)
        time.sleep(0.2)
        # An intruder's publisher is told that nobody listens...
        probe = intruder.declare_publisher("tubempc/r0/cmd")
        time.sleep(0.2)
        assert probe.matching_status.matching is False
        probe.undeclare()
        # ... and nothing it, the recorder, the designer or the launcher sends reaches the plant,
        for name, session in [("intruder", intruder)] + [
            (r, opened[r]) for r in ("recorder", "designer", "launcher")
        ]:
            _publish(session, "tubempc/r0/cmd", name, _command)
        # while the controller's commands (sent after them) do arrive.
        _publish(opened["controller"], "tubempc/r0/cmd", "controller", _command)
        assert inbox.wait_for("controller") > 0
        time.sleep(WAIT_S)
    assert inbox.count("controller") == 5
    assert inbox.count("intruder") == inbox.count("recorder") == inbox.count("designer") == 0
    assert inbox.count("launcher") == 0


def test_only_the_plant_publishes_states(auth_router, secrets):
    port = auth_router
    with ExitStack() as stack:

        def open_role(role: str) -> zenoh.Session:
            return stack.enter_context(zenoh.open(client_config(role, "auth", port, secrets)))

        controller = open_role("controller")
        other_controller = open_role("controller")  # the same user, another process
        plant, recorder = open_role("plant"), open_role("recorder")
        intruder = stack.enter_context(zenoh.open(_intruder(port, secrets)))
        inbox = Inbox()
        controller.declare_subscriber("tubempc/*/state", inbox)
        time.sleep(0.2)
        for name, session in [
            ("intruder", intruder),
            ("recorder", recorder),
            ("controller", other_controller),
        ]:
            _publish(session, "tubempc/r0/state", name, _state)
        _publish(plant, "tubempc/r0/state", "plant", _state)
        assert inbox.wait_for("plant") > 0
        time.sleep(WAIT_S)
    assert inbox.count("plant") == 5
    assert inbox.count("intruder") == inbox.count("recorder") == inbox.count("controller") == 0


def test_the_committed_ros2_and_observer_roles_do_their_job_only(auth_router, secrets):
    """The committed configurations have the roles of the demo's per-run access control too:
    ``ros2`` (the ROS 2 side) exchanges domain 0's data and sees its graph, and commands no
    robot of the run; ``observer`` reads the run's states and commands nothing."""
    port = auth_router
    with ExitStack() as stack:

        def open_role(role: str) -> zenoh.Session:
            return stack.enter_context(zenoh.open(client_config(role, "auth", port, secrets)))

        ros_a, ros_b, plant = open_role("ros2"), open_role("ros2"), open_role("plant")
        observer = open_role("observer")
        key = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_" + "0" * 64
        assert _exchange(ros_a, ros_b, key, "ros2", lambda i: b"twist") > 0
        commands = Inbox()
        plant.declare_subscriber("tubempc/r0/cmd", commands)
        time.sleep(0.2)
        _publish(ros_a, "tubempc/r0/cmd", "ros2", _command)
        _publish(observer, "tubempc/r0/cmd", "observer", _command)
        states = Inbox()
        observer.declare_subscriber("tubempc/*/state", states)
        time.sleep(0.2)
        _publish(plant, "tubempc/r0/state", "plant", _state)
        assert states.wait_for("plant") > 0
        time.sleep(WAIT_S)
    assert commands.count("ros2") == commands.count("observer") == 0


def test_an_intruder_reads_nothing_and_gets_no_design(auth_router, secrets):
    port = auth_router
    with ExitStack() as stack:
        plant = stack.enter_context(zenoh.open(client_config("plant", "auth", port, secrets)))
        designer = stack.enter_context(zenoh.open(client_config("designer", "auth", port, secrets)))
        controller = stack.enter_context(
            zenoh.open(client_config("controller", "auth", port, secrets))
        )
        intruder = stack.enter_context(zenoh.open(_intruder(port, secrets)))
        spy = Inbox()
        intruder.declare_subscriber("tubempc/**", spy)
        designer.declare_queryable(
            "tubempc/design/artefact", lambda q: q.reply("tubempc/design/artefact", b"artefact")
        )
        witness = Inbox()
        controller.declare_subscriber("tubempc/*/state", witness)
        time.sleep(0.2)
        _publish(plant, "tubempc/r0/state", "plant", _state)
        assert witness.wait_for("plant") > 0
        time.sleep(WAIT_S)
        assert spy.by_sender == {}
        ok = lambda session: [  # noqa: E731
            r for r in session.get("tubempc/design/artefact", timeout=1.0) if r.ok is not None
        ]
        assert len(ok(controller)) == 1
        assert ok(intruder) == []


def test_the_services_run_through_the_secured_router(tmp_path, secrets):
    """The smoke scenario: real processes, each with its role's configuration: the ACL gives
    every service what it needs (states, commands, design query, events, liveliness)."""
    from tubempc.analysis.load import load

    with router("auth", secrets) as port:
        ep = f"tcp/127.0.0.1:{port}"
        common = ["--connect", ep, "--scenario", "smoke"]

        def cfg(role: str) -> list[str]:
            return ["--config", str(secrets / "clients" / f"{role}.json5")]

        logs = tmp_path / "logs"
        logs.mkdir()

        def start(name: str, argv: list[str], **kw) -> subprocess.Popen:
            with open(logs / f"{name}.log", "wb") as log:
                return subprocess.Popen(argv, stderr=log, stdin=subprocess.DEVNULL, **kw)

        procs = [
            start("recorder", service_argv("recorder", *cfg("recorder"), *common[:2], "--out",
                                           str(tmp_path / "run.mcap")), stdout=subprocess.DEVNULL),
        ]  # fmt: skip
        # the others once the recorder has subscribed (it starts its file after that), as
        # the demo's launcher starts them: their first announcements are then recorded
        deadline = time.monotonic() + 30.0
        while not (tmp_path / "run.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        procs += [
            start("design", service_argv("design", *cfg("designer"), *common, "--out",
                                         str(tmp_path / "design.json")), stdout=subprocess.DEVNULL),
            start("controller", service_argv("controller", *cfg("controller"), *common),
                  stdout=subprocess.DEVNULL),
        ]  # fmt: skip
        plant = start(
            "plant",
            service_argv(
                "plant", *cfg("plant"), *common, "--require", "controller,recorder,designer",
                "--wait-peers", "40",
            ),
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        try:
            out, _ = plant.communicate(timeout=60)
        finally:
            if plant.poll() is None:
                plant.kill()
            time.sleep(0.3)
            for p in procs:
                p.terminate()
            codes = [p.wait(20) for p in procs]
    tails = {f.stem: f.read_text(errors="replace")[-1500:] for f in logs.iterdir()}
    assert plant.returncode == 0, tails
    assert codes == [0, 0, 0], tails
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["steps"] == stats["commands_applied"] > 0 and stats["safe_stops"] == 0
    run = load(tmp_path / "run.mcap")
    r0 = run.robots["r0"]
    assert len(r0.commands) == stats["steps"] and len(r0.states) == stats["steps"] + 1
    assert r0.seq_gaps() == {"state": 0, "cmd": 0, "diag": 0}
    channels = json.loads((tmp_path / "run.stats.json").read_text())["channels"]
    for key in ("tubempc/design/info", "tubempc/run/info", "tubempc/r0/diag"):
        assert channels.get(key, 0) > 0, key
    for service in ("plant", "controller", "designer", "recorder"):
        assert channels.get(f"tubempc/events/{service}", 0) > 0, service


def test_the_demo_runs_through_the_secured_router_with_a_config_per_role(tmp_path, secrets):
    """``tubempc demo --connect`` to the secured router, ``--role-config`` for each role (the
    launcher is a role of its own): every service and the launcher get what they need."""
    from services.launcher import DemoOptions, run_demo

    with router("auth", secrets) as port:
        result = run_demo(
            DemoOptions(
                scenario="smoke",
                robots=2,
                connect=f"tcp/127.0.0.1:{port}",
                out=str(tmp_path / "out"),
                timeout_s=120,
                report=False,
                role_configs={r: str(secrets / "clients" / f"{r}.json5") for r in ROLES},
            )
        )
    assert result["ok"], {k: result.get(k) for k in ("error", "services", "events")}
    channels = result["recorder"]["channels"]
    for service in ("plant", "controller", "designer", "recorder", "launcher"):
        assert channels.get(f"tubempc/events/{service}", 0) > 0, service
    from tubempc.analysis.load import load

    run = load(result["recording"])
    assert sorted(run.robots) == ["r0", "r1"]
    for r in run.robots.values():  # every step answered, in order
        assert [c.k for c in r.commands] == list(range(len(r.states) - 1)), r.robot
        assert len(r.states) > 10


def test_the_demo_without_the_launcher_credentials_fails_clearly(auth_router, tmp_path):
    """No hang: the launcher's own session gives up after its wait (here the run's 3 s
    timeout) and says what to give; no service was started."""
    from services.launcher import DemoOptions, run_demo

    with pytest.raises(ConnectionError, match="--role-config launcher=FILE"):
        run_demo(
            DemoOptions(
                scenario="smoke",
                connect=f"tcp/127.0.0.1:{auth_router}",
                out=str(tmp_path / "out"),
                timeout_s=3,
                report=False,
            )
        )
    assert not list((tmp_path / "out" / "logs").iterdir())  # nothing was started


def test_a_role_config_must_name_a_role_and_a_file(tmp_path):
    from services.launcher import parse_role_config

    f = tmp_path / "c.json5"
    f.write_text("{}")
    assert parse_role_config(f"plant={f}") == ("plant", str(f))
    for bad in (f"pilot={f}", "plant", f"plant={tmp_path / 'missing.json5'}", "plant="):
        with pytest.raises(ValueError, match="role-config"):
            parse_role_config(bad)


# --------------------------------------------------------------------------- 3. TLS
def _exchange(a: zenoh.Session, b: zenoh.Session, key: str, tag: str, payload) -> int:
    inbox = Inbox()
    b.declare_subscriber(key, inbox)
    time.sleep(0.2)
    _publish(a, key, tag, payload)
    return inbox.wait_for(tag)


def test_tls_client_with_the_ca_connects_and_exchanges(secrets, certs):
    with router("tls", secrets, certs) as port:
        with (
            zenoh.open(client_config("controller", "tls", port, secrets, certs)) as controller,
            zenoh.open(client_config("plant", "tls", port, secrets, certs)) as plant,
        ):
            assert _exchange(controller, plant, "tubempc/r0/cmd", "controller", _command) > 0
        # a client that does not trust the private CA refuses the router's certificate
        with pytest.raises(zenoh.ZError):
            zenoh.open(anonymous_config(port, "tls"))
        # TLS does not replace the passwords: a client with the CA but no credentials
        with pytest.raises(zenoh.ZError):
            zenoh.open(anonymous_config(port, "tls", root_ca_certificate=str(certs / "ca.pem")))


def test_mtls_refuses_a_client_without_certificate_and_checks_the_cn(secrets, certs):
    with router("mtls", secrets, certs) as port:
        with pytest.raises(zenoh.ZError):
            zenoh.open(
                anonymous_config(
                    port, "tls", root_ca_certificate=str(certs / "ca.pem"), enable_mtls=True
                )
            )
        with (
            zenoh.open(client_config("controller", "mtls", port, secrets, certs)) as controller,
            zenoh.open(client_config("plant", "mtls", port, secrets, certs)) as plant,
            zenoh.open(client_config("recorder", "mtls", port, secrets, certs)) as recorder,
        ):
            inbox = Inbox()
            plant.declare_subscriber("tubempc/*/cmd", inbox)
            time.sleep(0.2)
            _publish(recorder, "tubempc/r0/cmd", "recorder", _command)  # CN=recorder: no right
            _publish(controller, "tubempc/r0/cmd", "controller", _command)
            assert inbox.wait_for("controller") > 0
            time.sleep(WAIT_S)
        assert inbox.count("recorder") == 0


# --------------------------------------------------------------------------- the files
def test_the_three_router_variants_share_one_access_control():
    confs = {
        v: zenoh.Config.from_file(str(SECURITY / f"router-{v}.json5"))
        for v in ("auth", "tls", "mtls")
    }
    acl = {v: json.loads(c.get_json("access_control")) for v, c in confs.items()}
    assert acl["auth"] == acl["tls"]
    assert acl["auth"]["rules"] == acl["mtls"]["rules"]
    assert acl["auth"]["policies"] == acl["mtls"]["policies"]
    for v in acl:
        assert acl[v]["enabled"] is True and acl[v]["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["mtls"]["subjects"]] == [[r] for r in ALL_ROLES]
    assert [s["usernames"] for s in acl["auth"]["subjects"]] == [[r] for r in ALL_ROLES]
    assert json.loads(confs["mtls"].get_json("transport/link/tls/enable_mtls")) is True


def test_no_secret_is_committed():
    for path in SECURITY.rglob("*"):
        if path.is_file():
            text = path.read_text(errors="replace")
            assert "PRIVATE KEY-----" not in text, path
            assert path.suffix not in (".key", ".pem", ".txt") or path.name.endswith(
                ".example.txt"
            ), path
    for role in ALL_ROLES:
        for variant in ("", "-tls"):
            conf = zenoh.Config.from_file(str(SECURITY / "clients" / f"{role}{variant}.json5"))
            usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
            assert usrpwd["user"] == role and usrpwd["password"] == f"CHANGE-ME-{role}"


def test_make_credentials_writes_fresh_passwords(secrets):
    lines = (secrets / "credentials.txt").read_text().splitlines()
    users = [line.split(":")[0] for line in lines]
    assert users[: len(ALL_ROLES)] == list(ALL_ROLES)
    passwords = [line.split(":")[1] for line in lines[: len(ALL_ROLES)]]
    assert len(set(passwords)) == len(ALL_ROLES) and all(len(p) >= 32 for p in passwords)
    assert (secrets / "credentials.txt").stat().st_mode & 0o077 == 0
    conf = zenoh.Config.from_file(str(secrets / "clients" / "plant.json5"))
    assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == passwords[0]


# --------------------------------------------------------------------------- the demo's router
def test_the_generated_access_control_is_the_committed_one():
    """tubempc.access (what the demo's embedded router applies) is the policy of
    deploy/security/router-auth.json5, rule for rule."""
    from tubempc import access

    committed = json.loads(
        zenoh.Config.from_file(str(SECURITY / "router-auth.json5")).get_json("access_control")
    )
    for subject in committed["subjects"]:  # (zenoh lists the fields not given as null)
        for key in [k for k, v in subject.items() if v is None]:
            del subject[key]
    assert access.access_control(ALL_ROLES) == committed


def _stranger(endpoint: str, mode: str = "client", **auth) -> zenoh.Config:
    conf = zenoh.Config()
    _put(conf, "mode", mode)
    _put(conf, "scouting/multicast/enabled", False)
    _put(conf, "connect/endpoints", [endpoint])
    _put(conf, "connect/timeout_ms", 2000)
    if auth:
        _put(conf, "transport/auth/usrpwd", auth)
    return conf


@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_the_default_demo_refuses_a_stranger_on_the_same_host(tmp_path):
    """`tubempc demo` with no option: its embedded router accepts only the sessions of this
    run. A plain Zenoh client on the same host that knows the port (the port is no secret:
    it is in /proc/net/tcp) cannot open a session, on the main endpoint nor on a --listen one,
    with no password or a guessed one; a peer opens but stays alone (no state reaches it,
    nothing it publishes reaches the plant). The run's own observer credentials (a file only
    this user can read) let an operator's tool read the run, but not command it; and the demo
    still runs to its end, the robot moved by the controller alone."""
    import threading

    import tubempc
    from services.launcher import DemoOptions, run_demo

    extra = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "demo"
    scenario = tmp_path / "smoke60.toml"  # 60 steps of 0.35 s: long enough to try things
    smoke = Path(tubempc.__file__).parent / "scenarios" / "smoke.toml"
    scenario.write_text(smoke.read_text().replace("steps = 20", "steps = 60"))
    opt = DemoOptions(scenario=str(scenario), clock="realtime", speed=1.0, listen=[extra],
                      out=str(out), report=False, timeout_s=120)  # fmt: skip
    result: dict = {}
    demo = threading.Thread(target=lambda: result.update(run_demo(opt)), daemon=True)
    demo.start()
    secrets = out / "secrets"
    deadline = time.monotonic() + 60
    while not (secrets / "observer.json").exists():
        assert time.monotonic() < deadline and demo.is_alive(), result
        time.sleep(0.05)
    time.sleep(0.2)  # (written: the launcher opens its router right after)
    observer = json.loads((secrets / "observer.json").read_text())
    main_endpoint = observer["connect"]["endpoints"][0]
    # only this user may read the secrets
    assert secrets.stat().st_mode & 0o077 == 0
    assert all(f.stat().st_mode & 0o077 == 0 for f in secrets.iterdir())
    tag = "stranger"
    try:
        for endpoint in (main_endpoint, extra):
            with pytest.raises(zenoh.ZError):
                zenoh.open(_stranger(endpoint))
            with pytest.raises(zenoh.ZError):
                zenoh.open(_stranger(endpoint, user="controller", password="guess"))
        states = Inbox()
        watched = Inbox()
        with ExitStack() as stack:
            peer = stack.enter_context(zenoh.open(_stranger(main_endpoint, mode="peer")))
            peer.declare_subscriber("tubempc/**", states)
            own = stack.enter_context(
                zenoh.open(_stranger(main_endpoint, **observer["transport"]["auth"]["usrpwd"]))
            )
            own.declare_subscriber("tubempc/*/state", watched)
            assert watched.wait_for("?", 30) > 0, "the observer reads the run"
            for session in (peer, own):
                _publish(session, "tubempc/r0/cmd", tag, _command, n=20)
            assert states.count("?") == 0 and list(peer.info.routers_zid()) == []
    finally:
        demo.join(timeout=180)
    assert result.get("ok"), result.get("error")
    assert result["secure"] is True and result["credentials"] == str(secrets)
    from tubempc.analysis.load import load

    cmds = load(out / "run.mcap").robots["r0"].commands
    assert cmds and all(c.design_hash != "0" * 64 for c in cmds)  # none of the strangers'


def test_insecure_demo_warns(tmp_path):
    out = subprocess.run(
        service_argv("demo", "--insecure", "--scenario", "smoke", "--max-steps", "3",
                     "--no-report", "--json", "--out", str(tmp_path / "demo")),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert "WARNING: --insecure" in out.stderr
    result = json.loads(out.stdout)
    # no credentials: the run's secrets hold only its recording's signing key
    secrets = tmp_path / "demo" / "secrets"
    assert result["secure"] is False and sorted(p.name for p in secrets.iterdir()) == [
        "recording.key"]
    assert any(e["kind"] == "insecure" for e in result["events"])


def _fleet_router(tmp_path, fleet: dict):
    """The demo's secrets for a fleet (`run_secrets` with controllers ``fleet``): the files,
    the router's configuration listening on a free port, and ``client(role)``, the
    configuration of a client with that role's credentials."""
    from services.common import read_credentials
    from services.launcher import run_secrets

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    files = run_secrets(tmp_path, endpoint, fleet)
    router_conf = zenoh.Config.from_file(str(files["router"]))
    _put(router_conf, "listen/endpoints", [endpoint])

    def client(name):
        user, password = read_credentials(str(files[name]))
        return _stranger(endpoint, user=user, password=password)

    return files, router_conf, client


def test_a_controller_identity_commands_only_its_own_robots(tmp_path):
    """The demo's secrets for a fleet (`run_secrets` with controllers): each controller
    process has its own identity, bound by the access control to the robots it serves; its
    commands to another robot reach nobody, while its own robot's do."""
    files, router_conf, client = _fleet_router(
        tmp_path, {"controller0": ["r0", "r2"], "controller1": ["r1"]}
    )
    assert "controller" not in files  # no identity may command every robot
    with zenoh.open(router_conf), ExitStack() as stack:
        plant = stack.enter_context(zenoh.open(client("plant")))
        c0 = stack.enter_context(zenoh.open(client("controller0")))
        inbox = {r: Inbox() for r in ("r0", "r1", "r2")}
        for r, box in inbox.items():
            plant.declare_subscriber(f"tubempc/{r}/cmd", box)
        time.sleep(0.3)
        for r in ("r1", "r0", "r2"):
            _publish(c0, f"tubempc/{r}/cmd", "controller0", _command)
        assert inbox["r0"].wait_for("controller0", n=5) == 5
        assert inbox["r2"].wait_for("controller0", n=5) == 5
        time.sleep(WAIT_S)
        assert inbox["r1"].count("controller0") == 0
        c1 = stack.enter_context(zenoh.open(client("controller1")))
        _publish(c1, "tubempc/r1/cmd", "controller1", _command)
        assert inbox["r1"].wait_for("controller1", n=5) == 5


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_controller_identity_bound_to_a_prefix_serves_only_that_prefix(tmp_path):
    """A controller serving ``--fleet-prefix p0r`` takes its states through one wildcard
    subscription: its identity bound to ``p0r*`` may subscribe to it, gets the states of
    ``p0r…`` robots and commands them, and none of ``p1r…`` — neither through the prefix's
    subscription nor a wider one of its own (``tubempc/*/state``)."""
    _, router_conf, client = _fleet_router(
        tmp_path, {"controller0": ["p0r*"], "controller1": ["p1r*"]}
    )
    with zenoh.open(router_conf), ExitStack() as stack:
        plant = stack.enter_context(zenoh.open(client("plant")))
        c0 = stack.enter_context(zenoh.open(client("controller0")))
        mine, wide = Inbox(), Inbox()
        c0.declare_subscriber("tubempc/p0r$*/state", mine)
        c0.declare_subscriber("tubempc/*/state", wide)
        cmds = {r: Inbox() for r in ("p0r7", "p1r7")}
        for r, box in cmds.items():
            plant.declare_subscriber(f"tubempc/{r}/cmd", box)
        time.sleep(0.3)
        _publish(plant, "tubempc/p1r3/state", "theirs", _state)
        _publish(plant, "tubempc/p0r3/state", "mine", _state)
        assert mine.wait_for("mine", n=5) == 5
        time.sleep(WAIT_S)
        assert mine.count("theirs") == 0 and wide.count("theirs") == 0
        for r in ("p1r7", "p0r7"):
            _publish(c0, f"tubempc/{r}/cmd", "controller0", _command)
        assert cmds["p0r7"].wait_for("controller0", n=5) == 5
        time.sleep(WAIT_S)
        assert cmds["p1r7"].count("controller0") == 0


# --------------------------------------------------------------- a peer with the run's own rights
def _realtime_demo(tmp_path: Path, steps: int = 60):
    """A secured realtime demo of the smoke scenario run for ``steps`` on a thread, returned
    once its per-run credentials are written: ``(out, thread, result)`` (``result`` filled
    when the thread ends)."""
    import threading

    import tubempc
    from services.launcher import DemoOptions, run_demo

    out = tmp_path / "demo"
    scenario = tmp_path / f"smoke{steps}.toml"
    smoke = Path(tubempc.__file__).parent / "scenarios" / "smoke.toml"
    scenario.write_text(smoke.read_text().replace("steps = 20", f"steps = {steps}"))
    opt = DemoOptions(scenario=str(scenario), clock="realtime", speed=1.0, out=str(out),
                      report=False, timeout_s=150)  # fmt: skip
    result: dict = {}
    demo = threading.Thread(target=lambda: result.update(run_demo(opt)), daemon=True)
    demo.start()
    deadline = time.monotonic() + 60
    while not all((out / "secrets" / f"{r}.json").exists() for r in ("plant", "controller")):
        assert time.monotonic() < deadline and demo.is_alive(), result
        time.sleep(0.05)
    time.sleep(0.2)
    return out, demo, result


@pytest.mark.slow  # a realtime run of 60 steps under a flood: the slow tier
@pytest.mark.network
def test_an_authorised_flood_is_dropped_by_the_router(tmp_path):
    """The second trust round's rate bound: a raw client holding the plant's credentials puts
    an old state of the run on `tubempc/r0/state` as fast as it can for 10 s (160 000 a
    second reached the controller, and 32 of 60 realtime steps went without a command). The
    demo's router bounds each session's puts on an agent's keys to a few per period
    (`tubempc.access.rate_limits`): the real stream is answered at every step, no violation,
    and of the flood only those few per period reach the controller (refused by its step
    rule) or the recording."""
    from tubempc.analysis.load import load

    out, demo, result = _realtime_demo(tmp_path)
    secrets = out / "secrets"
    sent = 0
    try:
        with zenoh.open(zenoh.Config.from_file(str(secrets / "plant.json"))) as flooder:
            heard: list[m.Command] = []
            flooder.declare_subscriber(
                "tubempc/r0/cmd", lambda s: heard.append(m.decode(s.payload.to_bytes())))
            end = time.monotonic() + 60
            while not heard and time.monotonic() < end:
                time.sleep(0.05)
            assert heard, "the plant's credentials receive the commands"
            old = m.encode(m.State(robot="r0", seq=0, stamp_ns=time.time_ns(), k=0, t=0.0,
                                   pose=np.array([50.0, -50.0, 3.0]),
                                   slip_measured=np.zeros(2), V_applied=np.zeros(2),
                                   status="ok", run=heard[0].run))  # fmt: skip
            pub = flooder.declare_publisher("tubempc/r0/state")
            stop_at = time.monotonic() + 10
            while time.monotonic() < stop_at and demo.is_alive():
                pub.put(old)
                sent += 1
    finally:
        demo.join(timeout=200)
    assert result.get("ok"), result.get("error")
    assert sent > 100_000, sent
    met = result["metrics"]
    assert met["constraint_violations"]["any"] == 0, met
    assert met["steps_without_command"] == 0, met
    from tubempc.access import RATE_PER_PERIOD

    run = load(out / "run.mcap")
    through = run.report.channels.get("tubempc/r0/state", 0) - run.plant_stats()["steps"] - 1
    # a few per period got through (and were refused by the step rule), not the flood
    assert through <= 10 * RATE_PER_PERIOD / 0.35 + 10, (through, sent)


@pytest.mark.slow  # a realtime run of 60 steps under attack: the slow tier
def test_a_peer_holding_the_run_s_own_credentials_moves_nothing(tmp_path):
    """The second trust round, findings 2 and 8, from the wire: a raw Zenoh client holding
    the plant's credentials sends, every third period, a `k = 0, seq = 0` state of the run
    (its nonce read from the commands it receives: what a restarting plant sent) and a state
    of a run of its own; another holding the controller's credentials answers every real
    state at once with a command of another design, far off the path. The real plant's states
    show no violation, every real state but at most one is answered in its period, the
    forged commands are refused and reported, and the controller counted the foreign run."""
    import threading

    from tubempc.analysis.load import load

    out, demo, result = _realtime_demo(tmp_path)
    secrets = out / "secrets"
    plant_conf = zenoh.Config.from_file(str(secrets / "plant.json"))
    ctrl_conf = zenoh.Config.from_file(str(secrets / "controller.json"))
    sent = {"forged_restart": 0, "other_run": 0, "other_design": 0}
    try:
        with zenoh.open(plant_conf) as fake_plant, zenoh.open(ctrl_conf) as fake_ctrl:
            heard: list[m.Command] = []
            fake_plant.declare_subscriber(
                "tubempc/r0/cmd", lambda s: heard.append(m.decode(s.payload.to_bytes()))
            )
            lock = threading.Lock()

            def pre_empt(sample) -> None:  # on the real state: a command of another design
                try:
                    st = m.decode(sample.payload.to_bytes(), m.State)
                except m.MessageError:
                    return
                if st.run != run_nonce[0]:
                    return
                bad = m.Command(robot="r0", seq=st.k, stamp_ns=time.time_ns(), k=st.k,
                                V=np.array([2.0, -2.0]), u=np.zeros(2), e=np.zeros(3),
                                status="ok", step_time_ms=0.1, design_hash="0" * 64,
                                run=st.run)  # fmt: skip
                fake_ctrl.put("tubempc/r0/cmd", m.encode(bad))
                with lock:
                    sent["other_design"] += 1

            run_nonce = [None]
            end = time.monotonic() + 60
            while not heard and time.monotonic() < end:
                time.sleep(0.05)
            assert heard, "the plant's credentials receive the commands"
            run_nonce[0] = heard[0].run
            fake_ctrl.declare_subscriber("tubempc/r0/state", pre_empt)
            for _ in range(40):  # one forged state every third period, ~14 s
                if not demo.is_alive():
                    break
                pose = np.array([50.0, -50.0, 3.0])
                for run, what in ((run_nonce[0], "forged_restart"), ("f" * 16, "other_run")):
                    forged = m.State(robot="r0", seq=0, stamp_ns=time.time_ns(), k=0, t=0.0,
                                     pose=pose, slip_measured=np.zeros(2),
                                     V_applied=np.zeros(2), status="ok", run=run)  # fmt: skip
                    fake_plant.put("tubempc/r0/state", m.encode(forged))
                    sent[what] += 1
                    # apart by more than the router's rate bound on a session's puts to a
                    # key (4 per period): each reaches the controller, whose rules are tested
                    time.sleep(0.15)
                time.sleep(3 * 0.35 - 0.3)
    finally:
        demo.join(timeout=200)
    assert result.get("ok"), result.get("error")
    assert sent["forged_restart"] >= 10 and sent["other_design"] >= 10, sent
    met = result["metrics"]
    assert met["constraint_violations"]["any"] == 0, met
    assert met["steps_without_command"] <= 1, met
    assert met["max_abs_error"]["lateral_m"] < 0.05, met
    run = load(out / "run.mcap")
    plant = run.plant_stats()
    # each real step's pre-emption reached the plant and was refused (its answers to the
    # forged states too, but for those the router's rate bound on its session dropped first)
    assert plant["other_design_commands"] >= plant["steps"] - 2, (plant, sent)
    assert plant["design_hash"] == result["metrics"].get("design_hash", plant["design_hash"])
    assert plant["safe_stops"] == 0 and plant["holds"] <= 1, plant
    events = [e for e in run.events if e.kind == "conflict"]
    assert any(e.service == "plant" and "0" * 12 in e.text for e in events), events
    assert any(e.service.startswith("controller") and "f" * 16 in e.text for e in events)
    finished = next(e for e in run.events if e.kind == "stopped"
                    and e.service.startswith("controller"))  # fmt: skip
    counts = json.loads(finished.text)
    assert counts["foreign_states"] >= sent["other_run"] - 2 and counts["resets"] == 0, counts
