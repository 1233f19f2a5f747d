"""Eqs. (23), (24), (26), (27), (31): the online tube, each against an independent oracle."""

import itertools

import numpy as np
import pytest
import scipy.linalg as sl
from scipy.optimize import minimize

from tubempc.errors import DimensionError
from tubempc.sets import Polytope
from tubempc.tube import (
    TubeW,
    adaptive_gain,
    gain_operator,
    known_error,
    reachable_tube,
    tightened_offsets,
)

TS, BW = 0.35, 0.5
W_HALF = np.array([0.0035, 0.0035, np.deg2rad(0.25)])
B_ROBOT = np.array([[TS, 0.0], [0.0, 0.0], [0.0, TS]])


def robot_A(vr, vl, slip=0.1):
    eps = TS * ((1 - slip) * vr - (1 - slip) * vl) / BW
    rho = TS * (vr + vl) / 2
    return np.array([[1.0, eps, 0.0], [-eps, 1.0, rho], [0.0, 0.0, 1.0]])


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def P_robot():
    return sl.solve_discrete_are(robot_A(0.75, 0.75), B_ROBOT, np.diag([1, 1, 1e-4]), np.eye(2))


def random_A_seq(rng, N):
    return np.array([robot_A(*rng.uniform(0.1, 1.4, 2)) for _ in range(N)])


def test_adaptive_gain_minimises_19(rng, P_robot):
    """(23) is the minimiser of (19): check against a numerical minimisation for random x."""
    Q, R = np.diag([1, 1, 1e-4]), np.eye(2)
    A = robot_A(1.2, 0.3)
    K = adaptive_gain(A, B_ROBOT, P_robot, R)
    for _ in range(5):
        x = rng.normal(size=3)

        def f(v, x=x):
            xn = A @ x + B_ROBOT @ v
            return x @ Q @ x + v @ R @ v + xn @ P_robot @ xn

        v_star = minimize(f, np.zeros(2), method="BFGS", options={"gtol": 1e-12}).x
        np.testing.assert_allclose(K @ x, v_star, atol=1e-6)


def test_adaptive_gain_equals_lqr_gain_at_riccati_solution():
    A, B = robot_A(0.9, 0.6), B_ROBOT
    Q, R = np.diag([1, 1, 1e-4]), np.eye(2)
    P = sl.solve_discrete_are(A, B, Q, R)
    K_lqr = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(adaptive_gain(A, B, P, R), K_lqr, rtol=1e-12)


def test_adaptive_gain_vectorised_over_horizon(rng, P_robot):
    A_seq = random_A_seq(rng, 7)
    K = adaptive_gain(A_seq, B_ROBOT, P_robot, np.eye(2))
    assert K.shape == (7, 2, 3)
    for i in range(7):
        np.testing.assert_allclose(K[i], adaptive_gain(A_seq[i], B_ROBOT, P_robot, np.eye(2)))


@pytest.mark.parametrize(
    "A, B, P, R, match",
    [
        (np.eye(2), B_ROBOT, np.eye(3), np.eye(2), r"A: expected shape \(3, 3\)"),
        (np.eye(3), np.ones(3), np.eye(3), np.eye(2), r"B: expected shape \(\?, \?\)"),
        (np.eye(3), B_ROBOT, np.eye(2), np.eye(2), "P: expected shape"),
        (np.eye(3), B_ROBOT, np.full((3, 3), np.nan), np.eye(2), "P: contains NaN or inf"),
    ],
)
def test_adaptive_gain_bad_input(A, B, P, R, match):
    with pytest.raises(DimensionError, match=match):
        adaptive_gain(A, B, P, R)


def test_reachable_support_equals_vertex_sequence_maximum(rng, P_robot):
    """(24) exactly: the support of R_N equals the max over all W-vertex disturbance sequences."""
    N = 3
    A_seq = random_A_seq(rng, N)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    W = TubeW.box(-W_HALF, W_HALF)
    tube = reachable_tube(A_seq, B_ROBOT, L, W)
    corners = np.array(list(itertools.product(*[(-h, h) for h in W_HALF])))  # (8, 3)
    pts = []
    for seq in itertools.product(range(8), repeat=N):
        e = np.zeros(3)
        for i, j in enumerate(seq):
            e = tube.A_cl[i] @ e + corners[j]  # error system (6)
        pts.append(e)
    pts = np.array(pts)
    D = rng.normal(size=(50, 3))
    np.testing.assert_allclose(tube.support(N, D), (pts @ D.T).max(axis=0), rtol=1e-12, atol=1e-15)


def test_reachable_sets_against_explicit_minkowski_sums(rng, P_robot):
    """The tube's support against R_{i+1} = A_cl R_i ⊕ W built with explicit polytopes."""
    N = 3
    A_seq = random_A_seq(rng, N)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    tube = reachable_tube(A_seq, B_ROBOT, L, TubeW.box(-W_HALF, W_HALF))
    W = Polytope.from_box(-W_HALF, W_HALF)
    R = None
    D = rng.normal(size=(40, 3))
    for i in range(N):
        R = W if R is None else R.linear_map(tube.A_cl[i]).minkowski_sum(W)
        np.testing.assert_allclose(tube.support(i + 1, D), R.support(D), rtol=1e-7, atol=1e-10)


def test_polytope_form_of_W_matches_zonotope_form(rng, P_robot):
    N = 5
    A_seq = random_A_seq(rng, N)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    Wz = TubeW.box(-W_HALF, W_HALF)
    corners = np.array(list(itertools.product(*[(-h, h) for h in W_HALF])))
    Wv = TubeW(center=np.zeros(3), vertices=corners)
    tz, tv = reachable_tube(A_seq, B_ROBOT, L, Wz), reachable_tube(A_seq, B_ROBOT, L, Wv)
    D = rng.normal(size=(30, 3))
    for i in range(N + 1):
        np.testing.assert_allclose(tz.support(i, D), tv.support(i, D), rtol=1e-12, atol=1e-15)


def test_general_polytope_W_against_sampling(rng, P_robot):
    """A non-box W (random vertices): support bound holds for sampled trajectories and is tight."""
    N = 3
    A_seq = random_A_seq(rng, N)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    V = rng.normal(size=(6, 3)) * W_HALF
    tube = reachable_tube(A_seq, B_ROBOT, L, TubeW(center=np.zeros(3), vertices=V))
    pts = []
    for seq in itertools.product(range(6), repeat=N):
        e = np.zeros(3)
        for i, j in enumerate(seq):
            e = tube.A_cl[i] @ e + V[j]
        pts.append(e)
    D = rng.normal(size=(20, 3))
    np.testing.assert_allclose(tube.support(N, D), (np.array(pts) @ D.T).max(axis=0), rtol=1e-12)


def test_off_centre_W(rng, P_robot):
    lo, hi = np.array([-0.001, 0.0, -0.002]), np.array([0.003, 0.002, 0.004])
    A_seq = random_A_seq(rng, 2)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    tube = reachable_tube(A_seq, B_ROBOT, L, TubeW.box(lo, hi))
    W = Polytope.from_box(lo, hi)
    R2 = W.linear_map(tube.A_cl[1]).minkowski_sum(W)
    D = rng.normal(size=(20, 3))
    np.testing.assert_allclose(tube.support(2, D), R2.support(D), rtol=1e-7, atol=1e-10)


def test_tightening_equals_pontryagin_difference(rng, P_robot):
    """(26), (27), (31) against explicit Pontryagin differences of explicit reachable sets."""
    N = 3
    A_seq = random_A_seq(rng, N)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    tube = reachable_tube(A_seq, B_ROBOT, L, TubeW.box(-W_HALF, W_HALF))
    X = Polytope.from_box(-np.array([0.5, 0.5, 0.349]), np.array([0.5, 0.5, 0.349]))
    U = Polytope.from_vertices(rng.normal(size=(7, 2)) + 0.0)
    U = Polytope(U.A, U.b + 1.0)  # make sure it contains the origin with margin
    Om = Polytope.from_vertices(rng.normal(size=(12, 3)) * 0.2)
    hx, hu, hf = tightened_offsets(tube, X.A, X.b, U.A, np.tile(U.b, (N, 1)), Om.A, Om.b)
    W = Polytope.from_box(-W_HALF, W_HALF)
    R = None
    for i in range(1, N + 1):
        R = W if R is None else R.linear_map(tube.A_cl[i - 1]).minkowski_sum(W)
        Xt = X.pontryagin_difference(R)
        assert Xt.equals(Polytope(X.A, hx[i]), tol=1e-8)
        if i < N:
            Ut = U.pontryagin_difference(R.linear_map(tube.K[i]))
            assert Ut.equals(Polytope(U.A, hu[i]), tol=1e-8)
    assert Om.pontryagin_difference(R).equals(Polytope(Om.A, hf), tol=1e-8)
    np.testing.assert_allclose(hx[0], X.b)  # R_0 = {0}
    np.testing.assert_allclose(hu[0], U.b)


def test_every_tightened_set_lies_inside_X_minus_W(rng, P_robot):
    """R_i ⊇ W for i >= 1 (0 ∈ R_{i-1}), so X ⊖ R_i ⊆ X ⊖ W; R_i is not monotone in i for LTV."""
    N = 10
    A_seq = random_A_seq(rng, N)
    L = gain_operator(B_ROBOT, P_robot, np.eye(2))
    tube = reachable_tube(A_seq, B_ROBOT, L, TubeW.box(-W_HALF, W_HALF))
    X = Polytope.from_box(-np.array([0.5, 0.5, 0.349]), np.array([0.5, 0.5, 0.349]))
    Hu = np.array([[1, 0.25], [-1, -0.25], [1, -0.25], [-1, 0.25]])
    hx, hu, _ = tightened_offsets(tube, X.A, X.b, Hu, np.ones((N, 4)), X.A, X.b)
    h_W = np.abs(X.A) @ W_HALF
    assert np.all(hx[1:] <= X.b - h_W + 1e-15)
    assert np.all(hu[1:] <= 1.0 + 1e-15)


def test_only_a_real_box_gets_the_zonotope_form():
    box = Polytope.from_box([-1, -2, -3], [1, 2, 3])
    assert TubeW.from_polytope(box).is_zonotope
    # eight vertices but not a box: must keep the exact vertex form
    V = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
         [0.5, 0.5, 0.5], [-0.5, -0.5, -0.5]]
    )  # fmt: skip
    P = Polytope.from_vertices(V)
    W = TubeW.from_polytope(P)
    assert not W.is_zonotope
    D = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(W.support(D), P.support(D), atol=1e-12)


def test_known_error_is_the_transition_matrix_products(rng):
    """cx_i = Φ_i x̄ with Φ_i = A_cl[i-1] ⋯ A_cl[0] (explicit products), cu_i = K_i cx_i; the
    same per system with leading batch axes."""
    M, N, n, m = 5, 4, 3, 2
    A_cl = rng.normal(size=(M, N, n, n))
    K = rng.normal(size=(M, N, m, n))
    xbar = rng.normal(size=(M, n))
    cx, cu = known_error(A_cl, K, xbar)
    assert cx.shape == (M, N + 1, n) and cu.shape == (M, N, m)
    for j in range(M):
        Phi = np.eye(n)
        for i in range(N + 1):
            np.testing.assert_allclose(cx[j, i], Phi @ xbar[j], atol=1e-12)
            if i < N:
                np.testing.assert_allclose(cu[j, i], K[j, i] @ Phi @ xbar[j], atol=1e-12)
                Phi = A_cl[j, i] @ Phi
        one_x, one_u = known_error(A_cl[j], K[j], xbar[j])  # no batch axis
        np.testing.assert_allclose(one_x, cx[j], rtol=0, atol=1e-14)
        np.testing.assert_allclose(one_u, cu[j], rtol=0, atol=1e-14)


def test_w_as_a_polytope_everywhere(rng):
    # A box Polytope is the zonotope TubeW.box; a triangle is the vertex form: the same tube
    # and offsets whichever is given (reachable_tube, batch_offsets, offline_tube).
    from tubempc.sets import Polytope
    from tubempc.tube import TubeW, batch_offsets, offline_tube, reachable_tube

    w = np.array([0.0035, 0.0035, np.deg2rad(0.25)])
    box = Polytope.from_box(-w, w)
    L = gain_operator(B_ROBOT, np.eye(3), np.eye(2))
    A_seq = np.stack([np.eye(3) + 0.01 * rng.standard_normal((3, 3)) for _ in range(4)])
    a = reachable_tube(A_seq, B_ROBOT, L, box)
    b = reachable_tube(A_seq, B_ROBOT, L, TubeW.box(-w, w))
    H = np.vstack([np.eye(3), -np.eye(3)])
    for i in range(5):
        np.testing.assert_allclose(a.support(i, H), b.support(i, H), atol=1e-15)
    tri = Polytope.from_vertices([[0.0, 0.0, 0.0], [0.003, 0.0, 0.0], [0.0, 0.003, 0.001],
                                  [0.0, 0.0, 0.004]])
    c = reachable_tube(A_seq, B_ROBOT, L, tri)
    d = reachable_tube(A_seq, B_ROBOT, L, TubeW.from_polytope(tri))
    np.testing.assert_allclose(c.support(4, H), d.support(4, H), atol=1e-15)
    out = batch_offsets(A_seq[None], B_ROBOT, L, box, H, np.ones(6), np.eye(2),
                        np.ones((1, 4, 2)), H, np.ones(6))
    ref = batch_offsets(A_seq[None], B_ROBOT, L, TubeW.box(-w, w), H, np.ones(6), np.eye(2),
                        np.ones((1, 4, 2)), H, np.ones(6))
    for x, y in zip(out, ref):
        np.testing.assert_array_equal(x, y)
    K = L @ A_seq[0]
    t1 = offline_tube(A_seq[0], B_ROBOT, K, box, np.zeros((1, 3)), 3)
    t2 = offline_tube(A_seq[0], B_ROBOT, K, TubeW.box(-w, w), np.zeros((1, 3)), 3)
    np.testing.assert_allclose(t1.support(3, H), t2.support(3, H), atol=1e-15)
