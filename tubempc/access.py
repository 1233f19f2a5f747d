"""Who may send and receive what on the bus: the access-control rules of a tubempc router.

Pure data (no Zenoh): :func:`access_control` returns the ``access_control`` section of a Zenoh
router configuration, with a subject per role (the user name authenticated by
``transport/auth/usrpwd``), default deny. It is the same policy as
``deploy/security/router-auth.json5`` (a test compares them) and is what the demo's embedded
router applies with the credentials it makes for each run (``services/launcher/options.py``).

The roles: ``plant``, ``controller``, ``designer``, ``recorder``, ``launcher`` (the services)
and ``observer`` (an operator's own tool: reads everything, sends nothing). See
``docs/security.md`` for the rules and for what zenoh 1.10 needs (writer-side filtering, so
every role sees the subscriptions on ``tubempc/**``).
"""

from __future__ import annotations

import argparse
import json
import secrets
from collections.abc import Iterable

from .wire import keys

__all__ = ["ROLES", "SERVICE_ROLES", "access_control", "link_rules", "make_password",
           "dictionary_text", "rate_limits", "RATE_PER_PERIOD"]

SERVICE_ROLES = ("launcher", "plant", "controller", "designer", "recorder")
"""The roles of the services of a run."""

ROLES = (*SERVICE_ROLES, "observer", "foxglove", "ros2")
"""Every role: the services, an operator's read-only tool, the live viewer (``tubempc
foxglove``: reads everything, announces itself) and the ROS 2 side of a run (``tubempc
ros2-robot``, the bridge's session to the robot's graph)."""

ROS2_DATA = "0/**"
"""The data keys of ROS_DOMAIN_ID 0 (rmw_zenoh's ``<domain>/<topic>/<type>/<hash>``)."""
ROS2_GRAPH = "@ros2_lv/0/**"
"""The ROS 2 graph's liveliness tokens of ROS_DOMAIN_ID 0."""

P = keys.PREFIX


def _rule(rid: str, flow: str, messages: Iterable[str], key_exprs: Iterable[str]) -> dict:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


_SHARED = [
    # writer-side filtering: without it no role sends anything (docs/security.md)
    _rule("see_subscribers", "egress", ["declare_subscriber"], [keys.ALL]),
    _rule(
        "watch_presence",
        "ingress",
        ["declare_liveliness_subscriber", "liveliness_query"],
        [keys.all_alive()],
    ),
    _rule("see_presence", "egress", ["liveliness_token"], [keys.all_alive()]),
]

_ROLE_RULES: dict[str, list[dict]] = {
    "plant": [
        _rule(
            "plant_publish",
            "ingress",
            ["put"],
            [keys.all_states(), keys.RUN_INFO, keys.events("plant"), keys.beat("plant")],
        ),
        _rule("plant_subscribe", "ingress", ["declare_subscriber"], [keys.all_cmds()]),
        _rule("plant_alive", "ingress", ["liveliness_token"], [keys.alive("plant")]),
        _rule("plant_receive", "egress", ["put"], [keys.all_cmds()]),
        # the run's announcement, asked for by a controller that started late or again
        _rule("plant_serve_run", "ingress", ["declare_queryable", "reply"], [keys.RUN_INFO]),
        _rule("plant_receive_query", "egress", ["query"], [keys.RUN_INFO]),
    ],
    "controller": [
        _rule(
            "controller_publish",
            "ingress",
            ["put"],
            [
                keys.all_cmds(),
                keys.all_diags(),
                f"{P}/events/controller$*",
                f"{P}/beat/controller$*",
            ],
        ),
        _rule("controller_subscribe", "ingress", ["declare_subscriber"],
              [keys.all_states(), keys.RUN_INFO]),  # fmt: skip
        _rule("controller_query", "ingress", ["query"], [keys.DESIGN, keys.RUN_INFO]),
        _rule("controller_alive", "ingress", ["liveliness_token"], [f"{P}/alive/controller$*"]),
        _rule("controller_receive_states", "egress", ["put"], [keys.all_states(), keys.RUN_INFO]),
        _rule("controller_receive_design", "egress", ["reply"], [keys.DESIGN, keys.RUN_INFO]),
    ],
    "designer": [
        _rule("designer_serve", "ingress", ["declare_queryable", "reply"], [keys.DESIGN]),
        _rule(
            "designer_publish",
            "ingress",
            ["put"],
            [keys.DESIGN_INFO, keys.events("designer"), keys.beat("designer")],
        ),
        _rule("designer_alive", "ingress", ["liveliness_token"], [keys.alive("designer")]),
        _rule("designer_receive", "egress", ["query"], [keys.DESIGN]),
    ],
    "recorder": [
        _rule("recorder_subscribe", "ingress", ["declare_subscriber"], [keys.ALL]),
        _rule(
            "recorder_publish", "ingress", ["put"], [keys.events("recorder"), keys.beat("recorder")]
        ),
        _rule("recorder_alive", "ingress", ["liveliness_token"], [keys.alive("recorder")]),
        _rule("recorder_receive", "egress", ["put"], [keys.ALL]),
        # a recorder (re)started while the plant runs asks for the run's announcement
        _rule("recorder_query", "ingress", ["query"], [keys.RUN_INFO]),
        _rule("recorder_receive_run", "egress", ["reply"], [keys.RUN_INFO]),
    ],
    "launcher": [
        _rule("launcher_publish", "ingress", ["put"], [keys.events("launcher")]),
        _rule(
            "launcher_subscribe",
            "ingress",
            ["declare_subscriber"],
            [keys.events("plant"), keys.all_beats()],
        ),
        _rule("launcher_receive", "egress", ["put"], [keys.events("plant"), keys.all_beats()]),
    ],
    "observer": [
        _rule("observer_subscribe", "ingress", ["declare_subscriber"], [keys.ALL]),
        _rule("observer_receive", "egress", ["put"], [keys.ALL]),
    ],
    "ros2": [
        # a ROS 2 participant of domain 0: its topics' samples and the graph's tokens, nothing
        # of tubempc's keys but what every role sees
        _rule("ros2_data", "ingress", ["put", "declare_subscriber"], [ROS2_DATA]),
        _rule("ros2_receive", "egress", ["put", "declare_subscriber"], [ROS2_DATA]),
        _rule("ros2_graph", "ingress",
              ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
              [ROS2_GRAPH]),  # fmt: skip
        _rule("ros2_see_graph", "egress", ["liveliness_token"], [ROS2_GRAPH]),
        # the simulated robots' service (tubempc ros2-robot) beats and says it is ready, so a
        # supervisor sees it hang as it sees any service
        _rule("ros2_publish", "ingress", ["put"],
              [keys.events("ros2-robot"), keys.beat("ros2-robot")]),  # fmt: skip
        _rule("ros2_alive", "ingress", ["liveliness_token"], [keys.alive("ros2-robot")]),
    ],
    "foxglove": [
        _rule("foxglove_subscribe", "ingress", ["declare_subscriber"], [keys.ALL]),
        _rule(
            "foxglove_publish", "ingress", ["put"], [keys.events("foxglove"), keys.beat("foxglove")]
        ),
        _rule("foxglove_alive", "ingress", ["liveliness_token"], [keys.alive("foxglove")]),
        _rule("foxglove_receive", "egress", ["put"], [keys.ALL]),
    ],
}


def _robot_keys(robot: str) -> tuple[str, str, str]:
    """(state, cmd, diag) key expressions of a robot id, or of a prefix ``p*``: every robot
    whose id starts with ``p`` (``tubempc/p$*/state``, ...)."""
    if robot.endswith("*"):
        prefix = robot[:-1]
        return keys.all_states(prefix), keys.all_cmds(prefix), keys.all_diags(prefix)
    keys.check_robot(robot)
    return keys.state(robot), keys.cmd(robot), keys.diag(robot)


def controller_rules(name: str, robots: Iterable[str]) -> list[dict]:
    """The rules of one controller identity bound to the robots it serves: it may command,
    and read the states of, those robots only. A robot id per robot (per-robot key
    expressions), or a prefix ``p*`` for every robot whose id starts with ``p`` (one key
    expression: what a controller serving ``--fleet-prefix p`` subscribes to)."""
    keys.events(name)  # (checks the name)
    triples = [_robot_keys(r) for r in robots]
    states = [t[0] for t in triples]
    rules = [
        _rule(
            f"{name}_publish",
            "ingress",
            ["put"],
            [
                *(t[1] for t in triples),
                *(t[2] for t in triples),
                keys.events(name),
                keys.beat(name),
            ],
        ),
        _rule(f"{name}_subscribe", "ingress", ["declare_subscriber"], [*states, keys.RUN_INFO]),
        _rule(f"{name}_query", "ingress", ["query"], [keys.DESIGN, keys.RUN_INFO]),
        _rule(f"{name}_alive", "ingress", ["liveliness_token"], [keys.alive(name)]),
        _rule(f"{name}_receive_states", "egress", ["put"], [*states, keys.RUN_INFO]),
        _rule(f"{name}_receive_design", "egress", ["reply"], [keys.DESIGN, keys.RUN_INFO]),
    ]
    return [r for r in rules if r["key_exprs"]]  # (a controller without robots: no keys)


def access_control(
    roles: Iterable[str] = SERVICE_ROLES,
    fleet: dict[str, Iterable[str]] | None = None,
    links: dict[str, tuple[dict, list[dict]]] | None = None,
) -> dict:
    """The ``access_control`` section for ``roles`` (each a subject whose user name is the
    role's name): default deny, each role allowed what its job needs.

    ``fleet`` (controller name → the robots it serves) binds each controller identity (its
    user name is its name, e.g. ``controller0``) to its robots (:func:`controller_rules`);
    then the generic ``controller`` role, which may command every robot, should not be among
    ``roles``. ``links`` (link name → (its subject's attributes, e.g. ``{"cert_common_names":
    [...]}``, its rules: :func:`link_rules`)) adds the links to peer routers."""
    roles = list(roles)
    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise ValueError(f"unknown role(s) {unknown}; roles are {', '.join(ROLES)}")
    role_rules = {role: _ROLE_RULES[role] for role in roles}
    for name, robots in (fleet or {}).items():
        if name in role_rules:
            raise ValueError(f"controller name {name!r} is also a role")
        role_rules[name] = controller_rules(name, robots)
    rules = [dict(r) for r in _SHARED]
    subjects, policies = [], []
    for role, own in role_rules.items():
        rules += [dict(r) for r in own]
        subjects.append({"id": role, "usernames": [role]})
        policies.append(
            {
                "id": role,
                "subjects": [role],
                "rules": [r["id"] for r in _SHARED] + [r["id"] for r in own],
            }
        )
    for link, (subject, own) in (links or {}).items():
        if link in role_rules:
            raise ValueError(f"link name {link!r} is also a role")
        rules += [dict(r) for r in own]
        subjects.append({"id": link, **subject})
        policies.append({"id": link, "subjects": [link], "rules": [r["id"] for r in own]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


LINK_MESSAGES = ("put", "declare_subscriber", "declare_queryable", "query", "reply",
                 "liveliness_token")
"""What crosses a link between two routers: the messages a session sends."""


def _sends(roles: Iterable[str], fleet: dict[str, Iterable[str]] | None) -> dict[str, set[str]]:
    """Per message of :data:`LINK_MESSAGES`, the key expressions the sessions of ``roles``
    (and the controller identities of ``fleet``) may send: their own ingress rules."""
    own = [r for role in roles for r in _ROLE_RULES[role]]
    own += [r for name, robots in (fleet or {}).items() for r in controller_rules(name, robots)]
    out: dict[str, set[str]] = {msg: set() for msg in LINK_MESSAGES}
    for rule in own:
        if rule["flows"] == ["ingress"]:
            for msg in rule["messages"]:
                if msg in out:
                    out[msg].update(rule["key_exprs"])
    return out


RATE_PER_PERIOD = 4
"""How many messages per period one session may put on an agent's state, command or
diagnostics key (:func:`rate_limits`): one is the run's rate; four leave room for a late
one and the next arriving together."""


def rate_limits(agents: Iterable[str], period_s: float,
                per_period: float = RATE_PER_PERIOD) -> list[dict]:  # fmt: skip
    """The router's ``downsampling`` section that bounds, per session, the rate of each
    agent's ``state``, ``cmd`` and ``diag`` keys to ``per_period`` per ``period_s`` (trust
    review, second round: an authorised flood of 160 000 states a second on one key left
    32 of 60 realtime steps without a command). Zenoh keeps a rate per rule and per
    transport, and drops a put that comes sooner than ``period_s / per_period`` after the
    last it let through, before it is routed or decoded anywhere: another session's flood
    never spends the plant's allowance. A rate per agent key, so a fleet's burst (one state
    per agent at the tick) passes whole. Only for a realtime run: lockstep steps as fast as
    the loop answers."""
    freq = float(per_period) / float(period_s)
    rules = [{"key_expr": key(a), "freq": freq} for a in agents
             for key in (keys.state, keys.cmd, keys.diag)]  # fmt: skip
    if not rules:
        return []
    return [{"id": "agent_rate", "flows": ["ingress"], "messages": ["put"], "rules": rules}]


def link_rules(link: str, here: Iterable[str], there: Iterable[str], *,
               here_fleet: dict[str, Iterable[str]] | None = None,
               there_fleet: dict[str, Iterable[str]] | None = None) -> list[dict]:  # fmt: skip
    """The rules of a router's link to a peer router (the subject ``link``): the sessions of
    this router are the roles ``here``, those of the peer ``there``. Out (egress) goes what
    the roles here may send, in (ingress) what the roles there may send — per message, the
    key expressions of their own rules, nothing else — and the presence queries both ways.
    So a session's rules still hold where it lands, and the link carries no more than its
    two sides' roles may say."""
    keys.events(link)  # (checks the name)
    rules = []
    sides = (("egress", _sends(here, here_fleet)), ("ingress", _sends(there, there_fleet)))
    for flow, sends in sides:
        for msg, exprs in sends.items():
            if exprs:
                rules.append(_rule(f"{link}_{flow}_{msg}", flow, [msg], sorted(exprs)))
    for flow in ("ingress", "egress"):
        rules.append(_rule(f"{link}_{flow}_presence", flow,
                           ["declare_liveliness_subscriber", "liveliness_query"],
                           [keys.all_alive()]))  # fmt: skip
    return rules


def make_password() -> str:
    """A fresh random password: 48 hex digits (no ``:``, the dictionary's separator)."""
    return secrets.token_hex(24)


def dictionary_text(passwords: dict[str, str]) -> str:
    """The router's ``usrpwd`` dictionary file: ``user:password`` per line."""
    for user, pw in passwords.items():
        if ":" in user or ":" in pw or "\n" in user + pw:
            raise ValueError(f"user {user!r}: no ':' or newline in a user or password")
    return "".join(f"{u}:{p}\n" for u, p in passwords.items())


def main(argv: list[str] | None = None) -> int:
    """``python -m tubempc.access --controller NAME=ROBOT,ROBOT ...``: print the
    ``access_control`` section (JSON) for the service roles, each controller bound to its
    robots; paste it into a router configuration (``deploy/security/``)."""
    p = argparse.ArgumentParser(prog="python -m tubempc.access", description=main.__doc__)
    p.add_argument("--controller", action="append", default=[], metavar="NAME=ROBOTS",
                   help="a controller identity and the robots it serves (repeatable); a robot "
                   "'p*' is every robot whose id starts with p (a controller serving "
                   "--fleet-prefix p)")
    args = p.parse_args(argv)
    fleet = {}
    for text in args.controller:
        name, _, robots = text.partition("=")
        fleet[name.strip()] = [r.strip() for r in robots.split(",") if r.strip()]
    roles = [r for r in SERVICE_ROLES if not (fleet and r == "controller")]
    print(json.dumps(access_control(roles, fleet or None), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
