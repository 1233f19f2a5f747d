"""The QP solvers compared on the nominal MPC's QPs: PIQP sparse (the controller's) against
PIQP condensed, OSQP and Clarabel, each set up once and updated in place."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..mpc import NominalMPC


class _SparseQP:
    """The sparse QP (28)-(31) in the generic form ``min ½zᵀPz s.t. Aeq z = beq, G z <= h``.

    ``z = (x_1..x_N, g_0..g_{N-1})``; the ``A_i`` blocks keep their pattern, so OSQP and
    Clarabel can be set up once and updated with the new values.
    """

    def __init__(self, cfg, N: int):
        n, m = cfg.B.shape
        self.n, self.m, self.N = n, m, N
        nx, nu = N * n, N * m
        self.nz = nx + nu
        blocks = [cfg.Phi] * (N - 1) + [cfg.P_f] + [cfg.Lambda] * N
        self.P = sp.csc_matrix(2.0 * sp.block_diag(blocks, format="csc"))
        # Equality rows with dense A_i blocks (value 1 as a placeholder keeps the pattern).
        rows, cols, vals, slot = [], [], [], []
        B = np.asarray(cfg.B, float)
        for i in range(N):
            for a in range(n):
                rows.append(i * n + a), cols.append(i * n + a), vals.append(1.0), slot.append(-1)
                if i > 0:
                    for b in range(n):
                        rows.append(i * n + a), cols.append((i - 1) * n + b), vals.append(1.0)
                        slot.append(((i - 1) * n + a) * n + b)
                for b in range(m):
                    rows.append(i * n + a), cols.append(nx + i * m + b), vals.append(-B[a, b])
                    slot.append(-1)
        H_x, H_u, H_f = (np.asarray(M, float) for M in (cfg.H_x, cfg.H_u, cfg.H_f))
        r = N * n
        for M, col0, stride, count in ((H_x, 0, n, N), (H_u, nx, m, N)):
            for i in range(count):
                for a in range(M.shape[0]):
                    for b in range(M.shape[1]):
                        if M[a, b] != 0.0:
                            rows.append(r + a), cols.append(col0 + i * stride + b)
                            vals.append(M[a, b]), slot.append(-1)
                r += M.shape[0]
        for a in range(H_f.shape[0]):
            for b in range(n):
                if H_f[a, b] != 0.0:
                    rows.append(r + a), cols.append((N - 1) * n + b), vals.append(H_f[a, b])
                    slot.append(-1)
        r += H_f.shape[0]
        self.n_eq, self.n_all = N * n, r
        rows, cols = np.asarray(rows), np.asarray(cols)
        order = np.lexsort((rows, cols))
        self.A = sp.csc_matrix(
            (
                np.asarray(vals, float)[order],
                rows[order].astype(np.int64),
                np.searchsorted(cols[order], np.arange(self.nz + 1)),
            ),
            shape=(r, self.nz),
        )
        slot = np.asarray(slot)[order]
        pos = np.flatnonzero(slot >= 0)
        self.A_pos = pos[np.argsort(slot[pos])]  # data index of -A_seq[1:].ravel()[k]

    def data(self, x0, A_seq, hx, hu, hf):
        """Values of the constraint matrix and the right-hand side for one step."""
        Ax = self.A.data.copy()
        Ax[self.A_pos] = -A_seq[1:].ravel()
        rhs = np.concatenate([np.zeros(self.n_eq), hx[1:].ravel(), hu.ravel(), hf])
        rhs[: self.n] = A_seq[0] @ x0
        return Ax, rhs

    def inputs(self, z):
        return z[self.N * self.n :].reshape(self.N, self.m)


def _osqp_runner(qp: _SparseQP):
    import osqp  # an optional peer: measured only where it is installed

    state: dict = {}

    def solve(x0, A_seq, hx, hu, hf):
        Ax, rhs = qp.data(x0, A_seq, hx, hu, hf)
        lo = np.concatenate([rhs[: qp.n_eq], np.full(qp.n_all - qp.n_eq, -np.inf)])
        if "s" not in state:
            s = osqp.OSQP()
            A = qp.A.copy()
            A.data = Ax
            s.setup(
                sp.triu(qp.P, format="csc"),
                np.zeros(qp.nz),
                A,
                lo,
                rhs,
                eps_abs=1e-9,
                eps_rel=1e-9,
                max_iter=200000,
                polishing=True,
                verbose=False,
                warm_starting=True,
            )
            state["s"] = s
        else:
            state["s"].update(Ax=Ax, l=lo, u=rhs)
        res = state["s"].solve(raise_error=False)
        ok = (
            "solved" in str(res.info.status).lower()
            and "inaccurate" not in str(res.info.status).lower()
        )
        return ok, qp.inputs(res.x)

    return solve


def _clarabel_runner(qp: _SparseQP):
    import clarabel  # an optional peer: measured only where it is installed

    state: dict = {}

    def solve(x0, A_seq, hx, hu, hf):
        Ax, rhs = qp.data(x0, A_seq, hx, hu, hf)
        if "s" not in state:
            st = clarabel.DefaultSettings()
            st.verbose = False
            st.presolve_enable = False
            st.input_sparse_dropzeros = False
            st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-9
            A = qp.A.copy()
            A.data = Ax
            cones = [clarabel.ZeroConeT(qp.n_eq), clarabel.NonnegativeConeT(qp.n_all - qp.n_eq)]
            state["s"] = clarabel.DefaultSolver(
                sp.triu(qp.P, format="csc"), np.zeros(qp.nz), A, rhs, cones, st
            )
        else:
            state["s"].update(A=Ax, b=rhs)
        sol = state["s"].solve()
        ok = str(sol.status) == "Solved"
        return ok, qp.inputs(np.asarray(sol.x))

    return solve


def _piqp_runner(cfg, N: int, formulation: str):

    mpc = NominalMPC(
        cfg.B, cfg.Phi, cfg.Lambda, cfg.P_f, cfg.H_x, cfg.H_u, cfg.H_f, N, formulation=formulation
    )

    def solve(x0, A_seq, hx, hu, hf):
        sol = mpc.solve(x0, A_seq, hx, hu, hf)
        return sol.ok, sol.g

    return solve


def _time_qps(runners: dict, samples, rounds: int):
    """Each solver on the same samples, interleaved; wall times and solutions."""
    times = {k: [] for k in runners}
    diffs = {k: 0.0 for k in runners}
    failed = {k: 0 for k in runners}
    for _ in range(rounds):
        for x0, A_seq, _, hx, hu, hf in samples:
            sols = {}
            for name, solve in runners.items():
                t0 = time.perf_counter()
                ok, g = solve(x0, A_seq, hx, hu, hf)
                times[name].append(time.perf_counter() - t0)
                if ok:
                    sols[name] = np.array(g, float)
                else:
                    failed[name] += 1
            ref = sols.get("piqp_sparse")
            if ref is not None:
                for name, g in sols.items():
                    diffs[name] = max(diffs[name], float(np.max(np.abs(g - ref))))
    return times, diffs, failed


