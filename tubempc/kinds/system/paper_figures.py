"""Figures of a system's run (:class:`tubempc.systems.SystemRun`): what a control engineer looks
at first.

- ``states.png``: each state (its deviation from the reference) against the bounds of ``X``,
  the nominal state where it differs from the measured one, and what the tube takes from
  ``X`` (shaded: ``X ⊖ R_N``'s bounds, where the nominal plan must end);
- ``inputs.png``: each input against the bounds of ``U``;
- ``parameters.png``: the true ``theta`` over time, within its range;
- ``tube.png``: how much the tube takes from each bound of ``X`` at the horizon's end;
- ``sets.png`` (two states or more): in the plane of two states (for more than two, projections
  on up to three pairs, :func:`state_planes`), ``X``, the tightened ``X ⊖ R_N``, ``Omega``, the
  feasible set of the nominal MPC at step 0 and the run's trajectory.

Projections of polytopes onto a plane are drawn from support LPs (exact in each direction).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...analysis.drawing import new_figure, save_png
from ...feasibility import nominal_constraints
from ...systems.run import system_controller

__all__ = [
    "plot_system_run",
    "plot_comparison",
    "bounds_along_axes",
    "projection_points",
    "constraint_labels",
    "state_planes",
]

DPI = 120


def bounds_along_axes(P) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` of a polytope along each axis (its support in ``-e_i``, ``e_i``)."""
    n = P.A.shape[1]
    I = np.eye(n)
    return -P.support(-I), P.support(I)


def projection_points(A, b, plane=(0, 1), n_directions: int = 72) -> np.ndarray:
    """Boundary points of the projection of ``{x : A x <= b}`` onto ``plane``: one LP per
    direction (the point of the set that maximises it), in angular order."""
    from scipy.optimize import linprog  # (heavy: scipy's submodules load on first use)

    n = A.shape[1]
    pts = []
    for a in np.linspace(0, 2 * np.pi, n_directions, endpoint=False):
        d = np.zeros(n)
        d[plane[0]], d[plane[1]] = np.cos(a), np.sin(a)
        res = linprog(-d, A_ub=A, b_ub=b, bounds=(None, None), method="highs")
        if res.status != 0:
            return np.empty((0, 2))
        pts.append(res.x[list(plane)])
    return np.array(pts)


def _term(a: float, name: str, first: bool) -> str:
    sign = "-" if a < 0 else ("" if first else "+")
    mag = "" if np.isclose(abs(a), 1.0) else f"{abs(a):.3g} "
    return f"{sign} {mag}{name}".strip() if first else f" {sign} {mag}{name}"


def constraint_labels(A: np.ndarray, b: np.ndarray, tol: float = 1e-12,
                      names=None) -> list[tuple[list, str]]:  # fmt: skip
    """The rows of ``A x <= b`` by constraint, in order: ``([rows], label)``, a pair of
    opposite rows with equal offsets as one (``|x1| ≤ 2``), an axis row as ``x1 ≤ 2`` /
    ``x1 ≥ -1``, any other row written out (``x1 - 0.5 x2 ≤ 1``); ``names`` the states' names
    (``x1…`` by default)."""
    A = np.asarray(A, float)
    names = list(names) if names is not None else [f"x{i + 1}" for i in range(A.shape[1])]
    b = np.asarray(b, float)
    out, used = [], set()
    for r in range(A.shape[0]):
        if r in used:
            continue
        twin = next((q for q in range(r + 1, A.shape[0]) if q not in used
                     and np.allclose(A[q], -A[r], atol=tol) and np.isclose(b[q], b[r])), None)
        nz = np.flatnonzero(np.abs(A[r]) > tol)
        scale = abs(A[r, nz[0]]) if nz.size == 1 else 1.0
        if nz.size == 1:
            i = int(nz[0])
            bound = b[r] / scale
            if twin is not None:
                label = f"|{names[i]}| ≤ {bound:.3g}"
            elif A[r, i] > 0:
                label = f"{names[i]} ≤ {bound:.3g}"
            else:
                label = f"{names[i]} ≥ {-bound:.3g}"
        else:
            lhs = "".join(_term(A[r, i], names[i], k == 0) for k, i in enumerate(nz))
            label = f"|{lhs}| ≤ {b[r]:.3g}" if twin is not None else f"{lhs} ≤ {b[r]:.3g}"
        rows = [r] if twin is None else [r, twin]
        used.update(rows)
        out.append((rows, label))
    return out


def _tightened_bounds(X, tightening: np.ndarray, tol: float = 1e-12):
    """``(lower, upper)`` (T, n) of ``X ⊖ R_N`` along each axis, from the axis-aligned rows of
    ``X`` and what the tube takes from each (``tightening (T, r)``); NaN along an axis with
    no such row."""
    A, b = np.asarray(X.A, float), np.asarray(X.b, float)
    T, n = tightening.shape[0], A.shape[1]
    lo, hi = np.full((T, n), np.nan), np.full((T, n), np.nan)
    for r in range(A.shape[0]):
        nz = np.flatnonzero(np.abs(A[r]) > tol)
        if nz.size != 1:
            continue
        i, a = int(nz[0]), A[r, nz[0]]
        bound = (b[r] - tightening[:, r]) / abs(a)
        if a > 0:
            hi[:, i] = np.fmin(hi[:, i], bound) if np.isfinite(hi[:, i]).any() else bound
        else:
            lo[:, i] = np.fmax(lo[:, i], -bound) if np.isfinite(lo[:, i]).any() else -bound
    return lo, hi


def _save(fig, path) -> Path:
    fig.tight_layout()  # (axis labels inside the picture)
    return save_png(fig, path, DPI)


def _limits(ax, lo, hi, t):
    for v in (lo, hi):
        if np.isfinite(v):
            ax.axhline(v, color="tab:red", lw=1.0, ls="--")
    ax.set_xlim(t[0], t[-1])


COMPARISON_STYLE = {
    "online": ("tab:blue", "-"),
    "offline": ("tab:orange", "--"),
    "lf": ("tab:red", ":"),
    "nominal": ("tab:green", "-."),
}


def plot_comparison(runs: dict, path) -> Path:
    """``compare.png``: every state and input (their deviations from the reference) of one
    seeded run per controller (``runs``: name → :class:`~tubempc.systems.SystemRun`), side by
    side on the same axes, against the bounds of ``X`` and ``U`` (dashed red)."""
    first = next(iter(runs.values()))
    S = first.system
    t = first.t
    xlo, xhi = bounds_along_axes(S.X)
    ulo, uhi = bounds_along_axes(S.U)
    rows = S.n + S.m
    # the transient is what differs: the axes end at twice the time after which every
    # deviation of every controller stays within 20 % of its bound's half-width (the whole
    # run when one never does)
    half = np.concatenate([(xhi - xlo) / 2, (uhi - ulo) / 2])
    half = np.where(np.isfinite(half) & (half > 0), half, np.inf)
    last = 0
    for run in runs.values():
        dev = np.abs(np.hstack([(run.x - run.x_ref)[:-1], run.u - run.u_ref]))
        idx = np.flatnonzero((dev > 0.2 * half).any(axis=1))
        last = max(last, int(idx[-1]) if idx.size else 0)
    t_end = float(t[min(len(t) - 1, max(2 * last, 20))])
    fig = new_figure((9, 1.7 * rows + 0.9), DPI)
    for i in range(rows):
        ax = fig.add_subplot(rows, 1, i + 1)
        for name, run in runs.items():
            color, ls = COMPARISON_STYLE.get(name, ("tab:gray", "-"))
            if i < S.n:
                ax.plot(t, run.x[:, i] - run.x_ref[:, i], lw=1.2, color=color, ls=ls, label=name)
            else:
                j = i - S.n
                ax.step(t[:-1], run.u[:, j] - run.u_ref[:, j], where="post", lw=1.2,
                        color=color, ls=ls, label=name)  # fmt: skip
        if i < S.n:
            _limits(ax, xlo[i], xhi[i], t)
            ax.set_ylabel(S.labels("states")[i] + (" − ref" if S.x_ref is not None else ""))
        else:
            _limits(ax, ulo[i - S.n], uhi[i - S.n], t[:-1])
            ax.set_ylabel(S.labels("inputs")[i - S.n] + (" − ref" if S.u_ref is not None else ""))
        ax.set_xlim(t[0], t_end)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="upper right", ncol=len(runs), fontsize=8)
    ax.set_xlabel("time [s]")
    span = "" if t_end >= t[-1] else f", first {t_end:g} s of {t[-1]:g} s"
    fig.suptitle(f"{S.name}: the online tube MPC and its comparators (seed {first.seed}"
                 f"{span}); bounds of X and U dashed")  # fmt: skip
    return _save(fig, path)


def plot_system_run(run, design, out_dir) -> list[Path]:
    """Write the figures of ``run`` (designed by ``design``) to ``out_dir``; their paths."""
    S = run.system
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = run.t
    paths = []
    dx = run.x - run.x_ref
    du = run.u - run.u_ref
    xlo, xhi = bounds_along_axes(S.X)
    ulo, uhi = bounds_along_axes(S.U)
    dev = " − ref" if S.x_ref is not None else ""

    fig = new_figure((8, 1.8 * S.n + 0.6), DPI)
    bands = _tightened_bounds(S.X, run.tightening)  # (T, n) lower and upper of X ⊖ R_N
    nominal = run.x_nominal
    for i in range(S.n):
        ax = fig.add_subplot(S.n, 1, i + 1)
        lo_t, hi_t = bands[0][:, i], bands[1][:, i]
        # what the tube takes from X at the horizon's end: the nominal plan keeps out of it
        if np.isfinite(hi_t).any():
            ax.fill_between(t[:-1], hi_t, xhi[i], step="post", color="tab:red", alpha=0.12,
                            lw=0, label="tube's share of X")  # fmt: skip
        if np.isfinite(lo_t).any():
            ax.fill_between(t[:-1], xlo[i], lo_t, step="post", color="tab:red", alpha=0.12, lw=0)
        ax.plot(t, dx[:, i], lw=1.2, color="tab:blue", label="measured")
        if nominal is not None and np.isfinite(nominal[:, i]).any() and not np.allclose(
            nominal[:, i], dx[:-1, i], equal_nan=True
        ):
            ax.plot(t[:-1], nominal[:, i], lw=1.0, ls="--", color="tab:green", label="nominal x̃")
        _limits(ax, xlo[i], xhi[i], t)
        ax.set_ylabel(f"{S.labels('states')[i]}{dev}")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="upper right", fontsize=7, ncol=3)
    ax.set_xlabel("time [s]")
    fig.suptitle(f"{S.name}: states against X (dashed) and the tube's share of it (shaded)")
    paths.append(_save(fig, out / "states.png"))

    fig = new_figure((8, 1.8 * S.m + 0.6), DPI)
    for j in range(S.m):
        ax = fig.add_subplot(S.m, 1, j + 1)
        ax.step(t[:-1], du[:, j], where="post", lw=1.2, color="tab:green")
        _limits(ax, ulo[j], uhi[j], t[:-1])
        ax.set_ylabel(S.labels("inputs")[j] + (" − ref" if S.u_ref is not None else ""))
        ax.grid(alpha=0.3)
    ax.set_xlabel("time [s]")
    fig.suptitle(f"{S.name}: inputs against U (dashed)")
    paths.append(_save(fig, out / "inputs.png"))

    if S.p:
        fig = new_figure((8, 1.6 * S.p + 0.6), DPI)
        names = S.labels("parameters")
        for i in range(S.p):
            ax = fig.add_subplot(S.p, 1, i + 1)
            ax.plot(t[:-1], run.theta[:, i], lw=1.2, color="tab:purple")
            _limits(ax, S.theta_lower[i], S.theta_upper[i], t[:-1])
            ax.set_ylabel(names[i])
            ax.grid(alpha=0.3)
        ax.set_xlabel("time [s]")
        fig.suptitle(f"{S.name}: parameters (preview: {S.preview})")
        paths.append(_save(fig, out / "parameters.png"))

    fig = new_figure((8, 3.2), DPI)
    ax = fig.add_subplot(1, 1, 1)
    rel = run.tightening / np.maximum(np.abs(S.X.b), 1e-12)
    labels = constraint_labels(S.X.A, S.X.b, names=S.names("states"))
    for rows, label in labels:
        # a symmetric pair (x_i <= b and -x_i <= b) is one curve: the tube takes the same
        ax.plot(t[:-1], 100 * rel[:, rows].max(axis=1), lw=1.0, label=label)
    ax.set_ylabel("h_R_N / h_X  [%]")
    ax.set_xlabel("time [s]")
    ax.set_title(f"{S.name}: the tube's share of each bound of X at the horizon's end")
    ax.grid(alpha=0.3)
    if len(labels) <= 12:
        ax.legend(fontsize=7, ncol=4)
    paths.append(_save(fig, out / "tube.png"))

    if S.n >= 2:  # (a plane of states)
        paths.append(_plot_sets(run, design, out / "sets.png"))
    return paths


def state_planes(n: int) -> list[tuple[int, int]]:
    """The planes of states the sets figure shows: the only one of 2 states; for more, the
    first two, the next two (or the second and third), and the fifth and sixth (at most 3)."""
    if n == 2:
        return [(0, 1)]
    planes = [(0, 1), (2, 3) if n >= 4 else (1, 2)]
    if n >= 6:
        planes.append((4, 5))
    return planes


def _plot_sets(run, design, path) -> Path:
    # (heavy: matplotlib, only when a figure is drawn)
    from matplotlib.patches import Polygon as MplPolygon

    S = run.system
    ctrl = system_controller(S, design, run.horizon)
    th = S.theta_preview(0, run.theta[0], run.horizon)
    A_seq = S.A(th)
    hu = np.tile(S.U.b, (run.horizon, 1))
    hx, _, _ = ctrl.tightened(A_seq, hu)
    # the nominal MPC's feasible set at k = 0 is the projection of {(x, g) : Gx x + Gg g <= h}
    # onto the states: its projection on a plane is one LP per direction in (x, g)
    Gx, Gg, h = nominal_constraints(ctrl, A_seq, hu)
    lifted = np.hstack([Gx, Gg])
    planes = state_planes(S.n)
    fig = new_figure((6.2 * len(planes), 5.6), DPI)
    lab, nm = S.labels("states"), S.names("states")
    dx = run.x - run.x_ref
    for q, plane in enumerate(planes):
        ax = fig.add_subplot(1, len(planes), q + 1)

        def poly(A, b, plane=plane, ax=ax, **kw):
            pts = projection_points(A, b, plane)
            if len(pts):
                ax.add_patch(MplPolygon(pts, closed=True, **kw))
            return pts

        pts = poly(S.X.A, S.X.b, fill=False, ec="tab:red", lw=1.5, ls="--", label="X")
        poly(S.X.A, hx[-1], fc="tab:orange", alpha=0.25, ec="tab:orange",
             label="X ⊖ R_N (k = 0)")  # fmt: skip
        poly(design.Omega.A, design.Omega.b, fc="tab:green", alpha=0.3, ec="tab:green",
             label="Ω")  # fmt: skip
        feasible_pts = poly(lifted, h, fill=False, ec="tab:blue", lw=1.5,
                            label=f"feasible set (N = {run.horizon}, k = 0)")  # fmt: skip
        ax.plot(dx[:, plane[0]], dx[:, plane[1]], color="k", lw=1.0, label="trajectory")
        ax.plot(dx[0, plane[0]], dx[0, plane[1]], "ko", ms=4)
        allpts = np.vstack([p for p in (pts, dx[:, list(plane)], feasible_pts) if len(p)])
        lo, hi = allpts.min(axis=0), allpts.max(axis=0)
        pad = 0.08 * (hi - lo + 1e-9)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        ax.set_xlabel(lab[plane[0]])
        ax.set_ylabel(lab[plane[1]])
        ax.set_title("sets" if S.n == 2 else f"projected on ({nm[plane[0]]}, {nm[plane[1]]})")
        if q == 0:
            ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{S.name}: X, the tightened X, Ω and the feasible set of the nominal MPC")
    return _save(fig, path)
