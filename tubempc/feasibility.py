"""Where can the tube MPC start? The feasible set of the nominal MPC (28)-(31).

For a horizon's predicted ``A_{k..k+N-1}`` and input offsets, the nominal QP of
:mod:`tubempc.mpc` is feasible from ``x`` iff there are inputs ``g_0..g_{N-1}`` with

    x_0 = x,  x_{i+1} = A_i x_i + B g_i,
    H_x x_i <= hx_i (i = 1..N),  H_u g_i <= hu_i (i < N),  H_f x_N <= hf,

with the exact tightened offsets (26), (27), (31) of that step (measured nominal state). With the
states eliminated (``x_i = M_i x + C_i g``) this is the polytope ``{(x, g) : G_x x + G_g g <= h}``,
and the feasible set is its projection on ``x``:

- :func:`is_feasible` answers for one ``x`` with one LP;
- :func:`feasible_set` bounds the projection in ``n_directions`` directions by one LP each: the
  returned ``outer`` polytope has the exact supporting half-space in every direction (it contains
  the feasible set and touches it), ``inner`` is the hull of the touching points (contained in
  it); the two close in as directions are added. In 2-D both are drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DimensionError
from .sets import Polytope

__all__ = [
    "FeasibleSet",
    "StartOutsideWarning",
    "nominal_constraints",
    "is_feasible",
    "feasible_set",
]


class StartOutsideWarning(UserWarning):
    """The initial state lies outside the feasible set of the nominal MPC (28)-(31)."""


@dataclass(frozen=True, eq=False)
class FeasibleSet:
    """Outer and inner polytopes of the feasible set (see the module docstring).

    outer : Polytope; inner : ndarray (q, n) points of the set (their hull is inside it);
    directions : (d, n) the directions used; support : (d,) the exact support values.
    """

    outer: Polytope
    inner: np.ndarray
    directions: np.ndarray
    support: np.ndarray


def nominal_constraints(ctrl, A_seq, hu_seq):
    """``(G_x, G_g, h)`` of the nominal MPC's constraints at one step of ``ctrl``
    (an :class:`tubempc.tube_mpc.OnlineTubeMPC`), with its exact tightened offsets."""
    A_seq = np.asarray(A_seq, float)
    hu_seq = np.asarray(hu_seq, float)
    N, n, m = ctrl.N, ctrl.n, ctrl.m
    if A_seq.shape != (N, n, n) or hu_seq.shape != (N, ctrl.H_u.shape[0]):
        raise DimensionError(
            f"A_seq, hu_seq: expected ({N}, {n}, {n}) and ({N}, {ctrl.H_u.shape[0]}), "
            f"got {A_seq.shape} and {hu_seq.shape}"
        )
    hx, hu, hf = ctrl.tightened(A_seq, hu_seq)
    M = np.eye(n)
    C = np.zeros((n, N * m))
    rows_x, rows_g, rhs = [], [], []
    for i in range(N):
        # input i
        Gu = np.zeros((ctrl.H_u.shape[0], N * m))
        Gu[:, i * m : (i + 1) * m] = ctrl.H_u
        rows_x.append(np.zeros((ctrl.H_u.shape[0], n)))
        rows_g.append(Gu)
        rhs.append(hu[i])
        # state i + 1
        M = A_seq[i] @ M
        C = A_seq[i] @ C
        C[:, i * m : (i + 1) * m] += ctrl.B
        H = ctrl.H_x if i + 1 < N else np.vstack([ctrl.H_x, ctrl.H_f])
        h = hx[i + 1] if i + 1 < N else np.concatenate([hx[N], hf])
        rows_x.append(H @ M)
        rows_g.append(H @ C)
        rhs.append(h)
    return np.vstack(rows_x), np.vstack(rows_g), np.concatenate(rhs)


def _lp(c, A_ub, b_ub):
    from scipy.optimize import linprog  # (heavy: scipy's submodules load on first use)

    return linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=(None, None), method="highs")


def is_feasible(ctrl, x0, A_seq, hu_seq, *, tol: float = 1e-9) -> bool:
    """Is the nominal MPC of ``ctrl`` feasible from ``x0`` at this step? One LP."""
    Gx, Gg, h = nominal_constraints(ctrl, A_seq, hu_seq)
    x0 = np.asarray(x0, float)
    if not np.all(np.isfinite(x0)):
        return False
    # minimise the largest violation s: Gg g - s <= h - Gx x0; feasible iff s* <= tol
    k = Gg.shape[1]
    c = np.zeros(k + 1)
    c[-1] = 1.0
    A = np.hstack([Gg, -np.ones((Gg.shape[0], 1))])
    res = _lp(c, A, h - Gx @ x0)
    return bool(res.status == 0 and res.x[-1] <= tol * max(1.0, float(np.abs(h).max())))


def feasible_set(ctrl, A_seq, hu_seq, *, n_directions: int = 64) -> FeasibleSet:
    """Outer and inner bounds of the feasible set from ``n_directions`` support LPs."""
    Gx, Gg, h = nominal_constraints(ctrl, A_seq, hu_seq)
    n = Gx.shape[1]
    if n == 2:
        ang = np.linspace(0.0, 2 * np.pi, n_directions, endpoint=False)
        D = np.column_stack([np.cos(ang), np.sin(ang)])
    else:
        rng = np.random.default_rng(0)
        D = rng.standard_normal((max(n_directions - 2 * n, 0), n))
        D = np.vstack([np.eye(n), -np.eye(n), D / np.linalg.norm(D, axis=1, keepdims=True)])
    G = np.hstack([Gx, Gg])
    sup, pts = [], []
    for d in D:
        res = _lp(-np.concatenate([d, np.zeros(Gg.shape[1])]), G, h)
        if res.status == 2:  # infeasible: the set is empty
            return FeasibleSet(Polytope.empty(n), np.empty((0, n)), D, np.full(len(D), -np.inf))
        if res.status != 0:
            raise DimensionError(f"feasible set: support LP failed ({res.message})")
        sup.append(-res.fun)
        pts.append(res.x[:n])
    sup = np.array(sup)
    return FeasibleSet(Polytope(D, sup), np.array(pts), D, sup)
