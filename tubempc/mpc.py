"""The nominal MPC (28)-(31) as a quadratic programme solved with PIQP.

Problem at step k, over the nominal system (3) with the tightened sets of :mod:`tubempc.tube`::

    min  Σ_{i<N} x̃_iᵀ Φ x̃_i + g_iᵀ Λ g_i + x̃_Nᵀ P_f x̃_N            (28)
    s.t. x̃_{i+1} = A_i x̃_i + B g_i,  x̃_0 given                       (3)
         H_x (x̃_i + c_i) <= hx_i            i = 1..N                   (29) with (26)
         H_u (g_i + K_i c_i) <= hu_i        i = 0..N-1                 (30) with (27)
         H_f (x̃_N + c_N) <= hf                                         (31)

``c_i`` are known offsets (zero when the nominal state is the measured one, as in the paper's
``R_k = {0}``; ``Φ_i x̄_k`` when a propagated nominal state is kept, see
:mod:`tubempc.controller`). Only vectors and the dynamics' numbers change between steps, so the
solver is set up once and updated in place (PIQP's allocation-free ``update``).

Two formulations, same optimum (tested against each other):

- ``"sparse"``: states and inputs are variables, dynamics are equalities; ``SparseSolver``.
- ``"condensed"``: inputs only, states eliminated in Python each step; ``DenseSolver``.

PIQP is an interior-point method: its Python interface takes no primal starting point, so the
"warm start" it offers is the reuse of the set-up problem and its symbolic factorisation.
The shifted previous solution is kept by the controller as its fallback plan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import DimensionError, SolverError

__all__ = ["MPCSolution", "NominalMPC", "QP_STATUS"]

# PIQP's status codes mapped once to our own names.
QP_STATUS = {
    "PIQP_SOLVED": "solved",
    "PIQP_MAX_ITER_REACHED": "max_iter",
    "PIQP_PRIMAL_INFEASIBLE": "infeasible",
    "PIQP_DUAL_INFEASIBLE": "unbounded",
    "PIQP_NUMERICS": "numerics",
    "PIQP_UNSOLVED": "unsolved",
    "PIQP_INVALID_SETTINGS": "invalid_settings",
}


@dataclass(frozen=True, slots=True)
class MPCSolution:
    """Result of one QP solve.

    status : "solved", "infeasible", "max_iter", "numerics", ...
    g : (N, m) nominal inputs; x : (N+1, n) nominal predicted states (x[0] = x̃_0).
    """

    status: str
    g: np.ndarray
    x: np.ndarray
    iterations: int
    solve_time_s: float
    objective: float

    @property
    def ok(self) -> bool:
        return self.status == "solved"


def _piqp():
    try:
        import piqp
    except ImportError as e:  # pragma: no cover - a hard dependency
        raise SolverError("PIQP is not installed") from e
    return piqp


class NominalMPC:
    """The QP (28)-(31), set up once for fixed dimensions and constraint rows.

    Parameters
    ----------
    B : (n, m) input matrix. Phi : (n, n), Lambda : (m, m) stage weights; P_f : (n, n) terminal
    cost (Υ). H_x : (r_x, n), H_u : (r_u, m), H_f : (r_f, n) constraint rows of X, U, Ω (their
    offsets change every step). N : horizon. formulation : "sparse" or "condensed".
    """

    def __init__(
        self,
        B,
        Phi,
        Lambda,
        P_f,
        H_x,
        H_u,
        H_f,
        N: int,
        *,
        formulation: str = "sparse",
        eps: float = 1e-9,
        max_iter: int = 200,
    ):
        if formulation not in ("sparse", "condensed"):
            raise ValueError(f"formulation must be 'sparse' or 'condensed', not {formulation!r}")
        if not isinstance(N, (int, np.integer)) or N < 1:
            raise DimensionError(f"N must be a positive integer, got {N!r}")
        self.B = np.asarray(B, dtype=float)
        n, m = self.B.shape
        self.n, self.m, self.N = n, m, int(N)
        self.Phi = np.asarray(Phi, float)
        self.Lambda = np.asarray(Lambda, float)
        self.P_f = np.asarray(P_f, float)
        self.H_x = np.asarray(H_x, float)
        self.H_u = np.asarray(H_u, float)
        self.H_f = np.asarray(H_f, float)
        for M, shape, name in (
            (self.Phi, (n, n), "Phi"),
            (self.Lambda, (m, m), "Lambda"),
            (self.P_f, (n, n), "P_f"),
        ):
            if M.shape != shape:
                raise DimensionError(f"{name} must have shape {shape}, got {M.shape}")
        for M, cols, name in ((self.H_x, n, "H_x"), (self.H_u, m, "H_u"), (self.H_f, n, "H_f")):
            if M.ndim != 2 or M.shape[1] != cols:
                raise DimensionError(f"{name} must have {cols} columns, got shape {M.shape}")
        self.formulation = formulation
        self._eps = eps
        self._max_iter = max_iter
        self._solver = None
        if formulation == "sparse":
            self._build_sparse()

    # ------------------------------------------------------------------ sparse
    def _build_sparse(self) -> None:
        n, m, N = self.n, self.m, self.N
        nx, nu = N * n, N * m
        self._nz = nx + nu
        # Hessian: x_1..x_{N-1} weighted by Φ, x_N by P_f, g_0..g_{N-1} by Λ (×2: PIQP's ½).
        blocks = [self.Phi] * (N - 1) + [self.P_f] + [self.Lambda] * N
        self._P = sp.csc_matrix(2.0 * sp.block_diag(blocks, format="csc"))
        # Equalities x_{i+1} - A_i x_i - B g_i = 0 (i = 0 has A_0 x_0 on the right). The A_i
        # blocks are stored dense, explicit zeros kept, so the pattern never changes and each
        # step only rewrites `data`.
        rows, cols, vals = [], [], []
        for i in range(N):
            r0 = i * n
            rows += list(range(r0, r0 + n))
            cols += list(range(r0, r0 + n))
            vals += [1.0] * n
            if i > 0:
                c0 = (i - 1) * n
                for a in range(n):
                    for b in range(n):
                        rows.append(r0 + a)
                        cols.append(c0 + b)
                        vals.append(np.nan)  # placeholder for -A_i[a, b]
            c0 = nx + i * m
            for a in range(n):
                for b in range(m):
                    rows.append(r0 + a)
                    cols.append(c0 + b)
                    vals.append(-self.B[a, b])
        # Build CSC by hand to keep explicit zeros and know where each A_i entry lands.
        order = np.lexsort((np.asarray(rows), np.asarray(cols)))
        rows_s = np.asarray(rows)[order]
        cols_s = np.asarray(cols)[order]
        vals_s = np.asarray(vals, dtype=float)[order]
        indptr = np.searchsorted(cols_s, np.arange(self._nz + 1))
        self._Aeq_indices = rows_s.astype(np.int32)
        self._Aeq_indptr = indptr.astype(np.int32)
        self._Aeq_data = vals_s
        # Position of every placeholder, ordered as -A_seq[1:].ravel() (block i, row a, col b).
        place = np.flatnonzero(np.isnan(vals_s))
        keys = rows_s[place] * self._nz + cols_s[place]
        want = []
        for i in range(1, N):
            for a in range(n):
                for b in range(n):
                    want.append((i * n + a) * self._nz + (i - 1) * n + b)
        pos = {k: p for k, p in zip(keys.tolist(), place.tolist())}
        self._Aeq_slots = np.array([pos[k] for k in want], dtype=np.int64)
        self._Aeq_data[self._Aeq_slots] = 0.0
        # Inequalities: H_x x_i (i=1..N), H_u g_i (i=0..N-1), H_f x_N.
        Gx = sp.kron(sp.eye(N), self.H_x)
        Gu = sp.kron(sp.eye(N), self.H_u)
        Gf = sp.hstack([sp.csc_matrix((self.H_f.shape[0], (N - 1) * n)), self.H_f])
        self._G = sp.csc_matrix(
            sp.vstack(
                [
                    sp.hstack([Gx, sp.csc_matrix((Gx.shape[0], nu))]),
                    sp.hstack([sp.csc_matrix((Gu.shape[0], nx)), Gu]),
                    sp.hstack([Gf, sp.csc_matrix((Gf.shape[0], nu))]),
                ]
            )
        )
        self._c = np.zeros(self._nz)

    def _sparse_solve(self, x0, A_seq, hx, hu, hf):
        piqp = _piqp()
        n, N = self.n, self.N
        self._Aeq_data[self._Aeq_slots] = -A_seq[1:].ravel()
        Aeq = sp.csc_matrix(
            (self._Aeq_data, self._Aeq_indices, self._Aeq_indptr), shape=(N * n, self._nz)
        )
        beq = np.zeros(N * n)
        beq[:n] = A_seq[0] @ x0
        h = np.concatenate([hx.ravel(), hu.ravel(), hf])
        if self._solver is None:
            s = piqp.SparseSolver()
            self._settings(s)
            s.setup(self._P, self._c, Aeq, beq, self._G, None, h)
            self._solver = s
        else:
            self._solver.update(A=Aeq, b=beq, h_u=h)
        status = self._solver.solve()
        z = self._solver.result.x
        x = np.empty((N + 1, n))
        x[0] = x0
        x[1:] = z[: N * n].reshape(N, n)
        g = z[N * n :].reshape(N, self.m).copy()
        return status, x, g

    # ------------------------------------------------------------------ condensed
    def _condense(self, x0, A_seq):
        """x = M x0 + Γ g over the horizon: M (N+1, n, n), Γ ((N+1)·n, N·m)."""
        n, m, N = self.n, self.m, self.N
        M = np.empty((N + 1, n, n))
        M[0] = np.eye(n)
        Gam = np.zeros(((N + 1) * n, N * m))
        for i in range(N):
            M[i + 1] = A_seq[i] @ M[i]
            r, rp = (i + 1) * n, i * n
            Gam[r : r + n, : i * m] = A_seq[i] @ Gam[rp : rp + n, : i * m]
            Gam[r : r + n, i * m : (i + 1) * m] = self.B
        return M, Gam

    def _condensed_solve(self, x0, A_seq, hx, hu, hf):
        piqp = _piqp()
        n, m, N = self.n, self.m, self.N
        M, Gam = self._condense(x0, A_seq)
        free = M @ x0  # (N+1, n)
        Gx = Gam[n:]  # rows of x_1..x_N
        Qbar = sp.block_diag([self.Phi] * (N - 1) + [self.P_f]).toarray()
        H = 2.0 * (Gx.T @ Qbar @ Gx + np.kron(np.eye(N), self.Lambda))
        f = 2.0 * Gx.T @ (Qbar @ free[1:].ravel())
        Hx = np.kron(np.eye(N), self.H_x)
        G = np.vstack([Hx @ Gx, np.kron(np.eye(N), self.H_u), self.H_f @ Gam[N * n : (N + 1) * n]])
        h = np.concatenate(
            [
                (hx - free[1:] @ self.H_x.T).ravel(),
                hu.ravel(),
                hf - self.H_f @ free[N],
            ]
        )
        if self._solver is None:
            s = piqp.DenseSolver()
            self._settings(s)
            s.setup(H, f, None, None, G, None, h)
            self._solver = s
        else:
            self._solver.update(P=H, c=f, G=G, h_u=h)
        status = self._solver.solve()
        g = self._solver.result.x.reshape(N, m).copy()
        x = free + (Gam @ g.ravel()).reshape(N + 1, n)
        return status, x, g

    def _settings(self, s) -> None:
        s.settings.eps_abs = self._eps
        s.settings.eps_rel = self._eps
        s.settings.max_iter = self._max_iter
        s.settings.verbose = False

    # ------------------------------------------------------------------ public
    def solve(self, x0, A_seq, hx, hu, hf, cx=None, cu=None) -> MPCSolution:
        """Solve (28)-(31) for the nominal initial state ``x0 (n,)``.

        Parameters
        ----------
        A_seq : (N, n, n) matrices ``A_{k..k+N-1}``.
        hx : (N+1, r_x) tightened state offsets (row 0 unused: x̃_0 is given);
        hu : (N, r_u) tightened input offsets; hf : (r_f,) terminal offsets.
        cx : (N+1, n), cu : (N, m) optional known offsets (see module docstring).

        Never raises for an infeasible problem: the status says so.
        """
        n, N = self.n, self.N
        x0 = np.asarray(x0, float)
        A_seq = np.asarray(A_seq, float)
        if x0.shape != (n,) or A_seq.shape != (N, n, n):
            raise DimensionError(f"x0 must be ({n},) and A_seq ({N}, {n}, {n})")
        hx = np.asarray(hx, float)[1:]
        hu = np.asarray(hu, float)
        hf = np.asarray(hf, float)
        if cx is not None:
            hx = hx - np.asarray(cx)[1:] @ self.H_x.T
            hf = hf - self.H_f @ np.asarray(cx)[N]
        if cu is not None:
            hu = hu - np.asarray(cu) @ self.H_u.T
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(A_seq))):
            return self._failed("invalid_input")
        # An offset of -inf (an empty tightened set) makes the problem infeasible outright.
        if np.any(np.isnan(hx)) or np.any(np.isnan(hu)) or np.any(np.isnan(hf)):
            return self._failed("invalid_input")
        t0 = time.perf_counter()
        if self.formulation == "sparse":
            status, x, g = self._sparse_solve(x0, A_seq, hx, hu, hf)
        else:
            status, x, g = self._condensed_solve(x0, A_seq, hx, hu, hf)
        dt = time.perf_counter() - t0
        info = self._solver.result.info
        name = QP_STATUS.get(getattr(status, "name", str(status)), "unsolved")
        if name == "solved" and not (np.all(np.isfinite(g)) and np.all(np.isfinite(x))):
            name = "numerics"
        obj = float(info.primal_obj) if name == "solved" else float("inf")
        return MPCSolution(name, g, x, int(info.iter), dt, obj)

    def _failed(self, status: str) -> MPCSolution:
        nan = np.full((self.N, self.m), np.nan)
        return MPCSolution(status, nan, np.full((self.N + 1, self.n), np.nan), 0, 0.0, np.inf)
