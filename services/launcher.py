"""The demo launcher: every service as its own OS process, on an embedded Zenoh router.

``run_demo`` opens a Zenoh session in router mode in this process (the embedded router; or
connects to an external one). The embedded router is secured by default: it accepts only the
sessions of this run, by user and password made afresh for each run, and applies the access
control of ``deploy/security/`` per role (:func:`run_secrets`; ``insecure=True`` opts out).
It starts ``tubempc recorder``, ``tubempc design``, ``tubempc controller`` (one or more),
with ``foxglove`` set the live viewer ``tubempc foxglove``, and ``tubempc plant`` as child
processes, supervises them
(a service other than the plant that dies is restarted with backoff, and the restart is an
event on the record), waits for the plant to finish the scenario, stops the others with
SIGTERM, and analyses the recording. Everything lands in the output directory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import queue
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tubempc import access, kinds
from tubempc.analysis import report
from tubempc.analysis.load import load
from tubempc.artefact import load as load_artefact
from tubempc.errors import ScenarioError
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire.signing import make_key, read_key

from . import bus
from .common import EXIT_NO_RESTART, EventLog, ServiceProcess, read_credentials, run_spec
from .plant import robot_names
from .recorder import stats_path_for

__all__ = [
    "DemoOptions",
    "Fault",
    "parse_fault",
    "run_demo",
    "summary",
    "free_port",
    "service_argv",
    "recording_parts",
    "parse_role_config",
    "run_secrets",
    "ROLES",
    "INSECURE_WARNING",
]

INSECURE_WARNING = (
    "WARNING: --insecure: the embedded router accepts any session without credentials or "
    "access control; any process that can reach its port can command the robot"
)


@dataclass(frozen=True)
class Fault:
    """Send ``signal`` (a name: ``SIGKILL``, ``SIGTERM``, ``SIGSTOP``...) to the service
    ``service`` (``recorder``, ``design``, ``controller``, ``router`` with ``router="process"``)
    ``after_s`` seconds after the plant announced its start (its ``started`` Event)."""

    after_s: float
    service: str
    signal: str = "SIGKILL"


def parse_fault(text: str) -> Fault:
    """``"SERVICE@SECONDS[:SIGNAL]"`` → :class:`Fault`, e.g. ``controller@3:SIGKILL``."""
    try:
        service, rest = text.split("@", 1)
        when, _, sig = rest.partition(":")
        fault = Fault(float(when), service.strip(), (sig or "SIGKILL").strip().upper())
    except ValueError as e:
        raise ValueError(f"--fault must be SERVICE@SECONDS[:SIGNAL], got {text!r}") from e
    if not hasattr(signal, fault.signal) or fault.after_s < 0:
        raise ValueError(f"--fault: unknown signal or negative time in {text!r}")
    return fault


def recording_parts(recording: str | Path) -> list[Path]:
    """``run.mcap`` and the parts a restarted recorder continued in (``run-0001.mcap``...),
    in order."""
    recording = Path(recording)
    parts = sorted(recording.parent.glob(f"{recording.stem}-[0-9][0-9][0-9][0-9].mcap"))
    return ([recording] if recording.exists() else []) + parts


@dataclass
class DemoOptions:
    scenario: str = "challenging"
    seed: int | None = None
    horizon: int | None = None
    system: str | None = None
    """Any system instead of the robot (a file, a shipped name, ``module:function``)."""
    steps: int | None = None
    """Steps of a system's run (default: the system's)."""
    run: str | None = None
    """A run of any kind instead, by its description file (JSON, ``docs/kinds.md``)."""
    controllers_from_run: bool = False
    """Start the controllers with ``--from-run``: the run from the plant's announcement."""
    robots: int = 1
    controllers: int = 1
    controller: str | None = None
    """The controller (default: the kind's first, ``online``)."""
    clock: str = "lockstep"
    speed: float = 1.0
    listen: list = field(default_factory=list)
    connect: str | None = None
    max_steps: int | None = None
    timeout_s: float = 900.0
    out: str = "runs/demo"
    report: bool = True
    restart: bool = True
    extra_plant_args: list = field(default_factory=list)
    extra_args: dict = field(default_factory=dict)
    router: str = "embedded"
    faults: list = field(default_factory=list)
    restart_backoff_s: float = 0.5
    hung_after_s: float = 2.0
    role_configs: dict = field(default_factory=dict)
    insecure: bool = False
    stuck_after_s: float = 5.0
    foxglove: tuple | None = None
    """``(host, port)`` of a live Foxglove viewer (``tubempc foxglove``) to start, or None."""
    foxglove_wait_s: float = 0.0
    """The plant waits for the viewer, which waits this long at most for a client."""
    ros2: bool = False
    """The plant as ROS 2 robots: ``tubempc ros2-robot`` (the simulators on rmw_zenoh) driven
    through ``tubempc ros2-bridge`` (the run's plant on the bus)."""

    @classmethod
    def from_args(cls, a) -> DemoOptions:
        return cls(
            scenario=a.scenario,
            seed=a.seed,
            horizon=a.horizon,
            system=a.system,
            steps=a.steps,
            run=a.run,
            controllers_from_run=a.controllers_from_run,
            robots=a.robots,
            controllers=a.controllers,
            controller=a.controller,
            clock=a.clock,
            speed=a.speed,
            listen=list(a.listen),
            connect=a.connect,
            max_steps=a.max_steps,
            timeout_s=a.timeout,
            out=a.out,
            report=not a.no_report,
            router=getattr(a, "router", "embedded"),
            hung_after_s=getattr(a, "hung_after", 2.0),
            role_configs=dict(getattr(a, "role_config", None) or []),
            insecure=bool(getattr(a, "insecure", False)),
            stuck_after_s=getattr(a, "stuck_after", 5.0),
            faults=[
                f if isinstance(f, Fault) else parse_fault(f)
                for f in getattr(a, "fault", None) or []
            ],
            foxglove=getattr(a, "foxglove", None),
            foxglove_wait_s=getattr(a, "foxglove_wait", 0.0) or 0.0,
            ros2=bool(getattr(a, "ros2", False)),
        )


#: The roles a demo's sessions take (the access-control subjects of deploy/security/).
ROLES = ("launcher", "plant", "controller", "designer", "recorder")


def parse_role_config(text: str) -> tuple[str, str]:
    """``"ROLE=FILE"`` → ``(role, file)``: the Zenoh configuration file of one role (its
    credentials for a secured router)."""
    role, sep, path = text.partition("=")
    role = role.strip()
    if not sep or role not in ROLES or not path:
        raise ValueError(f"--role-config must be ROLE=FILE with ROLE in {', '.join(ROLES)}")
    if not Path(path).is_file():
        raise ValueError(f"--role-config {role}: no such file {path!r}")
    return role, path


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable and writable by this user only (mode 0600, from
    its creation on: never readable by others, not even for a moment)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def recording_key(out: Path) -> Path:
    """A fresh signing key for the run's recording, ``out/secrets/recording.key`` (0600): the
    recorder signs with it, ``analyze`` / ``report`` find it beside ``run.mcap``
    (:mod:`tubempc.wire.signing`)."""
    secrets_dir = out / "secrets"
    secrets_dir.mkdir(mode=0o700, exist_ok=True)
    path = secrets_dir / "recording.key"
    _write_private(path, make_key().hex() + "\n")
    return path


def run_secrets(
    out: Path, endpoint: str, controllers: dict[str, list[str]] | None = None,
    downsampling: list[dict] | None = None,
) -> dict[str, Path]:
    """Make the credentials of one run in ``out/secrets/`` (directory 0700, files 0600): a
    fresh random password per role (``tubempc.access.ROLES``), the router's dictionary
    ``credentials.txt``, the router's configuration ``router.json`` (authentication by that
    dictionary, the access control of ``tubempc.access`` per role) and, per role, a Zenoh
    client configuration ``<role>.json`` (connect ``endpoint``, its user and password): what
    each service gets as ``--credentials``, and what an operator's own tool can be given
    (``observer.json``: read-only). ``controllers`` (name → robots) gives each controller
    process an identity of its own, bound to its robots by the access control (it may command
    no other robot); the generic ``controller`` role is then not made. ``downsampling``:
    the router's rate bounds (:func:`tubempc.access.rate_limits`). Returns
    ``{"router": path, role or controller name: path, ...}``."""
    secrets_dir = out / "secrets"
    secrets_dir.mkdir(mode=0o700, exist_ok=True)
    os.chmod(secrets_dir, 0o700)
    roles = [r for r in access.ROLES if not (controllers and r == "controller")]
    names = [*roles, *(controllers or {})]
    passwords = {name: access.make_password() for name in names}
    dictionary = secrets_dir / "credentials.txt"
    _write_private(dictionary, access.dictionary_text(passwords))
    files: dict[str, Path] = {}
    router = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary.resolve())}}},
        "access_control": access.access_control(roles, controllers),
        **({"downsampling": downsampling} if downsampling else {}),
    }
    files["router"] = secrets_dir / "router.json"
    _write_private(files["router"], json.dumps(router, indent=2))
    for role, pw in passwords.items():
        client = {
            "mode": "client",
            "scouting": {"multicast": {"enabled": False}},
            "connect": {"endpoints": [endpoint]},
            "transport": {
                "auth": {"usrpwd": {"user": role, "password": pw}},
                "link": {"tx": {"queue": {"size": {"real_time": 16}}}},
            },
        }
        files[role] = secrets_dir / f"{role}.json"
        _write_private(files[role], json.dumps(client, indent=2))
    return files


def _controller_robots(opt: DemoOptions, spec) -> dict[str, list[str]]:
    """The robots of each controller process of a demo (shared round robin)."""
    c = opt.controllers
    names = ["controller"] if c == 1 else [f"controller{i}" for i in range(c)]
    return {n: robot_names(opt.robots, spec.agent_prefix)[i::c] for i, n in enumerate(names)}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_argv(command: str, *args: str) -> list[str]:
    """The command line of a service: ``tubempc COMMAND ...`` (so ``ps`` shows which is which)."""
    exe = Path(sys.executable).with_name("tubempc")
    if exe.exists():
        return [str(exe), command, *args]
    found = shutil.which("tubempc")
    if found:
        return [found, command, *args]
    return [sys.executable, "-m", "services", command, *args]


class _Child(ServiceProcess):
    """A supervised service process: its restarts and what the launcher knows of its
    liveliness token and heartbeat (:class:`services.common.ServiceProcess` runs it)."""

    def __init__(
        self,
        name: str,
        argv: list[str],
        log_dir: Path,
        restart: bool,
        backoff_s: float = 0.5,
        token: str | None = None,
    ):
        self.restart, self.backoff_s = restart, backoff_s
        self.token = token  # the service name of its liveliness token
        self.restarts = 0
        self.next_start = 0.0
        super().__init__(name, argv, log_dir, new_session=True)

    def start(self) -> None:
        # its token: seen since this start? since when (monotonic s)? gone since when?
        self.seen_alive, self.alive_since, self.lost_at = False, 0.0, None
        self.last_beat: float | None = None  # its heartbeat: last heard (monotonic s)
        self.ending = False  # it announced its end (its token goes away on purpose)
        super().start()

    def stop(self, timeout_s: float = 15.0) -> int | None:
        return super().stop(timeout_s)


def _install_stop_handler(flag: threading.Event):
    """Make SIGTERM set ``flag``; the previous handler (to restore), or None if no handler
    could be installed (not the main thread: ``signal.signal`` works only there)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_sigterm(signum, frame) -> None:
        flag.set()

    try:
        previous = signal.signal(signal.SIGTERM, on_sigterm)
    except ValueError:
        return None
    return signal.SIG_DFL if previous is None else previous


def _stop_children(children: dict[str, _Child], timeout_s: float = 10.0) -> None:
    """Stop every child still running: the plant first, the recorder and the router last
    (SIGTERM, then SIGKILL after ``timeout_s``)."""
    last = ["recorder", "router"]
    order = ["plant", *(n for n in children if n not in ("plant", *last)), *last]
    for name in order:
        c = children.get(name)
        if c is None:
            continue
        try:
            c.stop(timeout_s)
        except (subprocess.TimeoutExpired, OSError):
            pass  # unkillable (uninterruptible sleep): nothing more a launcher can do


#: After every service's token went away together (a router restart), how much longer each
#: one has to come back before it may count as hung (on top of ``hung_after_s``).
REJOIN_S = 5.0


def _kill_hung(session, children, liveliness, hung_after_s, now, log, result) -> None:
    """SIGKILL a service whose process runs but whose liveliness token has been gone for
    ``hung_after_s`` (frozen: SIGSTOPped, swapped out, cut off from the router; Zenoh drops
    its token after the service's lease, 10 s by default). The restart rules then apply as to
    any exit. The loss is confirmed by a liveliness query, and only acted on while another
    service's token has stayed declared since before it: when every token went away at once
    (this launcher cut off, a router restarting or hung), killing services would not help, and
    each service gets ``REJOIN_S`` more from then to be back. A service that announced its end
    (the plant's ``finished``) is left to exit."""
    by_token = {c.token: c for c in children.values()}
    while True:
        try:
            svc, alive, t = liveliness.get_nowait()
        except queue.Empty:
            break
        c = by_token.get(svc)
        if c is None:
            continue
        if alive:
            c.seen_alive, c.alive_since, c.lost_at = True, t, None
        elif c.seen_alive and c.lost_at is None:
            c.lost_at = t
    suspects = [
        c
        for c in children.values()
        if c.lost_at is not None
        and now - c.lost_at >= hung_after_s
        and not c.ending
        and c.poll() is None
    ]
    if not suspects:
        return
    try:
        present = bus.alive_services(session)
    except Exception as e:  # noqa: BLE001 - supervision must not end the run: look again later
        log("error", f"liveliness query failed: {type(e).__name__}: {e}")
        present = set()
    # Witnesses: services whose token stayed declared all along (not suspects of this round,
    # not back from a loss: a returning token's continuity is unknown).
    witnesses = [
        o
        for o in children.values()
        if o.token in present and o.seen_alive and o.lost_at is None and o not in suspects
    ]
    for c in suspects:
        if c.token in present:  # back (its token's return is on its way)
            c.lost_at, c.alive_since = None, now
            continue
        if not any(o.alive_since < c.lost_at for o in witnesses):
            c.lost_at = now + REJOIN_S  # everyone went away together: time to reconnect
            continue
        lost_s = now - c.lost_at
        c.proc.kill()
        c.lost_at, c.seen_alive = None, False
        result.setdefault("hung", []).append(
            {"service": c.name, "pid": c.proc.pid, "lost_s": round(lost_s, 2)}
        )
        log(
            "service_hung",
            f"{c.name} (pid {c.proc.pid}): its liveliness token gone {lost_s:.1f} s while the "
            "process runs; killed",
        )


def _kill_stuck(children, beats, stuck_after_s, now, log, result) -> None:
    """SIGKILL a service whose process runs and whose application heartbeat
    (``tubempc/beat/<service>``, from its own loop) has been silent for ``stuck_after_s``
    after it was heard: its loop is stuck (a deadlock) although its Zenoh session, and so its
    liveliness token, lives on. Only while another service's heartbeat is still heard (when
    every beat stops together the launcher is cut off, not the service); the restart rules
    then apply as to any exit."""
    by_token = {c.token: c for c in children.values()}
    while True:
        try:
            svc, t = beats.get_nowait()
        except queue.Empty:
            break
        c = by_token.get(svc)
        if c is not None and c.poll() is None:
            c.last_beat = t
    heard = [c for c in children.values() if c.last_beat is not None]
    for c in heard:
        if now - c.last_beat < stuck_after_s or c.ending or c.poll() is not None:
            continue
        if not any(now - o.last_beat < stuck_after_s / 2 for o in heard if o is not c):
            continue  # nobody is heard: the launcher's own link, not this service
        silent_s = now - c.last_beat
        c.proc.kill()
        c.last_beat = None
        result.setdefault("stuck", []).append(
            {"service": c.name, "pid": c.proc.pid, "silent_s": round(silent_s, 2)}
        )
        log(
            "service_stuck",
            f"{c.name} (pid {c.proc.pid}): no heartbeat for {silent_s:.1f} s while its process "
            "runs; killed",
        )


def run_demo(opt: DemoOptions) -> dict:
    """Run the distributed demo; returns the result dict (``recording``, ``metrics``, ...).

    Supervision: a service other than the plant that exits is restarted after a backoff
    (``restart_backoff_s`` doubling per restart, at most 8 s), with ``service_died`` and
    ``restart`` Events. A service that hangs — its process runs, its liveliness token has been
    gone for ``hung_after_s`` (0: never) — is killed first (a ``service_hung`` Event, listed in
    ``result["hung"]``); a hung plant ends the run. ``router="process"`` runs the router as a
    supervised ``tubempc router`` child instead of in this process. ``faults`` (:class:`Fault`) send
    signals to services at given times after the plant started; each is an Event and is
    listed in ``result["faults"]`` with its wall time.

    SIGTERM to the launcher (from the main thread, where a handler can be installed) ends
    the run early: every service is stopped, the recording is finished and analysed, and the
    result has ``ok: False``, ``error: "stopped by signal"``. Whatever ends the run (an
    exception, KeyboardInterrupt) no service is left running. A recording in several parts (a
    restarted recorder) is analysed whole: ``result["recordings"]`` lists the parts and
    ``recording_complete`` says whether the run's recording is complete (a part cut short by
    a killed recorder before the last is expected; ``incomplete_parts`` names it).
    """
    old = os.umask(0o077)  # every file of the run, its services' too, is the user's alone
    try:
        return _demo(opt)
    finally:
        os.umask(old)


@dataclass
class _Plan:
    """Where one demo runs and with whose rights, decided before any process starts: its
    directories, the router's endpoint and configuration, the roles' credentials (the
    secured embedded router's run) or configuration files."""

    out: Path
    previous: Path | None
    endpoint: str
    secured: dict[str, Path]
    role_configs: dict[str, str]
    router_file: str | None = None
    router_conf: object = None
    signing_key: Path | None = None

    @classmethod
    def make(cls, opt: DemoOptions, spec) -> _Plan:
        role_configs = dict(parse_role_config(f"{r}={p}") for r, p in opt.role_configs.items())
        out = Path(opt.out)
        previous = fresh_out_dir(out)  # this run's own (a previous run's moved aside, not lost)
        (out / "logs").mkdir(exist_ok=True)
        plan = cls(out, previous, opt.connect or f"tcp/127.0.0.1:{free_port()}", {}, role_configs)
        plan.signing_key = recording_key(out)
        if not opt.connect:
            if not opt.insecure:  # only this run's sessions, each with its role's rights
                # a realtime run: each session's puts on an agent's keys bounded to a few
                # per period, so an authorised flood is dropped by the router
                rates = (access.rate_limits(robot_names(opt.robots, spec.agent_prefix),
                                            spec.Ts / opt.speed)
                         if opt.clock == "realtime" else None)  # fmt: skip
                plan.secured.update(run_secrets(out, plan.endpoint, _controller_robots(opt, spec),
                                                rates))  # fmt: skip
                plan.router_file = str(plan.secured.pop("router"))
            if opt.router == "embedded":
                plan.router_conf = bus.make_config("router", listen=[plan.endpoint, *opt.listen],
                                                   config_file=plan.router_file)  # fmt: skip
        return plan

    @property
    def logs(self) -> Path:
        return self.out / "logs"

    @property
    def recording(self) -> Path:
        return self.out / "run.mcap"

    @property
    def artefact(self) -> Path:
        return self.out / "design.json"

    def role(self, name: str) -> list[str]:
        """A service's ``--config`` for its role, if one was given; its ``--credentials`` on
        the secured embedded router."""
        if name in self.secured:
            return ["--credentials", str(self.secured[name])]
        return ["--config", self.role_configs[name]] if name in self.role_configs else []


class _Supervisor:
    """One demo's processes and what the launcher hears of them: the plant's events, the
    services' liveliness and heartbeats; it starts them, restarts what exits or hangs,
    injects the faults, and stops them (:func:`_demo` is the recipe that drives it)."""

    def __init__(self, opt: DemoOptions, plan: _Plan, result: dict):
        self.opt, self.plan, self.result = opt, plan, result
        self.t0 = time.monotonic()
        self.children: dict[str, _Child] = {}
        self.stop_requested = threading.Event()
        self.plant_started = threading.Event()
        self.plant_ending = threading.Event()  # its token goes away on purpose from then on
        self.plant_started_at = 0.0
        self.invalid_events = 0
        self.liveliness: queue.SimpleQueue = queue.SimpleQueue()  # (service, alive, monotonic)
        self.beats: queue.SimpleQueue = queue.SimpleQueue()  # (service, monotonic s)
        self._log = None

    def child(self, name: str, argv: list[str], restart: bool, token: str | None = None) -> None:
        self.children[name] = _Child(name, argv, self.plan.logs, restart,
                                     self.opt.restart_backoff_s, token or name)  # fmt: skip

    def log(self, kind: str, text: str = "") -> None:
        self.result["events"].append(
            {"t_s": round(time.monotonic() - self.t0, 3), "kind": kind, "text": text[:500]}
        )
        if self._log is not None:
            self._log(kind, text)

    def on_plant_event(self, r: bus.Received) -> None:  # a Zenoh thread: decode, note, return
        try:
            ev = m.decode(r.payload, m.Event)
        except m.MessageError:
            self.invalid_events += 1
            return
        if ev.kind == "started" and not self.plant_started.is_set():
            self.plant_started_at = time.monotonic()
            self.plant_started.set()
        elif ev.kind in ("finished", "stopped"):
            self.plant_ending.set()

    def on_beat(self, r: bus.Received) -> None:  # a Zenoh thread: note, return
        try:
            self.beats.put((keys.service_of(r.key), time.monotonic()))
        except m.MessageError:
            pass

    def connect(self, stack: contextlib.ExitStack):
        """The launcher's session (its role's rights) and what it listens to."""
        plan = self.plan
        own = plan.role_configs.get("launcher")  # (a file keeps its own mode: client)
        wait_s = min(30.0, self.opt.timeout_s)  # the router is up (or embedded) by now
        conf = bus.make_config(
            None if own else "client", connect=[plan.endpoint], config_file=own,
            connect_timeout_ms=int(wait_s * 1000),
            credentials=read_credentials(str(plan.secured["launcher"])) if plan.secured else None,
        )  # fmt: skip
        try:
            session = stack.enter_context(bus.open_session(conf))
        except bus.ZenohError as e:
            raise ConnectionError(
                f"the launcher could not connect to {plan.endpoint} within {wait_s:g} s (is the "
                "router up? a secured router refuses a launcher without credentials: "
                f"--role-config launcher=FILE): {' '.join(str(e).split())[:300]}"
            ) from e
        stack.callback(bus.close, bus.subscribe(session, keys.events("plant"),
                                                self.on_plant_event))  # fmt: skip
        self._log = EventLog(session, "launcher")
        stack.callback(bus.close, bus.watch_alive(
            session, None, lambda svc, alive: self.liveliness.put((svc, alive, time.monotonic()))
        ))  # fmt: skip
        stack.callback(bus.close, bus.subscribe(session, keys.all_beats(), self.on_beat))
        return session

    def start(self, session, services: list) -> None:
        for name, argv, restart, token in services:  # (the plant last)
            self.child(name, argv, restart, token)
            if name == "design":
                # Every other service's first events are recorded: they start once the
                # recorder (started first, the design beside it) has subscribed.
                _await_alive(session, self.children["recorder"], self.stop_requested, self.log)
        self.log("started", json.dumps({k: c.argv for k, c in self.children.items()}))

    def _stop_plant(self, why: str) -> None:
        self.log("error", why)
        self.result["error"] = why
        self.children["plant"].stop()

    def supervise(self, session, faults: list) -> None:
        """Until the plant exits: faults due, hung and stuck services killed, exited ones
        restarted; a signal, the timeout or a service that cannot run stops the plant."""
        opt, children, result = self.opt, self.children, self.result
        plant, pending = children["plant"], list(faults)
        while plant.poll() is None:
            now = time.monotonic()
            if self.stop_requested.is_set():
                self._stop_plant("stopped by signal")
                break
            if now - self.t0 > opt.timeout_s:
                self._stop_plant(f"timeout after {opt.timeout_s} s")
                break
            if self.plant_started.is_set():
                _inject_due_faults(pending, now - self.plant_started_at, children, self.log,
                                   result)  # fmt: skip
            plant.ending = self.plant_ending.is_set()
            if opt.hung_after_s > 0:
                _kill_hung(session, children, self.liveliness, opt.hung_after_s, now, self.log,
                           result)  # fmt: skip
            if opt.stuck_after_s > 0:
                _kill_stuck(children, self.beats, opt.stuck_after_s, now, self.log, result)
            refused = _restart_exited(children, now, self.log)
            if refused:  # deterministic: stop now, say why (not a restart per backoff)
                self._stop_plant(refused)
                break
            time.sleep(0.05)
        if plant.poll() == EXIT_NO_RESTART and "error" not in result:
            result["error"] = _cannot_run(plant)
        result["services"]["plant"] = {"exit": plant.poll()}
        for f in pending:
            self.log("error", f"fault {f} not injected: the plant finished first")
        result["faults_not_injected"] = [dataclasses.asdict(f) for f in pending]
        self.log("plant_exited", f"plant exited with {plant.poll()}; stopping the services")

    def stop(self, names: list[str]) -> None:
        for name in names:
            if name in self.children:
                code = self.children[name].stop()
                self.result["services"][name] = {"exit": code,
                                                 "restarts": self.children[name].restarts}


def _demo(opt: DemoOptions) -> dict:
    """:func:`run_demo`, its umask set: the recipe — what the run is, where and with whose
    rights (:class:`_Plan`), the processes started, supervised and stopped
    (:class:`_Supervisor`), the recording read."""
    if opt.router not in ("embedded", "process"):
        raise ValueError(f"router must be embedded or process, not {opt.router!r}")
    if not opt.hung_after_s >= 0:  # (also refuses NaN)
        raise ValueError(f"hung_after_s must be >= 0 (0: never), not {opt.hung_after_s!r}")
    spec = run_spec(opt)  # what the run is (its kind's spec), read before any process starts
    if opt.ros2 and not spec.ros2:
        raise ScenarioError(f"--ros2: a {spec.noun}'s run has no ROS 2 agents")
    plan = _Plan.make(opt, spec)
    faults = sorted((f if isinstance(f, Fault) else Fault(*f) for f in opt.faults),
                    key=lambda f: f.after_s)  # fmt: skip
    common = ["--connect", plan.endpoint, *_run_args(opt)]
    result = _result(opt, spec, plan)
    extra = {k: list(v) for k, v in (opt.extra_args or {}).items()}
    sup = _Supervisor(opt, plan, result)
    previous_handler = _install_stop_handler(sup.stop_requested)
    try:
        if opt.router == "process" and not opt.connect:
            listen = [a for ep in [plan.endpoint, *opt.listen] for a in ("--listen", ep)]
            listen += ["--config", plan.router_file] if plan.router_file else []
            sup.child("router", service_argv("router", *listen, *extra.get("router", [])),
                      opt.restart)  # fmt: skip
        with contextlib.ExitStack() as stack:
            if plan.router_conf is not None:
                stack.enter_context(bus.open_session(plan.router_conf))  # the embedded router
            session = sup.connect(stack)
            if opt.insecure and not opt.connect:
                sup.log("insecure", INSECURE_WARNING)
            services, ctrl_names, viewer = _service_commands(opt, spec, plan, common, extra)
            sup.start(session, services)
            sup.supervise(session, faults)
            # the plant published "done"; give the recorder a moment to receive everything
            time.sleep(0.3)
            sup.stop([*ctrl_names, "design", *viewer, "recorder"])
            if viewer:
                result["foxglove"] = _last_json_line(sup.children["foxglove"].log_path)
            sup.log("stopped", json.dumps(result["services"]))
        sup.stop(["router"])
    finally:
        _stop_children(sup.children)
        if previous_handler is not None:
            signal.signal(signal.SIGTERM, previous_handler)
    result["invalid_events"] = sup.invalid_events
    result["wall_time_s"] = time.monotonic() - sup.t0
    # no figures nor report of a run that did not happen (the plant never stepped)
    result["plant_started"] = sup.plant_started.is_set()
    _read_recording(result, plan.recording, plan.out, plan.artefact,
                    opt.report and sup.plant_started.is_set(),
                    read_key(plan.signing_key))  # fmt: skip
    (plan.out / "demo.json").write_text(json.dumps(result, indent=2))
    return result


def _result(opt: DemoOptions, spec, plan: _Plan) -> dict:
    """The result a demo fills in (``demo --json``): what it is, where its files are."""
    layout = _write_layout(plan.out, spec, opt) if opt.foxglove is not None else None
    return {
        "ok": False,
        "kind": spec.kind,
        "recording": str(plan.recording),
        "artefact": str(plan.artefact),
        "endpoint": plan.endpoint,
        "secure": None if opt.connect else bool(plan.secured),  # (--connect: the router's own)
        "credentials": str(plan.out / "secrets") if plan.secured else None,
        "foxglove_layout": layout,
        "services": {},
        "faults": [],
        "events": [],
        "previous_run": str(plan.previous) if plan.previous else None,
    }


def _write_layout(out: Path, spec, opt) -> str | None:
    """The live viewer's Foxglove layout, made by the run's kind for its agents
    (``<out>/foxglove-layout.json``), or None when the kind has none."""
    layout = spec.foxglove_layout(robot_names(opt.robots, spec.agent_prefix))
    if layout is None:
        return None
    path = out / "foxglove-layout.json"
    path.write_text(json.dumps(layout, indent=2, ensure_ascii=False) + "\n")
    return str(path)


def fresh_out_dir(out: Path) -> Path | None:
    """Make ``out`` the directory of this run: created (0700) when missing. One that holds a
    previous run (its ``demo.json`` or ``run.mcap``) is moved aside whole to
    ``<out>.<its time>`` — nothing recorded is lost, nothing of it is mixed with this run's
    files — and that path returned. Refused (:class:`~tubempc.errors.ScenarioError`, field
    ``--out``) when ``out`` is a symbolic link, not a directory, belongs to another user or
    is writable by group or others (another local user could then replace what the run
    reads and writes)."""
    if out.is_symlink():
        raise ScenarioError(f"{out} is a symbolic link: give a directory of your own",
                            field="--out")  # fmt: skip
    if not out.exists():
        out.mkdir(parents=True, mode=0o700)
        return None
    if not out.is_dir():
        raise ScenarioError(f"{out} is not a directory", field="--out")
    st = out.stat()
    if st.st_uid != os.getuid():
        raise ScenarioError(f"{out} belongs to another user (uid {st.st_uid}): give a "
                            "directory of your own", field="--out")  # fmt: skip
    if st.st_mode & 0o022:
        raise ScenarioError(f"{out} is writable by group or others (mode "
                            f"{stat.S_IMODE(st.st_mode):04o}): give a directory only you "
                            "can write", field="--out")  # fmt: skip
    marks = [out / "demo.json", out / "run.mcap"]
    if not any(p.exists() for p in marks):
        return None  # empty, or files of the user's own: this run writes only its own
    when = max(p.stat().st_mtime for p in marks if p.exists())
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    dest = out.with_name(f"{out.name}.{stamp}")
    i = 1
    while dest.exists():
        i += 1
        dest = out.with_name(f"{out.name}.{stamp}-{i}")
    out.rename(dest)
    out.mkdir(mode=0o700)
    return dest


def _service_commands(opt: DemoOptions, spec, plan: _Plan, common: list[str],
                      extra: dict) -> tuple[list, list[str], list[str]]:  # fmt: skip
    """The demo's services in start order, the plant last: ``(name, argv, restart, token)``
    each (``token``: its liveliness name, ``None`` for its own), the controllers' names and
    the viewer's (``[]`` or ``["foxglove"]``), where and with whose rights ``plan`` says (a
    role's ``--config`` or ``--credentials``; ``secured``: the roles with credentials of this
    run, none when it is not secured)."""
    role, endpoint, artefact = plan.role, plan.endpoint, plan.artefact
    secured = set(plan.secured)
    out: list = [
        ("recorder",
         service_argv("recorder", *role("recorder"), "--connect", endpoint, "--out",
                      str(plan.recording), "--signing-key", str(plan.signing_key),
                      *extra.get("recorder", [])),
         opt.restart, None),
        ("design",
         service_argv("design", *role("designer"), *common, "--out", str(artefact),
                      *extra.get("design", [])),
         opt.restart, "designer"),
    ]  # fmt: skip
    viewer = []
    if opt.foxglove is not None:
        # the live viewer: the same key space as the recorder (and its role's configuration),
        # its channels advertised for the fleet before step 0
        fox_host, fox_port = opt.foxglove
        argv = service_argv(
            "foxglove",
            *(role("foxglove") if secured else role("recorder")),
            *common,
            "--host",
            str(fox_host),
            "--port",
            str(int(fox_port)),
            "--robots",
            ",".join(robot_names(opt.robots, spec.agent_prefix)),
            "--wait-viewer",
            str(opt.foxglove_wait_s),
            *extra.get("foxglove", []),
        )
        out.append(("foxglove", argv, opt.restart, None))
        viewer = ["foxglove"]
    ctrl_names = []
    shares = _controller_robots(opt, spec)
    for i in range(opt.controllers):
        name = "controller" if opt.controllers == 1 else f"controller{i}"
        args = [
            *role(name if name in secured else "controller"),
            *(["--connect", endpoint, "--from-run"] if opt.controllers_from_run else common),
            "--controller",
            opt.controller or spec.controllers[0],
            "--name",
            name,
            "--artefact",
            str(artefact),
            *extra.get("controller", []),
            # the fleet shared round robin; a controller that knows its robots builds their
            # controllers before it announces itself
            "--robots",
            ",".join(shares[name]),
        ]
        out.append((name, service_argv("controller", *args), opt.restart, None))
        ctrl_names.append(name)
    plant_args = [
        *role("plant"),
        *common,
        "--robots",
        str(opt.robots),
        "--clock",
        opt.clock,
        "--speed",
        str(opt.speed),
        "--require",
        ",".join([*ctrl_names, "recorder", "designer", *viewer]),
        *opt.extra_plant_args,
        *extra.get("plant", []),
    ]
    if opt.max_steps is not None:
        plant_args += ["--max-steps", str(opt.max_steps)]
    if viewer:  # the viewer may wait for a client before it announces itself
        plant_args += ["--wait-peers", str(max(60.0, opt.foxglove_wait_s + 30.0))]
    plant = "plant"
    if opt.ros2:
        # the robots on ROS 2 (their simulators behind rmw_zenoh topics), and the bridge as the
        # run's plant: both on this run's router, the ROS side with the ros2 role's rights
        mapping = _ros2_mapping(artefact.parent / "ros2-mapping.json", opt, spec)
        ros_role = role("ros2") if "ros2" in secured else []
        out.append(("ros2-robot", service_argv(
            "ros2-robot", *ros_role, "--connect", endpoint, *_run_args(opt), "--robots",
            str(opt.robots), "--mapping", str(mapping)), opt.restart, None))  # fmt: skip
        ros_side = (["--ros-config", ros_role[1]] if ros_role
                    else ["--ros-connect", endpoint])  # fmt: skip
        plant = "ros2-bridge"
        plant_args += ["--mapping", str(mapping), *ros_side, "--wait-robot", "60"]
    out.append(("plant", service_argv(plant, *plant_args), False, None))
    return out, ctrl_names, viewer


def _ros2_mapping(path: Path, opt: DemoOptions, spec) -> Path:
    """The demo's ROS 2 mapping (``docs/ros2.md``; the kind's topics for its simulated
    agents), written for the simulated agents and the bridge alike."""
    path.write_text(json.dumps(spec.ros2_demo_mapping(robot_names(opt.robots, spec.agent_prefix)),
                               indent=2) + "\n")  # fmt: skip
    return path


def _inject_due_faults(pending: list, since_plant_s: float, children: dict, log,
                       result: dict) -> None:  # fmt: skip
    """Send the signals of the faults of ``pending`` (sorted by time) that are due
    ``since_plant_s`` after the plant started; each is logged and listed in
    ``result["faults"]``, one for a service not running is logged as an error."""
    while pending and since_plant_s >= pending[0].after_s:
        f = pending.pop(0)
        c = children.get(f.service)
        if c is None or c.proc is None or c.poll() is not None:
            log("error", f"fault {f}: no running service {f.service!r}")
            continue
        c.proc.send_signal(getattr(signal, f.signal))
        result["faults"].append(
            {
                "service": f.service,
                "signal": f.signal,
                "pid": c.proc.pid,
                "after_s": f.after_s,
                "wall_ns": time.time_ns(),
            }
        )
        log("fault", f"{f.signal} sent to {f.service} (pid {c.proc.pid})")


RECORDER_WAIT_S = 30.0
"""How long the launcher waits for the recorder's liveliness token before it starts the
controllers and the plant [s] (then it starts them anyway: the plant waits for the recorder)."""


def _await_alive(session, c: _Child, stop: threading.Event, log,
                 timeout_s: float = RECORDER_WAIT_S) -> bool:  # fmt: skip
    """Wait until ``c``'s liveliness token is declared (True), it exited, a stop was asked or
    ``timeout_s`` passed (False; logged)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set() and c.poll() is None:
        if c.token in bus.alive_services(session, timeout_s=0.5):
            return True
        time.sleep(0.05)
    log("waiting", f"{c.name} not alive after {timeout_s:g} s: the others start anyway")
    return False


def _restart_exited(children: dict, now: float, log) -> str | None:
    """Restart every restartable service but the plant that exited: after its backoff
    (doubling per restart, at most 8 s), with a ``service_died`` and a ``restart`` Event.
    A service that exited with :data:`~services.common.EXIT_NO_RESTART` (what it was given
    cannot work) is not restarted: the reason it gave is returned (the run stops)."""
    for name, c in children.items():
        if name == "plant" or c.poll() is None:
            continue
        if c.poll() == EXIT_NO_RESTART:
            return _cannot_run(c)
        if not c.restart:
            continue
        if c.next_start == 0.0:
            c.next_start = now + min(8.0, c.backoff_s * 2**c.restarts)
            log("service_died", f"{name} exited with {c.poll()}")
        elif now >= c.next_start:
            c.restarts += 1
            c.next_start = 0.0
            c.start()
            log("restart", f"{name} restart #{c.restarts} (pid {c.proc.pid})")


def _run_args(opt: DemoOptions) -> list[str]:
    """The arguments that say what the run is, as every service of the demo takes them: the
    system (with its steps) or the scenario, and the overrides."""
    if opt.run:
        args = ["--run", opt.run]
    elif opt.system:
        args = ["--system", opt.system]
        if opt.steps is not None:
            args += ["--steps", str(opt.steps)]
    else:
        args = ["--scenario", opt.scenario]
    if opt.seed is not None:
        args += ["--seed", str(opt.seed)]
    if opt.horizon is not None:
        args += ["--horizon", str(opt.horizon)]
    return args


def _read_recording(result: dict, recording: Path, out: Path, artefact: Path,
                    report: bool, key: bytes | None = None) -> None:  # fmt: skip
    """What the run's recording says, into ``result``: its parts and their completeness, the
    recorder's statistics, the metrics (from the plant's record; ``metrics.json``), what its
    signatures say (checked with the run's ``key``), the figures and report (with
    ``report``), and whether the run is ``ok``."""
    parts = recording_parts(recording)
    if parts:
        run = load(parts, key)  # every part, in order: a restarted recorder continued in the next
        reports = run.report.parts
        result["recordings"] = [
            {
                "path": str(pt),
                "complete": r.complete,
                "messages": r.messages,
                "loss_bound_s": r.loss_bound_s,
                "error": r.error,
            }
            for pt, r in zip(parts, reports)
        ]
        result["recording_parts"] = len(parts)
        result["incomplete_parts"] = run.report.incomplete_parts
        result["recording_complete"] = run.report.complete
        result["signature"] = run.report.signature
        stats_file = stats_path_for(parts[-1])
        if stats_file.exists():
            result["recorder"] = json.loads(stats_file.read_text())
        result["metrics"] = run.metrics() if run.described else {}
        (out / "metrics.json").write_text(json.dumps(result["metrics"], indent=2))
        if report:
            result["figures"] = _figures(run, out, artefact)
            result["report"] = _html_report(run, out / "report.html")
        plant_ok = result["services"].get("plant", {}).get("exit") == 0
        # a killed recorder leaves a part cut short; the one that finished the run is last
        result["ok"] = bool(plant_ok and run.report.complete and "error" not in result
                            and run.report.signature["status"] in ("verified", "unsigned"))
    else:
        result["error"] = result.get("error", "no recording was written")


def _cannot_run(c: _Child) -> str:
    """Why a service that exited with ``EXIT_NO_RESTART`` cannot run: its own last error."""
    return f"{c.name} cannot run: {_error_line(c.log_path) or 'see ' + str(c.log_path)}"


def _error_line(path: Path) -> str | None:
    """The last error a service printed in its log (``tubempc <command>: error: ...``)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 65536))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("tubempc ") and ": error: " in line:
            return line.split(": error: ", 1)[1].strip()[:1000]
    return None


def _last_json_line(path: Path) -> dict | None:
    """The last line of a service's log that is a JSON object (the statistics it prints)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{"):
            with contextlib.suppress(ValueError):
                return json.loads(line)
    return None


def _figures(run, out: Path, artefact: Path | None = None) -> list[str]:
    try:
        design = None
        if artefact is not None and Path(artefact).exists():
            design = load_artefact(artefact)  # the run's own design (a system's sets figure)
        return [str(p) for p in report.figures(run, out, design)]
    except Exception as e:  # noqa: BLE001 - a figure must not lose the run's results
        return [f"figures failed: {type(e).__name__}: {e}"]


def _html_report(run, path: Path) -> str | None:
    """The self-contained HTML report of the run (``tubempc report``), or None if it failed."""
    try:
        return str(report.write_report(run, path))
    except Exception:  # noqa: BLE001 - a report must not lose the run's results
        return None


def summary(result: dict) -> str:
    lines = [f"recording: {result['recording']}"]
    if result.get("previous_run"):
        lines.insert(0, f"(the previous run in that directory moved to {result['previous_run']})")
    if Path(result["artefact"]).exists():  # (not written when the design could not be made)
        lines.append(f"artefact:  {result['artefact']}")
    if result.get("report"):
        lines.append(f"report:    {result['report']}")
    if result.get("foxglove_layout"):
        lines.append(f"layout:    {result['foxglove_layout']} (Foxglove: Layouts, Import)")
    met = result.get("metrics") or {}
    robots = met.get("robots", {"r0": met} if met else {})
    robots = {r: robots[r] for r in sorted(robots, key=keys.robot_order)}
    if robots:
        lines += kinds.named(result.get("kind", "robot")).summary_lines(robots)
    if "error" in result:
        lines.append(f"error: {result['error']}")
    lines.append("ok" if result.get("ok") else "FAILED")
    return "\n".join(lines)
