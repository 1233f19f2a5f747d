"""A fleet controller that serves every robot's states (``tubempc/*/state``, no ``--robots``:
the compose default) answers every state of every tick: 100 lockstep runs of 6 robots, one
after the other, through a router process, against one controller process (each run a new
announcement; the controller starts each run's robots afresh). And a fleet named by shard
(``plant --shards``) split exactly by ``--fleet-prefix``."""

from __future__ import annotations

import subprocess
import threading

import pytest

from services import bus
from services import controller as controller_service
from services import plant as plant_service
from services.design import compute_once
from services.launcher import free_port, service_argv
from services.plant import robot_names
from tubempc.errors import ScenarioError
from tubempc.scenario import load_scenario

pytestmark = pytest.mark.network

RUNS, ROBOTS, STEPS = 100, 6, 12


@pytest.mark.slow
def test_every_state_of_every_tick_is_answered(tmp_path):
    sc = load_scenario("smoke")
    artefact = tmp_path / "design.json"
    compute_once(sc, artefact)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = tmp_path / "logs"
    logs.mkdir()
    router = subprocess.Popen(
        service_argv("router", "--listen", endpoint, "--log-level", "warn"),
        stdout=subprocess.DEVNULL, stderr=open(logs / "router.log", "w"),
    )  # fmt: skip
    controller = subprocess.Popen(
        service_argv("controller", "--connect", endpoint, "--mode", "client", "--scenario",
                     "smoke", "--artefact", str(artefact)),
        stdout=open(logs / "controller.log", "w"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    missed = []
    try:
        for run in range(RUNS):
            stats = plant_service.main(
                bus.make_config("client", connect=[endpoint]),
                sc,
                robots=ROBOTS,
                clock="lockstep",
                # a state left unanswered waits out this timeout (then a safe stop): short, so
                # that a miss costs 2 s, not the test's time
                step_timeout_s=2.0,
                max_steps=STEPS,
                wait_peers_s=60.0,
                stop_event=threading.Event(),
            )
            if stats.safe_stops or stats.commands_applied != ROBOTS * STEPS:
                missed.append((run, stats.safe_stops, stats.per_robot_safe_stops))
            assert controller.poll() is None, (logs / "controller.log").read_text()[-2000:]
    finally:
        for proc in (controller, router):
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
    print(f"{RUNS} runs of {ROBOTS} robots x {STEPS} steps: {len(missed)} with a miss", missed)
    assert missed == [], missed
    log = (logs / "controller.log").read_text()
    stopped = [line for line in log.splitlines() if '"skipped_states"' in line]
    assert stopped, log[-2000:]
    assert '"skipped_states": 0' in stopped[-1], stopped[-1]



def test_a_fleet_named_by_shard_is_split_exactly_by_prefix(tmp_path):
    """Issue 24: ``--fleet-prefix r1`` also takes r10..r19. Named by shard (robot j
    ``p<j mod P>r<j>``), controller i serves exactly ``--fleet-prefix p<i>r``: 12 robots, 2
    controllers, every robot answered every step by its shard's controller only."""
    assert robot_names(12, "r", 2)[:4] == ["p0r0", "p1r1", "p0r2", "p1r3"]
    assert robot_names(3) == ["r0", "r1", "r2"]
    with pytest.raises(ScenarioError, match="shards"):
        robot_names(2, "r", 3)
    sc = load_scenario("smoke")
    artefact = tmp_path / "design.json"
    compute_once(sc, artefact)
    port = free_port()
    stops, results, threads = [], {}, []
    for i in range(2):
        stop, ready = threading.Event(), threading.Event()

        def serve(i=i, stop=stop, ready=ready):
            results[i] = controller_service.main(
                bus.make_config("peer", connect=[f"tcp/127.0.0.1:{port}"]) if i else
                bus.make_config("peer", listen=[f"tcp/127.0.0.1:{port}"]),
                sc, fleet_prefix=f"p{i}r", artefact_cache=artefact, design_timeout_s=0.5,
                name=f"controller{i}", stop_event=stop, ready_event=ready,
            )  # fmt: skip

        threads.append(threading.Thread(target=serve, daemon=True))
        threads[-1].start()
        assert ready.wait(60)
        stops.append(stop)
    try:
        stats = plant_service.main(
            bus.make_config("peer", connect=[f"tcp/127.0.0.1:{port}"]), sc, robots=12,
            shards=2, clock="lockstep", max_steps=8, require=("controller0", "controller1"),
            stop_event=threading.Event(),
        )  # fmt: skip
    finally:
        for stop in stops:
            stop.set()
        for t in threads:
            t.join(20)
    assert stats.safe_stops == 0 and stats.commands_applied == 12 * 8, stats
    assert [results[i].robots_started for i in range(2)] == [6, 6]
    assert [results[i].commands for i in range(2)] == [6 * 8, 6 * 8]
