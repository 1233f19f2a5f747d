"""Studies (tubempc.studies) on short references: keys, consistency, and what they measure."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from tubempc import studies
from tubempc.feasibility import StartOutsideWarning
from tubempc.robot.design import design_for
from tubempc.scenario import load_scenario


@pytest.fixture(scope="module")
def scenario():
    return studies.paper_scenario("smoke")


@pytest.fixture(scope="module")
def artefact(scenario):
    return design_for(scenario)[0]


def test_paper_scenario_changes_only_the_design_slip_range():
    base = load_scenario("challenging")
    s = studies.paper_scenario("challenging")
    assert s.sets.design_slip_range == (0.0, 0.1)
    assert dataclasses.replace(s, sets=base.sets) == base
    assert studies.paper_scenario(base) == s


def test_compare_writes_table_json_and_figures(scenario, artefact, tmp_path):
    calls = []
    out = studies.compare(
        scenario, tmp_path, artefact=artefact, progress=lambda *a: calls.append(a)
    )
    assert calls[-1] == (3, 3, "runs smoke")
    md = (tmp_path / "metrics.md").read_text().splitlines()
    rows = [line for line in md if line.startswith("| ") and not line.startswith("| controller")]
    assert [r.split("|")[1].strip() for r in rows] == ["online", "offline", "lf"]
    stored = json.loads((tmp_path / "metrics.json").read_text())
    assert stored["metrics"].keys() == {"online", "offline", "lf"}
    assert stored["horizon"] == scenario.horizon == 3
    for m in stored["metrics"].values():
        assert m["steps"] == 19
        assert m["max_abs_error"]["lateral_m"] >= m["rms_error"]["lateral_m"] > 0
        assert abs(m["peak_signed_error"]["lateral_m"]) == pytest.approx(
            m["max_abs_error"]["lateral_m"]
        )
    assert len(out["figures"]) == 4
    for p in out["figures"]:
        assert (tmp_path / p.split("/")[-1]).stat().st_size > 10_000
    vol = out["tightened_set_volumes"]
    assert vol["E_tilde_volume"]["online"]["max"] <= vol["E_volume"]


def test_metrics_table_escapes_pipes():
    m = {
        "horizon": 3,
        "max_abs_error": {"longitudinal_m": 0.1, "lateral_m": 0.2, "orientation_deg": 3.0},
        "rms_error": {"longitudinal_m": 0.01, "lateral_m": 0.02, "orientation_deg": 0.3},
        "constraint_violations": {"state": 1, "track_velocity": 2, "any": 3},
        "infeasible_steps": 4,
        "step_time_ms": {"median": 0.5, "p99": 1.5, "max": 2.0},
        "max_abs_V_requested": 2.5,
    }
    table = studies.metrics_table({"online": m}).splitlines()
    n_cols = table[0].replace("\\|", "").count("|")
    assert table[1].count("|") == n_cols
    assert table[2].count("|") == n_cols
    assert "| 1 / 2 |" in table[2] and "| 0.50 / 1.50 |" in table[2]


def test_horizon_sweep(scenario, artefact):
    out = studies.horizon_sweep(scenario, horizons=(1, 3), artefact=artefact)
    assert [(r["controller"], r["N"]) for r in out["rows"]] == [
        ("online", 1),
        ("offline", 1),
        ("online", 3),
        ("offline", 3),
    ]
    on1 = out["rows"][0]
    assert on1["feasible"] and on1["infeasible_steps"] == 0
    assert on1["sets_nonempty"] == {
        "E_tilde_N": True,
        "U_tilde": True,
        "terminal": True,
        "all": True,
    }
    assert on1["constraint_violations"]["any"] == 0
    json.dumps(out)


def test_horizon_sweep_sees_an_infeasible_offline_tube(scenario, artefact):
    # S = E (bound 1.0) makes the offline terminal set empty already at N = 2 (notes §5: N <= 1)
    s = studies.common._truncated(scenario, 6)
    from tubempc.controllers import make_controller
    from tubempc.sim import Plant, run_loop

    ctrl = make_controller("offline", s, artefact, 3, bound=1.0)
    log = studies.sweeps._record_terminal_offsets(ctrl)
    with pytest.warns(StartOutsideWarning):  # the empty terminal set: nowhere to start
        r = run_loop(Plant(s), ctrl)
    sets = studies.sweeps._sets_nonempty(r, artefact.Omega.A, log, s.robot.b)
    assert not sets["all"]
    assert r.metrics(s)["infeasible_steps"] == 5


def test_offline_bound_sweep(scenario, artefact):
    out = studies.offline_bound_sweep(
        scenario, fractions=(0.05, 1.0), horizons=(1, 2, 3), artefact=artefact
    )
    assert len(out["rows"]) == 6
    largest = out["largest_feasible_N"]
    assert largest["0.05"] == 3  # the small bound: feasible at every horizon tried
    assert largest["1"] < largest["0.05"]  # the whole of E: infeasible early
    assert out["fixed_point"][0] == {
        "N": 1,
        "consistent": True,
        "half_widths": out["fixed_point"][0]["half_widths"],
    }
    assert all(not r["consistent"] for r in out["fixed_point"][1:])
    json.dumps(out)


def test_tightened_set_volumes_online_larger(scenario, artefact):
    out = studies.tightened_set_volumes(scenario, steps=8, artefact=artefact)
    e, u = out["E_tilde_volume"], out["U_tilde_area"]
    assert e["online"]["min"] > e["offline"]["max"]  # the paper's claim, on every step here
    assert u["online"]["median"] > u["offline"]["median"]
    assert out["online_larger_every_step"] == {"E_tilde": True, "U_tilde": True}
    assert out["ratio_online_over_offline"]["E_tilde"]["min"] > 1.0


def test_weave_reference_within_gamma():
    ref = studies.weave_reference(0.35, 0.5, steps=100)
    assert len(ref) == 100
    for v in (ref.v_r, ref.v_l):
        assert v.min() >= 0.1 - 1e-12 and v.max() <= 1.4 + 1e-12


def test_stress_case_lf_beyond_limit_tube_not(scenario, artefact, tmp_path):
    s = dataclasses.replace(scenario, slip=load_scenario("challenging").slip)
    out = studies.stress_case(s, steps=40, horizons=(3,), out_dir=tmp_path, artefact=artefact)
    by = {(r["controller"], r["N"]): r for r in out["runs"]}
    assert by[("lf", None)]["track_violation_steps"] >= 1
    assert by[("lf", None)]["max_abs_V_requested"] > 2.0
    assert by[("lf", None)]["max_abs_V_applied"] == pytest.approx(2.0)  # the plant clips
    assert by[("online", 3)]["track_violation_steps"] == 0
    assert by[("online", 3)]["max_abs_V_requested"] <= 2.0
    assert abs(out["initial_error"]["orientation_deg"]) == pytest.approx(15.0)
    assert len(out["figures"]) == 2 and all(
        (tmp_path / p.split("/")[-1]).exists() for p in out["figures"]
    )
    json.dumps(out)


def test_disturbed_plant_adds_a_vertex_of_W_in_the_robot_frame(scenario):
    s = dataclasses.replace(scenario, initial_pose=(1.0, 2.0, math.radians(30.0)))
    plant = studies.DisturbedPlant(s, 7, disturbance=True)
    before = plant.pose.copy()
    plant.apply(np.zeros(2))  # no motion: the pose changes by the disturbance alone
    w = plant.w_applied[0]
    assert np.allclose(np.abs(w), s.W_half)
    th = before[2]
    world = np.array([np.cos(th) * w[0] - np.sin(th) * w[1], np.sin(th) * w[0] + np.cos(th) * w[1]])
    assert np.allclose(plant.pose[:2] - before[:2], world)
    assert plant.pose[2] - before[2] == pytest.approx(w[2])
    quiet = studies.DisturbedPlant(s, 7, disturbance=False)
    quiet.apply(np.zeros(2))
    assert np.allclose(quiet.pose, before)


def test_disturbed_plant_slip_follows_its_seed_and_kind(scenario):
    a = studies.DisturbedPlant(scenario, 1, slip_kind="smooth").slip.as_array()
    b = studies.DisturbedPlant(scenario, 2, slip_kind="smooth").slip.as_array()
    c = studies.DisturbedPlant(scenario, 1, slip_kind="abrupt").slip.as_array()
    assert not np.allclose(a, b) and not np.allclose(a, c)
    assert np.allclose(a, studies.DisturbedPlant(scenario, 1, slip_kind="smooth").slip.as_array())


def test_monte_carlo_three_short_runs(scenario, artefact):
    out = studies.monte_carlo(scenario, runs=3, steps=15, artefact=artefact)
    assert [r["seed"] for r in out["per_run"]] == [0, 1, 2]
    assert [r["slip_kind"] for r in out["per_run"]] == ["smooth", "abrupt", "smooth"]
    assert out["steps"] == 14
    on = out["summary"]["online"]
    assert on["violations"]["state"] == 0 and on["runs_with_violation"] == 0
    for c in ("online", "offline", "lf"):
        pct = out["summary"][c]["max_abs_error"]["lateral_m"]
        assert 0 < pct["p50"] <= pct["p90"] <= pct["p99"] <= pct["max"]
    # the disturbance changes the runs
    quiet = studies.monte_carlo(scenario, runs=1, steps=15, artefact=artefact, disturbance=False)
    assert (
        quiet["per_run"][0]["online"]["max_abs_error"]
        != out["per_run"][0]["online"]["max_abs_error"]
    )
    json.dumps(out)


def test_monte_carlo_in_worker_processes_matches_serial(scenario, artefact):
    serial = studies.monte_carlo(scenario, runs=2, steps=10, controllers=("lf",))
    parallel = studies.monte_carlo(scenario, runs=2, steps=10, controllers=("lf",), workers=2)
    for a, b in zip(serial["per_run"], parallel["per_run"], strict=True):
        a["lf"].pop("step_time_ms"), b["lf"].pop("step_time_ms")  # wall-clock: differs
        assert a == b


def test_results_md_is_its_template_filled_from_its_numbers(tmp_path):
    """docs/results.md is the template (studies/results.md.in) filled from the stored
    numbers (docs/figures/results.json), byte for byte: the page says what the numbers say.
    Every ``{{name}}`` of the template has its field, every field is used, every claim of
    the table is one function."""
    import re
    import shutil
    from pathlib import Path

    from tubempc.studies import results

    docs = Path(__file__).resolve().parents[2] / "docs"
    (tmp_path / "figures").mkdir()
    shutil.copy(docs / "figures" / "results.json", tmp_path / "figures" / "results.json")
    assert studies.render_results_md(tmp_path) == (docs / "results.md").read_text()
    names = re.findall(r"\{\{(\w+)\}\}", results._template())
    assert sorted(set(names)) == sorted(results.FIELDS) and len(names) == len(set(names))
    data = __import__("json").loads((docs / "figures" / "results.json").read_text())
    rows = results.FIELDS["claims"](results._View(data, tmp_path)).splitlines()
    assert [r.split(" | ")[0] for r in rows] == [f"| {i}" for i in range(1, 10)]
    assert len(results.CLAIMS) == 9
