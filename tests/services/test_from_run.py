"""Self-contained runs: a controller that takes its run from the plant's announcement
(``--from-run``) needs no file of the plant's, and a recording is analysed elsewhere.
Real processes on a real (embedded) Zenoh router on 127.0.0.1."""

from __future__ import annotations

import numpy as np
import pytest

from services.launcher import DemoOptions, Fault, run_demo
from tubempc.analysis.load import load
from tubempc.scenario import load_scenario
from tubempc.sim import simulate

pytestmark = pytest.mark.network


def _csv_scenario(folder, steps=40):
    (folder / "wp.csv").write_text("x,y\n0,0\n6,0\n6,6\n0,6\n")
    path = folder / "square.toml"
    path.write_text(f'[scenario]\nname = "square"\n[trajectory]\nkind = "csv"\ncsv = "wp.csv"\n'
                    f"speed = 0.6\nsteps = {steps}\n")  # fmt: skip
    return path


def test_a_controller_from_the_run_needs_no_file_and_the_record_moves(tmp_path):
    """The controller reads the scenario, its CSV trajectory included, from the plant's
    announcement; the demo gives the in-process commands bit for bit; with the CSV file gone,
    the recording is analysed as before (it failed with "CSV file not found")."""
    plant_side = tmp_path / "plant"
    plant_side.mkdir()
    scen = _csv_scenario(plant_side)
    out = tmp_path / "out"
    result = run_demo(DemoOptions(scenario=str(scen), controllers_from_run=True, out=str(out),
                                  timeout_s=120, report=False))  # fmt: skip
    assert result["ok"], result
    sim = simulate(load_scenario(scen), "online")
    r0 = load(out / "run.mcap").robots["r0"]
    assert np.array_equal(r0.V_req, sim.V_req)
    for p in plant_side.iterdir():
        p.unlink()
    again = load(out / "run.mcap")
    assert again.scenario.trajectory.csv_text is not None
    assert again.metrics() == result["metrics"]


@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_a_controller_restarted_mid_run_asks_for_the_run(tmp_path):
    """SIGKILLed mid-run, the controller started again with --from-run missed the
    announcement: it asks the plant for it (a query the plant answers all run long)."""
    scen = _csv_scenario(tmp_path, steps=60)
    result = run_demo(DemoOptions(scenario=str(scen), controllers_from_run=True,
                                  out=str(tmp_path / "out"), clock="realtime", speed=2.0,
                                  timeout_s=120, report=False, restart_backoff_s=0.2,
                                  faults=[Fault(3.0, "controller", "SIGKILL")]))  # fmt: skip
    assert result["ok"], result
    assert result["services"]["controller"]["restarts"] == 1
    run = load(result["recording"])
    runs = [e for e in run.events if e.service == "controller" and e.kind == "run"]
    assert len(runs) == 2  # both processes found the run
    answered = sorted({c.k for c in run.robots["r0"].commands})
    assert answered[-1] >= 50  # the restarted one served to the end
    assert run.metrics()["constraint_violations"]["state"] == 0
