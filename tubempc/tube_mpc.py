"""The online robust tube MPC of the paper, for a generic LTV system (1): the control law (5).

One step at time k, given the measured state ``x_k`` and the predicted ``A_{k..k+N-1}`` and input
set offsets over the horizon:

1. gains ``K_{k+i}`` (23) and reachable sets ``R_i`` (24) from ``R_0 = {0}`` — :mod:`tubempc.tube`;
2. tightened sets (26), (27) and terminal set ``Ω ⊖ R_N`` (31) — exact support-function offsets;
3. the nominal QP (28)-(31) — :class:`tubempc.mpc.NominalMPC`;
4. ``u_k = K_k x̄_k + g_k`` (5) with ``x̄_k = x_k - x̃_k`` (4); the nominal state is advanced by (3).

Nominal state. ``nominal="measured"`` (default) re-initialises ``x̃_k = x_k`` at every step, as the
paper's ``R_k = {0}`` states (Chisci et al. 2001): then ``x̄_k = 0`` and ``u_k = g_k``.
``nominal="propagate"`` keeps ``x̃_{k+1} = A_k x̃_k + B g_k`` between steps; the known error
``x̄_k`` then enters the tube as the point ``Φ_i x̄_k`` (an exact offset of every constraint), so the
guarantees are the same.

Fallback (``step`` never raises in operation). When the QP is not solved:

1. ``"reinit"`` — (propagate mode only) re-initialise ``x̃_k = x_k`` and solve again;
2. ``"shifted"`` — apply the previous plan shifted by one step, ``u = K_k x̄_k + g_{k|k-1}``, while
   it lasts (the recursive-feasibility candidate of the tube MPC);
3. ``"local_gain"`` — ``u = K_k x_k`` alone.

Whatever the source, an applied ``u`` outside ``U_k`` is moved back along the segment towards
the Chebyshev centre of ``U_k`` (counted as ``clamped``): the input constraint is never broken
by a fallback. Only an empty ``U_k`` leaves a violation, the least one possible.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ._checks import check_array
from .errors import DimensionError
from .mpc import BatchNominalMPC, MPCSolution, NominalMPC
from .sets import Polytope
from .tube import (
    Tube,
    TubeW,
    batch_offsets,
    gain_operator,
    known_error,
    reachable_tube,
    tightened_offsets,
)

__all__ = [
    "TubeMPCConfig",
    "StepResult",
    "StepDiagnostics",
    "OnlineTubeMPC",
    "OfflineTubeMPC",
    "BatchTubeMPC",
    "BatchColumns",
]


@dataclass(frozen=True)
class TubeMPCConfig:
    """Everything the online controller needs, fixed offline.

    B (n, m); P (n, n) from the LMI (18); R (m, m); Phi, Lambda, P_f the MPC weights and terminal
    cost Υ; H_x, h_x the state set X; H_u (r_u, m) the (constant) rows of U; H_f, h_f the
    terminal set Ω; W the additive uncertainty (a :class:`~tubempc.tube.TubeW` or a bounded
    :class:`~tubempc.sets.Polytope`, turned into the zonotope form when it is a box); N the
    horizon.

    Optional run-time checks (set by :meth:`from_design`): ``A_vertices (J, n, n)`` the
    design's vertices: an ``A_k`` farther than ``hull_tol`` (relative) from their convex hull is
    flagged ``outside_hull``; ``hu_max (r_u,)`` the design's input offsets: a step's
    ``hu_seq`` above them is flagged ``wide_inputs``. Both void the guarantee; the step is
    still taken, and counted.

    Every array is checked at construction; an error names the argument.
    """

    B: np.ndarray
    P: np.ndarray
    R: np.ndarray
    Phi: np.ndarray
    Lambda: np.ndarray
    P_f: np.ndarray
    H_x: np.ndarray
    h_x: np.ndarray
    H_u: np.ndarray
    H_f: np.ndarray
    h_f: np.ndarray
    W: TubeW
    N: int
    nominal: str = "measured"
    formulation: str = "sparse"
    A_vertices: np.ndarray | None = None
    hu_max: np.ndarray | None = None
    hull_tol: float = 1e-9

    def __post_init__(self):
        B = check_array(self.B, "B", (None, None))
        n, m = B.shape
        shapes = {
            "P": (n, n),
            "R": (m, m),
            "Phi": (n, n),
            "Lambda": (m, m),
            "P_f": (n, n),
            "H_x": (None, n),
            "H_u": (None, m),
            "H_f": (None, n),
        }
        checked = {"B": B}
        for name, shape in shapes.items():
            checked[name] = check_array(getattr(self, name), name, shape)
        checked["h_x"] = check_array(self.h_x, "h_x", (checked["H_x"].shape[0],))
        checked["h_f"] = check_array(self.h_f, "h_f", (checked["H_f"].shape[0],))
        if self.A_vertices is not None:
            checked["A_vertices"] = check_array(self.A_vertices, "A_vertices", (None, n, n))
        if self.hu_max is not None:
            checked["hu_max"] = check_array(self.hu_max, "hu_max", (checked["H_u"].shape[0],))
        W = self.W
        if isinstance(W, Polytope):
            if W.dim != n:
                raise DimensionError(f"W: expected dimension {n}, got {W.dim}")
            W = TubeW.from_polytope(W)
        elif not isinstance(W, TubeW):
            raise DimensionError(f"W: expected a TubeW or a Polytope, got {type(W).__name__}")
        if W.dim != n:
            raise DimensionError(f"W: expected dimension {n}, got {W.dim}")
        if isinstance(self.N, bool) or not isinstance(self.N, (int, np.integer)) or self.N < 1:
            raise DimensionError(f"N: expected a positive integer, got {self.N!r}")
        if self.nominal not in ("measured", "propagate"):
            raise DimensionError(
                f"nominal: expected 'measured' or 'propagate', got {self.nominal!r}"
            )
        if self.formulation not in ("sparse", "condensed"):
            raise DimensionError(
                f"formulation: expected 'sparse' or 'condensed', got {self.formulation!r}"
            )
        if not (isinstance(self.hull_tol, (int, float)) and self.hull_tol >= 0):
            raise DimensionError("hull_tol: expected a non-negative number")
        for name, a in checked.items():
            object.__setattr__(self, name, a)
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "N", int(self.N))

    @classmethod
    def from_design(
        cls,
        design,
        N: int,
        *,
        W=None,
        nominal: str = "measured",
        formulation: str = "sparse",
        hull_tol: float = 1e-9,
    ) -> TubeMPCConfig:
        """The configuration of a design artefact (:func:`tubempc.artefact.compute_design`).

        Takes ``B, R, Phi, Lambda, X, U, W`` and the vertices from ``design.problem`` and
        ``P``, ``P_terminal``, ``Omega`` from the solution; ``W`` may be given to override the
        design's (a ``Polytope`` or a ``TubeW``). The input rows are those of ``U``, so a step's
        ``hu_seq`` is ``(N, len(U.b))`` (``np.tile(U.b, (N, 1))`` for a constant ``U``), and
        offsets above ``U.b`` are flagged, as is an ``A_k`` outside the vertex hull.
        """
        p = design.problem
        return cls(
            B=p.B,
            P=design.P,
            R=p.R,
            Phi=p.Phi,
            Lambda=p.Lambda,
            P_f=design.P_terminal,
            H_x=p.X.A,
            h_x=p.X.b,
            H_u=p.U.A,
            H_f=design.Omega.A,
            h_f=design.Omega.b,
            W=p.W if W is None else W,
            N=N,
            nominal=nominal,
            formulation=formulation,
            A_vertices=p.A_vertices,
            hu_max=p.U.b,
            hull_tol=hull_tol,
        )


@dataclass(frozen=True, slots=True)
class StepResult:
    """The outcome of one controller step.

    u : (m,) applied input (5); g : (m,) nominal input; K : (m, n) gain K_k (23);
    x_nominal : (n,) nominal state x̃_k used; status : "ok" or the fallback used;
    qp : the QP result; hx, hu, hf : tightened offsets (26), (27), (31);
    times in seconds; flags : what voids the guarantee at this step (``"outside_hull"``: an
    ``A_k`` outside the design's vertex hull; ``"wide_inputs"``: input offsets above the
    design's ``U``), empty normally.
    """

    u: np.ndarray
    g: np.ndarray
    K: np.ndarray
    x_nominal: np.ndarray
    status: str
    qp: MPCSolution
    hx: np.ndarray
    hu: np.ndarray
    hf: np.ndarray
    tube_time_s: float
    qp_time_s: float
    total_time_s: float
    counters: dict = field(default_factory=dict)
    flags: tuple = ()


def _empty() -> np.ndarray:
    return np.empty(0)


@dataclass(frozen=True, slots=True)
class StepDiagnostics:
    """What a controller's step reports beside its input: the wire's
    :class:`~tubempc.wire.messages.Diagnostics` (the robot's and any system's alike).

    qp_status : the QP's status name, ``""`` without a QP (the linear feedback).
    qp_iterations, qp_time_ms, tube_time_ms : the solver's work and the step's timings.
    nominal_state : (n,) the nominal state x̃_k used. tightened_x_b, tightened_u_b : the offsets
    of ``E ⊖ R_N`` (26) and ``U_{N-1} ⊖ K R_{N-1}`` (27) (the sets of the paper's figures 5
    and 9). tube_support : ``h_x`` minus the former (what the tube takes of each bound).
    tightened_f_b : ``Ω ⊖ R_N`` (31). nominal_plan : (N+1, n) the QP's nominal prediction, when
    it was solved (else empty). extra : a controller's own numbers (the LF's gains).
    Empty arrays where a controller has none.
    """

    qp_status: str = ""
    qp_iterations: int = 0
    qp_time_ms: float = 0.0
    tube_time_ms: float = 0.0
    nominal_state: np.ndarray = field(default_factory=_empty)
    tightened_x_b: np.ndarray = field(default_factory=_empty)
    tightened_u_b: np.ndarray = field(default_factory=_empty)
    tube_support: np.ndarray = field(default_factory=_empty)
    tightened_f_b: np.ndarray = field(default_factory=_empty)
    nominal_plan: np.ndarray = field(default_factory=_empty)
    extra: dict = field(default_factory=dict)

    @classmethod
    def of_step(cls, h_x: np.ndarray, res: StepResult, n: int) -> StepDiagnostics:
        """The diagnostics of one tube MPC step ``res`` of a controller whose state
        constraints have offsets ``h_x`` and whose state has ``n`` components."""
        solved = res.qp is not None
        return cls(
            qp_status=res.qp.status if solved else "none",
            qp_iterations=res.qp.iterations if solved else 0,
            qp_time_ms=res.qp_time_s * 1e3,
            tube_time_ms=res.tube_time_s * 1e3,
            nominal_state=res.x_nominal,
            tightened_x_b=res.hx[-1] if res.hx.size else np.empty(0),
            tightened_u_b=res.hu[-1] if res.hu.size else np.empty(0),
            tube_support=(h_x - res.hx[-1]) if res.hx.size else np.empty(0),
            tightened_f_b=res.hf,
            nominal_plan=(res.qp.x if solved and res.qp.ok and res.qp.x is not None
                          else np.empty((0, n))),
        )  # fmt: skip


class OnlineTubeMPC:
    """The paper's controller for ``x_{k+1} = A_k x_k + B u_k + w_k`` (1)."""

    def __init__(self, config: TubeMPCConfig):
        if config.nominal not in ("measured", "propagate"):
            raise ValueError(f"nominal must be 'measured' or 'propagate', not {config.nominal!r}")
        self.cfg = config
        B = np.asarray(config.B, float)
        self.n, self.m = B.shape
        self.N = int(config.N)
        self.B = B
        self._L = gain_operator(B, config.P, config.R)  # K_k = L A_k, eq. (23)
        self.H_x = np.asarray(config.H_x, float)
        self.h_x = np.asarray(config.h_x, float)
        self.H_u = np.asarray(config.H_u, float)
        self.H_f = np.asarray(config.H_f, float)
        self.h_f = np.asarray(config.h_f, float)
        if config.W.dim != self.n:
            raise DimensionError(f"W has dimension {config.W.dim}, the system {self.n}")
        self.qp = NominalMPC(
            B,
            config.Phi,
            config.Lambda,
            config.P_f,
            self.H_x,
            self.H_u,
            self.H_f,
            self.N,
            formulation=config.formulation,
        )
        self.batch_key = _config_key(config)
        self._batch_solo = 0  # steps left to solve alone in a batch (BatchTubeMPC.SOLO_STEPS)
        self.counters = {
            "steps": 0,
            "infeasible": 0,
            "reinit": 0,
            "shifted": 0,
            "local_gain": 0,
            "clamped": 0,
            "bad_measurement": 0,
            "outside_hull": 0,
            "wide_inputs": 0,
        }
        self._hull = None
        if config.A_vertices is not None:
            V = np.asarray(config.A_vertices, float)
            scale = max(1.0, float(np.abs(V).max()))
            # [vec(A^j); 1] as columns: A in the hull iff an l >= 0 meets M l = [vec(A); 1]
            M = np.vstack([V.reshape(len(V), -1).T, np.ones(len(V))])
            self._hull = (M, config.hull_tol * scale)
        self._hu_max = None if config.hu_max is None else np.asarray(config.hu_max, float)
        self.reset()

    def reset(self) -> None:
        """Forget the nominal state and the previous plan."""
        self._x_nom: np.ndarray | None = None
        self._plan: np.ndarray | None = None  # (j, m) remaining shifted nominal inputs
        self._plan_x: np.ndarray | None = None  # (j+1, n) their nominal states

    def _gain(self, A_seq: np.ndarray) -> np.ndarray:
        """K_k of (23) for the first step."""
        return self._L @ A_seq[0]

    def tightened(self, A_seq, hu_seq) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The exact offsets (26), (27), (31) of one step: ``hx (N+1, r_x)``, ``hu (N, r_u)``,
        ``hf (r_f,)`` for ``A_seq (N, n, n)`` and ``hu_seq (N, r_u)``."""
        _, hx, hu, hf, _, _, _ = self._offsets(
            np.asarray(A_seq, float), np.asarray(hu_seq, float), None
        )
        return hx, hu, hf

    def _offsets(self, A_seq, hu_seq, xbar):
        t0 = time.perf_counter()
        tube = reachable_tube(A_seq, self.B, self._L, self.cfg.W)
        hx, hu, hf = tightened_offsets(
            tube, self.H_x, self.h_x, self.H_u, hu_seq, self.H_f, self.h_f
        )
        cx = cu = None
        if xbar is not None and np.any(xbar):  # propagate mode
            cx, cu = known_error(tube.A_cl, tube.K, xbar)
        return tube, hx, hu, hf, cx, cu, time.perf_counter() - t0

    def step(self, x: np.ndarray, A_seq: np.ndarray, hu_seq: np.ndarray) -> StepResult:
        """One control step.

        Parameters
        ----------
        x : (n,) measured state x_k.
        A_seq : (N, n, n) system matrices A_{k..k+N-1}.
        hu_seq : (N, r_u) offsets of the input sets U_{k..k+N-1} (rows ``H_u``).
        """
        t_start = time.perf_counter()
        self.counters["steps"] += 1
        x = np.asarray(x, float)
        A_seq = np.asarray(A_seq, float)
        hu_seq = np.asarray(hu_seq, float)
        if x.shape != (self.n,) or A_seq.shape != (self.N, self.n, self.n):
            raise DimensionError(
                f"x must be ({self.n},) and A_seq ({self.N}, {self.n}, {self.n}); "
                f"got {x.shape} and {A_seq.shape}"
            )
        if hu_seq.shape != (self.N, self.H_u.shape[0]):
            raise DimensionError(
                f"hu_seq must be ({self.N}, {self.H_u.shape[0]}), got {hu_seq.shape}"
            )
        K0 = self._gain(A_seq)
        if not (
            np.isfinite(x).all() and np.isfinite(A_seq).all() and np.isfinite(hu_seq).all()
        ):
            return self._fallback_zero(x, A_seq, hu_seq, K0, t_start)

        propagate = self.cfg.nominal == "propagate" and self._x_nom is not None
        x_nom = self._x_nom if propagate else x
        xbar = x - x_nom
        tube, hx, hu, hf, cx, cu, t_tube = self._offsets(A_seq, hu_seq, xbar if propagate else None)
        sol = self.qp.solve(x_nom, A_seq, hx, hu, hf, cx, cu)
        return self._conclude(
            x, A_seq, hu_seq, K0, propagate, x_nom, xbar, (hx, hu, hf), sol, t_tube, t_start
        )

    def _conclude(
        self, x, A_seq, hu_seq, K0, propagate, x_nom, xbar, offsets, sol, t_tube, t_start
    ) -> StepResult:
        """After the QP: the control law (5) and the nominal update (3), or the fallbacks."""
        hx, hu, hf = offsets
        flags = self._flags(A_seq, hu_seq)
        t_qp = sol.solve_time_s
        status = "ok"
        if not sol.ok and propagate:
            self.counters["reinit"] += 1
            status = "reinit"
            x_nom, xbar = x, np.zeros_like(x)
            tube, hx, hu, hf, _, _, dt = self._offsets(A_seq, hu_seq, None)
            t_tube += dt
            sol = self.qp.solve(x_nom, A_seq, hx, hu, hf)
            t_qp += sol.solve_time_s
        if sol.ok:
            g = sol.g[0]
            u = K0 @ xbar + g  # eq. (5)
            self._x_nom = sol.x[1]  # eq. (3): x̃_{k+1} = A_k x̃_k + B g_k
            self._plan = sol.g[1:]
            self._plan_x = sol.x[1:]
        else:
            self.counters["infeasible"] += 1
            if self._plan is not None and len(self._plan) > 0:
                status = "shifted"
                self.counters["shifted"] += 1
                g = self._plan[0]
                # the nominal state advanced by (3) at the last step (the plan's own state
                # was predicted with older A matrices)
                x_nom = self._x_nom if self._x_nom is not None else self._plan_x[0]
                u = K0 @ (x - x_nom) + g
                self._x_nom = A_seq[0] @ x_nom + self.B @ g
                self._plan = self._plan[1:]
                self._plan_x = self._plan_x[1:]
            else:
                status = "local_gain"
                self.counters["local_gain"] += 1
                g = np.zeros(self.m)
                u = K0 @ x
                self._x_nom = None
                self._plan = None
        u = self._into_input_set(u, hu_seq[0])
        return StepResult(
            u=u,
            g=g,
            K=K0,
            x_nominal=np.array(x_nom),
            status=status,
            qp=sol,
            hx=hx,
            hu=hu,
            hf=hf,
            tube_time_s=t_tube,
            qp_time_s=t_qp,
            total_time_s=time.perf_counter() - t_start,
            counters=dict(self.counters),
            flags=flags,
        )

    def _flags(self, A_seq: np.ndarray, hu_seq: np.ndarray) -> tuple:
        """What voids the guarantee at this step (see :class:`StepResult`), counted."""
        flags = []
        if self._hull is not None and not all(self._in_hull(A) for A in _distinct(A_seq)):
            flags.append("outside_hull")
        if self._hu_max is not None:
            lim = self._hu_max + 1e-9 * np.maximum(1.0, np.abs(self._hu_max))
            if np.any(hu_seq > lim):
                flags.append("wide_inputs")
        for f in flags:
            self.counters[f] += 1
        return tuple(flags)

    def _in_hull(self, A: np.ndarray) -> bool:
        """``A`` within ``hull_tol`` of the convex hull of the design's vertices (one NNLS)."""
        from scipy.optimize import nnls  # (heavy: scipy's submodules load on first use)

        M, tol = self._hull
        _, resid = nnls(M, np.append(A.ravel(), 1.0))
        return resid <= tol

    def _into_input_set(self, u: np.ndarray, h_u: np.ndarray) -> np.ndarray:
        """``u`` itself if it lies in ``U_k = {H_u u <= h_u}`` (to the solver's tolerance);
        otherwise the point where the segment from the Chebyshev centre of ``U_k`` to ``u``
        leaves ``U_k``; for an empty ``U_k``, the point of least (normalised) violation."""
        a = self.H_u @ u if math.isfinite(float(np.add.reduce(u))) else None
        if a is not None and (a <= h_u + 1e-7 * np.maximum(1.0, np.abs(h_u))).all():
            return u
        self.counters["clamped"] += 1
        c, r = _chebyshev(self.H_u, h_u)
        if a is None or r <= 0.0:
            return c
        d = self.H_u @ (u - c)
        pos = d > 0
        t = float(np.min((h_u[pos] - self.H_u[pos] @ c) / d[pos])) if np.any(pos) else 1.0
        return c + max(0.0, min(1.0, t)) * (u - c)

    def _fallback_zero(self, x, A_seq, hu_seq, K0, t_start) -> StepResult:
        """Non-finite data (a measurement, a parameter preview): no step is taken on it; the
        zero input (moved into ``U_k``) is returned with the status ``bad_measurement``,
        counted, and the nominal state and plan are forgotten."""
        self.counters["bad_measurement"] += 1
        self.reset()
        h0 = hu_seq[0]
        u = (
            self._into_input_set(np.zeros(self.m), h0)
            if np.all(np.isfinite(h0))
            else np.zeros(self.m)
        )
        sol = self.qp._failed("invalid_input")
        empty = np.empty(0)
        return StepResult(
            u,
            u.copy(),
            K0,
            np.asarray(x, float),
            "bad_measurement",
            sol,
            empty,
            empty,
            empty,
            0.0,
            0.0,
            time.perf_counter() - t_start,
            dict(self.counters),
        )


def _distinct(A_seq: np.ndarray):
    """The matrices of a sequence, consecutive repeats once (a held preview: one)."""
    last = None
    for A in A_seq:
        if last is None or not np.array_equal(A, last):
            yield A
        last = A


class OfflineTubeMPC(OnlineTubeMPC):
    """The comparison controller: the same QP, but a tube computed once, offline.

    ``tube`` is built by :func:`tubempc.tube.offline_tube` with a fixed gain ``K`` and the
    variation set ``D``; the tightened offsets of X and Ω and the input reductions
    ``h_{K R_i}(H_u)`` are computed here once, so a step costs only the QP.
    """

    def __init__(self, config: TubeMPCConfig, tube: Tube):
        super().__init__(config)
        if tube.horizon != self.N:
            raise DimensionError(f"offline tube horizon {tube.horizon} != N = {self.N}")
        self.tube = tube
        zeros_u = np.zeros((self.N, self.H_u.shape[0]))
        self._hx, du, self._hf = tightened_offsets(
            tube, self.H_x, self.h_x, self.H_u, zeros_u, self.H_f, self.h_f
        )
        self._du = du  # (N, r_u) = -h_{K R_i}(H_u rows)
        self._K = tube.K[0]

    def _gain(self, A_seq: np.ndarray) -> np.ndarray:
        return self._K

    def _offsets(self, A_seq, hu_seq, xbar):
        cx = cu = None
        if xbar is not None and np.any(xbar):  # propagate mode
            cx, cu = known_error(self.tube.A_cl, self.tube.K, xbar)
        return self.tube, self._hx.copy(), hu_seq + self._du, self._hf.copy(), cx, cu, 0.0

    @property
    def feasible_sets(self) -> bool:
        """False when a tightened state or terminal set is empty for every nominal state."""
        return bool(np.all(self._hx[1:] > 0) and np.all(self._hf > -1e-12))


def _config_key(cfg: TubeMPCConfig) -> str:
    """What must be equal for two controllers' QPs and tubes to share one batch."""
    h = hashlib.sha256()
    arrays = (cfg.B, cfg.P, cfg.R, cfg.Phi, cfg.Lambda, cfg.P_f, cfg.H_x, cfg.h_x, cfg.H_u)
    for a in arrays + (cfg.H_f, cfg.h_f, cfg.W.center, cfg.W.generators, cfg.W.vertices):
        if a is None:
            h.update(b"-|")
            continue
        a = np.ascontiguousarray(a, dtype=float)
        h.update(repr(a.shape).encode() + a.tobytes() + b"|")
    h.update(f"{int(cfg.N)}|{cfg.formulation}".encode())
    return h.hexdigest()


class BatchTubeMPC:
    """Steps many :class:`OnlineTubeMPC` of one configuration at once (a fleet's controllers).

    Each controller keeps its own state (nominal state, plan, counters) and fallbacks; what is
    shared is the work: the gains (23), tubes (24) and offsets (26), (27), (31) of all robots in
    one set of numpy calls (:func:`tubempc.tube.batch_offsets`) and their QPs as one
    block-diagonal PIQP solve (:class:`tubempc.mpc.BatchNominalMPC`). The result for each
    controller is what its own :meth:`OnlineTubeMPC.step` returns for the same inputs (to the
    QP tolerance: ~1e-9, up to ~1e-5 on badly conditioned steps; tested), including every
    fallback: a system whose QP the stack did not solve is solved again alone, then follows
    the single-robot path. ``tube_time_s`` and
    ``qp_time_s`` of a result are its share of the batch's time; ``qp.iterations`` the stack's.
    """

    #: The QPs of a batch are solved in stacks of at most ``STACK_MAX`` systems, each rounded
    #: up to a multiple of ``STACK_STEP`` (unused blocks are dummies): so at most
    #: ``STACK_MAX / STACK_STEP`` stacks ever exist, set up once and again only after a failed
    #: solve. (A stack per batch size would set up PIQP afresh whenever the size changes —
    #: exactly when a loaded controller drains queues of varying length.) The interior-point
    #: iterations of a stack are shared, so every block pays for the slowest.
    STACK_STEP = 4
    STACK_MAX = 64
    #: A system whose QP failed (infeasible, ...) makes its whole stack fail; it is solved on
    #: its own for its next ``SOLO_STEPS`` successful steps instead of spoiling the stack again.
    SOLO_STEPS = 5

    def __init__(self, config: TubeMPCConfig):
        if config.formulation != "sparse":
            raise ValueError("BatchTubeMPC needs the sparse formulation")
        self.cfg = config
        # One controller of this configuration: its checked arrays, gain factor L of (23) and
        # set-up QP (the template every stack copies) serve the whole batch.
        proto = OnlineTubeMPC(config)
        self.key = proto.batch_key
        self.B, self.N, self.n, self.m = proto.B, proto.N, proto.n, proto.m
        self._L = proto._L
        self._H_x, self._h_x, self._H_u = proto.H_x, proto.h_x, proto.H_u
        self._H_f, self._h_f = proto.H_f, proto.h_f
        self._template = proto.qp
        self._stacks: dict[int, BatchNominalMPC] = {}

    def _stack(self, c: int) -> BatchNominalMPC:
        cap = -(-c // self.STACK_STEP) * self.STACK_STEP
        st = self._stacks.get(cap)
        if st is None:
            st = self._stacks[cap] = BatchNominalMPC(self._template, cap)
        return st

    def prepare(self, systems: int) -> None:
        """Build and set up now every stack a batch of up to ``systems`` systems can use (a
        tick's burst may arrive split in any two parts), so that serving a fleet of that size
        sets up no solver and allocates nothing more: ~6 ms per stack."""
        top = min(-(-int(systems) // self.STACK_STEP) * self.STACK_STEP, self.STACK_MAX)
        for cap in range(self.STACK_STEP, top + 1, self.STACK_STEP):
            self._stack(cap).prepare()

    @property
    def setups(self) -> int:
        """PIQP set-ups of this batch's stacks so far."""
        return sum(st.setups for st in self._stacks.values())

    def _solve(self, x_nom, A, hx, hu, hf) -> list:
        """The QPs of ``len(x_nom)`` systems, in stacks of at most ``STACK_MAX``."""
        out: list = []
        for lo in range(0, len(x_nom), self.STACK_MAX):
            hi = lo + self.STACK_MAX
            out += self._stack(len(x_nom[lo:hi])).solve(
                x_nom[lo:hi], A[lo:hi], hx[lo:hi], hu[lo:hi], hf[lo:hi]
            )
        return out

    def step(
        self,
        ctrls: Sequence[OnlineTubeMPC],
        xs: np.ndarray,
        A_seqs: np.ndarray,
        hu_seqs: np.ndarray,
    ) -> list[StepResult | Exception]:
        """One step of every controller in ``ctrls``.

        xs : (M, n) measured states; A_seqs : (M, N, n, n); hu_seqs : (M, N, r_u) — row ``j``
        for ``ctrls[j]``, as :meth:`OnlineTubeMPC.step` takes them. Every controller must be
        an :class:`OnlineTubeMPC` of this configuration (``batch_key``). A controller whose own
        step raised gets the exception in its place (the others are unaffected); errors of the
        arguments raise before any controller changes.
        """
        t_start = time.perf_counter()
        xs, A_seqs, hu_seqs, K0s, finite = self._checked(ctrls, xs, A_seqs, hu_seqs)
        out: list[StepResult | None] = [None] * len(ctrls)
        idx = np.flatnonzero(finite)
        if idx.size:  # (first: what raises here raises before any controller changed)
            self._step_finite(ctrls, idx, xs, A_seqs, hu_seqs, K0s, out, t_start)
        for j in np.flatnonzero(~finite):  # non-finite data: the single path's safe stop
            out[j] = _guarded(ctrls[j].step, xs[j], A_seqs[j], hu_seqs[j])
        return out  # type: ignore[return-value]

    def _checked(self, ctrls, xs, A_seqs, hu_seqs):
        """The arguments of :meth:`step` as arrays (raising on a wrong one), ``K_k`` of every
        system and which systems' data are finite."""
        M, N, n = len(ctrls), self.N, self.n
        xs = np.asarray(xs, float)
        A_seqs = np.asarray(A_seqs, float)
        hu_seqs = np.asarray(hu_seqs, float)
        r_u = self._H_u.shape[0]
        if xs.shape != (M, n) or A_seqs.shape != (M, N, n, n) or hu_seqs.shape != (M, N, r_u):
            raise DimensionError(
                f"xs must be ({M}, {n}), A_seqs ({M}, {N}, {n}, {n}), hu_seqs ({M}, {N}, "
                f"{r_u}); got {xs.shape}, {A_seqs.shape}, {hu_seqs.shape}"
            )
        for c in ctrls:
            if type(c) is not OnlineTubeMPC or c.batch_key != self.key:
                raise ValueError("BatchTubeMPC steps OnlineTubeMPC of its own configuration only")
        if len({id(c) for c in ctrls}) != M:
            raise ValueError("a controller appears twice in one batch")
        K0s = self._L @ A_seqs[:, 0]
        finite = np.isfinite(
            np.add.reduce(xs, axis=1)
            + np.add.reduce(A_seqs.reshape(M, -1), axis=1)
            + np.add.reduce(hu_seqs.reshape(M, -1), axis=1)
        )
        return xs, A_seqs, hu_seqs, K0s, finite

    def _solve_finite(self, ctrls, idx, xs, A_seqs, hu_seqs):
        """The shared work of a step of the systems ``idx`` (finite data): their tubes,
        offsets and stacked QPs (``sols[q]`` ``None``: to be solved alone)."""
        N, c = self.N, idx.size
        x, A, hus = xs[idx], A_seqs[idx], hu_seqs[idx]
        prop = np.array(
            [ctrls[j].cfg.nominal == "propagate" and ctrls[j]._x_nom is not None for j in idx]
        )
        x_nom = x.copy()
        for q in np.flatnonzero(prop):
            x_nom[q] = ctrls[idx[q]]._x_nom
        xbar = x - x_nom
        t0 = time.perf_counter()
        K, A_cl, hx, hu, hf = batch_offsets(
            A,
            self.B,
            self._L,
            self.cfg.W,
            self._H_x,
            self._h_x,
            self._H_u,
            hus,
            self._H_f,
            self._h_f,
        )
        t_tube = (time.perf_counter() - t0) / c
        qhx, qhu, qhf = hx, hu, hf
        known = prop & np.any(xbar != 0.0, axis=1)
        cxs = cus = None
        if known.any():  # propagate mode: the known error Φ_i x̄_k offsets every constraint
            cxs, cus = known_error(A_cl, K, np.where(known[:, None], xbar, 0.0))
            qhx = hx - cxs @ self._H_x.T
            qhu = hu - cus @ self._H_u.T
            qhf = hf - cxs[:, N] @ self._H_f.T
        sols: list = [None] * c  # None: solve alone
        stacked = np.flatnonzero([ctrls[j]._batch_solo == 0 for j in idx])
        if stacked.size:
            s = stacked
            for q, sol in zip(s, self._solve(x_nom[s], A[s], qhx[s], qhu[s], qhf[s])):
                sols[q] = sol
        return x, A, hus, prop, x_nom, xbar, (hx, hu, hf), (cxs, cus, known), sols, t_tube

    def _step_finite(self, ctrls, idx, xs, A_seqs, hu_seqs, K0s, out, t_start) -> None:
        x, A, hus, prop, x_nom, xbar, offs, known, sols, t_tube = self._solve_finite(
            ctrls, idx, xs, A_seqs, hu_seqs
        )
        for q, j in enumerate(idx):
            out[j] = _guarded(
                self._conclude_one,
                ctrls[j],
                q,
                sols[q],
                x,
                A,
                hus,
                K0s[j],
                prop,
                x_nom,
                xbar,
                offs,
                known,
                t_tube,
                t_start,
            )

    def _conclude_one(
        self, ctrl, q, sol, x, A, hus, K0, prop, x_nom, xbar, offs, known, t_tube, t0
    ):
        ctrl.counters["steps"] += 1
        hx, hu, hf = offs
        if sol is None:  # not stacked, or the stack was not solved: this system alone
            cxs, cus, mask = known
            cx = cxs[q] if cxs is not None and mask[q] else None
            cu = cus[q] if cus is not None and mask[q] else None
            sol = ctrl.qp.solve(x_nom[q], A[q], hx[q], hu[q], hf[q], cx, cu)
            ctrl._batch_solo = self.SOLO_STEPS if not sol.ok else max(0, ctrl._batch_solo - 1)
        return ctrl._conclude(
            x[q],
            A[q],
            hus[q],
            K0,
            bool(prop[q]),
            x_nom[q],
            xbar[q],
            (hx[q], hu[q], hf[q]),
            sol,
            t_tube,
            t0,
        )


    def step_columns(
        self,
        ctrls: Sequence[OnlineTubeMPC],
        xs: np.ndarray,
        A_seqs: np.ndarray,
        hu_seqs: np.ndarray,
    ) -> BatchColumns:
        """:meth:`step`, with the outcome of the common case as arrays instead of one
        :class:`StepResult` per system (a fleet's burst: no per-system objects).

        The systems whose stacked QP was solved, with no run-time check configured
        (``A_vertices``, ``hu_max``), are concluded together — the control law (5), the
        nominal update (3) and the input-set test, the same arithmetic as
        :meth:`OnlineTubeMPC._conclude` — and described by the columns of the returned
        :class:`BatchColumns`; every other system (a fallback, a QP solved alone, non-finite
        data, an input moved into ``U_k``) takes :meth:`step`'s per-system path and is in
        ``results``. Same arguments, checks and exceptions as :meth:`step`.
        """
        t_start = time.perf_counter()
        xs, A_seqs, hu_seqs, K0s, finite = self._checked(ctrls, xs, A_seqs, hu_seqs)
        results: dict[int, StepResult | Exception] = {}
        idx = np.flatnonzero(finite)
        fast_q = np.empty(0, int)
        cols = None
        if idx.size:
            x, A, hus, prop, x_nom, xbar, offs, known, sols, t_tube = self._solve_finite(
                ctrls, idx, xs, A_seqs, hu_seqs
            )
            hx, hu, hf = offs
            fast_q = np.array(
                [
                    q
                    for q, sol in enumerate(sols)
                    if sol is not None
                    and sol.ok
                    and ctrls[idx[q]]._hull is None
                    and ctrls[idx[q]]._hu_max is None
                ],
                dtype=int,
            )
            if fast_q.size:
                sol_f = [sols[q] for q in fast_q]
                G0 = np.array([sol.g[0] for sol in sol_f])
                X = np.array([sol.x for sol in sol_f])  # (F, N+1, n)
                xb = xbar[fast_q]
                u = np.einsum("jab,jb->ja", K0s[idx[fast_q]], xb) + G0  # eq. (5)
                h0 = hus[fast_q, 0]
                a = u @ self._H_u.T
                inside = np.isfinite(np.add.reduce(u, axis=1)) & (
                    a <= h0 + 1e-7 * np.maximum(1.0, np.abs(h0))
                ).all(axis=1)
                for p, q in enumerate(fast_q):  # the nominal update (3), per controller
                    ctrl, sol = ctrls[idx[q]], sol_f[p]
                    ctrl.counters["steps"] += 1
                    ctrl._x_nom = sol.x[1]
                    ctrl._plan = sol.g[1:]
                    ctrl._plan_x = sol.x[1:]
                    if not inside[p]:  # moved into U_k (counted), as _conclude does
                        try:
                            u[p] = ctrl._into_input_set(u[p], h0[p])
                        except Exception as exc:  # noqa: BLE001 - this system's own failure
                            results[int(idx[q])] = exc
                cols = BatchColumns(
                    index=idx[fast_q],
                    u=u,
                    x_nominal=x_nom[fast_q],
                    hx=hx[fast_q, -1],
                    hu=hu[fast_q, -1],
                    hf=hf[fast_q],
                    plan=X,
                    iterations=[sol.iterations for sol in sol_f],
                    qp_time_s=[sol.solve_time_s for sol in sol_f],
                    tube_time_s=t_tube,
                )
            slow = np.ones(idx.size, bool)
            slow[fast_q] = False
            for q in np.flatnonzero(slow):
                j = int(idx[q])
                results[j] = _guarded(
                    self._conclude_one,
                    ctrls[j],
                    q,
                    sols[q],
                    x,
                    A,
                    hus,
                    K0s[j],
                    prop,
                    x_nom,
                    xbar,
                    offs,
                    known,
                    t_tube,
                    t_start,
                )
        for j in np.flatnonzero(~finite):
            results[int(j)] = _guarded(ctrls[j].step, xs[j], A_seqs[j], hu_seqs[j])
        if cols is None:
            r_x, r_u, n, N = self._H_x.shape[0], self._H_u.shape[0], self.n, self.N
            cols = BatchColumns(
                np.empty(0, int), np.empty((0, self.m)), np.empty((0, n)), np.empty((0, r_x)),
                np.empty((0, r_u)), np.empty((0, self._H_f.shape[0])),
                np.empty((0, N + 1, n)), [], [], 0.0,
            )
        if results:  # a system's own failure after its stack: it leaves the columns
            keep = np.array([int(j) not in results for j in cols.index], bool)
            if not keep.all():
                cols = cols.subset(keep)
        cols.results = results
        return cols


@dataclass
class BatchColumns:
    """The systems of a batch step concluded together (:meth:`BatchTubeMPC.step_columns`),
    row ``p`` for system ``index[p]`` of the batch: all with status ``"ok"``, a solved QP, no
    flags. ``u (F, m)`` the applied inputs (5); ``x_nominal (F, n)``; ``hx``, ``hu`` the
    tightened offsets of the last step of the horizon (``(F, r_x)``, ``(F, r_u)``), ``hf (F,
    r_f)``; ``plan (F, N+1, n)`` the QPs' nominal states; ``iterations``, ``qp_time_s`` per
    system, ``tube_time_s`` each system's share; ``results``: every other system of the
    batch, index → its :class:`StepResult` or exception."""

    index: np.ndarray
    u: np.ndarray
    x_nominal: np.ndarray
    hx: np.ndarray
    hu: np.ndarray
    hf: np.ndarray
    plan: np.ndarray
    iterations: list
    qp_time_s: list
    tube_time_s: float
    results: dict = field(default_factory=dict)

    def subset(self, keep: np.ndarray) -> BatchColumns:
        pick = np.flatnonzero(keep)
        return BatchColumns(
            self.index[pick], self.u[pick], self.x_nominal[pick], self.hx[pick], self.hu[pick],
            self.hf[pick], self.plan[pick], [self.iterations[p] for p in pick],
            [self.qp_time_s[p] for p in pick], self.tube_time_s, self.results,
        )


def _guarded(fn, *args):
    """``fn(*args)``, or the exception it raised (one robot's failure is its own)."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - reported per robot by the caller
        return e


def _chebyshev(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball in ``{u : H u <= h}``; a negative radius means the
    set is empty and the centre is the point of least normalised violation. One small LP."""
    from scipy.optimize import linprog  # (heavy: scipy's submodules load on first use)

    norms = np.linalg.norm(H, axis=1)
    m = H.shape[1]
    res = linprog(
        np.r_[np.zeros(m), -1.0],
        A_ub=np.c_[H, norms],
        b_ub=h,
        bounds=[(None, None)] * m + [(None, 1e6)],
        method="highs",
    )
    if res.status != 0 or res.x is None:
        return np.zeros(m), -np.inf
    return res.x[:m], float(res.x[m])
