"""Tests of tubempc.design: the LMI (17)-(18), the explicit gain (23), the RPI iteration (25).

Oracles: scipy's Riccati solver for one vertex, plain numpy eigenvalues for (15), closed-form
invariant sets for 1-D/2-D examples, and an independent vertex enumeration (qhull) for the
invariance of the robot's Omega.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from tubempc.design import (
    LMIResult,
    RPIResult,
    explicit_vertex_gains,
    lyapunov_lmi,
    maximal_rpi,
    terminal_cost,
)
from tubempc.errors import (
    DesignError,
    DesignInaccurateError,
    DesignInfeasibleError,
    DimensionError,
)
from tubempc.sets import Polytope

# --------------------------------------------------------------------------- the robot (paper 4)

TS, WHEELBASE, SLIP = 0.35, 0.5, 0.1
GAMMA = [(vr, vl) for vr in (0.1, 1.4) for vl in (0.1, 1.4)]  # vertices of [0.1, 1.4]^2
Q_ROBOT = np.diag([1.0, 1.0, 1e-4])
R_ROBOT = np.eye(2)
B_ROBOT = np.array([[TS, 0.0], [0.0, 0.0], [0.0, TS]])


def robot_A(vr: float, vl: float, slip: float = SLIP) -> np.ndarray:
    """A_k of (33): eps carries the slip factor, rho does not (as in the paper)."""
    eps = TS * ((1 - slip) * vr - (1 - slip) * vl) / WHEELBASE
    rho = TS * (vr + vl) / 2
    return np.array([[1.0, eps, 0.0], [-eps, 1.0, rho], [0.0, 0.0, 1.0]])


A_ROBOT = np.array([robot_A(*g) for g in GAMMA])
X_ROBOT = Polytope.from_box([-0.5, -0.5, -np.deg2rad(20)], [0.5, 0.5, np.deg2rad(20)])
W_ROBOT = Polytope.from_box(
    [-0.0035, -0.0035, -np.deg2rad(0.25)], [0.0035, 0.0035, np.deg2rad(0.25)]
)


def robot_U(slip_max: float, ref_slip: float = 0.0) -> Polytope:
    """Inputs (u1, u2) keeping V_R, V_L in [-2, 2] m/s at every reference vertex.

    V_R = ((1 - ref_slip) v_r - u1 - b u2 / 2) / (1 - i), V_L likewise with v_l and +b u2/2,
    for every slip estimate i in [0, slip_max] (the worst is i = slip_max). ``ref_slip = 0``
    is the brief's construction (v = (v_r + v_l) / 2); ``ref_slip = 0.1`` puts the nominal
    slip into the reference ground speed, which reproduces the reference notes section 7.
    """
    c = 2 * (1 - slip_max)
    h = WHEELBASE / 2
    rows, off = [], []
    for vr, vl in GAMMA:
        vr, vl = (1 - ref_slip) * vr, (1 - ref_slip) * vl
        rows += [[-1, -h], [1, h], [-1, h], [1, -h]]
        off += [c - vr, c + vr, c - vl, c + vl]
    return Polytope(np.array(rows, dtype=float), np.array(off))


@pytest.fixture(scope="module")
def robot_lmi() -> LMIResult:
    return lyapunov_lmi(A_ROBOT, B_ROBOT, Q_ROBOT, R_ROBOT)


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


def lqr(A, B, Q, R):
    P = sla.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, K


def lhs_15(A, B, Q, R, P, K):
    """The left side of (15) moved to one side; must be negative semidefinite."""
    Acl = A + B @ K
    return Acl.T @ P @ Acl - P + Q + K.T @ R @ K


def max_eig(M) -> float:
    """Largest eigenvalue by the general eigensolver (independent of eigvalsh in the code)."""
    return float(np.max(np.linalg.eigvals((M + M.T) / 2).real))


# --------------------------------------------------------------------------- LMI, one vertex


@pytest.mark.parametrize("seed", range(4))
def test_single_vertex_equals_riccati_random(seed):
    rng = np.random.default_rng(seed)
    n, m = 2 + seed % 3, 1 + seed % 2
    A = rng.standard_normal((n, n))
    A *= 1.2 / np.max(np.abs(np.linalg.eigvals(A)))  # open-loop unstable
    B = rng.standard_normal((n, m))
    M = rng.standard_normal((n, n))
    Q = M @ M.T + 0.1 * np.eye(n)
    R = np.eye(m) * (0.5 + seed)
    P_are, K_lqr = lqr(A, B, Q, R)
    res = lyapunov_lmi(A, B, Q, R)
    assert res.status in ("optimal", "optimal_inaccurate")
    assert res.P.shape == (n, n) and res.gains.shape == (1, m, n) and res.Y.shape == (1, m, n)
    np.testing.assert_allclose(res.P, P_are, rtol=1e-5, atol=1e-5 * np.abs(P_are).max())
    np.testing.assert_allclose(res.gains[0], K_lqr, rtol=1e-5, atol=1e-5 * np.abs(K_lqr).max())
    np.testing.assert_allclose(res.P @ res.S, np.eye(n), atol=1e-9)
    assert res.objective == pytest.approx(np.trace(P_are), rel=1e-5)


@pytest.mark.parametrize("vr, vl", [(1.0, 0.5), (0.1, 1.4), (1.4, 1.4), (0.1, 0.1)])
def test_single_vertex_equals_riccati_robot(vr, vl):
    """The badly scaled Q = diag(1, 1, 1e-4) of the paper still gives the Riccati P."""
    A = robot_A(vr, vl)
    P_are, K_lqr = lqr(A, B_ROBOT, Q_ROBOT, R_ROBOT)
    res = lyapunov_lmi(A[None], B_ROBOT, Q_ROBOT, R_ROBOT)
    np.testing.assert_allclose(res.P, P_are, rtol=1e-5, atol=1e-5 * np.abs(P_are).max())
    np.testing.assert_allclose(res.gains[0], K_lqr, rtol=1e-5, atol=1e-5 * np.abs(K_lqr).max())


# --------------------------------------------------------------------------- LMI, robot vertices


def test_robot_vertices_satisfy_15(robot_lmi):
    res = robot_lmi
    P = res.P
    assert np.all(np.linalg.eigvals(P).real > 0)
    bound = 1e-6 * max(1.0, np.linalg.norm(P, 2))
    for j, A in enumerate(A_ROBOT):
        K = res.gains[j]
        assert max_eig(lhs_15(A, B_ROBOT, Q_ROBOT, R_ROBOT, P, K)) <= bound, j
        np.testing.assert_allclose(res.Y[j], K @ res.S, atol=1e-9)
    assert res.max_violation <= bound
    # A common P for 4 vertices costs more than the best single-vertex P at any one vertex.
    for A in A_ROBOT:
        assert res.objective >= np.trace(lqr(A, B_ROBOT, Q_ROBOT, R_ROBOT)[0]) - 1e-6


def test_remark3_explicit_gain_on_interior_points(robot_lmi, rng):
    """Remark 3: (23) with the vertex-designed P satisfies (15) at every point of Gamma.

    (It holds exactly: the convex combination of the vertex gains satisfies (15) at an
    interior A, and (23) minimises the left side of (15) over K for that A.)
    """
    P = robot_lmi.P
    bound = 1e-6 * np.linalg.norm(P, 2)
    gammas = np.vstack([rng.uniform(0.1, 1.4, size=(200, 2)), np.array(GAMMA)])
    worst_15, worst_V = -np.inf, -np.inf
    for vr, vl in gammas:
        A = robot_A(vr, vl)
        K = explicit_vertex_gains(A[None], B_ROBOT, P, R_ROBOT)[0]
        worst_15 = max(worst_15, max_eig(lhs_15(A, B_ROBOT, Q_ROBOT, R_ROBOT, P, K)))
        Acl = A + B_ROBOT @ K
        worst_V = max(worst_V, max_eig(Acl.T @ P @ Acl - P))
    assert worst_15 <= bound
    assert worst_V < -0.1  # V strictly decreasing, by a margin


def test_explicit_vertex_gains_formula(robot_lmi):
    P = robot_lmi.P
    K = explicit_vertex_gains(A_ROBOT, B_ROBOT, P, R_ROBOT)
    assert K.shape == (4, 2, 3)
    for j, A in enumerate(A_ROBOT):
        Kj = -np.linalg.inv(R_ROBOT + B_ROBOT.T @ P @ B_ROBOT) @ B_ROBOT.T @ P @ A
        np.testing.assert_allclose(K[j], Kj, rtol=1e-12, atol=1e-12)


def test_terminal_cost_is_the_lmi_with_mpc_weights():
    Phi, Lam = np.diag([2.0, 1.0, 1e-3]), 0.5 * np.eye(2)
    t = terminal_cost(A_ROBOT, B_ROBOT, Phi, Lam)
    r = lyapunov_lmi(A_ROBOT, B_ROBOT, Phi, Lam)
    np.testing.assert_allclose(t.P, r.P, rtol=1e-9)
    for j, A in enumerate(A_ROBOT):
        assert max_eig(lhs_15(A, B_ROBOT, Phi, Lam, t.P, t.gains[j])) <= 1e-6 * np.linalg.norm(t.P)


def test_lmi_result_is_frozen(robot_lmi):
    with pytest.raises(AttributeError):
        robot_lmi.P = np.eye(3)
    with pytest.raises(ValueError):
        robot_lmi.P[0, 0] = 1.0


def test_infeasible_lmi_raises_design_error():
    # Unstable and uncontrollable: no P, no gain.
    with pytest.raises(DesignError, match="LMI"):
        lyapunov_lmi(2.0 * np.eye(2), np.zeros((2, 1)), np.eye(2), np.eye(1), solver="clarabel")


def test_failed_verification_names_the_vertex():
    # Any solver leaves ~1e-10 in (15); a 1e-16 tolerance must be reported, not ignored.
    with pytest.raises(DesignError, match=r"violates \(15\) at vertex 0"):
        lyapunov_lmi(
            0.5 * np.eye(2),
            np.ones((2, 1)),
            np.eye(2),
            np.eye(1),
            solver="CLARABEL",
            verify_tol=1e-16,
        )


I2, I3 = np.eye(2), np.eye(3)
B32 = np.ones((3, 2))
A3 = np.stack([I3, I3])


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((np.ones((2, 3, 2)), B32, I3, I2), {}, "A_vertices"),
        ((np.ones(3), B32, I3, I2), {}, "A_vertices"),
        ((A3, np.ones((2, 2)), I3, I2), {}, "B"),
        ((A3, B32, I2, I2), {}, "Q"),
        ((A3, B32, I3, I3), {}, "R"),
        ((A3, B32, np.triu(np.ones((3, 3))), I2), {}, "Q: must be symmetric"),
        ((A3, B32, -I3, I2), {}, "Q: must be positive semidefinite"),
        ((A3, B32, I3, np.zeros((2, 2))), {}, "R: must be positive definite"),
        ((A3, B32 * np.nan, I3, I2), {}, "B: contains NaN or inf"),
        ((A3, B32, I3, I2), {"verify_tol": 0.0}, "verify_tol"),
        ((A3, B32, I3, I2), {"solver": "FOO"}, "solver: 'FOO' is not installed"),
        (("abc", B32, I3, I2), {}, "A_vertices"),
    ],
)
def test_lyapunov_lmi_bad_input(args, kwargs, match):
    with pytest.raises(DimensionError, match=match):
        lyapunov_lmi(*args, **kwargs)


def test_explicit_vertex_gains_bad_input():
    with pytest.raises(DimensionError, match="P"):
        explicit_vertex_gains(A3, B32, np.eye(2), I2)
    with pytest.raises(DimensionError, match="R"):
        explicit_vertex_gains(A3, B32, I3, np.eye(3))


# --------------------------------------------------------------------------- RPI, closed forms


def interval(lo, hi) -> Polytope:
    return Polytope.from_box([lo], [hi])


def test_scalar_autonomous_whole_X_when_a_plus_w_below_one():
    res = maximal_rpi([[[0.5]]], interval(-1, 1), interval(-0.3, 0.3))
    assert isinstance(res, RPIResult)
    assert res.status == "converged" and res.converged and not res.empty
    assert res.set.equals(interval(-1, 1), tol=1e-9)
    assert res.iterations == 1 and len(res.facet_counts) == 2


def test_scalar_two_vertices_closed_form():
    # a in {-0.5, 0.5}, X = [-1, 2], W = [-0.2, 0.2]: +-0.5 x + w in [-1, h] forces
    # x <= (h - 0.2) / 0.5 from a = 0.5 and x <= (1 - 0.2) / 0.5 = 1.6 from a = -0.5,
    # so Omega = [-1, 1.6] (the lower end is not cut: 0.5 * 1.6 + 0.2 <= 1.6 and -0.8 - 0.2 >= -1).
    res = maximal_rpi([[[0.5]], [[-0.5]]], interval(-1, 2), interval(-0.2, 0.2))
    assert res.status == "converged"
    assert res.set.equals(interval(-1, 1.6), tol=1e-9)
    assert res.iterations == 2


def test_2d_shift_register_closed_form():
    # x1+ = x2 + w1, x2+ = w2 on X = [-1, 1]^2, |w| <= 0.1: Omega = [-1, 1] x [-0.9, 0.9].
    A = np.array([[[0.0, 1.0], [0.0, 0.0]]])
    res = maximal_rpi(
        A, Polytope.from_box([-1, -1], [1, 1]), Polytope.from_box([-0.1] * 2, [0.1] * 2)
    )
    assert res.status == "converged"
    assert res.set.equals(Polytope.from_box([-1, -0.9], [1, 0.9]), tol=1e-9)


def test_scalar_closed_loop_with_input_constraint():
    # x+ = 2 x + u + w, kappa = -1.5 (a_cl = 0.5), |u| <= 0.9, |w| <= 0.2, X = [-1, 1]:
    # kappa x in U gives |x| <= 0.6, and 0.5 * 0.6 + 0.2 <= 0.6, so Omega = [-0.6, 0.6].
    res = maximal_rpi(
        [[[2.0]]],
        interval(-1, 1),
        interval(-0.2, 0.2),
        B=[[1.0]],
        gains=[[[-1.5]]],
        U=interval(-0.9, 0.9),
    )
    assert res.status == "converged"
    assert res.set.equals(interval(-0.6, 0.6), tol=1e-9)


def test_empty_is_detected_and_flagged():
    # a = 0.9, |w| <= 0.3: the minimal RPI set is [-3, 3], not inside X = [-1, 1].
    # Offsets shrink 1 -> 0.778 -> 0.531 -> 0.257 -> -0.048: empty at update 4.
    seen = []
    res = maximal_rpi(
        [[[0.9]]], interval(-1, 1), interval(-0.3, 0.3), progress=lambda k, f: seen.append((k, f))
    )
    assert res.status == "empty" and res.empty and not res.converged
    assert res.iterations == 4
    assert res.set.is_empty()
    assert res.facet_counts[-1] == 0
    assert seen == list(enumerate(res.facet_counts))


def test_max_iter_is_flagged():
    res = maximal_rpi([[[0.9]]], interval(-1, 1), interval(-0.3, 0.3), max_iter=2)
    assert res.status == "max_iter" and not res.converged and not res.empty
    assert res.iterations == 2 and len(res.facet_counts) == 3
    assert res.set.equals(interval(-(0.7 / 0.9 - 0.3) / 0.9, (0.7 / 0.9 - 0.3) / 0.9), tol=1e-9)


def test_no_disturbance_autonomous():
    # Without W, a contraction keeps all of X.
    res = maximal_rpi(0.5 * np.eye(2)[None], Polytope.from_box([-1, -2], [1, 2]))
    assert res.status == "converged"
    assert res.set.equals(Polytope.from_box([-1, -2], [1, 2]), tol=1e-9)


# --------------------------------------------------------------------------- RPI, the robot


def vertices_by_qhull(P: Polytope) -> np.ndarray:
    """Vertices by scipy's halfspace intersection from a Chebyshev centre (independent of
    the cdd-based Polytope.vertices)."""
    A, b = P.A, P.b
    norms = np.linalg.norm(A, axis=1)
    res = linprog(
        np.r_[np.zeros(A.shape[1]), -1.0],
        A_ub=np.hstack([A, norms[:, None]]),
        b_ub=b,
        bounds=[(None, None)] * A.shape[1] + [(0, None)],
        method="highs",
    )
    assert res.status == 0 and res.x[-1] > 1e-6
    return HalfspaceIntersection(np.hstack([A, -b[:, None]]), res.x[:-1]).intersections


def check_invariant(res: RPIResult, A_vertices, B, K, X, W, U, tol=1e-7):
    """Invariance, constraint satisfaction, checked on the vertices only (linear maps)."""
    V = vertices_by_qhull(res.set)
    Wv = W.vertices()
    for j, A in enumerate(A_vertices):
        Acl = A + B @ K[j]
        succ = (V @ Acl.T)[:, None, :] + Wv[None, :, :]
        assert np.all(res.set.contains(succ.reshape(-1, A.shape[0]), tol=tol)), j
        assert np.all(U.contains(V @ K[j].T, tol=tol)), j
    assert np.all(X.contains(V, tol=tol))


@pytest.mark.parametrize("gain_kind", ["lmi", "explicit"])
def test_robot_omega_nominal_slip(robot_lmi, gain_kind):
    if gain_kind == "lmi":
        K = robot_lmi.gains
    else:
        K = explicit_vertex_gains(A_ROBOT, B_ROBOT, robot_lmi.P, R_ROBOT)
    U = robot_U(SLIP)
    res = maximal_rpi(A_ROBOT, X_ROBOT, W_ROBOT, B=B_ROBOT, gains=K, U=U)
    assert res.status == "converged"
    # Measured with this U (the brief's, v = (v_r + v_l) / 2): 3-4 updates, 28-32 facets,
    # e_x <= 0.146 m. The reference notes' 24-26 facets, e_x <= 0.20 m come from a U with
    # the nominal slip in the reference speed (test below).
    assert res.iterations <= 6
    assert 15 <= res.set.A.shape[0] <= 45
    assert 0.10 < res.set.support(np.array([1.0, 0.0, 0.0])) < 0.20
    check_invariant(res, A_ROBOT, B_ROBOT, K, X_ROBOT, W_ROBOT, U)


@pytest.mark.slow
def test_robot_omega_reference_notes_section7(robot_lmi):
    """Section 7 of the reference notes, reproduced with the nominal slip in the reference
    speed ((1 - 0.1) v_r in V_R) and the slip estimate range in the denominator."""
    K = robot_lmi.gains
    ex = np.array([1.0, 0.0, 0.0])
    nominal = maximal_rpi(A_ROBOT, X_ROBOT, W_ROBOT, B=B_ROBOT, gains=K, U=robot_U(0.1, 0.1))
    assert nominal.status == "converged" and nominal.iterations == 3
    assert 22 <= nominal.set.A.shape[0] <= 28
    assert nominal.set.support(ex) == pytest.approx(0.20, abs=0.01)
    wide = maximal_rpi(A_ROBOT, X_ROBOT, W_ROBOT, B=B_ROBOT, gains=K, U=robot_U(0.2, 0.1))
    assert wide.status == "converged" and wide.iterations == 4
    assert 30 <= wide.set.A.shape[0] <= 36
    assert wide.set.support(ex) == pytest.approx(0.12, abs=0.01)
    check_invariant(wide, A_ROBOT, B_ROBOT, K, X_ROBOT, W_ROBOT, robot_U(0.2, 0.1))
    too_wide = maximal_rpi(A_ROBOT, X_ROBOT, W_ROBOT, B=B_ROBOT, gains=K, U=robot_U(0.3, 0.1))
    assert too_wide.status == "empty"
    assert too_wide.iterations >= 10  # found late, and without facet counts exploding
    assert max(too_wide.facet_counts) < 100


# --------------------------------------------------------------------------- RPI, bad input

X2 = Polytope.from_box([-1, -1], [1, 1])
W2 = Polytope.from_box([-0.1, -0.1], [0.1, 0.1])
A2 = 0.5 * np.eye(2)[None]
B21 = np.ones((2, 1))
K2 = np.zeros((1, 1, 2))
U1 = Polytope.from_box([-1], [1])


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((np.ones((1, 2, 3)), X2, W2), {}, "A_vertices"),
        ((A2, Polytope.from_box([-1], [1]), W2), {}, "X: expected dimension 2"),
        ((A2, "box", W2), {}, "X: expected a Polytope"),
        ((A2, X2, Polytope.from_box([-1], [1])), {}, "W: expected dimension 2"),
        ((A2, X2, W2), {"B": B21}, "B, gains"),
        ((A2, X2, W2), {"gains": K2}, "B, gains"),
        ((A2, X2, W2), {"B": B21, "gains": np.zeros((2, 1, 2))}, "gains"),
        ((A2, X2, W2), {"B": np.ones((3, 1)), "gains": K2}, "B"),
        ((A2, X2, W2), {"U": U1}, "U: input constraints need"),
        ((A2, X2, W2), {"B": B21, "gains": K2, "U": X2}, "U: expected dimension 1"),
        ((A2, X2, W2), {"max_iter": -1}, "max_iter"),
        ((A2, X2, W2), {"max_iter": 2.5}, "max_iter"),
        ((A2, X2, W2), {"tol": 0.0}, "tol"),
        ((A2, X2, Polytope(np.array([[1.0, 0.0]]), np.array([1.0]))), {}, "W: must be bounded"),
        ((A2, X2, Polytope(np.array([[1.0, 0], [-1, 0]]), np.array([-1.0, -1]))), {}, "W: must be"),
    ],
)
def test_maximal_rpi_bad_input(args, kwargs, match):
    with pytest.raises(DimensionError, match=match):
        maximal_rpi(*args, **kwargs)


# --------------------------------------------------------------------------- conditioning

# The 2-state LPV system of the "new user" report: x+ = A(theta) x + B u + w,
# A(theta) = [[1, 0.1], [0, 1 - 0.1 theta]], theta in [0.1, 10]; P spans two orders of magnitude
# and the LMI as given is solved only inaccurately.
A_LPV = np.stack([np.array([[1.0, 0.1], [0.0, 1.0 - 0.1 * th]]) for th in (0.1, 10.0)])
B_LPV = np.array([[0.0], [0.0787]])


def _lq_gains(A, B, P, R):
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P) @ A


def _lambda_15(A, B, Q, R, P, K):
    Acl = A + B @ K
    L = np.swapaxes(Acl, 1, 2) @ P @ Acl - P + Q + np.swapaxes(K, 1, 2) @ R @ K
    return np.linalg.eigvalsh((L + np.swapaxes(L, 1, 2)) / 2)[:, -1]


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_badly_scaled_lpv_designs_with_the_defaults():
    Q, R = np.eye(2), np.eye(1)
    res = lyapunov_lmi(A_LPV, B_LPV, Q, R)
    # (15) at both vertices, checked here with plain numpy
    assert np.all(_lambda_15(A_LPV, B_LPV, Q, R, res.P, res.gains) <= 1e-6 * np.linalg.norm(res.P))
    # lower bound: any P satisfying (15) at vertex j dominates that vertex's DARE solution
    for Aj in A_LPV:
        P_j = sla.solve_discrete_are(Aj, B_LPV, Q, R)
        assert np.linalg.eigvalsh(res.P - P_j).min() >= -1e-6 * np.abs(P_j).max()
    # upper bound: the common P of the report is feasible with the vertex LQ gains, so the
    # minimum of tr(P) is below its trace
    P_report = np.array([[1.09e4, 1.63e3], [1.63e3, 324.0]])
    K_report = _lq_gains(A_LPV, B_LPV, P_report, R)
    assert np.all(_lambda_15(A_LPV, B_LPV, Q, R, P_report, K_report) <= 0)
    assert res.objective <= np.trace(P_report)
    # a second solver agrees on the optimum
    scs = lyapunov_lmi(A_LPV, B_LPV, Q, R, solver="SCS")
    assert abs(scs.objective - res.objective) <= 1e-5 * res.objective
    np.testing.assert_allclose(scs.P, res.P, rtol=1e-4)


def test_lpv_as_given_is_only_inaccurate():
    # The failure of the report, kept as evidence that the conditioning does the work.
    with pytest.raises(DesignInaccurateError, match="solved only inaccurately") as info:
        lyapunov_lmi(A_LPV, B_LPV, np.eye(2), np.eye(1), scaling="none", solver="CLARABEL")
    assert info.value.margin > info.value.bound > 0


def test_conditioning_keeps_the_dare_answer_for_one_vertex():
    # DARE oracle on a badly scaled single vertex (the problem as given is inaccurate here)
    A, B = A_LPV[1], B_LPV
    Q, R = np.diag([1.0, 1e-3]), np.array([[1e-2]])
    res = lyapunov_lmi(A, B, Q, R)
    P = sla.solve_discrete_are(A, B, Q, R)
    np.testing.assert_allclose(res.P, P, rtol=1e-6)


@pytest.mark.slow
def test_no_common_lyapunov_function_is_infeasible_with_a_certificate():
    # Each vertex is stable (nilpotent), but A1 A2 = diag(4, 0): no common quadratic
    # Lyapunov function, and B = 0 cannot help. No PBH certificate exists here.
    A = np.stack([[[0.0, 2.0], [0.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]])
    with pytest.raises(DesignInfeasibleError, match="infeasible") as info:
        lyapunov_lmi(A, np.zeros((2, 1)), np.eye(2), np.eye(1))
    assert info.value.certificate["test"] == "homogeneous stabilisation LMI"
    assert info.value.certificate["status"] == "infeasible"


def test_unstabilisable_vertex_is_infeasible_with_its_mode():
    A = np.stack([np.eye(2) * 0.5, np.diag([1.2, 0.5])])
    B = np.array([[0.0], [1.0]])  # the mode 1.2 of vertex 1 is not reachable
    with pytest.raises(DesignInfeasibleError, match="vertex 1 has the mode") as info:
        lyapunov_lmi(A, B, np.eye(2), np.eye(1))
    assert info.value.certificate["vertex"] == 1
    assert info.value.certificate["eigenvalue"][0] == pytest.approx(1.2)


def test_bad_scaling_option_is_named():
    with pytest.raises(DimensionError, match="scaling"):
        lyapunov_lmi(A_LPV, B_LPV, np.eye(2), np.eye(1), scaling="yes")


def test_marginal_uncontrollable_mode_is_infeasible_when_q_is_definite():
    # A rotation that B = 0 cannot touch: (15) asks x'Px to fall by x'Qx > 0 each step
    A = np.array([[[0.0, 1.0], [-1.0, 0.0]]])
    with pytest.raises(DesignInfeasibleError, match="PBH"):
        lyapunov_lmi(A, np.zeros((2, 1)), np.eye(2), np.eye(1))
    with pytest.raises(DesignInfeasibleError, match="PBH"):
        lyapunov_lmi(np.eye(2), np.zeros((2, 1)), np.eye(2), np.eye(1))


def test_a_large_p_does_not_excuse_a_violation_from_q():
    # The check of (15) scales with ||P|| for rounding, but never beyond half the decrease
    # (15) asks for: A = I, K = 0, Q = I leaves L = Q = I whatever P is.
    from tubempc.design import _bound_15, _verify_15

    P = 4.3e6 * np.eye(2)
    K = np.zeros((1, 1, 2))
    lam = _verify_15(np.eye(2)[None], np.zeros((2, 1)), np.eye(2), np.eye(1), P, K)
    bound = _bound_15(np.eye(2), np.eye(1), K, P, 1e-6)
    assert lam[0] == pytest.approx(1.0) and bound[0] == pytest.approx(0.5)
    assert lam[0] > bound[0]
