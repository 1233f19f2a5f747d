"""The input set ``U_k`` in ``(u1, u2)``: track set-points within ``[-vmax, vmax]``.

The paper bounds the real track velocities, ``V_R, V_L ∈ [-2, 2]`` m/s (section 4); the MPC works
in the error-system input ``u = (u1, u2)``. With :func:`tubempc.robot.error.tracks_from_u`,
``c = cos e_θ``, ``s = 1 - î``, ``p_R = v_ref c + b ω_ref / 2``, ``p_L = v_ref c - b ω_ref / 2``::

    V_R = (p_R - u1 - (b/2) u2) / s_R,        V_L = (p_L - u1 + (b/2) u2) / s_L,

so ``|V_R| <= vmax`` and ``|V_L| <= vmax`` are four half-planes in ``u`` with constant normals::

    [ 1,  b/2] u <= vmax s_R + p_R(c)        [-1, -b/2] u <= vmax s_R - p_R(c)
    [ 1, -b/2] u <= vmax s_L + p_L(c)        [-1,  b/2] u <= vmax s_L - p_L(c)

(the rows ``±[1, ±b/2]/s`` of the constraint on ``V``, multiplied through by ``s > 0``).

**Choice (documented; the reference notes call U open).** The set-points depend on ``e_θ`` through
``c``. We make ``U_k`` robust for every ``e_θ ∈ [-θ_max, θ_max]`` (``θ_max`` = 20°, the E bound):
the offsets are affine in ``c ∈ [cos θ_max, 1]``, so the constraint holds on the whole interval iff
it holds at both end points, which gives the 8 half-planes returned here (rows 0-3 at ``c = 1``,
rows 4-7 at ``c = cos θ_max``; for each normal one of the two is redundant, and
``Polytope.minimal()`` removes it). The real error stays in ``E`` by the tube guarantee, so the
actual set-points then respect the bound. The normals do not depend on the step, the reference or
the slip, only the offsets do: :func:`input_set_arrays` exploits that.
"""

from __future__ import annotations

import numpy as np

from tubempc.errors import DimensionError
from tubempc.robot.error import _floats_of, _small_vector, _unicycle, reference_velocity
from tubempc.robot.model import _columns
from tubempc.sets import Polytope

__all__ = [
    "input_set_normals",
    "input_set_offsets",
    "input_set_arrays",
    "input_set",
    "design_input_set_arrays",
    "design_input_set",
]

THETA_MAX_DEFAULT = np.deg2rad(20.0)


def input_set_normals(b: float) -> np.ndarray:
    """The constant normals of the 8 half-planes of ``U_k``. Returns (8, 2)."""
    h = 0.5 * b
    rows = np.array([[1.0, h], [-1.0, -h], [1.0, -h], [-1.0, h]])
    return np.vstack([rows, rows])


def input_set_offsets(v_r_ref, v_l_ref, slip_est, b: float, vmax: float, theta_max: float):
    """Offsets of the 8 half-planes of ``U_k`` (module docstring).

    Parameters
    ----------
    v_r_ref, v_l_ref : (N,) or scalar reference track velocities [m/s].
    slip_est : (2,) or (N, 2) slip estimate (î_R, î_L), each < 1.
    b : track width [m]. vmax : track bound [m/s]. theta_max : bound on |e_θ| [rad], < π/2.

    Returns
    -------
    (N, 8), or (8,) for scalar velocities.
    """
    if not 0.0 <= theta_max < 0.5 * np.pi:
        raise ValueError(f"theta_max must be in [0, π/2), got {theta_max!r}")
    vr, vl, slip = _small_vector(v_r_ref), _small_vector(v_l_ref), _floats_of(slip_est, 2)
    if vr is not None and vl is not None and slip is not None and len(vr) == len(vl):
        if slip[0] >= 1.0 or slip[1] >= 1.0:  # (NaN passes, as in the array path)
            raise ValueError("slip_est must be < 1")
        s_R, s_L = vmax * (1.0 - slip[0]), vmax * (1.0 - slip[1])
        c = float(np.cos(theta_max))
        rows = []  # a horizon of one robot: plain floats
        for a, d in zip(vr, vl):
            v_ref, omega_ref = _unicycle(a, d, b)
            half = 0.5 * b * omega_ref
            rows.append((*_planes(v_ref, half, s_R, s_L, 1.0),
                         *_planes(v_ref, half, s_R, s_L, c)))  # fmt: skip
        return np.array(rows)
    v_r_ref = np.asarray(v_r_ref, dtype=float)
    v_l_ref = np.asarray(v_l_ref, dtype=float)
    if v_r_ref.shape != v_l_ref.shape or v_r_ref.ndim > 1:
        raise DimensionError(
            f"v_r_ref and v_l_ref must be scalars or (N,) of equal shape, "
            f"got {v_r_ref.shape} and {v_l_ref.shape}"
        )
    slip_est = np.asarray(slip_est, dtype=float)
    if slip_est.ndim == 0 or slip_est.shape[-1] != 2 or slip_est.ndim > 2:
        raise DimensionError(f"slip_est must be (2,) or (N, 2), got {slip_est.shape}")
    if slip_est.ndim == 2 and slip_est.shape[0] != v_r_ref.size:
        raise DimensionError(f"slip_est must be (2,) or ({v_r_ref.size}, 2), got {slip_est.shape}")
    if (slip_est >= 1.0).any():
        raise ValueError("slip_est must be < 1")
    v_ref, omega_ref = reference_velocity(v_r_ref, v_l_ref, b)
    half = 0.5 * b * omega_ref
    s_R = vmax * (1.0 - slip_est[..., 0])
    s_L = vmax * (1.0 - slip_est[..., 1])
    return _columns(*_planes(v_ref, half, s_R, s_L, 1.0),
                    *_planes(v_ref, half, s_R, s_L, np.cos(theta_max)))


def _planes(v_ref, half, s_R, s_L, c):
    """The 4 offsets at ``c`` (floats or arrays): ``p = v_ref c ± b ω_ref / 2``."""
    p_R, p_L = v_ref * c + half, v_ref * c - half
    return s_R + p_R, s_R - p_R, s_L + p_L, s_L - p_L


def input_set_arrays(
    v_r_ref,
    v_l_ref,
    slip_est,
    b: float = 0.5,
    vmax: float = 2.0,
    theta_max: float = THETA_MAX_DEFAULT,
) -> tuple[np.ndarray, np.ndarray]:
    """``U_{k+i} = {u : A u <= b}`` over a horizon, as raw arrays.

    Parameters
    ----------
    v_r_ref, v_l_ref : (N,) reference track velocities at the horizon steps [m/s].
    slip_est : (2,) or (N, 2) slip estimate.
    b, vmax, theta_max : as in :func:`input_set_offsets`.

    Returns
    -------
    A : (N, 8, 2), a read-only broadcast view of the constant :func:`input_set_normals`.
    b : (N, 8).
    """
    offsets = np.atleast_2d(input_set_offsets(v_r_ref, v_l_ref, slip_est, b, vmax, theta_max))
    A = np.broadcast_to(input_set_normals(b), (offsets.shape[0], 8, 2))
    return A, offsets


def input_set(
    v_r_ref: float,
    v_l_ref: float,
    slip_est,
    b: float = 0.5,
    vmax: float = 2.0,
    theta_max: float = THETA_MAX_DEFAULT,
):
    """``U_k`` for one step as a :class:`tubempc.sets.Polytope` (8 half-planes, module docstring).

    Parameters
    ----------
    v_r_ref, v_l_ref : scalar reference track velocities [m/s]. slip_est : (2,) slip estimate.
    """
    if np.ndim(v_r_ref) != 0 or np.ndim(v_l_ref) != 0:
        raise DimensionError("input_set takes scalar v_r_ref, v_l_ref; use input_set_arrays")
    return Polytope(
        input_set_normals(b), input_set_offsets(v_r_ref, v_l_ref, slip_est, b, vmax, theta_max)
    )


def design_input_set_arrays(
    gamma_lo: float = 0.1,
    gamma_hi: float = 1.4,
    slip_range: tuple[float, float] = (0.0, 0.1),
    b: float = 0.5,
    vmax: float = 2.0,
    theta_max: float = THETA_MAX_DEFAULT,
) -> tuple[np.ndarray, np.ndarray]:
    """The input set used to design Ω, as ``(A (8, 2), b (8,))``. See :func:`design_input_set`."""
    lo, hi = slip_range
    if not 0.0 <= lo <= hi < 1.0:
        raise ValueError(f"slip_range must satisfy 0 <= lo <= hi < 1, got {slip_range!r}")
    if not gamma_lo <= gamma_hi:
        raise ValueError(f"gamma_lo must be <= gamma_hi, got {gamma_lo!r}, {gamma_hi!r}")
    g = (gamma_lo, gamma_hi)
    vr = np.array([g[i] for i in (0, 0, 1, 1)] * 4)
    vl = np.array([g[i] for i in (0, 1, 0, 1)] * 4)
    s = (lo, hi)
    slips = np.array([(s[i], s[j]) for i in (0, 1) for j in (0, 1) for _ in range(4)])
    offsets = input_set_offsets(vr, vl, slips, b, vmax, theta_max)
    return input_set_normals(b), offsets.min(axis=0)


def design_input_set(
    gamma_lo: float = 0.1,
    gamma_hi: float = 1.4,
    slip_range: tuple[float, float] = (0.0, 0.1),
    b: float = 0.5,
    vmax: float = 2.0,
    theta_max: float = THETA_MAX_DEFAULT,
):
    """The input set for the design of Ω (eq. (25)) as a :class:`tubempc.sets.Polytope`.

    The intersection of ``U_k`` over the four reference vertices of ``Γ = [gamma_lo, gamma_hi]²``
    and the end points of ``slip_range`` on each track (16 combinations, 8 half-planes each).
    Since the offsets are affine in ``γ`` and decrease monotonically with the slip, this equals the
    intersection over all of ``Γ × slip_range²`` (and the upper slip end point is the binding one).

    **Choice (documented).** The default slip range ``[0, 0.1]`` (up to the nominal slip): with
    it Ω (25) converges in 4 iterations to 32 facets (``e_x <= 0.146`` m). With ``[0, 0.2]`` Ω is
    empty (measured: found at iteration 58, after a slow shrink): at ``v_r = 1.4`` m/s and slip
    0.2 a track already needs ``1.75`` m/s of the 2 m/s limit. Online, ``U_k`` is built from the
    measured slip at every step, so the constraint holds whatever the design range; only the
    terminal set's own input admissibility assumes slips within the range.
    """
    A, offsets = design_input_set_arrays(gamma_lo, gamma_hi, slip_range, b, vmax, theta_max)
    return Polytope(A, offsets)
