"""tubempc.wire.keys: build/parse round trips, refusal of bad ids and foreign keys."""

from __future__ import annotations

import fnmatch
import random

import pytest

from tubempc.errors import MessageError
from tubempc.wire import keys
from tubempc.wire import messages as m


@pytest.mark.parametrize("robot", ["r1", "robot_07", "A-b_c", "x" * 64, "0"])
@pytest.mark.parametrize(
    "build, kind, cls",
    [
        (keys.state, "state", m.State),
        (keys.cmd, "cmd", m.Command),
        (keys.diag, "diag", m.Diagnostics),
    ],
)
def test_robot_keys_round_trip(robot, build, kind, cls):
    key = build(robot)
    assert key == f"tubempc/{robot}/{kind}"
    assert keys.robot_of(key) == robot
    assert keys.kind_of(key) == kind
    assert keys.message_type_for_key(key) is cls


@pytest.mark.parametrize(
    "key, kind, cls",
    [
        (keys.DESIGN, "design", None),
        (keys.DESIGN_INFO, "design_info", m.DesignInfo),
        (keys.RUN_INFO, "run_info", m.RunInfo),
        (keys.events("plant"), "events", m.Event),
        (keys.alive("controller-2"), "alive", None),
    ],
)
def test_fixed_keys(key, kind, cls):
    assert keys.kind_of(key) == kind
    assert keys.message_type_for_key(key) is cls
    with pytest.raises(MessageError, match="not a per-robot key"):
        keys.robot_of(key)


def test_constants_and_wildcards():
    assert keys.DESIGN == "tubempc/design/artefact"
    assert keys.DESIGN_INFO == "tubempc/design/info"
    assert keys.RUN_INFO == "tubempc/run/info"
    assert keys.ALL == "tubempc/**"
    assert keys.all_states() == "tubempc/*/state"
    assert keys.all_cmds("fleetA") == "tubempc/fleetA$*/cmd"
    assert keys.all_diags() == "tubempc/*/diag"
    assert keys.all_alive() == "tubempc/alive/*"
    assert keys.all_events() == "tubempc/events/*"
    assert keys.service_of(keys.events("recorder")) == "recorder"
    assert keys.service_of(keys.alive("plant")) == "plant"


def test_wildcards_match_with_zenoh():
    # The library never imports zenoh; the test checks the expressions with the real parser.
    import zenoh

    ke = zenoh.KeyExpr
    assert ke(keys.all_states()).intersects(ke(keys.state("r1")))
    assert not ke(keys.all_states()).intersects(ke(keys.cmd("r1")))
    assert ke(keys.all_states("fleetA")).intersects(ke(keys.state("fleetA-07")))
    assert not ke(keys.all_states("fleetA")).intersects(ke(keys.state("fleetB-07")))
    assert ke(keys.ALL).includes(ke(keys.DESIGN))
    for key in (keys.state("a"), keys.events("x"), keys.alive("y"), keys.DESIGN_INFO):
        assert str(ke(key)) == key  # already canonical


BAD_ROBOTS = [
    ("", "must match"),
    ("a/b", "must match"),
    ("a b", "must match"),
    ("*", "must match"),
    ("**", "must match"),
    ("a$*", "must match"),
    ("é", "must match"),
    ("x" * 65, "must match"),
    ("design", "reserved"),
    ("events", "reserved"),
    ("alive", "reserved"),
    ("run", "reserved"),
    (None, "must be a string"),
    (7, "must be a string"),
]


@pytest.mark.parametrize("robot, match", BAD_ROBOTS)
def test_bad_robot_ids(robot, match):
    for build in (keys.state, keys.cmd, keys.diag):
        with pytest.raises(MessageError, match=match) as info:
            build(robot)
        assert info.value.field == "robot"


@pytest.mark.parametrize("service", ["", "a/b", "*", None])
def test_bad_service_names(service):
    with pytest.raises(MessageError):
        keys.events(service)
    with pytest.raises(MessageError):
        keys.alive(service)


def test_bad_fleet_prefix():
    with pytest.raises(MessageError) as info:
        keys.all_states("a/b")
    assert info.value.field == "fleet_prefix"


@pytest.mark.parametrize(
    "key",
    [
        "tubempc",
        "tubempc/r1",
        "tubempc/r1/state/extra",
        "other/r1/state",
        "tubempc/r1/odometry",
        "tubempc/*/state",
        "tubempc/design/state",
        "tubempc/design/other",
        "tubempc/run/other",
        "tubempc/events/a b",
        "tubempc//state",
        "",
        42,
    ],
)
def test_foreign_keys_refused(key):
    with pytest.raises(MessageError) as info:
        keys.kind_of(key)
    assert info.value.field == "key"
    with pytest.raises(MessageError):
        keys.message_type_for_key(key)


def test_heartbeat_keys():
    from tubempc.wire import messages as m

    assert keys.beat("controller0") == "tubempc/beat/controller0"
    assert keys.kind_of("tubempc/beat/recorder") == "beat"
    assert keys.service_of("tubempc/beat/recorder") == "recorder"
    assert keys.message_type_for_key("tubempc/beat/plant") is m.Heartbeat
    assert keys.all_beats() == "tubempc/beat/*"
    with pytest.raises(m.MessageError):
        keys.state("beat")  # a reserved chunk: no robot may be called so


def _matches_by_recursion(chunks, pattern):
    """The matcher as first written (exponential in the number of ``**``): the oracle."""
    if not pattern:
        return not chunks
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_matches_by_recursion(chunks[i:], rest) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    glob = head.replace("$*", "*")
    ok = chunks[0] == head or ("*" in glob and fnmatch.fnmatchcase(chunks[0], glob))
    return ok and _matches_by_recursion(chunks[1:], rest)


def test_matches_agrees_with_the_recursive_matcher_and_many_double_stars_are_cheap():
    """Found by a fuzzer: the recursive matcher was exponential in the number of ``**`` (a
    40-chunk key against six of them ran for seconds): the table of ``key × pattern`` gives
    the same answers on 20 000 random pairs, and eight ``**`` against 30 chunks at once."""
    rnd = random.Random(3)
    atoms = ["a", "b", "ab", "tubempc", "r1", "state"]
    pats = [*atoms, "*", "**", "a$*", "r*", "$*b"]
    for _ in range(20_000):
        key = "/".join(rnd.choice(atoms) for _ in range(rnd.randint(1, 6)))
        pat = "/".join(rnd.choice(pats) for _ in range(rnd.randint(1, 6)))
        assert keys.matches(key, pat) == _matches_by_recursion(key.split("/"), pat.split("/"))
    assert not keys.matches("/".join(["a"] * 30), "/".join(["**"] * 8 + ["b"]))
    assert keys.matches("/".join(["a"] * 30 + ["b"]), "/".join(["**"] * 8 + ["b"]))


def test_robot_order_of_digits_that_are_not_ascii():
    """Found by a fuzzer: ``'²'.isdigit()`` but ``int('²')`` raises."""
    assert sorted(["r10", "r2", "r1²"], key=keys.robot_order) == ["r1²", "r2", "r10"]
