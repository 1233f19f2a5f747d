"""Tracking error and the error model (32)-(33) vs finite differences of the nonlinear model."""

import numpy as np
import pytest

from tubempc.errors import DimensionError
from tubempc.robot.error import (
    A_matrix,
    A_vertices,
    B_matrix,
    error_dynamics,
    reference_velocity,
    tracking_error,
    tracks_from_u,
    u_from_tracks,
    wrap_angle,
)
from tubempc.robot.model import kinematics, plant_step, unicycle_arc

B = 0.5
TS = 0.35


@pytest.fixture
def rng():
    return np.random.default_rng(4321)


def test_wrap_angle_interval():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w[:4], np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


def test_tracking_error_known_cases():
    # reference 1 m ahead along the robot heading (θ = 90°): pure longitudinal error
    e = tracking_error([0.0, 0.0, np.pi / 2], [0.0, 1.0, np.pi / 2])
    np.testing.assert_allclose(e, [1.0, 0.0, 0.0], atol=1e-15)
    # reference 1 m to the robot's left: positive lateral error
    e = tracking_error([0.0, 0.0, 0.0], [0.0, 1.0, 0.3])
    np.testing.assert_allclose(e, [0.0, 1.0, 0.3], atol=1e-15)
    # the heading error is wrapped
    e = tracking_error([0.0, 0.0, 3.0], [0.0, 0.0, -3.0])
    assert e[2] == pytest.approx(2 * np.pi - 6.0)


def test_tracking_error_vectorised(rng):
    p, r = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    e = tracking_error(p, r)
    for j in range(5):
        np.testing.assert_allclose(e[j], tracking_error(p[j], r[j]))
    with pytest.raises(DimensionError, match="ref_pose"):
        tracking_error(p[0], r[0, :2])


def test_error_dynamics_matches_kinematics(rng):
    """ė from the model equals d/dt of tracking_error along the robot's and reference's motion."""
    for _ in range(5):
        pose = rng.normal(size=3)
        ref = pose + rng.normal(scale=0.3, size=3)
        V, slip = rng.uniform(0.2, 1.8, size=2), rng.uniform(0, 0.3, size=2)
        v_r, v_l = rng.uniform(0.1, 1.4, size=2)
        h = 1e-6
        dp, dr = kinematics(pose, V, slip, B), kinematics(ref, [v_r, v_l], [0.0, 0.0], B)
        num = (
            tracking_error(pose + h * dp, ref + h * dr)
            - tracking_error(pose - h * dp, ref - h * dr)
        ) / (2 * h)
        e = tracking_error(pose, ref)
        u = u_from_tracks(V, e[2], v_r, v_l, slip, B)  # the true slip: u describes the motion
        v_ref, w_ref = reference_velocity(v_r, v_l, B)
        np.testing.assert_allclose(error_dynamics(e, u, v_ref, w_ref), num, atol=1e-7)
        np.testing.assert_allclose(error_dynamics(e, u, v_ref, w_ref, TS), e + TS * num, atol=1e-6)


def _jacobians(v_r, v_l, h=1e-6):
    """Central finite differences of the Euler-discretised nonlinear error map at e=0, u=0."""
    v_ref, w_ref = reference_velocity(v_r, v_l, B)
    f = lambda e, u: error_dynamics(e, u, v_ref, w_ref, TS)  # noqa: E731
    Je = np.column_stack(
        [(f(h * d, np.zeros(2)) - f(-h * d, np.zeros(2))) / (2 * h) for d in np.eye(3)]
    )
    Ju = np.column_stack(
        [(f(np.zeros(3), h * d) - f(np.zeros(3), -h * d)) / (2 * h) for d in np.eye(2)]
    )
    return Je, Ju


GAMMAS = [(0.1, 0.1), (0.1, 1.4), (1.4, 0.1), (1.4, 1.4), (0.73, 0.41)]


@pytest.mark.parametrize("v_r, v_l", GAMMAS)
def test_B_matches_jacobian_exactly(v_r, v_l):
    _, Ju = _jacobians(v_r, v_l)
    np.testing.assert_allclose(B_matrix(TS), Ju, atol=1e-9)


@pytest.mark.parametrize("v_r, v_l", GAMMAS)
def test_A_without_slip_is_the_consistent_linearisation(v_r, v_l):
    Je, _ = _jacobians(v_r, v_l)
    np.testing.assert_allclose(A_matrix(v_r, v_l, [0.0, 0.0], TS, B), Je, atol=1e-9)


@pytest.mark.parametrize("v_r, v_l", GAMMAS)
@pytest.mark.parametrize("slip", [(0.1, 0.1), (0.2, 0.05)])
def test_A_with_slip_differs_only_in_epsilon(v_r, v_l, slip):
    """The paper's (33): ρ and the rest match the Jacobian exactly; ε has the (1-ĩ) factors."""
    Je, _ = _jacobians(v_r, v_l)
    A = A_matrix(v_r, v_l, slip, TS, B)
    mask = np.ones((3, 3), bool)
    mask[0, 1] = mask[1, 0] = False
    np.testing.assert_allclose(A[mask], Je[mask], atol=1e-9)  # includes ρ = A[1, 2]
    assert A[1, 2] == pytest.approx(TS * (v_r + v_l) / 2, rel=1e-14)
    eps_consistent = Je[0, 1]
    assert Je[1, 0] == pytest.approx(-eps_consistent, abs=1e-9)
    diff = -TS * (slip[0] * v_r - slip[1] * v_l) / B
    assert A[0, 1] - eps_consistent == pytest.approx(diff, abs=1e-9)
    assert A[1, 0] == -A[0, 1]
    if slip[0] == slip[1]:
        assert A[0, 1] == pytest.approx((1 - slip[0]) * eps_consistent, abs=1e-9)


def test_consistent_model_matches_sampled_plant_to_second_order():
    """The real sampled map (slipping plant, exact reference arcs) → Euler model, error O(Ts²)."""
    v_r, v_l, slip = 1.1, 0.6, np.array([0.1, 0.1])

    def jac(Ts):
        A_cons = A_matrix(v_r, v_l, [0.0, 0.0], Ts, B)
        v_ref, w_ref = reference_velocity(v_r, v_l, B)
        ref0 = np.array([0.0, 0.0, 0.0])
        ref1 = unicycle_arc(ref0, v_ref, w_ref, Ts)

        def step(e):  # robot placed at error e from ref0, commanded with u = 0 and true slip
            th = ref0[2] - e[2]
            c, s = np.cos(th), np.sin(th)
            pose = np.array([ref0[0] - (c * e[0] - s * e[1]), ref0[1] - (s * e[0] + c * e[1]), th])
            assert np.allclose(tracking_error(pose, ref0), e)
            V = tracks_from_u([0.0, 0.0], e[2], v_r, v_l, slip, B)
            return tracking_error(plant_step(pose, V, slip, Ts, B, 20), ref1)

        h = 1e-6
        J = np.column_stack([(step(h * d) - step(-h * d)) / (2 * h) for d in np.eye(3)])
        return np.abs(J - A_cons).max()

    d1, d2 = jac(0.2), jac(0.1)
    assert d1 < 0.2**2 * 3.0
    assert 3.0 < d1 / d2 < 5.0  # second order in Ts


def test_A_matrix_vectorised_and_shapes():
    vr, vl = np.array([0.1, 0.5, 1.4]), np.array([1.4, 0.5, 0.1])
    A = A_matrix(vr, vl, [0.1, 0.1], TS, B)
    assert A.shape == (3, 3, 3)
    for j in range(3):
        np.testing.assert_array_equal(A[j], A_matrix(vr[j], vl[j], [0.1, 0.1], TS, B))
    A2 = A_matrix(vr, vl, np.array([[0.1, 0.1], [0.0, 0.2], [0.3, 0.0]]), TS, B)
    np.testing.assert_allclose(A2[1], A_matrix(0.5, 0.5, [0.0, 0.2], TS, B))
    with pytest.raises(DimensionError, match="slip_est"):
        A_matrix(vr, vl, np.zeros((2, 2)), TS, B)
    with pytest.raises(DimensionError, match="v_r_ref"):
        A_matrix(vr, vl[:2], [0.1, 0.1], TS, B)


def test_A_vertices_contain_interior_references(rng):
    V = A_vertices(0.1, 1.4, 0.1, TS, B)
    assert V.shape == (4, 3, 3)
    np.testing.assert_allclose(V[1], A_matrix(0.1, 1.4, [0.1, 0.1], TS, B))
    for _ in range(10):
        g = rng.uniform(0.1, 1.4, size=2)
        lam = (
            np.array(
                [
                    (1.4 - g[0]) * (1.4 - g[1]),
                    (1.4 - g[0]) * (g[1] - 0.1),
                    (g[0] - 0.1) * (1.4 - g[1]),
                    (g[0] - 0.1) * (g[1] - 0.1),
                ]
            )
            / 1.3**2
        )  # bilinear weights: A is affine in γ, so these reproduce A(γ)
        np.testing.assert_allclose(
            np.tensordot(lam, V, axes=1), A_matrix(g[0], g[1], [0.1, 0.1], TS, B), atol=1e-12
        )


def test_input_maps_round_trip(rng):
    n = 50
    u = rng.normal(size=(n, 2))
    eth = rng.uniform(-0.4, 0.4, size=n)
    vr, vl = rng.uniform(0.1, 1.4, size=n), rng.uniform(0.1, 1.4, size=n)
    slip = rng.uniform(0, 0.3, size=(n, 2))
    V = tracks_from_u(u, eth, vr, vl, slip, B)
    assert V.shape == (n, 2)
    np.testing.assert_allclose(u_from_tracks(V, eth, vr, vl, slip, B), u, atol=1e-12)
    np.testing.assert_allclose(
        tracks_from_u(u_from_tracks(V, eth, vr, vl, slip, B), eth, vr, vl, slip, B), V, atol=1e-12
    )


def test_zero_input_reproduces_reference_with_slip_compensation():
    V = tracks_from_u([0.0, 0.0], 0.0, 1.2, 0.4, [0.2, 0.0], B)
    np.testing.assert_allclose(V, [1.2 / 0.8, 0.4])


def test_one_robot_s_formulas_on_floats_give_the_array_path_s_bits(rng):
    """One robot's step runs the formulas on plain floats (``tubempc.robot.error.SMALL``); a
    batch of one (a 2-D argument, a slip per step) runs them on arrays: the same bits."""
    from tubempc.robot import error
    from tubempc.robot.inputs import input_set_offsets

    for _ in range(300):
        N = int(rng.integers(1, error.SMALL + 1))
        pose, ref = rng.uniform(-9, 9, 3), rng.uniform(-9, 9, 3)
        vr, vl = rng.uniform(-2, 2, N), rng.uniform(-2, 2, N)
        slip, u = rng.uniform(0, 0.9, 2), rng.uniform(-1, 1, 2)
        per_step = np.tile(slip, (N, 1))
        assert error._floats_of(pose, 3) is not None and error._small_vector(vr) is not None
        assert np.array_equal(tracking_error(pose, ref), tracking_error(pose[None], ref[None])[0])
        assert np.array_equal(A_matrix(vr, vl, slip, TS, B), A_matrix(vr, vl, per_step, TS, B))
        assert np.array_equal(input_set_offsets(vr, vl, slip, B, 2.0, 0.35),
                              input_set_offsets(vr, vl, per_step, B, 2.0, 0.35))  # fmt: skip
        e_th = np.float64(rng.uniform(-1, 1))
        one = tracks_from_u(u, e_th, vr[0], vl[0], slip, B)
        assert np.array_equal(one, tracks_from_u(u[None], [e_th], vr[:1], vl[:1], slip[None],
                                                 B)[0])  # fmt: skip
    # beyond SMALL values, or another dtype: the array path, the same answers
    vr = rng.uniform(-2, 2, error.SMALL + 1)
    assert error._small_vector(vr) is None and A_matrix(vr, vr, slip, TS, B).shape == (17, 3, 3)
    assert np.array_equal(tracking_error(pose.astype(np.float32), ref),
                          tracking_error(pose.astype(np.float32)[None], ref[None])[0])  # fmt: skip
    with pytest.raises(ValueError, match="slip_est must be < 1"):
        input_set_offsets(vr[:3], vr[:3], np.array([0.2, 1.0]), B, 2.0, 0.35)
