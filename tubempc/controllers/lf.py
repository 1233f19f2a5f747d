"""LF: the linear feedback tracking controller with slip compensation (reference notes §5).

The comparison controller of the paper (Gonzalez et al. 2009), derived from the classical linear
tracking controller. With the tracking error ``e = (e_x, e_y, e_θ)`` of
:func:`tubempc.robot.error.tracking_error` and the reference's ``v_ref, ω_ref``::

    k1 = k3 = 2 ξ sqrt(ω_ref² + β v_ref²),     k2 = β |v_ref|,
    u1 = -k1 e_x,     u2 = -k2 sign(v_ref) e_y - k3 e_θ,

then ``v = v_ref cos e_θ - u1``, ``ω = ω_ref - u2`` and the slip-compensated set-points
``V = tracks_from_u(u, e_θ, …, î)`` with the *measured* slip ``î``.

Sign check (against this project's error definitions): linearised at ``e = 0`` the error obeys
``ė_x = ω_ref e_y + u1``, ``ė_y = -ω_ref e_x + v_ref e_θ``, ``ė_θ = u2``, so the closed loop is::

    ė = [[-k1, ω_ref, 0], [-ω_ref, 0, v_ref], [0, -β v_ref, -k3]] e,

whose characteristic polynomial is exactly ``(s + 2ξa)(s² + 2ξa s + a²)`` with
``a = sqrt(ω_ref² + β v_ref²)``: Hurwitz for any ``ξ, β > 0`` and ``(v_ref, ω_ref) ≠ 0`` (frozen
reference; poles ``-2ξa`` and a pair with damping ξ and natural frequency ``a``). The tests check
these poles and the convergence on the nonlinear slipping plant.
"""

from __future__ import annotations

import math
import time

import numpy as np

from tubempc.controllers.base import Command, Observation
from tubempc.robot.error import tracking_error, tracks_from_u
from tubempc.robot.model import RobotParams
from tubempc.tube_mpc import StepDiagnostics

__all__ = ["LinearFeedbackController"]


class LinearFeedbackController:
    """Linear feedback with slip compensation (``name = "lf"``, ``horizon = 0``).

    Parameters
    ----------
    params : robot parameters (``b`` is used).
    beta, xi : gains of notes §5 (the paper: β = 1, ξ = 0.6).
    """

    name = "lf"
    horizon = 0

    def __init__(self, params: RobotParams | None = None, beta: float = 1.0, xi: float = 0.6):
        if not (math.isfinite(beta) and beta > 0):
            raise ValueError(f"beta must be finite and > 0, got {beta!r}")
        if not (math.isfinite(xi) and xi > 0):
            raise ValueError(f"xi must be finite and > 0, got {xi!r}")
        self.params = params if params is not None else RobotParams()
        self.beta = float(beta)
        self.xi = float(xi)

    def reset(self) -> None:
        """The controller is stateless."""

    def gains(self, v_ref: float, omega_ref: float) -> tuple[float, float, float]:
        """``(k1, k2, k3)`` for the reference velocities (notes §5)."""
        k1 = 2.0 * self.xi * math.sqrt(omega_ref**2 + self.beta * v_ref**2)
        return k1, self.beta * abs(v_ref), k1

    def step(self, obs: Observation) -> Command:
        """Set-points for observation ``obs`` (uses ``obs.ref`` at step k only)."""
        start = time.perf_counter()
        b = self.params.b
        e = tracking_error(obs.pose, obs.ref.pose[0])
        v_r_ref = float(obs.ref.v_r[0])
        v_l_ref = float(obs.ref.v_l[0])
        v_ref = 0.5 * (v_r_ref + v_l_ref)
        omega_ref = (v_r_ref - v_l_ref) / b
        k1, k2, k3 = self.gains(v_ref, omega_ref)
        sign = math.copysign(1.0, v_ref) if v_ref != 0.0 else 0.0
        u = np.array([-k1 * e[0], -k2 * sign * e[1] - k3 * e[2]])
        V = tracks_from_u(u, e[2], v_r_ref, v_l_ref, np.asarray(obs.slip_measured, float), b)
        return Command(
            k=obs.k,
            V=V,
            u=u,
            e=e,
            status="ok",
            step_time_s=time.perf_counter() - start,
            # no tube, no QP, no nominal state: the diagnostics carry a zero error state
            diag=StepDiagnostics(nominal_state=np.zeros(3),
                                 extra={"k1": k1, "k2": k2, "k3": k3}),
        )
