"""Faults survived: real service processes killed, a router restarted, a network partition
(Linux network namespaces), the design service down, and duplicated / reordered / delayed /
dropped / future messages. The figures each test measures go to its output (``-s``) and are
summarised in ``docs/reliability.md``."""

from __future__ import annotations

import json
import queue
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _netns import namespaces
from _netns import stop as _stop

import tubempc
from services import bus
from services import controller as controller_service
from services import plant as plant_service
from services.design import compute_once
from services.launcher import DemoOptions, Fault, free_port, recording_parts, run_demo, service_argv
from tubempc.analysis.load import load
from tubempc.scenario import load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec

pytestmark = pytest.mark.network

WATCHDOG = 3
V_MAX = 2.0  # the smoke scenario's track limit [m/s]


def scenario_file(tmp_path: Path, steps: int) -> Path:
    """The smoke scenario (same design problem, so the same cached artefact), ``steps`` long."""
    text = (Path(tubempc.__file__).parent / "scenarios" / "smoke.toml").read_text()
    path = tmp_path / f"smoke{steps}.toml"
    path.write_text(text.replace("steps = 20", f"steps = {steps}"))
    return path


def _states(run, robot="r0"):
    return sorted(run.robots[robot].states, key=lambda s: s.k)


def _assert_track_limits(states):
    for s in states:
        assert np.all(np.abs(s.V_applied) <= V_MAX + 1e-9), (s.k, s.V_applied)


def _assert_back_on_path(run, states, steps: int = 59, *, contiguous: bool = True) -> dict:
    """The run ended back on the path after its fault: the last state is "done" at the end of
    the reference (which waited while the robot was stopped: ``tubempc.loop.progress``), the
    states' steps have no hole, no state left the state set E, and the tube MPC was feasible
    again within a few steps (at most 3 fallback steps of the applied commands)."""
    assert states[-1].status == "done" and states[-1].ref_k == steps, states[-1]
    if contiguous:  # (not through a router outage: the states sent meanwhile reach nobody)
        assert [s.k for s in states] == list(range(len(states)))
    met = run.metrics()
    assert met["constraint_violations"]["state"] == 0, met
    assert met["fallback_steps"] <= 3, met
    return met


def _events(run, kind, service=None):
    return [e for e in run.events if e.kind == kind and (service is None or e.service == service)]


def _fault_demo(tmp_path: Path, fault: Fault, *, steps: int = 60, **options) -> dict:
    """A realtime demo of the smoke scenario with one injected fault (restart backoff 0.2 s)."""
    return run_demo(
        DemoOptions(
            scenario=str(scenario_file(tmp_path, steps)),
            out=str(tmp_path / "out"),
            clock="realtime",
            timeout_s=120,
            report=False,
            faults=[fault],
            restart_backoff_s=0.2,
            **options,
        )
    )


# ------------------------------------------------------------------------------------ 1
@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_controller_sigkill_safe_stop_restart_and_completion(tmp_path):
    """SIGKILL the controller mid-run (realtime): V = 0 within the watchdog periods, the
    launcher restarts it (a ``restart`` Event), the new process fetches the artefact, starts
    fresh per-robot controllers, and the run completes."""
    result = _fault_demo(
        tmp_path,
        Fault(3.0, "controller", "SIGKILL"),
        speed=2.0,
        extra_args={"plant": ["--watchdog", str(WATCHDOG)]},
    )
    assert result["ok"], result
    assert result["services"]["controller"]["restarts"] == 1
    (fault,) = result["faults"]
    run = load(result["recording"])
    states = _states(run)
    answered = {c.k for c in run.robots["r0"].commands}
    met = _assert_back_on_path(run, states)  # the run completed, back on the path
    _assert_track_limits(states)
    mx = met["max_abs_error"]
    print(f"\nafter the kill: max |e| {mx['longitudinal_m']:.3f} m {mx['lateral_m']:.3f} m "
          f"{mx['orientation_deg']:.2f} deg, state violations 0, fallback steps "
          f"{met['fallback_steps']}, reference paused {len(states) - 60} steps")
    # The first step the dead controller did not answer, and the first state showing V = 0.
    first_missed = min(s.k for s in states if s.k not in answered and s.status != "done")
    stopped = [s for s in states if s.k > first_missed and s.status == "safe_stop"]
    assert stopped, "no safe stop after the kill"
    first_zero = stopped[0].k
    latency_periods = first_zero - first_missed
    assert latency_periods <= WATCHDOG
    resumed = min(k for k in answered if k > first_missed)
    for s in states:
        if first_zero <= s.k <= resumed:
            assert np.all(s.V_applied == 0.0) and s.status == "safe_stop", s
    # Supervision is on the record; the restarted process is new and fetched the artefact.
    assert _events(run, "restart", "launcher")
    starts = _events(run, "started", "controller")
    assert len(starts) == 2
    info = json.loads(starts[1].text)
    assert info["design_hash"] == json.loads(starts[0].text)["design_hash"] != ""
    serving = [json.loads(e.text) for e in _events(run, "serving", "controller")]
    assert serving == [{"robot": "r0", "k": 0}, {"robot": "r0", "k": resumed}]
    first_cmd_after = min(
        t
        for c, t in zip(run.robots["r0"].commands, run.robots["r0"].command_log_ns)
        if c.k == resumed
    )
    print(
        f"\nsafe stop after {latency_periods} period(s) (watchdog {WATCHDOG}); "
        f"commands again {(first_cmd_after - fault['wall_ns']) * 1e-9:.2f} s after the kill"
    )


# ----------------------------------------------------------------------------------- 1b
@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_a_frozen_controller_is_killed_and_restarted(tmp_path):
    """SIGSTOP the controller (frozen: its process runs, its Zenoh session is silent). The
    router drops its liveliness token after its lease (2 s here, by its own Zenoh config
    file); the launcher confirms the loss, kills it ``hung_after_s`` later (a ``service_hung``
    Event) and restarts it; the plant safe-stops meanwhile, and the run completes."""
    config = tmp_path / "controller.json5"
    config.write_text('{mode: "client", transport: {link: {tx: {lease: 2000}}}}')
    hung_after = 0.5
    result = _fault_demo(
        tmp_path,
        Fault(2.0, "controller", "SIGSTOP"),
        speed=2.0,
        hung_after_s=hung_after,
        extra_args={
            "plant": ["--watchdog", str(WATCHDOG)],
            "controller": ["--config", str(config)],
        },
    )
    assert result["ok"], result
    (hung,) = result["hung"]
    assert hung["service"] == "controller" and hung["pid"] == result["faults"][0]["pid"]
    assert hung["lost_s"] >= hung_after  # never before its time
    assert result["services"]["controller"]["restarts"] == 1
    run = load(result["recording"])
    (ev,) = _events(run, "service_hung", "launcher")
    stop_ns = result["faults"][0]["wall_ns"]
    frozen_s = (ev.stamp_ns - stop_ns) * 1e-9
    assert frozen_s >= 2.0  # not before the lease (2 s) expired: Zenoh, not a guess, decided
    states = _states(run)
    _assert_back_on_path(run, states)
    _assert_track_limits(states)
    assert any(s.status == "safe_stop" for s in states)  # while it was frozen
    assert len(_events(run, "started", "controller")) == 2
    answered = {c.k for c in run.robots["r0"].commands}
    assert max(answered) >= len(states) - 5  # served again after the restart
    print(f"\nfrozen controller killed {frozen_s:.2f} s after SIGSTOP, restarted")


# ----------------------------------------------------------------------------------- 1c
@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_a_stuck_controller_loop_is_seen_by_its_heartbeat_killed_and_restarted(tmp_path):
    """Block the controller's loop for good (SIGUSR1: the fault injection of
    ``services.common.Heartbeat``) while its Zenoh session lives on: its liveliness token
    stays (the liveliness watch cannot see it), but its heartbeat stops; the launcher kills it
    ``stuck_after_s`` after its last beat (a ``service_stuck`` Event) and restarts it; the plant
    safe-stops meanwhile, and the run completes with the new controller."""
    stuck_after = 1.5
    result = _fault_demo(
        tmp_path,
        Fault(2.0, "controller", "SIGUSR1"),
        speed=2.0,
        stuck_after_s=stuck_after,
        extra_args={"plant": ["--watchdog", str(WATCHDOG)]},
    )
    assert result["ok"], result
    (stuck,) = result["stuck"]
    assert stuck["service"] == "controller" and stuck["pid"] == result["faults"][0]["pid"]
    assert stuck["silent_s"] >= stuck_after  # never before its time
    assert "hung" not in result  # its liveliness token never went away: Zenoh saw nothing
    assert result["services"]["controller"]["restarts"] == 1
    run = load(result["recording"])
    (ev,) = _events(run, "service_stuck", "launcher")
    assert len(_events(run, "started", "controller")) == 2
    states = _states(run)
    _assert_back_on_path(run, states)
    _assert_track_limits(states)
    assert any(s.status == "safe_stop" for s in states)  # while it was stuck
    assert max(c.k for c in run.robots["r0"].commands) >= len(states) - 5  # served again
    assert run.report.channels.get("tubempc/beat/controller", 0) > 0  # beats are recorded
    blocked_s = (ev.stamp_ns - result["faults"][0]["wall_ns"]) * 1e-9
    print(f"\nstuck controller killed {blocked_s:.2f} s after its loop was blocked, restarted")


# ------------------------------------------------------------------------------------ 2
@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_recorder_sigkill_bounded_loss_new_part_then_clean_finish(tmp_path):
    """SIGKILL the recorder: its file reads up to the last flushed chunk (loss bounded by the
    flush interval and reported), the restarted recorder writes a new part, and the SIGTERM
    at the end of the run finishes that part cleanly."""
    flush_s = 0.2
    result = _fault_demo(
        tmp_path,
        Fault(1.5, "recorder", "SIGKILL"),
        speed=4.0,
        extra_args={"recorder": ["--flush-interval", str(flush_s)]},
    )
    assert result["ok"], result
    assert result["services"]["recorder"]["restarts"] == 1
    parts = recording_parts(result["recording"])
    assert [p.name for p in parts] == ["run.mcap", "run-0001.mcap"]  # never overwritten
    killed, final = rec.scan(parts[0]), rec.scan(parts[1])
    assert not killed.complete and killed.messages > 0
    assert killed.loss_bound_s == flush_s  # the reader reports the bound
    assert final.complete and result["recorder"]["clean"]
    assert load(parts[1]).described  # the restart's part alone says what ran (it asked)
    # Everything the killed recorder logged more than a flush interval (plus delivery and
    # scheduling slack) before the kill is in its file.
    kill_ns = result["faults"][0]["wall_ns"]
    assert killed.last_log_time_ns >= kill_ns - int((flush_s + 0.4) * 1e9)
    first = load(parts[0])
    seqs = [s.seq for s in first.robots["r0"].states]
    assert seqs == list(range(len(seqs)))  # a prefix of the stream, no hole
    lost_s = (kill_ns - killed.last_log_time_ns) * 1e-9
    print(f"\nkilled part: {killed.summary()}; last record {lost_s:.3f} s before the kill")


# ------------------------------------------------------------------------------------ 3
@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_router_restart_every_service_reconnects(tmp_path):
    """Kill the router (a supervised ``tubempc router`` process): the launcher restarts it on
    the same endpoint, every service reconnects, and the run resumes and completes."""
    result = _fault_demo(
        tmp_path, Fault(2.5, "router", "SIGKILL"), steps=80, speed=2.0, router="process"
    )
    assert result["services"]["plant"]["exit"] == 0, result
    assert result["services"]["router"]["restarts"] == 1
    kill_ns = result["faults"][0]["wall_ns"]
    parts = recording_parts(result["recording"])
    assert len(parts) == 1 and rec.scan(parts[0]).complete  # the recorder survived
    run = load(parts[0])
    r0 = run.robots["r0"]
    states = _states(run)
    _assert_back_on_path(run, states, steps=79, contiguous=False)
    _assert_track_limits(states)
    after = [(t, c) for c, t in zip(r0.commands, r0.command_log_ns) if t > kill_ns]
    assert after, "no command after the router came back"
    recovery_s = (min(t for t, _ in after) - kill_ns) * 1e-9
    # Every service is heard from again after the outage (through the restarted router).
    heard = {e.service for e in run.events if e.stamp_ns > kill_ns}
    if any(d.stamp_ns > kill_ns for d in _design_infos(parts[0])):
        heard.add("designer")
    assert {"plant", "controller", "recorder", "designer", "launcher"} <= heard
    assert any(s.stamp_ns > kill_ns for s in states)  # plant → recorder
    (finished,) = _events(run, "finished", "plant")
    assert json.loads(finished.text)["safe_stops"] > 0  # the outage was a safe stop
    print(f"\nrouter outage: commands applied again {recovery_s:.2f} s after the kill")


def _design_infos(path):
    return [d.message for d in rec.read_decoded(path) if d.topic == keys.DESIGN_INFO]


# ------------------------------------------------------------------------------------ 4
@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        yield endpoint


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_design_down_cached_artefact_starts_missing_one_fails_clearly(router, tmp_path):
    smoke = load_scenario("smoke")
    cache = tmp_path / "design.json"
    compute_once(smoke, cache)
    common = ["--connect", router, "--scenario", "smoke"]
    with bus.open_session(bus.make_config("client", connect=[router])) as session:
        started = []
        sub = session.declare_subscriber(
            keys.events("controller"), lambda s: started.append(m.decode(bytes(s.payload)))
        )
        proc = subprocess.Popen(
            service_argv("controller", *common, "--artefact", str(cache), "--design-timeout", "2"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 30
            while not any(e.kind == "started" for e in started):
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "the controller did not start"
                time.sleep(0.05)
        finally:
            code = _stop(proc)
            sub.undeclare()
    assert code == 0
    kinds = [e.kind for e in started]
    assert "design_cached" in kinds
    info = json.loads(next(e for e in started if e.kind == "started").text)
    assert info["design_source"] == "cache" and info["design_hash"]

    # bounded by subprocess's timeout: a controller that waited forever would fail the test
    out = subprocess.run(
        service_argv("controller", *common, "--design-timeout", "2"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1
    assert "no design artefact" in out.stderr and "--artefact" in out.stderr
    assert "Traceback" not in out.stderr


# ------------------------------------------------------------------------------------ 5
def _sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=20)


def _namespaces():
    """Three namespaces: router ``R``, plant ``P``, controller ``C``; veth P<->R and C<->R
    with addresses in 10.200.0.0/16 that exist only inside them."""
    return namespaces(["R", "P", "C"], [("P", "R", "10.200.1.2/24", "10.200.1.1/24"),
                                        ("C", "R", "10.200.2.2/24", "10.200.2.1/24")])


def _recorded(path: Path, topic: str) -> int:
    return rec.scan(path).channels.get(topic, 0) if path.exists() else 0


@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_network_partition_between_plant_and_controller(tmp_path):
    """Plant and controller in separate namespaces, the router reachable by both; cut the
    controller's link for k periods: hold, then the safe stop, then recovery."""
    speed, k_cut = 2.0, 10
    period = 0.35 / speed
    scen = scenario_file(tmp_path, 70)
    out = tmp_path / "part.mcap"
    procs: list[subprocess.Popen] = []
    with _namespaces() as (ns, ifaces):

        def start(where: str, *argv: str) -> subprocess.Popen:
            p = subprocess.Popen(
                ["ip", "netns", "exec", ns[where], *argv],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            procs.append(p)
            return p

        try:
            start("R", *service_argv("router", "--listen", "tcp/0.0.0.0:7447"))
            local = ["--connect", "tcp/127.0.0.1:7447", "--scenario", str(scen)]
            start("R", *service_argv("recorder", "--connect", "tcp/127.0.0.1:7447",
                                     "--out", str(out), "--flush-interval", "0.2"))  # fmt: skip
            start("R", *service_argv("design", *local))
            start("C", *service_argv("controller", "--connect", "tcp/10.200.2.1:7447",
                                     "--scenario", str(scen)))  # fmt: skip
            plant = start(
                "P",
                *service_argv(
                    "plant", "--connect", "tcp/10.200.1.1:7447", "--scenario", str(scen),
                    "--clock", "realtime", "--speed", str(speed), "--watchdog", str(WATCHDOG),
                    "--require", "controller,recorder,designer", "--wait-peers", "60",
                ),
            )  # fmt: skip
            deadline = time.monotonic() + 60
            while _recorded(out, keys.cmd("r0")) < 8:  # the loop runs across namespaces
                assert plant.poll() is None, plant.communicate()
                assert time.monotonic() < deadline, "the run did not start"
                time.sleep(0.1)
            cut_ns = time.time_ns()
            _sh("ip", "-n", ns["C"], "link", "set", ifaces["C", "R"], "down")
            time.sleep(k_cut * period)
            _sh("ip", "-n", ns["C"], "link", "set", ifaces["C", "R"], "up")
            restore_ns = time.time_ns()
            assert plant.wait(timeout=60) == 0
            plant_stats = json.loads(plant.stdout.read().strip().splitlines()[-1])
        finally:
            for p in reversed(procs):
                _stop(p)
    run = load(out)
    assert run.report.complete
    states = _states(run)
    _assert_track_limits(states)
    assert states[-1].status == "done" and plant_stats["safe_stops"] > 0
    r0 = run.robots["r0"]
    cut_states = [s for s in states if cut_ns < s.stamp_ns < restore_ns]
    stopped = [s for s in cut_states if s.status == "safe_stop"]
    assert stopped and all(np.all(s.V_applied == 0) for s in stopped)
    # the safe stop began within the watchdog (+1 for the step in flight at the cut)
    first_stop_k = stopped[0].k
    assert first_stop_k - cut_states[0].k <= WATCHDOG + 1
    back = [t for c, t in zip(r0.commands, r0.command_log_ns) if t > restore_ns]
    assert back, "no command after the link came back"
    recovery_s = (min(back) - restore_ns) * 1e-9
    later = [s for s in states if s.stamp_ns > min(back)]
    assert any(s.status == "ok" and np.any(s.V_applied != 0) for s in later)
    print(
        f"\npartition of {k_cut} periods: safe stop {first_stop_k - cut_states[0].k} "
        f"period(s) after the cut, commands back {recovery_s:.2f} s after the restore; "
        f"plant: {plant_stats['safe_stops']} safe-stop steps, "
        f"{plant_stats['stale_commands']} stale commands refused"
    )


# ------------------------------------------------------------------------------------ 6
LEGIT = np.array([0.5, 0.4])
MARK = np.array([-1.25, 1.25])  # the set-points of every command that must NOT be applied


def _command(robot: str, seq: int, k: int, V, run: str = "") -> m.Command:
    return m.Command(
        run=run,
        robot=robot,
        seq=seq,
        stamp_ns=time.time_ns(),
        k=k,
        V=np.asarray(V, float),
        u=[0.0, 0.0],
        e=[0.0, 0.0, 0.0],
        status="ok",
        step_time_ms=0.1,
        design_hash="test",
    )


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_command_faults_never_apply_a_stale_command(router, tmp_path):
    """A scripted controller answers the plant's states (lockstep) with faults by step:
    normal, duplicated, reordered (an old command re-sent), delayed past the step timeout,
    dropped, one for a future step, and one of another run (a command recorded in an earlier
    run, replayed: its run nonce is not this run's). Only each step's own timely command of
    this run is applied; a second, different command for a step is a ``conflict`` Event."""
    steps, timeout_s = 42, 0.3
    faults = ["ok", "duplicate", "reorder", "delay", "drop", "future", "foreign"]
    events: list[m.Event] = []
    states: list[m.State] = []
    got: queue.Queue = queue.Queue()
    conf = bus.make_config("client", connect=[router])
    with bus.open_session(conf) as session:
        sub = session.declare_subscriber(keys.state("r0"), got.put)
        ev_sub = session.declare_subscriber(
            keys.events("plant"), lambda s: events.append(m.decode(bytes(s.payload), m.Event))
        )
        pub = bus.command_publisher(session, "r0")
        stop, result = threading.Event(), {}

        def run_plant():
            result["stats"] = plant_service.main(
                bus.make_config("client", connect=[router]),
                load_scenario(str(scenario_file(tmp_path, steps + 1))),
                clock="lockstep",
                step_timeout_s=timeout_s,
                require=(),
                stop_event=stop,
            )

        thread = threading.Thread(target=run_plant, daemon=True)
        thread.start()
        seq, expect = 0, {"stale": 0, "future": 0, "applied": 0, "foreign": 0, "conflict": 0}
        deadline = time.monotonic() + 60
        try:
            while time.monotonic() < deadline:
                sample = got.get(timeout=10)  # raises queue.Empty if the plant stalls
                st = m.decode(bytes(sample.payload), m.State)
                states.append(st)
                if st.status == "done":
                    break
                k, fault = st.k, faults[st.k % len(faults)]

                def send(kk, V, run=st.run):
                    nonlocal seq
                    bus.put_message(pub, _command("r0", seq, kk, V, run))
                    seq += 1

                if fault == "ok":
                    send(k, LEGIT)
                    expect["applied"] += 1
                elif fault == "duplicate":
                    send(k, LEGIT)
                    send(k, MARK)  # the same step again: the first one wins
                    expect["applied"] += 1
                    expect["stale"] += 1
                    expect["conflict"] += 1  # and it differs: a conflict
                elif fault == "reorder":
                    send(k - 1, MARK)  # step k-1 arrives again, late and out of order
                    send(k, LEGIT)
                    expect["applied"] += 1
                    expect["stale"] += 1
                    expect["conflict"] += 1  # not what was applied at k-1
                elif fault == "delay":
                    time.sleep(timeout_s + 0.2)  # the plant stopped the robot meanwhile
                    send(k, MARK)
                    expect["stale"] += 1
                elif fault == "future":
                    send(k + 1, MARK)  # a step the plant has not published
                    send(k, LEGIT)
                    expect["applied"] += 1
                    expect["future"] += 1
                elif fault == "foreign":
                    send(k, MARK, run="0123456789abcdef")  # replayed from another run
                    send(k, LEGIT)
                    expect["applied"] += 1
                    expect["foreign"] += 1
                # "drop": no answer at all
        finally:
            stop.set()
            thread.join(timeout=30)
            sub.undeclare()
            time.sleep(0.2)
            ev_sub.undeclare()
    stats = result["stats"]
    # a stopped robot's reference waits (tubempc.loop.progress): one more step per safe stop
    stops = sum(1 for s in states[1:] if s.status == "safe_stop")
    assert [s.k for s in states] == list(range(steps + 1 + stops))
    assert [s.seq for s in states] == list(range(len(states)))  # the plant's sequence holds
    assert states[-1].ref_k == steps and stats.paused_steps == {"r0": stops} and stops > 0
    for prev, s in zip(states, states[1:]):
        applied = s.V_applied
        assert not np.allclose(applied, MARK), f"a stale command was applied at {prev.k}"
        if faults[prev.k % len(faults)] in ("delay", "drop"):
            assert np.all(applied == 0) and s.status == "safe_stop"
        else:
            assert np.allclose(applied, LEGIT), (prev.k, applied)
    assert stats.commands_applied == expect["applied"]
    assert stats.stale_commands == expect["stale"]
    assert stats.future_commands == expect["future"]
    assert stats.foreign_commands == expect["foreign"] > 0
    assert stats.conflicting_commands == expect["conflict"] > 0
    assert sum(1 for e in events if e.kind == "conflict") == expect["conflict"]
    assert stats.invalid_commands == 0


def _state(robot: str, seq: int, k: int) -> m.State:
    return m.State(
        robot=robot,
        seq=seq,
        stamp_ns=time.time_ns(),
        k=k,
        t=0.35 * k,
        pose=[0.0, 0.0, 0.0],
        slip_measured=[0.1, 0.1],
        V_applied=[0.0, 0.0],
        status="ok",
    )


def test_state_faults_answered_once_in_order(router, tmp_path):
    """States duplicated, reordered, delayed (arriving after newer ones) and dropped reach a
    live controller: it answers each new step once, in order, skips the rest (counted),
    re-initialises its nominal state after a gap, and its command sequence has no hole."""
    smoke = load_scenario("smoke")
    cache = tmp_path / "design.json"
    compute_once(smoke, cache)
    stop, ready, result = threading.Event(), threading.Event(), {}

    def run_controller():
        result["stats"] = controller_service.main(
            bus.make_config("client", connect=[router]),
            smoke,
            robots=["r7"],
            artefact_cache=cache,
            design_timeout_s=0.5,
            stop_event=stop,
            ready_event=ready,
        )

    thread = threading.Thread(target=run_controller, daemon=True)
    thread.start()
    cmds: list[m.Command] = []
    with bus.open_session(bus.make_config("client", connect=[router])) as session:
        sub = session.declare_subscriber(
            keys.cmd("r7"), lambda s: cmds.append(m.decode(bytes(s.payload), m.Command))
        )
        pub = bus.state_publisher(session, "r7")
        try:
            assert ready.wait(30), "the controller did not start"
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            # 3 duplicated, 2 re-sent after 3 (reordered), 5 and 6 dropped, 4 delayed until
            # after 7 (a gap: 4 → 7), then 8 twice. Steps marked True must be answered.
            script = [(0, 1), (1, 1), (2, 1), (3, 1), (3, 0), (2, 0), (4, 1), (7, 1), (4, 0),
                      (8, 1), (8, 0), (9, 1)]  # fmt: skip
            for seq, (k, answer) in enumerate(script):
                bus.put_message(pub, _state("r7", seq, k))
                t_end = time.monotonic() + (10 if answer else 0.15)
                while time.monotonic() < t_end and not (answer and cmds and cmds[-1].k == k):
                    time.sleep(0.005)
            time.sleep(0.3)
        finally:
            stop.set()
            thread.join(timeout=30)
            sub.undeclare()
    stats = result["stats"]
    answered = [c.k for c in cmds]
    assert answered == [0, 1, 2, 3, 4, 7, 8, 9]
    assert [c.seq for c in cmds] == list(range(len(cmds)))
    assert stats.skipped_states == 4  # 3 again, 2 again, 4 late, 8 again
    assert stats.resets == 1  # 4 → 7: the nominal state is re-initialised
    assert stats.invalid_states == 0 and stats.errors == 0
