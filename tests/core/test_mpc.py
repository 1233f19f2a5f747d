"""The nominal QP (28)-(31): sparse and condensed PIQP formulations against cvxpy."""

import cvxpy as cp
import numpy as np
import pytest
import scipy.linalg as sl

from tubempc.errors import DimensionError
from tubempc.mpc import NominalMPC

TS = 0.35
B = np.array([[TS, 0.0], [0.0, 0.0], [0.0, TS]])
Q = np.diag([1.0, 1.0, 1e-4])
R = np.eye(2)
HX = np.vstack([np.eye(3), -np.eye(3)])
HU = np.array([[1, 0.25], [-1, -0.25], [1, -0.25], [-1, 0.25]])


def robot_A(vr, vl, slip=0.1):
    eps = TS * (1 - slip) * (vr - vl) / 0.5
    return np.array([[1.0, eps, 0.0], [-eps, 1.0, TS * (vr + vl) / 2], [0.0, 0.0, 1.0]])


def problem(rng, N, tight=1.0):
    A_seq = np.array([robot_A(*rng.uniform(0.1, 1.4, 2)) for _ in range(N)])
    P = sl.solve_discrete_are(A_seq[0], B, Q, R)
    hx = np.tile(np.array([0.5, 0.5, 0.35] * 2) * tight, (N + 1, 1))
    hu = np.tile(np.full(4, 0.8) * tight, (N, 1))
    hf = np.array([0.2, 0.2, 0.2] * 2) * tight
    return A_seq, P, hx, hu, hf


def cvxpy_oracle(x0, A_seq, P, hx, hu, hf):
    N = len(A_seq)
    x, g = cp.Variable((N + 1, 3)), cp.Variable((N, 2))
    cons, obj = [x[0] == x0], 0
    for i in range(N):
        cons += [
            x[i + 1] == A_seq[i] @ x[i] + B @ g[i],
            HX @ x[i + 1] <= hx[i + 1],
            HU @ g[i] <= hu[i],
        ]
        obj += cp.quad_form(x[i], Q) + cp.quad_form(g[i], R)
    cons.append(HX @ x[N] <= hf)
    prob = cp.Problem(cp.Minimize(obj + cp.quad_form(x[N], P)), cons)
    prob.solve(solver="CLARABEL")
    return prob.status, g.value


@pytest.mark.parametrize("formulation", ["sparse", "condensed"])
@pytest.mark.parametrize("N", [1, 3, 10])
def test_qp_matches_cvxpy(formulation, N):
    rng = np.random.default_rng(N)
    A_seq, P, hx, hu, hf = problem(rng, N)
    mpc = NominalMPC(B, Q, R, P, HX, HU, HX, N, formulation=formulation)
    for _trial in range(3):
        x0 = rng.uniform(-0.15, 0.15, 3)
        sol = mpc.solve(x0, A_seq, hx, hu, hf)  # second and third solves go through update()
        status, g_ref = cvxpy_oracle(x0, A_seq, P, hx, hu, hf)
        assert status == "optimal" and sol.ok, (status, sol.status)
        np.testing.assert_allclose(sol.g, g_ref, atol=2e-6)
        # the returned nominal trajectory obeys (3)
        for i in range(N):
            np.testing.assert_allclose(sol.x[i + 1], A_seq[i] @ sol.x[i] + B @ sol.g[i], atol=1e-7)
        A_seq = np.array([robot_A(*rng.uniform(0.1, 1.4, 2)) for _ in range(N)])


def test_sparse_and_condensed_agree_with_offsets():
    rng = np.random.default_rng(7)
    N = 6
    A_seq, P, hx, hu, hf = problem(rng, N)
    cx = rng.uniform(-0.02, 0.02, (N + 1, 3))
    cu = rng.uniform(-0.02, 0.02, (N, 2))
    x0 = rng.uniform(-0.1, 0.1, 3)
    s1 = NominalMPC(B, Q, R, P, HX, HU, HX, N).solve(x0, A_seq, hx, hu, hf, cx, cu)
    s2 = NominalMPC(B, Q, R, P, HX, HU, HX, N, formulation="condensed").solve(
        x0, A_seq, hx, hu, hf, cx, cu
    )
    assert s1.ok and s2.ok
    np.testing.assert_allclose(s1.g, s2.g, atol=1e-6)
    # offsets are honoured: H_x (x_i + c_i) <= hx_i
    assert np.all(s1.x[1:] @ HX.T + cx[1:] @ HX.T <= hx[1:] + 1e-7)
    assert np.all(s1.g @ HU.T + cu @ HU.T <= hu + 1e-7)


@pytest.mark.parametrize("formulation", ["sparse", "condensed"])
def test_infeasible_qp_is_reported_not_raised(formulation):
    rng = np.random.default_rng(3)
    N = 4
    A_seq, P, hx, hu, hf = problem(rng, N)
    mpc = NominalMPC(B, Q, R, P, HX, HU, HX, N, formulation=formulation)
    x0 = np.array([0.45, 0.45, 0.3])  # far outside what the terminal set allows in 4 steps
    hf_tiny = np.full(6, 1e-4)
    sol = mpc.solve(x0, A_seq, hx, hu * 0.01, hf_tiny)
    assert not sol.ok and sol.status in {"infeasible", "max_iter", "numerics"}
    # and the solver still works afterwards
    assert mpc.solve(np.zeros(3), A_seq, hx, hu, hf).ok


def test_nan_input_gives_status_not_exception():
    rng = np.random.default_rng(3)
    A_seq, P, hx, hu, hf = problem(rng, 3)
    mpc = NominalMPC(B, Q, R, P, HX, HU, HX, 3)
    sol = mpc.solve(np.array([np.nan, 0, 0]), A_seq, hx, hu, hf)
    assert sol.status == "invalid_input" and not sol.ok


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"N": 0}, "positive integer"),
        ({"N": 3, "Phi": np.eye(2)}, "Phi must have shape"),
        ({"N": 3, "H_u": np.ones((4, 3))}, "H_u must have 2 columns"),
        ({"N": 3, "formulation": "dense"}, "formulation"),
    ],
)
def test_bad_construction(kwargs, match):
    args = dict(B=B, Phi=Q, Lambda=R, P_f=np.eye(3), H_x=HX, H_u=HU, H_f=HX)
    args.update(kwargs)
    with pytest.raises((DimensionError, ValueError), match=match):
        NominalMPC(**args)
