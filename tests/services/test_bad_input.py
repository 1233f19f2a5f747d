"""Bad input refused: bytes fuzzed onto every key live services use, bad scenario and Zenoh
configuration files on the command line, and situations beyond the design (a start outside
the feasible set, a disturbance far outside ``W``)."""

from __future__ import annotations

import dataclasses
import logging
import math
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import tubempc
from services import bus
from services import controller as controller_service
from services import plant as plant_service
from services import recorder as recorder_service
from services.common import EXIT_NO_RESTART
from services.design import compute_once
from services.launcher import free_port, service_argv
from tubempc.analysis.load import load
from tubempc.controllers import make_controller
from tubempc.feasibility import StartOutsideWarning
from tubempc.robot.design import design_for
from tubempc.scenario import load_scenario
from tubempc.sim import Plant, run_loop, simulate
from tubempc.wire import keys
from tubempc.wire import messages as m

FUZZ_EXAMPLES = 150
BLOCK = zenoh.CongestionControl.BLOCK  # the fuzzer's own puts: delivered, not dropped


# ----------------------------------------------------------------------------- payloads
def _valid(cls: type[m.Message]) -> dict:
    """The msgpack map of one valid message of ``cls`` (for robot r0 / service fuzz)."""
    now = time.time_ns()
    msgs = {
        m.State: m.State(robot="r0", seq=0, stamp_ns=now, k=0, t=0.0, pose=[0, 0, 0],
                         slip_measured=[0.1, 0.1], V_applied=[0, 0], status="ok"),
        m.Command: m.Command(robot="r0", seq=0, stamp_ns=now, k=0, V=[0.1, 0.1], u=[0, 0],
                             e=[0, 0, 0], status="ok", step_time_ms=0.1, design_hash="h"),
        m.Diagnostics: m.Diagnostics(robot="r0", seq=0, stamp_ns=now, k=0, qp_status="solved",
                                     qp_iterations=1, qp_time_ms=0.1, tube_time_ms=0.1,
                                     fallback="none", tube_support=[0.1], tightened_x_b=[0.1],
                                     tightened_u_b=[0.1], nominal_state=[0, 0, 0]),
        m.DesignInfo: m.DesignInfo(seq=0, stamp_ns=now, design_hash="h", problem_hash="p",
                                   schema_version=1, path="", n_facets=3),
        m.Event: m.Event(seq=0, stamp_ns=now, service="fuzz", kind="started", text=""),
        m.RunInfo: m.RunInfo(seq=0, stamp_ns=now, scenario={}, robots=("r0",), clock="lockstep"),
    }  # fmt: skip
    return msgpack.unpackb(m.encode(msgs[cls]))


_INT = st.integers(-(2**63), 2**64 - 1)  # what msgpack can carry
_NOT_A_NUMBER = st.one_of(st.none(), st.booleans(), st.text(max_size=8), st.binary(max_size=8))
_NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


@st.composite
def bad_payload(draw, cls: type[m.Message]) -> bytes:
    """Bytes that are NOT a valid ``cls``, by one of several mutations of a valid one."""
    obj = _valid(cls)
    fields = [f for f in obj if not f.startswith("_")]
    how = draw(
        st.sampled_from(
            ["bytes", "version", "tag", "missing", "extra", "nan", "type", "huge", "robot"]
        )
    )
    if how == "bytes":
        return draw(st.binary(min_size=0, max_size=512))
    if how == "version":
        unreadable = _INT.filter(lambda v: v not in m.READABLE_VERSIONS)  # (1 and 2 decode)
        obj["_v"] = draw(st.one_of(unreadable, _NOT_A_NUMBER))
    elif how == "tag":
        obj["_t"] = draw(st.sampled_from([c.SCHEMA for c in m.MESSAGE_TYPES.values()
                                          if c is not cls] + ["tubempc.Nope", ""]))  # fmt: skip
    elif how == "missing":
        del obj[draw(st.sampled_from(fields))]
    elif how == "extra":
        obj[draw(st.text(min_size=1, max_size=12).filter(lambda s: s not in obj))] = 1
    elif how in ("nan", "type", "huge"):
        name = draw(st.sampled_from(fields))
        value = obj[name]
        if how == "nan" and isinstance(value, list) and value:
            value = list(value)
            value[draw(st.integers(0, len(value) - 1))] = draw(_NON_FINITE)
        elif how == "nan" and isinstance(value, float):
            value = draw(_NON_FINITE)
        elif how == "huge":
            value = [0.0] * draw(st.sampled_from([m.MAX_ARRAY_LEN + 1, 70_000, 140_000]))
        elif isinstance(value, str):
            value = draw(st.one_of(st.none(), _INT, st.lists(_INT, max_size=3)))
        elif isinstance(value, list):
            value = draw(st.one_of(_NOT_A_NUMBER, st.lists(_NON_FINITE, min_size=1, max_size=4)))
        else:
            value = draw(_NOT_A_NUMBER)
        if how == "huge" and not isinstance(obj[name], list):
            name = "_extra_array"  # an extra (huge) field is refused too
        obj[name] = value
    elif how == "robot":
        if "robot" in obj:
            obj["robot"] = "r9"  # a valid message for another robot, on r0's key
        elif "service" in obj:
            obj["service"] = "impostor"
        else:
            obj["seq"] = -1
    return msgpack.packb(obj, use_bin_type=True)


# A key of every kind the services read, with the message its readers expect.
TARGETS = {
    keys.cmd("r0"): m.Command,  # plant (+ recorder)
    keys.state("r5"): m.State,  # controller (+ recorder)
    keys.DESIGN_INFO: m.DesignInfo,  # controller (+ recorder)
    keys.diag("r0"): m.Diagnostics,  # recorder
    keys.events("fuzz"): m.Event,  # recorder (and the launcher for the plant's events)
    keys.RUN_INFO: m.RunInfo,  # recorder
}


def test_payload_strategy_never_makes_a_valid_message():
    """The oracle of the fuzz test: every generated payload fails ``decode`` (offline)."""

    @settings(max_examples=300, deadline=None, database=None)
    @given(st.data())
    def check(data):
        key = data.draw(st.sampled_from(sorted(TARGETS)))
        payload = data.draw(bad_payload(TARGETS[key]))
        with pytest.raises(m.MessageError):
            msg = m.decode(payload, TARGETS[key])
            if getattr(msg, "robot", "r0") != "r0" or getattr(msg, "service", "fuzz") != "fuzz":
                raise m.MessageError("wrong id for the key", "robot")

    check()


# ----------------------------------------------------------------------------- live fuzz
def _scenario_file(tmp_path: Path, steps: int) -> Path:
    text = (Path(tubempc.__file__).parent / "scenarios" / "smoke.toml").read_text()
    path = tmp_path / f"smoke{steps}.toml"
    path.write_text(text.replace("steps = 20", f"steps = {steps}"))
    return path


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_fuzz_live_services_count_refuse_and_keep_running(tmp_path, caplog):
    """Live plant (realtime, r0, no controller of its own), controller (serving r5) and
    recorder; fuzzed payloads on every key they read. Each is refused and counted, refusals
    are logged and reported as ``rejected`` Events, nothing reaches the plant, and every
    service still works afterwards."""
    caplog.set_level(logging.WARNING)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scenario = load_scenario(str(_scenario_file(tmp_path, 280)))
    cache = tmp_path / "design.json"
    compute_once(scenario, cache)
    out = tmp_path / "fuzz.mcap"
    stop = threading.Event()
    ready = {n: threading.Event() for n in ("controller", "recorder")}
    results: dict = {}

    def conf():
        return bus.make_config("client", connect=[endpoint])

    def run(name, fn, **kw):
        def target():
            results[name] = fn(conf(), **kw)

        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        return t

    sent = {key: 0 for key in TARGETS}
    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        with bus.open_session(conf()) as session:
            events: list[m.Event] = []

            def on_event(sample) -> None:  # the fuzzed events arrive here too
                try:
                    events.append(m.decode(bytes(sample.payload), m.Event))
                except m.MessageError:
                    pass

            ev_sub = session.declare_subscriber(keys.all_events(), on_event)
            cmds: list[bytes] = []
            cmd_sub = session.declare_subscriber(
                keys.cmd("r5"), lambda s: cmds.append(bytes(s.payload))
            )
            threads = [
                run("recorder", recorder_service.main, out_path=out, stop_event=stop,
                    ready_event=ready["recorder"]),
                run("controller", controller_service.main, spec=scenario, robots=["r5"],
                    artefact_cache=cache, design_timeout_s=0.5, stop_event=stop,
                    ready_event=ready["controller"]),
            ]  # fmt: skip
            for ev in ready.values():
                assert ev.wait(30)
            threads.append(
                run(
                    "plant",
                    plant_service.main,
                    spec=scenario,
                    clock="realtime",
                    speed=10.0,
                    require=(),
                    stop_event=stop,
                )  # fmt: skip
            )
            deadline = time.monotonic() + 10
            while not any(e.service == "plant" and e.kind == "started" for e in events):
                assert time.monotonic() < deadline, "the plant did not start"
                time.sleep(0.02)

            @settings(
                max_examples=FUZZ_EXAMPLES,
                deadline=None,
                database=None,
                suppress_health_check=list(HealthCheck),
            )
            @given(st.data())
            def publish(data):
                key = data.draw(st.sampled_from(sorted(TARGETS)))
                payload = data.draw(bad_payload(TARGETS[key]))
                session.put(key, payload, congestion_control=BLOCK)  # the fuzzer must not lose any
                sent[key] += 1
                time.sleep(0.003 if len(payload) < 100_000 else 0.05)

            publish()
            # Beyond the fuzzer: oversized payloads (> 1 MiB, refused unread) on each key.
            for key in TARGETS:
                session.put(key, b"\x00" * (m.MAX_PAYLOAD_BYTES + 1), congestion_control=BLOCK)
                sent[key] += 1
                time.sleep(0.05)
            time.sleep(1.0)
            # Still running: the controller answers a valid state; the plant keeps stepping.
            pub = bus.state_publisher(session, "r5")
            st5 = m.State(robot="r5", seq=0, stamp_ns=time.time_ns(), k=0, t=0.0,
                          pose=[0, 0, 0], slip_measured=[0.1, 0.1], V_applied=[0, 0],
                          status="ok")  # fmt: skip
            deadline = time.monotonic() + 10
            while not cmds and time.monotonic() < deadline:
                bus.put_message(pub, st5)
                time.sleep(0.1)
            assert cmds, "the controller stopped answering"
            assert all(t.is_alive() for t in threads)
            stop.set()
            for t in threads:
                t.join(timeout=30)
            ev_sub.undeclare()
            cmd_sub.undeclare()
    plant, ctrl, recorder = results["plant"], results["controller"], results["recorder"]
    n_cmd = sent[keys.cmd("r0")]
    n_ctrl = sent[keys.state("r5")], sent[keys.DESIGN_INFO]
    assert n_cmd > 5 and min(n_ctrl) > 5, sent
    # Plant: each refused and counted; none applied.
    assert plant.invalid_commands == n_cmd, (plant, sent)
    assert plant.commands_applied == 0 and plant.steps > 20
    assert plant.rejected_events >= 1 and plant.last_rejection
    # Controller: each refused and counted; it answered only the valid state.
    assert (ctrl.invalid_states, ctrl.invalid_design_info) == n_ctrl, (ctrl, sent)
    assert ctrl.commands >= 1 and ctrl.errors == 0
    # Recorder: every fuzzed payload kept on /_invalid and counted.
    assert recorder.invalid == sum(sent.values()) and recorder.clean and recorder.dropped == 0
    # Reported: Events and log lines.
    rejected = {e.service for e in events if e.kind == "rejected"}
    assert {"plant", "controller"} <= rejected
    assert any("refused" in r.getMessage() for r in caplog.records if "plant" in r.name)
    assert any("refused" in r.getMessage() for r in caplog.records if "controller" in r.name)
    # Nothing reached the robot: every recorded state of r0 has V_applied = 0.
    run_log = load(out)
    assert run_log.robots["r0"].states
    assert all(np.all(s.V_applied == 0) for s in run_log.robots["r0"].states)
    print(f"\nfuzz: {sum(sent.values())} payloads refused; per key {sent}")


@pytest.mark.network
def test_schema_valid_but_absurd_steps_neither_stop_nor_stall_the_controller(tmp_path):
    """A State with k = 2**63 - 1 ended the controller (IndexError in the reference lookup);
    one with k = 10**9 made it skip every real state for the rest of the run. Now each is
    refused as invalid (the schema's bound on k, then the run's own bounds,
    :class:`tubempc.loop.admission.StepFilter`), counted, and the real states are answered."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scenario = load_scenario(str(_scenario_file(tmp_path, 280)))
    cache = tmp_path / "design.json"
    compute_once(scenario, cache)
    stop, ready, result = threading.Event(), threading.Event(), {}

    def state(seq: int, k: int) -> bytes:
        obj = _valid(m.State)
        obj.update(robot="r5", seq=seq, k=k, t=0.35 * min(k, 100))
        return msgpack.packb(obj, use_bin_type=True)

    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        conf = bus.make_config("client", connect=[endpoint])
        thread = threading.Thread(
            target=lambda: result.setdefault(
                "stats",
                controller_service.main(
                    conf, scenario, robots=["r5"], artefact_cache=cache, design_timeout_s=0.5,
                    stop_event=stop, ready_event=ready,
                ),
            ),
            daemon=True,
        )  # fmt: skip
        thread.start()
        cmds: list[m.Command] = []
        with bus.open_session(bus.make_config("client", connect=[endpoint])) as session:
            sub = session.declare_subscriber(
                keys.cmd("r5"), lambda s: cmds.append(m.decode(bytes(s.payload), m.Command))
            )
            try:
                assert ready.wait(30), "the controller did not start"
                time.sleep(0.3)
                script = [(0, True), (1, True), (2, True), (2**63 - 1, False), (10**9, False),
                          (2 + 50 + 10, False), (3, True), (4, True)]  # fmt: skip
                for seq, (k, answer) in enumerate(script):
                    session.put(keys.state("r5"), state(seq, k), congestion_control=BLOCK)
                    t_end = time.monotonic() + (10 if answer else 0.3)
                    while time.monotonic() < t_end and not (answer and cmds and cmds[-1].k == k):
                        time.sleep(0.005)
                alive = thread.is_alive()
            finally:
                stop.set()
                thread.join(timeout=30)
                sub.undeclare()
    assert alive, "the controller's loop ended"
    assert [c.k for c in cmds] == [0, 1, 2, 3, 4]
    stats = result["stats"]
    assert stats.invalid_states == 3 and stats.errors == 0, stats


# ----------------------------------------------------------------------------- CLI files
BAD_SCENARIOS = [
    ("[scenario]\nname = 'x'\n[robot]\nTs = -1\n", "robot.Ts"),
    ("[scenario]\nname = 'x'\n[controller]\nN = 'three'\n", "controller.N"),
    ("[scenario]\nname = 'x'\n[slip]\nbogus = 1\n", "slip.bogus"),
    ("[scenario]\nname = 'x'\n[sets]\nW = [1.0, 1.0, 1.0]\n", "sets.W"),
    ("[scenario]\nname = 'x'\n[initial]\npose = [0, 0]\n", "initial.pose"),
    ("[scenario\nname = ", "invalid TOML"),
]


CLI_CASES = [("plant", text, field) for text, field in BAD_SCENARIOS] + [
    (service, text, field)
    for service in ("controller", "design")
    for text, field in BAD_SCENARIOS
    if field in ("robot.Ts", "invalid TOML")
]


@pytest.mark.parametrize("service, text, field", CLI_CASES)
def test_bad_scenario_file_names_the_field(tmp_path, service, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = subprocess.run(
        service_argv(service, "--scenario", str(path)), capture_output=True, text=True, timeout=60
    )
    assert out.returncode == EXIT_NO_RESTART  # a restart would fail alike
    assert field in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().count("\n") == 0  # one line


@pytest.mark.parametrize(
    "args, field",
    [
        (["--config", "{config}"], "--config"),
        (["--config", "{missing}"], "--config"),
        (["--connect", "not-an-endpoint"], "--connect"),
        (["--scenario", "{missing}"], "not found"),
    ],
)
def test_bad_config_names_the_option(tmp_path, args, field):
    config = tmp_path / "zenoh.json5"
    config.write_text('{ mode: "client", connect: { endpoints: 5 } }')
    args = [a.format(config=config, missing=tmp_path / "nope") for a in args]
    out = subprocess.run(
        service_argv("controller", *args), capture_output=True, text=True, timeout=60
    )
    assert out.returncode == EXIT_NO_RESTART
    assert field in out.stderr and "Traceback" not in out.stderr, out.stderr


# ----------------------------------------------------------------------------- beyond design
def test_start_outside_the_feasible_set_uses_the_fallback_within_track_limits():
    smoke = load_scenario("smoke")
    far = dataclasses.replace(smoke, initial_pose=(0.3, -0.6, 0.5))  # |e_y| > E_y = 0.5 m
    with pytest.warns(StartOutsideWarning, match="outside the feasible set"):
        result = simulate(far, "online")
    met = result.metrics(far)
    assert result.status[0] == "local_gain"  # the documented fallback (tubempc.tube_mpc)
    assert met["fallback_steps"] >= 1 and met["infeasible_steps"] >= 1  # counted
    assert met["constraint_violations"]["track_velocity"] == 0
    assert np.all(np.abs(result.V_applied) <= smoke.robot.v_track_max + 1e-12)
    assert np.all(result.status[-5:] == "ok")  # back inside: the tube MPC again
    assert np.all(np.abs(result.e[-1]) <= smoke.E_half)


class _KickedPlant(Plant):
    """A disturbance far outside W: the pose jumps by ``kick`` after step ``at``."""

    def __init__(self, scenario, kick, at):
        super().__init__(scenario)
        self.kick, self.at = np.asarray(kick, float), at

    def apply(self, V):
        Va = super().apply(V)
        if self.k == self.at + 1:
            self.pose = self.pose + self.kick
        return Va


@pytest.mark.parametrize("kick", [(0.0, 0.35, 0.2), (0.0, 0.7, 0.0)])
def test_disturbance_outside_W_fallback_counted_within_track_limits(kick):
    smoke = load_scenario("smoke")
    artefact, _ = design_for(smoke)
    assert np.max(np.abs(kick)) > 50 * np.max(smoke.W_half)  # far outside the design's W
    result = run_loop(_KickedPlant(smoke, kick, at=5), make_controller("online", smoke, artefact))
    met = result.metrics(smoke)
    outside_E = np.any(np.abs(result.e) > smoke.E_half, axis=1)
    # Where the QP became infeasible the fallback was used and counted; elsewhere the QP.
    assert met["fallback_steps"] == int(np.sum(result.status != "ok"))
    assert np.all((result.qp_status != "solved") <= (result.status != "ok"))
    if outside_E.any():
        assert met["fallback_steps"] >= 1
    assert met["constraint_violations"]["track_velocity"] == 0
    assert np.all(np.abs(result.V_applied) <= smoke.robot.v_track_max + 1e-12)
    assert result.status[-1] == "ok"
    print(f"\nkick {kick}: fallback steps {met['fallback_steps']}, statuses {set(result.status)}")
