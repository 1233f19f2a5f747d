"""The control law (5) closed around the error system (32): constraints hold, QP stays feasible."""

import numpy as np
import pytest

from tubempc.artefact import DesignProblem, compute_design
from tubempc.robot.error import A_matrix, A_vertices, B_matrix
from tubempc.robot.inputs import design_input_set
from tubempc.sets import Polytope
from tubempc.tube import TubeW, offline_tube, variation_vertices
from tubempc.tube_mpc import OfflineTubeMPC, OnlineTubeMPC, StepDiagnostics, TubeMPCConfig

TS = 0.35
W_HALF = np.array([0.0035, 0.0035, np.deg2rad(0.25)])
E_HALF = np.array([0.5, 0.5, np.deg2rad(20.0)])
Q = np.diag([1.0, 1.0, 1e-4])


@pytest.fixture(scope="module")
def design():
    X = Polytope.from_box(-E_HALF, E_HALF)
    W = Polytope.from_box(-W_HALF, W_HALF)
    problem = DesignProblem(
        A_vertices(), B_matrix(TS), Q, np.eye(2), Q, np.eye(2), X, W, design_input_set()
    )
    return compute_design(problem)


def make_config(design, N, nominal="measured", formulation="sparse"):
    U = design.problem.U
    X = design.problem.X
    return TubeMPCConfig(
        B=design.problem.B,
        P=design.P,
        R=design.problem.R,
        Phi=design.problem.Phi,
        Lambda=design.problem.Lambda,
        P_f=design.P_terminal,
        H_x=X.A,
        h_x=X.b,
        H_u=U.A,
        H_f=design.Omega.A,
        h_f=design.Omega.b,
        W=TubeW.box(-W_HALF, W_HALF),
        N=N,
        nominal=nominal,
        formulation=formulation,
    )


def random_A_sequence(rng, T):
    """A_k over 𝒜: reference track velocities wandering inside Γ = [0.1, 1.4]², nominal slip."""
    v = np.empty((T, 2))
    v[0] = rng.uniform(0.1, 1.4, 2)
    for k in range(1, T):
        v[k] = np.clip(v[k - 1] + rng.normal(0, 0.15, 2), 0.1, 1.4)
    return A_matrix(v[:, 0], v[:, 1], np.array([0.1, 0.1]), TS, 0.5)


def closed_loop(ctrl, rng, T, N, x0, U):
    A_all = random_A_sequence(rng, T + N)
    B = B_matrix(TS)
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * W_HALF
    hu_seq = np.tile(U.b, (N, 1))
    x = np.array(x0, float)
    xs, us, statuses = [], [], []
    for k in range(T):
        res = ctrl.step(x, A_all[k : k + N], hu_seq)
        xs.append(x)
        us.append(res.u)
        statuses.append(res.status)
        w = corners[rng.integers(len(corners))]  # disturbances at the vertices of W
        x = A_all[k] @ x + B @ res.u + w  # eq. (32)
    return np.array(xs), np.array(us), statuses


@pytest.mark.parametrize("nominal", ["measured", "propagate"])
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_10000_steps_no_violation_and_always_feasible(design, nominal):
    rng = np.random.default_rng(2024)
    N = 5
    ctrl = OnlineTubeMPC(make_config(design, N, nominal))
    U, X = design.problem.U, design.problem.X
    xs, us, statuses = closed_loop(ctrl, rng, 10_000, N, [0.2, -0.2, 0.1], U)
    assert np.all(X.contains(xs, tol=1e-9)), "state constraint (2) violated"
    assert np.all(U.contains(us, tol=1e-7)), "input constraint (2) violated"
    assert statuses.count("ok") == len(statuses), {s: statuses.count(s) for s in set(statuses)}
    # and the error is regulated: the tube keeps it near the disturbance level
    assert np.abs(xs[-1000:, :2]).max() < 0.05


def test_propagate_mode_applies_control_law_5(design):
    """u_k = K_k x̄_k + g_k with x̄_k = x_k - x̃_k, x̃ advanced by the nominal model (3)."""
    rng = np.random.default_rng(5)
    N = 4
    ctrl = OnlineTubeMPC(make_config(design, N, "propagate"))
    A_all = random_A_sequence(rng, 20)
    hu = np.tile(design.problem.U.b, (N, 1))
    x = np.array([0.1, 0.05, 0.02])
    r0 = ctrl.step(x, A_all[0:N], hu)
    assert r0.status == "ok"
    np.testing.assert_allclose(r0.u, r0.g)  # x̃_0 = x_0 at the first step, x̄ = 0
    x_nom_next = A_all[0] @ r0.x_nominal + B_matrix(TS) @ r0.g
    x1 = x + np.array([0.003, -0.002, 0.001])
    r1 = ctrl.step(x1, A_all[1 : 1 + N], hu)
    np.testing.assert_allclose(r1.x_nominal, x_nom_next, atol=1e-9)
    np.testing.assert_allclose(r1.u, r1.K @ (x1 - x_nom_next) + r1.g, atol=1e-12)


def test_infeasible_start_uses_fallbacks_and_respects_U(design):
    rng = np.random.default_rng(9)
    N = 3
    ctrl = OnlineTubeMPC(make_config(design, N))
    U = design.problem.U
    A_all = random_A_sequence(rng, 10)
    hu = np.tile(U.b, (N, 1))
    # far outside the feasible region: the QP cannot reach Ω ⊖ R_N in 3 steps
    res = ctrl.step(np.array([0.49, 0.49, 0.34]), A_all[:N], hu)
    assert res.status == "local_gain" and not res.qp.ok
    assert U.contains(res.u, tol=1e-9)
    # a NaN measurement does not raise either
    res = ctrl.step(np.array([np.nan, 0, 0]), A_all[:N], hu)
    assert res.status == "bad_measurement" and np.all(res.u == 0)
    assert ctrl.counters["infeasible"] == 1 and ctrl.counters["bad_measurement"] == 1


def test_shifted_plan_fallback(design):
    rng = np.random.default_rng(11)
    N = 5
    ctrl = OnlineTubeMPC(make_config(design, N))
    U = design.problem.U
    A_all = random_A_sequence(rng, 10)
    hu = np.tile(U.b, (N, 1))
    r0 = ctrl.step(np.array([0.05, 0.0, 0.0]), A_all[:N], hu)
    assert r0.status == "ok"
    # an impossible input set at the next step makes the QP infeasible: the shifted plan is used
    r1 = ctrl.step(np.array([0.05, 0.0, 0.0]), A_all[1 : 1 + N], hu - 10.0)
    assert r1.status == "shifted"
    np.testing.assert_allclose(r1.g, r0.qp.g[1])


def test_sparse_and_condensed_controllers_agree(design):
    rng = np.random.default_rng(1)
    N = 6
    a = OnlineTubeMPC(make_config(design, N, formulation="sparse"))
    b = OnlineTubeMPC(make_config(design, N, formulation="condensed"))
    A_all = random_A_sequence(rng, 10)
    hu = np.tile(design.problem.U.b, (N, 1))
    x = np.array([0.1, -0.1, 0.05])
    ra, rb = a.step(x, A_all[:N], hu), b.step(x, A_all[:N], hu)
    np.testing.assert_allclose(ra.u, rb.u, atol=1e-6)


def test_offline_tube_is_larger_than_online(design):
    """The offline tube bounds the variation too: its tightened sets are never larger."""
    N = 3
    cfg = make_config(design, N)
    Av = design.problem.A_vertices
    A_c = Av.mean(axis=0)
    L = OnlineTubeMPC(cfg)._L
    S = Polytope.from_box(-E_HALF / 4, E_HALF / 4)
    D = variation_vertices(Av, A_c, S.vertices())
    tube = offline_tube(A_c, cfg.B, L @ A_c, cfg.W, D, N)
    off = OfflineTubeMPC(cfg, tube)
    on = OnlineTubeMPC(cfg)
    rng = np.random.default_rng(3)
    A_seq = random_A_sequence(rng, N)
    hu = np.tile(design.problem.U.b, (N, 1))
    _, hx_on, hu_on, hf_on, *_ = on._offsets(A_seq, hu, None)
    _, hx_off, hu_off, hf_off, *_ = off._offsets(A_seq, hu, None)
    assert np.all(hx_off <= hx_on + 1e-12) and np.all(hf_off <= hf_on + 1e-12)
    # the offline tube contains the variation: exactly W ⊕ D at the first step
    np.testing.assert_allclose(
        tube.support(1, np.eye(3)), np.abs(W_HALF) + (D @ np.eye(3)).max(axis=0), rtol=1e-12
    )


def make_config_U(design, N, U, **kw):
    import dataclasses

    return dataclasses.replace(make_config(design, N, **kw), H_u=U.A)


def test_solved_input_is_kept_when_zero_is_outside_U(design):
    """0 ∉ U_k (high slip at full speed): a solved QP's input is applied, not zeroed."""
    from tubempc.robot.inputs import input_set_normals

    N = 3
    U = Polytope(input_set_normals(0.5)[:4], np.ones(4))
    hu = np.tile([2.62763114, -0.1, 2.72763114, 0.8], (N, 1))  # row 2 excludes u = 0
    ctrl = OnlineTubeMPC(make_config_U(design, N, U))
    A_all = random_A_sequence(np.random.default_rng(7), N + 1)
    Uk = Polytope(U.A, hu[0])
    zeroed = 0
    for s in range(200):
        ctrl.reset()
        x = np.random.default_rng(s).uniform(-0.05, 0.05, 3)
        r = ctrl.step(x, A_all[:N], hu)
        assert Uk.contains(r.u, tol=1e-7), (s, r.status, r.u)
        if r.status == "ok":
            np.testing.assert_allclose(r.u, r.g, atol=1e-12)  # the QP's own input (x̄ = 0)
            zeroed += int(np.allclose(r.u, 0.0))
    assert zeroed == 0


def test_fallback_input_lies_in_U_even_when_zero_does_not(design):
    from tubempc.robot.inputs import input_set_normals

    N = 3
    U = Polytope(input_set_normals(0.5)[:4], np.ones(4))
    hu = np.tile([2.62763114, -0.1, 2.72763114, 0.8], (N, 1))
    ctrl = OnlineTubeMPC(make_config_U(design, N, U))
    A_all = random_A_sequence(np.random.default_rng(1), N)
    res = ctrl.step(np.array([0.49, 0.49, 0.34]), A_all, hu)  # infeasible: local gain
    assert res.status == "local_gain"
    assert Polytope(U.A, hu[0]).contains(res.u, tol=1e-9)
    assert ctrl.counters["clamped"] >= 1


def test_shifted_fallback_keeps_the_propagated_nominal_state(design):
    """Consecutive shifted steps follow x̃_{k+1} = A_k x̃_k + B g_k (3), whatever the plan said."""
    N = 4
    ctrl = OnlineTubeMPC(make_config(design, N, "propagate"))
    A1 = random_A_sequence(np.random.default_rng(0), N + 3)
    hu = np.tile(design.problem.U.b, (N, 1))
    x = np.array([0.05, 0.02, 0.01])
    assert ctrl.step(x, A1[:N], hu).status == "ok"
    A2 = A1[1 : N + 1].copy()
    A2[:, 0, 1] += 0.05  # a new prediction of A (a new slip estimate, say)
    A2[:, 1, 0] -= 0.05
    bad = -np.ones_like(hu)  # an empty input set: the QP fails
    r2 = ctrl.step(x, A2, bad)
    assert r2.status == "shifted"
    propagated = ctrl._x_nom.copy()
    r3 = ctrl.step(x, A2[[1, 2, 3, 3]], bad)
    assert r3.status == "shifted"
    np.testing.assert_allclose(r3.x_nominal, propagated, atol=1e-15)


@pytest.mark.parametrize("formulation", ["sparse", "condensed"])
def test_one_bad_step_does_not_poison_the_solver(design, formulation):
    N = 4
    ctrl = OnlineTubeMPC(make_config(design, N, formulation=formulation))
    A = random_A_sequence(np.random.default_rng(5), N)
    hu = np.tile(design.problem.U.b, (N, 1))
    x = np.array([0.05, 0.02, 0.01])
    ctrl.step(x, A * 1e3, hu)  # far outside 𝒜: fails or is meaningless
    ctrl.step(x, A, hu * 1e30)  # absurd offsets
    for _ in range(3):
        r = ctrl.step(x, A, hu)
        assert r.status == "ok" and r.qp.ok, r.qp.status


# --------------------------------------------------------------------------- one way in


@pytest.fixture(scope="module")
def lpv_design():
    from tubempc.artefact import DesignProblem, compute_design
    from tubempc.sets import Polytope

    A = np.stack([np.array([[1.0, 0.1], [0.0, 1.0 - 0.1 * th]]) for th in (0.1, 10.0)])
    return compute_design(
        DesignProblem(
            A,
            np.array([[0.0], [0.0787]]),
            np.eye(2),
            np.eye(1),
            np.eye(2),
            np.eye(1),
            Polytope.from_box([-3, -5], [3, 5]),
            Polytope.from_box([-0.01, -0.01], [0.01, 0.01]),
            Polytope.from_box([-2], [2]),
        )
    )


def test_from_design_takes_everything_from_the_artefact(lpv_design):
    cfg = TubeMPCConfig.from_design(lpv_design, N=5)
    assert cfg.W.is_zonotope  # the design's box W, on the fast path
    np.testing.assert_array_equal(cfg.h_f, lpv_design.Omega.b)
    ctrl = OnlineTubeMPC(cfg)
    A = lpv_design.problem.A_vertices
    hu = np.tile(lpv_design.problem.U.b, (5, 1))
    res = ctrl.step(np.array([0.5, 0.2]), np.stack([A.mean(axis=0)] * 5), hu)
    assert res.status == "ok" and res.flags == ()
    assert lpv_design.problem.U.contains(res.u, tol=1e-9)


def test_w_as_a_polytope_is_the_same_controller(lpv_design):
    from tubempc.sets import Polytope

    tri = Polytope.from_vertices([[-0.01, -0.01], [0.01, -0.01], [0.0, 0.01]])
    a = OnlineTubeMPC(TubeMPCConfig.from_design(lpv_design, N=4, W=tri))
    W_vertices = TubeW(center=np.zeros(2), vertices=tri.vertices())
    b = OnlineTubeMPC(TubeMPCConfig.from_design(lpv_design, N=4, W=W_vertices))
    A = np.stack([lpv_design.problem.A_vertices[0]] * 4)
    hu = np.tile(lpv_design.problem.U.b, (4, 1))
    x = np.array([0.3, -0.1])
    ra, rb = a.step(x, A, hu), b.step(x, A, hu)
    np.testing.assert_allclose(ra.hx, rb.hx, atol=1e-12)
    np.testing.assert_allclose(ra.u, rb.u, atol=1e-9)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("h_x", np.ones(3), r"h_x: expected shape \(4,\)"),
        ("H_u", np.ones((2, 3)), "H_u: expected shape"),
        ("P", np.eye(3), "P: expected shape"),
        ("W", "box", "W: expected a TubeW or a Polytope"),
        ("N", 0, "N: expected a positive integer"),
        ("nominal", "guess", "nominal"),
        ("h_f", [np.nan] * 4, "h_f: contains NaN or inf"),
    ],
)
def test_bad_config_names_the_argument(lpv_design, field, value, match):
    import dataclasses

    from tubempc.errors import DimensionError

    cfg = TubeMPCConfig.from_design(lpv_design, N=3)
    kw = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    kw[field] = value
    if field == "h_f":
        kw["H_f"] = np.vstack([np.eye(2), -np.eye(2)])
    with pytest.raises(DimensionError, match=match):
        TubeMPCConfig(**kw)


def test_run_time_flags_are_counted(lpv_design):
    ctrl = OnlineTubeMPC(TubeMPCConfig.from_design(lpv_design, N=3))
    A = lpv_design.problem.A_vertices
    U = lpv_design.problem.U
    hu = np.tile(U.b, (3, 1))
    x = np.array([0.2, 0.1])
    # theta = 12 is beyond the design's [0.1, 10]
    A_out = np.array([[1.0, 0.1], [0.0, 1.0 - 1.2]])
    res = ctrl.step(x, np.stack([A[0], A_out, A_out]), hu)
    assert res.flags == ("outside_hull",) and ctrl.counters["outside_hull"] == 1
    res = ctrl.step(x, np.stack([A[1]] * 3), hu * 1.5)
    assert res.flags == ("wide_inputs",) and ctrl.counters["wide_inputs"] == 1
    # inside: a convex combination of the vertices, offsets as designed
    res = ctrl.step(x, np.stack([0.3 * A[0] + 0.7 * A[1]] * 3), hu)
    assert res.flags == () and res.status == "ok"
    res = ctrl.step(np.array([np.inf, 0.0]), np.stack([A[0]] * 3), hu)
    assert res.status == "bad_measurement" and ctrl.counters["bad_measurement"] == 1
    assert U.contains(res.u, tol=1e-12)


def test_step_diagnostics_say_what_the_step_computed(design):
    """The typed diagnostics of a step: the last tightened sets, the tube's share of each
    bound, the QP's plan (N+1, n) when it was solved."""
    N = 4
    ctrl = OnlineTubeMPC(make_config(design, N))
    hu = np.tile(design.problem.U.b, (N, 1))
    A_all = random_A_sequence(np.random.default_rng(2), N)
    res = ctrl.step(np.array([0.05, -0.02, 0.01]), A_all, hu)
    d = StepDiagnostics.of_step(ctrl.h_x, res, ctrl.n)
    assert d.qp_status == res.qp.status and d.qp_iterations == res.qp.iterations
    np.testing.assert_array_equal(d.tightened_x_b, res.hx[-1])
    np.testing.assert_array_equal(d.tube_support, ctrl.h_x - res.hx[-1])
    assert np.all(d.tube_support >= -1e-12)  # the tube only ever takes from a bound
    assert d.nominal_plan.shape == (N + 1, ctrl.n) and d.qp_time_ms >= 0.0
    empty = StepDiagnostics()
    assert empty.qp_status == "" and empty.tightened_x_b.size == 0 and empty.extra == {}
