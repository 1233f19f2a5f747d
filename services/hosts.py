"""The secrets of a deployment across hosts: one router per host, the routers linked by mutual
TLS, each router's access control holding the rules of the roles whose sessions land on it
and, for each link, only what the roles of its two sides may send
(:func:`tubempc.access.link_rules`).

:func:`write_hosts` makes, per host, what ``run_secrets`` makes for one router: a fresh
password per role of the host, the router's dictionary and configuration, a client
configuration per role (connect the host's own router). A router that connects to another
gets a user of its own on that router (``<host>-router``) and proves itself twice: its
certificate (the link's subject matches its common name) and its password. The certificates
come from ``deploy/security/make-certs.sh`` with ``ROUTERS="<host>-router ..."`` (one CA);
each host's are copied into its secrets, named relative to its router's configuration
(nothing fixed in a committed file, no path of the machine that made them).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from tubempc import access
from tubempc.errors import ScenarioError
from tubempc.wire import keys

from . import bus
from .launcher.options import _write_private

__all__ = ["Host", "write_hosts", "router_user", "read_topology"]

_FIELDS = {"roles", "listen", "link_listen", "connect", "fleet", "rate_limit"}


@dataclass(frozen=True)
class Host:
    """One host of a deployment. ``roles``: the services whose sessions land on its router;
    ``listen``: the endpoint its clients connect to (``tcp/…``); ``link_listen``: the TLS
    endpoint other routers connect to (``tls/…``), if any; ``connect``: the TLS endpoints of
    the routers it connects to, by host name; ``fleet``: controller identities bound to their
    robots (as ``run_secrets``'s ``controllers``); ``rate_limit``: ``(agents, period_s)``, the
    agents whose state, command and diagnostics keys the router bounds per session to a few
    puts per period (:func:`tubempc.access.rate_limits`; a realtime run's), or ``None``."""

    name: str
    roles: tuple[str, ...]
    listen: str
    link_listen: str | None = None
    connect: dict[str, str] = field(default_factory=dict)
    fleet: dict[str, list[str]] | None = None
    rate_limit: tuple[tuple[str, ...], float] | None = None


_WAIT = {"timeout_ms": -1, "exit_on_failure": False,
         "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}}
"""Wait for the peer forever and retry 100 ms → 1 s (as ``deploy/zenoh/client.json5``)."""


def fleet_selection(patterns: list[str]) -> list[str]:
    """A controller identity's robots (ACL globs) as its selection: one prefix ``p0r*`` is
    ``--fleet-prefix p0r``, exact ids are ``--robots a,b``; anything else a controller cannot
    select is a :class:`~tubempc.errors.ScenarioError`."""
    if len(patterns) == 1 and patterns[0].endswith("*") and "*" not in patterns[0][:-1]:
        return ["--fleet-prefix", patterns[0][:-1]]
    if patterns and all("*" not in p for p in patterns):
        return ["--robots", ",".join(patterns)]
    raise ScenarioError(f"a fleet is one prefix (p0r*) or exact robot ids, not {patterns}",
                        field="fleet")  # fmt: skip


def router_user(host: str) -> str:
    """The identity of a host's router on a link: its user name and certificate CN."""
    return f"{host}-router"


TLS_FILES = ("ca.pem", "router.pem", "router.key")
"""The certificates a host's ``secrets/`` holds: the CA's, its router's and its key."""


def _tls(certs: Path, host: str, secrets_dir: Path) -> dict:
    """Copy the CA's and the host's router certificate and key into its ``secrets/`` (each
    host holds only its own key) and name them there, relative to the configuration."""
    me = router_user(host)
    for name, source in zip(TLS_FILES, ("ca.pem", f"{me}.pem", f"{me}.key"), strict=True):
        try:
            data = (certs / source).read_bytes()
        except OSError as e:
            raise ScenarioError(f"no certificate {certs / source} ({e.strerror}): make them with "
                                f'ROUTERS="{me} ..." deploy/security/make-certs.sh',
                                field="certs") from e  # fmt: skip
        _write_private(secrets_dir / name, data.decode())
    return {
        "root_ca_certificate": "ca.pem",
        "listen_certificate": "router.pem",
        "listen_private_key": "router.key",
        "connect_certificate": "router.pem",
        "connect_private_key": "router.key",
        "enable_mtls": True,
    }


def _roles(h: Host) -> list[str]:
    return [r for r in h.roles if not (h.fleet and r == "controller")]


def _reached(links: list[tuple[str, str]], start: str, across: str = "") -> set[str]:
    """The hosts reached from ``start`` along ``links``, without the link to ``across``."""
    seen, todo = {start}, [start]
    while todo:
        here = todo.pop()
        for a, b in links:
            for x, y in ((a, b), (b, a)):
                if x == here and y not in seen and {x, y} != {start, across}:
                    seen.add(y)
                    todo.append(y)
    return seen


def _side(hosts: dict[str, Host], links: list[tuple[str, str]], start: str,
          across: str) -> tuple[list[str], dict]:  # fmt: skip
    """The roles (and controller identities) of every host reached from ``start`` without
    the link to ``across``: what may come through that link from ``start``'s side."""
    seen = _reached(links, start, across)
    roles = sorted({r for name in seen for r in _roles(hosts[name])})
    fleet = {k: v for name in seen for k, v in (hosts[name].fleet or {}).items()}
    return roles, fleet


def _check(hosts: list[Host]) -> None:
    """The links of ``hosts`` form a tree of known hosts (``ValueError`` naming what not)."""
    if not hosts:
        raise ValueError("no host")
    by_name = {h.name: h for h in hosts}
    if len(by_name) != len(hosts):
        raise ValueError("two hosts of the same name")
    for h in hosts:
        if len(h.connect) > 1:
            raise ValueError(f"host {h.name}: a router connects to one other router here")
        for peer in h.connect:
            if peer not in by_name or by_name[peer].link_listen is None:
                raise ValueError(f"host {h.name} connects to {peer!r}, which has no link_listen")
    links = [(h.name, peer) for h in hosts for peer in h.connect]
    reached = _reached(links, hosts[0].name)
    if len(reached) < len(hosts):
        raise ValueError(f"no link joins {sorted(set(by_name) - reached)} to {hosts[0].name}: "
                         "the hosts' links must form a tree")  # fmt: skip
    if len(links) != len(hosts) - 1:
        raise ValueError("the hosts' links make a cycle: they must form a tree")


def write_hosts(out: Path, hosts: list[Host], certs: Path) -> dict[str, dict[str, Path]]:
    """The secrets of every host in ``out/<host>/secrets/`` (directories 0700, files 0600):
    ``credentials.txt``, ``router.json``, ``<role>.json`` per role, and the certificates of
    its router (:data:`TLS_FILES`, copied from ``certs``, the directory ``make-certs.sh``
    made). The router's configuration names its files relative to itself, so the directory
    works wherever it is copied (or loaded as a systemd unit's credentials). Returns, per
    host, ``{"router": path, role: path, ...}``.

    The hosts' links form a tree (each router connects to at most one other; no cycle): the
    rules of a link let through what the roles of every host on each side may send, so a
    host between two others forwards what crosses it, and nothing else."""
    _check(hosts)
    by_name = {h.name: h for h in hosts}
    # who connects to whom: each such link has a password of its own
    links = {(h.name, peer): access.make_password() for h in hosts for peer in h.connect}
    files: dict[str, dict[str, Path]] = {}
    for h in hosts:
        secrets_dir = out / h.name / "secrets"
        secrets_dir.mkdir(parents=True, mode=0o700, exist_ok=True)
        secrets_dir.chmod(0o700)
        roles = _roles(h)
        passwords = {name: access.make_password() for name in [*roles, *(h.fleet or {})]}
        dictionary = dict(passwords)
        rules = {}
        for (a, b), password in links.items():
            peer = b if a == h.name else a if b == h.name else None
            if peer is None:
                continue
            if b == h.name:  # the peer connects here: its user and its certificate
                dictionary[router_user(peer)] = password
                subject = {"cert_common_names": [router_user(peer)],
                           "usernames": [router_user(peer)]}  # fmt: skip
            else:  # this router connects there: the peer is who its certificate says
                subject = {"cert_common_names": [router_user(peer)]}
            here, here_fleet = _side(by_name, list(links), h.name, peer)
            there, there_fleet = _side(by_name, list(links), peer, h.name)
            rules[router_user(peer)] = (subject, access.link_rules(
                router_user(peer), here, there, here_fleet=here_fleet or None,
                there_fleet=there_fleet or None))  # fmt: skip
        dict_path = secrets_dir / "credentials.txt"
        _write_private(dict_path, access.dictionary_text(dictionary))
        usrpwd: dict = {"dictionary_file": "credentials.txt"}
        if h.connect:  # its user on the router it connects to
            (peer,) = h.connect
            usrpwd.update(user=router_user(h.name), password=links[(h.name, peer)])
        listen = [h.listen] + ([h.link_listen] if h.link_listen else [])
        router = {
            "mode": "router",
            "listen": {"endpoints": listen},
            "connect": {"endpoints": list(h.connect.values()), **_WAIT},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "timestamping": {"enabled": True},
            "transport": {
                "auth": {"usrpwd": usrpwd},
                "link": {"tx": {"queue": {"size": {"real_time": 16}}},
                         "tls": _tls(certs, h.name, secrets_dir)},
            },
            "access_control": access.access_control(roles, h.fleet, rules),
            **({"downsampling": access.rate_limits(*h.rate_limit)} if h.rate_limit else {}),
        }
        files[h.name] = {"router": secrets_dir / "router.json"}
        _write_private(files[h.name]["router"], json.dumps(router, indent=2))
        for role, pw in passwords.items():
            client = {
                "mode": "client",
                "scouting": {"multicast": {"enabled": False}},
                # wait for the host's router, and reconnect after a loss: the services of
                # a host start in any order and outlive a restart of its router
                "connect": {"endpoints": [h.listen.replace("0.0.0.0", "127.0.0.1")],
                            **_WAIT},
                "transport": {
                    "auth": {"usrpwd": {"user": role, "password": pw}},
                    "link": {"tx": {"queue": {"size": {"real_time": 16}}}},
                },
            }
            files[h.name][role] = secrets_dir / f"{role}.json"
            _write_private(files[h.name][role], json.dumps(client, indent=2))
    return files


def read_topology(path: str | Path) -> list[Host]:
    """The hosts of a topology file (TOML, ``docs/deployment.md``): a table per host with
    ``roles``, ``listen``, and optionally ``link_listen``, ``connect`` (host → endpoint),
    ``fleet`` (controller identity → robots) and ``rate_limit`` (``{ agents = [...], period_s
    = ... }``). Every field is checked: an unknown one, a role
    that is none, an endpoint Zenoh would refuse or a link to no host is a
    :class:`~tubempc.errors.ScenarioError` naming it."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ScenarioError(f"cannot read the topology {path}: {e}", field="topology") from e
    hosts = []
    for name, table in doc.items():
        where = f"{name}"
        if not isinstance(table, dict):
            raise ScenarioError("a host is a table", field=where)
        keys.events(router_user(name))  # (its router's user is a name of the bus)
        extra = sorted(set(table) - _FIELDS)
        if extra:
            raise ScenarioError(f"unknown field(s) {extra}; a host has {sorted(_FIELDS)}",
                                field=f"{where}.{extra[0]}")  # fmt: skip
        roles = table.get("roles")
        if not (isinstance(roles, list) and roles and all(r in access.ROLES for r in roles)):
            raise ScenarioError(f"a list of roles among {', '.join(access.ROLES)}: {roles!r}",
                                field=f"{where}.roles")  # fmt: skip
        endpoints = {}
        for key in ("listen", "link_listen"):
            value = table.get(key)
            if value is None and key == "link_listen":
                continue
            if not isinstance(value, str):
                raise ScenarioError("an endpoint, e.g. tcp/0.0.0.0:7447", field=f"{where}.{key}")
            try:
                endpoints[key] = bus.check_endpoint(value, listen=True)
            except ValueError as e:
                raise ScenarioError(str(e), field=f"{where}.{key}") from e
        if "link_listen" in endpoints and not endpoints["link_listen"].startswith("tls/"):
            raise ScenarioError("the link between routers is TLS: tls/HOST:PORT",
                                field=f"{where}.link_listen")  # fmt: skip
        connect = table.get("connect", {})
        if not isinstance(connect, dict) or not all(
            isinstance(v, str) and v.startswith("tls/") for v in connect.values()
        ):
            raise ScenarioError("a table host = \"tls/HOST:PORT\"", field=f"{where}.connect")
        fleet = table.get("fleet")
        if fleet is not None and not (isinstance(fleet, dict) and all(
            isinstance(v, list) and all(isinstance(r, str) for r in v) for v in fleet.values()
        )):  # fmt: skip
            raise ScenarioError("a table controller = [robot ids]", field=f"{where}.fleet")
        for ident, robots in (fleet or {}).items():
            if not robots:
                continue  # (an identity bound to no robot commands none)
            try:
                fleet_selection(robots)
            except ScenarioError as e:
                raise ScenarioError(str(e), field=f"{where}.fleet.{ident}") from e
        rate = table.get("rate_limit")
        if rate is not None:
            agents, period = (rate.get("agents"), rate.get("period_s")) if isinstance(
                rate, dict) else (None, None)  # fmt: skip
            if not (isinstance(agents, list) and agents and all(isinstance(a, str) for a in agents)
                    and isinstance(period, (int, float)) and period > 0
                    and set(rate) == {"agents", "period_s"}):  # fmt: skip
                raise ScenarioError("{ agents = [robot ids], period_s = seconds of a step "
                                    "(realtime) }", field=f"{where}.rate_limit")  # fmt: skip
            for a in agents:
                try:
                    keys.state(a)  # a name of the bus
                except ValueError as e:
                    raise ScenarioError(str(e), field=f"{where}.rate_limit.agents") from e
            rate = (tuple(agents), float(period))
        hosts.append(Host(name, tuple(roles), endpoints["listen"], endpoints.get("link_listen"),
                          dict(connect), fleet, rate))  # fmt: skip
    if not hosts:
        raise ScenarioError("no host", field="topology")
    try:
        _check(hosts)
    except ValueError as e:
        raise ScenarioError(str(e), field="topology") from e
    return hosts
