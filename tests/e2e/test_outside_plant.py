"""A plant of one's own (``examples/outside_plant.py``: zenoh and msgpack, no tubempc) against
the real services: a router secured by per-run credentials and the access control of each role,
the design written once, the controller and the recorder as processes, all on 127.0.0.1.

The oracles are tubempc's, not the example's: the system's own X and U, the recorded commands,
the in-process SystemController stepped from the plant's states, ``command_digest``."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services import bus
from services.common import ServiceProcess, read_credentials
from services.launcher import free_port, run_secrets, service_argv
from tubempc.analysis.load import load as load_recording
from tubempc.artefact import load as load_artefact
from tubempc.controllers.system import SystemObservation
from tubempc.kinds.system import SystemSpec
from tubempc.systems import load_system
from tubempc.wire import messages as m

pytestmark = pytest.mark.network

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "outside_plant.py"
STEPS = 40
SEED = 7
AGENT = "a0"


def _wait_alive(endpoint: str, secrets: Path, wanted: set[str], timeout_s: float) -> set[str]:
    """The services of ``wanted`` seen alive within ``timeout_s`` (as the read-only
    observer of the run)."""
    creds = read_credentials(str(secrets / "observer.json"))
    conf = bus.make_config("client", [endpoint], credentials=creds, connect_timeout_ms=10_000)
    seen: set[str] = set()
    with bus.open_session(conf) as session:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not wanted <= seen:
            seen |= bus.alive_services(session, 1.0) & wanted
            time.sleep(0.1)
    return seen


@pytest.fixture(scope="module")
def outside_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("outside")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    files = run_secrets(out, endpoint)
    secrets = out / "secrets"
    design = out / "design.json"
    subprocess.run(
        service_argv("design", "--once", "--system", "lpv2", "--steps", str(STEPS), "--out",
                     str(design)),
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    conn = ["--connect", endpoint]
    children = []
    try:
        children.append(ServiceProcess("router", service_argv(
            "router", "--config", str(files["router"]), "--listen", endpoint), out))
        children.append(ServiceProcess("recorder", service_argv(
            "recorder", "--credentials", str(files["recorder"]), *conn, "--out",
            str(out / "run.mcap")), out))
        children.append(ServiceProcess("controller", service_argv(
            "controller", "--system", "lpv2", "--steps", str(STEPS), "--robots", AGENT,
            "--artefact", str(design), "--credentials", str(files["controller"]), *conn), out))
        seen = _wait_alive(endpoint, secrets, {"controller", "recorder"}, 120)
        assert seen == {"controller", "recorder"}, [c.tail() for c in children]
        t0 = time.monotonic()
        plant = subprocess.run(
            [sys.executable, str(EXAMPLE), "--config", str(files["plant"]), *conn, "--agent",
             AGENT, "--steps", str(STEPS), "--seed", str(SEED), "--timeout", "5", "--wait",
             "60", "--json"],
            capture_output=True, text=True, timeout=240,
        )  # fmt: skip
        elapsed = time.monotonic() - t0
        time.sleep(0.5)  # the last state reaches the recorder
    finally:
        for child in reversed(children):
            child.stop()
    assert plant.returncode == 0, (plant.stdout[-2000:], plant.stderr[-2000:],
                                   [c.tail() for c in children])  # fmt: skip
    return {"out": out, "endpoint": endpoint, "design": design, "elapsed_s": elapsed,
            "plant": json.loads(plant.stdout), "secrets": secrets}  # fmt: skip


def test_the_example_imports_nothing_of_tubempc():
    tree = ast.parse(EXAMPLE.read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "a relative import"
            imported.add(node.module.split(".")[0])
    assert {"zenoh", "msgpack"} <= imported
    assert imported - {"zenoh", "msgpack"} <= set(sys.stdlib_module_names), imported
    assert len(EXAMPLE.read_text().splitlines()) <= 160  # about a page


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_the_loop_closed_on_every_step(outside_run):
    plant = outside_run["plant"]
    steps = plant["states"]
    assert plant["steps"] == STEPS and len(steps) == STEPS + 1  # the last: the final state
    assert [s["k"] for s in steps] == list(range(STEPS + 1))
    assert plant["missed"] == 0 and all(s["status"] == "ok" for s in steps[:-1])
    # the controller's own account, recorded: one command per step, each answering its k, of
    # this run (the plant's nonce), and nothing else on the command key
    rec = load_recording(outside_run["out"] / "run.mcap")
    cmds = rec.robots[AGENT].commands
    assert all(isinstance(c, m.SystemCommand) for c in cmds)
    assert [c.k for c in cmds] == list(range(STEPS))
    assert {c.run for c in cmds} == {plant["run"]}
    assert [c.u[0] for c in cmds] == [s["u"][0] for s in steps[:-1]]
    # every state the plant published decodes as tubempc's SystemState, bit for bit its x
    states = rec.robots[AGENT].run_states()
    assert sorted(states) == list(range(STEPS + 1))
    assert all(np.array_equal(states[s["k"]].x, s["x"]) for s in steps)
    assert states[STEPS].status == "done"
    # the plant's record of the command it applied is tubempc's command_digest of it
    for k in range(1, STEPS + 1):
        assert states[k].applied == m.command_digest(cmds[k - 1])


@pytest.mark.slow  # on the outside plant's run (a module fixture, ~7 s): the slow tier
def test_no_state_or_input_violation(outside_run):
    system = load_system("lpv2")
    steps = outside_run["plant"]["states"]
    x = np.array([s["x"] for s in steps])
    u = np.array([s["u"] for s in steps[:-1]])
    assert all(system.X.contains(xk) for xk in x)
    assert all(system.U.contains(uk, tol=1e-9) for uk in u)
    assert outside_run["plant"]["violations"] == {"state": 0, "input": 0}


@pytest.mark.slow  # on the outside plant's run (a module fixture, ~7 s): the slow tier
def test_the_inputs_are_the_in_process_controller_s(outside_run):
    """The controller service computed exactly what SystemController computes here from the
    same states (msgpack carries float64 exactly)."""
    spec = SystemSpec(load_system("lpv2"), steps=STEPS)
    ctrl = spec.make_controller("online", load_artefact(outside_run["design"]))
    du = []
    for s in outside_run["plant"]["states"][:-1]:
        obs = SystemObservation(k=s["k"], x=np.array(s["x"]), theta=np.array(s["theta"]))
        du.append(abs(ctrl.step(obs).u[0] - s["u"][0]))
    assert max(du) <= 1e-9, max(du)


@pytest.mark.slow  # on the outside plant's run (a module fixture, ~7 s): the slow tier
def test_without_credentials_the_plant_does_not_reach_the_secured_router(outside_run, tmp_path):
    """Nothing of the run is up any more; a fresh router with the same secrets: the plant
    without its credentials gives up (exit != 0) within its --wait, publishing nothing."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = ServiceProcess("router2", service_argv(
        "router", "--config", str(outside_run["secrets"] / "router.json"), "--listen",
        endpoint), tmp_path)  # fmt: skip
    try:
        plant = subprocess.run(
            [sys.executable, str(EXAMPLE), "--connect", endpoint, "--steps", "3", "--wait", "3"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        router.stop()
    assert plant.returncode != 0


@pytest.mark.slow  # on the outside plant's run (a module fixture, ~7 s): the slow tier
def test_analyze_reads_the_recording_as_a_run_of_the_system_given(outside_run):
    """A plant of one's own announces no run: ``analyze --system`` reads it as lpv2's, from
    the plant's own record (its states, the commands its ``applied`` digests name)."""
    path = str(outside_run["out"] / "run.mcap")
    analyze = [sys.executable, "-m", "services", "analyze", path, "--json"]
    bare = subprocess.run(analyze, capture_output=True, text=True, timeout=120)
    assert bare.returncode == 0 and "give --system FILE" in bare.stderr
    assert json.loads(bare.stdout)["metrics"] is None  # it does not know what ran
    proc = subprocess.run([*analyze, "--system", "lpv2"], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    met = json.loads(proc.stdout)["metrics"]
    assert met["system"] == "lpv2" and met["steps"] == STEPS
    assert met["constraint_violations"] == {"state": 0, "input": 0, "any": 0}
    assert met["fallback_steps"] == 0 and met["feasible_start"]
    # the same arrays as the plant's own account
    run = load_recording(path)
    assert run.assume_system(load_system("lpv2").for_run(steps=STEPS)) == []
    rec = run.recorded_run(AGENT)
    steps = outside_run["plant"]["states"]
    assert np.array_equal(rec.x, np.array([s["x"] for s in steps]))
    assert np.array_equal(rec.u, np.array([s["u"] for s in steps[:-1]]))
    assert list(rec.status) == ["ok"] * STEPS


@pytest.mark.slow  # on the outside plant's run (a module fixture, ~7 s): the slow tier
def test_replay_check_reruns_an_outside_plant_s_recording_with_the_system_given(outside_run):
    """``replay --check --system``: the recording announces no run, so it is told what ran
    (as ``analyze --system``), and the controller rerun on the plant's recorded states gives
    the recorded commands."""
    path = str(outside_run["out"] / "run.mcap")
    replay = [sys.executable, "-m", "services", "replay", path, "--check", "--json"]
    bare = subprocess.run(replay, capture_output=True, text=True, timeout=120)
    assert bare.returncode == 1 and "no run info" in bare.stderr
    proc = subprocess.run([*replay, "--system", "lpv2"], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["system"] == "lpv2" and out["robots"][AGENT]["steps"] == STEPS
    assert out["max_abs_diff"] <= 1e-9


def test_without_a_command_in_time_the_plant_applies_its_safe_input(tmp_path):
    """A stand-in controller (this process, on an embedded insecure router) answers only the
    odd steps: the plant waits --timeout for each even one, applies u = 0 there, and says so."""
    import threading

    from services import router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=router.main, args=(bus.make_config(
        "router", listen=[endpoint]),), kwargs={"stop_event": stop, "ready_event": ready},
        daemon=True)  # fmt: skip
    thread.start()
    assert ready.wait(30)
    answered = []
    sent: dict[int, list[int]] = {}  # k -> the plant's stamps of each publication of state k
    try:
        with bus.open_session(bus.make_config("client", [endpoint])) as session:
            pub = bus.command_publisher(session, AGENT)

            def on_state(sample):
                st = m.decode(bytes(sample.payload), m.SystemState)
                sent.setdefault(st.k, []).append(st.stamp_ns)
                if st.k % 2 and st.status == "ok" and st.k not in answered:
                    answered.append(st.k)
                    bus.put_message(pub, m.SystemCommand(
                        robot=AGENT, seq=len(answered), stamp_ns=time.time_ns(), k=st.k,
                        u=np.array([0.5]), status="ok", step_time_ms=0.0, design_hash="",
                        run=st.run))  # fmt: skip

            sub = session.declare_subscriber(f"tubempc/{AGENT}/state", on_state)
            token = bus.declare_alive(session, "controller")
            plant = subprocess.run(
                [sys.executable, str(EXAMPLE), "--connect", endpoint, "--steps", "6",
                 "--timeout", "0.3", "--resend", "0.1", "--wait", "30", "--json"],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            token.undeclare()
            sub.undeclare()
    finally:
        stop.set()
        thread.join(10)
    assert plant.returncode == 1, plant.stderr  # it ran, but not every step had its command
    run = json.loads(plant.stdout)
    steps = run["states"][:-1]
    assert run["missed"] == 3 and answered == [1, 3, 5]
    assert [s["status"] for s in steps] == ["missed", "ok"] * 3
    assert [s["u"] for s in steps] == [[0.0], [0.5]] * 3
    # It waited its timeout for each unanswered step, re-sending the state every --resend
    # meanwhile (the plant's own stamps: 0.3 s of waiting, a state every 0.1 s).
    for k in (0, 2, 4):
        assert len(sent[k]) >= 2, sent
        assert (sent[k][-1] - sent[k][0]) * 1e-9 >= 0.2 - 0.05, sent
