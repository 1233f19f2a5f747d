"""The online tube MPC of any system (:mod:`tubempc.systems`), behind the tracking-controller
interface: an observation of the measured state and parameter in, the input to apply out.

The controller regulates the deviation from the system's reference (the origin without one):
``dx = x - x_ref(k)``; ``A_{k..k+N-1} = A(theta_preview)`` with the preview the plant sent or
the one the system predicts (``schedule``: the known schedule; ``hold``: the measured ``theta``
held); ``U`` as it is at every step; ``u = u_ref(k) + u_tube`` with ``u_tube`` of (5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..artefact import DesignArtefact
from ..tube_mpc import OnlineTubeMPC, StepDiagnostics, StepResult, TubeMPCConfig

__all__ = ["SystemObservation", "SystemAnswer", "SystemController", "step_diagnostics"]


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
    """The paper's online tube MPC for ``system`` with its ``design`` (name ``"online"``)."""

    name = "online"

    def __init__(self, system, design: DesignArtefact, horizon: int | None = None):
        N = system.horizon if horizon is None else int(horizon)
        self.system = system
        self.core = OnlineTubeMPC(TubeMPCConfig.from_design(design, N, nominal=system.nominal))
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
