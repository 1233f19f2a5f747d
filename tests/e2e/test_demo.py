"""The distributed demo: real processes on a real (embedded) Zenoh router on 127.0.0.1."""

import subprocess
import sys
import time

import numpy as np
import pytest

from services.launcher import DemoOptions, free_port, run_demo, service_argv
from tubempc.analysis.load import load
from tubempc.scenario import load_scenario
from tubempc.sim import simulate

pytestmark = pytest.mark.network


@pytest.fixture(scope="module")
def smoke_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = run_demo(DemoOptions(scenario="smoke", out=str(out), timeout_s=120, report=False))
    return out, result


def test_demo_runs_and_records_every_message(smoke_demo):
    out, result = smoke_demo
    assert result["ok"], result
    run = load(out / "run.mcap")
    assert run.report.complete
    r0 = run.robots["r0"]
    steps = result["metrics"]["steps"]
    assert steps == len(r0.commands) == len(r0.diags) == len(r0.states) - 1  # + the final state
    assert r0.seq_gaps() == {"state": 0, "cmd": 0, "diag": 0}
    assert result["recorder"]["dropped"] == 0


def test_every_file_of_the_run_is_the_user_s_alone(smoke_demo):
    """Trust, second round, finding 9: another user read `run.mcap` (the positions) and the
    logs (0644). Every file the demo and its services wrote is 0600, every directory 0700."""
    out, result = smoke_demo
    paths = [out, *out.rglob("*")]
    assert len(paths) > 8 and (out / "run.mcap") in paths and (out / "logs" / "plant.log") in paths
    for p in paths:
        mode = p.stat().st_mode & 0o777
        assert mode == (0o700 if p.is_dir() else 0o600), (p, oct(mode))


def test_lockstep_demo_gives_the_in_process_commands_bit_for_bit(smoke_demo):
    out, result = smoke_demo
    scenario = load_scenario("smoke")
    sim = simulate(scenario, "online")
    run = load(out / "run.mcap")
    r0 = run.robots["r0"]
    # msgpack carries float64 exactly and both runs execute the same code on the same numbers
    assert np.array_equal(r0.V_req, sim.V_req)
    assert np.array_equal(r0.e, sim.e)
    m_demo, m_sim = result["metrics"], sim.metrics(scenario)
    for key in ("steps", "max_abs_error", "rms_error", "constraint_violations", "infeasible_steps"):
        assert m_demo[key] == m_sim[key], key


def test_the_recording_s_run_view_is_the_in_process_run(smoke_demo):
    """One run view for the robot's figures: what a recording gives of a robot
    (``robot_run``) is what ``simulate`` returns, bit for bit, in every field the wire
    carries; what it does not carry (the true slip and errors) is NaN, not made up."""
    from tubempc.kinds.robot.recording import robot_run

    out, _ = smoke_demo
    sim = simulate(load_scenario("smoke"), "online")
    view = robot_run(load(out / "run.mcap"), "r0")
    assert view.source == "recording" and sim.source == "simulation"
    for name in ("t", "pose_measured", "e", "V_req", "V_applied", "u", "slip_measured", "v_ref",
                 "distance_m", "status", "qp_status", "qp_iterations", "tightened_x_b",
                 "tightened_u_b"):  # fmt: skip
        a, b = getattr(view, name), getattr(sim, name)
        assert a.shape == b.shape and np.array_equal(a, b), name
    T = len(sim.t)
    assert np.array_equal(view.ref_pose, sim.ref_pose)
    assert np.array_equal(view.pose[:T], sim.pose_measured)  # the plant's published poses
    assert np.isnan(view.slip_true).all() and np.isnan(view.e_true).all()
    va, sa = view.run_arrays(), sim.run_arrays()  # the metrics' arrays of the same view
    for name in ("e", "V_req", "distance_m", "status", "qp_status"):
        assert np.array_equal(getattr(va, name), getattr(sa, name)), name


def test_the_figures_example_of_the_analysis_docs_runs(smoke_demo, monkeypatch):
    import re
    from pathlib import Path

    out, _ = smoke_demo
    text = (Path(__file__).resolve().parents[2] / "docs" / "analysis.md").read_text()
    (block,) = [b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S)
                if "recorded_runs" in b]  # fmt: skip
    ns: dict = {}
    exec(compile(block.replace("runs/demo/run.mcap", str(out / "run.mcap")), "analysis.md",
                 "exec"), ns)  # fmt: skip
    assert list(ns["rec"].runs) == ["online"] and len(ns["fig"].axes) == 3


def test_analyze_reproduces_demo_metrics(smoke_demo):
    out, result = smoke_demo
    assert load(out / "run.mcap").metrics() == result["metrics"]


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_two_robots_two_controller_processes(tmp_path):
    result = run_demo(
        DemoOptions(
            scenario="smoke",
            robots=2,
            controllers=2,
            out=str(tmp_path),
            timeout_s=120,
            report=False,
        )
    )
    assert result["ok"], result
    assert set(result["metrics"]["robots"]) == {"r0", "r1"}
    for m in result["metrics"]["robots"].values():
        assert m["steps"] == 19 and m["infeasible_steps"] == 0


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_services_start_in_any_order(tmp_path):
    """Plant first, then controller, design, recorder, and the router last of all."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--connect", ep, "--scenario", "smoke"]
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                service_argv(
                    "plant",
                    *common,
                    "--require",
                    "controller,recorder,designer",
                    "--wait-peers",
                    "60",
                )
            )
        )
        time.sleep(0.5)
        procs.append(subprocess.Popen(service_argv("controller", *common)))
        procs.append(subprocess.Popen(service_argv("design", *common)))
        procs.append(
            subprocess.Popen(
                service_argv("recorder", "--connect", ep, "--out", str(tmp_path / "r.mcap"))
            )
        )
        time.sleep(1.0)
        router = subprocess.Popen(service_argv("router", "--listen", ep))
        procs.append(router)
        assert procs[0].wait(timeout=90) == 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    run = load(tmp_path / "r.mcap")
    assert run.report.complete
    assert len(run.robots["r0"].commands) == 19


@pytest.mark.slow  # a whole demo over ~4 s: the slow tier, which CI runs after the default
def test_demo_cli_json(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services",
            "demo",
            "--scenario",
            "smoke",
            "--out",
            str(tmp_path),
            "--json",
            "--no-report",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stderr
    import json

    obj = json.loads(out.stdout)
    assert obj["recording"].endswith("run.mcap") and obj["metrics"]["steps"] == 19


@pytest.mark.parametrize("name", ["challenging", "agriculture"])
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_each_simulation_distributed_equals_in_process(name, tmp_path):
    """Issue 4: the lockstep distributed run of each simulation gives the in-process commands."""
    result = run_demo(DemoOptions(scenario=name, out=str(tmp_path), timeout_s=300, report=False))
    assert result["ok"], result
    r0 = load(tmp_path / "run.mcap").robots["r0"]
    sim = simulate(load_scenario(name), "online")
    assert r0.V_req.shape == sim.V_req.shape
    assert np.array_equal(r0.V_req, sim.V_req)


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_twenty_robot_demo_loses_nothing(tmp_path):
    result = run_demo(
        DemoOptions(scenario="smoke", robots=20, controllers=2, out=str(tmp_path), timeout_s=180,
                    report=False)  # fmt: skip
    )
    assert result["ok"], result
    assert result["recorder"]["dropped"] == 0
    run = load(tmp_path / "run.mcap")
    assert len(run.robots) == 20
    for r in run.robots.values():
        assert len(r.commands) == 19 and len(r.states) == 20
        assert r.seq_gaps() == {"state": 0, "cmd": 0, "diag": 0}
