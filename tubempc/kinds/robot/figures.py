"""The robot's figures of a recorded run (:class:`~tubempc.analysis.load.RunLog`), what
:meth:`~tubempc.kinds.robot.RobotSpec.figures` draws for the report: the path against the
reference, the errors against the travelled distance with the bounds of E, the requested and
applied track set-points with ``±v_max``, the measured slip, the tube size over time (support
of ``R_N`` per axis, from ``Diagnostics.tube_support``, and the tightening of the input set
``U ⊖ K R_{N-1}``), the tightened sets ``Ẽ_N = E ⊖ R_N`` (box projections) and ``Ũ``
(polygon) at a representative step, the QP iterations and compute times, and the histogram
of the loop latency (state published → command recorded). One function each, taking the run
and returning a matplotlib ``Figure``.

Matplotlib is imported inside the functions and draws on its ``Agg`` canvas (never
``pyplot``), so this module imports without it and nothing needs a display.
"""

from __future__ import annotations

import numpy as np

from ...analysis.drawing import (
    COLOURS,
    draw_box,
    draw_polygon,
    new_figure,
    note,
    png_bytes,
    representative_step,
)
from ...analysis.load import RunLog
from ...robot.inputs import input_set_normals, input_set_offsets
from ...wire.keys import robot_order
from . import recording

__all__ = ["FIGURES", "robot_figures"]

DPI = 110
#: one colour per robot, the same in every figure (the first is the online MPC's blue)
ROBOT_COLOURS = COLOURS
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


def _title(run: RunLog, what: str) -> str:
    name = run.spec.name if run.spec is not None else "unknown run"
    n = f", N = {run.horizon}" if run.horizon else ""
    return f"{what} — '{name}', {run.controller}{n}"


def _robots(run: RunLog) -> list[str]:
    """The robots with data, in natural order."""
    return [r for r in sorted(run.robots, key=robot_order)
            if len(run.robots[r].k) or len(run.robots[r].states)]  # fmt: skip


def _tube_robots(run: RunLog) -> list[str]:
    return [r for r in _robots(run) if run.robots[r].diag_field("tightened_x_b").shape[1] >= 6]


# ---------------------------------------------------------------------------------------------
# figures


def fig_trajectory(run: RunLog):
    """Measured path(s) (x, y) against the reference, equal axes, start and end marked."""
    fig = _new_figure((7.5, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    ref = recording.reference(run)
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
            ax.plot(recording.distance_m(run, r), y, **pen(r))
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
    ref = recording.reference(run)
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
        return note(fig, "no tube diagnostics in this recording (not a tube MPC?)")
    axes = fig.subplots(4, 1, sharex=True)
    names = ("e_x [m]", "e_y [m]", "e_θ [deg]")
    scale = (1.0, 1.0, _DEG)
    ref = recording.reference(run)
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
        return note(fig, "no tightened sets in this recording (no tube MPC or no run info)")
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
    U_b = _input_offsets(run, r, k, recording.reference(run))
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
        return note(fig, "no state → command pairs in this recording")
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


def robot_figures(run: RunLog) -> list[tuple[str, str, str, bytes]]:
    """The robot's figures (:data:`FIGURES`). A figure that cannot be drawn from this
    recording is replaced by a note (it must not cost the rest of the report)."""
    out = []
    for stem, title, func, caption in FIGURES:
        try:
            png = _png(func(run))
        except Exception as e:  # noqa: BLE001 - one bad figure must not lose the report
            note = f"{title}: not drawn ({type(e).__name__}: {e})"[:300]
            png = _png(note(_new_figure((9.5, 2.0)), note))
        out.append((stem, title, caption, png))
    return out
