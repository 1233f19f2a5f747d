"""Any system judged as the paper judges the robot: the online tube MPC beside the offline
tube MPC, the linear feedback and the nominal MPC (``compare --system``, ``simulate --system
--controller``), checked against what each controller is by construction."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tubempc.artefact import cached_design
from tubempc.controllers import system as sysctl
from tubempc.controllers.system import SYSTEM_CONTROLLERS, SystemObservation, system_controller
from tubempc.errors import DesignError
from tubempc.kinds.system.compare import compare_system, format_comparison
from tubempc.systems import load_system, simulate_system
from tubempc.tube import offline_error_bound

STEPS = 60


@pytest.fixture(scope="module")
def vehicle():
    S = load_system("vehicle").for_run(steps=STEPS)
    design, _ = cached_design(S.design_problem())
    return S, design


@pytest.mark.filterwarnings("ignore::tubempc.feasibility.StartOutsideWarning")
def test_every_controller_of_a_system_runs_and_names_itself(vehicle):
    S, design = vehicle
    for name in SYSTEM_CONTROLLERS:
        run = simulate_system(S, design=design, controller=name, seed=1)
        assert run.metrics()["controller"] == name and run.u.shape == (STEPS, S.m)
        assert np.all(np.isfinite(run.x))
    with pytest.raises(ValueError, match="online, offline, lf, nominal"):
        system_controller("mpc", S, design)


def test_the_nominal_mpc_tightens_nothing(vehicle):
    """No tube: the QP's state, input and terminal constraints are X, U and Omega as they are."""
    S, design = vehicle
    core = system_controller("nominal", S, design).core
    N = core.N
    np.testing.assert_array_equal(core._hx, np.tile(design.problem.X.b, (len(core._hx), 1)))
    assert len(core._hx) in (N, N + 1)
    np.testing.assert_array_equal(core._du, np.zeros_like(core._du))
    np.testing.assert_array_equal(core._hf, design.Omega.b)


def test_the_offline_tube_is_self_consistent_over_its_box(vehicle):
    """The box S of the variation set holds every reachable set of the offline tube built over
    it (the fixed point), and S lies inside X's box."""
    S, design = vehicle
    ctrl = system_controller("offline", S, design)
    half = ctrl.bound_half
    tube = ctrl.core.tube
    n = S.n
    eye = np.vstack([np.eye(n), -np.eye(n)])
    reach = np.max([tube.support(i, eye) for i in range(tube.horizon + 1)], axis=0)
    assert np.all(np.maximum(reach[:n], reach[n:]) <= half * (1 + 1e-9) + 1e-15)
    V = design.problem.X.vertices()
    assert np.all(half <= np.minimum(-V.min(axis=0), V.max(axis=0)))
    # the same gain everywhere: K = L A_c, with L = -(R + B'PB)^-1 B'P (23) written out
    p = design.problem
    L = -np.linalg.inv(p.R + p.B.T @ design.P @ p.B) @ p.B.T @ design.P
    np.testing.assert_allclose(tube.K[0], L @ p.A_vertices.mean(axis=0), atol=1e-12)


def test_no_self_consistent_box_means_no_offline_tube():
    """A box the iteration must leave (a limit inside the disturbance itself)."""
    S = load_system("lpv2")
    design, _ = cached_design(S.design_problem())
    p = design.problem
    L = -np.linalg.inv(p.R + p.B.T @ design.P @ p.B) @ p.B.T @ design.P
    K = L @ p.A_vertices.mean(axis=0)
    start = np.array([0.01, 0.01])
    half, ok = offline_error_bound(p.A_vertices, p.B, K, p.W, S.horizon, start, start / 2)
    assert not ok and np.array_equal(half, start / 2)


def test_the_linear_feedback_is_the_gain_of_23_alone(vehicle):
    S, design = vehicle
    lf = system_controller("lf", S, design)
    p = design.problem
    rng = np.random.default_rng(3)
    for k in (0, 7, 30):
        x = rng.uniform(-0.1, 0.1, S.n)
        theta = S.schedule.at(k)
        ans = lf.step(SystemObservation(k=k, x=x, theta=theta))
        A = S.A(theta[None])[0]
        K = -np.linalg.solve(p.R + p.B.T @ design.P @ p.B, p.B.T @ design.P @ A)
        x_ref, u_ref = S.reference(k)
        np.testing.assert_allclose(ans.u, u_ref + K @ (x - x_ref), atol=1e-12)


def test_compare_a_system_writes_the_paper_s_comparison(vehicle, tmp_path):
    S, design = vehicle
    out = compare_system(S, tmp_path, runs=2, design=design, feasible_samples=40)
    c = out["controllers"]
    assert set(c) == set(SYSTEM_CONTROLLERS) and out["seeds"] == [0, 1]
    # the tube MPCs keep X and U; the linear feedback, which handles no constraint, does not
    for name in ("online", "offline", "nominal"):
        assert c[name]["constraint_violations"]["any"] == 0, name
    assert c["lf"]["constraint_violations"]["any"] > 0 and c["lf"]["feasible_share_of_X"] is None
    # the same points of X: the online MPC's tightened constraints are within the nominal's,
    # so where it is feasible the nominal MPC is too
    assert c["online"]["feasible_share_of_X"] <= c["nominal"]["feasible_share_of_X"]
    assert 0 < c["online"]["feasible_share_of_X"] <= 1
    md = (tmp_path / "metrics.md").read_text()
    assert md.count("\n| ") >= 5 and "| lf |" in md
    assert json.loads((tmp_path / "metrics.json").read_text())["system"] == "vehicle"
    assert (tmp_path / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_comparator_that_cannot_be_built_says_why(vehicle, monkeypatch):
    S, design = vehicle

    def no_box(Av, B, K, W, N, start, limit, max_iter=100):
        return limit, False

    monkeypatch.setattr(sysctl, "offline_error_bound", no_box)
    with pytest.raises(DesignError, match="offline tube MPC cannot be built"):
        system_controller("offline", S, design)
    out = compare_system(S, None, runs=1, design=design, controllers=("online", "offline"),
                         feasible_samples=5)  # fmt: skip
    assert "cannot be built" in out["controllers"]["offline"]["error"]
    assert "cannot be built" in format_comparison(out)


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_simulate_and_compare_a_system_from_the_command_line(tmp_path):
    base = [sys.executable, "-m", "services"]
    proc = subprocess.run([*base, "simulate", "--system", "lpv2", "--controller", "nominal",
                           "--steps", "30", "--json"], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["controller"] == "nominal"
    robot = subprocess.run([*base, "simulate", "--controller", "nominal"], capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    assert robot.returncode == 1 and "a system's" in robot.stderr
    proc = subprocess.run([*base, "compare", "--system", "lpv2", "--steps", "30", "--out",
                           str(tmp_path), "--json"], capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert set(json.loads(proc.stdout)["controllers"]) == set(SYSTEM_CONTROLLERS)


def test_constraints_are_labelled_as_a_person_writes_them():
    from tubempc.kinds.system.paper_figures import constraint_labels

    A = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, -0.5], [0, 2]], float)
    b = np.array([3, 3, 5, 1, 1, 4], float)
    assert constraint_labels(A, b) == [
        ([0, 1], "|x1| ≤ 3"), ([2], "x2 ≤ 5"), ([3], "x2 ≥ -1"), ([4], "x1 - 0.5 x2 ≤ 1"),
        ([5], "x2 ≤ 2"),
    ]  # fmt: skip


def test_the_tube_s_share_of_x_along_each_axis():
    from tubempc.kinds.system.paper_figures import _tightened_bounds
    from tubempc.sets import Polytope

    X = Polytope.from_box([-3.0, -5.0], [3.0, 5.0])
    tight = np.zeros((2, len(X.b)))
    rows = {tuple(a): r for r, a in enumerate(X.A)}
    tight[:, rows[(1.0, 0.0)]] = [1.0, 0.5]  # x1 <= 3 tightened by 1, then 0.5
    tight[:, rows[(0.0, -1.0)]] = [2.0, 2.0]  # x2 >= -5 by 2
    lo, hi = _tightened_bounds(X, tight)
    np.testing.assert_allclose(hi, [[2.0, 5.0], [2.5, 5.0]])
    np.testing.assert_allclose(lo, [[-3.0, -3.0], [-3.0, -3.0]])


def test_the_feasible_set_s_projection_is_the_exact_one():
    """The sets figure draws the nominal MPC's feasible set of any system as the projection of
    its lifted constraints on a plane of states; for a 2-state system that is the feasible set
    itself (tubempc.feasibility.feasible_set, from the exact supporting lines): the same
    support in every direction."""
    from tubempc.feasibility import feasible_set, nominal_constraints
    from tubempc.kinds.system.paper_figures import projection_points, state_planes

    assert state_planes(2) == [(0, 1)] and state_planes(4) == [(0, 1), (2, 3)]
    assert state_planes(3) == [(0, 1), (1, 2)] and len(state_planes(7)) == 3
    S = load_system("lpv2")
    design, _ = cached_design(S.design_problem())
    ctrl = system_controller("online", S, design).core
    A_seq = S.A(S.theta_preview(0, S.schedule.at(0)))
    hu = np.tile(S.U.b, (S.horizon, 1))
    Gx, Gg, h = nominal_constraints(ctrl, A_seq, hu)
    proj = projection_points(np.hstack([Gx, Gg]), h, (0, 1), 72)
    exact = feasible_set(ctrl, A_seq, hu, n_directions=72).inner
    for a in np.linspace(0, 2 * np.pi, 17):
        d = np.array([np.cos(a), np.sin(a)])
        assert np.max(proj @ d) == pytest.approx(np.max(exact @ d), rel=1e-6, abs=1e-7)


def test_a_system_s_plots_are_named_after_its_states():
    from tubempc.kinds.system.foxglove import SystemPlots, identifiers
    from tubempc.wire import messages as m

    assert identifiers(["e_y", "2nd", "a b", "a b"]) == ["e_y", "_2nd", "a_b", "a_b_2"]
    V = load_system("vehicle")
    plots = SystemPlots(V)
    st = m.SystemState(robot="a0", seq=0, stamp_ns=1, k=3, t=0.06,
                       x=np.array([0.1, 0.0, 0.02, -0.1]), theta=np.array([0.05]))  # fmt: skip
    [out] = plots.convert(st, 7)
    obj = json.loads(out.message)
    assert out.topic == "/foxglove/a0/states" and out.is_json and out.log_time_ns == 7
    assert set(obj["x"]) == {"e_y", "de_y", "e_psi", "de_psi"}
    assert obj["theta"] == {"inv_speed": 0.05} and obj["dx"]["e_y"] == pytest.approx(0.1)
    import jsonschema

    jsonschema.validate(obj, json.loads(out.json_schema))
    assert (out.topic, out.schema, out.json_schema) in plots.channels("a0")


def test_tightened_volumes_are_exact_for_a_box(tmp_path):
    """lpv2's X is a box: X ⊖ R_N is the box shrunk by what the tube takes from each face, so
    its share of X is the product of the shrunk widths over the product of the widths."""
    from tubempc.kinds.system.compare import tightened_volumes

    S = load_system("lpv2").for_run(steps=20)
    design, _ = cached_design(S.design_problem())
    run = simulate_system(S, design=design, seed=0)
    out = tightened_volumes({"online": run})
    A, b = S.X.A, S.X.b
    shares = []
    for t in run.tightening:
        w = []
        for i in range(S.n):
            up = [r for r in range(len(b)) if A[r, i] > 0.5][0]
            lo = [r for r in range(len(b)) if A[r, i] < -0.5][0]
            w.append((b[up] - t[up] + b[lo] - t[lo]) / (b[up] + b[lo]))
        shares.append(np.prod(w))
    got = out["share_of_X"]["online"]
    assert got["median"] == pytest.approx(np.median(shares), rel=1e-9)
    assert got["min"] == pytest.approx(min(shares), rel=1e-9) and 0 < got["min"] < 1
    assert out["X_volume"] == pytest.approx(60.0)


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_the_horizon_sweep_and_the_results_page(tmp_path, monkeypatch):
    from tubempc.kinds.system.compare import format_sweep, horizon_sweep

    S = load_system("lpv2")
    sweep = horizon_sweep(S, (2, 5), steps=20)
    assert [(r["controller"], r["N"]) for r in sweep["rows"]] == [
        ("online", 2), ("offline", 2), ("online", 5), ("offline", 5)]
    assert all(isinstance(r["feasible"], bool) for r in sweep["rows"])
    assert format_sweep(sweep).count("\n") == 5
    proc = subprocess.run([sys.executable, "-m", "services", "results", "--system", "lpv2",
                           "--quick", "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    page = (tmp_path / "results.md").read_text()
    assert "## Horizons" in page and "| online | 20 |" in page and "compare.png" in page
    assert (tmp_path / "compare.png").exists()
    assert json.loads((tmp_path / "results.json").read_text())["horizon_sweep"]["rows"]
    # a comparator that cannot be built at a horizon says so in its row
    monkeypatch.setattr(sysctl, "offline_error_bound", lambda *a, **k: (a[6], False))
    rows = horizon_sweep(S, (3,), steps=10)["rows"]
    assert "cannot be built" in rows[1]["error"] and "cannot be built" in format_sweep(
        {"rows": rows})


OSCILLATOR = """
# a 3-state system of the tests' own: a damped oscillator and an integrator, the damping
# measured and varying
[system]
name = "oscillator3"
Ts = 0.05
states = ["p", "v", "i"]
inputs = ["f", "g"]
[model]
A0 = [[1.0, 0.05, 0.0], [-0.05, 1.0, 0.0], [0.05, 0.0, 1.0]]
A = [[[0.0, 0.0, 0.0], [0.0, -0.05, 0.0], [0.0, 0.0, 0.0]]]
B = [[0.0, 0.0], [0.05, 0.0], [0.0, 0.05]]
[parameters]
names = ["damping"]
lower = [0.2]
upper = [1.0]
schedule = ["0.6 + 0.4 * sin(0.02 * k)"]
[weights]
Q = [1.0, 1.0, 1.0]
R = [0.1, 0.1]
[sets]
X = { lower = [-2.0, -2.0, -2.0], upper = [2.0, 2.0, 2.0] }
U = { lower = [-3.0, -3.0], upper = [3.0, 3.0] }
W = { lower = [-0.005, -0.005, -0.005], upper = [0.005, 0.005, 0.005] }
[controller]
N = 8
[simulation]
steps = 80
x0 = [1.0, 0.0, 0.5]
"""


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lpv2", "vehicle", "oscillator3"])
def test_a_hundred_seeded_runs_the_online_tube_keeps_every_constraint(name, tmp_path):
    """compare --system over 100 seeded runs of each shipped system and of one of the tests'
    own: the four controllers side by side, the online tube MPC with no violation; the
    others' violations, if any, counted."""
    if name == "oscillator3":
        (tmp_path / "osc.toml").write_text(OSCILLATOR)
        name = str(tmp_path / "osc.toml")
    system = load_system(name)
    out = compare_system(system, tmp_path / "cmp", runs=100, steps=min(system.steps, 80),
                         feasible_samples=20)  # fmt: skip
    c = out["controllers"]
    assert set(c) == set(SYSTEM_CONTROLLERS) and len(out["seeds"]) == 100
    assert c["online"]["constraint_violations"]["any"] == 0
    for k in SYSTEM_CONTROLLERS:
        if "error" not in c[k]:
            assert c[k]["constraint_violations"]["any"] >= 0  # counted, whatever it is
            assert f"| {k} |" in (tmp_path / "cmp" / "metrics.md").read_text()


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_every_legend_entry_of_a_system_s_figures_is_visible(monkeypatch, tmp_path):
    """Reads the artists of every figure of a 3-state and a 4-state system: each labelled
    curve is drawn (visible, not transparent) and no two labelled curves of one axes are the
    same line (one hidden under the other, as the symmetric rows of X were)."""
    from tubempc.kinds.system import paper_figures as sf

    figures = []
    monkeypatch.setattr(sf, "save_png", lambda fig, path, dpi: figures.append(fig) or path)
    (tmp_path / "osc.toml").write_text(OSCILLATOR)
    for name in ("vehicle", str(tmp_path / "osc.toml")):
        S = load_system(name).for_run(steps=40)
        design, _ = cached_design(S.design_problem())
        runs = {c: simulate_system(S, design=design, controller=c) for c in ("online", "lf")}
        sf.plot_system_run(runs["online"], design, tmp_path / "figs")
        sf.plot_comparison(runs, tmp_path / "figs" / "compare.png")
    assert len(figures) >= 10
    checked = 0
    for fig in figures:
        for ax in fig.axes:
            leg = ax.get_legend()
            if leg is None:
                continue
            labelled = [a for a in ax.get_lines() if not a.get_label().startswith("_")]
            for a in labelled:
                assert a.get_visible() and (a.get_alpha() is None or a.get_alpha() > 0)
            seen = set()
            for a in labelled:
                key = (tuple(np.round(a.get_xdata(), 12)), tuple(np.round(a.get_ydata(), 12)))
                assert key not in seen, f"{a.get_label()} hides another curve"
                seen.add(key)
            checked += len(labelled)
            texts = [t.get_text() for t in leg.get_texts()]
            assert all(texts) and not any("row" in t or "robot" in t for t in texts), texts
    assert checked > 10
