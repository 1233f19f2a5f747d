"""Tracking-error model of the robot: the error (Kanayama), eqs. (32)-(33), and the input maps.

Error in the robot frame (reference notes §2)::

    e_x =  cos θ (x_r - x) + sin θ (y_r - y)      (longitudinal)
    e_y = -sin θ (x_r - x) + cos θ (y_r - y)      (lateral)
    e_θ = wrap(θ_r - θ)                            (wrapped to (-π, π])

With the robot's ground velocities ``(v, ω)`` and the reference's ``(v_ref, ω_ref)`` the error obeys
the nonlinear continuous dynamics (:func:`error_dynamics`)::

    ė_x =  ω e_y - v + v_ref cos e_θ
    ė_y = -ω e_x + v_ref sin e_θ
    ė_θ =  ω_ref - ω

and with the inputs ``u1 = -v + v_ref cos e_θ``, ``u2 = ω_ref - ω`` (so ``ω = ω_ref - u2``)::

    ė_x =  (ω_ref - u2) e_y + u1
    ė_y = -(ω_ref - u2) e_x + v_ref sin e_θ
    ė_θ =  u2.

Linearised at ``e = 0, u = 0`` and Euler-discretised with ``Ts`` this is
``e⁺ = (I + Ts J_e) e + Ts J_u u`` with::

    I + Ts J_e = [[1, Ts ω_ref, 0], [-Ts ω_ref, 1, Ts v_ref], [0, 0, 1]],
    Ts J_u     = [[Ts, 0], [0, 0], [0, Ts]]                    (= B of eq. (33), exactly).

The reference track velocities ``(v_r_ref, v_l_ref)`` are, in this project, the *ground* velocities
of the reference unicycle (the reference pose is integrated from them without slip, see
:mod:`tubempc.robot.trajectories`), so ``v_ref = (v_r_ref + v_l_ref)/2``,
``ω_ref = (v_r_ref - v_l_ref)/b``, and the consistent linearisation is::

    ε_consistent = Ts (v_r_ref - v_l_ref) / b,     ρ = Ts (v_r_ref + v_l_ref) / 2.

The paper's eq. (33) (implemented here *as published*, see :func:`A_matrix`) uses::

    ε(k) = Ts ((1 - ĩ_r) v_r_ref - (1 - ĩ_l) v_l_ref) / b,     ρ(k) = Ts (v_r_ref + v_l_ref) / 2,

with the nominal slips ĩ. So ``B`` and ``ρ`` equal the consistent linearisation exactly, and the
difference is only in ε: ``ε - ε_consistent = -Ts (ĩ_r v_r_ref - ĩ_l v_l_ref) / b``; for equal
nominal slips ĩ on both tracks, ``ε = (1 - ĩ) ε_consistent`` (10 % smaller at ĩ = 0.1). Had the
reference velocities instead been read as *set-points* that suffer the nominal slip, ε would be
consistent and ρ would miss its ``(1 - ĩ)`` factor: either way the published pair is inconsistent
in exactly one entry (the reference notes' **open** point). We follow the paper and let ``W``
absorb the mismatch (paper, note 2); the tests check ``B``, ``ρ`` and the ĩ = 0 case exactly
against finite differences of the nonlinear model, and the ε difference by its formula.
"""

from __future__ import annotations

import math

import numpy as np

from tubempc.errors import DimensionError
from tubempc.robot.model import _columns, _last_axis

__all__ = [
    "wrap_angle",
    "tracking_error",
    "error_box",
    "error_to_world",
    "error_dynamics",
    "reference_velocity",
    "A_matrix",
    "B_matrix",
    "A_vertices",
    "tracks_from_u",
    "u_from_tracks",
]


SMALL = 16
"""Up to this many values, the robot's formulas run on plain floats (one robot's step: a
numpy operation on a few numbers costs ~1 µs, the same arithmetic on floats ~0.05); beyond,
on arrays. Each formula is written once (``_error``, ``_eps_rho``, ``_planes``, ``_tracks``,
on floats or arrays alike) and gives the same bits either way (tested): its sines and cosines
are numpy's on either (on a machine with AVX-512 they may differ from the C library's by an
ulp, numpy/numpy#23523, and the two paths would then)."""


def _floats_of(x, n: int) -> list[float] | None:
    """``x``'s values as floats when it is a float64 array of shape ``(n,)``, else None (the
    array path then checks and converts it)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,):
        return x.tolist()
    return None


def _small_vector(x) -> list[float] | None:
    """``x``'s values as floats when it is a float64 vector of 1..:data:`SMALL` values."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.ndim == 1 and 0 < x.size <= SMALL:
        return x.tolist()
    return None


_SCALARS = (float, np.float64)
"""The scalar types a one-robot call of :func:`tracks_from_u` takes as floats."""


def _wrap(a):
    # floats or arrays: ``%`` is numpy's ``mod`` on an array, with the same rounding
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def wrap_angle(a):
    """Wrap angles [rad] to (-π, π]."""
    return _wrap(np.asarray(a, dtype=float))


def _error(dx, dy, theta, d_theta, cos, sin):
    """(e_x, e_y, e_θ) of the differences to the reference (floats or arrays)."""
    c, s = cos(theta), sin(theta)
    return c * dx + s * dy, -s * dx + c * dy, _wrap(d_theta)


def tracking_error(pose, ref_pose) -> np.ndarray:
    """Tracking error in the robot frame (Kanayama; notes §2).

    Parameters
    ----------
    pose : (..., 3) robot pose (x, y, θ) [m, m, rad].
    ref_pose : (..., 3) reference pose (x_r, y_r, θ_r).

    Returns
    -------
    (..., 3) error (e_x, e_y, e_θ) [m, m, rad], e_θ wrapped to (-π, π].
    """
    one, ref_one = _floats_of(pose, 3), _floats_of(ref_pose, 3)
    if one is not None and ref_one is not None:  # one pose: plain floats
        (x, y, th), (xr, yr, thr) = one, ref_one
        return np.array(_error(xr - x, yr - y, th, thr - th, np.cos, np.sin))
    pose = _last_axis(pose, 3, "pose")
    ref_pose = _last_axis(ref_pose, 3, "ref_pose")
    return _columns(*_error(ref_pose[..., 0] - pose[..., 0], ref_pose[..., 1] - pose[..., 1],
                            pose[..., 2], ref_pose[..., 2] - pose[..., 2], np.cos, np.sin))


def error_box(lo, hi) -> np.ndarray:
    """(4, 2) corners of the ``(e_x, e_y)`` box ``[lo, hi]``, counter-clockwise."""
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


def error_to_world(points, p_ref, theta: float) -> np.ndarray:
    """World positions ``p_ref - R(θ) e`` of error points ``e`` (k, 2) [m]: where the robot
    would be, at heading ``θ``, with that error from the reference position ``p_ref`` (the
    inverse of :func:`tracking_error`'s position part)."""
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    return np.asarray(p_ref, float)[None, :2] - np.asarray(points, float) @ R.T


def error_dynamics(e, u, v_ref, omega_ref, Ts: float | None = None) -> np.ndarray:
    """Nonlinear error dynamics in terms of ``u`` (the model that eq. (33) linearises).

    Parameters
    ----------
    e : (..., 3) error (e_x, e_y, e_θ).
    u : (..., 2) input (u1, u2) with ``v = v_ref cos e_θ - u1``, ``ω = ω_ref - u2``.
    v_ref, omega_ref : (...,) reference linear and angular ground velocity.
    Ts : if None, return the continuous derivative ``ė``; otherwise return the Euler step
        ``e + Ts ė`` (the discretisation eq. (33) is based on).

    Returns
    -------
    (..., 3) ``ė`` or ``e + Ts ė``.
    """
    e = _last_axis(e, 3, "e")
    u = _last_axis(u, 2, "u")
    v_ref = np.asarray(v_ref, dtype=float)
    omega_ref = np.asarray(omega_ref, dtype=float)
    omega = omega_ref - u[..., 1]
    v = v_ref * np.cos(e[..., 2]) - u[..., 0]
    de = np.stack(
        np.broadcast_arrays(
            omega * e[..., 1] - v + v_ref * np.cos(e[..., 2]),
            -omega * e[..., 0] + v_ref * np.sin(e[..., 2]),
            omega_ref - omega,
        ),
        axis=-1,
    )
    return de if Ts is None else e + Ts * de


def _unicycle(v_r, v_l, b: float):
    return 0.5 * (v_r + v_l), (v_r - v_l) / b


def reference_velocity(v_r_ref, v_l_ref, b: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference unicycle velocities ``v_ref = (v_r + v_l)/2``, ``ω_ref = (v_r - v_l)/b``."""
    return _unicycle(np.asarray(v_r_ref, dtype=float), np.asarray(v_l_ref, dtype=float), b)


def _eps_rho(v_r, v_l, s_r, s_l, Ts: float, b: float):
    """ε and ρ of eq. (33) (floats or arrays)."""
    return Ts * ((1.0 - s_r) * v_r - (1.0 - s_l) * v_l) / b, Ts * 0.5 * (v_r + v_l)


def A_matrix(v_r_ref, v_l_ref, slip_est, Ts: float, b: float) -> np.ndarray:
    """System matrix ``A_k`` of eq. (33), exactly as published.

    ``A_k = [[1, ε, 0], [-ε, 1, ρ], [0, 0, 1]]`` with
    ``ε = Ts ((1 - ĩ_r) v_r_ref - (1 - ĩ_l) v_l_ref) / b`` and ``ρ = Ts (v_r_ref + v_l_ref) / 2``.

    Note the paper's asymmetry (reference notes §2, **open**): ε carries the nominal-slip factors
    ``(1 - ĩ)`` while ρ does not. With the reference velocities being the reference unicycle's
    ground velocities (this project's convention) the consistent Euler linearisation has ρ as
    here and ε without the slip factors; see the module docstring. The mismatch is left to ``W``.

    Parameters
    ----------
    v_r_ref, v_l_ref : (N,) or scalar reference track velocities [m/s].
    slip_est : (2,) or (N, 2) nominal slips (ĩ_r, ĩ_l) used in the model (the paper: 0.10).
    Ts : sampling period [s].
    b : track width [m].

    Returns
    -------
    (N, 3, 3), or (3, 3) for scalar velocities.
    """
    vr, vl, slip = _small_vector(v_r_ref), _small_vector(v_l_ref), _floats_of(slip_est, 2)
    if vr is not None and vl is not None and slip is not None and len(vr) == len(vl):
        rows = []  # a horizon of one robot: plain floats
        for a, c in zip(vr, vl):
            eps, rho = _eps_rho(a, c, slip[0], slip[1], Ts, b)
            rows.append(((1.0, eps, 0.0), (-eps, 1.0, rho), (0.0, 0.0, 1.0)))
        return np.array(rows)
    v_r_ref = np.asarray(v_r_ref, dtype=float)
    v_l_ref = np.asarray(v_l_ref, dtype=float)
    if v_r_ref.shape != v_l_ref.shape or v_r_ref.ndim > 1:
        raise DimensionError(
            f"v_r_ref and v_l_ref must be scalars or (N,) of equal shape, "
            f"got {v_r_ref.shape} and {v_l_ref.shape}"
        )
    slip_est = _last_axis(slip_est, 2, "slip_est")
    if slip_est.ndim > 1 and slip_est.shape[:-1] != v_r_ref.shape:
        raise DimensionError(f"slip_est must be (2,) or ({v_r_ref.size}, 2), got {slip_est.shape}")
    eps, rho = _eps_rho(v_r_ref, v_l_ref, slip_est[..., 0], slip_est[..., 1], Ts, b)
    A = np.zeros(np.broadcast(eps, rho).shape + (3, 3))  # (each entry below broadcast)
    A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0
    A[..., 0, 1] = eps
    A[..., 1, 0] = -eps
    A[..., 1, 2] = rho
    return A


def B_matrix(Ts: float) -> np.ndarray:
    """Input matrix ``B = [[Ts, 0], [0, 0], [0, Ts]]`` of eq. (33). Returns (3, 2)."""
    return np.array([[Ts, 0.0], [0.0, 0.0], [0.0, Ts]])


def A_vertices(
    gamma_lo: float = 0.1,
    gamma_hi: float = 1.4,
    slip_nominal: float = 0.1,
    Ts: float = 0.35,
    b: float = 0.5,
) -> np.ndarray:
    """The vertex matrices of the polytope 𝒜 (paper: ``n_γ = 2²``).

    ``A_k`` (eq. (33)) is affine in ``γ = (v_r_ref, v_l_ref)``, so over the box
    ``Γ = [gamma_lo, gamma_hi]²`` it lies in the convex hull of its values at the four vertices,
    ordered ``(lo, lo), (lo, hi), (hi, lo), (hi, hi)`` as ``(v_r_ref, v_l_ref)``.

    Returns
    -------
    (4, 3, 3).
    """
    if not gamma_lo < gamma_hi:
        raise ValueError(f"gamma_lo must be < gamma_hi, got {gamma_lo!r}, {gamma_hi!r}")
    vr = np.array([gamma_lo, gamma_lo, gamma_hi, gamma_hi])
    vl = np.array([gamma_lo, gamma_hi, gamma_lo, gamma_hi])
    return A_matrix(vr, vl, np.array([slip_nominal, slip_nominal]), Ts, b)


def tracks_from_u(u, e_theta, v_r_ref, v_l_ref, slip_est, b: float) -> np.ndarray:
    """Slip-compensated track set-points from the error-system input (notes §2).

    ``v = v_ref cos e_θ - u1``, ``ω = ω_ref - u2``,
    ``V_R = (v + b ω / 2) / (1 - î_R)``, ``V_L = (v - b ω / 2) / (1 - î_L)``,
    with ``v_ref = (v_r_ref + v_l_ref)/2``, ``ω_ref = (v_r_ref - v_l_ref)/b``.

    Parameters
    ----------
    u : (..., 2) input (u1, u2) [m/s, rad/s].
    e_theta : (...,) orientation error [rad].
    v_r_ref, v_l_ref : (...,) reference track velocities [m/s].
    slip_est : (..., 2) slip estimate (î_R, î_L), each < 1.
    b : track width [m].

    Returns
    -------
    (..., 2) set-points (V_R, V_L) [m/s] (not clipped).
    """
    one, slip = _floats_of(u, 2), _floats_of(slip_est, 2)
    scalars = [e_theta, v_r_ref, v_l_ref]
    if one is not None and slip is not None and all(type(x) in _SCALARS for x in scalars):
        e_th, vr, vl = map(float, scalars)  # one robot's step: plain floats
        return np.array(_tracks(one[0], one[1], e_th, vr, vl, slip[0], slip[1], b, np.cos))
    u = _last_axis(u, 2, "u")
    slip_est = _last_axis(slip_est, 2, "slip_est")
    return _columns(*_tracks(u[..., 0], u[..., 1], np.asarray(e_theta, dtype=float),
                             np.asarray(v_r_ref, dtype=float), np.asarray(v_l_ref, dtype=float),
                             slip_est[..., 0], slip_est[..., 1], b, np.cos))


def _tracks(u1, u2, e_theta, v_r, v_l, s_r, s_l, b: float, cos):
    """(V_R, V_L) of :func:`tracks_from_u` (floats or arrays)."""
    v_ref, omega_ref = _unicycle(v_r, v_l, b)
    v = v_ref * cos(e_theta) - u1
    omega = omega_ref - u2
    return (v + 0.5 * b * omega) / (1.0 - s_r), (v - 0.5 * b * omega) / (1.0 - s_l)


def u_from_tracks(V, e_theta, v_r_ref, v_l_ref, slip_est, b: float) -> np.ndarray:
    """Exact inverse of :func:`tracks_from_u`: the input ``(u1, u2)`` that yields set-points ``V``.

    ``v = ((1 - î_R) V_R + (1 - î_L) V_L)/2``, ``ω = ((1 - î_R) V_R - (1 - î_L) V_L)/b``,
    ``u1 = v_ref cos e_θ - v``, ``u2 = ω_ref - ω``. Shapes as in :func:`tracks_from_u`.
    """
    V = _last_axis(V, 2, "V")
    slip_est = _last_axis(slip_est, 2, "slip_est")
    ground = (1.0 - slip_est) * V
    v = 0.5 * (ground[..., 0] + ground[..., 1])
    omega = (ground[..., 0] - ground[..., 1]) / b
    v_ref, omega_ref = reference_velocity(v_r_ref, v_l_ref, b)
    u1 = v_ref * np.cos(np.asarray(e_theta, dtype=float)) - v
    u2 = omega_ref - omega
    return _columns(u1, u2)
