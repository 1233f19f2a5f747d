"""The demo's options (:class:`DemoOptions`, faults, role configurations), its plan (:class:`Plan`:
where it runs and with whose rights) and the per-run secrets it makes: the users, passwords
and access control of its secured router, the recording's signing key (:func:`run_secrets`)."""

from __future__ import annotations

import json
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path

from tubempc import access
from tubempc.wire.signing import make_key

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


@dataclass
class Plan:
    """Where one demo runs and with whose rights, decided by the recipe before any process
    starts (:mod:`~services.launcher.demo`) and read by its supervision: its directories, the
    router's endpoint and configuration, the roles' credentials (the secured embedded
    router's run) or configuration files."""

    out: Path
    previous: Path | None
    endpoint: str
    secured: dict[str, Path]
    role_configs: dict[str, str]
    router_file: str | None = None
    router_conf: object = None
    signing_key: Path | None = None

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
