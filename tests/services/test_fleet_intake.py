"""A fleet controller that serves every robot's states (``tubempc/*/state``, no ``--robots``:
the compose default) answers every state of every tick: 100 lockstep runs of 6 robots, one
after the other, through a router process, against one controller process (each run a new
announcement; the controller starts each run's robots afresh). And a fleet named by shard
(``plant --shards``) split exactly by ``--fleet-prefix``."""

from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest

from services import bus
from services import controller as controller_service
from services import plant as plant_service
from services.design import compute_once
from services.launcher import free_port, service_argv
from services.plant import robot_names
from tubempc import kinds
from tubempc.errors import ScenarioError
from tubempc.scenario import build_reference, load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m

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


def test_a_restarted_plant_whose_announcement_was_lost_is_asked_for_it(tmp_path):
    """The announcement of a restarted plant's run lost on the way (it is published once,
    DROP): its states wait held, the controller asks the plant's queryable for the run, and
    the new run is served — not refused, nor held, for ever."""
    sc = load_scenario("smoke")
    artefact = tmp_path / "design.json"
    compute_once(sc, artefact)
    ref = build_reference(sc)
    port = free_port()
    stop, ready, result = threading.Event(), threading.Event(), {}
    thread = threading.Thread(target=lambda: result.setdefault("stats", controller_service.main(
        bus.make_config("peer", listen=[f"tcp/127.0.0.1:{port}"]), sc, artefact_cache=artefact,
        design_timeout_s=0.5, stop_event=stop, ready_event=ready)), daemon=True)  # fmt: skip
    thread.start()
    assert ready.wait(60)
    cmds: list = []
    run_now = {"run": "a" * 16}

    def announcement() -> bytes:
        return m.encode(m.RunInfo(seq=0, stamp_ns=time.time_ns(),
                                  scenario=kinds.as_spec(sc).describe(), robots=("r0",),
                                  clock="lockstep", run=run_now["run"]))  # fmt: skip

    def state(k: int, seq: int) -> m.State:
        return m.State(robot="r0", seq=seq, stamp_ns=time.time_ns(), k=k, t=0.35 * k,
                       pose=ref.pose[k], slip_measured=[0.1, 0.1], V_applied=[0.0, 0.0],
                       status="ok", run=run_now["run"])  # fmt: skip

    try:
        with bus.open_session(bus.make_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as s:
            sub = bus.subscribe(s, keys.cmd("r0"),
                                lambda r: cmds.append(m.decode(r.payload, m.Command)))
            served = bus.serve(s, keys.RUN_INFO, announcement)  # never published, only served
            pub = bus.state_publisher(s, "r0")
            for run, ks in (("a" * 16, (0, 1, 2)), ("b" * 16, (0, 1))):  # b: the restart
                run_now["run"] = run
                for seq, k in enumerate(ks):
                    deadline = time.monotonic() + 10
                    while not [c for c in cmds if c.run == run and c.k == k]:
                        bus.put_message(pub, state(k, seq))
                        assert time.monotonic() < deadline, (run, k, cmds[-3:], result)
                        time.sleep(0.3)
            bus.close(sub, served)
    finally:
        stop.set()
        thread.join(20)
    st = result["stats"]
    assert st.released_states >= 1 and st.run_announcements >= 1 and st.resets >= 1, st
    assert {c.run for c in cmds} == {"a" * 16, "b" * 16}
    assert np.all(np.isfinite([c.V for c in cmds]))
