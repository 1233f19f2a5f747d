"""The network benchmark (services.netbench) in a tiny mode: it runs end to end on 127.0.0.1
with the real controller and recorder processes, and reports the keys ``tubempc bench`` needs.

No time or ratio is asserted (shared, noisy machine): only that the numbers exist, are finite
and positive, and that the bookkeeping is consistent.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services import netbench
from tubempc.bench import network
from tubempc.bench.burst import SyntheticFleet
from tubempc.scenario import load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m

TINY = netbench.NetBenchOptions(
    pings=100,
    loops=60,
    fleet_sizes=(2, 4),
    fleet_processes=(1, 2),
    fleet_periods=3,
    fleet_warmup=4,
    refine=0,
    time_budget_s=40.0,
    start_timeout_s=30.0,
    floor_robots=4,
    floor_ticks=3,
    floor_rounds=1,
)


def _positive_finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def result() -> dict:
    return netbench.run_network_bench(options=TINY)


@pytest.mark.network
@pytest.mark.slow
def test_headline_keys(result):
    lat = result["loop_latency_ms"]
    assert set(lat) == {"p50", "p99"}
    assert _positive_finite(lat["p50"]) and _positive_finite(lat["p99"])
    assert lat["p50"] <= lat["p99"]
    fleet = result["fleet"]
    assert isinstance(fleet["robots_per_process"], int) and fleet["robots_per_process"] >= 0
    assert fleet["criterion_ms"] == pytest.approx(0.1 * fleet["Ts_s"] * 1e3)
    json.dumps(result, allow_nan=False)  # the --json output is strict JSON
    # the same controller's step in the benchmark's own process, step after step and paced
    ip = result["step_in_process_ms"]
    assert set(ip) == {"tight", "paced", "core"}
    for summary in ip.values():
        assert summary["n"] == 30 and _positive_finite(summary["p50"])
        assert summary["p50"] <= summary["p99"] <= summary["max"]
    assert "paced as the loop paces the service" in network.format_network_table(result)


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("case", ["router", "router+recorder", "peer", "peer+recorder"])
def test_every_case_measured(result, case):
    r = result["loop_latency"][case]
    for part in ("ping_ms", "loop_ms", "step_ms"):
        s = r[part]
        assert s["n"] > 0, part
        assert _positive_finite(s["p50"]) and _positive_finite(s["p99"]), part
        assert s["p50"] <= s["p99"] <= s["max"], part
    assert r["ping_ms"]["n"] + r["ping_ms"]["lost"] <= TINY.pings
    assert r["loop_ms"]["n"] + r["loop_ms"]["lost"] <= TINY.loops
    if case.endswith("+recorder"):
        assert r["recorder"] is not None and r["recorder"]["received"] > 0


@pytest.mark.network
@pytest.mark.slow
def test_fleet_points(result):
    by = result["fleet"]["by_processes"]
    assert set(by) == {str(p) for p in TINY.fleet_processes}
    for P, detail in result["fleet"]["details"].items():
        assert detail["max_robots"] == by[P]
        assert detail["points"], P
        for p in detail["points"]:
            assert p["robots"] in TINY.fleet_sizes
            assert p["samples"] == p["robots"] * TINY.fleet_periods
            assert p["controllers_alive"]
            if p["missed"] == 0:
                assert _positive_finite(p["latency_ms"]["p99"])
            if p["ok"]:
                assert p["latency_ms"]["p99"] <= result["fleet"]["criterion_ms"]


@pytest.mark.network
@pytest.mark.slow
def test_every_fleet_case_is_measured(result):
    fl = result["fleet"]
    assert fl["case"] == "synchronous" and fl["timing"] == "synchronous" and fl["recorder"]
    assert set(fl["cases"]) == set(TINY.fleet_cases)
    assert fl["cases"]["synchronous"]["robots_per_process"] == fl["robots_per_process"]
    for name, details in fl["details_by_case"].items():
        timing, with_rec = netbench.FLEET_CASES[name]
        assert fl["cases"][name]["recorder"] == with_rec
        assert (fl["cases"][name]["recorder_counts"] is not None) == with_rec
        assert set(details) == {str(p) for p in TINY.fleet_processes}
        for detail in details.values():
            assert all(p["timing"] == timing for p in detail["points"])
            assert all(p["samples"] == p["robots"] * TINY.fleet_periods for p in detail["points"])
            for p in detail["points"]:
                assert ("recorder" in p["cpu_ms_per_state"]) == with_rec


class _LateController:
    """A publisher standing in for the bus and a controller: each state put is answered by
    its command into ``inbox`` ``delay_s`` later (on a timer thread)."""

    def __init__(self, inbox, delay_s: float):
        self.inbox, self.delay_s, self.timers = inbox, delay_s, []

    def put(self, data: bytes) -> None:
        st = m.decode(data, m.State)
        cmd = m.encode(m.Command(
            robot=st.robot, seq=st.seq, stamp_ns=st.stamp_ns, k=st.k, V=[0.0, 0.0],
            u=[0.0, 0.0], e=[0.0, 0.0, 0.0], status="ok", step_time_ms=0.1,
            design_hash="0" * 16, run=st.run,
        ))  # fmt: skip
        key = keys.cmd(st.robot)
        t = threading.Timer(self.delay_s, lambda: self.inbox.offer(
            key, len(cmd), lambda: cmd, None, time.time_ns()))  # fmt: skip
        self.timers.append(t)
        t.start()


def test_a_phased_fleet_waits_for_the_last_robots_answer():
    """Phased, the last robot's state leaves Ts/M before the next tick (7 ms with 50 robots
    at 0.35 s): an answer 20 ms later is late for that tick, not lost — every command of the
    measured period counted, none missed (each measured with its own latency)."""
    fleet = SyntheticFleet(load_scenario("challenging"))
    fleet.restart()
    inbox = netbench._inbox()
    pub = _LateController(inbox, 0.02)
    robots = [f"r{j}" for j in range(50)]
    opt = dataclasses.replace(TINY, fleet_periods=1, fleet_warmup=1)
    point = netbench._fleet_point(None, fleet, dict.fromkeys(robots, pub), inbox, robots, opt,
                                  timing="phased")  # fmt: skip
    for t in pub.timers:
        t.join(1.0)
    assert point["samples"] == 50
    assert point["missed"] == 0
    assert 15.0 <= point["latency_ms"]["max"] < math.inf


_BURN_IN_A_THREAD = """
import sys, threading, time
def burn():
    while time.thread_time() < 0.2:  # 0.2 s of this thread's own CPU, then it ends
        pass
t = threading.Thread(target=burn)
t.start()
t.join()
print("done", flush=True)
sys.stdin.read()
"""


def test_a_process_cpu_counts_its_ended_threads_to_the_ns():
    """The fleet's and the floor's CPU readings: a child whose thread spent 0.2 s of CPU and
    ended still shows it (its threads' schedstat alone would not), with no 10 ms tick's
    rounding; a process that is gone reads as None."""
    child = subprocess.Popen([sys.executable, "-c", _BURN_IN_A_THREAD], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert child.stdout.readline().strip() == "done"
        exact, ticks = netbench._cpu_exact_s(child.pid), netbench._cpu_s(child.pid)
        assert exact >= 0.2
        assert abs(exact - ticks) <= 0.02  # the same account, ticks rounded
        live = sum(int(t.joinpath("schedstat").read_text().split()[0]) for t in
                   Path(f"/proc/{child.pid}/task").iterdir()) * 1e-9  # fmt: skip
        assert live < 0.2 <= exact  # (what the sum over the live threads misses)
    finally:
        child.communicate("", timeout=10)
    assert netbench._cpu_exact_s(child.pid) is None
    snap = netbench._cpu_snapshot({"gone": [child.pid]})
    assert snap["gone"] is None and snap["bench"] > 0


def test_the_capacity_estimate_is_the_cpu_budget_of_the_latency_limit():
    """At the largest point: 35 ms of one core at 0.14 ms per state is 250 robots; 35 ms of
    two cores at 0.14 + 0.2 + 0.36 = 0.7 ms per state (every process) is 100."""
    pts = [
        {"robots": 50, "cpu_ms_per_state": {"controllers": 9.0}, "from_tick_ms": {"max": 1.0},
         "missed": 0},
        {"robots": 400, "cpu_ms_per_state": {"controllers": 0.14, "recorder": 0.2,
                                             "bench": 0.36},
         "from_tick_ms": {"max": 200.0}, "missed": 0},
    ]  # fmt: skip
    te = network.throughput({"1": {"points": pts}}, 0.35, 35.0, cores=2)
    assert te["from_point"] == 400
    assert te["robots_in_limit_one_core"] == 250
    assert te["robots_in_period_one_core"] == 2500
    assert te["machine_cpu_ms_per_state"] == pytest.approx(0.7)
    assert te["robots_in_limit_all_cores"] == 100
    assert te["wall_ms_per_robot"] == pytest.approx(0.5)
    assert network.throughput({}, 0.35, 35.0) == {}


def test_an_unknown_fleet_case_is_refused(tmp_path):
    opt = dataclasses.replace(TINY, fleet_cases=("sometimes",))
    with pytest.raises(ValueError, match="fleet case"):
        netbench.run_network_bench(options=opt)


def test_the_fleet_intake_is_checked_and_a_prefix_shard_subscribes_by_prefix(tmp_path):
    with pytest.raises(ValueError, match="fleet_intake"):
        dataclasses.replace(TINY, fleet_intake="sometimes")

    class Topo:
        def child_args(self):
            return ["--connect", "tcp/127.0.0.1:7447"]

    argv = netbench._controller_argv(Topo(), tmp_path / "s.toml", tmp_path / "a.json", "c1",
                                     ["p1r1", "p1r3"], "p1r")  # fmt: skip
    assert argv[argv.index("--fleet-prefix") + 1] == "p1r"
    assert argv[argv.index("--robots") + 1] == "p1r1,p1r3"
    assert "--fleet-prefix" not in netbench._controller_argv(Topo(), tmp_path, tmp_path, "c",
                                                             ["r0"])  # fmt: skip


def test_an_unknown_timing_is_refused():
    with pytest.raises(ValueError, match="timing"):
        netbench._fleet_point(None, None, {}, None, ["r0"], TINY, timing="sometimes")


@pytest.mark.network
@pytest.mark.slow
def test_the_recorder_is_measured_against_a_bare_subscriber_on_the_same_messages(result):
    fo = result["recorder_floor"]
    n = TINY.floor_robots * TINY.floor_ticks * 3  # a state, a command, diagnostics a robot
    assert fo["messages"] == n and fo["ticks"] == TINY.floor_ticks
    per = fo["per_message_us"]
    assert len(per["recorder"]) == len(per["sink"]) == len(per["put"]) == TINY.floor_rounds
    assert all(math.isfinite(x) and x >= 0 for xs in per.values() for x in xs)
    # both took in every message of the ticks (DROP, but 36 messages fit any queue)
    assert fo["received"] == {"recorder": [n], "sink": [n]}


@pytest.mark.network
@pytest.mark.slow
def test_table(result):
    text = network.format_network_table(result)
    assert "router+recorder" in text and "robots per process" in text
    assert "bare subscriber" in text


@pytest.mark.parametrize(
    "values, q, expected",
    [([1.0, 2.0, 3.0, 4.0], 50, 2.0), ([1.0, 2.0, 3.0, 4.0], 99, 4.0), ([5.0], 99, 5.0)],
)
def test_rank_is_nearest_rank(values, q, expected):
    assert network.rank(values, q) == expected


def test_missing_ranks_last_and_is_reported_as_none():
    s = network.latency_summary([1.0] * 98 + [math.inf, math.inf])
    assert s["p50"] == 1.0 and s["p99"] is None and s["max"] is None and s["n"] == 100
