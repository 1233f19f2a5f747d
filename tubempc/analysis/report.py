"""Figures and a one-page HTML report of a recorded run (:class:`~tubempc.analysis.load.RunLog`).

- :func:`figures` writes the figures of a run as PNG files (the demo launcher calls it);
- :func:`render_html` / :func:`write_report` build ONE self-contained HTML page: figures embedded
  as base64 PNG, inline CSS, no script and no external asset, so it opens anywhere, offline;
- :func:`text_report` is the table ``tubempc analyze`` prints.

Figures (one function each, taking the run and returning a matplotlib ``Figure``): the path
against the reference, the errors against the travelled distance with the bounds of E, the
requested and applied track set-points with ``±v_max``, the measured slip, the tube size over
time (support of ``R_N`` per axis, from ``Diagnostics.tube_support``, and the tightening of the
input set ``U ⊖ K R_{N-1}``), the tightened sets ``Ẽ_N = E ⊖ R_N`` (box projections) and ``Ũ``
(polygon) at a representative step, the QP iterations and compute times, and the histogram of
the loop latency (state published → command recorded).

Matplotlib is imported inside the functions and draws on its ``Agg`` canvas (never ``pyplot``),
so this module imports without it and nothing needs a display.
"""

from __future__ import annotations

import base64
import html
import tempfile
import time
from pathlib import Path

import numpy as np

from .. import kinds
from ..artefact import cached_design
from ..errors import ScenarioError
from ..loop.spec import RunSpec
from ..robot.inputs import input_set_normals, input_set_offsets
from ..wire.keys import robot_order
from .drawing import draw_box, draw_polygon, new_figure, png_bytes, representative_step
from .load import RunLog
from .system_figures import plot_system_run

__all__ = ["FIGURES", "figures", "render_figures", "render_html", "write_report", "text_report"]

DPI = 110
#: one colour per robot, the same in every figure (the first is the online MPC's blue)
ROBOT_COLOURS = ("#1f77b4", "#2ca02c", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
_REF = {"color": "k", "ls": "--", "lw": 1.1, "label": "reference"}
_LIMIT = {"color": "#d62728", "ls": ":", "lw": 1.1}
_DEG = 180.0 / np.pi
_AXES = ("e_x", "e_y", "e_θ")


# ---------------------------------------------------------------------------------------------
# helpers


def _new_figure(figsize):
    return new_figure(figsize, DPI)


def _png(fig) -> bytes:
    return png_bytes(fig, DPI)


def _colour(run: RunLog, robot: str) -> str:
    return ROBOT_COLOURS[sorted(run.robots, key=robot_order).index(robot) % len(ROBOT_COLOURS)]


def _label(run: RunLog, robot: str, what: str = "") -> str:
    base = robot if len(run.robots) > 1 else run.controller
    return f"{base} {what}".strip()


_GREY = "0.62"


class _Pens:
    """How each robot of a run is drawn. Up to ``len(ROBOT_COLOURS)`` robots: each in its
    colour, with its name in the legend. A larger fleet: every robot thin and grey under one
    legend entry, and the robot that tracked worst (largest error relative to E) in colour,
    on top — a legend of a hundred robots would be longer than the figure, and their colours
    would repeat."""

    def __init__(self, run: RunLog):
        self.run = run
        self.robots = _robots(run)
        self.fleet = len(self.robots) > len(ROBOT_COLOURS)
        self.worst = _worst_robot(run, self.robots) if self.fleet else None
        self._grey = next((r for r in self.robots if r != self.worst), None)

    def shown(self, robot: str) -> bool:
        """Are the robot's secondary curves drawn (means, applied set-points, ...)?"""
        return not self.fleet or robot == self.worst

    def __call__(self, robot: str, what: str = "", lw: float = 1.5) -> dict:
        """``color``, ``lw``, ``label``, ``alpha`` and ``zorder`` of one robot's curve."""
        if not self.fleet:
            return {
                "color": _colour(self.run, robot),
                "lw": lw,
                "label": _label(self.run, robot, what),
            }
        if robot == self.worst:
            return {"color": ROBOT_COLOURS[0], "lw": lw, "zorder": 5,
                    "label": f"{robot} {what} (largest error)".replace("  ", " ")}  # fmt: skip
        label = None
        if robot == self._grey:
            label = f"other robots ({len(self.robots) - 1}) {what}".strip()
        return {"color": _GREY, "lw": min(lw, 0.7), "alpha": 0.55, "zorder": 1, "label": label}

    def mark(self, robot: str, text: str, total: int, labelled: set) -> str | None:
        """Legend label of a marker (a fallback, a missed step...) the first time it is drawn
        in an axes (``labelled``: what that axes already has): per robot with its ``total``,
        or for a fleet once, with the fleet's ``total``."""
        key = text if self.fleet else (robot, text)
        if key in labelled:
            return None
        labelled.add(key)
        return f"{text} ({total} robot-steps)" if self.fleet else f"{robot}: {text} ({total})"

    def colour(self, robot: str) -> str:
        return self(robot)["color"]


def _worst_robot(run: RunLog, robots: list[str]) -> str | None:
    """The robot whose largest tracking error is the largest share of E's half-widths (of the
    raw error when the scenario is unknown)."""
    E = run.scenario.E_half if run.scenario is not None else None
    scale = 1.0 / np.asarray(E, float) if E is not None else np.ones(3)

    def peak(r: str) -> float:
        e = run.robots[r].e
        return float(np.nanmax(np.abs(e) * scale, initial=-1.0)) if e.size else -1.0

    return max(robots, key=peak) if robots else None


def _reference(run: RunLog):
    if run.scenario is None:
        return None
    try:
        return run.reference()
    except ScenarioError:  # a CSV reference whose file is not on this machine
        return None


def _title(run: RunLog, what: str) -> str:
    name = run.spec.name if run.spec is not None else "unknown run"
    n = f", N = {run.horizon}" if run.horizon else ""
    return f"{what} — '{name}', {run.controller}{n}"


def _robots(run: RunLog) -> list[str]:
    """The robots with data, in natural order."""
    return [r for r in sorted(run.robots, key=robot_order)
            if len(run.robots[r].k) or len(run.robots[r].states)]  # fmt: skip


def _distance(run: RunLog, robot: str) -> np.ndarray:
    try:
        return run.distance_m(robot)
    except ScenarioError:
        return np.zeros(len(run.robots[robot].k))


def _tube_robots(run: RunLog) -> list[str]:
    return [r for r in _robots(run) if run.robots[r].diag_field("tightened_x_b").shape[1] >= 6]


def _no_data(fig, text: str):
    ax = fig.add_subplot(1, 1, 1)
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.3")
    ax.set_axis_off()
    return fig


# ---------------------------------------------------------------------------------------------
# figures


def fig_trajectory(run: RunLog):
    """Measured path(s) (x, y) against the reference, equal axes, start and end marked."""
    fig = _new_figure((7.5, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    ref = _reference(run)
    if ref is not None:
        ax.plot(ref.pose[:, 0], ref.pose[:, 1], **_REF, zorder=3)
        ax.plot(*ref.pose[0, :2], "o", ms=8, mfc="w", mec="k", label="start", zorder=4)
        ax.plot(*ref.pose[-1, :2], "s", ms=7, mfc="k", mec="k", label="end", zorder=4)
    pen = _Pens(run)
    for r in pen.robots:
        pose = run.robots[r].pose
        ax.plot(pose[:, 0], pose[:, 1], **{"alpha": 0.85, "zorder": 2, **pen(r, "measured", 2.2)})
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(_title(run, "Path against the reference"), fontsize=10)
    fig.tight_layout()
    return fig


def fig_errors(run: RunLog):
    """``e_x``, ``e_y`` [m] and ``e_θ`` [deg] against the travelled distance, with E."""
    fig = _new_figure((9.5, 6.8))
    axes = fig.subplots(3, 1, sharex=True)
    labels = ("longitudinal e_x [m]", "lateral e_y [m]", "orientation e_θ [deg]")
    scale = (1.0, 1.0, _DEG)
    E = run.scenario.E_half if run.scenario is not None else None
    pen = _Pens(run)
    for i, ax in enumerate(axes):
        peak = 0.0
        for r in pen.robots:
            log = run.robots[r]
            y = log.e[:, i] * scale[i]
            peak = max(peak, float(np.max(np.abs(y), initial=0.0)))
            ax.plot(_distance(run, r), y, **pen(r))
        ax.axhline(0.0, color="k", lw=0.6)
        if E is not None:
            bound = float(E[i]) * scale[i]
            unit = "deg" if i == 2 else "m"
            if peak >= bound / 3.0:
                ax.axhspan(-bound, bound, color="0.9", zorder=0, label="E")
                ax.axhline(bound, **_LIMIT)
                ax.axhline(-bound, **_LIMIT)
            else:
                share = 100.0 * peak / bound if bound > 0 else 0.0
                ax.set_title(f"bound of E: ±{bound:.3g} {unit}, off scale (peak |{_AXES[i]}| is "
                             f"{share:.2g} % of it)", loc="right", fontsize=8, color="#d62728",
                             pad=2)  # fmt: skip
        ax.set_ylabel(labels[i])
        ax.grid(True, alpha=0.3)
    if len(run.robots) > 1:
        axes[0].legend(
            loc="upper left", fontsize=8, ncol=2 if pen.fleet else min(len(run.robots), 6)
        )
    axes[-1].set_xlabel("travelled distance along the reference [m]")
    fig.suptitle(_title(run, "Tracking errors"), fontsize=10)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.93, bottom=0.08, hspace=0.18)
    return fig


def fig_tracks(run: RunLog):
    """Requested (and applied) track set-points against time, with the limits ``±v_max``."""
    fig = _new_figure((9.5, 5.8))
    axes = fig.subplots(2, 1, sharex=True)
    v_max = run.scenario.robot.v_track_max if run.scenario is not None else None
    ref = _reference(run)
    lo, hi = 0.0, 0.0
    pen = _Pens(run)
    missed = {r: run.robots[r].unanswered_steps() for r in pen.robots}
    n_missed = sum(len(v) for v in missed.values())
    beyond = {
        r: np.abs(run.robots[r].V_req) > v_max + 1e-9 if v_max is not None else None
        for r in pen.robots
    }
    for j, (ax, side) in enumerate(zip(axes, ("right track V_R", "left track V_L"))):
        labelled: set = set()
        n_bad = sum(int(b[:, j].sum()) for b in beyond.values() if b is not None)
        for r in pen.robots:
            log = run.robots[r]
            V = log.V_req[:, j]
            ax.step(log.t, V, where="post", **pen(r, "requested", 1.6))
            Va, ts = log.V_applied, log.state_t
            if len(ts) > 1 and pen.shown(r):
                ax.step(ts[:-1], Va[1:, j], where="post", color="0.35", lw=0.8, alpha=0.9,
                        label=_label(run, r, "applied (plant)"))  # fmt: skip
            Ts = run.scenario.robot.Ts if run.scenario is not None else 0.0
            tk = dict(zip(log.state_k.tolist(), ts.tolist()))
            total = n_missed if pen.fleet else len(missed[r])
            for kk in missed[r]:
                t_miss = tk.get(kk, kk * Ts)
                ax.axvspan(t_miss, t_miss + max(Ts, 1e-3), color="#d62728", alpha=0.25, lw=0,
                           label=pen.mark(r, "no command", total, labelled))  # fmt: skip
            bad = beyond[r][:, j] if beyond[r] is not None else None
            if bad is not None and np.any(bad):
                total = n_bad if pen.fleet else int(bad.sum())
                ax.plot(log.t[bad], V[bad], "x", color="#d62728", ms=6, mew=1.5,
                        label=pen.mark(r, "beyond ±v_max", total, labelled))  # fmt: skip
            lo, hi = min(lo, float(np.min(V, initial=0))), max(hi, float(np.max(V, initial=0)))
        if ref is not None:
            Ts = run.scenario.robot.Ts
            v = ref.v_r if j == 0 else ref.v_l
            ax.step(np.arange(len(v)) * Ts, v, where="post",
                    **{**_REF, "lw": 0.9, "label": "reference (no slip)"})  # fmt: skip
        if v_max is not None:
            ax.axhline(v_max, **_LIMIT, label=f"±v_max = ±{v_max:g} m/s")
            ax.axhline(-v_max, **_LIMIT)
            ax.axhspan(v_max, v_max + 100, color="#d62728", alpha=0.06)
            ax.axhspan(-v_max - 100, -v_max, color="#d62728", alpha=0.06)
            ax.set_ylim(min(lo, -v_max) - 0.2, max(hi, v_max) + 0.2)
        ax.set_ylabel(f"{side} [m/s]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=7, ncol=3)
    axes[1].set_xlabel("time [s]")
    fig.suptitle(_title(run, "Track set-points"), fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.09, hspace=0.08)
    return fig


def fig_slip(run: RunLog):
    """The slip of both tracks as measured in the recorded states [%], against time."""
    fig = _new_figure((9.5, 4.6))
    axes = fig.subplots(2, 1, sharex=True)
    pen = _Pens(run)
    for j, (ax, side) in enumerate(zip(axes, ("right", "left"))):
        for r in pen.robots:
            log = run.robots[r]
            s = 100.0 * log.slip_measured[:, j]
            ax.plot(log.state_t, s, ".-", ms=3 if pen.shown(r) else 0, **pen(r, "measured", 0.8))
            if s.size and pen.shown(r):
                ax.axhline(float(s.mean()), color=pen.colour(r), lw=0.8, ls=":",
                           label=f"mean {float(s.mean()):.1f} %")  # fmt: skip
        ax.set_ylabel(f"slip {side} [%]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7, ncol=4)
    axes[1].set_xlabel("time [s]")
    fig.suptitle(_title(run, "Measured slip (state messages)"), fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.9, bottom=0.12, hspace=0.08)
    return fig


def _input_offsets(run: RunLog, robot: str, k: int, ref) -> np.ndarray | None:
    """Offsets (4,) of ``U_{k+N-1}`` as the controller built them at step ``k`` (reference at
    ``k+N-1``, slip measured at ``k``; rows ``input_set_normals(b)[:4]``)."""
    if ref is None or run.scenario is None:
        return None
    log = run.robots[robot]
    st = {s.k: s for s in log.states}
    if k not in st:
        return None
    r = run.scenario.robot
    j = min(k + max(run.horizon, 1) - 1, len(ref.v_r) - 1)
    slip = np.clip(np.asarray(st[k].slip_measured, float), 0.0, 0.9)
    off = input_set_offsets(ref.v_r[j], ref.v_l[j], slip, r.b, r.v_track_max,
                            float(run.scenario.E_half[2]))  # fmt: skip
    return np.minimum(off[:4], off[4:])


def fig_tube(run: RunLog):
    """Tube size over time: support of ``R_N`` along ``±e_x, ±e_y, ±e_θ`` (``tube_support``;
    ``Ẽ_N = E ⊖ R_N`` has offsets E minus these), and the input tightening ``U ⊖ K R_{N-1}``."""
    robots = _tube_robots(run)
    fig = _new_figure((9.5, 7.4))
    if not robots:
        return _no_data(fig, "no tube diagnostics in this recording (not a tube MPC?)")
    axes = fig.subplots(4, 1, sharex=True)
    names = ("e_x [m]", "e_y [m]", "e_θ [deg]")
    scale = (1.0, 1.0, _DEG)
    ref = _reference(run)
    pen = _Pens(run)
    for r in robots:
        log = run.robots[r]
        c = pen.colour(r)
        h = log.diag_field("tube_support")
        t = log.t
        for i in range(3):
            up, down = h[:, i] * scale[i], h[:, i + 3] * scale[i]
            if np.allclose(up, down, rtol=1e-9, atol=1e-15, equal_nan=True):
                axes[i].plot(t, up, **pen(r, "h_R(±e)", 1.6))
            else:
                axes[i].plot(t, up, **pen(r, "h_R(+e)", 1.6))
                axes[i].plot(t, down, ls="--", **pen(r, "h_R(−e)", 1.2))
        hu = log.diag_field("tightened_u_b")
        if hu.shape[1] == 4 and ref is not None and pen.shown(r):
            U = np.array([_input_offsets(run, r, int(k), ref) for k in log.k], dtype=object)
            ok = np.array([u is not None for u in U])
            if ok.any():
                shrink = np.vstack(U[ok]).astype(float) - hu[ok]
                who = ""  # the colour names the robot (the panels above have its legend)
                first = r == next(q for q in robots if pen.shown(q))
                for q, ls in ((0, "-"), (2, "-.")):
                    side = "V_R" if q == 0 else "V_L"
                    if np.allclose(shrink[:, q], shrink[:, q + 1], rtol=1e-9, atol=1e-15):
                        axes[3].plot(t[ok], shrink[:, q], color=c, lw=1.3, ls=ls,
                                     label=f"{who}|{side}| ≤ v_max (both rows)" if first
                                     else None)  # fmt: skip
                        continue
                    axes[3].plot(t[ok], shrink[:, q], color=c, lw=1.3, ls=ls,
                                 label=f"{who}{side} ≥ −v_max" if first else None)  # fmt: skip
                    axes[3].plot(t[ok], shrink[:, q + 1], color=c, lw=0.9, ls=":",
                                 label=f"{who}{side} ≤ v_max" if first else None)  # fmt: skip
    for i in range(3):
        axes[i].set_ylabel(f"along {names[i]}", fontsize=9)
        axes[i].grid(True, alpha=0.3)
        axes[i].legend(loc="upper right", fontsize=7)
    axes[0].set_title("support of the tube R_N along each axis (Ẽ_N = E minus it)", fontsize=9)
    axes[3].set_title("input tightening: offsets of U_{N-1} minus those of Ũ, per constraint",
                      fontsize=9)  # fmt: skip
    axes[3].set_ylabel("in u-space", fontsize=9)
    axes[3].grid(True, alpha=0.3)
    axes[3].legend(loc="upper right", fontsize=7, ncol=4)
    axes[3].set_xlabel("time [s]")
    fig.suptitle(_title(run, "Tube size over time"), fontsize=10)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.92, bottom=0.07, hspace=0.3)
    return fig


def _zoom_box(ax, corner: np.ndarray, margin: np.ndarray) -> None:
    """Limit ``ax`` to the neighbourhood of ``corner`` (2,) that shows ``margin`` (2,)."""
    from matplotlib.ticker import MaxNLocator  # (heavy: matplotlib, only when a figure is drawn)

    m = np.maximum(np.abs(margin), 1e-12)
    ax.xaxis.set_major_locator(MaxNLocator(4))
    ax.yaxis.set_major_locator(MaxNLocator(5))
    ax.set_xlim(corner[0] - 2.5 * m[0], corner[0] + 0.8 * m[0])
    ax.set_ylim(corner[1] - 2.5 * m[1], corner[1] + 0.8 * m[1])


def fig_sets(run: RunLog):
    """``Ẽ_N = E ⊖ R_N`` (projections on (e_x, e_y) and (e_x, e_θ)) and ``Ũ`` beside ``U``, at
    the median-volume step of the first tube robot, with every recorded error and input; the
    second row zooms on a corner, where the tightening (a tube's width) becomes visible."""
    robots = _tube_robots(run)
    fig = _new_figure((13.0, 8.6))
    if not robots or run.scenario is None:
        return _no_data(fig, "no tightened sets in this recording (no tube MPC or no run info)")
    pen = _Pens(run)
    r = pen.worst if pen.worst in robots else robots[0]  # a fleet's: the one that tracked worst
    log = run.robots[r]
    c = pen.colour(r)
    E = run.scenario.E_half
    sc3 = np.array([1.0, 1.0, _DEG])
    b = log.diag_field("tightened_x_b")
    idx = representative_step(b)
    k = int(log.k[idx])
    up, low = b[:, :3], -b[:, 3:]
    inner_lo, inner_hi = np.nanmax(low, axis=0), np.nanmin(up, axis=0)
    e = log.e
    outside = np.any(np.abs(e) > E + 1e-9, axis=1)
    gs = fig.add_gridspec(2, 3, height_ratios=(1.45, 1.0), hspace=0.42, wspace=0.28)
    for col, (i, j) in enumerate(((0, 1), (0, 2))):
        sc = sc3[[i, j]]
        for row in (0, 1):
            ax = fig.add_subplot(gs[row, col])
            draw_box(ax, -E[[i, j]] * sc, E[[i, j]] * sc, fill=False, ec="k", lw=1.6, label="E")
            draw_box(ax, low[idx, [i, j]] * sc, up[idx, [i, j]] * sc, fc=c, alpha=0.2, ec=c, lw=1.4,
                 label=f"Ẽ_N at step {k}")  # fmt: skip
            draw_box(ax, inner_lo[[i, j]] * sc, inner_hi[[i, j]] * sc, fill=False, ec=c, ls="--",
                 lw=0.9, label="smallest Ẽ_N of the run")  # fmt: skip
            ax.plot(e[~outside, i] * sc[0], e[~outside, j] * sc[1], ".", ms=3, color="0.25",
                    label="recorded e_k")  # fmt: skip
            if outside.any():
                ax.plot(e[outside, i] * sc[0], e[outside, j] * sc[1], "x", ms=5,
                        color="#d62728", label=f"e_k outside E ({int(outside.sum())})")  # fmt: skip
            ax.set_xlabel(f"{_AXES[i]} [{'deg' if i == 2 else 'm'}]")
            ax.set_ylabel(f"{_AXES[j]} [{'deg' if j == 2 else 'm'}]")
            ax.grid(True, alpha=0.3)
            if row == 0:
                reach = np.nanmax(np.abs(e[:, [i, j]]), axis=0, initial=0.0) * sc * 1.05
                lim = np.maximum(E[[i, j]] * sc * 1.08, reach)
                ax.set_xlim(-lim[0], lim[0])
                ax.set_ylim(-lim[1], lim[1])
                ax.set_title(f"state set, ({_AXES[i]}, {_AXES[j]}) projection", fontsize=9)
                ax.legend(loc="upper left", fontsize=6.5, framealpha=0.85)
            else:
                corner = E[[i, j]] * sc
                _zoom_box(ax, corner, corner - inner_hi[[i, j]] * sc)
                w = E[[i, j]] - up[idx, [i, j]]
                ax.set_title(f"zoom on the corner: E ⊖ R_N is {w[0] * sc[0]:.3g} / "
                             f"{w[1] * sc[1]:.3g} inside E at step {k}", fontsize=8)  # fmt: skip
    H_u = input_set_normals(run.scenario.robot.b)[:4]
    U_b = _input_offsets(run, r, k, _reference(run))
    hu = log.diag_field("tightened_u_b")
    u = log.u
    for row in (0, 1):
        ax = fig.add_subplot(gs[row, 2])
        V = Vt = None
        if U_b is not None:
            V = draw_polygon(ax, H_u, U_b, fill=False, ec="k", lw=1.6,
                             label=f"U_{{N-1}} at step {k}")
        if hu.shape[1] == 4:
            Vt = draw_polygon(ax, H_u, hu[idx], fc=c, alpha=0.2, ec=c, lw=1.4,
                              label=f"Ũ at step {k}")
        ax.plot(u[:, 0], u[:, 1], ".", ms=3, color="0.25", label="recorded u_k")
        V = V if V is not None else Vt
        if V is not None and row == 0:
            span = np.ptp(V, axis=0)
            ax.set_xlim(V[:, 0].min() - 0.06 * span[0], V[:, 0].max() + 0.06 * span[0])
            ax.set_ylim(V[:, 1].min() - 0.06 * span[1], V[:, 1].max() + 0.06 * span[1])
        if row == 0:
            ax.set_title("input set, last step of the horizon", fontsize=9)
            ax.legend(loc="upper left", fontsize=6.5, framealpha=0.85)
        elif V is not None and Vt is not None:
            top = V[int(np.argmax(V[:, 1]))]  # the vertex at the largest u2
            top_t = Vt[int(np.argmax(Vt[:, 1]))]
            _zoom_box(ax, top, np.maximum(np.abs(top - top_t), 1e-3 * np.ptp(V, axis=0)))
            ax.set_xlim(top[0] - 3 * abs(top[1] - top_t[1]), top[0] + 3 * abs(top[1] - top_t[1]))
            ax.set_title(f"zoom on the top vertex: Ũ is {top[1] - top_t[1]:.3g} rad/s lower",
                         fontsize=8)  # fmt: skip
        ax.set_xlabel("u1 [m/s]")
        ax.set_ylabel("u2 [rad/s]")
        ax.grid(True, alpha=0.3)
    who = f"robot {r}, " if len(run.robots) > 1 else ""
    fig.suptitle(
        f"{_title(run, 'Tightened sets Ẽ_N = E ⊖ R_N and Ũ')}\n{who}step {k}: the median-volume "
        "step of the run",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.06, right=0.99, top=0.91, bottom=0.06)
    return fig


def fig_solver(run: RunLog):
    """QP iterations and compute times (controller step, QP, tube) per step; bad steps marked."""
    fig = _new_figure((9.5, 5.8))
    axes = fig.subplots(2, 1, sharex=True)
    any_qp = False
    pen = _Pens(run)
    bads = {r: np.array([s not in ("", "solved") for s in run.robots[r].qp_status], bool)
            for r in pen.robots}  # fmt: skip
    fbs = {r: np.array([s != "ok" for s in run.robots[r].status], bool) for r in pen.robots}
    labelled: set = set()
    for r in pen.robots:
        log = run.robots[r]
        it = log.diag_field("qp_iterations")
        if it.size and np.isfinite(it).any():
            any_qp = True
            axes[0].step(log.k, it, where="mid", **pen(r, "", 1.2))
        bad = bads[r]
        if bad.any():
            total = sum(int(b.sum()) for b in bads.values()) if pen.fleet else int(bad.sum())
            axes[0].plot(log.k[bad], np.nan_to_num(it[bad]), "x", color="#d62728", ms=7,
                         mew=1.5, label=pen.mark(r, "QP not solved", total, labelled))  # fmt: skip
        axes[1].plot(log.k, log.step_time_s * 1e3, **pen(r, "controller step", 1.4))
        qp = log.diag_field("qp_time_ms")
        tube = log.diag_field("tube_time_ms")
        if qp.size and np.isfinite(qp).any() and pen.shown(r):
            axes[1].plot(log.k, qp, ls="--", **pen(r, "QP solve", 0.9))
        if tube.size and np.isfinite(tube).any() and pen.shown(r):
            axes[1].plot(log.k, tube, ls=":", **pen(r, "tube update", 0.9))
        fb = fbs[r]
        if fb.any():
            total = sum(int(b.sum()) for b in fbs.values()) if pen.fleet else int(fb.sum())
            axes[1].plot(log.k[fb], log.step_time_s[fb] * 1e3, "v", color="#d62728", ms=5,
                         label=pen.mark(r, "fallback", total, labelled))  # fmt: skip
    axes[0].set_ylabel("QP iterations")
    from matplotlib.ticker import MaxNLocator  # (heavy: matplotlib, only when a figure is drawn)

    axes[0].yaxis.set_major_locator(MaxNLocator(integer=True))
    lo_hi = axes[0].get_ylim()
    axes[0].set_ylim(0, max(lo_hi[1], 1) * 1.15 + 0.5)
    if not any_qp:
        axes[0].text(0.5, 0.5, "no QP in this controller", ha="center", va="center",
                     transform=axes[0].transAxes, color="0.3")  # fmt: skip
    else:
        axes[0].legend(loc="upper right", fontsize=7)
    times = np.concatenate([run.robots[r].step_time_s for r in _robots(run)] or [np.zeros(0)])
    if np.any(times > 0):
        axes[1].set_yscale("log")
    axes[1].set_ylabel("compute time [ms]")
    axes[1].set_xlabel("step k")
    axes[1].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(True, alpha=0.3, which="both")
    fig.suptitle(_title(run, "Solver: iterations and compute time"), fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.09, hspace=0.08)
    return fig


def _fleet_latency(ax, run: RunLog, data: dict, allv: np.ndarray, bins: np.ndarray) -> None:
    p50, p99 = np.percentile(allv, [50, 99])
    ax.hist(allv, bins=bins, color=ROBOT_COLOURS[0], alpha=0.75,
            label=f"{len(data)} robots: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max "
            f"{allv.max():.2f} ms (n = {allv.size})")  # fmt: skip
    ax.axvline(p50, color=ROBOT_COLOURS[0], lw=1.0, ls="--")
    ax.axvline(p99, color=ROBOT_COLOURS[0], lw=1.0, ls=":")
    p99s = {r: float(np.percentile(v[np.isfinite(v)], 99)) for r, v in data.items()
            if np.isfinite(v).any()}  # fmt: skip
    if p99s:
        r = max(p99s, key=p99s.get)
        ks, ms = run.robots[r].loop_latency_by_step()
        j = int(np.argmax(ms))
        ax.axvline(p99s[r], color="#d62728", lw=1.0, ls=":",
                   label=f"worst robot {r}: p99 {p99s[r]:.2f} ms, max {ms[j]:.2f} ms "
                   f"(step {int(ks[j])})")  # fmt: skip


def fig_latency(run: RunLog):
    """Histogram of the loop latency (state published → command at the recorder) [ms]."""
    fig = _new_figure((9.5, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    pen = _Pens(run)
    data = {r: run.robots[r].loop_latency_ms() for r in pen.robots}
    allv = np.concatenate([v for v in data.values() if v.size] or [np.zeros(0)])
    allv = allv[np.isfinite(allv) & (allv > 0)]
    if allv.size == 0:
        return _no_data(fig, "no state → command pairs in this recording")
    bins = np.geomspace(max(allv.min() * 0.9, 1e-3), allv.max() * 1.1, 50)
    if pen.fleet:  # one histogram of the whole fleet, and the robot with the worst p99
        _fleet_latency(ax, run, data, allv, bins)
        data = {}
    for r, v in data.items():
        v = v[np.isfinite(v) & (v > 0)]
        if not v.size:
            continue
        c = _colour(run, r)
        p50, p99 = np.percentile(v, [50, 99])
        ax.hist(v, bins=bins, color=c, alpha=0.55 if len(data) > 1 else 0.8,
                label=f"{_label(run, r)}: p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
                f"max {v.max():.2f} ms (n = {v.size})")  # fmt: skip
        ax.axvline(p50, color=c, lw=1.0, ls="--")
        ax.axvline(p99, color=c, lw=1.0, ls=":")
        ks, ms = run.robots[r].loop_latency_by_step()
        if ms.size:
            j = int(np.argmax(ms))
            ax.annotate(f"max: step {int(ks[j])}", (ms[j], 1.0), xytext=(0, 28),
                        textcoords="offset points", ha="center", fontsize=8, color=c,
                        arrowprops={"arrowstyle": "->", "color": c, "lw": 0.8})  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("state published → command recorded [ms] (log scale; dashed p50, dotted p99)")
    ax.set_ylabel("steps")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(_title(run, "Loop latency"), fontsize=10)
    fig.tight_layout()
    return fig


#: (file stem, section title, figure function, caption)
FIGURES = (
    ("trajectory", "Trajectory", fig_trajectory,
     "Measured pose of each robot (from the state messages) and the reference path."),
    ("errors", "Tracking errors", fig_errors,
     "Errors the controller computed, against the distance travelled along the reference; "
     "the bounds of the state set E are drawn, or written when far off scale."),
    ("tracks", "Track commands", fig_tracks,
     "Set-points requested by the controller and applied by the plant (clipped to ±v_max; "
     "zero in a safe stop, shaded where no command arrived in time); the dashed line is the "
     "reference track velocity without slip, so the gap above it is the slip compensation."),
    ("slip", "Slip", fig_slip, "Slip of both tracks as measured by the plant."),
    ("tube", "Tube size", fig_tube,
     "Support of the tube R_N (from Diagnostics.tube_support) and the tightening of the input "
     "set: how much of E and U the robust constraints hold back, per step."),
    ("sets", "Tightened sets", fig_sets,
     "Ẽ_N = E ⊖ R_N and Ũ at a representative step, with every recorded error and input."),
    ("solver", "Solver", fig_solver, "QP iterations and compute time per step."),
    ("latency", "Loop latency", fig_latency,
     "Time from the plant publishing a state to the recorder receiving the command answering it "
     "(both clocks of this host)."),
)  # fmt: skip


def render_figures(run: RunLog, design=None) -> list[tuple[str, str, str, bytes]]:
    """Every figure as ``(stem, title, caption, PNG bytes)``, as the run's kind draws them
    (:meth:`~tubempc.loop.spec.RunSpec.figures`; ``design``: the run's artefact, if at hand).
    A recording that does not say what it ran gets the robot's figures, each one that cannot
    be drawn replaced by a note."""
    if run.spec is not None:
        return run.spec.figures(run, design)
    return robot_figures(run)


def robot_figures(run: RunLog) -> list[tuple[str, str, str, bytes]]:
    """The robot's figures (:data:`FIGURES`). A figure that cannot be drawn from this
    recording is replaced by a note (it must not cost the rest of the report)."""
    out = []
    for stem, title, func, caption in FIGURES:
        try:
            png = _png(func(run))
        except Exception as e:  # noqa: BLE001 - one bad figure must not lose the report
            note = f"{title}: not drawn ({type(e).__name__}: {e})"[:300]
            png = _png(_no_data(_new_figure((9.5, 2.0)), note))
        out.append((stem, title, caption, png))
    return out


SYSTEM_FIGURES = {
    "states": ("States", "Each state's deviation from the reference, against the bounds of X."),
    "inputs": ("Inputs", "The inputs the plant applied, against the bounds of U."),
    "parameters": ("Parameters", "The scheduling parameters the plant measured, in their box."),
    "tube": ("Tube", "What the tube takes from each bound of X at the horizon's end (26)."),
    "sets": ("Sets", "X, the tightened X, Ω, the feasible set of the nominal MPC at step 0 and "
             "the states of the run (for more than two states: projected on pairs of them)."),
}


def system_figures(run: RunLog, design=None) -> list[tuple[str, str, str, bytes]]:
    """The figures of a system's recording (of its first agent, from the plant's record):
    the same as ``simulate --system --out``; ``design`` for the sets figure (default: the
    system's design, from the cache or computed)."""
    agents = sorted(run.robots, key=robot_order)
    if not agents:
        return [("states", "States", "", _png(_no_data(_new_figure((9.5, 2.0)), "no agent")))]
    if design is None:
        design, _ = cached_design(run.system.design_problem())
    captions = dict(SYSTEM_FIGURES)
    if run.system.x_ref is None:  # no reference: the states themselves, not deviations
        captions["states"] = ("States", "Each state against the bounds of X.")
    with tempfile.TemporaryDirectory() as tmp:
        paths = plot_system_run(run.system_run(agents[0]), design, tmp)
        return [(p.stem, *captions.get(p.stem, (p.stem, "")), p.read_bytes()) for p in paths]


def figures(run: RunLog, out_dir, design=None) -> list[Path]:
    """Write the report's figures as ``report_<name>.png`` in ``out_dir``; return the paths
    (``design``: a system's design, for its sets figure)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    made = render_figures(run, design)
    for stem, _t, _c, png in made:
        p = out / f"report_{stem}.png"
        p.write_bytes(png)
        paths.append(p)
    return paths


# ---------------------------------------------------------------------------------------------
# tables


def _f(x, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def _steps_text(steps, limit: int = 12) -> str:
    steps = list(steps)
    if not steps:
        return "none"
    text = ", ".join(str(s) for s in steps[:limit])
    return f"{len(steps)}: {text}{', …' if len(steps) > limit else ''}"


def _by_robot(head: list[str], rows: list[list[str]]) -> tuple[list[str], list[list[str]]]:
    """A table of robots as columns turned into one row per robot (for a fleet: a hundred
    columns would not fit a page)."""
    return ["robot", *(r[0] for r in rows)], [
        [robot, *(r[i + 1] for r in rows)] for i, robot in enumerate(head[1:])
    ]


def _fleet_table(head: list[str], rows: list[list[str]]):
    return _by_robot(head, rows) if len(head) - 1 > len(ROBOT_COLOURS) else (head, rows)


def _metric_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    met = summary.get("metrics")
    if not met:
        return [], []
    robots = met["robots"] if "robots" in met else {next(iter(summary["per_robot"]), "r0"): met}
    if not robots:
        return [], []
    robots = {r: robots[r] for r in sorted(robots, key=robot_order)}
    head = ["metric", *robots]

    kind = (summary.get("run") or {}).get("kind")
    rows_of = kinds.named(kind).metric_rows if kind else RunSpec.metric_rows
    per = {r: dict(rows_of(mm)) for r, mm in robots.items()}
    labels = [label for label, _ in rows_of(next(iter(robots.values())))]
    return head, [[label, *[p.get(label, "–") for p in per.values()]] for label in labels]


def _pct(d: dict, digits: int = 3) -> str:
    if not d.get("n"):
        return "–"
    return f"{d['p50']:.{digits}f} / {d['p99']:.{digits}f} / {d['max']:.{digits}f}"


def _robot_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    per = {r: summary["per_robot"][r] for r in sorted(summary["per_robot"], key=robot_order)}
    head = ["", *per]

    def row(name, get):
        return [name, *[get(p) for p in per.values()]]

    rows = [
        row("states / commands / diagnostics",
            lambda p: f"{p['states']} / {p['commands']} / {p['diagnostics']}"),
        row("loop latency p50 / p99 / max [ms]", lambda p: _pct(p["loop_latency_ms"], 2)),
        row("controller step p50 / p99 / max [ms]", lambda p: _pct(p["compute_time_ms"]["step"])),
        row("QP solve p50 / p99 / max [ms]", lambda p: _pct(p["compute_time_ms"]["qp"])),
        row("tube update p50 / p99 / max [ms]", lambda p: _pct(p["compute_time_ms"]["tube"])),
        row("QP iterations p50 / p99 / max", lambda p: _pct(p["qp_iterations"], 0)),
        row("sequence gaps state / cmd / diag",
            lambda p: "{state} / {cmd} / {diag}".format(**p["seq_gaps"])),
        row("infeasible steps", lambda p: _steps_text(p["infeasible_steps"])),
        row("fallback steps", lambda p: _steps_text(
            f"{k} ({v})" for k, v in p["fallback_steps"].items())),
        row("steps without a command", lambda p: _steps_text(p["unanswered_steps"])),
        row("duplicate commands", lambda p: str(p["duplicate_commands"])),
        row("commands not applied by the plant", lambda p: "{} {}".format(
            p.get("commands_not_applied", 0),
            _steps_text(p.get("not_applied_steps", [])) if p.get("not_applied_steps") else "")),
    ]  # fmt: skip
    return head, rows


def _signature_text(sig: dict | None) -> str:
    if not sig:
        return "–"
    return sig["text"].upper() if sig["status"] == "tampered" else sig["text"]


def _recording_rows(summary: dict) -> list[list[str]]:
    rec = summary["recording"]
    cov = summary.get("coverage") or {}
    rows = [
        ["file", rec["path"]],
        ["file complete", "yes" if rec["complete"] else "NO"],
        ["the whole run", ("yes: " if cov.get("vouches") else "NO, ") + cov.get("text", "–")],
        ["signature", _signature_text(rec.get("signature"))],
        ["self-consistent",
         ((summary.get("integrity") or {}).get("agreement") or {}).get("text", "–")],
        ["messages read", str(rec["messages"])
         + (f" of {rec['expected_messages']}" if rec["expected_messages"] is not None else "")],
        ["time span read [s]", _f(rec["duration_s"], 3)],
        ["bytes read / file size", f"{rec['good_bytes']} / {rec['file_bytes']}"],
        ["writer", rec["writer"]],
    ]  # fmt: skip
    if not rec["complete"]:
        rows.append(["stopped by", rec["error"] or "–"])
        rows.append(["lost", _loss_text(rec)])
    if rec["invalid"] or rec["decode_errors"] or rec["orphans"]:
        rows.append([
            "invalid / undecodable / orphan",
            f"{rec['invalid']} / {rec['decode_errors']} / {rec['orphans']}",
        ])  # fmt: skip
    return rows


def _loss_text(rec: dict) -> str:
    text = f"{rec['trailing_bytes']} bytes after the last complete chunk are unreadable"
    if rec.get("loss_bound_s") is not None:
        text += f"; at most the last {rec['loss_bound_s']:g} s of messages (the flush interval)"
    return text


def _run_rows(summary: dict) -> list[list[str]]:
    run = summary["run"]
    ev = summary["events"]
    return [
        [run.get("noun") or "scenario", str(run.get("name") or "unknown (no run info)")],
        ["controller / horizon", f"{run['controller']} / N = {run['horizon']}"],
        ["clock", str(run["clock"] or "–")],
        ["robots", ", ".join(run["robots"]) or "–"],
        ["design hash", (run["design_hash"] or "–")[:16]],
        ["restarts / services died", f"{ev['restarts']} / {ev['services_died']}"],
        ["safe stops / errors / peers lost",
         f"{ev['safe_stops']} / {ev['errors']} / {ev['peers_lost']}"],
    ]  # fmt: skip


def _plain_table(head: list[str], rows: list[list[str]], text_cols: tuple = ()) -> str:
    """Columns aligned right (numbers), except the first and ``text_cols``; a table without a
    header is a key / value list, aligned left."""
    allrows = ([head] if head else []) + rows
    widths = [max(len(r[i]) for r in allrows) for i in range(len(allrows[0]))]
    left = set(text_cols) | {0} | (set(range(len(widths))) if not head else set())
    lines = []
    for n, r in enumerate(allrows):
        lines.append("  ".join(c.ljust(w) if i in left else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths))).rstrip())  # fmt: skip
        if head and n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def text_report(summary: dict) -> str:
    """The human-readable tables of ``tubempc analyze`` (from :meth:`RunLog.summary`)."""
    parts = ["Recording", _plain_table([], _recording_rows(summary)), "", "Run",
             _plain_table([], _run_rows(summary))]  # fmt: skip
    head, rows = _fleet_table(*_metric_rows(summary))
    if rows:
        parts += ["", "Metrics (as simulate --json)", _plain_table(head, rows)]
    else:
        parts += ["", "Metrics: not available (the recording has no run info, so no scenario)"]
    if summary["per_robot"]:
        head, rows = _fleet_table(*_robot_rows(summary))
        parts += ["", "Loop, compute time and steps",
                  _plain_table(head, rows, text_cols=tuple(range(len(head))))]  # fmt: skip
    integrity = summary.get("integrity") or {}
    warnings = []
    for topic, n in (integrity.get("multiple_publishers") or {}).items():
        warnings.append(f"WARNING: {topic}: messages from {n} publishers at once (one expected)")
    if integrity.get("run_info_conflicts"):
        warnings.append(f"WARNING: {integrity['run_info_conflicts']} run info(s) other than the "
                        "verified one (the run's states carry its nonce): not used")  # fmt: skip
    agreement = integrity.get("agreement") or {}
    if agreement.get("agrees") is False:
        warnings.append("WARNING: the controller's errors and the plant's states disagree ("
                        f"{agreement['text']}): the record was changed after the fact")
    if warnings:
        parts += ["", "Integrity", *warnings]
    chans = summary["channels"]
    if chans:
        parts += [
            "",
            "Messages per channel",
            _plain_table(["channel", "messages"], [[k, str(v)] for k, v in chans.items()]),
        ]
    notable = [e for e in summary["events"]["list"] if e["kind"] not in ("started", "stopped")]
    if notable:
        parts += [
            "",
            "Events (other than started / stopped)",
            _plain_table(
                ["t [s]", "service", "kind", "text"],
                [[f"{e['t_s']:.3f}", e["service"], e["kind"], e["text"][:80]] for e in notable],
                text_cols=(1, 2, 3),
            ),
        ]
    return "\n".join(parts)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# HTML

_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;color:#222;margin:0;
background:#f6f7f9}
main{max-width:1180px;margin:0 auto;padding:18px 28px 40px;background:#fff}
h1{font-size:1.45em;margin:.3em 0 .1em}h2{font-size:1.15em;margin:1.5em 0 .4em;
border-bottom:1px solid #ddd;padding-bottom:.2em}
.sub{color:#555;margin:0 0 .8em}
.warn{background:#fff4e5;border:1px solid #f0a040;padding:.6em .9em;border-radius:4px;margin:.8em 0}
.ok{background:#eef7ee;border:1px solid #7fbf7f;padding:.6em .9em;border-radius:4px;margin:.8em 0}
table{border-collapse:collapse;font-size:.88em;margin:.3em 0 .8em}
th,td{border:1px solid #ddd;padding:3px 9px;text-align:right;vertical-align:top}
th{background:#f0f2f5}td:first-child,th:first-child{text-align:left}
td.txt,th.txt{text-align:left;max-width:640px;word-break:break-word}
.grid{display:flex;flex-wrap:wrap;gap:0 34px;align-items:flex-start}
figure{margin:.4em 0 1.2em}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.86em;color:#555;max-width:900px}
nav a{margin-right:.9em;font-size:.9em}
code{background:#f0f2f5;padding:0 3px}
footer{color:#777;font-size:.8em;margin-top:2em}
"""


def _html_table(head: list[str], rows: list[list[str]], text_cols: tuple = ()) -> str:
    e = html.escape
    out = ["<table>"]
    if head:
        ths = []
        for i, h in enumerate(head):
            cls = ' class="txt"' if i in text_cols else ""
            ths.append(f"<th{cls}>{e(h)}</th>")
        out.append("<tr>" + "".join(ths) + "</tr>")
    for r in rows:
        cells = []
        for i, c in enumerate(r):
            cls = ' class="txt"' if i in text_cols else ""
            cells.append(f"<td{cls}>{e(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def render_html(run: RunLog, summary: dict | None = None) -> str:
    """The report as one self-contained HTML document (figures as base64 PNG, inline CSS)."""
    summary = summary if summary is not None else run.summary()
    e = html.escape
    rec, info = summary["recording"], summary["run"]
    name = info.get("name") or "unknown"
    noun = info.get("noun") or "scenario"
    created = run.report.metadata.get("tubempc.recording", {}).get("created_ns", "")
    when = ""
    if created.isdigit():
        when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(int(created) / 1e9))
    n_agents = len(summary["per_robot"])
    agents = run.spec.agents_text(n_agents) if run.described else f"{n_agents} agent(s)"
    body = [
        f"<h1>Run report — {e(noun)} '{e(name)}', {e(info['controller'])}"
        f"{', N = ' + str(info['horizon']) if info['horizon'] else ''}</h1>",
        f'<p class="sub">{e(Path(rec["path"]).name)} · {e(agents)} · '
        f"clock {e(str(info['clock'] or '–'))} · {rec['duration_s']:.1f} s recorded"
        f"{' · ' + when if when else ''}</p>",
    ]
    cov = summary.get("coverage") or {}
    if rec["complete"] and cov.get("vouches"):
        body.append(f'<div class="ok">Recording complete: {rec["messages"]} messages, every '
                    f"chunk intact; {e(cov['text'])}.</div>")  # fmt: skip
    elif rec["complete"]:
        body.append(f'<div class="warn"><b>The record does not hold the whole run.</b> The '
                    f"file is intact ({rec['messages']} messages), but it is "
                    f"{e(cov.get('text', 'incomplete'))}: the metrics are those of the steps "
                    "recorded.</div>")  # fmt: skip
    else:
        body.append(
            f'<div class="warn"><b>Incomplete recording.</b> Read {rec["messages"]} messages '
            f"({rec['duration_s']:.2f} s) up to the last complete chunk. {e(_loss_text(rec))}. "
            f"Stopped by: {e(rec['error'] or '–')}.</div>"
        )
    agreement = (summary.get("integrity") or {}).get("agreement") or {}
    if agreement.get("agrees") is False:
        body.append('<div class="warn"><b>The controller\'s errors and the plant\'s states '
                    f"disagree</b> ({e(agreement['text'])}): the same numbers in any run, so "
                    "states or commands were changed after they were recorded.</div>")
    sig = rec.get("signature") or {}
    if sig.get("status") == "tampered":
        body.append(f'<div class="warn"><b>The recording was changed after it was written.</b> '
                    f"Its signature does not verify: {e(sig['text'])}. Nothing in this report "
                    "can be trusted past that record.</div>")  # fmt: skip
    if summary.get("metrics") is None:
        body.append('<div class="warn">No run info in this recording: the scenario, hence the '
                    "metrics, reference and bounds, are unknown.</div>")  # fmt: skip
    figs = render_figures(run)
    nav = ['<a href="#summary">Summary</a>'] + [f'<a href="#fig-{s}">{e(t)}</a>'
                                                for s, t, _c, _p in figs]  # fmt: skip
    nav += ['<a href="#loop">Loop and compute</a>', '<a href="#messages">Messages</a>',
            '<a href="#events">Events</a>', '<a href="#recording">Recording</a>']  # fmt: skip
    body.append("<nav>" + "".join(nav) + "</nav>")
    body.append('<h2 id="summary">Summary</h2><div class="grid">')
    head, rows = _fleet_table(*_metric_rows(summary))
    if rows:
        body.append("<div><h3>Metrics</h3>" + _html_table(head, rows) + "</div>")
    body.append("<div><h3>Run</h3>" + _html_table([], _run_rows(summary)) + "</div></div>")
    for stem, title, caption, png in figs:
        data = base64.b64encode(png).decode("ascii")
        body.append(
            f'<h2 id="fig-{stem}">{e(title)}</h2><figure><img alt="{e(title)}" '
            f'src="data:image/png;base64,{data}"><figcaption>{e(caption)}</figcaption></figure>'
        )
    body.append('<h2 id="loop">Loop, compute time and steps</h2>')
    if summary["per_robot"]:
        head, rows = _fleet_table(*_robot_rows(summary))
        body.append(_html_table(head, rows, text_cols=tuple(range(1, len(head)))))
    body.append('<h2 id="messages">Messages per channel</h2>')
    body.append(_html_table(["channel", "messages"],
                            [[k, str(v)] for k, v in summary["channels"].items()]))  # fmt: skip
    body.append('<h2 id="events">Events</h2>')
    ev = summary["events"]["list"]
    body.append(
        _html_table(["t [s]", "service", "kind", "text"],
                    [[f"{x['t_s']:.3f}", x["service"], x["kind"], x["text"][:400]] for x in ev],
                    text_cols=(3,))
        if ev else "<p>No events recorded.</p>"
    )  # fmt: skip
    body.append('<h2 id="recording">Recording</h2>')
    body.append(_html_table([], _recording_rows(summary), text_cols=(1,)))
    body.append(
        "<footer>Generated by <code>tubempc report</code>. Loop latency: the plant's publication "
        "stamp of a state to the recorder's receive time of its command.</footer>"
    )
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>tubempc report — {e(name)}</title><style>{_CSS}</style></head>"
        "<body><main>\n" + "\n".join(body) + "\n</main></body></html>\n"
    )


def write_report(run: RunLog, path, summary: dict | None = None) -> Path:
    """Write :func:`render_html` to ``path`` (directories created); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_html(run, summary), encoding="utf-8")
    return path
