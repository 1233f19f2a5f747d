"""The routes we compare our tube with: explicit polytopes (the paper's MPT route), a peer
library's tube (ampyc's), and vertex sums pruned by qhull."""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import time
from collections.abc import Callable

import numpy as np
from scipy.spatial import ConvexHull

from ..sets import Polytope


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
