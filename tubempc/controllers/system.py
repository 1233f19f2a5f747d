"""The controllers of any system (:mod:`tubempc.systems`), behind the tracking-controller
interface: an observation of the measured state and parameter in, the input to apply out.

The paper's online tube MPC (``online``) and what the paper judges it against, built from the
same design (:data:`SYSTEM_CONTROLLERS`, :func:`system_controller`):

- ``offline``: the offline tube MPC — a fixed gain ``K = L A_c`` (``L`` of (23), ``A_c`` the
  centre of the design's vertices), the variation set ``D = conv{(A^j - A_c) x : x ∈ S}``
  over the smallest self-consistent box ``S`` inside ``X``
  (:func:`tubempc.tube.offline_error_bound`) and the tube
  ``R_{i+1} = (A_c + B K) R_i ⊕ D ⊕ W`` once; the same nominal QP. Where no such ``S``
  exists (a wide variation of ``A``: the fixed gain cannot bound it) it cannot be built,
  and says so (:class:`~tubempc.errors.DesignError`);
- ``lf``: the linear feedback ``u = u_ref + K_k (x - x_ref)`` with the paper's own gain (23),
  ``K_k = L A(theta_k)``, and nothing else: no constraint is handled;
- ``nominal``: the nominal MPC alone, no tube (``R_i = {0}``: ``X``, ``U`` and ``Ω``
  untightened) — what the tube buys.

The controller regulates the deviation from the system's reference (the origin without one):
``dx = x - x_ref(k)``; ``A_{k..k+N-1} = A(theta_preview)`` with the preview the plant sent or
the one the system predicts (``schedule``: the known schedule; ``hold``: the measured ``theta``
held); ``U`` as it is at every step; ``u = u_ref(k) + u_tube`` with ``u_tube`` of (5).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..artefact import DesignArtefact
from ..errors import DesignError, EmptySetError
from ..sets import Polytope
from ..tube import TubeW, gain_operator, offline_error_bound, offline_tube, variation_vertices
from ..tube_mpc import (
    OfflineTubeMPC,
    OnlineTubeMPC,
    StepDiagnostics,
    StepResult,
    TubeMPCConfig,
)

__all__ = [
    "SystemObservation",
    "SystemAnswer",
    "SystemController",
    "SystemLinearFeedback",
    "SYSTEM_CONTROLLERS",
    "system_controller",
    "step_diagnostics",
]

SYSTEM_CONTROLLERS = ("online", "offline", "lf", "nominal")
"""The controllers any system runs: the paper's, and its three comparators (module docstring)."""


@dataclass(frozen=True, slots=True)
class SystemObservation:
    """What a system's controller sees at step ``k``: the measured state ``x (n,)``, the
    measured parameter ``theta (p,)``, the plant's own ``preview (N, p)`` of the parameter
    (``None``: the system predicts it), and ``ref_k``, the reference sample to track."""

    k: int
    x: np.ndarray
    theta: np.ndarray
    preview: np.ndarray | None = None
    ref_k: int | None = None


@dataclass(frozen=True, slots=True)
class SystemAnswer:
    """A system controller's answer: the input ``u (m,)`` to apply, ``du`` its deviation from
    the reference input (the tube MPC's (5)), ``status`` ("ok" or the fallback used),
    ``flags`` (:attr:`tubempc.tube_mpc.StepResult.flags`), the step's time, the
    diagnostics."""

    k: int
    u: np.ndarray
    du: np.ndarray
    status: str = "ok"
    flags: tuple = ()
    step_time_s: float = 0.0
    diag: StepDiagnostics = field(default_factory=StepDiagnostics)


def step_diagnostics(core: OnlineTubeMPC, res: StepResult) -> StepDiagnostics:
    """The diagnostics of one tube MPC step (as the robot's)."""
    return StepDiagnostics.of_step(core.h_x, res, core.n)


class SystemController:
    """The paper's online tube MPC for ``system`` with its ``design`` (name ``"online"``);
    with ``core`` another tube MPC of the same QP (the offline tube's, the nominal MPC's) under
    the name ``name``."""

    name = "online"

    def __init__(self, system, design: DesignArtefact, horizon: int | None = None, *,
                 core: OnlineTubeMPC | None = None, name: str | None = None):  # fmt: skip
        N = system.horizon if horizon is None else int(horizon)
        self.system = system
        self.core = core or OnlineTubeMPC(
            TubeMPCConfig.from_design(design, N, nominal=system.nominal)
        )
        if name is not None:
            self.name = name
        self.horizon = N
        self._hu = np.broadcast_to(system.U.b, (N, system.U.b.size))

    def reset(self) -> None:
        self.core.reset()

    def step_data(self, obs: SystemObservation):
        """``(dx, A_seq, hu_seq, u_ref)`` of an observation: the deviation from the reference,
        ``A_{k..k+N-1}``, the input offsets, the reference input."""
        S, N = self.system, self.horizon
        k_ref = obs.k if obs.ref_k is None else obs.ref_k
        x_ref, u_ref = S.reference(k_ref)
        if obs.preview is not None:
            theta = np.asarray(obs.preview, float).reshape(N, S.p)
        else:
            theta = S.theta_preview(obs.k, obs.theta, N)
        dx = np.asarray(obs.x, float) - x_ref
        return dx, S.A(theta), self._hu, u_ref

    def step(self, obs: SystemObservation) -> SystemAnswer:
        dx, A_seq, hu, u_ref = self.step_data(obs)
        res = self.core.step(dx, A_seq, hu)
        return SystemAnswer(
            k=obs.k,
            u=u_ref + res.u,
            du=res.u,
            status=res.status,
            flags=tuple(res.flags),
            step_time_s=res.total_time_s,
            diag=step_diagnostics(self.core, res),
        )


class SystemLinearFeedback:
    """``u = u_ref + K_k (x - x_ref)`` with ``K_k = L A(theta_k)`` (23) at the measured
    parameter (name ``"lf"``): the paper's gain and no constraint handling."""

    name = "lf"

    def __init__(self, system, design: DesignArtefact, horizon: int | None = None):
        self.system = system
        self.horizon = system.horizon if horizon is None else int(horizon)
        p = design.problem
        self._L = gain_operator(p.B, design.P, p.R)

    def reset(self) -> None:
        """The controller is stateless."""

    def step(self, obs: SystemObservation) -> SystemAnswer:
        t0 = time.perf_counter()
        S = self.system
        x_ref, u_ref = S.reference(obs.k if obs.ref_k is None else obs.ref_k)
        K = self._L @ S.A(np.asarray(obs.theta, float)[None])[0]
        du = K @ (np.asarray(obs.x, float) - x_ref)
        return SystemAnswer(
            k=obs.k, u=u_ref + du, du=du, status="ok", step_time_s=time.perf_counter() - t0,
            diag=StepDiagnostics(nominal_state=np.zeros(S.n)),  # no tube, no QP
        )  # fmt: skip


def _box_of(P: Polytope) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box ``(lower, upper)`` of a bounded polytope."""
    V = P.vertices()
    return V.min(axis=0), V.max(axis=0)


def offline_system_controller(system, design: DesignArtefact, horizon: int | None = None, *,
                              bound: str | float = "fixed_point") -> SystemController:  # fmt: skip
    """The offline tube MPC of ``system`` (module docstring). ``bound``: ``"fixed_point"``
    (the smallest self-consistent box ``S``) or a fraction ``f`` of the distance from the
    origin to ``X``'s bounding box along each axis. Raises :class:`DesignError` saying why
    when it cannot be built."""
    N = system.horizon if horizon is None else int(horizon)
    cfg = TubeMPCConfig.from_design(design, N, nominal=system.nominal)
    p = design.problem
    Av = np.asarray(p.A_vertices, float)
    A_c = Av.mean(axis=0)
    K = gain_operator(p.B, design.P, p.R) @ A_c
    x_lo, x_hi = _box_of(p.X)
    limit = np.minimum(-x_lo, x_hi)
    why = (f"{system.name}: the offline tube MPC cannot be built: with the fixed gain "
           f"K = L A_c (A_c the centre of the design's {len(Av)} vertices)")  # fmt: skip
    if isinstance(bound, str):
        if bound != "fixed_point":
            raise ValueError(f"bound must be 'fixed_point' or a fraction, not {bound!r}")
        w_lo, w_hi = _box_of(p.W)
        half, ok = offline_error_bound(Av, p.B, K, cfg.W, N, np.maximum(-w_lo, w_hi), limit)
        if not ok:
            raise DesignError(
                f"{why} no box S inside X bounds the variation (A(theta) - A_c) x over N = {N} "
                "steps (the tube grows out of X); the online tube, whose gain follows "
                "A(theta), needs none"
            )
    else:
        half = float(bound) * limit
    S = Polytope.from_box(-half, half)
    tube = offline_tube(A_c, p.B, K, cfg.W, variation_vertices(Av, A_c, S.vertices()), N)
    try:
        core = OfflineTubeMPC(cfg, tube)
    except EmptySetError as e:
        raise DesignError(f"{why} the tube leaves no room in X or U: {e}") from e
    ctrl = SystemController(system, design, N, core=core, name="offline")
    ctrl.bound_half = half
    return ctrl


def nominal_system_controller(system, design: DesignArtefact,
                              horizon: int | None = None) -> SystemController:  # fmt: skip
    """The nominal MPC of ``system`` with no tube (``R_i = {0}``), the same QP otherwise."""
    N = system.horizon if horizon is None else int(horizon)
    cfg = TubeMPCConfig.from_design(design, N, nominal=system.nominal)
    p = design.problem
    n = p.B.shape[0]
    A_c = np.asarray(p.A_vertices, float).mean(axis=0)
    K = gain_operator(p.B, design.P, p.R) @ A_c
    zero = TubeW(center=np.zeros(n), vertices=np.zeros((1, n)))
    tube = offline_tube(A_c, p.B, K, zero, np.zeros((1, n)), N)
    return SystemController(system, design, N, core=OfflineTubeMPC(cfg, tube), name="nominal")


def system_controller(name: str, system, design: DesignArtefact, horizon: int | None = None):
    """The controller ``name`` of :data:`SYSTEM_CONTROLLERS` for ``system`` and its design."""
    if name == "online":
        return SystemController(system, design, horizon)
    if name == "offline":
        return offline_system_controller(system, design, horizon)
    if name == "lf":
        return SystemLinearFeedback(system, design, horizon)
    if name == "nominal":
        return nominal_system_controller(system, design, horizon)
    raise ValueError(f"a system runs {', '.join(SYSTEM_CONTROLLERS)}, not {name!r}")
