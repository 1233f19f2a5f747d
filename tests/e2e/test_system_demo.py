"""Any system through every service: `tubempc demo --system FILE` as separate processes on a
real (embedded) Zenoh router on 127.0.0.1, recorded, analysed, against `simulate`."""

import json
import subprocess
import sys

import numpy as np
import pytest

from services.launcher import DemoOptions, run_demo
from tubempc.analysis.load import load
from tubempc.systems import load_system, simulate_system
from tubempc.wire import messages as m

pytestmark = pytest.mark.network

STEPS = 40
SEED = 3


@pytest.fixture(scope="module")
def lpv2_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("sysdemo")
    result = run_demo(DemoOptions(system="lpv2", steps=STEPS, seed=SEED, out=str(out),
                                  timeout_s=180))  # fmt: skip
    return out, result


def _comparable(metrics: dict) -> dict:
    """The metrics that a record and an in-process run share (times differ)."""
    return {k: v for k, v in metrics.items() if k not in ("step_time_ms",)}


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_system_demo_equals_the_in_process_run(lpv2_demo):
    out, result = lpv2_demo
    assert result["ok"], result
    sim = simulate_system(load_system("lpv2"), steps=STEPS, seed=SEED)
    run = load(out / "run.mcap")
    assert run.system is not None and run.system.name == "lpv2"
    a0 = run.robots["a0"]
    assert all(isinstance(s, m.SystemState) for s in a0.states)
    assert all(isinstance(c, m.SystemCommand) for c in a0.commands)
    # msgpack carries float64 exactly and both runs execute the same code on the same numbers
    rec = run.recorded_run("a0")
    assert np.array_equal(rec.x, sim.x)
    assert np.array_equal(rec.u, sim.u)
    assert np.array_equal(rec.x_nominal, sim.x_nominal)  # the diagnostics' nominal states
    with pytest.deprecated_call(match="recorded_run"):  # the old name, for a release
        assert np.array_equal(run.system_run("a0").x, sim.x)
    assert _comparable(result["metrics"]) == _comparable(sim.metrics())
    assert result["metrics"]["constraint_violations"]["any"] == 0
    assert a0.seq_gaps() == {"state": 0, "cmd": 0, "diag": 0}
    # a plant that leaves after its end is not a lost peer (the report said "peers lost 1")
    assert run.event_summary()["peers_lost"] == 0


def test_analyze_of_a_system_recording_equals_the_demo_s_metrics(lpv2_demo):
    out, result = lpv2_demo
    proc = subprocess.run(
        [sys.executable, "-m", "services", "analyze", str(out / "run.mcap"), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["metrics"] == result["metrics"]


def test_a_system_recording_describes_itself(lpv2_demo, tmp_path):
    """The announcement carries the system as numbers: the recording is analysed with no
    file of the plant's (here: the recording alone, copied elsewhere)."""
    out, result = lpv2_demo
    moved = tmp_path / "elsewhere.mcap"
    moved.write_bytes((out / "run.mcap").read_bytes())
    run = load(moved)
    assert run.system.design_problem().problem_hash() == \
        load_system("lpv2").design_problem().problem_hash()
    assert run.metrics() == result["metrics"]


def test_replay_check_of_a_system_recording_is_exact(lpv2_demo):
    out, _ = lpv2_demo
    proc = subprocess.run(
        [sys.executable, "-m", "services", "replay", str(out / "run.mcap"), "--check", "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["system"] == "lpv2" and got["robots"]["a0"]["steps"] == STEPS
    assert got["max_abs_diff"] == 0.0


def test_the_recording_names_the_generic_schemas(lpv2_demo):
    from mcap.reader import make_reader

    out, _ = lpv2_demo
    with open(out / "run.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert by_topic["tubempc/a0/state"] == "tubempc.SystemState"
    assert by_topic["tubempc/a0/cmd"] == "tubempc.SystemCommand"
    assert by_topic["tubempc/a0/diag"] == "tubempc.Diagnostics"
    assert "/_invalid" not in by_topic


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_fleet_of_agents_shared_by_two_controller_processes(tmp_path):
    result = run_demo(DemoOptions(system="lpv2", robots=3, controllers=2, steps=25, seed=SEED,
                                  out=str(tmp_path), timeout_s=180, report=False))  # fmt: skip
    assert result["ok"], result
    per = result["metrics"]["robots"]
    assert sorted(per) == ["a0", "a1", "a2"]
    assert all(v["constraint_violations"]["any"] == 0 and v["steps"] == 25 for v in per.values())
    sim = simulate_system(load_system("lpv2"), steps=25, seed=SEED)  # agent 0's disturbances
    assert _comparable(per["a0"]) == _comparable(sim.metrics())
    assert per["a1"]["max_abs_state"] != per["a0"]["max_abs_state"]  # its own stream


def test_export_of_a_system_recording(lpv2_demo, tmp_path):
    import csv

    out, _ = lpv2_demo
    proc = subprocess.run(
        [sys.executable, "-m", "services", "export", str(out / "run.mcap"), "--format", "csv",
         "--out", str(tmp_path / "csv")], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    with open(tmp_path / "csv" / "tubempc.a0.state.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    sim = simulate_system(load_system("lpv2"), steps=STEPS, seed=SEED)
    x = np.array([[float(r["x_0"]), float(r["x_1"])] for r in rows])
    assert np.array_equal(x, sim.x)  # every state, the final one included, exactly


@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_a_system_run_survives_its_controller_killed(tmp_path):
    """Realtime, the controller SIGKILLed mid-run: the plant holds, then applies the safe input
    (the reference input: zero for lpv2) until the restarted controller answers; the run ends,
    no constraint violated."""
    from services.launcher import Fault

    result = run_demo(DemoOptions(system="lpv2", steps=80, clock="realtime", speed=2.0,
                                  out=str(tmp_path), timeout_s=180, report=False,
                                  restart_backoff_s=0.2,
                                  faults=[Fault(2.0, "controller", "SIGKILL")]))  # fmt: skip
    assert result["ok"], result
    assert result["services"]["controller"]["restarts"] == 1
    met = result["metrics"]
    assert met["constraint_violations"]["any"] == 0
    run = load(result["recording"])
    states = run.robots["a0"].run_states()
    stopped = [s for s in states.values() if s.status == "safe_stop"]
    assert stopped, "no safe stop while the controller was away"
    for s in stopped:  # the safe input was applied in the step before each stopped state
        prev = states.get(s.k + 1)
        if prev is not None and prev.status == "safe_stop":
            assert np.all(prev.u_applied == 0.0)
    assert max(states) >= 80  # the run went on to its end


def _certified_infeasible() -> str:
    """A system with no common quadratic Lyapunov function (B-less switching vertices)."""
    from importlib import resources

    text = (resources.files("tubempc") / "systems" / "lpv2.toml").read_text()
    text = text.replace("A0 = [[1.0, 0.1], [0.0, 1.0]]\nA = [[[0.0, 0.0], [0.0, -0.1]]]\n"
                        "B = [[0.0], [0.0787]]",
                        "vertices = [[[0.0, 2.0], [0.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]]\n"
                        "B = [[0.0], [0.0]]")  # fmt: skip
    text = text.replace('names = ["theta"]\nlower = [0.1]\nupper = [10.0]\n',
                        'names = ["a", "b"]\n')
    return text.replace('schedule = ["5.05 + 4.95 * sin(0.05 * k)"]', 'schedule = ["0.5", "0.5"]')


def _inaccurate() -> str:
    """The shipped badly scaled system designed as given on one solver."""
    from importlib import resources

    text = (resources.files("tubempc") / "systems" / "lpv2.toml").read_text()
    return text.replace("[controller]",
                        '[design]\nscaling = "none"\nsolver = "CLARABEL"\n[controller]')


@pytest.mark.parametrize("make, message", [
    # (each demo over ~4 s: the slow tier, which CI runs after the default; the certified
    # one's solvers' tries take ~10 s: 12 s for the whole demo, measured)
    pytest.param(_inaccurate, "solved only inaccurately", marks=pytest.mark.slow),
    pytest.param(_certified_infeasible, "no common quadratic Lyapunov function",
                 marks=pytest.mark.slow),
])  # fmt: skip
def test_a_design_that_cannot_work_stops_the_demo_and_says_why(tmp_path, make, message):
    """A deterministic design failure (only inaccurate, or certified infeasible). The design
    service exits with EXIT_NO_RESTART, the launcher does not restart it, stops the run, and
    prints the design's own message (the certificate's text); no report, no figures of a run
    that did not happen."""
    from services.common import EXIT_NO_RESTART

    path = tmp_path / "cannot.toml"
    path.write_text(make())
    out = tmp_path / "run"
    env = {**__import__("os").environ, "TUBEMPC_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run(
        [sys.executable, "-m", "services", "demo", "--system", str(path), "--steps", "20",
         "--out", str(out), "--timeout", "120"],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "design cannot run" in proc.stdout and message in proc.stdout
    result = json.loads((out / "demo.json").read_text())
    assert result["services"]["design"]["exit"] == EXIT_NO_RESTART
    assert result["services"]["design"]["restarts"] == 0
    assert not [e for e in result["events"] if e["kind"] == "restart"]
    assert result["plant_started"] is False and not result.get("ok")
    assert not (out / "report.html").exists() and not list(out.glob("*.png"))
    assert "Traceback" not in (out / "logs" / "design.log").read_text()


@pytest.mark.parametrize("controller", ["offline", pytest.param("nominal", marks=pytest.mark.slow)])
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_system_s_comparators_run_distributed_as_in_process(tmp_path, controller):
    """The comparators through every service: the demo's record equals simulate bit for bit."""
    result = run_demo(DemoOptions(system="lpv2", steps=20, seed=SEED, out=str(tmp_path),
                                  controller=controller, timeout_s=180))  # fmt: skip
    assert result["ok"], result
    sim = simulate_system(load_system("lpv2"), steps=20, seed=SEED, controller=controller)
    rec = load(tmp_path / "run.mcap").recorded_run("a0")
    assert np.array_equal(rec.x, sim.x) and np.array_equal(rec.u, sim.u)
    assert result["metrics"]["controller"] == controller


@pytest.fixture(scope="module")
def vehicle_demo(tmp_path_factory):
    """A 4-state system with names and units in its file, through every service."""
    out = tmp_path_factory.mktemp("vehdemo")
    result = run_demo(DemoOptions(system="vehicle", steps=15, out=str(out), timeout_s=180))
    return out, result


@pytest.mark.parametrize("demo, states, x_max", [
    ("lpv2_demo", ["x1", "x2"], {"x1": 3.0, "x2": 5.0}),
    ("vehicle_demo", ["e_y", "de_y", "e_psi", "de_psi"], None),
])  # fmt: skip
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_system_s_foxglove_export_and_layout_know_its_states(request, tmp_path, demo, states,
                                                              x_max):  # fmt: skip
    """`export --layout`: plots-ready channels named after the system's states and inputs,
    valid against their own JSON Schemas, and a layout for the run's agents whose every plot
    reads a number the export wrote; every panel is placed."""
    import jsonschema
    from mcap.reader import make_reader

    from tubempc.analysis.layout import placed_panels, plot_paths

    out, result = request.getfixturevalue(demo)
    assert result["ok"], result
    steps = result["metrics"]["steps"]
    fox, lay = tmp_path / "fox.mcap", tmp_path / "layout.json"
    proc = subprocess.run(
        [sys.executable, "-m", "services", "export", str(out / "run.mcap"), "--format",
         "foxglove", "--out", str(fox), "--layout", str(lay), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    messages: dict[str, list] = {}
    with open(fox, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.topic.startswith("/foxglove/a0/"):
                obj = json.loads(msg.data)
                jsonschema.validate(obj, json.loads(schema.data))
                messages.setdefault(channel.topic, []).append(obj)
    assert set(messages) == {"/foxglove/a0/states", "/foxglove/a0/inputs", "/foxglove/a0/bounds"}
    assert len(messages["/foxglove/a0/states"]) == steps + 1
    first = messages["/foxglove/a0/bounds"][0]
    assert list(first["x_max"]) == states and set(first["tightened_max"]) == set(states)
    assert list(messages["/foxglove/a0/states"][0]["dx"]) == states
    if x_max is not None:
        assert first["x_max"] == x_max and first["u_min"] == {"u1": -2.0}
    layout = json.loads(lay.read_text())
    paths = plot_paths(layout)
    assert len(paths) >= 5 * len(states) + 3
    for value in paths:
        topic, _, rest = value.partition(".")
        assert topic in messages, value
        for obj in messages[topic]:
            for part in rest.split("."):
                obj = obj[part]
            assert isinstance(obj, float), value
    assert placed_panels(layout) == set(layout["configById"])
