"""Plant: kinematics of a tracked (differential) robot under longitudinal slip.

Reference notes §1. A track commanded at ``V`` moves over the ground at ``(1 - i) V``, so

    v = ((1 - i_R) V_R + (1 - i_L) V_L) / 2,    ω = ((1 - i_R) V_R - (1 - i_L) V_L) / b,
    ẋ = v cos θ,    ẏ = v sin θ,    θ̇ = ω.

The set-points are held constant over a sampling period ``Ts`` (zero-order hold) and the pose is
integrated with classical RK4 sub-steps. For a constant ``(v, ω)`` the exact solution is a
circular arc (:func:`unicycle_arc`), which the tests use as an oracle for the RK4 order.

Every function broadcasts over leading axes: a pose ``(3,)`` or ``(M, 3)`` for ``M`` robots,
track velocities and slips ``(2,)`` or ``(M, 2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tubempc._checks import check_array

__all__ = [
    "RobotParams",
    "body_velocity",
    "kinematics",
    "plant_step",
    "clip_tracks",
    "unicycle_arc",
]


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Robot and sampling parameters (paper, section 4).

    Attributes
    ----------
    b : track width [m].
    Ts : sampling period [s].
    v_track_max : bound on the applied track velocities, ``|V| <= v_track_max`` [m/s].
    substeps : RK4 sub-steps per sampling period in the plant.
    """

    b: float = 0.5
    Ts: float = 0.35
    v_track_max: float = 2.0
    substeps: int = 10

    def __post_init__(self) -> None:
        for name in ("b", "Ts", "v_track_max"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"RobotParams.{name} must be finite and > 0, got {value!r}")
        if isinstance(self.substeps, bool) or int(self.substeps) != self.substeps:
            raise ValueError(f"RobotParams.substeps must be an integer, got {self.substeps!r}")
        if self.substeps < 1:
            raise ValueError(f"RobotParams.substeps must be >= 1, got {self.substeps!r}")


def _columns(*cols) -> np.ndarray:
    """The float arrays (or numbers) ``cols`` broadcast together as the columns of one array
    (``(..., len(cols))``): the values of ``np.stack(np.broadcast_arrays(*cols), axis=-1)``,
    in a third of its time (one array, each column written in place: the robot's small
    arrays are in every step of its controller)."""
    out = np.empty(np.broadcast(*cols).shape + (len(cols),))
    for i, c in enumerate(cols):
        out[..., i] = c
    return out


def _last_axis(x, n: int, name: str) -> np.ndarray:
    """``x`` with a last axis of ``n`` (any leading axes; non-finite values pass: the plant and
    the error model propagate them, the controller refuses them)."""
    return check_array(x, name, (..., n), finite=False)


def body_velocity(V, slip, b: float) -> tuple[np.ndarray, np.ndarray]:
    """Ground linear and angular velocity ``(v, ω)`` of the robot (notes §1).

    Parameters
    ----------
    V : (..., 2) applied track velocities (V_R, V_L) [m/s].
    slip : (..., 2) true slip (i_R, i_L) in [0, 1).
    b : track width [m].

    Returns
    -------
    v, omega : (...,) [m/s], [rad/s].
    """
    V = _last_axis(V, 2, "V")
    slip = _last_axis(slip, 2, "slip")
    ground = (1.0 - slip) * V
    v = 0.5 * (ground[..., 0] + ground[..., 1])
    omega = (ground[..., 0] - ground[..., 1]) / b
    return v, omega


def _pose_dot(pose: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    theta = pose[..., 2]
    return np.stack(
        np.broadcast_arrays(v * np.cos(theta), v * np.sin(theta), omega + 0.0 * theta), axis=-1
    )


def kinematics(pose, V, slip, b: float) -> np.ndarray:
    """Pose derivative ``(ẋ, ẏ, θ̇)`` of the slipping tracked robot (notes §1).

    Parameters
    ----------
    pose : (..., 3) pose (x, y, θ) [m, m, rad].
    V : (..., 2) track velocities (V_R, V_L) [m/s] (applied, i.e. already clipped).
    slip : (..., 2) slip (i_R, i_L).
    b : track width [m].

    Returns
    -------
    (..., 3) pose derivative [m/s, m/s, rad/s].
    """
    pose = _last_axis(pose, 3, "pose")
    v, omega = body_velocity(V, slip, b)
    return _pose_dot(pose, v, omega)


def plant_step(pose, V, slip, Ts: float, b: float, substeps: int = 10, vmax=None) -> np.ndarray:
    """Advance the plant by one sampling period (zero-order hold, RK4 sub-steps).

    Parameters
    ----------
    pose : (..., 3) pose at step k [m, m, rad].
    V : (..., 2) track set-points held over ``[k Ts, (k+1) Ts)`` [m/s].
    slip : (..., 2) true slip over the period.
    Ts : sampling period [s].
    b : track width [m].
    substeps : number of RK4 sub-steps (>= 1).
    vmax : if given, ``V`` is first clipped to ``[-vmax, vmax]`` (:func:`clip_tracks`), as the
        real plant does; by default ``V`` is applied as given.

    Returns
    -------
    (..., 3) pose at step k+1; θ is not wrapped (it is continuous along a run).
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    pose = _last_axis(pose, 3, "pose")
    if vmax is not None:
        V = clip_tracks(V, vmax)
    v, omega = body_velocity(V, slip, b)  # constant over the period (zero-order hold)
    h = Ts / int(substeps)
    if pose.ndim == 1 and np.ndim(v) == 0:
        return np.array(_rk4_single(pose, float(v), float(omega), h, int(substeps)))
    p = np.array(pose, dtype=float, copy=True)
    for _ in range(int(substeps)):
        k1 = _pose_dot(p, v, omega)
        k2 = _pose_dot(p + 0.5 * h * k1, v, omega)
        k3 = _pose_dot(p + 0.5 * h * k2, v, omega)
        k4 = _pose_dot(p + h * k3, v, omega)
        p = p + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return p


def _rk4_single(pose, v: float, omega: float, h: float, n: int) -> tuple[float, float, float]:
    """The same RK4 scheme in scalar arithmetic (one robot: ~20x faster than numpy)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    cos, sin = math.cos, math.sin
    for _ in range(n):
        c1, s1 = cos(th), sin(th)
        th2 = th + 0.5 * h * omega
        c2, s2 = cos(th2), sin(th2)
        # the heading derivative is constant, so stages 2 and 3 share θ
        th4 = th + h * omega
        c4, s4 = cos(th4), sin(th4)
        x += (h / 6.0) * v * (c1 + 4.0 * c2 + c4)
        y += (h / 6.0) * v * (s1 + 4.0 * s2 + s4)
        th = th4
    return x, y, th


def clip_tracks(V, vmax: float) -> np.ndarray:
    """Saturate track set-points to ``[-vmax, vmax]`` (what the plant can apply). ``V (..., 2)``."""
    V = _last_axis(V, 2, "V")
    return np.clip(V, -vmax, vmax)


def unicycle_arc(pose, v, omega, dt: float) -> np.ndarray:
    """Exact unicycle motion for constant ``(v, ω)`` over ``dt``: a circular arc (or a line).

    Parameters
    ----------
    pose : (..., 3) start pose [m, m, rad].
    v, omega : (...,) linear and angular velocity [m/s, rad/s].
    dt : duration [s].

    Returns
    -------
    (..., 3) end pose (θ not wrapped).

    Notes
    -----
    With ``φ = ω dt`` the displacement is ``v dt [(sin(θ+φ) - sin θ)/φ, (cos θ - cos(θ+φ))/φ]``,
    i.e. the chord ``v dt sin(φ/2)/(φ/2)`` along the mid-angle ``θ + φ/2``, which is evaluated
    stably as φ → 0.
    """
    pose = _last_axis(pose, 3, "pose")
    v = np.asarray(v, dtype=float)
    omega = np.asarray(omega, dtype=float)
    theta = pose[..., 2]
    phi = omega * dt
    half = 0.5 * phi
    chord = v * dt * np.sinc(half / np.pi)  # np.sinc(x) = sin(πx)/(πx)
    mid = theta + half
    x = pose[..., 0] + chord * np.cos(mid)
    y = pose[..., 1] + chord * np.sin(mid)
    return _columns(x, y, theta + phi)
