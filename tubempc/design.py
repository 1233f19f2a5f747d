"""Offline design: the Lyapunov LMI (17)-(18) and the maximal robust invariant set (25).

Everything here is generic linear-algebra over a matrix polytope
``conv{A^1, ..., A^J}`` with a common input matrix ``B``; nothing is robot-specific
(the robot's vertex matrices are built in :mod:`tubempc.robot`).

- :func:`lyapunov_lmi` solves (18) subject to (17) at every vertex and verifies (15)
  on the solution with plain numpy, independently of the solver.
- :func:`terminal_cost` is the same LMI with the MPC weights ``(Phi, Lambda)``: the
  terminal cost ``Upsilon(x) = x^T P x`` of section 3.3.
- :func:`explicit_vertex_gains` evaluates the explicit gain (23) at the vertices.
- :func:`maximal_rpi` runs the one-step-operator iteration (25) of section 3.3.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tubempc._checks import check_array
from tubempc.errors import (
    DesignError,
    DesignInaccurateError,
    DesignInfeasibleError,
    DimensionError,
    EmptySetError,
)
from tubempc.sets import Polytope

__all__ = [
    "LMIResult",
    "RPIResult",
    "lyapunov_lmi",
    "terminal_cost",
    "explicit_vertex_gains",
    "maximal_rpi",
]

# Clarabel's defaults (1e-8) leave about 1e-7 relative error in P against the Riccati
# solution on the robot's badly scaled Q = diag(1, 1, 1e-4); 1e-10 brings it to ~1e-9
# and costs a few more interior-point iterations (the problem is tiny).
_CLARABEL_SETTINGS = {
    "tol_gap_abs": 1e-10,
    "tol_gap_rel": 1e-10,
    "tol_feas": 1e-10,
    "tol_ktratio": 1e-8,
    "max_iter": 500,
}
_SCS_SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000}
_SOLVER_SETTINGS = {"CLARABEL": _CLARABEL_SETTINGS, "SCS": _SCS_SETTINGS}
_DEFAULT_SOLVERS = ("CLARABEL", "SCS")
# HiGHS feasibility tolerances for the support LPs (defaults 1e-7 are too loose for tol=1e-9).
_HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class LMIResult:
    """Solution of the LMI (17)-(18).

    Attributes
    ----------
    P : ndarray (n, n)
        Lyapunov matrix ``P = S^{-1}`` (symmetrised).
    S : ndarray (n, n)
        The LMI variable ``S = P^{-1}``.
    Y : ndarray (J, m, n)
        The LMI variables ``Y^j = kappa^j S``.
    gains : ndarray (J, m, n)
        Vertex gains ``kappa^j = Y^j S^{-1}``.
    objective : float
        ``tr(P)`` of the returned ``P`` (the objective of (18)).
    status : str
        cvxpy status of the accepted solve (``"optimal"`` or ``"optimal_inaccurate"``).
    solver : str
        Solver that produced the solution.
    max_violation : float
        ``max_j lambda_max(L^j)`` with ``L^j`` the left side of (15) moved to one side,
        ``L^j = A_cl^jT P A_cl^j - P + Q + kappa^jT R kappa^j`` (must be <= 0 up to the
        verification tolerance).
    solve_time_s : float
        Wall time of the solver call(s), seconds.
    """

    P: np.ndarray
    S: np.ndarray
    Y: np.ndarray
    gains: np.ndarray
    objective: float
    status: str
    solver: str
    max_violation: float
    solve_time_s: float


@dataclass(frozen=True, eq=False)
class RPIResult:
    """Result of the iteration (25).

    Attributes
    ----------
    set : Polytope
        The last iterate: the maximal robust invariant set when ``status == "converged"``,
        an outer approximation of it (not invariant) when ``"max_iter"``, and an empty
        polytope when ``"empty"``.
    converged : bool
        ``Omega_{k+1} = Omega_k`` was reached.
    empty : bool
        An iterate was empty (so the maximal RPI set is empty).
    iterations : int
        Number of one-step updates computed, including the last one (which showed no
        change when converged).
    status : str
        ``"converged"``, ``"empty"`` or ``"max_iter"``.
    facet_counts : tuple of int
        Facets of ``Omega_0, Omega_1, ...`` after redundancy removal (an empty iterate
        counts as 0).
    """

    set: Polytope
    converged: bool
    empty: bool
    iterations: int
    status: str
    facet_counts: tuple


# --------------------------------------------------------------------------- checks


def _check_vertices(A_vertices) -> np.ndarray:
    try:
        A = np.asarray(A_vertices, dtype=float)
    except (TypeError, ValueError) as e:
        raise DimensionError("A_vertices: not a numeric array") from e
    if A.ndim == 2:  # a single matrix is a one-vertex polytope
        A = A[None]
    A = check_array(A, "A_vertices", (None, None, None), nonempty=True)
    if A.shape[1] != A.shape[2]:
        raise DimensionError(f"A_vertices: expected shape (J, n, n), got {A.shape}")
    return A


def _check_weight(M, name: str, k: int, *, definite: bool) -> np.ndarray:
    """Symmetric positive (semi)definite weight of size ``(k, k)``."""
    M = check_array(M, name, (k, k), nonempty=True)
    scale = max(1.0, float(np.abs(M).max()))
    if np.abs(M - M.T).max() > 1e-12 * scale:
        raise DimensionError(f"{name}: must be symmetric")
    M = (M + M.T) / 2
    lam = np.linalg.eigvalsh(M).min()
    if definite and lam <= 0:
        raise DimensionError(f"{name}: must be positive definite (min eigenvalue {lam:.3g})")
    if not definite and lam < -1e-12 * scale:
        raise DimensionError(f"{name}: must be positive semidefinite (min eigenvalue {lam:.3g})")
    return M


def _psd_sqrt(M: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric PSD matrix (eigenvalues clipped at 0)."""
    lam, V = np.linalg.eigh(M)
    return (V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T


# --------------------------------------------------------------------------- LMI


def _lmi_problem(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, eps: float,
                 weight: np.ndarray | None = None):
    """The LMI (17)-(18) in the coordinates it is given; ``weight`` is the objective's
    ``tr(weight Z)`` (the identity: the paper's ``tr(P)``)."""
    import cvxpy as cp  # (heavy: cvxpy loads its solvers (~1 s))

    J, n, _ = A.shape
    m = B.shape[1]
    Qh, Rh = _psd_sqrt(Q), _psd_sqrt(R)
    I_n, I_m = np.eye(n), np.eye(m)
    S = cp.Variable((n, n), symmetric=True, name="S")
    Z = cp.Variable((n, n), symmetric=True, name="Z")
    Y = [cp.Variable((m, n), name=f"Y{j}") for j in range(J)]
    # Epigraph of tr(S^{-1}): [[Z, I], [I, S]] >= 0  <=>  Z >= S^{-1} (Schur, S > 0).
    epi = cp.bmat([[Z, I_n], [I_n, S]])
    cons = [S >> eps * I_n, (epi + epi.T) / 2 >> 0]
    Znn, Znm, Zmn = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    for j in range(J):
        AS = A[j] @ S + B @ Y[j]
        M = cp.bmat(
            [
                [S, AS.T, S @ Qh, Y[j].T @ Rh],
                [AS, S, Znn, Znm],
                [Qh @ S, Znn, I_n, Znm],
                [Rh @ Y[j], Zmn, Zmn, I_m],
            ]
        )
        # (17); cvxpy wants a visibly symmetric expression for ">>".
        cons.append((M + M.T) / 2 >> 0)
    objective = cp.trace(Z) if weight is None else cp.trace(weight @ Z)
    return cp.Problem(cp.Minimize(objective), cons), S, Y


def _solve_once(problem, name: str) -> str:
    """One solver call; returns the cvxpy status (any) or raises DesignError if the solver
    itself failed."""
    import cvxpy as cp  # (heavy: cvxpy loads its solvers (~1 s))

    try:
        with warnings.catch_warnings():
            # cvxpy warns on "optimal_inaccurate"; the solution is verified against (15).
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=name, **_SOLVER_SETTINGS.get(name, {}))
    except cp.error.SolverError as e:
        raise DesignError(str(e)) from e
    return problem.status


def _verify_15(A, B, Q, R, P, K) -> np.ndarray:
    """``lambda_max`` of ``A_cl^T P A_cl - P + Q + K^T R K`` at every vertex, (15)."""
    Acl = A + B @ K  # (J, n, n)
    L = np.swapaxes(Acl, 1, 2) @ P @ Acl - P + Q + np.swapaxes(K, 1, 2) @ R @ K
    L = (L + np.swapaxes(L, 1, 2)) / 2
    return np.linalg.eigvalsh(L)[:, -1]


def _unstabilisable_vertex(A: np.ndarray, B: np.ndarray, Q: np.ndarray):
    """A vertex with a mode that ``B`` cannot move (PBH test) and that (15) cannot allow, or
    None: ``|lambda| > 1``, or ``|lambda| = 1`` when ``Q`` is positive definite.

    Such a mode stays an eigenvalue of ``A^j + B kappa^j`` for every gain: with ``w`` its left
    eigenvector, (17) gives ``(1 - |lambda|^2) w^H S w >= w^H S Q S w``, impossible for
    ``|lambda| > 1``, and for ``|lambda| = 1`` when ``Q > 0``. So it certifies infeasibility.
    """
    J, n, _ = A.shape
    marginal_ok = np.linalg.eigvalsh(Q).min() <= 1e-12 * max(1.0, float(np.abs(Q).max()))
    for j in range(J):
        for lam in np.linalg.eigvals(A[j]):
            limit = 1.0 + 1e-9 if marginal_ok else 1.0 - 1e-9
            if abs(lam) < limit:
                continue
            M = np.hstack([lam * np.eye(n) - A[j], B.astype(complex)])
            if np.linalg.matrix_rank(M, tol=1e-9 * max(1.0, np.abs(M).max())) < n:
                return j, complex(lam)
    return None


def _scaling_guess(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A guess of ``P``'s diagonal for the state scaling: the largest diagonal of the vertex
    Riccati solutions (ones where no vertex has one)."""
    from scipy.linalg import solve_discrete_are  # (heavy: scipy's submodules load on first use)

    Qr = Q + 1e-9 * max(1.0, float(np.abs(Q).max())) * np.eye(Q.shape[0])
    diags = []
    for Aj in A:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                Pj = solve_discrete_are(Aj, B, Qr, R)
        except (ValueError, np.linalg.LinAlgError):
            continue
        d = np.diag(Pj)
        if np.all(np.isfinite(d)) and np.all(d > 0):
            diags.append(d)
    return np.max(diags, axis=0) if diags else np.ones(A.shape[1])


def _scalings(d_P: np.ndarray, B: np.ndarray, R: np.ndarray, P_diag_B: np.ndarray):
    """State scaling ``T`` (``x = T z``, unit diagonal of ``P`` in ``z``) and input scaling
    ``D`` (``u = D v``, unit diagonal of ``R + B^T P B`` in ``v``), both diagonal."""
    T = 1.0 / np.sqrt(d_P)
    D = 1.0 / np.sqrt(np.diag(R) + P_diag_B)
    return T, D


def _solve_scaled(A, B, Q, R, eps, name, T, D):
    """Solve (17)-(18) in the scaled coordinates ``x = T z``, ``u = D v``; return the
    status and ``(S, Y)`` mapped back to the original coordinates (or None).

    In ``z``: ``A_z = T^-1 A T``, ``B_z = T^-1 B D``, ``Q_z = T Q T``, ``R_z = D R D``, and
    ``P = T^-1 P_z T^-1``, so ``tr(P) = tr(T^-2 P_z)``: the objective ``tr(T^-2 Z)`` (scaled
    by a positive constant) has the same minimiser as the paper's ``tr(P)``.
    """
    Ti = 1.0 / T
    Az = Ti[None, :, None] * A * T[None, None, :]
    Bz = Ti[:, None] * B * D[None, :]
    Qz = T[:, None] * Q * T[None, :]
    Rz = D[:, None] * R * D[None, :]
    unit = bool(np.all(T == 1.0) and np.all(D == 1.0))
    # as given: the paper's tr(Z) itself; scaled: tr(T^-2 Z) / tr(T^-2), the same minimiser
    weight = None if unit else np.diag(Ti**2 / np.sum(Ti**2))
    problem, S_var, Y_var = _lmi_problem(Az, Bz, Qz, Rz, eps, weight)
    status = _solve_once(problem, name)
    if S_var.value is None or any(y.value is None for y in Y_var):
        return status, None
    Sz = (S_var.value + S_var.value.T) / 2
    S = T[:, None] * Sz * T[None, :]  # S = P^-1 = T S_z T
    Y = np.stack([D[:, None] * y.value * T[None, :] for y in Y_var])  # Y = kappa S
    return status, (S, Y)


def _bound_15(Q, R, K, P, verify_tol: float) -> np.ndarray:
    """The accepted ``lambda_max`` of (15) per vertex: the numerical tolerance
    ``verify_tol * max(1, ||P||_2)``, but never more than half the decrease (15) must give,
    ``lambda_min(Q + kappa^jT R kappa^j) / 2`` where that is positive — so a large ``P`` cannot
    make a violation that comes from ``Q`` look like rounding."""
    tol = verify_tol * max(1.0, float(np.linalg.norm(P, 2)))
    M = Q + np.swapaxes(K, 1, 2) @ R @ K
    floor = np.linalg.eigvalsh((M + np.swapaxes(M, 1, 2)) / 2)[:, 0]
    return np.where(floor > 0, np.minimum(tol, floor / 2), tol)


def _candidate(A, B, Q, R, S, Y):
    """P, kappa and the lambda_max of (15) of a returned ``(S, Y)``; None if ``S`` is not
    positive definite."""
    S = (S + S.T) / 2
    if not np.all(np.isfinite(S)) or np.linalg.eigvalsh(S).min() <= 0:
        return None
    P = np.linalg.inv(S)
    P = (P + P.T) / 2
    # kappa^j = Y^j S^{-1}: solve with S rather than multiply by its inverse.
    K = np.linalg.solve(S, np.swapaxes(Y, 1, 2)).swapaxes(1, 2)
    return S, P, K, _verify_15(A, B, Q, R, P, K)


_INFEASIBLE = ("infeasible", "infeasible_inaccurate")
_SCALINGS = ("auto", "none")


def lyapunov_lmi(
    A_vertices,
    B,
    Q,
    R,
    *,
    solver: str | None = None,
    verify_tol: float = 1e-6,
    eps: float = 1e-9,
    scaling: str = "auto",
    rescale: int = 2,
) -> LMIResult:
    """Common Lyapunov matrix and vertex gains, eqs. (17)-(18) of the paper.

    Solves

    .. math::
        \\min_{S, Y^j} \\operatorname{tr}(S^{-1}) \\quad \\text{s.t. (17) at every vertex } j,

    with ``S = P^{-1}`` and ``Y^j = kappa^j S``. The objective ``tr(P) = tr(S^{-1})`` is
    convex but not linear in ``S``; it is written as its epigraph: an auxiliary
    symmetric ``Z`` with ``[[Z, I], [I, S]] >= 0``, which for ``S > 0`` is equivalent
    to ``Z >= S^{-1}`` (Schur complement), and ``tr(Z)`` is minimised. ``S >= eps I``
    keeps ``S`` away from singular.

    Conditioning (``scaling="auto"``). The problem is solved as given first; when the solver
    reports anything but ``"optimal"`` for it, or its answer fails the check of (15), it is
    solved again in scaled coordinates ``x = T z``, ``u = D v``: diagonal ``T`` chosen so
    that ``P`` has a unit diagonal in ``z`` (first guess: the largest diagonal of the vertex
    Riccati solutions) and ``D`` so that ``R + B^T P B`` has one in ``v``. The objective
    becomes ``tr(T^-2 Z)``, whose minimiser is the same ``P`` (see ``docs/design.md``). If
    that answer fails the check too, the scaling is taken afresh from the returned ``P``
    (at most ``rescale`` times) before the next solver is tried. An infeasibility status is
    believed only on the conditioned problem. ``scaling="none"`` solves the problem as
    given, once per solver.

    After the solve, (15) is checked with numpy at every vertex, on the unscaled answer:
    ``lambda_max(A_cl^jT P A_cl^j - P + Q + kappa^jT R kappa^j) <= verify_tol * max(1, ||P||_2)``
    with ``A_cl^j = A^j + B kappa^j``, and never more than half of
    ``lambda_min(Q + kappa^jT R kappa^j)`` where that is positive.

    Parameters
    ----------
    A_vertices : array_like (J, n, n)
        Vertices ``A^j`` of the matrix polytope (a single ``(n, n)`` matrix is one vertex).
    B : array_like (n, m)
        Input matrix (common to all vertices).
    Q : array_like (n, n)
        State weight, symmetric positive semidefinite (positive definite in the paper).
    R : array_like (m, m)
        Input weight, symmetric positive definite.
    solver : str, optional
        cvxpy solver name. By default Clarabel, then SCS if Clarabel fails to solve or
        its solution fails the check of (15).
    verify_tol : float
        Relative tolerance of the check of (15).
    eps : float
        Lower bound ``S >= eps I`` (in the scaled coordinates).
    scaling : {"auto", "none"}
        Conditioning of the LMI (above).
    rescale : int
        Rescaling rounds after a failed check, per solver (``scaling="auto"`` only).

    Returns
    -------
    LMIResult

    Raises
    ------
    DimensionError
        Inconsistent shapes, non-symmetric or indefinite weights, a bad option.
    DesignInfeasibleError
        The LMI has no solution: a vertex with a mode no gain moves (PBH test), or the
        solver's infeasibility status for the homogeneous stabilisation LMI, a scale-free
        necessary condition of (17), once the design LMI found no verified answer.
    DesignInaccurateError
        The solvers returned an answer, but none passes the check of (15); the error
        carries the smallest ``lambda_max`` found (``margin``) and the bound.
    DesignError
        Both of the above subclass it; also raised when the solvers themselves fail.

    Notes
    -----
    With one vertex the optimum is the stabilising solution of the discrete algebraic
    Riccati equation and ``kappa`` the LQR gain (the tests check this).
    """
    A = _check_vertices(A_vertices)
    J, n, _ = A.shape
    B = check_array(B, "B", (n, None), nonempty=True)
    m = B.shape[1]
    Q = _check_weight(Q, "Q", n, definite=False)
    R = _check_weight(R, "R", m, definite=True)
    if not verify_tol > 0:
        raise DimensionError("verify_tol: must be positive")
    if scaling not in _SCALINGS:
        raise DimensionError(f"scaling: expected one of {_SCALINGS}, got {scaling!r}")
    if isinstance(rescale, bool) or not isinstance(rescale, (int, np.integer)) or rescale < 0:
        raise DimensionError("rescale: must be a non-negative integer")
    solvers = _DEFAULT_SOLVERS if solver is None else (str(solver).upper(),)
    if solver is not None:
        import cvxpy as cp  # (heavy: cvxpy loads its solvers (~1 s))

        if solvers[0] not in cp.installed_solvers():
            raise DimensionError(
                f"solver: {solver!r} is not installed (installed: "
                f"{', '.join(cp.installed_solvers())})"
            )

    bad = _unstabilisable_vertex(A, B, Q)
    if bad is not None:
        j, lam = bad
        raise DesignInfeasibleError(
            f"LMI (17)-(18) is infeasible: vertex {j} has the mode lambda = {lam:.4g} "
            f"(|lambda| = {abs(lam):.4g}) that B cannot move (PBH test), so no gain "
            "kappa^j makes A^j + B kappa^j decrease x^T P x as (15) asks",
            certificate={"vertex": j, "eigenvalue": [lam.real, lam.imag]},
        )

    guess = None
    if scaling == "auto":
        d_P = _scaling_guess(A, B, Q, R)
        guess = _scalings(d_P, B, R, np.einsum("im,i,im->m", B, d_P, B))
    unit = (np.ones(n), np.ones(m))
    failures, infeasible, best = [], [], None
    t0 = time.perf_counter()

    def result(name, status, S, Y, P, K, lam) -> LMIResult:
        return LMIResult(
            P=_readonly(P),
            S=_readonly(S),
            Y=_readonly(Y),
            gains=_readonly(K),
            objective=float(np.trace(P)),
            status=status,
            solver=name,
            max_violation=float(lam.max()),
            solve_time_s=time.perf_counter() - t0,
        )

    for name in solvers:
        # Attempts: the problem as given; with "auto", then the conditioned problem (first
        # scaling from the vertex Riccati solutions, then from each returned P).
        scalings = [unit] + ([guess] if guess is not None else [])
        rounds = len(scalings) + (rescale if guess is not None else 0)
        accepted = None  # a verified answer whose status is only "optimal_inaccurate"
        for attempt in range(rounds):
            if attempt >= len(scalings):  # no answer to rescale from
                break
            T, D = scalings[attempt]
            conditioned = attempt > 0
            try:
                status, sol = _solve_scaled(A, B, Q, R, eps, name, T, D)
            except DesignError as e:
                failures.append(f"{name}: {e}")
                if conditioned or guess is None:
                    break
                continue
            if status in _INFEASIBLE:
                if conditioned or guess is None:
                    infeasible.append(f"{name}: {status}")
                    break
                continue  # not trusted on the problem as given: condition it first
            cand = None if sol is None else _candidate(A, B, Q, R, *sol)
            if cand is None:
                failures.append(f"{name}: status {status}, no positive definite S returned")
                continue
            S, P, K, lam = cand
            bound = _bound_15(Q, R, K, P, verify_tol)
            worst = int(np.argmax(lam - bound))
            if lam[worst] <= bound[worst]:
                if status == "optimal":
                    return result(name, status, S, np.asarray(sol[1]), P, K, lam)
                accepted = accepted or (name, status, S, np.asarray(sol[1]), P, K, lam)
            else:
                failures.append(
                    f"{name}: solution violates (15) at vertex {worst}: "
                    f"lambda_max = {lam[worst]:.3e} > {bound[worst]:.3e} (status {status})"
                )
                if best is None or lam[worst] / bound[worst] < best[0] / best[1]:
                    best = (float(lam[worst]), float(bound[worst]))
            if conditioned:  # the next round rescales from this answer
                scalings.append(_scalings(np.diag(P), B, R, np.einsum("im,ij,jm->m", B, P, B)))
        if accepted is not None:
            return result(*accepted)
    # No verified answer. Infeasible, or only solved inaccurately? Ask a question that is
    # scale-free: the homogeneous stabilisation LMI, a necessary condition of (17).
    witness = _stabilisation_lmi(A, B, solvers, *(guess or unit))
    if witness in _INFEASIBLE:
        raise DesignInfeasibleError(
            "LMI (17)-(18) is infeasible: no S >= I and Y^j make "
            "[[S, (A^j S + B Y^j)^T], [A^j S + B Y^j, S]] >= 0 at every vertex (the solver "
            f"reports {witness} for this necessary condition of (17): no common quadratic "
            "Lyapunov function of the vertex closed loops exists)"
            + ("; the design LMI: " + "; ".join(failures + infeasible) if failures or infeasible
               else ""),
            certificate={"test": "homogeneous stabilisation LMI", "status": witness,
                         "solver_status": infeasible},
        )
    if best is not None:
        raise DesignInaccurateError(
            "LMI (17)-(18) solved only inaccurately: " + "; ".join(failures + infeasible)
            + f"; best margin lambda_max = {best[0]:.3e} against the bound {best[1]:.3e} "
            "(try another solver, or a larger verify_tol if the margin is acceptable)",
            margin=best[0],
            bound=best[1],
        )
    raise DesignError(
        "LMI (17)-(18) failed: " + "; ".join(failures + infeasible)
        + f" (the homogeneous stabilisation LMI, a necessary condition, is {witness})"
    )


def _stabilisation_lmi(A, B, solvers, T, D) -> str:
    """Status of ``S >= I``, ``[[S, (A^j S + B Y^j)^T], [A^j S + B Y^j, S]] >= 0`` for all j.

    (17) implies it (drop the ``Q`` and ``R`` blocks and scale ``S``), and it is homogeneous
    in ``(S, Y)``, so its infeasibility is a certificate that (17) is infeasible. Solved in
    the scaled coordinates; the first solver that answers decides.
    """
    import cvxpy as cp  # (heavy: cvxpy loads its solvers (~1 s))

    Ti = 1.0 / T
    Az = Ti[None, :, None] * A * T[None, None, :]
    Bz = Ti[:, None] * B * D[None, :]
    J, n, _ = Az.shape
    S = cp.Variable((n, n), symmetric=True)
    cons = [S >> np.eye(n)]
    for j in range(J):
        Yj = cp.Variable((Bz.shape[1], n))
        AS = Az[j] @ S + Bz @ Yj
        M = cp.bmat([[S, AS.T], [AS, S]])
        cons.append((M + M.T) / 2 >> 0)
    problem = cp.Problem(cp.Minimize(0), cons)
    status = "not solved"
    for name in solvers:
        try:
            status = _solve_once(problem, name)
        except DesignError:
            continue
        if status in ("optimal", "optimal_inaccurate") or status in _INFEASIBLE:
            return status
    return status


def terminal_cost(A_vertices, B, Phi, Lambda, **kwargs) -> LMIResult:
    """Terminal cost ``Upsilon(x) = x^T P x`` of section 3.3.

    The paper follows "a similar procedure to (18)" for the nominal system with the MPC
    weights: this is :func:`lyapunov_lmi` with ``Q = Phi`` and ``R = Lambda``. The
    returned ``P`` is ``P_Upsilon``; ``gains`` are the corresponding vertex gains.

    Parameters
    ----------
    A_vertices : array_like (J, n, n)
    B : array_like (n, m)
    Phi : array_like (n, n)
        MPC state weight of (28), symmetric positive semidefinite.
    Lambda : array_like (m, m)
        MPC input weight of (28), symmetric positive definite.
    **kwargs
        Passed to :func:`lyapunov_lmi` (``solver``, ``verify_tol``, ``eps``, ``scaling``).

    Returns
    -------
    LMIResult
    """
    return lyapunov_lmi(A_vertices, B, Phi, Lambda, **kwargs)


def explicit_vertex_gains(A_vertices, B, P, R) -> np.ndarray:
    """Explicit gain (23) at every vertex, ``K^j = -(R + B^T P B)^{-1} B^T P A^j``.

    Parameters
    ----------
    A_vertices : array_like (J, n, n)
    B : array_like (n, m)
    P : array_like (n, n)
        Lyapunov matrix from :func:`lyapunov_lmi`.
    R : array_like (m, m)

    Returns
    -------
    ndarray (J, m, n)
    """
    A = _check_vertices(A_vertices)
    n = A.shape[1]
    B = check_array(B, "B", (n, None), nonempty=True)
    P = _check_weight(P, "P", n, definite=True)
    R = _check_weight(R, "R", B.shape[1], definite=True)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P) @ A


# --------------------------------------------------------------------------- RPI


def _check_polytope(S, name: str, dim: int) -> Polytope:
    if not isinstance(S, Polytope):
        raise DimensionError(f"{name}: expected a Polytope, got {type(S).__name__}")
    if S.A.shape[1] != dim:
        raise DimensionError(f"{name}: expected dimension {dim}, got {S.A.shape[1]}")
    return S


def _support_lp(P: Polytope, D: np.ndarray) -> np.ndarray:
    """``h_P(d)`` for the rows of ``D (k, n)``, one HiGHS LP each (``+inf`` if unbounded).

    LPs rather than :meth:`Polytope.support`, which enumerates vertices (float cdd) for a
    bounded set: the convergence test must not depend on a vertex enumeration.
    """
    from scipy.optimize import linprog  # (heavy: scipy's submodules load on first use)

    h = np.empty(D.shape[0])
    for i, d in enumerate(D):
        res = linprog(-d, A_ub=P.A, b_ub=P.b, bounds=(None, None), method="highs", options=_HIGHS)
        if res.status == 3:
            h[i] = np.inf
        elif res.status == 0:
            h[i] = -res.fun
        else:
            raise DesignError(f"support LP of the convergence test failed: {res.message}")
    return h


def _minimal_or_none(P: Polytope) -> Polytope | None:
    """Redundancy-free ``P``, or ``None`` if ``P`` is empty."""
    try:
        if P.is_empty():
            return None
        M = P.minimal()
    except EmptySetError:
        return None
    return None if M.is_empty() else M


def maximal_rpi(
    A_vertices,
    X: Polytope,
    W: Polytope | None = None,
    *,
    B=None,
    gains=None,
    U: Polytope | None = None,
    max_iter: int = 50,
    tol: float = 1e-9,
    progress: Callable[[int, int], None] | None = None,
) -> RPIResult:
    """Maximal robust positively invariant set by the one-step operator (25).

    Closed loop at the vertices ``A_cl^j = A^j + B kappa^j`` (``A^j`` alone when ``B``
    and ``gains`` are omitted: the autonomous case). Section 3.3:

    1. ``Omega_0 = X ∩ {x : kappa^j x ∈ U for all j}`` (``X`` alone without ``U``);
    2. ``Omega_{k+1} = Omega_k ∩ (⋂_j Q^j(Omega_k))`` with the one-step operator (25)
       ``Q^j(Omega) = {x ∈ X : kappa^j x ∈ U, A_cl^j x + w ∈ Omega for all w ∈ W}``;
    3. stop when ``Omega_{k+1} = Omega_k`` or ``Omega_{k+1} = ∅``.

    In H-representation, with ``Omega = {x : H x <= h}``,
    ``{x : A_cl^j x + w ∈ Omega ∀ w ∈ W} = {x : H A_cl^j x <= h - h_W(H)}``, exactly
    (``h_W`` the support function of ``W``, row by row). The ``X`` and ``U`` parts of
    ``Q^j`` are already rows of ``Omega_k ⊆ Omega_0`` and are not repeated.

    Each iterate is made redundancy-free and tested for emptiness (an undetected empty
    set shows as facet counts exploding). Convergence ``Omega_{k+1} = Omega_k`` is
    tested as ``Omega_k ⊆ Omega_{k+1}`` (the other inclusion holds by construction):
    ``h_{Omega_k}(a_i) <= b_i + tol ||a_i||`` for every row ``(a_i, b_i)`` of
    ``Omega_{k+1}``.

    Parameters
    ----------
    A_vertices : array_like (J, n, n)
        Vertices ``A^j`` of the matrix polytope.
    X : Polytope (dim n)
        State constraint set.
    W : Polytope (dim n), optional
        Additive disturbance set, bounded and non-empty. None means no disturbance.
    B : array_like (n, m), optional
        Input matrix; required with ``gains``.
    gains : array_like (J, m, n), optional
        Vertex gains ``kappa^j`` (from :func:`lyapunov_lmi` or
        :func:`explicit_vertex_gains`); required with ``B``.
    U : Polytope (dim m), optional
        Input constraint set; requires ``gains``.
    max_iter : int
        Maximum number of one-step updates.
    tol : float
        Absolute tolerance (in the units of the normalised rows) of the convergence test.
    progress : callable(iteration, n_facets), optional
        Called after ``Omega_0`` (iteration 0) and after every update.

    Returns
    -------
    RPIResult

    Raises
    ------
    DimensionError
        Inconsistent shapes or arguments, an empty or unbounded ``W``.
    """
    A = _check_vertices(A_vertices)
    J, n, _ = A.shape
    _check_polytope(X, "X", n)
    if (B is None) != (gains is None):
        raise DimensionError("B, gains: give both (closed loop) or neither (autonomous)")
    if B is not None:
        B = check_array(B, "B", (n, None), nonempty=True)
        m = B.shape[1]
        K = np.asarray(gains, dtype=float)
        if K.ndim == 2 and J == 1:
            K = K[None]
        K = check_array(K, "gains", (J, m, n), nonempty=True)
        Acl = A + B @ K
    else:
        K = None
        Acl = A
    if U is not None:
        if K is None:
            raise DimensionError("U: input constraints need B and gains")
        _check_polytope(U, "U", K.shape[1])
    if W is not None:
        _check_polytope(W, "W", n)
        if W.is_empty():
            raise DimensionError("W: must be non-empty")
        if not W.is_bounded():
            raise DimensionError("W: must be bounded")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise DimensionError("max_iter: must be a non-negative integer")
    if not tol > 0:
        raise DimensionError("tol: must be positive")

    def report(k: int, n_facets: int) -> None:
        if progress is not None:
            progress(k, n_facets)

    # Omega_0 = X ∩ {x : kappa^j x ∈ U ∀ j}.
    H0, h0 = [X.A], [X.b]
    if U is not None:
        for j in range(J):
            H0.append(U.A @ K[j])
            h0.append(U.b)
    omega = _minimal_or_none(Polytope(np.vstack(H0), np.concatenate(h0)))
    counts = [0 if omega is None else omega.A.shape[0]]
    report(0, counts[0])
    if omega is None:
        return RPIResult(Polytope.empty(n), False, True, 0, "empty", tuple(counts))

    for k in range(1, max_iter + 1):
        H, h = omega.A, omega.b
        h_pd = h - (W.support(H) if W is not None else 0.0)  # rows of Omega ⊖ W
        cand = Polytope(
            np.vstack([H] + [H @ Acl[j] for j in range(J)]),
            np.concatenate([h] + [h_pd] * J),
        )
        new = _minimal_or_none(cand)
        counts.append(0 if new is None else new.A.shape[0])
        report(k, counts[-1])
        if new is None:
            return RPIResult(Polytope.empty(n), False, True, k, "empty", tuple(counts))
        # Omega_k ⊆ Omega_{k+1}? (Omega_{k+1} ⊆ Omega_k by construction.)
        norms = np.linalg.norm(new.A, axis=1)
        if np.all(_support_lp(omega, new.A) <= new.b + tol * norms):
            return RPIResult(new, True, False, k, "converged", tuple(counts))
        omega = new
    return RPIResult(omega, False, False, max_iter, "max_iter", tuple(counts))
