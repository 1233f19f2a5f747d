"""The robot's figures of in-process runs: the analogues of the paper's figures 2-9
(section 4), as PNG files (``simulate --out``, ``compare``, the studies; a recording's figures
are :mod:`tubempc.kinds.robot.figures`).

One function per figure; each takes results (:class:`tubempc.sim.SimResult`, keyed by controller
name) and a path, writes the PNG and returns the path:

- :func:`plot_trajectories` — reference and followed paths, and the slip profile (figs. 2, 6);
- :func:`plot_errors` — ``e_x``, ``e_y``, ``e_θ`` against the travelled distance (figs. 3, 7);
- :func:`plot_tracks` — requested track set-points with the limits ``±v_max`` (figs. 4, 8);
- :func:`plot_tightened_sets` — ``Ẽ_N = E ⊖ R_N`` and ``Ũ`` online vs offline (figs. 5, 9);
- :func:`plot_run` — the figures of one ``simulate --out`` run.

Matplotlib runs on its non-interactive ``Agg`` canvas (figures are built with
:class:`matplotlib.figure.Figure`, never through ``pyplot``'s GUI state), so nothing here needs
a display.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...analysis.drawing import (
    box_volumes,
    draw_box,
    draw_polygon,
    new_figure,
    representative_step,
    save_png,
)
from ...robot.inputs import input_set_normals, input_set_offsets
from ...sets import Polytope

__all__ = [
    "STYLE",
    "plot_trajectories",
    "plot_errors",
    "plot_tracks",
    "plot_tightened_sets",
    "plot_run",
    "box_volumes",
    "polygon_areas",
    "representative_step",
    "original_input_offsets",
]

DPI = 120
#: colour and label per controller, the same in every figure
STYLE = {
    "online": {"color": "#1f77b4", "label": "Online tube MPC"},
    "offline": {"color": "#ff7f0e", "label": "Offline tube MPC"},
    "lf": {"color": "#2ca02c", "label": "LF (slip comp.)"},
}
#: line drawing per controller: the online curve is drawn widest, underneath, so that a curve
#: lying exactly on it (the offline MPC when no tightened constraint is active) stays visible
_LINE = {
    "online": {"lw": 2.4, "ls": "-", "zorder": 2},
    "offline": {"lw": 1.2, "ls": (0, (4, 2)), "zorder": 3},
    "lf": {"lw": 1.0, "ls": "-", "zorder": 4},
}
_REF = {"color": "k", "ls": "--", "lw": 1.2, "label": "reference"}
_TRACK_COLOURS = {"right": "#d62728", "left": "#9467bd"}


def _style(name: str) -> dict:
    return STYLE.get(name, {"color": "0.4", "label": name})


def _line(name: str) -> dict:
    return _LINE.get(name, {"lw": 1.0, "ls": "-", "zorder": 4})


def _labels(results: dict, field: str) -> dict:
    """Legend labels; a curve equal to an earlier one (within 0.1 %) says so."""
    out, seen = {}, []
    for name, r in results.items():
        label = _style(name)["label"]
        y = np.asarray(getattr(r, field), float)
        for other, yo in seen:
            scale = max(float(np.max(np.abs(yo))), 1e-12) if yo.size else 1.0
            if yo.shape == y.shape and float(np.max(np.abs(y - yo), initial=0.0)) < 1e-3 * scale:
                label += f" (on top of {_style(other)['label']})"
                break
        seen.append((name, y))
        out[name] = label
    return out


def _new_figure(figsize):
    return new_figure(figsize, DPI)


def _save(fig, path) -> Path:
    return save_png(fig, path, DPI)


def _title(results: dict, what: str) -> str:
    first = next(iter(results.values()))
    horizons = sorted({r.horizon for name, r in results.items() if name != "lf"})
    n_txt = f", N = {', '.join(map(str, horizons))}" if horizons else ""
    return f"{what} — scenario '{first.scenario}'{n_txt}"


def _check_results(results: dict) -> None:
    if not isinstance(results, dict) or not results:
        raise ValueError("results must be a non-empty dict {controller name: SimResult}")


# ---------------------------------------------------------------------------------------------
# figures 2 / 6


def plot_trajectories(results: dict, path) -> Path:
    """Reference (dashed) and followed paths, equal axes, and the slip of both tracks (figs. 2, 6).

    The slip panels show the true slip (lines) and the controller's noisy measurement (dots) of
    the first result (every controller of a comparison runs on the same slip profile and seed).
    """
    _check_results(results)
    fig = _new_figure((11.0, 5.6))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.35, 1.0), hspace=0.35, wspace=0.22)
    ax = fig.add_subplot(gs[:, 0])
    first = next(iter(results.values()))
    ref = first.ref_pose
    ax.plot(ref[:, 0], ref[:, 1], **_REF, zorder=3)
    for name, r in results.items():
        st = _style(name)
        ax.plot(r.pose[:, 0], r.pose[:, 1], color=st["color"], label=st["label"], **_line(name))
    ax.plot(ref[0, 0], ref[0, 1], "o", ms=8, mfc="w", mec="k", label="start", zorder=4)
    if np.linalg.norm(first.pose[0, :2] - ref[0, :2]) > 1e-6:
        ax.plot(first.pose[0, 0], first.pose[0, 1], "^", ms=8, mfc="w", mec="r",
                label="robot start (off the path)", zorder=4)  # fmt: skip
    ax.plot(ref[-1, 0], ref[-1, 1], "s", ms=7, mfc="k", mec="k", label="end", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("followed trajectories", fontsize=10)

    t = first.t
    for row, (j, side) in enumerate(((0, "right"), (1, "left"))):
        a = fig.add_subplot(gs[row, 1])
        c = _TRACK_COLOURS[side]
        a.plot(t, 100 * first.slip_measured[:, j], ".", ms=2.5, color=c, alpha=0.35,
               label="measured")  # fmt: skip
        a.plot(t, 100 * first.slip_true[:, j], "-", lw=1.5, color=c, label="true")
        mean = 100 * float(np.mean(first.slip_true[:, j]))
        a.axhline(mean, color="0.4", lw=0.8, ls=":", label=f"mean {mean:.1f} %")
        a.set_ylabel(f"slip {side} track [%]")
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right", fontsize=7, ncol=3)
        if row == 1:
            a.set_xlabel("time [s]")
        else:
            a.set_title("slip profile", fontsize=10)
    fig.suptitle(_title(results, "Trajectories and slip"), fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.9, bottom=0.09)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# figures 3 / 7


def plot_errors(results: dict, path, e_max=None) -> Path:
    """Tracking errors ``e_x``, ``e_y`` [m] and ``e_θ`` [deg] against distance (figs. 3, 7).

    ``e_max (3,)`` the half-widths of E [m, m, rad]: drawn as light bands when the errors reach at
    least a third of them, otherwise written in the panel (the band would flatten the curves).
    """
    _check_results(results)
    fig = _new_figure((10.0, 7.2))
    axes = fig.subplots(3, 1, sharex=True)
    labels = ("longitudinal e_x [m]", "lateral e_y [m]", "orientation e_θ [deg]")
    scale = (1.0, 1.0, 180.0 / np.pi)
    labels_e = _labels(results, "e")
    for i, ax in enumerate(axes):
        peak = 0.0
        for name, r in results.items():
            y = r.e[:, i] * scale[i]
            peak = max(peak, float(np.max(np.abs(y))) if y.size else 0.0)
            ax.plot(r.distance_m, y, color=_style(name)["color"], label=labels_e[name],
                    **_line(name))  # fmt: skip
        ax.axhline(0.0, color="k", lw=0.6)
        if e_max is not None:
            bound = float(e_max[i]) * scale[i]
            unit = "deg" if i == 2 else "m"
            if peak >= bound / 3.0:
                ax.axhspan(-bound, bound, color="0.85", alpha=0.5, zorder=0, label="E")
                ax.axhline(bound, color="r", lw=0.8, ls=":")
                ax.axhline(-bound, color="r", lw=0.8, ls=":")
            else:
                ax.set_title(f"E: ±{bound:g} {unit} (off scale)", loc="right", fontsize=8,
                             color="0.3", pad=2)  # fmt: skip
        ax.set_ylabel(labels[i])
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8, ncol=len(results))
    axes[-1].set_xlabel("travelled distance along the reference [m]")
    fig.suptitle(_title(results, "Tracking errors"), fontsize=11)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.93, bottom=0.08, hspace=0.12)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# figures 4 / 8


def plot_tracks(results: dict, path, v_max: float, t_max: float | None = None) -> Path:
    """Requested track set-points ``V_R``, ``V_L`` against time with ``±v_max`` (figs. 4, 8).

    The dashed line is the reference track velocity (ground speed, no slip); set-points above it
    compensate the slip. Steps whose request is beyond the limit are marked with a cross.
    ``t_max`` [s] shows only the start of the run (a transient).
    """
    _check_results(results)
    fig = _new_figure((10.0, 6.2))
    axes = fig.subplots(2, 1, sharex=True)
    first = next(iter(results.values()))
    v_max = float(v_max)
    labels_v = _labels(results, "V_req")
    for j, (ax, side) in enumerate(zip(axes, ("right V_R", "left V_L"))):
        lo = 0.0
        hi = v_max
        for name, r in results.items():
            st = _style(name)
            keep = r.t <= t_max if t_max is not None else np.ones(r.t.shape, bool)
            tt, V = r.t[keep], r.V_req[keep, j]
            ax.plot(tt, V, color=st["color"], label=labels_v[name], **_line(name))
            bad = np.abs(V) > v_max + 1e-9
            if np.any(bad):
                ax.plot(tt[bad], V[bad], "x", color=st["color"], ms=6, mew=1.5,
                        label=f"{st['label']}: beyond limit ({int(bad.sum())} steps)")  # fmt: skip
            lo, hi = min(lo, float(V.min())), max(hi, float(V.max()))
        keep = first.t <= t_max if t_max is not None else np.ones(first.t.shape, bool)
        ax.plot(first.t[keep], first.v_ref[keep, j], **{**_REF, "lw": 1.0})
        ax.axhline(v_max, color="r", lw=1.0, ls=":", label=f"±v_max = ±{v_max:g} m/s")
        top = max(hi, v_max) + 0.15
        bottom = min(lo, 0.0) - 0.15
        if bottom <= -v_max:
            ax.axhline(-v_max, color="r", lw=1.0, ls=":")
            ax.axhspan(-v_max - 10, -v_max, color="r", alpha=0.07)
        else:
            ax.text(0.995, 0.03, f"−v_max = −{v_max:g} m/s below the axis", ha="right",
                    va="bottom", transform=ax.transAxes, fontsize=8, color="0.3")  # fmt: skip
        ax.axhspan(v_max, v_max + 10, color="r", alpha=0.07)
        ax.set_ylim(bottom, top)
        ax.set_ylabel(f"{side} [m/s]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=7, ncol=3)
    axes[1].set_xlabel("time [s]")
    fig.suptitle(_title(results, "Requested track velocities"), fontsize=11)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.08, hspace=0.1)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# figures 5 / 9


def polygon_areas(H: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Areas ``(T,)`` of the polygons ``{u : H u <= b_k}`` for offsets ``(T, r)`` (exact)."""
    return np.array([Polytope(H, b).volume() for b in np.atleast_2d(offsets)])


def original_input_offsets(result, scenario, k: int) -> np.ndarray:
    """Offsets (4,) of ``U_{k+N-1}`` as the controller built it at step ``k`` (rows
    ``input_set_normals(b)[:4]``): the reference at ``k+N-1``, the slip measured at ``k``."""
    r = scenario.robot
    j = min(k + max(result.horizon, 1) - 1, len(result.v_ref) - 1)
    slip = np.clip(result.slip_measured[k], 0.0, 0.9)
    off = input_set_offsets(
        result.v_ref[j, 0], result.v_ref[j, 1], slip, r.b, r.v_track_max, float(scenario.E_half[2])
    )
    return np.minimum(off[:4], off[4:])


def _plot_sets(tube_results: dict, scenario, path) -> Path:
    """Ẽ_N and Ũ of any tube controllers (``tightened_x_b``, ``tightened_u_b`` recorded)."""
    names = [n for n, r in tube_results.items() if r.tightened_x_b.size]
    if not names:
        raise ValueError("no result carries tightened sets (tube controllers only)")
    E = scenario.E_half
    deg = np.array([1.0, 1.0, 180.0 / np.pi])
    H_u = input_set_normals(scenario.robot.b)[:4]
    ref_name = "online" if "online" in names else names[0]
    k = representative_step(tube_results[ref_name].tightened_x_b)

    fig = _new_figure((13.5, 5.9))
    axes = fig.subplots(1, 3)
    projections = ((0, 1, "e_x [m]", "e_y [m]"), (0, 2, "e_x [m]", "e_θ [deg]"))
    for ax, (i, j, xl, yl) in zip(axes[:2], projections):
        sc = deg[[i, j]]
        draw_box(ax, -E[[i, j]] * sc, E[[i, j]] * sc, fill=False, ec="k", lw=1.6, label="E")
        for name in names:
            r = tube_results[name]
            st = _style(name)
            b = r.tightened_x_b
            up, low = b[:, :3], -b[:, 3:]
            draw_box(ax, low[k, [i, j]] * sc, up[k, [i, j]] * sc, fc=st["color"], alpha=0.22,
                 ec=st["color"], lw=1.4, label=f"{st['label']}: Ẽ_N at step {k}")  # fmt: skip
            inner_hi, inner_lo = up.min(axis=0), low.max(axis=0)
            outer_hi, outer_lo = up.max(axis=0), low.min(axis=0)
            draw_box(ax, inner_lo[[i, j]] * sc, inner_hi[[i, j]] * sc, fill=False, ec=st["color"],
                 ls="--", lw=0.9, label=f"{st['label']}: min/max over the run")  # fmt: skip
            draw_box(ax, outer_lo[[i, j]] * sc, outer_hi[[i, j]] * sc, fill=False, ec=st["color"],
                 ls=":", lw=0.9)  # fmt: skip
        pad = 1.08
        ax.set_xlim(-E[i] * sc[0] * pad, E[i] * sc[0] * pad)
        ax.set_ylim(-E[j] * sc[1] * pad, E[j] * sc[1] * pad)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(True, alpha=0.3)
        ax.set_title(f"state set, ({xl.split()[0]}, {yl.split()[0]}) projection", fontsize=10)
    for a in axes[:2]:
        a.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=7, ncol=1)

    ax = axes[2]
    U_b = original_input_offsets(tube_results[ref_name], scenario, k)
    draw_polygon(ax, H_u, U_b, fill=False, ec="k", lw=1.6, label=f"U at step {k}")
    for name in names:
        r = tube_results[name]
        st = _style(name)
        draw_polygon(ax, H_u, r.tightened_u_b[k], fc=st["color"], alpha=0.22, ec=st["color"],
                     lw=1.4, label=f"{st['label']}: Ũ at step {k}")  # fmt: skip
    V = Polytope(H_u, U_b).vertices()
    if len(V):
        span = V.max(axis=0) - V.min(axis=0)
        ax.set_xlim(V[:, 0].min() - 0.06 * span[0], V[:, 0].max() + 0.06 * span[0])
        ax.set_ylim(V[:, 1].min() - 0.06 * span[1], V[:, 1].max() + 0.06 * span[1])
    ax.set_xlabel("u1 [m/s]")
    ax.set_ylabel("u2 [rad/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=7, ncol=1)
    ax.set_title("input set (last step of the horizon)", fontsize=10)
    N = tube_results[ref_name].horizon
    fig.suptitle(
        f"Tightened sets Ẽ_{N} = E ⊖ R_{N} and Ũ — scenario '{tube_results[ref_name].scenario}', "
        f"N = {N}\nfilled: step {k}, the median-volume step of the {ref_name} run; "
        "dashed / dotted: smallest / largest offsets over the run",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.06, right=0.99, top=0.86, bottom=0.27, wspace=0.28)
    return _save(fig, path)


def plot_tightened_sets(online, offline, scenario, path) -> Path:
    """``Ẽ_N = E ⊖ R_N`` and ``Ũ`` of the online and offline tube MPC (figs. 5, 9).

    Parameters
    ----------
    online, offline : SimResult of the two tube controllers (same scenario and N).
    scenario : the Scenario (E, b, v_max).

    The boxes ``Ẽ_N`` come from ``tightened_x_b`` (rows ``[I; -I]``), projected on
    ``(e_x, e_y)`` and ``(e_x, e_θ)``; ``Ũ`` are polygons from the H-representation with rows
    ``input_set_normals(b)[:4]`` and offsets ``tightened_u_b``, beside the original ``U`` of the
    same step. The step shown is the median-volume step of the online run (both controllers at
    that step); dashed and dotted boxes are the smallest and largest offsets over the run.
    """
    return _plot_sets({"online": online, "offline": offline}, scenario, path)


# ---------------------------------------------------------------------------------------------


def plot_run(result, scenario, out_dir) -> list[Path]:
    """The figures of one run (``tubempc simulate --out DIR``): trajectory, errors, tracks, sets."""
    out = Path(out_dir)
    name = result.controller
    results = {name: result}
    paths = [
        plot_trajectories(results, out / f"{name}_trajectory.png"),
        plot_errors(results, out / f"{name}_errors.png", e_max=scenario.E_half),
        plot_tracks(results, out / f"{name}_tracks.png", scenario.robot.v_track_max),
    ]
    if result.tightened_x_b.size:
        paths.append(_plot_sets(results, scenario, out / f"{name}_tightened_sets.png"))
    return paths
