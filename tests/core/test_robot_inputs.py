"""The input set U_k (tubempc.robot.inputs) against brute force over e_θ."""

import numpy as np
import pytest

from tubempc.errors import DimensionError
from tubempc.robot.error import tracks_from_u
from tubempc.robot.inputs import (
    design_input_set,
    design_input_set_arrays,
    input_set,
    input_set_arrays,
    input_set_normals,
    input_set_offsets,
)

B = 0.5
VMAX = 2.0
TH = np.deg2rad(20.0)


@pytest.fixture
def rng():
    return np.random.default_rng(99)


def _brute_in_set(u, v_r, v_l, slip, n_theta=201):
    """u (p, 2) → in-set bool: |V| <= vmax for every e_θ on a grid of [-θmax, θmax]."""
    ok = np.ones(u.shape[0], bool)
    for th in np.linspace(-TH, TH, n_theta):
        V = tracks_from_u(u, np.full(u.shape[0], th), v_r, v_l, slip, B)
        ok &= np.all(np.abs(V) <= VMAX + 1e-12, axis=1)
    return ok


@pytest.mark.parametrize(
    "v_r, v_l, slip",
    [(0.1, 1.4, (0.1, 0.1)), (1.4, 1.4, (0.3, 0.0)), (0.7, 0.2, (0.16, 0.2)), (1.0, 1.0, (0, 0))],
)
def test_membership_matches_brute_force(rng, v_r, v_l, slip):
    slip = np.array(slip)
    A, b = input_set_arrays(np.array([v_r]), np.array([v_l]), slip, B, VMAX, TH)
    assert A.shape == (1, 8, 2) and b.shape == (1, 8)
    u = rng.uniform([-4, -12], [4, 12], size=(4000, 2))
    ours = np.all(u @ A[0].T <= b[0], axis=1)
    brute = _brute_in_set(u, v_r, v_l, slip)
    # the grid contains ±θmax and 0, so the two agree except within round-off of a facet
    margin = np.min(np.abs(u @ A[0].T - b[0]), axis=1)
    mismatch = ours != brute
    assert np.all(margin[mismatch] < 1e-9)
    assert 0.05 < ours.mean() < 0.95  # a non-trivial test


def test_polytope_version(rng):
    P = input_set(0.5, 1.2, np.array([0.1, 0.15]), B, VMAX, TH)
    A, b = input_set_arrays(np.array([0.5]), np.array([1.2]), np.array([0.1, 0.15]), B, VMAX, TH)
    np.testing.assert_array_equal(P.A, A[0])
    np.testing.assert_array_equal(P.b, b[0])
    u = rng.uniform(-3, 3, size=(200, 2))
    np.testing.assert_array_equal(P.contains(u), np.all(u @ A[0].T <= b[0] + 1e-12, axis=1))


def test_arrays_vectorised_with_constant_normals(rng):
    N = 6
    vr, vl = rng.uniform(0.1, 1.4, N), rng.uniform(0.1, 1.4, N)
    slip = rng.uniform(0, 0.3, (N, 2))
    A, b = input_set_arrays(vr, vl, slip, B, VMAX, TH)
    assert A.shape == (N, 8, 2) and b.shape == (N, 8)
    assert not A.flags.writeable
    for j in range(N):
        np.testing.assert_array_equal(A[j], input_set_normals(B))
        np.testing.assert_allclose(b[j], input_set_offsets(vr[j], vl[j], slip[j], B, VMAX, TH))


def test_zero_input_is_inside_for_references_in_gamma(rng):
    """u = 0 (the reference itself) is admissible for every γ ∈ Γ and slip up to 0.3."""
    vr, vl = rng.uniform(0.1, 1.4, 100), rng.uniform(0.1, 1.4, 100)
    _, b = input_set_arrays(vr, vl, rng.uniform(0, 0.3, (100, 2)), B, VMAX, TH)
    assert np.all(b > 0)


def test_design_set_is_the_intersection(rng):
    A, b = design_input_set_arrays(0.1, 1.4, (0.0, 0.2), B, VMAX, TH)
    assert A.shape == (8, 2) and b.shape == (8,)
    u = rng.uniform([-1.5, -6], [1.5, 6], size=(3000, 2))
    inside = np.all(u @ A.T <= b, axis=1)
    assert 0.05 < inside.mean() < 0.95
    # contained in every U_k with γ in Γ and slip estimate in the range (random samples)
    vr, vl = rng.uniform(0.1, 1.4, 40), rng.uniform(0.1, 1.4, 40)
    Ak, bk = input_set_arrays(vr, vl, rng.uniform(0.0, 0.2, (40, 2)), B, VMAX, TH)
    for j in range(40):
        assert np.all(u[inside] @ Ak[j].T <= bk[j] + 1e-12)
    # and a point outside violates some vertex/end-point U_k (brute force over the 16 cases)
    outside = u[~inside][:200]
    viol = np.zeros(outside.shape[0], bool)
    for g in [(0.1, 0.1), (0.1, 1.4), (1.4, 0.1), (1.4, 1.4)]:
        for s in [(0.0, 0.0), (0.0, 0.2), (0.2, 0.0), (0.2, 0.2)]:
            viol |= ~_brute_in_set(outside, g[0], g[1], np.array(s), n_theta=3)
    assert np.all(viol)


def test_design_set_polytope_and_wider_slip_range_is_smaller():
    P = design_input_set(0.1, 1.4, (0.0, 0.2), B, VMAX, TH)
    _, b02 = design_input_set_arrays(0.1, 1.4, (0.0, 0.2), B, VMAX, TH)
    _, b03 = design_input_set_arrays(0.1, 1.4, (0.0, 0.3), B, VMAX, TH)
    np.testing.assert_array_equal(P.b, b02)
    assert np.all(b03 < b02)


@pytest.mark.parametrize(
    "args, exc, match",
    [
        (((0.1, 0.2), 0.3, (0.1, 0.1)), DimensionError, "v_r_ref"),
        ((0.1, 0.3, (0.1,)), DimensionError, "slip_est"),
        ((0.1, 0.3, (0.1, 1.0)), ValueError, "slip_est"),
    ],
)
def test_bad_arguments(args, exc, match):
    with pytest.raises(exc, match=match):
        input_set_offsets(*args, B, VMAX, TH)


def test_bad_theta_max():
    with pytest.raises(ValueError, match="theta_max"):
        input_set_offsets(0.1, 0.3, (0.1, 0.1), B, VMAX, np.pi / 2)
