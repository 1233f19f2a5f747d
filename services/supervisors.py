"""How each host of a deployment keeps its services running, with the engines people already
run: a systemd unit per service and a compose file per host (``tubempc hosts``,
``docs/deployment.md``).

Both run the same commands with the same checks as the demo's launcher:

- **ready** when the service's liveliness token is declared (``tubempc/alive/<name>``): the
  services tell systemd so (``Type=notify``, ``READY=1``); compose asks
  ``tubempc-healthcheck``;
- **alive** while the service's own loop beats (``tubempc/beat/<name>``, every 0.5 s): each
  beat is also systemd's watchdog ping (``WatchdogSec``); compose's healthcheck asks
  ``--beat-within``. A loop that is stuck while Zenoh keeps its session alive is restarted;
- **restarted** on failure, but not after exit code 3 (``EXIT_NO_RESTART``: the service
  stopped on what it was given; running it again would fail alike).

Each unit gets its host's secrets as *its own credentials* (``LoadCredential``: systemd
copies the files it names into a directory only the unit reads, ``%d``), runs as a user of its
own (``DynamicUser``) and keeps its data in its state directory. The run's parameters (the
scenario, the clock, extra arguments per service) are in one environment file per host,
``tubempc.env``, read by the units and by compose alike.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass
from pathlib import Path

from .hosts import TLS_FILES, fleet_selection

__all__ = ["Service", "services_of", "units", "compose", "environment", "write_supervision"]

# The roles that are services of their own; the others (observer, foxglove, ros2, launcher)
# are people's tools or the demo's own, started by hand.
_COMMAND = {"plant": "plant", "recorder": "recorder", "designer": "design",
            "controller": "controller"}  # fmt: skip

ENVIRONMENT = {
    "TUBEMPC_SCENARIO": "challenging",
    "TUBEMPC_CONTROLLER_ARGS": "--controller online",
    "TUBEMPC_PLANT_ARGS": "--clock realtime --robots 1 --require controller,recorder "
    "--wait-peers 600",
    "TUBEMPC_RECORDER_ARGS": "--flush-interval 0.5",
    "TUBEMPC_DESIGN_ARGS": "",
}
"""The run's parameters on every host, with their defaults (``tubempc.env``)."""

WATCHDOG_S = 5
"""A service whose loop has not beaten for this long is restarted (the launcher's
``--stuck-after`` default)."""


@dataclass(frozen=True)
class Service:
    """One service of a host: its unit ``tubempc-<name>``, the role whose credentials it
    uses, and its command line (``{secrets}``, ``{state}``, ``{cache}`` stand for its
    credentials', state and cache directories; ``$VAR`` / ``${VAR}`` for the environment's
    arguments / argument)."""

    name: str
    role: str
    argv: tuple[str, ...]
    watchdog: bool = True
    stop_s: int = 10


def _place(word: str, secrets: str, state: str, cache: str) -> str:
    return word.replace("{secrets}", secrets).replace("{state}", state).replace("{cache}", cache)


def services_of(host) -> list[Service]:
    """The services of a :class:`~services.hosts.Host`, its router first."""
    out = [Service("router", "router", ("router", "--config", "{secrets}/router.json",
                                        "--log-level", "info"), watchdog=False)]  # fmt: skip
    for role in host.roles:
        if role not in _COMMAND:
            continue
        if role == "controller":
            for ident, robots in (host.fleet or {"controller": None}).items():
                select = fleet_selection(robots) if robots else []
                out.append(Service(ident, ident, (
                    "controller", "--config", f"{{secrets}}/{ident}.json", "--name", ident,
                    "--scenario", "${TUBEMPC_SCENARIO}", *select,
                    "--artefact", "{state}/artefact.json", "--design-timeout", "600",
                    "$TUBEMPC_CONTROLLER_ARGS")))  # fmt: skip
        elif role == "plant":
            out.append(Service("plant", role, (
                "plant", "--config", "{secrets}/plant.json", "--scenario",
                "${TUBEMPC_SCENARIO}", "$TUBEMPC_PLANT_ARGS")))  # fmt: skip
        elif role == "recorder":
            out.append(Service("recorder", role, (
                "recorder", "--config", "{secrets}/recorder.json", "--out",
                "{state}/run.mcap", "$TUBEMPC_RECORDER_ARGS"), stop_s=30))  # fmt: skip
        else:
            out.append(Service("design", role, (
                "design", "--config", "{secrets}/designer.json", "--scenario",
                "${TUBEMPC_SCENARIO}", "--out", "{state}/design.json", "--cache-dir",
                "{cache}", "$TUBEMPC_DESIGN_ARGS")))  # fmt: skip
    return out


def _secret_files(service: Service) -> list[str]:
    if service.name == "router":
        return ["router.json", "credentials.txt", *TLS_FILES]
    return [f"{service.role}.json"]


def units(host, tubempc: str) -> dict[str, str]:
    """The systemd units of ``host``'s services, by file name. ``tubempc``: the absolute path
    of the ``tubempc`` command on the host. The secrets are read from
    ``/etc/tubempc/secrets`` (``%E/tubempc/secrets``), the environment from
    ``/etc/tubempc/tubempc.env``."""
    out = {}
    for s in services_of(host):
        unit = f"tubempc-{s.name}"
        words = [tubempc, *(_place(a, "%d", f"%S/{unit}", f"%C/{unit}") for a in s.argv)]
        after = "network-online.target" + ("" if s.name == "router" else
                                           " tubempc-router.service")  # fmt: skip
        lines = [
            "# made by `tubempc hosts` (docs/deployment.md): edit tubempc.env, not this",
            "[Unit]",
            f"Description=tubempc {s.name} ({host.name})",
            f"Wants={after}",
            f"After={after}",
            "",
            "[Service]",
            "Type=notify",
            "NotifyAccess=main",
            "EnvironmentFile=-%E/tubempc/tubempc.env",
            *(f"LoadCredential={f}:%E/tubempc/secrets/{f}" for f in _secret_files(s)),
            f"ExecStart={' '.join(words)}",
            "DynamicUser=yes",
            f"StateDirectory={unit}",
            f"CacheDirectory={unit}",
            "Restart=on-failure",
            "RestartSec=1",
            "RestartPreventExitStatus=3",
            f"TimeoutStopSec={s.stop_s}",
            "TimeoutStartSec=infinity",
            *([f"WatchdogSec={WATCHDOG_S}"] if s.watchdog else []),
            "",
            "[Install]",
            "WantedBy=multi-user.target",
            "",
        ]
        out[f"{unit}.service"] = "\n".join(lines)
    return out


def environment() -> str:
    """``tubempc.env``: the run's parameters, read by the units and by compose."""
    lines = ["# The run's parameters on this host (systemd: /etc/tubempc/tubempc.env; compose:",
             "# --env-file tubempc.env). Each *_ARGS is split into the service's arguments."]
    lines += [f"{k}={v}" for k, v in ENVIRONMENT.items()]
    return "\n".join(lines) + "\n"


def compose(host, image: str = "${TUBEMPC_IMAGE:-tubempc:latest}") -> str:
    """The compose file of ``host``: its router and services in one project, all on the
    host's network (the routers of the hosts link over it; the services reach their router
    at its ``listen`` address, as under systemd), the secrets mounted read-only, the data in
    named volumes."""
    services: dict = {}
    volumes: dict = {}
    for s in services_of(host):
        # its state in a volume of its own, at the image's /data/state (owned by its user)
        words = [_place(a, "/run/secrets/tubempc", "/data/state", "/data/state/cache")
                 for a in s.argv]  # fmt: skip
        # compose interpolates the environment, then splits a string command like a shell
        command = " ".join(["tubempc", *(_compose_word(w) for w in words)])
        svc: dict = {
            "image": image,
            "init": True,
            "network_mode": "host",
            "command": command,
            "volumes": ["./secrets:/run/secrets/tubempc:ro"],
            "restart": "on-failure",
        }
        if s.name != "router":
            svc["depends_on"] = {"router": {"condition": "service_started"}}
            svc["volumes"].append(f"{s.name}:/data/state")
            volumes[s.name] = {}
            svc["healthcheck"] = {
                "test": ["CMD", "tubempc-healthcheck", s.role, "--config",
                         f"/run/secrets/tubempc/{s.role}.json",
                         *(["--beat-within", "2"] if s.watchdog else [])],
                "interval": "5s", "timeout": "10s", "retries": 3, "start_period": "600s",
            }  # fmt: skip
        if s.stop_s != 10:
            svc["stop_grace_period"] = f"{s.stop_s}s"
        if s.name == "plant":
            svc["restart"] = "no"  # it runs its scenario once
        services[s.name] = svc
    doc = {"name": f"tubempc-{host.name}", "services": services, "volumes": volumes}
    head = (f"# The services of host {host.name} (made by `tubempc hosts`, docs/deployment.md):\n"
            "#   docker compose --env-file tubempc.env -f compose.yaml up -d\n")
    # JSON is YAML: one well-kept serialiser, nothing hand-quoted
    return head + json.dumps(doc, indent=2) + "\n"


def _compose_word(word: str) -> str:
    """A word of a compose command: the environment's with its default (interpolated, then
    split like a shell's words: a ``*_ARGS`` becomes arguments), the others quoted."""
    if word.startswith("$"):
        k = word.strip("${}")
        return f"${{{k}:-{ENVIRONMENT[k]}}}"
    return shlex.quote(word)


def write_supervision(out: Path, hosts, tubempc: str) -> dict[str, list[Path]]:
    """Write ``out/<host>/systemd/*.service``, ``out/<host>/compose.yaml`` and
    ``out/<host>/tubempc.env`` for every host. Returns the files per host."""
    files: dict[str, list[Path]] = {}
    for h in hosts:
        d = out / h.name
        (d / "systemd").mkdir(parents=True, exist_ok=True)
        written = []
        for name, text in units(h, tubempc).items():
            (d / "systemd" / name).write_text(text)
            written.append(d / "systemd" / name)
        (d / "compose.yaml").write_text(compose(h))
        (d / "tubempc.env").write_text(environment())
        files[h.name] = [*written, d / "compose.yaml", d / "tubempc.env"]
    return files
