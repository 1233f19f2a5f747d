"""The benchmark behind ``tubempc bench``: the online step against the polytopic routes.

Everything is measured in one process and one run, on the robot's matrices (``A_k`` over 𝒜 from
random reference velocities in Γ and slip estimates in the design range, the box ``W``, the state
box ``E``, the designed ``Ω``, and ``U_k`` from :mod:`tubempc.robot.inputs` with its 4 normals):

1. ``online_step_ms``: :meth:`tubempc.tube_mpc.OnlineTubeMPC.step` (gain (23), tube (24),
   tightening (26), (27), (31), QP (28)-(31)), warm (the first solve is excluded), in closed loop
   with the error system and disturbances in ``W``; median and p99 per horizon.
2. ``tube_ms``: gains + reachable sets + tightened and terminal offsets alone.
3. ``polytope_ms`` / ``tube_ratio_vs_polytope``: the same tube built as the paper did with MPT,
   with explicit polytopes (:class:`tubempc.sets.Polytope`: ``R_{i+1} = A_cl R_i ⊕ W``, then
   ``X ⊖ R_i``, ``U_i ⊖ K_i R_i``, ``Ω ⊖ R_N``), under a time budget per horizon; once one
   horizon exceeds it the larger ones are recorded as ``"skipped"`` (absent from the ratios).
4. ``hull_ms`` / ``tube_ratio_vs_hull``: the fastest polytopic route we can write: vertex sums,
   pruned to the hull with qhull at every step, then support values in the constraint rows.
4b. ``peer_ms`` / ``tube_ratio_vs_peer`` / ``peer_max_diff``: a peer library's tube, ampyc's
   (``compute_drs`` + Pontryagin differences, its constraint-tightening robust MPC), for the
   time-invariant case it handles (``A`` the centre of 𝒜), against ours on the same data;
   ``peer_ms == "not installed"`` without ampyc; same budget and skipping as the polytopic route.
5. ``qp_ms`` and ratios: PIQP sparse (what the controller uses) against PIQP condensed, OSQP and
   Clarabel on the same QPs (set up once and updated in place), with the largest difference of
   their solutions (``qp_max_diff``; the run fails if any exceeds 1e-4).
6. ``fleet_step_us``: per-robot µs of stepping ``M`` robots' online controllers one by one
   against one batch (:func:`tubempc.controllers.robot.step_online_batch`: one tube
   computation and one block-diagonal QP), at N = 3 and 10, with the ratio and ``max_dV``,
   the largest difference of their commands.
7. ``design_ms``: the offline LMI (18) and the terminal set Ω (25).
8. ``machine``: read at run time.

Ratios are always ``other / ours`` measured in the same run, so they survive a noisy machine
better than the absolute times. All times are medians over repetitions unless marked p99.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import os
import platform
import time
from collections.abc import Callable
from importlib import metadata

import numpy
import numpy as np
import scipy
import scipy.sparse as sp
from scipy.spatial import ConvexHull

from .controllers.base import Observation
from .controllers.fleet import FleetStepper
from .controllers.robot import OnlineTubeController, tube_config
from .design import lyapunov_lmi, maximal_rpi, terminal_cost
from .mpc import NominalMPC
from .robot.design import design_for, design_problem
from .robot.error import A_matrix
from .robot.inputs import input_set_offsets
from .scenario import build_reference, load_scenario
from .sets import Polytope
from .tube import gain_operator, reachable_tube, tightened_offsets
from .tube_mpc import OnlineTubeMPC

__all__ = ["bench_scenario", "run_bench", "format_table", "machine_info"]

#: Largest disagreement allowed between the QP solvers' inputs ``g`` (same QP).
QP_AGREEMENT_TOL = 1e-4


def bench_scenario():
    """The benchmark's scenario: the shipped ``challenging`` (the paper's parameters)."""

    return load_scenario("challenging")


# --------------------------------------------------------------------------- machine
def machine_info() -> dict:
    """CPU model, cores, and the versions that matter, read now (never hard-coded)."""

    info: dict = {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(terse=True),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
    }
    try:
        info["cores_available"] = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:  # pragma: no cover - not Linux
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # pragma: no cover
        pass

    for key, dist in (
        ("piqp", "piqp"),
        ("osqp", "osqp"),
        ("clarabel", "clarabel"),
        ("cdd", "pycddlib-standalone"),
    ):
        try:
            info[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:  # pragma: no cover - optional comparisons
            info[key] = None
    return info


# --------------------------------------------------------------------------- data
class _Data:
    """The robot's fixed sets and a stream of realistic step inputs."""

    def __init__(self, scenario, artefact, rng: np.random.Generator, T: int, N_max: int):

        self.s, self.art = scenario, artefact
        r, sets = scenario.robot, scenario.sets
        self.Ts, self.b = r.Ts, r.b
        lo, hi = sets.gamma
        # Reference track velocities: a random walk inside Γ (a reference that turns, speeds up
        # and slows down); the slip estimate a random walk in the design slip range, held over
        # the horizon as the robot adapter does.
        v = np.empty((T + N_max, 2))
        v[0] = rng.uniform(lo, hi, 2)
        for k in range(1, len(v)):
            v[k] = np.clip(v[k - 1] + rng.normal(0.0, 0.1 * (hi - lo), 2), lo, hi)
        s_lo, s_hi = sets.design_slip_range
        slip = np.empty((T, 2))
        slip[0] = rng.uniform(s_lo, s_hi, 2)
        for k in range(1, T):
            step = rng.normal(0.0, 0.05 * (s_hi - s_lo + 1e-3), 2)
            slip[k] = np.clip(slip[k - 1] + step, s_lo, s_hi)
        self.v, self.slip = v, slip
        self.A_true = A_matrix(v[:T, 0], v[:T, 1], slip, self.Ts, self.b)
        self.T = T
        self.rng = rng
        self.E = scenario.E_half
        self.W = scenario.W_half

    def horizon_inputs(self, N: int):
        """Per step ``k``: ``A_{k..k+N-1}`` (N, 3, 3) and the 4 input offsets (N, 4)."""

        r = self.s.robot
        theta_max = float(self.E[2])
        A_all, hu_all = [], []
        for k in range(self.T):
            vr, vl = self.v[k : k + N, 0], self.v[k : k + N, 1]
            A_all.append(A_matrix(vr, vl, self.slip[k], self.Ts, self.b))
            off = input_set_offsets(vr, vl, self.slip[k], self.b, r.v_track_max, theta_max)
            hu_all.append(np.minimum(off[..., :4], off[..., 4:]))
        return A_all, hu_all


def _quantiles(samples_s) -> dict:
    a = np.asarray(samples_s, float) * 1e3
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


# --------------------------------------------------------------------------- 1. online step
class _Loop:
    """The online controller at one horizon in closed loop with the error system (32),
    disturbances uniform in ``W``, a fresh initial error every 25 steps (so that constraints
    are active, not just the origin). ``run(count)`` continues the loop and records times."""

    def __init__(self, data: _Data, N: int, warmup: int = 5):

        self.data, self.N = data, N
        self.cfg = tube_config(data.s, data.art, N)
        self.ctrl = OnlineTubeMPC(self.cfg)
        self.A_all, self.hu_all = data.horizon_inputs(N)
        self.rng = np.random.default_rng(1000 + N)
        self.x = self.rng.uniform(-0.2, 0.2, 3) * data.E
        self.t = 0
        self.times, self.qp_times, self.statuses, self.iters, self.samples = [], [], [], [], []
        self.run(warmup, record=False)  # the first solve sets the solver up

    def run(self, count: int, record: bool = True) -> None:
        data, B = self.data, self.cfg.B
        for _ in range(count):
            k = self.t % data.T
            if self.t % 25 == 0:
                self.x = self.rng.uniform(-0.25, 0.25, 3) * data.E
            A_seq, hu = self.A_all[k], self.hu_all[k]
            t0 = time.perf_counter()
            res = self.ctrl.step(self.x, A_seq, hu)
            dt = time.perf_counter() - t0
            if record:
                self.times.append(dt)
                self.qp_times.append(res.qp.solve_time_s)
                self.statuses.append(res.status)
                self.iters.append(res.qp.iterations)
                if res.status == "ok" and len(self.samples) < 400:
                    self.samples.append((self.x.copy(), A_seq, hu, res.hx, res.hu, res.hf))
            w = self.rng.uniform(-1.0, 1.0, 3) * data.W
            self.x = data.A_true[k] @ self.x + B @ res.u + w
            self.t += 1


# --------------------------------------------------------------------------- 2. our tube
def _our_tube(cfg, L):

    H_x, h_x = np.asarray(cfg.H_x, float), np.asarray(cfg.h_x, float)
    H_u, H_f, h_f = np.asarray(cfg.H_u, float), np.asarray(cfg.H_f, float), np.asarray(cfg.h_f)
    B, W = np.asarray(cfg.B, float), cfg.W

    def run(A_seq, hu):
        tube = reachable_tube(A_seq, B, L, W)
        return tube, tightened_offsets(tube, H_x, h_x, H_u, hu, H_f, h_f)

    return run


def _time_tube(run, A_all, hu_all, reps: int) -> list[float]:
    out = []
    n = len(A_all)
    for r in range(reps):
        A_seq, hu = A_all[r % n], hu_all[r % n]
        t0 = time.perf_counter()
        run(A_seq, hu)
        out.append(time.perf_counter() - t0)
    return out


# --------------------------------------------------------------------------- 3. polytopes
def _polytope_tube(cfg, L, A_seq, hu, budget_s: float):
    """The tube with explicit polytopes; ``None`` if it exceeds ``budget_s``.

    Returns (seconds, support values of R_N in the rows of Ω) for a cross-check.
    """

    t0 = time.perf_counter()
    N = A_seq.shape[0]
    K = L @ A_seq
    A_cl = A_seq + cfg.B @ K
    Wh = np.max(np.abs(cfg.W.generators), axis=1)
    W = Polytope.from_box(cfg.W.center - Wh, cfg.W.center + Wh)
    X = Polytope(cfg.H_x, cfg.h_x)
    Om = Polytope(cfg.H_f, cfg.h_f)
    R = None
    for i in range(1, N + 1):
        R = W if R is None else R.linear_map(A_cl[i - 1]).minkowski_sum(W)
        X.pontryagin_difference(R)  # (26)
        if i < N:
            Polytope(cfg.H_u, hu[i]).pontryagin_difference(R.linear_map(K[i]))  # (27)
        if time.perf_counter() - t0 > budget_s:
            return None
    Om.pontryagin_difference(R)  # (31)
    return time.perf_counter() - t0, R.support(cfg.H_f)


# --------------------------------------------------------------------------- 3b. a peer
def _ampyc():
    """ampyc's tube routines (``compute_drs`` and its Polytope), or None if not installed.
    Its polytope backend announces a missing optional LP solver on import: kept quiet."""

    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            # an optional peer: measured only where it is installed
            from ampyc.utils import Polytope, compute_drs
            from ampyc.utils.polytope.polytope import _support
    except Exception:  # noqa: BLE001 - ImportError, or a broken install: no peer
        return None
    return Polytope, compute_drs, _support


def _peer_tube(cfg, L, A_c, hu0, budget_s: float):
    """The time-invariant tube as ampyc builds it for its constraint-tightening robust MPC
    (``ConstraintTighteningRMPC``): ``F = compute_drs(A + B K, W, N)``, then ``X ⊖ F_i``,
    ``U ⊖ K F_i`` and ``X_f ⊖ F_N``, with ``A = A_c`` (the centre of 𝒜) and ``K = L A_c``.

    Returns (seconds, support of F_N in the rows of Ω), or None past the budget (checked
    between stages: one stage can overrun it). Needs ampyc (:func:`_ampyc`).
    """
    Poly, compute_drs, support = _ampyc()
    N = cfg.N
    K = L @ A_c
    A_cl = A_c + cfg.B @ K
    Wh = np.max(np.abs(cfg.W.generators), axis=1)
    box = np.vstack([np.eye(len(Wh)), -np.eye(len(Wh))])
    W = Poly(A=box, b=np.r_[cfg.W.center + Wh, Wh - cfg.W.center].reshape(-1, 1))
    X = Poly(A=cfg.H_x, b=np.asarray(cfg.h_x).reshape(-1, 1))
    U = Poly(A=cfg.H_u, b=np.asarray(hu0).reshape(-1, 1))
    Xf = Poly(A=cfg.H_f, b=np.asarray(cfg.h_f).reshape(-1, 1))
    t0 = time.perf_counter()
    F = compute_drs(A_cl, W, N)
    if time.perf_counter() - t0 > budget_s:
        return None
    for i in range(1, N):
        _ = X - F[i], U - K @ F[i]
        if time.perf_counter() - t0 > budget_s:
            return None
    _ = Xf - F[-1]
    dt = time.perf_counter() - t0
    sup = np.array([float(np.ravel(support(F[-1], d.reshape(-1, 1)))[0]) for d in cfg.H_f])
    return dt, sup


class _PeerWorker:
    """Runs :func:`_peer_tube` in one worker process, each call bounded by ``timeout_s``.

    The peer's own solves (cvxpy LPs inside ampyc) have no time bound of ours: one stage can
    overrun the budget without end, or raise. In a worker a call that hangs is cut off (the
    worker is then killed: ``"timeout"``), and an exception reaches the caller. One worker
    serves every N, so its imports and solver warm-up are paid once, as in one process."""

    def __init__(self, timeout_s: float, fn: Callable | None = None):
        self.timeout_s = float(timeout_s)
        self.fn = fn or _peer_tube  # (a module-level function: the worker imports it)
        self._pool = None

    def __call__(self, *args):
        """``fn(*args)`` in the worker: its result, ``"timeout"``, or its exception raised."""

        if self._pool is None:
            self._pool = multiprocessing.get_context("spawn").Pool(1)
        job = self._pool.apply_async(self.fn, args)
        try:
            return job.get(self.timeout_s)
        except multiprocessing.TimeoutError:
            self.close()
            return "timeout"

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None


# --------------------------------------------------------------------------- 4. qhull
def _hull_tube(cfg, L):
    """Vertex sums pruned with qhull at every step, then support values (the fastest hull way)."""

    H_x, h_x = np.asarray(cfg.H_x, float), np.asarray(cfg.h_x, float)
    H_u, H_f, h_f = np.asarray(cfg.H_u, float), np.asarray(cfg.H_f, float), np.asarray(cfg.h_f)
    G, c = cfg.W.generators, cfg.W.center
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * G.shape[1])).reshape(G.shape[1], -1).T
    Wv = c + signs @ G.T  # the vertices of W
    B = np.asarray(cfg.B, float)

    def run(A_seq, hu):
        N = A_seq.shape[0]
        K = L @ A_seq
        A_cl = A_seq + B @ K
        hx_t = np.empty((N + 1, H_x.shape[0]))
        hu_t = np.empty((N, H_u.shape[0]))
        hx_t[0], hu_t[0] = h_x, hu[0]
        V = Wv
        for i in range(1, N + 1):
            if i > 1:
                V = ((V @ A_cl[i - 1].T)[:, None, :] + Wv[None, :, :]).reshape(-1, V.shape[1])
                V = V[ConvexHull(V).vertices]
            hx_t[i] = h_x - (H_x @ V.T).max(axis=1)
            if i < N:
                hu_t[i] = hu[i] - ((H_u @ K[i]) @ V.T).max(axis=1)
        hf_t = h_f - (H_f @ V.T).max(axis=1)
        return hx_t, hu_t, hf_t

    return run


# --------------------------------------------------------------------------- 5. QP solvers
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


# --------------------------------------------------------------------------- 6. design
def _design_times(scenario, reps: int) -> dict:

    p = design_problem(scenario)
    t_lmi, t_om = [], []
    lyapunov_lmi(p.A_vertices, p.B, p.Q, p.R)  # first call: imports and cvxpy compilation
    for _ in range(reps):
        t0 = time.perf_counter()
        lyapunov_lmi(p.A_vertices, p.B, p.Q, p.R)
        t_lmi.append(time.perf_counter() - t0)
    term = terminal_cost(p.A_vertices, p.B, p.Phi, p.Lambda)
    for _ in range(reps):
        t0 = time.perf_counter()
        maximal_rpi(p.A_vertices, p.X, p.W, B=p.B, gains=term.gains, U=p.U, max_iter=p.max_iter)
        t_om.append(time.perf_counter() - t0)
    return {"lmi": float(np.median(t_lmi)) * 1e3, "omega": float(np.median(t_om)) * 1e3}


# --------------------------------------------------------------------------- run
def _fleet_step_times(scenario, artefact, N: int, sizes, reps: int, rng) -> dict:
    """Per-robot cost of stepping ``M`` robots: one by one against one batch (same run).

    The robot controllers stepped by :class:`tubempc.controllers.fleet.FleetStepper`
    (:func:`tubempc.controllers.robot.step_online_batch`), fed the
    same observations (``M`` robots at random points of the reference), interleaved rep by
    rep; ``max_dV`` is the largest difference of the commands.
    """

    ref = build_reference(scenario)
    T = ref.pose.shape[0] - N - 1
    out = {}
    for M in sizes:
        one = [OnlineTubeController(scenario, artefact, N) for _ in range(M)]
        many = [OnlineTubeController(scenario, artefact, N) for _ in range(M)]
        stepper = FleetStepper(min_batch=2)
        t1, t2, dV = [], [], 0.0
        for r in range(reps + 1):
            obs = []
            for _ in range(M):
                k = int(rng.integers(0, T))
                w = ref.window(k, N)
                pose = w.pose[0] + rng.normal(0.0, [0.01, 0.01, 0.01])
                obs.append(Observation(k, k * scenario.robot.Ts, pose, np.array([0.15, 0.17]), w))
            a = time.perf_counter()
            c1 = [c.step(o) for c, o in zip(one, obs)]
            b = time.perf_counter()
            c2 = stepper.step(many, obs).as_list()
            c = time.perf_counter()
            if r:  # the first round sets the solvers up
                t1.append((b - a) / M)
                t2.append((c - b) / M)
            dV = max(dV, max(float(np.max(np.abs(x.V - y.V))) for x, y in zip(c1, c2)))
        single, batched = float(np.median(t1)) * 1e6, float(np.median(t2)) * 1e6
        out[str(M)] = {
            "single_us": single,
            "batch_us": batched,
            "ratio": single / batched,
            "max_dV": dV,
        }
    return out


def run_bench(
    quick: bool = False,
    horizons=(3, 5, 10, 20, 30, 50),
    progress: Callable[[str], None] | None = None,
    *,
    steps: int | None = None,
    tube_reps: int | None = None,
    qp_samples: int | None = None,
    polytope_budget_s: float | None = None,
    design_reps: int | None = None,
    fleet_sizes: tuple[int, ...] | None = None,
    cache_dir=None,
    seed: int = 7,
) -> dict:
    """Run the benchmark; returns one JSON-able dict (module docstring for the keys).

    ``quick`` (about half a minute on a 2-core machine) lowers the repetitions and the
    polytopic time budget; the keyword arguments override single counts (the tests use tiny
    ones). ``progress(message)`` is called between the parts.
    """

    def say(msg: str) -> None:
        if progress is not None:
            progress(msg)

    horizons = tuple(int(N) for N in horizons)
    steps = steps or (60 if quick else 400)
    tube_reps = tube_reps or (100 if quick else 1000)
    qp_samples = qp_samples or (10 if quick else 40)
    budget = polytope_budget_s or (2.0 if quick else 20.0)
    design_reps = design_reps or (1 if quick else 3)
    hull_reps = 3 if quick else 10

    t_run = time.perf_counter()
    scenario = bench_scenario()
    say("design (cached if possible)")
    artefact, _ = design_for(scenario, cache_dir)
    data = _Data(scenario, artefact, np.random.default_rng(seed), T=200, N_max=max(horizons))

    out: dict = {
        "quick": bool(quick),
        "scenario": scenario.name + " (design slip range 0-0.1)",
        "horizons": list(horizons),
        "online_step_ms": {},
        "online_qp_ms": {},
        "online_ok_fraction": {},
        "qp_iterations": {},
        "tube_ms": {},
        "polytope_ms": {},
        "tube_ratio_vs_polytope": {},
        "polytope_max_diff": {},
        "hull_ms": {},
        "tube_ratio_vs_hull": {},
        "hull_max_diff": {},
        "peer_ms": {},
        "tube_ratio_vs_peer": {},
        "peer_max_diff": {},
        "qp_ms": {},
        "qp_condensed_vs_sparse": {},
        "qp_osqp_vs_piqp": {},
        "qp_clarabel_vs_piqp": {},
        "qp_max_diff": {},
        "qp_failed": {},
    }
    # 1, 2: the online step and our tube, in rounds over all horizons, so that a burst of load
    # on a shared machine spreads over every N instead of spoiling one.
    loops = {}
    tubes, tube_times = {}, {}
    for N in horizons:
        say(f"N={N}: set-up")
        loops[N] = lp = _Loop(data, N)
        L = gain_operator(lp.cfg.B, lp.cfg.P, lp.cfg.R)
        tubes[N] = _our_tube(lp.cfg, L)
        tubes[N](lp.A_all[0], lp.hu_all[0])
        tube_times[N] = []
    rounds = 2 if quick else 5
    for r in range(rounds):
        say(f"online step and tube, round {r + 1}/{rounds}")
        for N in horizons:
            loops[N].run(max(1, steps // rounds))
            lp = loops[N]
            tube_times[N] += _time_tube(tubes[N], lp.A_all, lp.hu_all, max(1, tube_reps // rounds))
    for N in horizons:
        key, lp = str(N), loops[N]
        out["online_step_ms"][key] = _quantiles(lp.times)
        out["online_qp_ms"][key] = _quantiles(lp.qp_times)
        out["online_ok_fraction"][key] = float(np.mean([s == "ok" for s in lp.statuses]))
        out["qp_iterations"][key] = float(np.median(lp.iters))
        out["tube_ms"][key] = float(np.median(tube_times[N])) * 1e3

    polytope_over = peer_over = False
    have_peer = _ampyc() is not None
    if not have_peer:
        out["peer_ms"] = "not installed"
    peer = _PeerWorker(timeout_s=max(10.0, 5.0 * budget)) if have_peer else None
    warm_cfg = None
    try:
        for N in horizons:
            key, lp = str(N), loops[N]
            cfg, A_all, hu_all = lp.cfg, lp.A_all, lp.hu_all
            L = gain_operator(cfg.B, cfg.P, cfg.R)
            ours = tubes[N]
            t_ours = out["tube_ms"][key] * 1e-3

            say(f"N={N}: hull route")
            hull = _hull_tube(cfg, L)
            _, (hx, hu, hf) = ours(A_all[0], hu_all[0])
            hx2, hu2, hf2 = hull(A_all[0], hu_all[0])  # also the untimed first call (qhull warm-up)
            out["hull_max_diff"][key] = float(
                max(np.max(np.abs(hx - hx2)), np.max(np.abs(hu - hu2)), np.max(np.abs(hf - hf2)))
            )
            t_hull = float(np.median(_time_tube(hull, A_all[1:], hu_all[1:], hull_reps)))
            out["hull_ms"][key] = t_hull * 1e3
            out["tube_ratio_vs_hull"][key] = t_hull / t_ours

            if polytope_over:
                out["polytope_ms"][key] = "skipped"
            else:
                say(f"N={N}: polytope route (budget {budget:g} s)")
                if warm_cfg is None:  # first use of qhull/HiGHS/cdd: imports, not timed
                    warm_cfg = _polytope_tube(cfg, L, A_all[1][:2], hu_all[1][:2], budget)
                res = _polytope_tube(cfg, L, A_all[0], hu_all[0], budget)
                if res is None:
                    polytope_over = True
                    out["polytope_ms"][key] = "skipped"
                else:
                    t_poly, sup = res
                    # fast enough to repeat: median of three, on other steps' data
                    if t_poly < 0.3 * budget / 3:
                        more = [_polytope_tube(cfg, L, A_all[j], hu_all[j], budget) for j in (1, 2)]
                        t_poly = float(np.median([t_poly] + [r[0] for r in more if r is not None]))
                    out["polytope_ms"][key] = t_poly * 1e3
                    out["tube_ratio_vs_polytope"][key] = t_poly / t_ours
                    out["polytope_max_diff"][key] = float(np.max(np.abs((cfg.h_f - hf) - sup)))

            if not have_peer:
                pass
            elif peer_over:
                out["peer_ms"][key] = "skipped"
            else:
                say(f"N={N}: peer (ampyc) route (budget {budget:g} s)")
                A_c = artefact.problem.A_vertices.mean(axis=0)
                hu0 = hu_all[0][0]
                try:
                    res = peer(cfg, L, A_c, hu0, budget)
                except Exception as e:  # noqa: BLE001 - the peer's own failure: said, not fatal
                    res = f"failed: {type(e).__name__}: {e}"[:200]
                if res is None or res == "timeout":
                    peer_over = True  # (larger N take longer still)
                    out["peer_ms"][key] = "skipped"
                elif isinstance(res, str):
                    out["peer_ms"][key] = res
                else:
                    t_peer, sup = res
                    # our tube on the same, time-invariant data
                    A_ti = np.broadcast_to(A_c, (N,) + A_c.shape).copy()
                    hu_ti = np.broadcast_to(hu0, (N,) + hu0.shape).copy()
                    _, (_, _, hf_ti) = ours(A_ti, hu_ti)
                    t_ti = float(np.median(_time_tube(ours, A_ti[None], hu_ti[None], 200)))
                    out["peer_ms"][key] = t_peer * 1e3
                    out["tube_ratio_vs_peer"][key] = t_peer / t_ti
                    out["peer_max_diff"][key] = float(np.max(np.abs((cfg.h_f - hf_ti) - sup)))

            say(f"N={N}: QP solvers")
            samples = lp.samples[:qp_samples]
            if samples:
                qp = _SparseQP(cfg, N)
                runners = {
                    "piqp_sparse": _piqp_runner(cfg, N, "sparse"),
                    "piqp_condensed": _piqp_runner(cfg, N, "condensed"),
                    "osqp": _osqp_runner(qp),
                    "clarabel": _clarabel_runner(qp),
                }
                _time_qps(runners, samples[:2], 1)  # set-up solves, not timed
                times, diffs, failed = _time_qps(runners, samples, 2 if quick else 3)
                med = {k: float(np.median(v)) for k, v in times.items()}
                out["qp_ms"][key] = {k: v * 1e3 for k, v in med.items()}
                base = med["piqp_sparse"]
                out["qp_condensed_vs_sparse"][key] = med["piqp_condensed"] / base
                out["qp_osqp_vs_piqp"][key] = med["osqp"] / base
                out["qp_clarabel_vs_piqp"][key] = med["clarabel"] / base
                out["qp_max_diff"][key] = diffs
                out["qp_failed"][key] = failed
                worst = max(diffs.values())
                if worst > QP_AGREEMENT_TOL:
                    raise AssertionError(
                        f"N={N}: QP solvers disagree by {worst:.2e} > {QP_AGREEMENT_TOL:g}: {diffs}"
                    )

    finally:  # the peer's worker process ends whatever happened here
        if peer is not None:
            peer.close()
    say("fleet: robots stepped one by one and as one batch")
    fleet_sizes = fleet_sizes or ((1, 10, 100) if quick else (1, 10, 100, 500))
    out["fleet_step_us"] = {
        str(N): _fleet_step_times(
            scenario, artefact, N, fleet_sizes, 3 if quick else 7, np.random.default_rng(seed)
        )
        for N in (3, 10)
    }
    say("offline design (LMI, Omega)")
    out["design_ms"] = _design_times(scenario, design_reps)
    out["machine"] = machine_info()
    out["wall_s"] = time.perf_counter() - t_run
    return out


# --------------------------------------------------------------------------- table
def _fmt(v, unit: str = "", digits: int = 3) -> str:
    if isinstance(v, str):
        return v
    if v is None:
        return "-"
    return f"{v:.{digits}g}{unit}"


def _peer(result: dict, key: str, N: str):
    """A per-horizon peer figure, or why there is none."""
    if isinstance(result.get("peer_ms"), str):
        return result["peer_ms"]
    v = result.get(key, {}).get(N)
    v = v if v is not None else result.get("peer_ms", {}).get(N)
    return "failed" if isinstance(v, str) and v.startswith("failed") else v  # (JSON: why)


def format_table(result: dict) -> str:
    """The benchmark as a plain-text table for people."""
    hs = [str(N) for N in result["horizons"]]
    cols = [
        ("N", lambda k: k),
        ("step med ms", lambda k: _fmt(result["online_step_ms"][k]["median"])),
        ("step p99 ms", lambda k: _fmt(result["online_step_ms"][k]["p99"])),
        ("QP ms", lambda k: _fmt(result["online_qp_ms"][k]["median"])),
        ("tube ms", lambda k: _fmt(result["tube_ms"][k])),
        ("polytope ms", lambda k: _fmt(result["polytope_ms"].get(k))),
        ("×poly", lambda k: _fmt(result["tube_ratio_vs_polytope"].get(k), "×")),
        ("hull ms", lambda k: _fmt(result["hull_ms"][k])),
        ("×hull", lambda k: _fmt(result["tube_ratio_vs_hull"][k], "×")),
        ("×ampyc", lambda k: _fmt(_peer(result, "tube_ratio_vs_peer", k), "×")),
        ("cond/sparse", lambda k: _fmt(result["qp_condensed_vs_sparse"].get(k), "×")),
        ("osqp/piqp", lambda k: _fmt(result["qp_osqp_vs_piqp"].get(k), "×")),
        ("clarabel/piqp", lambda k: _fmt(result["qp_clarabel_vs_piqp"].get(k), "×")),
    ]
    rows = [[name for name, _ in cols]] + [[f(k) for _, f in cols] for k in hs]
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    d = result["design_ms"]
    m = result["machine"]
    fleet = result.get("fleet_step_us", {})
    lines += [
        "",
        "fleet step, µs per robot (one by one → one batch, ×):",
        *(
            f"  N={N}: "
            + ", ".join(
                f"M={M}: {_fmt(v['single_us'])} → {_fmt(v['batch_us'])} ({_fmt(v['ratio'])}×)"
                for M, v in by_m.items()
            )
            for N, by_m in fleet.items()
        ),
        f"offline design: LMI (18) {_fmt(d['lmi'])} ms, Omega (25) {_fmt(d['omega'])} ms",
        "QP max |Δg| vs PIQP sparse: "
        + ", ".join(
            f"N={k}: {max(result['qp_max_diff'][k].values()):.1e}"
            for k in hs
            if k in result["qp_max_diff"]
        ),
        f"machine: {m.get('cpu')}, {m.get('cores')} cores, Python {m.get('python')}, "
        f"numpy {m.get('numpy')}, PIQP {m.get('piqp')}",
        f"(quick={result['quick']}, {result['wall_s']:.0f} s; ratios are other/ours, same run)",
    ]
    return "\n".join(lines)
