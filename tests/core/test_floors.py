"""The libraries' floors beside our stages (``tubempc.bench.floors``), on a fleet's real ticks
(``tubempc.bench.burst.fleet_ticks``). No time or ratio is asserted (a shared, noisy machine):
that the ticks are the traffic a recorder takes in, that every stage is measured on every
message, that the timed writers wrote every message (read back), and that bad input is
refused by name."""

from __future__ import annotations

import math

import pytest

from tubempc.bench import burst, floors
from tubempc.errors import MessageError
from tubempc.robot.design import design_for
from tubempc.scenario import load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m


@pytest.fixture(scope="module")
def ticks():
    sc = load_scenario("challenging")
    art, _ = design_for(sc)
    return burst.fleet_ticks(sc, art, robots=3, ticks=2)


def test_a_tick_is_every_robots_state_command_and_diagnostics(ticks):
    assert len(ticks) == 2
    for tick in ticks:
        kinds = sorted(keys.kind_of(k) for k, _ in tick)
        assert kinds == ["cmd"] * 3 + ["diag"] * 3 + ["state"] * 3
        for key, payload in tick:
            msg = m.decode(payload)
            assert type(msg) in keys.message_types_for_key(key)
            assert msg.robot == keys.robot_of(key)
    first = {m.decode(p).k for k, p in ticks[0] if keys.kind_of(k) == "state"}
    second = {m.decode(p).k for k, p in ticks[1] if keys.kind_of(k) == "state"}
    assert {k + 1 for k in first} == second  # the robots move on a step a tick


def test_every_stage_is_measured_on_every_message(ticks):
    payloads = [x for tick in ticks for x in tick]
    out = floors.measure_floors(payloads, repeat=1, at_least=50)
    n = out["messages"]
    assert n >= 50 and n % len(payloads) == 0
    assert out["written_back"] == n  # the timed writer wrote them all
    assert sum(out["by_type"].values()) == n
    assert set(out["by_type"]) == {"tubempc.State", "tubempc.Command", "tubempc.Diagnostics"}
    per = out["per_message_us"]
    assert set(per) == set(floors.STAGES)
    assert all(math.isfinite(v) and v >= 0 for v in per.values())
    assert out["distinct"] == len(payloads)
    assert set(out["ratios"]) == {"recording_write / mcap_write", "validate / msgpack_parse",
                                  "decode / msgpack_parse", "encode / msgpack_pack"}
    text = floors.format_floors(out)
    assert all(stage in text for stage in floors.STAGES)


@pytest.mark.parametrize(
    "payloads, error",
    [([], ValueError), ([("tubempc/r0/state", b"\x80")], MessageError),
     ([("tubempc/r0/state", b"not msgpack")], MessageError)],
)
def test_bad_input_is_refused(payloads, error):
    with pytest.raises(error):
        floors.measure_floors(payloads, repeat=1, at_least=1)

