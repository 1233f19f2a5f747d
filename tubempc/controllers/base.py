"""The interface every tracking controller implements, and the data that crosses it.

A controller sees an :class:`Observation` (measured pose, measured slip, the reference over
its horizon) and answers with a :class:`Command` (track set-points plus diagnostics). The
same objects are used in the in-process simulation and behind the Zenoh controller service.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from ..robot.trajectories import ReferenceWindow
from ..tube_mpc import StepDiagnostics

__all__ = ["ReferenceWindow", "Observation", "Command", "Controller"]


@dataclass(frozen=True, slots=True)
class Observation:
    """What a controller sees at step k.

    pose : (3,) measured robot pose (x, y, θ) [m, m, rad].
    slip_measured : (2,) measured slip (i_R, i_L), noisy.
    ref : the reference window from step k.
    """

    k: int
    t: float
    pose: np.ndarray
    slip_measured: np.ndarray
    ref: ReferenceWindow


@dataclass(frozen=True, slots=True)
class Command:
    """A controller's answer to an observation.

    V : (2,) requested track set-points (V_R, V_L) [m/s], before any clipping by the plant.
    u : (2,) the error-system input (u1, u2) that produced V (eq. (5) for tube MPC).
    e : (3,) the tracking error (e_x, e_y, e_θ) the controller computed from the observation.
    status : "ok", or the name of the fallback that was used ("reinit", "shifted", "local_gain"),
        or "bad_measurement" (non-finite data: no step taken on it).
    diag : what the step reports beside its input
        (:class:`~tubempc.tube_mpc.StepDiagnostics`: the QP, timings, tightened sets, ...).
    """

    k: int
    V: np.ndarray
    u: np.ndarray
    e: np.ndarray
    status: str = "ok"
    step_time_s: float = 0.0
    diag: StepDiagnostics = field(default_factory=StepDiagnostics)


@runtime_checkable
class Controller(Protocol):
    """A tracking controller. ``horizon`` is the number of reference steps it needs beyond k."""

    name: str
    horizon: int

    def reset(self) -> None:
        """Forget all internal state (nominal state, warm starts)."""

    def step(self, obs: Observation) -> Command:
        """Compute the command for observation ``obs``. Must not raise in operation."""
