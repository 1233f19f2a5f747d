"""The robot's figures: one set, over one run view. Each run is a
:class:`~tubempc.sim.SimResult` — what an in-process run returns, and what a recording gives
of each of its robots (:func:`tubempc.kinds.robot.recording.robot_run`) — so the report of a
recording (:meth:`~tubempc.kinds.robot.RobotSpec.figures`), ``simulate --out``, ``compare``
and the studies (their files: :mod:`tubempc.kinds.robot.paper_figures`) draw the same
functions:

- :func:`fig_trajectory` — the path against the reference, the slip of both tracks (the
  paper's figures 2 and 6);
- :func:`fig_errors` — ``e_x``, ``e_y``, ``e_θ`` against the travelled distance, with E
  (figures 3 and 7);
- :func:`fig_tracks` — the requested track set-points (and the applied ones where they
  differ) with ``±v_max`` (figures 4 and 8);
- :func:`fig_tube` — the tube's size over time: the support of ``R_N`` per axis (E's offsets
  minus those of ``Ẽ_N``) and the tightening of the input set;
- :func:`fig_sets` — ``Ẽ_N = E ⊖ R_N`` and ``Ũ`` at the median-volume step, with a zoom on a
  corner (figures 5 and 9);
- :func:`fig_solver` — QP iterations and compute times;
- :func:`fig_latency` — a recording's own: the loop latency over the network.

Runs are keyed by what tells them apart: controller names in a comparison (each in the
paper's colour), robot names in a fleet (a colour each up to ``len(COLOURS)``, beyond that
every robot thin and grey and the one that tracked worst in colour, on top: a legend of a
hundred robots would be longer than the figure). What the figures know beside the runs (E,
``v_max``, the track width, the whole reference) is a :class:`Frame`.

Each function returns a matplotlib ``Figure`` on the ``Agg`` canvas (never ``pyplot``);
matplotlib is imported when a figure is drawn, so this module imports without it.
"""

from __future__ import annotations

from dataclasses import dataclass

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
from .recording import UNKNOWN_RUN
from .run import SimResult

__all__ = [
    "STYLE",
    "Frame",
    "Pens",
    "RUN_FIGURES",
    "FIGURES",
    "fig_trajectory",
    "fig_errors",
    "fig_tracks",
    "fig_tube",
    "fig_sets",
    "fig_solver",
    "fig_latency",
    "input_offsets",
    "recorded_runs",
    "robot_figures",
]

DPI = 110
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
ROBOT_COLOURS = COLOURS
_REF = {"color": "k", "ls": "--", "lw": 1.1, "label": "reference"}
_LIMIT = {"color": "#d62728", "ls": ":", "lw": 1.1}
_TRACK_COLOURS = ("#d62728", "#9467bd")
_GREY = "0.62"
_DEG = 180.0 / np.pi
_AXES = ("e_x", "e_y", "e_θ")


@dataclass(frozen=True)
class Frame:
    """What the figures know of the runs beside their arrays: E's half-widths, the track
    bound ``v_max``, the track width ``b``, the period ``Ts`` and the whole reference (a
    :class:`~tubempc.robot.trajectories.Reference`); ``None`` where unknown (a figure then
    draws without it, or says what it lacks)."""

    E_half: np.ndarray | None = None
    v_max: float | None = None
    b: float | None = None
    Ts: float | None = None
    reference: object | None = None

    @classmethod
    def of(cls, scenario, reference=None) -> Frame:
        """The frame of a :class:`~tubempc.scenario.Scenario` (``None``: nothing known)."""
        if scenario is None:
            return cls(reference=reference)
        r = scenario.robot
        return cls(np.asarray(scenario.E_half, float), float(r.v_track_max), float(r.b),
                   float(r.Ts), reference)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# helpers


def _new_figure(figsize):
    return new_figure(figsize, DPI)


def _finite_max(y, initial: float = 0.0) -> float:
    y = np.asarray(y, float)
    return float(np.max(np.abs(y[np.isfinite(y)]), initial=initial))


def _check_runs(runs) -> None:
    if not isinstance(runs, dict) or not runs:
        raise ValueError("results must be a non-empty dict {name: SimResult}")


def worst_run(runs: dict, E_half=None) -> str | None:
    """The run whose largest tracking error is the largest share of E's half-widths (of the
    raw error when E is unknown)."""
    scale = 1.0 / np.asarray(E_half, float) if E_half is not None else np.ones(3)

    def peak(name: str) -> float:
        e = np.abs(runs[name].e) * scale
        return _finite_max(e, -1.0) if e.size else -1.0

    return max(runs, key=peak) if runs else None


def _on_top(runs: dict, field: str) -> dict:
    """A suffix per run whose ``field`` equals an earlier run's (within 0.1 %): two curves
    drawn on top of each other, which the legend says."""
    out, seen = {}, []
    for name, r in runs.items():
        y = np.asarray(getattr(r, field), float)
        out[name] = ""
        for other, yo in seen:
            scale = max(_finite_max(yo), 1e-12) if yo.size else 1.0
            if yo.shape == y.shape and _finite_max(y - yo) < 1e-3 * scale:
                out[name] = f" (on top of {_base_label(other)})"
                break
        seen.append((name, y))
    return out


def _base_label(name: str) -> str:
    return STYLE[name]["label"] if name in STYLE else name


class Pens:
    """How each run of a figure is drawn. A comparison of controllers: the paper's colour,
    label and line of each. Up to ``len(ROBOT_COLOURS)`` robots: each in its colour, with its
    name in the legend. A larger fleet: every robot thin and grey under one legend entry, and
    the robot that tracked worst (:func:`worst_run`) in colour, on top."""

    def __init__(self, runs: dict, E_half=None):
        self.runs = runs
        self.names = list(runs)
        self.compared = all(n in STYLE for n in self.names)
        self.fleet = not self.compared and len(self.names) > len(ROBOT_COLOURS)
        self.worst = worst_run(runs, E_half) if self.fleet else None
        self._grey = next((n for n in self.names if n != self.worst), None)
        self._same: dict = {}

    def shown(self, name: str) -> bool:
        """Are the run's secondary curves drawn (means, applied set-points, ...)?"""
        return not self.fleet or name == self.worst

    def label(self, name: str, what: str = "") -> str:
        return f"{_base_label(name)} {what}".strip()

    def colour(self, name: str) -> str:
        if self.compared:
            return STYLE[name]["color"]
        if self.fleet:
            return ROBOT_COLOURS[0] if name == self.worst else _GREY
        return ROBOT_COLOURS[self.names.index(name) % len(ROBOT_COLOURS)]

    def __call__(self, name: str, what: str = "", lw: float = 1.5, same: str = "") -> dict:
        """``color``, ``lw``, ``label`` (and ``ls``, ``alpha``, ``zorder``) of one run's curve;
        ``same``: the field whose equal curves the legend names."""
        suffix = ""
        if same and len(self.names) > 1 and not self.fleet:
            if same not in self._same:
                self._same[same] = _on_top(self.runs, same)
            suffix = self._same[same][name]
        if self.compared:  # the paper's line, as much thinner as a secondary curve asks
            return {"color": self.colour(name), "label": self.label(name, what) + suffix,
                    **_LINE[name], "lw": _LINE[name]["lw"] * lw / 1.5}  # fmt: skip
        if not self.fleet:
            return {"color": self.colour(name), "lw": lw, "label": self.label(name, what) + suffix}
        if name == self.worst:
            return {"color": ROBOT_COLOURS[0], "lw": lw, "zorder": 5,
                    "label": f"{name} {what} (largest error)".replace("  ", " ")}  # fmt: skip
        label = None
        if name == self._grey:
            label = f"other robots ({len(self.names) - 1}) {what}".strip()
        return {"color": _GREY, "lw": min(lw, 0.7), "alpha": 0.55, "zorder": 1, "label": label}

    def mark(self, name: str, text: str, total: int, labelled: set) -> str | None:
        """Legend label of a marker (a fallback, a missed step...) the first time it is drawn
        in an axes (``labelled``: what that axes already has): per run with its ``total``,
        or for a fleet once, with the fleet's ``total``."""
        key = text if self.fleet else (name, text)
        if key in labelled:
            return None
        labelled.add(key)
        if self.fleet:
            return f"{text} ({total} robot-steps)"
        return f"{self.label(name)}: {text} ({total})"


def _title(runs: dict, what: str) -> str:
    first = next(iter(runs.values()))
    where = f"scenario '{first.scenario}'" if first.scenario != UNKNOWN_RUN else UNKNOWN_RUN
    controllers = sorted({r.controller for r in runs.values()})
    who = f", {controllers[0]}" if len(controllers) == 1 and controllers[0] not in runs else ""
    horizons = sorted({r.horizon for r in runs.values() if r.controller != "lf" and r.horizon})
    n = f", N = {', '.join(map(str, horizons))}" if horizons else ""
    return f"{what} — {where}{who}{n}"


def _steps(r: SimResult) -> np.ndarray:
    """The step of each row (its time over the period; the row's index when unknown)."""
    if r.Ts and np.isfinite(r.Ts) and np.isfinite(r.t).all():
        return np.rint(r.t / r.Ts).astype(int)
    return np.arange(len(r.t))


def _has_tube(r: SimResult) -> bool:
    b = r.tightened_x_b
    return b.ndim == 2 and b.shape[1] >= 6 and bool(np.isfinite(b).any())


def input_offsets(r: SimResult, frame: Frame, i: int) -> np.ndarray | None:
    """Offsets (4,) of ``U_{k+N-1}`` as the controller built it at row ``i`` (step ``k``):
    the reference at ``k+N-1``, the slip measured at ``k`` (rows
    ``input_set_normals(b)[:4]``); ``None`` when the frame or the run lacks what it needs."""
    if frame.b is None or frame.v_max is None or frame.E_half is None or not len(r.v_ref):
        return None
    ref = frame.reference
    if ref is not None:  # the whole reference: its samples beyond the run's last step too
        j = min(int(_steps(r)[i]) + max(r.horizon, 1) - 1, len(ref.v_r) - 1)
        v = np.array([ref.v_r[j], ref.v_l[j]])
    else:
        v = r.v_ref[min(i + max(r.horizon, 1) - 1, len(r.v_ref) - 1)]
    slip = r.slip_measured[i]
    if not (np.isfinite(v).all() and np.isfinite(slip).all()):
        return None
    off = input_set_offsets(v[0], v[1], np.clip(slip, 0.0, 0.9), frame.b, frame.v_max,
                            float(frame.E_half[2]))  # fmt: skip
    return np.minimum(off[:4], off[4:])


# ---------------------------------------------------------------------------------------------
# figures


def fig_trajectory(runs: dict, frame: Frame = Frame()):
    """The path(s) (x, y) against the reference, equal axes, start and end marked; beside
    it the slip of both tracks: the true slip (lines) and its measurement (dots) when every
    run had the same (a comparison on one seed), else each run's measured slip."""
    _check_runs(runs)
    fig = _new_figure((11.0, 5.6))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.35, 1.0), hspace=0.35, wspace=0.22)
    ax = fig.add_subplot(gs[:, 0])
    pen = Pens(runs, frame.E_half)
    first = next(iter(runs.values()))
    ref = frame.reference.pose if frame.reference is not None else first.ref_pose
    ref = ref[np.isfinite(ref).all(axis=1)]
    if len(ref):
        ax.plot(ref[:, 0], ref[:, 1], **_REF, zorder=3)
        ax.plot(*ref[0, :2], "o", ms=8, mfc="w", mec="k", label="start", zorder=4)
        ax.plot(*ref[-1, :2], "s", ms=7, mfc="k", mec="k", label="end", zorder=4)
    for name, r in runs.items():
        what = "measured" if r.source == "recording" else ""
        ax.plot(r.pose[:, 0], r.pose[:, 1], **{"alpha": 0.9, **pen(name, what, 2.2)})
    start = first.pose[0, :2]
    if (first.source != "recording" and len(ref) and not pen.fleet
            and np.linalg.norm(start - ref[0, :2]) > 1e-6):  # fmt: skip
        ax.plot(*start, "^", ms=8, mfc="w", mec="r", label="robot start (off the path)", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("path against the reference", fontsize=10)

    shared = bool(first.slip_true.size) and np.isfinite(first.slip_true).all() and all(
        r.slip_true.shape == first.slip_true.shape and np.array_equal(r.slip_true, first.slip_true)
        for r in runs.values())  # fmt: skip
    for j, side in enumerate(("right", "left")):
        a = fig.add_subplot(gs[j, 1])
        if shared:
            c = _TRACK_COLOURS[j]
            a.plot(first.t, 100 * first.slip_measured[:, j], ".", ms=2.5, color=c, alpha=0.35,
                   label="measured")  # fmt: skip
            a.plot(first.t, 100 * first.slip_true[:, j], "-", lw=1.5, color=c, label="true")
            mean = 100 * float(np.mean(first.slip_true[:, j]))
            a.axhline(mean, color="0.4", lw=0.8, ls=":", label=f"mean {mean:.1f} %")
        else:
            for name, r in runs.items():
                s = 100.0 * r.slip_measured[:, j]
                kw = pen(name, "measured", 0.8)
                kw.pop("ls", None)  # (the format's)
                a.plot(r.t, s, ".-", ms=3 if pen.shown(name) else 0, **kw)
                ok = s[np.isfinite(s)]
                if ok.size and pen.shown(name) and (pen.fleet or len(runs) <= 3):
                    a.axhline(float(ok.mean()), color=pen.colour(name), lw=0.8, ls=":",
                              label=f"mean {float(ok.mean()):.1f} %")  # fmt: skip
        a.set_ylabel(f"slip {side} track [%]")
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right", fontsize=7, ncol=3)
        if j == 1:
            a.set_xlabel("time [s]")
        else:
            a.set_title("slip" if shared else "measured slip (the plant's states)", fontsize=10)
    fig.suptitle(_title(runs, "Trajectory and slip"), fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.9, bottom=0.09)
    return fig


def fig_errors(runs: dict, frame: Frame = Frame()):
    """``e_x``, ``e_y`` [m] and ``e_θ`` [deg] against the travelled distance, with E: a band
    when the errors reach a third of it, else written in the panel (the band would flatten
    the curves)."""
    _check_runs(runs)
    fig = _new_figure((9.5, 6.8))
    axes = fig.subplots(3, 1, sharex=True)
    labels = ("longitudinal e_x [m]", "lateral e_y [m]", "orientation e_θ [deg]")
    scale = (1.0, 1.0, _DEG)
    E = frame.E_half
    pen = Pens(runs, E)
    for i, ax in enumerate(axes):
        peak = 0.0
        for name, r in runs.items():
            y = r.e[:, i] * scale[i]
            peak = max(peak, _finite_max(y))
            ax.plot(r.distance_m, y, **pen(name, lw=1.5, same="e"))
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
    if len(runs) > 1 or pen.compared:
        axes[0].legend(loc="upper left", fontsize=8,
                       ncol=2 if pen.fleet else min(len(runs), 6))  # fmt: skip
    axes[-1].set_xlabel("travelled distance along the reference [m]")
    fig.suptitle(_title(runs, "Tracking errors"), fontsize=10)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.93, bottom=0.08, hspace=0.18)
    return fig


def fig_tracks(runs: dict, frame: Frame = Frame(), t_max: float | None = None):
    """The requested track set-points against time, with ``±v_max``; the applied ones (the
    plant's) where they differ, the steps no command answered (shaded), the requests beyond
    the bound (crosses) and the reference's track velocity without slip (dashed: the gap
    above it is the slip compensation). ``t_max`` [s] shows only the start of the run."""
    _check_runs(runs)
    fig = _new_figure((10.0, 6.2))
    axes = fig.subplots(2, 1, sharex=True)
    v_max = frame.v_max
    pen = Pens(runs, frame.E_half)
    first = next(iter(runs.values()))
    keep = {n: (r.t <= t_max) if t_max is not None else np.ones(r.t.shape, bool)
            for n, r in runs.items()}  # fmt: skip
    missed = {n: r.t[keep[n] & (r.status == "no_command")] for n, r in runs.items()}
    n_missed = sum(len(v) for v in missed.values())
    for j, (ax, side) in enumerate(zip(axes, ("right track V_R", "left track V_L"))):
        labelled: set = set()
        beyond = {n: keep[n] & (np.abs(r.V_req[:, j]) > v_max + 1e-9) if v_max is not None
                  else np.zeros(len(r.t), bool) for n, r in runs.items()}  # fmt: skip
        n_bad = sum(int(b.sum()) for b in beyond.values())
        lo, hi = 0.0, v_max if v_max is not None else 0.0
        for name, r in runs.items():
            tt, V = r.t[keep[name]], r.V_req[keep[name], j]
            ax.step(tt, V, where="post", **pen(name, "requested", 1.6, same="V_req"))
            Va = r.V_applied[keep[name], j]
            if pen.shown(name) and _finite_max(Va - V) > 1e-9:
                ax.step(tt, Va, where="post", color="0.35", lw=0.8, alpha=0.9,
                        label=pen.label(name, "applied (plant)"))  # fmt: skip
            width = r.Ts if r.Ts and np.isfinite(r.Ts) else 1e-3
            for t_miss in missed[name]:
                total = n_missed if pen.fleet else len(missed[name])
                ax.axvspan(t_miss, t_miss + width, color="#d62728", alpha=0.25, lw=0,
                           label=pen.mark(name, "no command", total, labelled))  # fmt: skip
            bad = beyond[name][keep[name]]
            if bad.any():
                total = n_bad if pen.fleet else int(bad.sum())
                ax.plot(tt[bad], V[bad], "x", color=pen.colour(name), ms=6, mew=1.5,
                        label=pen.mark(name, "beyond ±v_max", total, labelled))  # fmt: skip
            ok = V[np.isfinite(V)]
            lo, hi = min(lo, float(np.min(ok, initial=0.0))), max(hi, float(np.max(ok, initial=0)))
        if frame.reference is not None and frame.Ts:
            v = frame.reference.v_r if j == 0 else frame.reference.v_l
            tr = np.arange(len(v)) * frame.Ts
        else:
            v, tr = first.v_ref[:, j], first.t
        shown = tr <= t_max if t_max is not None else np.ones(tr.shape, bool)
        ax.step(tr[shown], v[shown], where="post",
                **{**_REF, "lw": 0.9, "label": "reference (no slip)"})  # fmt: skip
        if v_max is not None:
            ax.axhline(v_max, **_LIMIT, label=f"±v_max = ±{v_max:g} m/s")
            ax.axhspan(v_max, v_max + 100, color="#d62728", alpha=0.06)
            bottom = min(lo, 0.0) - 0.15
            if bottom <= -v_max:
                ax.axhline(-v_max, **_LIMIT)
                ax.axhspan(-v_max - 100, -v_max, color="#d62728", alpha=0.06)
            else:
                ax.text(0.995, 0.03, f"−v_max = −{v_max:g} m/s below the axis", ha="right",
                        va="bottom", transform=ax.transAxes, fontsize=8, color="0.3")  # fmt: skip
            ax.set_ylim(bottom, max(hi, v_max) + 0.15)
        ax.set_ylabel(f"{side} [m/s]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=7, ncol=3)
    axes[1].set_xlabel("time [s]")
    fig.suptitle(_title(runs, "Track set-points"), fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.08, hspace=0.1)
    return fig


def fig_tube(runs: dict, frame: Frame = Frame()):
    """The tube's size over time: the support of ``R_N`` along ``±e_x, ±e_y, ±e_θ`` (E's
    offsets minus those of ``Ẽ_N = E ⊖ R_N``), and the input tightening ``U ⊖ K R_{N-1}``
    (the offsets of ``U_{N-1}`` minus those of ``Ũ``, per constraint)."""
    _check_runs(runs)
    names = [n for n, r in runs.items() if _has_tube(r)]
    fig = _new_figure((9.5, 7.4))
    if not names or frame.E_half is None:
        return note(fig, "no tightened sets in these runs (not a tube MPC, or E unknown)")
    axes = fig.subplots(4, 1, sharex=True)
    units = ("e_x [m]", "e_y [m]", "e_θ [deg]")
    scale = (1.0, 1.0, _DEG)
    h_x = np.concatenate([frame.E_half, frame.E_half])
    pen = Pens(runs, frame.E_half)
    first_shown = next((n for n in names if pen.shown(n)), None)
    for name in names:
        r = runs[name]
        c = pen.colour(name)
        h = h_x - r.tightened_x_b[:, :6]
        for i in range(3):
            up, down = h[:, i] * scale[i], h[:, i + 3] * scale[i]
            if np.allclose(up, down, rtol=1e-9, atol=1e-15, equal_nan=True):
                axes[i].plot(r.t, up, **pen(name, "h_R(±e)", 1.6))
            else:
                axes[i].plot(r.t, up, **pen(name, "h_R(+e)", 1.6))
                axes[i].plot(r.t, down, **{**pen(name, "h_R(−e)", 1.2), "ls": "--"})
        hu = r.tightened_u_b
        if hu.ndim != 2 or hu.shape[1] != 4 or not pen.shown(name):
            continue
        U = [input_offsets(r, frame, i) for i in range(len(r.t))]
        ok = np.array([u is not None for u in U], bool)
        if not ok.any():
            continue
        shrink = np.vstack([u for u in U if u is not None]) - hu[ok]
        tt = r.t[ok]
        first = name == first_shown  # the colour names the run (the panels above have it)
        for q, ls in ((0, "-"), (2, "-.")):
            side = "V_R" if q == 0 else "V_L"
            if np.allclose(shrink[:, q], shrink[:, q + 1], rtol=1e-9, atol=1e-15, equal_nan=True):
                axes[3].plot(tt, shrink[:, q], color=c, lw=1.3, ls=ls,
                             label=f"|{side}| ≤ v_max (both rows)" if first else None)  # fmt: skip
                continue
            axes[3].plot(tt, shrink[:, q], color=c, lw=1.3, ls=ls,
                         label=f"{side} ≥ −v_max" if first else None)  # fmt: skip
            axes[3].plot(tt, shrink[:, q + 1], color=c, lw=0.9, ls=":",
                         label=f"{side} ≤ v_max" if first else None)  # fmt: skip
    for i in range(3):
        axes[i].set_ylabel(f"along {units[i]}", fontsize=9)
        axes[i].grid(True, alpha=0.3)
        axes[i].legend(loc="upper right", fontsize=7)
    axes[0].set_title("support of the tube R_N along each axis (Ẽ_N = E minus it)", fontsize=9)
    axes[3].set_title("input tightening: offsets of U_{N-1} minus those of Ũ, per constraint",
                      fontsize=9)  # fmt: skip
    axes[3].set_ylabel("in u-space", fontsize=9)
    axes[3].grid(True, alpha=0.3)
    if axes[3].get_legend_handles_labels()[0]:
        axes[3].legend(loc="upper right", fontsize=7, ncol=4)
    axes[3].set_xlabel("time [s]")
    fig.suptitle(_title(runs, "Tube size over time"), fontsize=10)
    fig.subplots_adjust(left=0.1, right=0.98, top=0.92, bottom=0.07, hspace=0.3)
    return fig


def _zoom_box(ax, corner: np.ndarray, margin: np.ndarray) -> None:
    """Limit ``ax`` to the neighbourhood of ``corner`` (2,) that shows ``margin`` (2,)."""
    from matplotlib.ticker import MaxNLocator  # (heavy: matplotlib, only when a figure is drawn)

    m = np.maximum(np.abs(np.nan_to_num(margin)), 1e-12)
    ax.xaxis.set_major_locator(MaxNLocator(4))
    ax.yaxis.set_major_locator(MaxNLocator(5))
    ax.set_xlim(corner[0] - 2.5 * m[0], corner[0] + 0.8 * m[0])
    ax.set_ylim(corner[1] - 2.5 * m[1], corner[1] + 0.8 * m[1])


def tube_names(runs: dict, pen: Pens | None = None) -> tuple[list[str], str | None]:
    """The runs a sets figure draws (every tube run; of a fleet — ``pen``'s, the figure's
    :class:`Pens` — the worst, or the first tube run) and the one whose median-volume step it
    shows (the online MPC's in a comparison)."""
    names = [n for n, r in runs.items() if _has_tube(r)]
    if not names:
        return [], None
    if pen is not None and pen.fleet:
        names = [pen.worst if pen.worst in names else names[0]]
    return names, "online" if "online" in names else names[0]


def fig_sets(runs: dict, frame: Frame = Frame()):
    """``Ẽ_N = E ⊖ R_N`` (projections on (e_x, e_y) and (e_x, e_θ)) and ``Ũ`` beside
    ``U_{N-1}`` at the median-volume step of one run (the online MPC's in a comparison, the
    worst robot's in a fleet), every tube run's sets at that step (filled), its smallest and
    largest offsets over the run (dashed, dotted), with the errors and inputs of that run;
    the second row zooms on a corner, where the tightening (a tube's width) becomes
    visible."""
    _check_runs(runs)
    pen = Pens(runs, frame.E_half)
    names, main = tube_names(runs, pen)
    fig = _new_figure((13.0, 8.6))
    if main is None or frame.E_half is None or frame.b is None:
        return note(fig, "no tightened sets in these runs (no tube MPC, or E unknown)")
    R = runs[main]
    E = frame.E_half
    sc3 = np.array([1.0, 1.0, _DEG])
    idx = representative_step(R.tightened_x_b[:, :6])
    k = int(_steps(R)[idx])
    several = len(names) > 1

    def who(name: str) -> str:
        return f"{pen.label(name)}: " if several else ""

    boxes = {}
    for name in names:
        b = runs[name].tightened_x_b[:, :6]
        up, low = b[:, :3], -b[:, 3:]
        row = min(idx, len(b) - 1)
        boxes[name] = (low[row], up[row], np.nanmax(low, axis=0), np.nanmin(up, axis=0),
                       np.nanmin(low, axis=0), np.nanmax(up, axis=0))  # fmt: skip
    inner_hi = boxes[main][3]
    e = R.e[np.isfinite(R.e).all(axis=1)]
    outside = np.any(np.abs(e) > E + 1e-9, axis=1)
    gs = fig.add_gridspec(2, 3, height_ratios=(1.45, 1.0), hspace=0.42, wspace=0.28)
    for col, (i, j) in enumerate(((0, 1), (0, 2))):
        sc = sc3[[i, j]]
        for row in (0, 1):
            ax = fig.add_subplot(gs[row, col])
            draw_box(ax, -E[[i, j]] * sc, E[[i, j]] * sc, fill=False, ec="k", lw=1.6, label="E")
            for name in names:
                c = pen.colour(name)
                lo_k, hi_k, in_lo, in_hi, out_lo, out_hi = boxes[name]
                draw_box(ax, lo_k[[i, j]] * sc, hi_k[[i, j]] * sc, fc=c, alpha=0.2, ec=c, lw=1.4,
                         label=f"{who(name)}Ẽ_N at step {k}")  # fmt: skip
                draw_box(ax, in_lo[[i, j]] * sc, in_hi[[i, j]] * sc, fill=False, ec=c, ls="--",
                         lw=0.9, label=f"{who(name)}smallest / largest Ẽ_N of the run")  # fmt: skip
                draw_box(ax, out_lo[[i, j]] * sc, out_hi[[i, j]] * sc, fill=False, ec=c, ls=":",
                         lw=0.9)  # fmt: skip
            ax.plot(e[~outside, i] * sc[0], e[~outside, j] * sc[1], ".", ms=3, color="0.25",
                    label=f"{who(main)}e_k")  # fmt: skip
            if outside.any():
                ax.plot(e[outside, i] * sc[0], e[outside, j] * sc[1], "x", ms=5,
                        color="#d62728", label=f"e_k outside E ({int(outside.sum())})")  # fmt: skip
            ax.set_xlabel(f"{_AXES[i]} [{'deg' if i == 2 else 'm'}]")
            ax.set_ylabel(f"{_AXES[j]} [{'deg' if j == 2 else 'm'}]")
            ax.grid(True, alpha=0.3)
            if row == 0:
                reach = np.max(np.abs(e[:, [i, j]]), axis=0, initial=0.0) * sc * 1.05
                lim = np.maximum(E[[i, j]] * sc * 1.08, reach)
                ax.set_xlim(-lim[0], lim[0])
                ax.set_ylim(-lim[1], lim[1])
                ax.set_title(f"state set, ({_AXES[i]}, {_AXES[j]}) projection", fontsize=9)
                ax.legend(loc="upper left", fontsize=6.5, framealpha=0.85)
            else:
                corner = E[[i, j]] * sc
                _zoom_box(ax, corner, corner - inner_hi[[i, j]] * sc)
                w = E[[i, j]] - boxes[main][1][[i, j]]
                ax.set_title(f"zoom on the corner: E ⊖ R_N is {w[0] * sc[0]:.3g} / "
                             f"{w[1] * sc[1]:.3g} inside E at step {k}", fontsize=8)  # fmt: skip
    H_u = input_set_normals(frame.b)[:4]
    U_b = input_offsets(R, frame, idx)
    u = R.u[np.isfinite(R.u).all(axis=1)]
    for row in (0, 1):
        ax = fig.add_subplot(gs[row, 2])
        V = Vt = None
        if U_b is not None:
            V = draw_polygon(ax, H_u, U_b, fill=False, ec="k", lw=1.6,
                             label=f"U_{{N-1}} at step {k}")  # fmt: skip
        for name in names:
            hu = runs[name].tightened_u_b
            if hu.ndim == 2 and hu.shape[1] == 4 and idx < len(hu) and np.isfinite(hu[idx]).all():
                c = pen.colour(name)
                Vn = draw_polygon(ax, H_u, hu[idx], fc=c, alpha=0.2, ec=c, lw=1.4,
                                  label=f"{who(name)}Ũ at step {k}")  # fmt: skip
                Vt = Vn if name == main else Vt
        ax.plot(u[:, 0], u[:, 1], ".", ms=3, color="0.25", label=f"{who(main)}u_k")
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
    whose = f"{pen.label(main)}, " if len(runs) > 1 else ""
    fig.suptitle(
        f"{_title(runs, 'Tightened sets Ẽ_N = E ⊖ R_N and Ũ')}\n{whose}step {k}: the "
        "median-volume step of the run",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.06, right=0.99, top=0.91, bottom=0.06)
    return fig


def fig_solver(runs: dict, frame: Frame = Frame()):
    """QP iterations and compute times (the controller's step, the QP, the tube) per step;
    QPs not solved and fallbacks marked."""
    from matplotlib.ticker import MaxNLocator  # (heavy: matplotlib, only when a figure is drawn)

    _check_runs(runs)
    fig = _new_figure((9.5, 5.8))
    axes = fig.subplots(2, 1, sharex=True)
    pen = Pens(runs, frame.E_half)
    bads = {n: np.array([s not in ("", "solved") for s in r.qp_status], bool)
            for n, r in runs.items()}  # fmt: skip
    fbs = {n: np.array([s not in ("ok", "no_command") for s in r.status], bool)
           for n, r in runs.items()}  # fmt: skip
    labelled: set = set()
    any_qp = False
    for name, r in runs.items():
        k = _steps(r)
        qp = np.array([s != "" for s in r.qp_status], bool)
        it = np.where(qp, np.asarray(r.qp_iterations, float), np.nan)
        if qp.any():
            any_qp = True
            axes[0].step(k, it, where="mid", **pen(name, "", 1.2))
        bad = bads[name]
        if bad.any():
            total = sum(int(b.sum()) for b in bads.values()) if pen.fleet else int(bad.sum())
            axes[0].plot(k[bad], np.nan_to_num(it[bad]), "x", color="#d62728", ms=7, mew=1.5,
                         label=pen.mark(name, "QP not solved", total, labelled))  # fmt: skip
        axes[1].plot(k, r.step_time_s * 1e3, **pen(name, "controller step", 1.4))
        for v, what, ls in ((r.qp_time_s, "QP solve", "--"), (r.tube_time_s, "tube update", ":")):
            v = np.asarray(v, float)
            if v.shape == k.shape and qp.any() and np.isfinite(v).any() and pen.shown(name):
                axes[1].plot(k, np.where(qp, v, np.nan) * 1e3,
                             **{**pen(name, what, 0.9), "ls": ls})  # fmt: skip
        fb = fbs[name]
        if fb.any():
            total = sum(int(b.sum()) for b in fbs.values()) if pen.fleet else int(fb.sum())
            axes[1].plot(k[fb], r.step_time_s[fb] * 1e3, "v", color="#d62728", ms=5,
                         label=pen.mark(name, "fallback", total, labelled))  # fmt: skip
    axes[0].set_ylabel("QP iterations")
    axes[0].yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0].set_ylim(0, max(axes[0].get_ylim()[1], 1) * 1.15 + 0.5)
    if not any_qp:
        axes[0].text(0.5, 0.5, "no QP in this controller", ha="center", va="center",
                     transform=axes[0].transAxes, color="0.3")  # fmt: skip
    else:
        axes[0].legend(loc="upper right", fontsize=7)
    times = np.concatenate([r.step_time_s for r in runs.values()])
    if np.any(times[np.isfinite(times)] > 0):
        axes[1].set_yscale("log")
    axes[1].set_ylabel("compute time [ms]")
    axes[1].set_xlabel("step k")
    axes[1].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(True, alpha=0.3, which="both")
    fig.suptitle(_title(runs, "Solver: iterations and compute time"), fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.09, hspace=0.08)
    return fig


#: the figures of a run view: (file stem, section title, figure function, caption)
RUN_FIGURES = (
    ("trajectory", "Trajectory and slip", fig_trajectory,
     "The path of each run (a recording's: the plant's measured poses) against the reference; "
     "beside it the slip of both tracks (a recording's: as the plant measured it)."),
    ("errors", "Tracking errors", fig_errors,
     "Errors against the distance travelled along the reference; the bounds of the state set "
     "E are drawn, or written when far off scale."),
    ("tracks", "Track commands", fig_tracks,
     "Set-points requested by the controller, and applied by the plant where they differ "
     "(clipped to ±v_max, zero in a safe stop; shaded where no command arrived in time); the "
     "dashed line is the reference track velocity without slip, so the gap above it is the "
     "slip compensation."),
    ("tube", "Tube size", fig_tube,
     "Support of the tube R_N (E's offsets minus those of Ẽ_N) and the tightening of the input "
     "set: how much of E and U the robust constraints hold back, per step."),
    ("sets", "Tightened sets", fig_sets,
     "Ẽ_N = E ⊖ R_N and Ũ at a representative step, with every error and input of the run."),
    ("solver", "Solver", fig_solver, "QP iterations and compute time per step."),
)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# a recording's


@dataclass(frozen=True)
class RecordedRuns:
    """A recording's robots as run views: ``runs`` keyed as the figures label them (the
    robot's names; one robot by its controller's), their :class:`Frame`, and the robot of
    each key."""

    runs: dict
    frame: Frame
    robot: dict


def recorded_runs(run: RunLog) -> RecordedRuns:
    """Every robot with data of a recording, in natural order, as run views
    (:func:`~tubempc.kinds.robot.recording.robot_run`)."""
    robots = [r for r in sorted(run.robots, key=robot_order)
              if len(run.robots[r].commands) or len(run.robots[r].states)]  # fmt: skip
    keys = [run.controller] if len(robots) == 1 else robots
    return RecordedRuns(
        runs={key: recording.robot_run(run, r) for key, r in zip(keys, robots)},
        frame=Frame.of(run.scenario, recording.reference(run)),
        robot=dict(zip(keys, robots)),
    )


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


def fig_latency(run: RunLog, recorded: RecordedRuns | None = None):
    """Histogram of the loop latency (state published → command at the recorder) [ms]: what
    only a recording has (the network between the processes)."""
    fig = _new_figure((9.5, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    rec = recorded if recorded is not None else recorded_runs(run)
    pen = Pens(rec.runs, rec.frame.E_half)
    data = {rec.robot[key]: run.robots[rec.robot[key]].loop_latency_ms() for key in rec.runs}
    allv = np.concatenate([v for v in data.values() if v.size] or [np.zeros(0)])
    allv = allv[np.isfinite(allv) & (allv > 0)]
    if allv.size == 0:
        return note(fig, "no state → command pairs in this recording")
    bins = np.geomspace(max(allv.min() * 0.9, 1e-3), allv.max() * 1.1, 50)
    if pen.fleet:  # one histogram of the whole fleet, and the robot with the worst p99
        _fleet_latency(ax, run, data, allv, bins)
    else:
        for key in rec.runs:
            r = rec.robot[key]
            v = data[r]
            v = v[np.isfinite(v) & (v > 0)]
            if not v.size:
                continue
            c = pen.colour(key)
            p50, p99 = np.percentile(v, [50, 99])
            ax.hist(v, bins=bins, color=c, alpha=0.55 if len(data) > 1 else 0.8,
                    label=f"{pen.label(key)}: p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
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
    ax.set_title(_title(rec.runs, "Loop latency"), fontsize=10)
    fig.tight_layout()
    return fig


#: the report's figures of a recording: the run view's, and the loop latency
FIGURES = RUN_FIGURES + (
    ("latency", "Loop latency", fig_latency,
     "Time from the plant publishing a state to the command answering it (both by the plant's "
     "clock when it stamps arrivals, else the recorder's; the same host's)."),
)


def robot_figures(run: RunLog) -> list[tuple[str, str, str, bytes]]:
    """The report's figures of a recording (:data:`FIGURES`) as PNG bytes. A figure that
    cannot be drawn from it is replaced by a note (it must not cost the rest of the
    report)."""
    out = []
    rec = None
    for stem, title, func, caption in FIGURES:
        try:
            if rec is None:
                rec = recorded_runs(run)
            if func is fig_latency:
                fig = fig_latency(run, rec)
            elif not rec.runs:
                fig = note(_new_figure((9.5, 2.0)), "no robot's messages in this recording")
            else:
                fig = func(rec.runs, rec.frame)
            png = png_bytes(fig, DPI)
        except Exception as e:  # noqa: BLE001 - one bad figure must not lose the report
            text = f"{title}: not drawn ({type(e).__name__}: {e})"[:300]
            png = png_bytes(note(_new_figure((9.5, 2.0)), text), DPI)
        out.append((stem, title, caption, png))
    return out
