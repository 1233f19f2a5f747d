"""The nominal MPC (28)-(31) as a quadratic programme solved with PIQP.

Problem at step k, over the nominal system (3) with the tightened sets of :mod:`tubempc.tube`::

    min  Σ_{i<N} x̃_iᵀ Φ x̃_i + g_iᵀ Λ g_i + x̃_Nᵀ P_f x̃_N            (28)
    s.t. x̃_{i+1} = A_i x̃_i + B g_i,  x̃_0 given                       (3)
         H_x (x̃_i + c_i) <= hx_i            i = 1..N                   (29) with (26)
         H_u (g_i + K_i c_i) <= hu_i        i = 0..N-1                 (30) with (27)
         H_f (x̃_N + c_N) <= hf                                         (31)

``c_i`` are known offsets (zero when the nominal state is the measured one, as in the paper's
``R_k = {0}``; ``Φ_i x̄_k`` when a propagated nominal state is kept, see
:mod:`tubempc.tube_mpc`). Only vectors and the dynamics' numbers change between steps, so the
solver is set up once and updated in place (PIQP's allocation-free ``update``).

Two formulations, same optimum (tested against each other):

- ``"sparse"``: states and inputs are variables, dynamics are equalities; ``SparseSolver``.
  Rows of ``H_x`` / ``H_f`` with one nonzero (the box ``E``) are PIQP variable bounds
  ``x_l <= z <= x_u``, rows whose negative is also a row are one two-sided row
  ``h_l <= G z <= h_u`` (same feasible set, fewer KKT rows). Per step only the values of the
  ``A_i`` blocks (same matrix object, same pattern), ``b``, the bounds and the row offsets are
  written into buffers allocated at set-up — one gather from the offsets — and handed to
  ``update``; crossed bounds (an empty tightened set) are reported infeasible without a solve.
  The Ruiz scaling of the first problem is reused on update. The default of the fast path.
- ``"condensed"``: inputs only, states eliminated in Python each step; ``DenseSolver``.

PIQP is an interior-point method: its Python interface takes no primal starting point, so the
"warm start" it offers is the reuse of the set-up problem and its symbolic factorisation.
The shifted previous solution is kept by the controller as its fallback plan.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import DimensionError, SolverError

__all__ = ["MPCSolution", "NominalMPC", "BatchNominalMPC", "QP_STATUS"]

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
        import piqp  # (heavy: the QP solver's extension, loaded on first solve)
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

    #: Variable order: all states then all inputs (False, the default: measured 8-14 % faster
    #: with PIQP's sparse_ldlt at N = 30-50), or stage-interleaved (True: needed only by
    #: PIQP's sparse_multistage, which is slower here either way; docs/performance.md).
    _interleaved = False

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
        kkt_solver: str | None = None,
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
        self._kkt_solver = kkt_solver
        self._solver = None
        if formulation == "sparse":
            self._build_sparse()
        else:
            self._build_condensed()

    # ------------------------------------------------------------------ sparse
    def _build_sparse(self) -> None:
        """Set up the sparse QP once; per step only values are written into fixed buffers.

        Rows of ``H_x`` (and of ``H_f`` on ``x_N``) with one nonzero entry — a box such as
        ``E`` — become PIQP's variable bounds ``x_l <= z <= x_u`` (no rows in ``G``, cheaper
        KKT). Of the remaining rows, a row whose negative is also a row becomes one two-sided
        row ``h_l <= G z <= h_u``. Same feasible set, same optimum.
        """
        n, m, N = self.n, self.m, self.N
        nz = N * (n + m)
        self._nz = nz
        # Variable ordering: z = (x_1..x_N, g_0..g_{N-1}), or stage-interleaved
        # z = (g_0, x_1, g_1, x_2, ..., g_{N-1}, x_N) (a KKT matrix banded by stage).
        if self._interleaved:
            stage = np.arange(N)[:, None] * (n + m)
            self._ig = stage + np.arange(m)  # (N, m) columns of g_i
            self._ix = stage + m + np.arange(n)  # (N, n) columns of x_{i+1}
        else:  # all states, then all inputs
            self._ix = np.arange(N * n).reshape(N, n)
            self._ig = N * n + np.arange(N * m).reshape(N, m)
        # Hessian: x_1..x_{N-1} weighted by Φ, x_N by P_f, g_i by Λ (×2: PIQP's ½).
        rows, cols, vals = [], [], []
        for i in range(N):
            for idx, M in (
                (self._ig[i], self.Lambda),
                (self._ix[i], self.P_f if i == N - 1 else self.Phi),
            ):
                rr, cc = np.meshgrid(idx, idx, indexing="ij")
                rows.append(rr.ravel()), cols.append(cc.ravel()), vals.append(2.0 * M.ravel())
        P = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nz, nz)
        ).tocsc()
        P.eliminate_zeros()
        self._P = P
        # Equalities x_{i+1} - A_i x_i - B g_i = 0 (i = 0: A_0 x_0 on the right). The A_i
        # blocks are stored dense, explicit zeros kept, so the pattern never changes and each
        # step rewrites `data` of the same matrix object in place.
        rows, cols, vals, slot = [], [], [], []
        for i in range(N):
            for a in range(n):
                r = i * n + a
                rows.append(r), cols.append(self._ix[i, a]), vals.append(1.0), slot.append(-1)
                if i > 0:
                    for b in range(n):
                        rows.append(r), cols.append(self._ix[i - 1, b]), vals.append(0.0)
                        slot.append(((i - 1) * n + a) * n + b)  # index into A_seq[1:].ravel()
                for b in range(m):
                    rows.append(r), cols.append(self._ig[i, b]), vals.append(-self.B[a, b])
                    slot.append(-1)
        self._Aeq, pos = _csc_keep_pattern(rows, cols, vals, (N * n, nz), slot)
        self._Aeq_slots = pos
        self._beq = np.zeros(N * n)
        # Box rows → bounds on the states; the other rows → G, ± pairs as two-sided rows.
        bx, bf = _BoxRows(self.H_x), _BoxRows(self.H_f)
        gx = _PairedRows(self.H_x, exclude=bx.rows)
        gu = _PairedRows(self.H_u)
        gf = _PairedRows(self.H_f, exclude=bf.rows)
        rows, cols, vals = [], [], []
        r0 = 0
        for grp, idx in ((gx, self._ix), (gu, self._ig)):
            rr, cc = np.nonzero(grp.H)
            for i in range(N):
                rows.append(r0 + rr), cols.append(idx[i][cc]), vals.append(grp.H[rr, cc])
                r0 += grp.H.shape[0]
        rr, cc = np.nonzero(gf.H)
        rows.append(r0 + rr), cols.append(self._ix[N - 1][cc]), vals.append(gf.H[rr, cc])
        r0 += gf.H.shape[0]
        self._nG = r0
        self._G = (
            sp.coo_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                shape=(r0, nz),
            ).tocsc()
            if r0
            else None
        )
        # One buffer per side, [x (nz) | G rows (nG)], so one comparison finds crossed bounds.
        self._lo = np.full(nz + r0, -np.inf)
        self._up = np.full(nz + r0, np.inf)
        self._x_l, self._h_l = self._lo[:nz], self._lo[nz:]
        self._x_u, self._h_u = self._up[:nz], self._up[nz:]
        # The gather plan: every bound and row offset is ``scale * src[index]`` of the vector
        # src = (hx[1:].ravel(), hu.ravel(), hf) — one take and one product per step.
        r_x, r_u = self.H_x.shape[0], self.H_u.shape[0]
        off_u, off_f = N * r_x, N * (r_x + r_u)
        stages = np.arange(N)

        def bounds(side):
            dest, idx, scale = [], [], []
            for r, k, inv in zip(*bx.side(side)):
                dest.append(self._ix[:, k]), idx.append(stages * r_x + r)
                scale.append(np.full(N, inv))
            for r, k, inv in zip(*bf.side(side)):
                dest.append([self._ix[N - 1, k]]), idx.append([off_f + r]), scale.append([inv])
            if not dest:
                return np.zeros(0, int), np.zeros(0, int), np.zeros(0), None
            dest, idx, scale = (np.concatenate(v) for v in (dest, idx, scale))
            order = np.argsort(dest, kind="stable")
            dest, idx, scale = dest[order], idx[order], scale[order]
            first = np.flatnonzero(np.r_[True, dest[1:] != dest[:-1]])
            starts = None if first.size == dest.size else first  # duplicates: reduce
            return dest[first], idx, scale, starts

        self._ub_dest, ub_idx, ub_scale, self._ub_starts = bounds(+1)
        self._lb_dest, lb_idx, lb_scale, self._lb_starts = bounds(-1)
        hu_idx, hl_idx, hl_dest = [], [], []
        r0 = 0
        for grp, base, width, count in ((gx, 0, r_x, N), (gu, off_u, r_u, N), (gf, off_f, 0, 1)):
            k = grp.up.size
            for i in range(count):
                hu_idx.append(base + i * width + grp.up)
                hl_idx.append(base + i * width + grp.lo_rows)
                hl_dest.append(r0 + grp.has_lo)
                r0 += k
        hu_idx, hl_idx = np.concatenate(hu_idx), np.concatenate(hl_idx)
        self._hl_dest = np.concatenate(hl_dest)
        self._gather = np.concatenate([ub_idx, lb_idx, hu_idx, hl_idx]).astype(np.intp)
        self._scale = np.concatenate(
            [ub_scale, lb_scale, np.ones(hu_idx.size), -np.ones(hl_idx.size)]
        )
        c1 = ub_idx.size
        c2 = c1 + lb_idx.size
        c3 = c2 + hu_idx.size
        self._cuts = (c1, c2, c3)
        self._c = np.zeros(nz)

    def _fill_sparse(self, x0, A_seq, hx, hu, hf) -> str | None:
        """Write this step's numbers into the set-up buffers.

        Returns None, or the status without a solve: "invalid_input" for a NaN offset,
        "infeasible" for an empty tightened set (an offset of -inf, or crossed bounds).
        """
        n = self.n
        src = np.concatenate((hx.ravel(), hu.ravel(), hf))
        if not math.isfinite(_total(src)):
            early = _offsets_status(src)
            if early is not None:
                return early
            np.clip(src, -_BIG, _BIG, out=src)
        elif np.abs(src).max(initial=0.0) > _BIG:
            np.clip(src, -_BIG, _BIG, out=src)
        self._Aeq.data[self._Aeq_slots] = -A_seq[1:].ravel()
        self._beq[:n] = A_seq[0] @ x0
        self._write_bounds(src, self._x_l, self._x_u, self._h_l, self._h_u)
        return "infeasible" if (self._lo > self._up).any() else None

    def _write_bounds(self, src, x_l, x_u, h_l, h_u) -> None:
        """Gather the offsets ``src`` (..., len) — hx rows 1..N, hu, hf, raveled — into the
        variable bounds ``x_l, x_u`` (..., nz) and the inequality bounds ``h_l, h_u``
        (..., nG): this QP's buffers, or a stack's with its leading axis over the blocks."""
        v = src.take(self._gather, axis=-1)
        v *= self._scale
        c1, c2, c3 = self._cuts
        if self._ub_starts is None:
            x_u[..., self._ub_dest] = v[..., :c1]
        else:
            x_u[..., self._ub_dest] = np.minimum.reduceat(v[..., :c1], self._ub_starts, axis=-1)
        if self._lb_starts is None:
            x_l[..., self._lb_dest] = v[..., c1:c2]
        else:
            x_l[..., self._lb_dest] = np.maximum.reduceat(v[..., c1:c2], self._lb_starts, axis=-1)
        h_u[...] = v[..., c2:c3]
        h_l[..., self._hl_dest] = v[..., c3:]

    def _sparse_solve(self, x0, A_seq, hx, hu, hf):
        N, n = self.N, self.n
        early = self._fill_sparse(x0, A_seq, hx, hu, hf)
        if early is not None:
            return early, None, None, None
        if self._solver is None:
            piqp = _piqp()
            s = piqp.SparseSolver()
            self._settings(s)
            h_l, h_u = (self._h_l, self._h_u) if self._G is not None else (None, None)
            s.setup(self._P, self._c, self._Aeq, self._beq, self._G, h_l, h_u, self._x_l, self._x_u)
            self._solver = s
        elif self._G is not None:
            self._solver.update(
                A=self._Aeq, b=self._beq, h_l=self._h_l, h_u=self._h_u, x_l=self._x_l, x_u=self._x_u
            )
        else:
            self._solver.update(A=self._Aeq, b=self._beq, x_l=self._x_l, x_u=self._x_u)
        status = self._solver.solve()
        res = self._solver.result
        z = res.x
        x = np.empty((N + 1, n))
        x[0] = x0
        if self._interleaved:
            x[1:] = z[self._ix]
            g = z[self._ig]
        else:
            x[1:] = z[: N * n].reshape(N, n)
            g = z[N * n :].reshape(N, self.m).copy()
        return status, x, g, res.info

    # ------------------------------------------------------------------ condensed
    def _build_condensed(self) -> None:
        """Constants of the condensed QP (weights and constraint rows over the horizon)."""
        n, m, N = self.n, self.m, self.N
        self._Qbar = sp.block_diag([self.Phi] * (N - 1) + [self.P_f]).toarray()
        self._Lbar = np.kron(np.eye(N), self.Lambda)
        self._Hxbar = np.kron(np.eye(N), self.H_x)
        self._Hubar = np.kron(np.eye(N), self.H_u)
        self._Gam = np.zeros(((N + 1) * n, N * m))
        self._M = np.empty((N + 1, n, n))
        self._M[0] = np.eye(n)
        self._Gcond = np.zeros(
            (N * self.H_x.shape[0] + N * self.H_u.shape[0] + self.H_f.shape[0], N * m)
        )
        self._Gcond[N * self.H_x.shape[0] : N * (self.H_x.shape[0] + self.H_u.shape[0])] = (
            self._Hubar
        )
        self._hcond = np.empty(self._Gcond.shape[0])

    def _condense(self, x0, A_seq):
        """x = M x0 + Γ g over the horizon: M (N+1, n, n), Γ ((N+1)·n, N·m)."""
        n, m, N = self.n, self.m, self.N
        M, Gam = self._M, self._Gam
        for i in range(N):
            np.matmul(A_seq[i], M[i], out=M[i + 1])
            r, rp = (i + 1) * n, i * n
            np.matmul(A_seq[i], Gam[rp : rp + n, : i * m], out=Gam[r : r + n, : i * m])
            Gam[r : r + n, i * m : (i + 1) * m] = self.B
        return M, Gam

    def _condensed_solve(self, x0, A_seq, hx, hu, hf):
        n, m, N = self.n, self.m, self.N
        rx, ru = N * self.H_x.shape[0], N * self.H_u.shape[0]
        M, Gam = self._condense(x0, A_seq)
        free = M @ x0  # (N+1, n)
        Gx = Gam[n:]  # rows of x_1..x_N
        QG = self._Qbar @ Gx
        H = 2.0 * (Gx.T @ QG + self._Lbar)
        f = 2.0 * (QG.T @ free[1:].ravel())
        G = self._Gcond
        np.matmul(self._Hxbar, Gx, out=G[:rx])
        np.matmul(self.H_f, Gam[N * n :], out=G[rx + ru :])
        h = self._hcond
        h[:rx] = (hx - free[1:] @ self.H_x.T).ravel()
        h[rx : rx + ru] = hu.ravel()
        h[rx + ru :] = hf - self.H_f @ free[N]
        if self._solver is None:
            piqp = _piqp()
            s = piqp.DenseSolver()
            self._settings(s)
            s.setup(H, f, None, None, G, None, h)
            self._solver = s
        else:
            self._solver.update(P=H, c=f, G=G, h_u=h)
        status = self._solver.solve()
        res = self._solver.result
        g = res.x.reshape(N, m).copy()
        x = free + (Gam @ g.ravel()).reshape(N + 1, n)
        return status, x, g, res.info

    def _settings(self, s) -> None:
        s.settings.eps_abs = self._eps
        s.settings.eps_rel = self._eps
        s.settings.max_iter = self._max_iter
        s.settings.verbose = False
        # The diagonal (Ruiz) scaling of the first problem is kept on update: the data change
        # little between steps, and re-equilibrating costs more than the rest of the update.
        # Scaling changes conditioning only, not the solution.
        s.settings.preconditioner_reuse_on_update = True
        if self.formulation == "sparse" and self._kkt_solver is not None:
            s.settings.kkt_solver = getattr(_piqp().KKTSolver, self._kkt_solver)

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
        # One reduction each: a NaN or inf anywhere makes the sum non-finite.
        if not math.isfinite(_total(x0) + _total(A_seq)):
            return self._failed("invalid_input")
        # (the sparse path checks the offsets itself, on the vector it gathers from)
        if self.formulation != "sparse":
            total = _total(hx) + _total(hu) + _total(hf)
            if not math.isfinite(total):
                if np.any(np.isnan(hx)) or np.any(np.isnan(hu)) or np.any(np.isnan(hf)):
                    return self._failed("invalid_input")
                if np.isneginf(hx).any() or np.isneginf(hu).any() or np.isneginf(hf).any():
                    return self._failed("infeasible")  # an empty tightened set
            hx, hu, hf = (np.clip(a, -_BIG, _BIG) for a in (hx, hu, hf))
        t0 = time.perf_counter()
        if self.formulation == "sparse":
            status, x, g, info = self._sparse_solve(x0, A_seq, hx, hu, hf)
        else:
            status, x, g, info = self._condensed_solve(x0, A_seq, hx, hu, hf)
        dt = time.perf_counter() - t0
        if isinstance(status, str):  # decided without a solve (see _fill_sparse)
            return self._failed(status, dt)
        name = QP_STATUS.get(status.name, "unsolved")
        if name == "solved" and not math.isfinite(_total(x) + _total(g)):
            name = "numerics"
        if name != "solved":
            # A failed solve can leave PIQP's internal state (scaling, factorisation) unusable
            # for every later update: set up afresh at the next step.
            self._solver = None
        obj = float(info.primal_obj) if name == "solved" else float("inf")
        return MPCSolution(name, g, x, int(info.iter), dt, obj)

    def _failed(self, status: str, solve_time_s: float = 0.0) -> MPCSolution:
        nan = np.full((self.N, self.m), np.nan)
        return MPCSolution(
            status, nan, np.full((self.N + 1, self.n), np.nan), 0, solve_time_s, np.inf
        )


class BatchNominalMPC:
    """``capacity`` copies of one sparse :class:`NominalMPC` solved as one block-diagonal QP.

    The QPs of a fleet (same ``B``, weights and constraint rows; each robot its own ``A_i``,
    ``x̃_0`` and offsets) are independent, so their block-diagonal stack has the same minimiser
    per block. One PIQP call then replaces ``M`` calls and their Python around the solver; the
    per-block work in PIQP's sparse LDLᵀ is the same. Blocks left unused in a call (fewer
    systems than ``capacity``, or a system decided without a solve) get a trivially feasible
    problem (``x̃_0 = 0``, finite bounds ±1) whose solution is zero, so neither the sparsity
    pattern nor which bounds are finite ever changes.

    PIQP's stopping test is over the whole stack: its absolute part is at least as tight per
    block, its relative part scales with the stack's largest norms. Measured agreement with a
    single solve: ~1e-9 typically, up to ~1e-5 in the input on badly conditioned steps (large
    errors), where two stops at the tolerance with other scalings differ that much (tested).
    The interior-point iterations are
    shared: every block pays for the slowest one. When the stack is not solved (one block
    infeasible makes the whole stack so), nothing is guessed: :meth:`solve` returns ``None``
    for those systems, and the caller solves them one by one with their own
    :class:`NominalMPC` (which names the culprit).
    """

    def __init__(self, template: NominalMPC, capacity: int):
        if template.formulation != "sparse" or template._interleaved:
            raise ValueError("BatchNominalMPC needs the sparse, state-then-input formulation")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        t = self.t = template
        M = self.capacity = int(capacity)
        self._P = sp.block_diag([t._P] * M, format="csc")
        self._Aeq = sp.block_diag([t._Aeq] * M, format="csc")
        nnz = t._Aeq.nnz
        # Block j's entries are data[j·nnz:(j+1)·nnz], in the template's order (both CSC,
        # sorted): the template's value slots index every block.
        if self._Aeq.nnz != M * nnz or not np.array_equal(
            self._Aeq.indices.reshape(M, nnz) - (np.arange(M) * (t.N * t.n))[:, None],
            np.broadcast_to(t._Aeq.indices, (M, nnz)),
        ):  # pragma: no cover - scipy's block_diag layout
            raise SolverError("unexpected block-diagonal layout")
        self._Adata = self._Aeq.data.reshape(M, nnz)
        self._G = sp.block_diag([t._G] * M, format="csc") if t._G is not None else None
        nz, nG = t._nz, t._nG
        self._beq = np.zeros((M, t.N * t.n))
        self._xl = np.full((M, nz), -np.inf)
        self._xu = np.full((M, nz), np.inf)
        self._hl = np.full((M, nG), -np.inf)
        self._hu = np.full((M, nG), np.inf)
        self._c = np.zeros(M * nz)
        self._Phalf = 0.5 * t._P.toarray()  # PIQP's objective ½ zᵀ P z, per block
        self._solver = None
        self.setups = 0  # PIQP set-ups so far (the first, and one after each failed solve)

    def prepare(self) -> None:
        """Set PIQP up now, on a stack of dummies, unless it is already: the first real solve
        then neither waits for the set-up nor allocates (a running service's memory stays flat)."""
        if self._solver is None:
            self._dummy(slice(None))
            self._run()

    def _dummy(self, j) -> None:
        """Block(s) ``j``: ``x̃_0 = 0``, ``A_i = I``, every finite bound ±1 — feasible, solution
        0. Only the entries a real block writes are touched: which bounds are finite never
        changes, so a dummy block later holding a system carries no stale bound."""
        t = self.t
        j = np.arange(self.capacity)[j][:, None]
        self._Adata[j, t._Aeq_slots] = np.tile(-np.eye(t.n).ravel(), t.N - 1)
        self._beq[j[:, 0]] = 0.0
        self._xl[j, t._lb_dest] = -1.0
        self._xu[j, t._ub_dest] = 1.0
        self._hl[j, t._hl_dest] = -1.0
        self._hu[j[:, 0]] = 1.0

    def solve(self, x0, A_seqs, hx, hu, hf) -> list[MPCSolution | None]:
        """Solve the QPs of ``c <= capacity`` systems; offsets already include any ``cx, cu``.

        x0 : (c, n); A_seqs : (c, N, n, n); hx : (c, N+1, r_x) (row 0 unused);
        hu : (c, N, r_u); hf : (c, r_f). Returns one :class:`MPCSolution` per system, or
        ``None`` where the stack was not solved (solve that system alone).
        """
        t = self.t
        N, n, m, nz = t.N, t.n, t.m, t._nz
        x0 = np.asarray(x0, float)
        A_seqs = np.asarray(A_seqs, float)
        c = x0.shape[0]
        if c > self.capacity or c == 0:
            raise DimensionError(f"1..{self.capacity} systems per call, got {c}")
        if x0.shape != (c, n) or A_seqs.shape != (c, N, n, n):
            raise DimensionError(f"x0 must be ({c}, {n}) and A_seqs ({c}, {N}, {n}, {n})")
        t0 = time.perf_counter()
        src = np.concatenate(
            (
                np.asarray(hx, float)[:, 1:].reshape(c, -1),
                np.asarray(hu, float).reshape(c, -1),
                np.asarray(hf, float).reshape(c, -1),
            ),
            axis=1,
        )
        early: list[str | None] = [None] * c
        bad_in = ~np.isfinite(
            np.add.reduce(x0, axis=1) + np.add.reduce(A_seqs.reshape(c, -1), axis=1)
        )
        tot = np.add.reduce(src, axis=1)
        for j in np.flatnonzero(bad_in | ~np.isfinite(tot)):
            early[j] = "invalid_input" if bad_in[j] else _offsets_status(src[j])
        np.clip(src, -_BIG, _BIG, out=src)  # +inf (no constraint) and huge offsets alike
        self._Adata[:c, t._Aeq_slots] = -A_seqs[:, 1:].reshape(c, -1)
        np.einsum("jab,jb->ja", A_seqs[:, 0], x0, out=self._beq[:c, :n])
        t._write_bounds(src, self._xl[:c], self._xu[:c], self._hl[:c], self._hu[:c])
        crossed = (self._xl[:c] > self._xu[:c]).any(axis=1) | (self._hl[:c] > self._hu[:c]).any(
            axis=1
        )
        for j in np.flatnonzero(crossed):
            early[j] = early[j] or "infeasible"
        skip = [j for j in range(c) if early[j] is not None]
        if skip:
            self._dummy(skip)
        if c < self.capacity:
            self._dummy(slice(c, None))
        if len(skip) == c:
            status = None
        else:
            status = self._run()
        dt = time.perf_counter() - t0
        share = dt / max(1, c - len(skip))
        out: list[MPCSolution | None] = []
        if status == "solved":
            res = self._solver.result
            z = res.x.reshape(self.capacity, nz)[:c]
            xs = np.empty((c, N + 1, n))
            xs[:, 0] = x0
            xs[:, 1:] = z[:, : N * n].reshape(c, N, n)
            gs = z[:, N * n :].reshape(c, N, m).copy()
            objs = np.einsum("ja,ab,jb->j", z, self._Phalf, z)
            finite = np.isfinite(np.add.reduce(z, axis=1))
            iters = int(res.info.iter)
        for j in range(c):
            if early[j] is not None:
                out.append(t._failed(early[j]))
            elif status != "solved" or not finite[j]:
                out.append(None)
            else:
                out.append(MPCSolution("solved", gs[j], xs[j], iters, share, float(objs[j])))
        return out

    def _run(self) -> str:
        """One PIQP solve of the whole stack; a failure sets up afresh next time."""
        t = self.t
        h = (self._hl.ravel(), self._hu.ravel()) if self._G is not None else (None, None)
        if self._solver is None:
            s = _piqp().SparseSolver()
            self.setups += 1
            t._settings(s)
            s.setup(
                self._P,
                self._c,
                self._Aeq,
                self._beq.ravel(),
                self._G,
                h[0],
                h[1],
                self._xl.ravel(),
                self._xu.ravel(),
            )
            self._solver = s
        elif self._G is not None:
            self._solver.update(
                A=self._Aeq,
                b=self._beq.ravel(),
                h_l=h[0],
                h_u=h[1],
                x_l=self._xl.ravel(),
                x_u=self._xu.ravel(),
            )
        else:
            self._solver.update(
                A=self._Aeq, b=self._beq.ravel(), x_l=self._xl.ravel(), x_u=self._xu.ravel()
            )
        status = QP_STATUS.get(self._solver.solve().name, "unsolved")
        if status != "solved":
            self._solver = None
        return status


_BIG = 1e20
"""Offsets beyond this magnitude are clipped to it (no constraint in practice)."""


def _offsets_status(src: np.ndarray) -> str | None:
    """What offsets that are not all finite decide without a solve: a NaN is invalid input, a
    -inf an empty tightened set (infeasible); +inf only (no constraint): None, solve (after
    clipping at ``_BIG``: a huge finite bound is as good as none and keeps PIQP's numbers sane)."""
    if np.isnan(src).any():
        return "invalid_input"
    if np.isneginf(src).any():
        return "infeasible"
    return None


def _total(a: np.ndarray) -> float:
    """Sum of all entries (non-finite iff some entry is, barring overflow): a cheap check."""
    return float(np.add.reduce(a, axis=None))


# ---------------------------------------------------------------------- set-up helpers
def _csc_keep_pattern(rows, cols, vals, shape, slot):
    """CSC matrix with explicit zeros kept; also the data index of every ``slot >= 0`` entry,
    ordered by slot number."""
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    order = np.lexsort((rows, cols))
    data = np.asarray(vals, dtype=float)[order]
    indptr = np.searchsorted(cols[order], np.arange(shape[1] + 1))
    M = sp.csc_matrix((data, rows[order].astype(np.int32), indptr.astype(np.int32)), shape=shape)
    slot = np.asarray(slot)[order]
    pos = np.flatnonzero(slot >= 0)
    return M, pos[np.argsort(slot[pos])]


class _BoxRows:
    """Rows ``c x_k <= h`` of a constraint matrix with a single nonzero ``c``: variable bounds."""

    def __init__(self, H: np.ndarray):
        nnz = np.count_nonzero(H, axis=1)
        self.rows = np.flatnonzero(nnz == 1)
        k = np.argmax(H[self.rows] != 0, axis=1)
        c = H[self.rows, k]
        self.up_r, self.up_k, self.up_inv = self.rows[c > 0], k[c > 0], 1.0 / c[c > 0]
        self.lo_r, self.lo_k, self.lo_inv = self.rows[c < 0], k[c < 0], 1.0 / c[c < 0]

    def side(self, sign: int):
        """(rows, variable indices, 1/c) of the upper (``sign > 0``) or lower bounds."""
        return (
            (self.up_r, self.up_k, self.up_inv) if sign > 0 else (self.lo_r, self.lo_k, self.lo_inv)
        )


class _PairedRows:
    """The rows of ``H`` not in ``exclude``, a row and its negative merged: ``h_l <= H z <= h_u``.

    ``up`` are the rows kept (their offsets are ``h_u``); ``lo[j]`` is the row equal to
    ``-H[up[j]]`` (its offset gives ``h_l = -h``) or -1 (``h_l = -inf``).
    """

    def __init__(self, H: np.ndarray, exclude=()):
        excl = set(np.asarray(exclude, dtype=int).tolist())
        left = [r for r in range(H.shape[0]) if r not in excl]
        up, lo, used = [], [], set()
        for r in left:
            if r in used:
                continue
            used.add(r)
            partner = -1
            for q in left:
                if q not in used and np.array_equal(H[q], -H[r]):
                    partner = q
                    used.add(q)
                    break
            up.append(r)
            lo.append(partner)
        self.up = np.asarray(up, dtype=int)
        lo = np.asarray(lo, dtype=int)
        self.has_lo = np.flatnonzero(lo >= 0)
        self.lo_rows = lo[self.has_lo]
        self.H = H[self.up] if self.up.size else np.zeros((0, H.shape[1]))
