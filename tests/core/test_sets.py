"""Tests of tubempc.sets against independent oracles: brute-force vertex sums, definitions of
the set operations, LPs (scipy linprog), corner enumeration of zonotopes, closed-form volumes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import linprog

from tubempc.errors import DimensionError, EmptySetError
from tubempc.sets import Polytope, UnboundedSetError, Zonotope, _cdd_vertices, _qhull_vertices

# ------------------------------------------------------------------------------------------------
# helpers


def random_polytope(rng, n, p=12, scale=1.0, offset=0.0):
    """Hull of ``p`` Gaussian points: a generic full-dimensional polytope."""
    return Polytope.from_vertices(offset + scale * rng.standard_normal((p, n)))


def fresh(P):
    """The same H-representation without any cached vertices: exercises vertex enumeration."""
    return Polytope(P.A, P.b)


def directions(rng, n, k=300):
    D = rng.standard_normal((k, n))
    return np.vstack([np.eye(n), -np.eye(n), D / np.linalg.norm(D, axis=1, keepdims=True)])


def nearest_distance(X, Y):
    """For each row of X, the distance to the nearest row of Y."""
    return np.min(np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2), axis=1)


def lp_support(P, d):
    res = linprog(-d, A_ub=P.A, b_ub=P.b, bounds=(None, None), method="highs")
    assert res.status == 0
    return -res.fun


def signed_distance(P, X):
    """max_i (a_i x - b_i) / ||a_i||: > 0 outside, < 0 inside."""
    norms = np.linalg.norm(P.A, axis=1)
    return np.max((X @ P.A.T - P.b) / norms, axis=1)


def rot(angle, axis):
    c, s = np.cos(angle), np.sin(angle)
    R = np.eye(3)
    i, j = [k for k in range(3) if k != axis]
    R[i, i], R[j, j], R[i, j], R[j, i] = c, c, -s, s
    return R


# ------------------------------------------------------------------------------------------------
# Minkowski sum


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_minkowski_sum_against_vertex_sums(n, seed):
    rng = np.random.default_rng(seed)
    P = random_polytope(rng, n, 10, 1.0)
    Q = random_polytope(rng, n, 8, 0.4, offset=0.5)
    S = P.minkowski_sum(Q)
    sums = (P.vertices()[:, None, :] + Q.vertices()[None, :, :]).reshape(-1, n)
    # every pairwise sum is in the result
    assert np.all(S.contains(sums))
    # every vertex of the result (enumerated again from the H-representation) is a pairwise sum
    Sf = fresh(S)
    assert np.max(nearest_distance(Sf.vertices(), sums)) < 1e-9
    # support functions add, for the cached and the re-enumerated vertices
    D = directions(rng, n)
    hP, hQ = P.support(D), Q.support(D)
    np.testing.assert_allclose(S.support(D), hP + hQ, atol=1e-12)
    np.testing.assert_allclose(Sf.support(D), hP + hQ, atol=1e-10)


def test_minkowski_sum_of_segments_is_a_parallelogram():
    S1 = Polytope.from_vertices([[0.0, 0.0], [1.0, 0.0]])
    S2 = Polytope.from_vertices([[0.0, 0.0], [1.0, 2.0]])
    S = S1.minkowski_sum(S2)
    assert S.volume() == pytest.approx(2.0)
    assert S1.volume() == 0.0
    assert fresh(S1).vertices().shape == (2, 2)


# ------------------------------------------------------------------------------------------------
# Pontryagin difference


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_pontryagin_difference_against_definition(n, seed):
    rng = np.random.default_rng(seed)
    P = random_polytope(rng, n, 25, 2.0)
    Q = random_polytope(rng, n, 8, 0.2, offset=0.05)
    D = P.pontryagin_difference(Q)
    assert not D.is_empty()
    Vq = Q.vertices()
    lo, hi = P.support(-np.eye(n)), P.support(np.eye(n))
    X = -lo + (hi + lo) * rng.random((3000, n))
    dist = signed_distance(D, X)
    inside = X[dist < -1e-7]
    outside = X[dist > 1e-6]
    assert inside.shape[0] > 50 and outside.shape[0] > 50
    # x in P ⊖ Q  =>  x + q in P for every vertex q of Q
    shifted = (inside[:, None, :] + Vq[None, :, :]).reshape(-1, n)
    assert np.all(P.contains(shifted))
    # x outside P ⊖ Q  =>  some x + q leaves P
    for x in outside[:200]:
        assert not np.all(P.contains(x + Vq))


@pytest.mark.parametrize("n", [2, 3])
def test_sum_then_difference_gives_back_the_set(rng, n):
    P = random_polytope(rng, n, 15, 1.0)
    Q = random_polytope(rng, n, 9, 0.3)
    S = P.minkowski_sum(Q)
    assert S.pontryagin_difference(Q).equals(P, tol=1e-9)
    assert fresh(S).pontryagin_difference(fresh(Q)).equals(P, tol=1e-9)


def test_pontryagin_difference_empty_and_box():
    B = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    small = Polytope.from_box([-0.25, -0.5], [0.25, 0.5])
    D = B.pontryagin_difference(small)
    assert D.equals(Polytope.from_box([-0.75, -0.5], [0.75, 0.5]), tol=1e-12)
    big = Polytope.from_box([-2.0, -0.1], [2.0, 0.1])
    assert B.pontryagin_difference(big).is_empty()
    # P ⊖ ∅ is the whole space
    R = B.pontryagin_difference(Polytope.empty(2))
    assert R.A.shape == (0, 2) and not R.is_bounded()


# ------------------------------------------------------------------------------------------------
# linear maps and preimages


@pytest.mark.parametrize(
    "M",
    [
        np.array([[1.0, 0.05, 0.0], [-0.05, 1.0, 0.3], [0.0, 0.0, 1.0]]),  # invertible
        np.array([[1.0, 2.0, 0.0], [0.0, 1.0, 1.0], [1.0, 3.0, 1.0]]),  # singular (rank 2)
        np.array([[1.0, 0.5, -0.2], [0.3, -1.0, 0.4]]),  # (2, 3): projection
        np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]),  # (4, 3)
        np.array([[1.0, -1.0, 2.0]]),  # (1, 3)
    ],
)
def test_linear_map_against_mapped_vertices(rng, M):
    P = random_polytope(rng, 3, 14, 1.0)
    image = P.linear_map(M)
    oracle = Polytope.from_vertices(P.vertices() @ M.T)
    assert image.equals(oracle, tol=1e-9)
    D = directions(rng, M.shape[0])
    np.testing.assert_allclose(image.support(D), P.support(D @ M), atol=1e-10)
    np.testing.assert_allclose(fresh(P).linear_map(M).support(D), P.support(D @ M), atol=1e-9)


def test_preimage_membership(rng):
    P = random_polytope(rng, 2, 12, 1.0)
    M = rng.standard_normal((2, 3))
    pre = P.preimage(M)
    assert pre.dim == 3
    X = 2.0 * rng.standard_normal((2000, 3))
    d = signed_distance(P, X @ M.T)
    X = X[np.abs(d) > 1e-7]
    np.testing.assert_array_equal(pre.contains(X), P.contains(X @ M.T))
    # preimage undoes an invertible image
    A = rng.standard_normal((2, 2)) + 2 * np.eye(2)
    assert P.linear_map(A).preimage(A).equals(P, tol=1e-9)


# ------------------------------------------------------------------------------------------------
# intersection, minimal representation, emptiness


@pytest.mark.parametrize("n", [2, 3])
def test_intersection_against_membership(rng, n):
    P = random_polytope(rng, n, 12, 1.0)
    Q = random_polytope(rng, n, 12, 1.0, offset=0.4)
    I = P.intersect(Q)
    X = 2.0 * rng.standard_normal((4000, n))
    margin = np.minimum(np.abs(signed_distance(P, X)), np.abs(signed_distance(Q, X)))
    X = X[margin > 1e-7]
    np.testing.assert_array_equal(I.contains(X), P.contains(X) & Q.contains(X))
    # the vertices of the intersection are in both sets
    V = I.vertices()
    assert np.all(P.contains(V)) and np.all(Q.contains(V))


@pytest.mark.parametrize("n", [2, 3])
def test_minimal_removes_injected_redundant_rows(rng, n):
    P = random_polytope(rng, n, 14, 1.0)
    m = P.A.shape[0]
    N = rng.standard_normal((40, n))
    far = P.support(N) + rng.uniform(0.0, 1.0, 40)  # redundant, some barely
    touching = P.support(N[:5])  # redundant, touching a vertex
    A = np.vstack([N, P.A, 3.0 * P.A[:4], N[:5]])  # scaled duplicates too
    b = np.concatenate([far, P.b, 3.0 * P.b[:4] + 1e-3, touching])
    big = Polytope(A, b)
    M = big.minimal()
    assert M.A.shape[0] == m
    assert M.equals(P, tol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(M.A, axis=1), 1.0)
    # each kept row is a facet of P
    assert fresh(M).equals(P, tol=1e-10)


def test_minimal_detects_an_empty_intersection():
    B1 = Polytope.from_box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    B2 = Polytope.from_box([1.5, 0.0, 0.0], [2.0, 1.0, 1.0])
    I = B1.intersect(B2)
    assert I.is_empty()
    M = I.minimal()
    assert M.is_empty() and M.A.shape == (2, 3)
    np.testing.assert_array_equal(M.b, [-1.0, -1.0])
    assert M.vertices().shape == (0, 3)
    assert I.support(np.eye(3)).tolist() == [-np.inf] * 3
    assert I.volume() == 0.0
    assert not np.any(I.contains(np.zeros((4, 3))))
    with pytest.raises(EmptySetError):
        I.chebyshev()
    # empty operands
    assert B1.minkowski_sum(I).is_empty()
    assert B1.linear_map(np.ones((2, 3))).is_empty() is False
    assert I.linear_map(np.ones((2, 3))).is_empty()


def test_minimal_keeps_a_touching_box_non_empty():
    B1 = Polytope.from_box([0.0, 0.0], [1.0, 1.0])
    B2 = Polytope.from_box([1.0, 0.0], [2.0, 1.0])
    I = B1.intersect(B2)  # a segment
    assert not I.is_empty()
    assert I.volume() == 0.0
    V = I.vertices()
    assert V.shape == (2, 2)
    assert np.max(nearest_distance(np.array([[1.0, 0.0], [1.0, 1.0]]), V)) < 1e-9


# ------------------------------------------------------------------------------------------------
# support function, vertices, volume, Chebyshev ball


@pytest.mark.parametrize("n", [2, 3, 4])
def test_support_against_brute_force_and_lp(rng, n):
    pts = rng.standard_normal((20, n))
    P = Polytope.from_vertices(pts)
    D = directions(rng, n, 60)
    np.testing.assert_allclose(P.support(D), np.max(D @ pts.T, axis=1), atol=1e-12)
    Pf = fresh(P)
    np.testing.assert_allclose(Pf.support(D), np.max(D @ pts.T, axis=1), atol=1e-9)
    lp = np.array([lp_support(Pf, d) for d in D[:20]])
    np.testing.assert_allclose(Pf.support(D[:20]), lp, atol=1e-7)
    assert isinstance(P.support(D[0]), float)


@pytest.mark.parametrize("n", [2, 3])
def test_vertex_enumerators_agree(rng, n):
    """qhull (primary) and float cdd agree on generic polytopes, and all vertices are feasible."""
    for _ in range(5):
        P = fresh(random_polytope(rng, n, 30, 1.0)).minimal()
        c = P.interior_point()
        Vq = _qhull_vertices(P.A, P.b, c, 1e-9)
        Vc = c + _cdd_vertices(P.A, P.b - P.A @ c)
        assert Vq.shape == Vc.shape
        assert np.max(nearest_distance(Vq, Vc)) < 1e-9
        assert np.max(Vq @ P.A.T - P.b) < 1e-12


def test_from_vertices_offsets_are_exact(rng):
    pts = rng.standard_normal((40, 3))
    P = Polytope.from_vertices(pts)
    assert np.all(P.contains(pts, tol=0.0))
    np.testing.assert_allclose(P.b, np.max(P.A @ pts.T, axis=1), atol=0.0)
    # vertices are input points, untouched
    assert np.all(nearest_distance(P.vertices(), pts) == 0.0)


def test_volumes_in_closed_form():
    assert Polytope.from_box([0, 0, 0], [2, 3, 4]).volume() == pytest.approx(24.0, rel=1e-12)
    assert fresh(Polytope.from_box([0, 0, 0], [2, 3, 4])).volume() == pytest.approx(24.0)
    simplex = Polytope.from_vertices(np.vstack([np.zeros(3), np.eye(3)]))
    assert simplex.volume() == pytest.approx(1.0 / 6.0, rel=1e-12)
    # the same simplex from its H-representation
    S = Polytope(np.vstack([-np.eye(3), np.ones((1, 3))]), np.array([0.0, 0.0, 0.0, 1.0]))
    assert S.volume() == pytest.approx(1.0 / 6.0, rel=1e-12)
    tri = Polytope.from_vertices([[0.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    assert tri.volume() == pytest.approx(3.0)
    assert Polytope.from_vertices([[1.0], [4.0]]).volume() == pytest.approx(3.0)
    flat = Polytope.from_vertices([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    assert flat.volume() == 0.0 and fresh(flat).volume() == 0.0


def test_chebyshev_ball_of_a_box():
    B = Polytope.from_box([0.0, 0.0], [4.0, 2.0])
    c, r = B.chebyshev()
    assert r == pytest.approx(1.0)
    assert c[1] == pytest.approx(1.0)
    assert B.contains(B.interior_point())


def test_unbounded_sets():
    H = Polytope([[1.0, 0.0], [0.0, 1.0]], [1.0, 2.0])
    assert not H.is_bounded() and not H.is_empty()
    np.testing.assert_array_equal(H.support([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]), [1, np.inf, 2])
    assert H.volume() == np.inf
    with pytest.raises(UnboundedSetError):
        H.vertices()
    with pytest.raises(UnboundedSetError):
        H.minkowski_sum(Polytope.from_box([0, 0], [1, 1]))
    assert H.intersect(Polytope([[-1.0, 0.0], [0.0, -1.0]], [0.0, 0.0])).is_bounded()
    assert Polytope(np.zeros((0, 2)), np.zeros(0)).support([1.0, 0.0]) == np.inf


def test_one_dimensional_intervals():
    I = Polytope.from_box([-1.0], [2.0])
    J = Polytope.from_vertices([[0.5], [-0.25], [0.0]])
    S = I.minkowski_sum(J)
    np.testing.assert_allclose(np.sort(fresh(S).vertices()[:, 0]), [-1.25, 2.5])
    D = I.pontryagin_difference(J)
    np.testing.assert_allclose(np.sort(D.vertices()[:, 0]), [-0.75, 1.5])
    assert S.pontryagin_difference(J).equals(I, tol=1e-12)


def test_lower_dimensional_sets():
    rng = np.random.default_rng(7)
    Qr, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    pts = np.c_[rng.standard_normal((10, 2)), np.zeros(10)] @ Qr.T
    F = Polytope.from_vertices(pts)
    assert F.volume() == 0.0
    Vf = fresh(F).vertices()  # through float cdd: no interior
    assert np.max(nearest_distance(Vf, F.vertices())) < 1e-9
    assert Vf.shape == F.vertices().shape
    point = Polytope.from_vertices([[1.0, 2.0, 3.0]] * 3)
    assert point.vertices().shape == (1, 3)
    np.testing.assert_allclose(fresh(point).vertices(), [[1.0, 2.0, 3.0]], atol=1e-12)


def test_equals_is_not_fooled():
    B = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    assert B.equals(fresh(B).minimal())
    assert not B.equals(Polytope.from_box([-1.0, -1.0], [1.0, 1.0 + 1e-5]))
    assert not B.equals(Polytope.empty(2))
    assert Polytope.empty(2).equals(B.intersect(Polytope.from_box([3, 3], [4, 4])))


def test_polytope_is_immutable():
    B = Polytope.from_box([0.0], [1.0])
    with pytest.raises(AttributeError):
        B.A = np.eye(1)
    with pytest.raises(ValueError):
        B.A[0, 0] = 3.0
    A = np.eye(2)
    P = Polytope(A, [1.0, 1.0])
    A[0, 0] = 5.0  # the caller's array is copied
    assert P.A[0, 0] == 1.0
    assert "Polytope(dim=2" in repr(P)


# ------------------------------------------------------------------------------------------------
# zonotopes


def corners(Z):
    p = Z.generators.shape[1]
    S = np.array(list(itertools.product([-1.0, 1.0], repeat=p)))
    return Z.center + S @ Z.generators.T


@pytest.mark.parametrize("n, p", [(2, 5), (3, 4), (3, 7), (4, 5)])
def test_zonotope_support_against_corners_and_polytope(rng, n, p):
    Z = Zonotope(rng.standard_normal(n), rng.standard_normal((n, p)))
    C = corners(Z)
    D = directions(rng, n, 200)
    hZ = Z.support(D)
    np.testing.assert_allclose(hZ, np.max(D @ C.T, axis=1), atol=1e-12)
    P = Z.to_polytope()
    np.testing.assert_allclose(P.support(D), hZ, atol=1e-10)
    assert P.equals(Polytope.from_vertices(C), tol=1e-10)
    # the vertices of the H-representation are corners
    assert np.max(nearest_distance(P.vertices(), C)) < 1e-9


def test_zonotope_operations(rng):
    Z1 = Zonotope(rng.standard_normal(3), rng.standard_normal((3, 3)))
    Z2 = Zonotope.from_box([-0.1, -0.2, -0.3], [0.1, 0.2, 0.3])
    M = rng.standard_normal((2, 3))
    D3, D2 = directions(rng, 3, 50), directions(rng, 2, 50)
    np.testing.assert_allclose(Z1.minkowski_sum(Z2).support(D3), Z1.support(D3) + Z2.support(D3))
    np.testing.assert_allclose(Z1.linear_map(M).support(D2), Z1.support(D2 @ M))
    assert Z1.minkowski_sum(Z2).order == pytest.approx(2.0)
    mixed = Z1.minkowski_sum(Z2.to_polytope())
    np.testing.assert_allclose(mixed.support(D3), Z1.support(D3) + Z2.support(D3), atol=1e-10)
    np.testing.assert_allclose(Z2.to_polytope().vertices().max(axis=0), [0.1, 0.2, 0.3], atol=1e-12)


def test_zonotope_membership_against_polytope(rng):
    Z = Zonotope(rng.standard_normal(2), rng.standard_normal((2, 4)))
    P = Z.to_polytope()
    X = Z.center + 3.0 * rng.standard_normal((150, 2))
    X = X[np.abs(signed_distance(P, X)) > 1e-6]
    np.testing.assert_array_equal(Z.contains(X), P.contains(X))
    assert Z.contains(Z.center)


def test_degenerate_zonotope():
    Z = Zonotope([1.0, 1.0, 1.0], [[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # a planar parallelogram
    P = Z.to_polytope()
    assert P.equals(Polytope.from_vertices(corners(Z)), tol=1e-10)
    assert P.volume() == 0.0
    np.testing.assert_array_equal(Z.contains([[1, 1, 1], [2, 3, 2], [2, 2, 2]]), [1, 1, 0])
    segment = Zonotope([0.0, 0.0], [[1.0, 2.0], [1.0, 2.0]])  # parallel generators
    np.testing.assert_allclose(np.sort(segment.to_polytope().vertices()[:, 0]), [-3.0, 3.0])


# ------------------------------------------------------------------------------------------------
# property tests


# coordinates on a 1/64 grid: sets are either exactly degenerate or clearly not (sets thinner
# than the tolerance but not lower-dimensional are a documented limit of float vertex enumeration)
coords = st.integers(-640, 640).map(lambda k: k / 64.0)


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float64, (6, 2), elements=coords),
    arrays(np.float64, (5, 2), elements=coords),
    arrays(np.float64, (8, 2), elements=st.floats(-1.0, 1.0, width=64)),
)
def test_property_support_of_sums_adds(V1, V2, D):
    P, Q = Polytope.from_vertices(V1), Polytope.from_vertices(V2)
    S = fresh(P.minkowski_sum(Q))
    scale = 1.0 + np.abs(V1).max() + np.abs(V2).max()
    np.testing.assert_allclose(
        S.support(D), np.max(D @ V1.T, axis=1) + np.max(D @ V2.T, axis=1), atol=1e-9 * scale
    )


@settings(max_examples=30, deadline=None)
@given(
    arrays(np.float64, (3,), elements=coords),
    arrays(np.float64, (3, 4), elements=st.integers(-128, 128).map(lambda k: k / 64.0)),
)
def test_property_zonotope_polytope_support(c, G):
    Z = Zonotope(c, G)
    D = np.vstack([np.eye(3), -np.eye(3), [[1.0, 1.0, 1.0], [1.0, -2.0, 0.5]]])
    np.testing.assert_allclose(Z.to_polytope().support(D), Z.support(D), atol=1e-8)


# ------------------------------------------------------------------------------------------------
# bad input


BOX = Polytope.from_box([0.0, 0.0], [1.0, 1.0])


@pytest.mark.parametrize(
    "args, exc, match",
    [
        ((Polytope, [1.0, 2.0], [1.0]), DimensionError, r"A: expected shape \(\?, \?\)"),
        ((Polytope, np.eye(2), [1.0]), DimensionError, "b: expected shape"),
        ((Polytope, np.eye(2), [[1.0], [1.0]]), DimensionError, r"b: expected shape \(\?,\)"),
        ((Polytope, [[np.nan, 0.0]], [1.0]), DimensionError, "A: contains NaN or inf"),
        ((Polytope, [[1.0, 0.0]], [np.inf]), DimensionError, "b: contains NaN or inf"),
        ((Polytope, np.zeros((2, 0)), [1.0, 1.0]), DimensionError, "A: expected shape"),
        ((Polytope, [["a", "b"]], [1.0]), DimensionError, "A: not a numeric"),
        ((Polytope.from_box, [0.0, 0.0], [1.0]), DimensionError, "upper"),
        ((Polytope.from_box, [0.0, 2.0], [1.0, 1.0]), EmptySetError, "lower > upper"),
        ((Polytope.from_vertices, [1.0, 2.0]), DimensionError, r"V: expected shape \(\?, \?\)"),
        ((Polytope.from_vertices, np.zeros((0, 2))), DimensionError, "V: expected shape"),
        ((Polytope.from_vertices, [[0.0, np.nan]]), DimensionError, "V: contains NaN or inf"),
        ((BOX.support, [1.0, 0.0, 0.0]), DimensionError, "directions"),
        ((BOX.support, [[1.0, np.nan]]), DimensionError, "directions: contains NaN or inf"),
        ((BOX.contains, np.zeros((3, 3))), DimensionError, "points"),
        ((BOX.linear_map, np.eye(3)), DimensionError, "M: expected shape"),
        ((BOX.linear_map, [1.0, 0.0]), DimensionError, r"M: expected shape \(\?, \?\)"),
        ((BOX.preimage, np.eye(3)), DimensionError, "M: expected shape"),
        ((BOX.minkowski_sum, Polytope.from_box([0.0], [1.0])), DimensionError, "other"),
        ((BOX.intersect, "box"), DimensionError, "other: expected a Polytope"),
        ((Zonotope, [0.0, 0.0], np.eye(3)), DimensionError, "generators"),
        ((Zonotope, [np.nan, 0.0], np.eye(2)), DimensionError, "center: contains NaN or inf"),
        ((Zonotope, [[0.0, 0.0]], np.eye(2)), DimensionError, r"center: expected shape \(\?,\)"),
        ((Zonotope(np.zeros(2), np.eye(2)).support, [1.0]), DimensionError, "directions"),
        ((Polytope.empty, 0), DimensionError, "n:"),
    ],
)
def test_bad_input(args, exc, match):
    fn, *rest = args
    with pytest.raises(exc, match=match):
        fn(*rest)


# ------------------------------------------------------------------------------------------------
# regression (reference notes, section 8)


def test_regression_three_step_reachable_set_tightening():
    """A 3-step reachable-set-like sum of nearly coplanar rotated boxes in 3-D.

    A naive polytope on float cdd alone (vertices → facets → vertices) tightened ``E`` by this
    set with errors of centimetres. Here the tightened offsets must match the support-function
    formula ``b_E - sum_j |a_iᵀ Phi_j G_W| 1`` to 1e-9, also when the sum's vertices are
    enumerated again from its H-representation.
    """
    w = np.array([0.0035, 0.0035, 0.00436])
    W = Polytope.from_box(-w, w)
    A1 = np.array([[1.0, 0.05, 0.0], [-0.05, 1.0, 0.3], [0.0, 0.0, 1.0]])
    maps = [np.eye(3), A1 @ rot(0.01, 2), A1 @ A1 @ rot(0.02, 0) @ rot(0.015, 1)]
    R = W.linear_map(maps[0])
    for Phi in maps[1:]:
        R = R.minkowski_sum(W.linear_map(Phi))
    e = np.array([0.5, 0.5, 0.349])
    E = Polytope.from_box(-e, e)
    G = np.hstack([Phi @ np.diag(w) for Phi in maps])
    formula = E.b - np.abs(E.A @ G).sum(axis=1)  # (26): b - h_R(a_i)
    for Rk in (R, fresh(R)):
        tightened = E.pontryagin_difference(Rk)
        assert tightened.A.shape == (6, 3)
        np.testing.assert_allclose(tightened.support(E.A), formula, atol=1e-9, rtol=0)
    # the sum itself: support against the zonotope formula, also re-enumerated
    D = directions(np.random.default_rng(3), 3, 500)
    hZ = Zonotope(np.zeros(3), G).support(D)
    np.testing.assert_allclose(R.support(D), hZ, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fresh(R).support(D), hZ, atol=1e-9, rtol=0)
    assert R.equals(Zonotope(np.zeros(3), G).to_polytope(), tol=1e-10)


@pytest.mark.parametrize("thickness", [1e-6, 1e-8, 3e-9])
def test_thin_sets_keep_their_vertices(thickness):
    """Float cdd merges vertices closer than its zero tolerance: a thin box must still have all
    eight vertices and the right support function when enumerated from its H-representation."""
    Qr, _ = np.linalg.qr(np.random.default_rng(5).standard_normal((3, 3)))
    B = Polytope.from_box([0.0, 0.0, 0.0], [1.0, 1.0, thickness]).linear_map(Qr)
    Bf = fresh(B)
    assert Bf.vertices().shape == (8, 3)
    D = directions(np.random.default_rng(6), 3, 100)
    np.testing.assert_allclose(Bf.support(D), B.support(D), atol=1e-12, rtol=0)
    assert Bf.volume() == pytest.approx(thickness, rel=1e-6)


def test_polytope_pickles_through_its_constructor():
    import pickle

    P = Polytope.from_vertices(np.random.default_rng(3).normal(size=(9, 3)))
    Q = pickle.loads(pickle.dumps(P))
    assert Q.equals(P) and np.array_equal(Q.A, P.A) and np.array_equal(Q.b, P.b)
