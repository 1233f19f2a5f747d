"""Tests of tubempc.systems and tubempc.feasibility: system files, the generic run, where the
MPC can start.

Oracles: the controller's own QP for the feasibility LP (a second formulation), the model's
matrices written out by hand, brute-force checks of the recorded states against X and U.
"""

from __future__ import annotations

import textwrap
import warnings

import numpy as np
import pytest

from tubempc.artefact import compute_design
from tubempc.errors import SystemFileError
from tubempc.feasibility import feasible_set, is_feasible
from tubempc.systems import (
    StartOutsideWarning,
    list_systems,
    load_system,
    simulate_system,
    system_controller,
)

# A system defined only in a file (no code): a damped oscillator whose stiffness is a
# scheduled parameter, tracked to the origin.
OSCILLATOR = """
[system]
name = "oscillator"
Ts = 0.1

[model]
A0 = [[1.0, 0.1], [-0.1, 0.98]]
A = [[[0.0, 0.0], [-0.05, 0.0]]]
B = [[0.0], [0.1]]

[parameters]
names = ["stiffness"]
lower = [0.0]
upper = [2.0]
preview = "schedule"
schedule = ["1 + sin(0.03 * k)"]

[weights]
Q = [1.0, 0.5]
R = [0.2]

[sets]
X = { lower = [-2.0, -2.0], upper = [2.0, 2.0] }
U = { A = [[1.0], [-1.0]], b = [1.5, 1.5] }
W = { lower = [-0.005, -0.005], upper = [0.005, 0.005] }

[controller]
N = 8

[simulation]
steps = 200
x0 = [1.0, -0.5]
"""


@pytest.fixture(scope="module")
def oscillator(tmp_path_factory):
    path = tmp_path_factory.mktemp("sys") / "oscillator.toml"
    path.write_text(OSCILLATOR)
    return load_system(path)


@pytest.fixture(scope="module")
def oscillator_design(oscillator):
    return compute_design(oscillator.design_problem())


def test_a_system_from_a_file_only_runs_200_steps_without_violation(oscillator, oscillator_design):
    run = simulate_system(oscillator, design=oscillator_design, seed=3)
    met = run.metrics()
    assert met["steps"] == 200 and run.feasible_start
    assert met["constraint_violations"] == {"state": 0, "input": 0, "any": 0}
    assert met["infeasible_steps"] == 0 and met["fallback_steps"] == 0
    assert set(run.qp_status) == {"solved"}
    # brute force, independently of metrics(): every state in X, every input in U
    assert np.all(np.abs(run.x[1:]) <= 2.0 + 1e-9)
    assert np.all(np.abs(run.u) <= 1.5 + 1e-9)
    # the plant is the file's model: replay the recorded inputs through A(theta) by hand
    k = 17
    th = 1 + np.sin(0.03 * k)
    A = np.array([[1.0, 0.1], [-0.1 - 0.05 * th, 0.98]])
    w = run.x[k + 1] - (A @ run.x[k] + np.array([0.0, 0.1]) * run.u[k, 0])
    assert np.all(np.abs(w) <= 0.005 + 1e-12)
    # repeatable for a seed
    again = simulate_system(oscillator, design=oscillator_design, seed=3)
    np.testing.assert_array_equal(again.x, run.x)


def test_the_design_sees_the_box_corners(oscillator):
    V = oscillator.vertices()
    assert V.shape == (2, 2, 2)
    np.testing.assert_allclose(V[:, 1, 0], [-0.1, -0.2])


@pytest.mark.parametrize("name", ["lpv2", "vehicle"])
def test_shipped_systems_load(name):
    S = load_system(name)
    assert name in list_systems()
    assert S.name == name and S.n >= 2


def test_lpv2_runs_clean_with_its_defaults():
    S = load_system("lpv2")
    run = simulate_system(S, seed=0)
    met = run.metrics()
    assert met["constraint_violations"]["any"] == 0 and met["infeasible_steps"] == 0


def test_start_outside_the_feasible_set_is_warned(oscillator, oscillator_design):
    import dataclasses

    far = dataclasses.replace(oscillator, x0=np.array([1.9, 1.9]))
    with pytest.warns(StartOutsideWarning, match="outside the feasible set"):
        run = simulate_system(far, design=oscillator_design, steps=5)
    assert not run.feasible_start and run.status[0] != "ok"


def test_feasibility_lp_agrees_with_the_qp(oscillator, oscillator_design, rng):
    # Second formulation: the controller's own QP (PIQP) solves or fails on the same step.
    ctrl = system_controller(oscillator, oscillator_design)
    N = oscillator.horizon
    A = oscillator.A(oscillator.theta_preview(0, oscillator.schedule.at(0)))
    hu = np.tile(oscillator.U.b, (N, 1))
    agree = 0
    for x in rng.uniform(-2.5, 2.5, size=(60, 2)):
        lp = is_feasible(ctrl, x, A, hu)
        hx, huu, hf = ctrl.tightened(A, hu)
        qp = ctrl.qp.solve(x, A, hx, huu, hf)
        agree += lp == qp.ok
    assert agree == 60
    F = feasible_set(ctrl, A, hu, n_directions=32)
    # inner points are feasible, points beyond the outer polytope are not
    assert all(is_feasible(ctrl, p * (1 - 1e-7), A, hu) for p in F.inner)
    beyond = F.inner + 1e-3 * F.directions
    assert not any(is_feasible(ctrl, p, A, hu) for p in beyond)
    assert np.all(F.outer.contains(F.inner, tol=1e-7))


def test_module_function_gives_the_same_system(oscillator, tmp_path, monkeypatch):
    import tomllib

    (tmp_path / "mysys.py").write_text(
        "import tomllib\n"
        f"DOC = tomllib.loads('''{OSCILLATOR}''')\n"
        "def make():\n    return DOC\n"
        "def broken():\n    raise RuntimeError('no model today')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    S = load_system("mysys:make")
    assert S.design_problem().problem_hash() == oscillator.design_problem().problem_hash()
    with pytest.raises(SystemFileError, match="no model today"):
        load_system("mysys:broken")
    with pytest.raises(SystemFileError, match="has no function"):
        load_system("mysys:nothing")
    with pytest.raises(SystemFileError, match="expected module:function"):
        load_system(":make")
    (tmp_path / "badsys.py").write_text("raise RuntimeError('broken at import')\n")
    with pytest.raises(SystemFileError, match="broken at import"):
        load_system("badsys:make")
    assert tomllib  # the module's own import


def _edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


@pytest.mark.parametrize(
    "old, new, field, match",
    [
        ("Ts = 0.1", "Ts = -0.1", "system.Ts", "> 0"),
        ("Ts = 0.1", "", "system.Ts", "missing"),
        ("B = [[0.0], [0.1]]", "B = [[0.0], [0.1], [1.0]]", "model.A0", "expected shape"),
        ("A = [[[0.0, 0.0], [-0.05, 0.0]]]", "A = [[[0.0, 0.0]]]", "model.A[0]", "shape"),
        ('schedule = ["1 + sin(0.03 * k)"]', 'schedule = ["1 + sin(0.03 * q)"]',
         "parameters.schedule[0]", "fails at k = 0"),
        ('schedule = ["1 + sin(0.03 * k)"]', 'schedule = ["3 + sin(k)"]',
         "parameters.schedule", "leaves its range"),
        ('schedule = ["1 + sin(0.03 * k)"]', 'schedule = ["__import__(\'os\')"]',
         "parameters.schedule[0]", "not defined"),
        ("upper = [2.0]", "upper = [-1.0]", "parameters.upper", "upper"),
        ('preview = "schedule"', 'preview = "guess"', "parameters.preview", "one of"),
        ("Q = [1.0, 0.5]", "Q = [1.0, -0.5]", "weights.Q", "semidefinite"),
        ("R = [0.2]", "R = [0.0]", "weights.R", "positive definite"),
        ("X = { lower = [-2.0, -2.0], upper = [2.0, 2.0] }",
         "X = { lower = [-2.0, -2.0], upper = [2.0] }", "sets.X.upper", "list of 2"),
        ("X = { lower = [-2.0, -2.0], upper = [2.0, 2.0] }",
         "X = { lower = [1.0, 1.0], upper = [2.0, 2.0] }", "sets.X", "origin"),
        ("U = { A = [[1.0], [-1.0]], b = [1.5, 1.5] }",
         "U = { A = [[1.0]], b = [1.5] }", "sets.U", "unbounded"),
        ("W = { lower", "W = { low", "sets.W", "expected keys"),
        ("N = 8", "N = 0", "controller.N", "must be in"),
        ("x0 = [1.0, -0.5]", "x0 = [1.0]", "simulation.x0", "list of 2"),
        ("[controller]", "[controler]", "controler", "unknown section"),
        ("N = 8", "N = 8\nhorizon = 3", "controller.horizon", "unknown key"),
        ("[sets]", "[sets]\n", None, None),
        ("[controller]", "[design]\nverify_tol = 2\n[controller]", "design.verify_tol", "(0, 1)"),
        ("[controller]", '[design]\nsolver = " "\n[controller]', "design.solver", "cvxpy"),
        ("Q = [1.0, 0.5]", "Q = [1e308, 1e308]", "weights.Q", "too large"),
        ("X = { lower = [-2.0, -2.0], upper = [2.0, 2.0] }",
         "X = { lower = [0.0, -2.0], upper = [2.0, 2.0] }", "sets.X", "interior"),
        ('preview = "schedule"', 'preview = "schedule"\ncolumns = ["a"]', "parameters.columns",
         "only used with parameters.csv"),
    ],
)
def test_bad_system_files_name_the_field(tmp_path, old, new, field, match):
    text = _edit(OSCILLATOR, old, new)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    if field is None:  # the control case: the edit changes nothing that matters
        assert load_system(path).name == "oscillator"
        return
    with pytest.raises(SystemFileError, match=match) as info:
        load_system(path)
    assert info.value.field == field


def test_missing_and_malformed_files_say_so(tmp_path):
    with pytest.raises(SystemFileError, match="not found"):
        load_system(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[system\nname = 1")
    with pytest.raises(SystemFileError, match="invalid TOML"):
        load_system(bad)
    with pytest.raises(SystemFileError, match="unknown system 'nope'"):
        load_system("nope")


def test_csv_schedule_and_reference(tmp_path):
    k = np.arange(260)
    th = 1 + 0.5 * np.sin(0.02 * k)
    (tmp_path / "theta.csv").write_text(
        "k,stiffness\n" + "\n".join(f"{i},{float(v)!r}" for i, v in zip(k, th)) + "\n"
    )
    # a constant reference: the equilibrium x = 0, u = 0 shifted is not one; use x_ref = 0
    text = _edit(OSCILLATOR, 'schedule = ["1 + sin(0.03 * k)"]',
                 'csv = "theta.csv"\ncolumns = ["stiffness"]')
    text += '\n[reference]\nx = [0.0, 0.0]\nu = [0.0]\n'
    path = tmp_path / "csv.toml"
    path.write_text(text)
    S = load_system(path)
    np.testing.assert_array_equal(S.schedule.at(k), th[:, None])
    # a reference that the nominal system cannot follow is refused, naming the step
    bad = text.replace("x = [0.0, 0.0]", "x = [\"0.1 * k\", 0.0]")
    path.write_text(bad)
    with pytest.raises(SystemFileError, match=r"not a trajectory of the nominal system") as info:
        load_system(path)
    assert info.value.field == "reference"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the file's start is feasible: no warning
        path.write_text(text)
        run = simulate_system(load_system(path), steps=20)
    assert run.metrics()["constraint_violations"]["any"] == 0


def test_explicit_vertices(tmp_path):
    text = textwrap.dedent(
        """
        [system]
        Ts = 0.1
        [model]
        vertices = [[[1.0, 0.1], [0.0, 0.99]], [[1.0, 0.1], [0.0, 0.9]]]
        B = [[0.0], [0.1]]
        [parameters]
        names = ["w_slow", "w_fast"]
        schedule = ["0.5 + 0.5 * sin(0.1 * k)", "0.5 - 0.5 * sin(0.1 * k)"]
        [weights]
        Q = [1.0, 1.0]
        R = [1.0]
        [sets]
        X = { lower = [-3.0, -3.0], upper = [3.0, 3.0] }
        U = { lower = [-2.0], upper = [2.0] }
        W = { lower = [-0.01, -0.01], upper = [0.01, 0.01] }
        [simulation]
        steps = 30
        x0 = [1.0, 0.0]
        """
    )
    path = tmp_path / "v.toml"
    path.write_text(text)
    S = load_system(path)
    np.testing.assert_allclose(S.A([0.25, 0.75])[1, 1], 0.25 * 0.99 + 0.75 * 0.9)
    assert simulate_system(S).metrics()["constraint_violations"]["any"] == 0
    path.write_text(text.replace('"0.5 - 0.5 * sin(0.1 * k)"', '"0.2"'))
    with pytest.raises(SystemFileError, match="sum to 1"):
        load_system(path)


def test_lpv2_tightened_sets_match_the_peer_for_a_frozen_theta():
    # Peer: ampyc's disturbance reachable sets (compute_drs) and Pontryagin differences, for the
    # time-invariant system at theta = 5 with our gain (23); its support values in the rows of
    # X against our exact offsets (26).
    from tubempc.bench.peers import _ampyc

    peer = _ampyc()
    assert peer is not None, "ampyc is installed by scripts/setup"
    Poly, compute_drs, support = peer
    S = load_system("lpv2")
    design = compute_design(S.design_problem())
    N = 6
    ctrl = system_controller(S, design, N)
    A = S.A(np.array([5.0]))
    A_seq = np.stack([A] * N)
    hu = np.tile(S.U.b, (N, 1))
    hx, _, _ = ctrl.tightened(A_seq, hu)
    K = ctrl._L @ A
    W = Poly(A=S.W.A, b=S.W.b.reshape(-1, 1))
    F = compute_drs(A + S.B @ K, W, N)
    for i in range(1, N + 1):
        h_peer = np.array([float(np.ravel(support(F[i], d.reshape(-1, 1)))[0]) for d in S.X.A])
        np.testing.assert_allclose(S.X.b - hx[i], h_peer, atol=1e-8)
        # the peer's own Pontryagin difference X ⊖ F_i has the same box
        D = Poly(A=S.X.A, b=S.X.b.reshape(-1, 1)) - F[i]
        lo_hi = np.array([float(np.ravel(support(D, d.reshape(-1, 1)))[0]) for d in S.X.A])
        np.testing.assert_allclose(lo_hi, hx[i], atol=1e-8)


def test_a_longer_run_evaluates_the_schedule_over_all_of_it(oscillator, oscillator_design):
    # the file says 200 steps; a 400-step run must not hold theta at its 209th value
    run = simulate_system(oscillator, design=oscillator_design, steps=400, horizon=4)
    k = np.arange(400)
    np.testing.assert_allclose(run.theta[:, 0], 1 + np.sin(0.03 * k), atol=1e-12)
    assert run.horizon == 4 and run.x.shape == (401, 2)
    with pytest.raises(SystemFileError, match="controller.N"):
        simulate_system(oscillator, design=oscillator_design, horizon=0, steps=3)
