"""Scenario files: loading, validation of every field, hashing, builders."""

import json
import math

import numpy as np
import pytest

from tubempc.errors import ScenarioError
from tubempc.robot.trajectories import V_MAX, V_MIN
from tubempc.scenario import (
    Scenario,
    build_reference,
    build_slip,
    list_scenarios,
    load_scenario,
    scenario_from_dict,
    scenario_hash,
)


def test_shipped_scenarios():
    assert {"challenging", "agriculture", "smoke"} <= set(list_scenarios())
    ch = load_scenario("challenging")
    assert ch.controller.N == 3 and ch.slip.mean == 0.16 and ch.trajectory.kind == "challenging"
    ag = load_scenario("agriculture")
    assert ag.controller.N == 5 and ag.slip.mean == 0.10 and ag.trajectory.kind == "agriculture"
    smoke = load_scenario("smoke")
    assert len(build_reference(smoke)) == 20


def test_defaults_are_the_papers_table():
    s = scenario_from_dict({})
    assert (s.robot.b, s.robot.Ts, s.robot.v_track_max) == (0.5, 0.35, 2.0)
    assert s.sets.W == pytest.approx((0.0035, 0.0035, math.radians(0.25)))
    assert s.sets.E == pytest.approx((0.5, 0.5, math.radians(20.0)))
    assert s.sets.gamma == (0.1, 1.4) and s.sets.slip_nominal == 0.1
    assert s.controller.Q == (1.0, 1.0, 0.0001) and s.controller.R == (1.0, 1.0)
    assert s.controller.Phi == (1.0, 1.0, 0.0001) and s.controller.Lambda == (1.0, 1.0)
    assert (s.lf.beta, s.lf.xi) == (1.0, 0.6)
    assert s.initial_pose == (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(s.controller.matrices()["Q"], np.diag([1, 1, 1e-4]))
    # the shipped challenging file spells out the same defaults
    ch = load_scenario("challenging")
    assert ch.robot == s.robot and ch.sets == s.sets and ch.lf == s.lf


def test_degrees_in_file_radians_inside(tmp_path):
    p = tmp_path / "deg.toml"
    p.write_text("[sets]\nE = [0.4, 0.4, 30]\n[initial]\npose = [1.0, 2.0, 90]\n")
    s = load_scenario(p)
    assert s.name == "deg"
    assert s.sets.E[2] == pytest.approx(math.pi / 6)
    assert s.initial_pose[2] == pytest.approx(math.pi / 2)
    assert s.to_dict()["initial"]["pose"] == [1.0, 2.0, 90.0]


@pytest.mark.parametrize("name", ["challenging", "agriculture", "smoke"])
def test_to_dict_round_trip_and_hash(name):
    s = load_scenario(name)
    d = s.to_dict()
    json.dumps(d)  # JSON-able
    back = scenario_from_dict(json.loads(json.dumps(d)))
    assert back == s
    assert scenario_hash(back) == scenario_hash(s) == s.content_hash
    assert len(scenario_hash(s)) == 64


def test_hash_changes_with_content():
    a = scenario_from_dict({})
    b = scenario_from_dict({"controller": {"N": 4}})
    assert scenario_hash(a) != scenario_hash(b)


BAD = [
    ({"bogus": {}}, "bogus"),
    ({"robot": 3}, "robot"),
    ({"scenario": {"nam": "x"}}, "scenario.nam"),
    ({"scenario": {"name": ""}}, "scenario.name"),
    ({"scenario": {"name": 3}}, "scenario.name"),
    ({"scenario": {"seed": -1}}, "scenario.seed"),
    ({"scenario": {"seed": 1.5}}, "scenario.seed"),
    ({"scenario": {"seed": True}}, "scenario.seed"),
    ({"scenario": {"description": []}}, "scenario.description"),
    ({"trajectory": {"kind": "spiral"}}, "trajectory.kind"),
    ({"trajectory": {"kind": "csv"}}, "trajectory.csv"),
    ({"trajectory": {"csv": "a.csv"}}, "trajectory.csv"),
    ({"trajectory": {"speed": 1.5}}, "trajectory.speed"),
    ({"trajectory": {"speed": "fast"}}, "trajectory.speed"),
    ({"trajectory": {"steps": 0}}, "trajectory.steps"),
    ({"trajectory": {"distance_m": -5.0}}, "trajectory.distance_m"),
    ({"trajectory": {"extra": 1}}, "trajectory.extra"),
    ({"robot": {"b": 0.0}}, "robot.b"),
    ({"robot": {"b": "wide"}}, "robot.b"),
    ({"robot": {"Ts": float("nan")}}, "robot.Ts"),
    ({"robot": {"Ts": float("inf")}}, "robot.Ts"),
    ({"robot": {"v_track_max": -2.0}}, "robot.v_track_max"),
    ({"robot": {"substeps": 0}}, "robot.substeps"),
    ({"robot": {"substeps": 2.0}}, "robot.substeps"),
    ({"controller": {"N": 0}}, "controller.N"),
    ({"controller": {"N": 3.0}}, "controller.N"),
    ({"controller": {"Q": [1.0, 1.0]}}, "controller.Q"),
    ({"controller": {"Q": [1.0, -1.0, 0.0]}}, "controller.Q"),
    ({"controller": {"R": [1.0, 0.0]}}, "controller.R"),
    ({"controller": {"Phi": [1.0, 1.0, "a"]}}, "controller.Phi"),
    ({"controller": {"Lambda": 1.0}}, "controller.Lambda"),
    ({"sets": {"W": [0.0, 0.0035, 0.25]}}, "sets.W"),
    ({"sets": {"W": [0.6, 0.0035, 0.25]}}, "sets.W"),
    ({"sets": {"E": [0.5, 0.5, 90.0]}}, "sets.E"),
    ({"sets": {"E": [0.5, -0.5, 20.0]}}, "sets.E"),
    ({"sets": {"gamma": [1.4, 0.1]}}, "sets.gamma"),
    ({"sets": {"gamma": [0.1, 2.5]}}, "sets.gamma"),
    ({"sets": {"gamma": [0.0, 1.4]}}, "sets.gamma"),
    ({"sets": {"slip_nominal": 1.0}}, "sets.slip_nominal"),
    ({"sets": {"design_slip_range": [0.3, 0.2]}}, "sets.design_slip_range"),
    ({"sets": {"design_slip_range": [0.0, 1.0]}}, "sets.design_slip_range"),
    ({"slip": {"kind": "icy"}}, "slip.kind"),
    ({"slip": {"mean": 0.5}}, "slip.mean"),
    ({"slip": {"mean": 0.33, "spread": 0.05}}, "slip.spread"),
    ({"slip": {"spread": -0.01}}, "slip.spread"),
    ({"slip": {"measurement_noise_std": -0.1}}, "slip.measurement_noise_std"),
    ({"slip": {"n_jumps": 3}}, "slip.n_jumps"),
    ({"slip": {"kind": "abrupt", "n_jumps": -1}}, "slip.n_jumps"),
    ({"noise": {"state_std": [0.001, 0.001]}}, "noise.state_std"),
    ({"noise": {"state_std": [0.001, -0.001, 0.05]}}, "noise.state_std"),
    ({"lf": {"beta": 0.0}}, "lf.beta"),
    ({"lf": {"xi": False}}, "lf.xi"),
    ({"lf": {"gamma": 1.0}}, "lf.gamma"),
    ({"initial": {"pose": [0.0, 0.0]}}, "initial.pose"),
    ({"initial": {"pose": [0.0, 0.0, float("nan")]}}, "initial.pose"),
]


@pytest.mark.parametrize("data, field", BAD, ids=[f for _, f in BAD])
def test_validation_names_the_field(data, field):
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert info.value.field == field
    assert str(info.value).startswith(field)


def test_load_errors(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("no_such_scenario")
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nb = 1")
    with pytest.raises(ScenarioError, match="invalid TOML"):
        load_scenario(bad)
    typo = tmp_path / "typo.toml"
    typo.write_text("[robot]\nTS = 0.3\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(typo))
    assert info.value.field == "robot.TS"


def test_csv_scenario_relative_path(tmp_path):
    (tmp_path / "wp.csv").write_text("x,y\n0,0\n5,0\n5,5\n")
    p = tmp_path / "field.toml"
    p.write_text('[trajectory]\nkind = "csv"\ncsv = "wp.csv"\nspeed = 0.7\n')
    s = load_scenario(p)
    ref = build_reference(s)
    assert ref.v_r.min() >= V_MIN and ref.v_r.max() <= V_MAX
    (tmp_path / "wp.csv").write_text("x,q\n0,0\n")
    with pytest.raises(ScenarioError) as info:
        build_reference(s)
    assert info.value.field == "trajectory.csv" and "'y'" in str(info.value)


def test_builders_are_deterministic():
    s = load_scenario("challenging")
    r1, r2 = build_reference(s), build_reference(s)
    np.testing.assert_array_equal(r1.pose, r2.pose)
    assert abs(r1.total_distance_m - 70.0) < 1.0
    slip = build_slip(s)
    assert len(slip) == len(r1)
    np.testing.assert_array_equal(slip.i_R, build_slip(s).i_R)
    assert slip.mean == pytest.approx(0.16)
    ag = load_scenario("agriculture")
    assert abs(build_reference(ag).total_distance_m - 160.0) < 2.0
    assert build_slip(ag).mean == pytest.approx(0.10)


@pytest.mark.parametrize("kind", ["smooth", "abrupt", "constant"])
def test_slip_kinds(kind):
    s = scenario_from_dict({"slip": {"kind": kind, "mean": 0.12}, "trajectory": {"steps": 50}})
    prof = build_slip(s)
    assert len(prof) == 50 and prof.mean == pytest.approx(0.12)


def test_steps_longer_than_reference():
    s = scenario_from_dict({"trajectory": {"steps": 10_000}})
    with pytest.raises(ScenarioError) as info:
        build_reference(s)
    assert info.value.field == "trajectory.steps"


def test_scenario_is_frozen():
    s = Scenario()
    with pytest.raises(AttributeError):
        s.seed = 3
