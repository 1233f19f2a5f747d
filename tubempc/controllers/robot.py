"""The two robust tube MPCs applied to the tracked robot: online (the paper's) and offline.

Both wrap the generic controllers of :mod:`tubempc.tube_mpc` with the robot's model:

- the error ``e_k`` (32) from the measured pose and the reference pose;
- ``A_{k+i}`` (33) from the reference track velocities over the horizon and the slip estimate
  (the latest slip measurement, held over the horizon);
- ``U_{k+i}`` in ``(u1, u2)`` from :mod:`tubempc.robot.inputs` (four half-planes with constant
  normals: of the eight returned there, each normal appears twice and the smaller offset binds);
- the slip-compensated track set-points from ``u_k`` (:func:`tubempc.robot.error.tracks_from_u`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..artefact import DesignArtefact
from ..feasibility import is_feasible
from ..robot.error import A_matrix, tracking_error, tracks_from_u
from ..robot.inputs import input_set_normals, input_set_offsets
from ..scenario import Scenario
from ..sets import Polytope
from ..tube import TubeW, gain_operator, offline_error_bound, offline_tube, variation_vertices
from ..tube_mpc import (
    BatchTubeMPC,
    OfflineTubeMPC,
    OnlineTubeMPC,
    StepDiagnostics,
    StepResult,
    TubeMPCConfig,
)
from .base import Command, Observation, ReferenceWindow

__all__ = [
    "tube_config",
    "OnlineTubeController",
    "OfflineTubeController",
    "offline_bounding_set",
    "step_online_batch",
    "RobotInputs",
    "RobotColumns",
]


def tube_config(
    scenario: Scenario,
    artefact: DesignArtefact,
    N: int | None = None,
    *,
    nominal: str = "measured",
    formulation: str = "sparse",
) -> TubeMPCConfig:
    """The generic controller's configuration for the robot of ``scenario``."""
    p = artefact.problem
    E = scenario.E_half
    H_x = np.vstack([np.eye(3), -np.eye(3)])
    return TubeMPCConfig(
        B=p.B,
        P=artefact.P,
        R=p.R,
        Phi=p.Phi,
        Lambda=p.Lambda,
        P_f=artefact.P_terminal,
        H_x=H_x,
        h_x=np.concatenate([E, E]),
        H_u=input_set_normals(scenario.robot.b)[:4],
        H_f=artefact.Omega.A,
        h_f=artefact.Omega.b,
        W=TubeW.box(-scenario.W_half, scenario.W_half),
        N=int(N if N is not None else scenario.horizon),
        nominal=nominal,
        formulation=formulation,
    )


class _RobotTubeController:
    """Shared robot plumbing of the two tube controllers."""

    name = "tube"

    def __init__(self, scenario: Scenario, core: OnlineTubeMPC):
        self.scenario = scenario
        self.core = core
        self.horizon = core.N
        r = scenario.robot
        self._Ts, self._b, self._vmax = r.Ts, r.b, r.v_track_max
        self._theta_max = float(scenario.E_half[2])

    def reset(self) -> None:
        self.core.reset()

    def input_offsets(self, v_r: np.ndarray, v_l: np.ndarray, slip: np.ndarray) -> np.ndarray:
        """(N, 4) offsets of ``U_{k+i}`` for the 4 constant normals."""
        off = input_set_offsets(v_r, v_l, slip, self._b, self._vmax, self._theta_max)
        return np.minimum(off[..., :4], off[..., 4:])

    def _step_data(self, obs: Observation):
        """The error (32), ``A_{k..k+N-1}`` (33) and the offsets of ``U_{k..k+N-1}``."""
        N = self.horizon
        ref = obs.ref
        slip = np.clip(np.asarray(obs.slip_measured, float), 0.0, 0.9)
        e = tracking_error(obs.pose, ref.pose[0])
        v_r, v_l = ref.v_r[:N], ref.v_l[:N]
        A_seq = A_matrix(v_r, v_l, slip, self._Ts, self._b)  # eq. (33) over the horizon
        return e, A_seq, self.input_offsets(v_r, v_l, slip), slip

    def feasible(self, obs: Observation) -> bool:
        """Is the nominal MPC feasible at this observation? (One LP: ``is_feasible``.)"""
        e, A_seq, hu, _ = self._step_data(obs)
        return is_feasible(self.core, e, A_seq, hu)

    def step(self, obs: Observation) -> Command:
        t0 = time.perf_counter()
        ref = obs.ref
        e, A_seq, hu, slip = self._step_data(obs)
        res: StepResult = self.core.step(e, A_seq, hu)
        V = tracks_from_u(res.u, e[2], ref.v_r[0], ref.v_l[0], slip, self._b)
        return self._command(obs, e, V, res, time.perf_counter() - t0)

    def _command(self, obs: Observation, e, V, res: StepResult, step_time_s: float) -> Command:
        diag = StepDiagnostics.of_step(self.core.h_x, res, 3)
        return Command(
            k=obs.k,
            V=np.asarray(V, float),
            u=res.u,
            e=e,
            status=res.status,
            step_time_s=step_time_s,
            diag=diag,
        )


@dataclass(slots=True)
class RobotInputs:
    """What a batch of robots' controllers see, as columns (row ``j``: robot ``j``): ``ks``,
    ``ts`` their steps and times, ``poses (M, 3)``, ``slips (M, 2)`` and their reference
    windows ``ref_pose (M, N'+1, 3)``, ``ref_v_r``, ``ref_v_l (M, N'+1)``, ``N'`` at least
    every controller's horizon. From observations (:meth:`of`) or straight from a burst's
    states (:meth:`tubempc.kinds.robot.RobotSpec.columns`: one fancy index into the
    reference)."""

    ks: list
    ts: list
    poses: np.ndarray
    slips: np.ndarray
    ref_pose: np.ndarray
    ref_v_r: np.ndarray
    ref_v_l: np.ndarray

    @classmethod
    def of(cls, observations: Sequence[Observation]) -> RobotInputs:
        """The columns of ``observations`` (their windows cut to the shortest)."""
        H = min(len(o.ref.v_r) for o in observations)
        return cls(
            ks=[o.k for o in observations],
            ts=[o.t for o in observations],
            poses=np.array([o.pose for o in observations], float).reshape(-1, 3),
            slips=np.array([o.slip_measured for o in observations], float).reshape(-1, 2),
            ref_pose=np.array([o.ref.pose[:H] for o in observations], float),
            ref_v_r=np.array([o.ref.v_r[:H] for o in observations], float),
            ref_v_l=np.array([o.ref.v_l[:H] for o in observations], float),
        )

    def take(self, rows: np.ndarray) -> RobotInputs:
        """The rows ``rows`` (an index array) of every column."""
        return RobotInputs(
            [self.ks[j] for j in rows], [self.ts[j] for j in rows], self.poses[rows],
            self.slips[rows], self.ref_pose[rows], self.ref_v_r[rows], self.ref_v_l[rows],
        )  # fmt: skip


@dataclass
class RobotColumns:
    """The robots of a batch answered together (:func:`step_online_batch`), row ``p`` for
    robot ``index[p]``: every one with status ``"ok"``, the QP solved. Their commands —
    ``V (F, 2)``, ``u (F, 2)``, ``e (F, 3)``, ``step_time_s`` the batch's wall time — and the
    columns of their diagnostics; :meth:`answer` is row ``p``'s :class:`Command`, the one
    :meth:`_RobotTubeController.step` would give. ``results``: every other robot, index → its
    :class:`Command` or exception."""

    index: np.ndarray
    V: np.ndarray
    u: np.ndarray
    e: np.ndarray
    step_time_s: float
    qp_iterations: list
    qp_time_ms: list
    tube_time_ms: float
    nominal_state: np.ndarray
    tightened_x_b: np.ndarray
    tightened_u_b: np.ndarray
    tightened_f_b: np.ndarray
    tube_support: np.ndarray
    nominal_plan: np.ndarray
    ks: list = field(default_factory=list)
    results: dict = field(default_factory=dict)
    _rows: dict | None = field(default=None, repr=False)

    def answer(self, p: int) -> Command:
        """Row ``p`` as the :class:`Command` of its robot (its arrays as lists of floats:
        every row of a block is made of one ``tolist`` per column)."""
        rows = self._rows
        if rows is None:
            rows = self._rows = {
                name: getattr(self, name).tolist()
                for name in ("V", "u", "e", "nominal_state", "tightened_x_b", "tightened_u_b",
                             "tube_support", "tightened_f_b", "nominal_plan")
            }  # fmt: skip
        return Command(
            k=self.ks[p],
            V=rows["V"][p],
            u=rows["u"][p],
            e=rows["e"][p],
            status="ok",
            step_time_s=self.step_time_s,
            diag=StepDiagnostics(
                qp_status="solved",
                qp_iterations=int(self.qp_iterations[p]),
                qp_time_ms=float(self.qp_time_ms[p]),
                tube_time_ms=float(self.tube_time_ms),
                nominal_state=rows["nominal_state"][p],
                tightened_x_b=rows["tightened_x_b"][p],
                tightened_u_b=rows["tightened_u_b"][p],
                tube_support=rows["tube_support"][p],
                tightened_f_b=rows["tightened_f_b"][p],
                nominal_plan=rows["nominal_plan"][p],
            ),
        )


def step_online_batch(
    batch: BatchTubeMPC, ctrls: list[OnlineTubeController], inputs: RobotInputs
) -> RobotColumns:
    """One step of many robots' online tube MPCs at once (see :class:`BatchTubeMPC`), row
    ``j`` of ``inputs`` robot ``ctrls[j]``'s.

    The same commands as ``[c.step(o) for c, o in zip(ctrls, observations)]`` (to the QP
    tolerance; the same stacked solutions give the same bits): the robot's maps (32), (33),
    ``U_k`` and the track set-points are evaluated for all robots in one go, the tubes and QPs
    by ``batch``. The robots of the common case are answered in the columns of the returned
    :class:`RobotColumns`, the others (fallbacks, ...) by a :class:`Command` each in its
    ``results`` (or the exception their own conclusion raised). ``step_time_s`` of each
    command is the batch's wall time (what the robot waited for); its diagnostics' tube and
    QP times are its share. Raises only before any controller changed (e.g. a reference
    window shorter than the horizon).
    """
    t0 = time.perf_counter()
    M, N = len(ctrls), batch.N
    c0 = ctrls[0]
    Ts, b = c0._Ts, c0._b
    poses = np.asarray(inputs.poses, float)
    ref_pose = np.asarray(inputs.ref_pose, float)
    v_r = np.asarray(inputs.ref_v_r, float)[:, : N + 1]
    v_l = np.asarray(inputs.ref_v_l, float)[:, : N + 1]
    if (
        v_r.shape != (M, N + 1)
        or v_l.shape != (M, N + 1)
        or poses.shape != (M, 3)
        or ref_pose.ndim != 3
        or ref_pose.shape[0] != M
        or ref_pose.shape[1] < N + 1
    ):
        raise ValueError(f"every reference window must cover the horizon N = {N}")
    ks, ts = inputs.ks, inputs.ts
    slip = np.clip(np.asarray(inputs.slips, float), 0.0, 0.9)
    e = tracking_error(poses, ref_pose[:, 0])  # (M, 3), eq. (32)
    slip_h = np.repeat(slip, N, axis=0)  # the latest slip, held over the horizon
    vr, vl = v_r[:, :N].ravel(), v_l[:, :N].ravel()
    A = A_matrix(vr, vl, slip_h, Ts, b).reshape(M, N, 3, 3)  # eq. (33)
    hu = c0.input_offsets(vr, vl, slip_h).reshape(M, N, -1)  # U_k over every horizon
    cols = batch.step_columns([c.core for c in ctrls], e, A, hu)
    results: dict = {}
    F = cols.index
    try:
        V = tracks_from_u(cols.u, e[F, 2], v_r[F, 0], v_l[F, 0], slip[F], b)
    except Exception as exc:  # noqa: BLE001 - reported per robot by the caller
        for j in F:
            results[int(j)] = exc
        F, V = F[:0], np.empty((0, 2))
        cols = cols.subset(np.zeros(len(cols.index), bool))
    wall = time.perf_counter() - t0  # each robot waited for the whole batch
    for j, res in cols.results.items():
        if isinstance(res, Exception):
            results[j] = res
            continue
        try:
            Vj = tracks_from_u(res.u, e[j, 2], v_r[j, 0], v_l[j, 0], slip[j], b)
            window = ReferenceWindow(pose=ref_pose[j], v_r=v_r[j], v_l=v_l[j])
            obs = Observation(int(ks[j]), float(ts[j]), poses[j], inputs.slips[j], window)
            results[j] = ctrls[j]._command(obs, e[j], Vj, res, wall)
        except Exception as exc:  # noqa: BLE001 - reported per robot by the caller
            results[j] = exc
    h_x = c0.core.h_x
    return RobotColumns(
        index=F,
        V=np.asarray(V, float),
        u=cols.u,
        e=e[F],
        step_time_s=wall,
        qp_iterations=cols.iterations,
        qp_time_ms=[t * 1e3 for t in cols.qp_time_s],
        tube_time_ms=cols.tube_time_s * 1e3,
        nominal_state=cols.x_nominal,
        tightened_x_b=cols.hx,
        tightened_u_b=cols.hu,
        tightened_f_b=cols.hf,
        tube_support=h_x - cols.hx,
        nominal_plan=cols.plan.reshape(len(F), -1),
        ks=[ks[j] for j in F],
        results=results,
    )


class OnlineTubeController(_RobotTubeController):
    """The paper's online robust tube MPC for the robot (name ``"online"``)."""

    name = "online"

    def __init__(self, scenario: Scenario, artefact: DesignArtefact, N: int | None = None, **kw):
        super().__init__(scenario, OnlineTubeMPC(tube_config(scenario, artefact, N, **kw)))
        core = self.core
        # Controllers of one key are stepped as one batch (tubempc.controllers.fleet): the
        # sparse online tube MPC of one configuration; None: always alone.
        self.batch_key = core.batch_key if core.cfg.formulation == "sparse" else None

    inputs_of = staticmethod(RobotInputs.of)
    """The batch form of a list of observations (:class:`RobotInputs`)."""
    step_batch = staticmethod(step_online_batch)
    """One step of a batch of these controllers (:func:`step_online_batch`)."""


def offline_bounding_set(
    scenario: Scenario,
    artefact: DesignArtefact,
    N: int,
    bound: str | float = "fixed_point",
    max_iter: int = 100,
) -> tuple[np.ndarray, bool]:
    """Half-widths ``(3,)`` of the box ``S`` over which the variation set ``D`` is bounded.

    ``bound="fixed_point"`` (default): the smallest box ``S`` found by iterating
    ``S ← box(∪_{i<=N} R_i(S))`` from ``S = W`` — the set the error provably stays in over the
    horizon, since ``x̄ ∈ S`` makes ``(A_k - A_c) x̄ ∈ D(S)``. Returns ``(half_widths, True)``,
    or ``(E, False)`` if the iteration leaves ``E`` (no self-consistent bound: infeasible).
    A number ``f`` gives ``S = f·E`` (the reference notes' sweep).
    """
    E = scenario.E_half
    if not isinstance(bound, str):
        return float(bound) * E, True
    if bound != "fixed_point":
        raise ValueError(f"bound must be 'fixed_point' or a fraction of E, not {bound!r}")
    cfg = tube_config(scenario, artefact, N)
    Av = artefact.problem.A_vertices
    K = gain_operator(cfg.B, cfg.P, cfg.R) @ Av.mean(axis=0)
    return offline_error_bound(Av, cfg.B, K, cfg.W, N, scenario.W_half, E, max_iter)


class OfflineTubeController(_RobotTubeController):
    """Offline robust tube MPC (name ``"offline"``), the paper's comparison controller.

    Construction (the paper gives only "a bounding set for the system variation and one for the
    additive uncertainty"; reference notes §5): a fixed gain ``K = L A_c`` with ``A_c`` the centre
    of 𝒜 and ``L`` of (23); the variation set ``D = conv{(A^j - A_c) x : j, x ∈ vert(S)}`` with
    ``S`` from :func:`offline_bounding_set`; ``R_{i+1} = (A_c + B K) R_i ⊕ D ⊕ W`` once. The
    nominal QP still uses the known ``A_{k+i}`` (Assumption 2.1).

    The default ``bound=0.08`` (``S = 0.08·E``): the self-consistent bound (``"fixed_point"``)
    exists only for N = 1 with the robot's large variation of ``ε``, so ``S`` is a design choice;
    0.08·E keeps the offline controller feasible at the paper's horizons (measured: up to N = 8).
    ``docs/results.md`` shows the sweep over fractions and horizons.
    """

    name = "offline"

    def __init__(
        self,
        scenario: Scenario,
        artefact: DesignArtefact,
        N: int | None = None,
        *,
        bound: str | float = 0.08,
        **kw,
    ):
        cfg = tube_config(scenario, artefact, N, **kw)
        Av = artefact.problem.A_vertices
        A_c = Av.mean(axis=0)
        K = gain_operator(cfg.B, cfg.P, cfg.R) @ A_c
        half, self.bound_consistent = offline_bounding_set(scenario, artefact, cfg.N, bound)
        self.bound_half = half
        S = Polytope.from_box(-half, half)
        tube = offline_tube(A_c, cfg.B, K, cfg.W, variation_vertices(Av, A_c, S.vertices()), cfg.N)
        super().__init__(scenario, OfflineTubeMPC(cfg, tube))
