"""Studies of the paper's section 4: comparison, horizon sweep, tightened sets, stress, Monte Carlo.

Every study runs in one process on the in-process closed loop (:mod:`tubempc.sim`), returns plain
JSON-able dicts, and takes an optional ``progress(done, total, label)`` callable, called after
each unit of work (one closed-loop run, one horizon, ...) with the running count, so that a CLI
can drive a progress bar per ``label`` (:func:`tqdm_progress` makes one with tqdm).

:func:`write_results_md` is the one command behind ``docs/results.md``
(``tubempc results --out DIR [--quick]``).

Scenario used by every study: :func:`paper_scenario` — the shipped scenario, whose design
input set covers slip estimates ``[0, 0.1]`` (over ``[0, 0.2]`` the terminal set Ω of (25) is
empty for the robot; over ``[0, 0.1]`` it converges in 4 iterations).

Monte-Carlo plant (:class:`DisturbedPlant`): the plant of :mod:`tubempc.sim`, with the true slip
profile of the run's own seed and kind, and after every step an additive pose disturbance at a
random vertex of ``W``: ``(w1, w2)`` are taken in the robot frame and rotated by the heading into
the world frame, ``w3`` is added to the heading. This comes on top of the pose and slip
measurement noise and of the linearisation mismatch, which the design's ``W`` is meant to cover
alone, so it is a harder test than the tube's guarantee assumes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from .analysis import figures
from .controllers import make_controller
from .controllers.base import Observation
from .controllers.robot import OfflineTubeController, offline_bounding_set
from .feasibility import StartOutsideWarning
from .robot.design import design_for
from .robot.error import tracking_error
from .robot.inputs import input_set_normals
from .robot.trajectories import Reference
from .scenario import Scenario, build_reference, build_slip, load_scenario
from .sets import Polytope
from .sim import Plant, SimResult, run_loop

__all__ = [
    "paper_scenario",
    "tqdm_progress",
    "DisturbedPlant",
    "run_controllers",
    "compare",
    "metrics_table",
    "horizon_sweep",
    "offline_bound_sweep",
    "tightened_set_volumes",
    "weave_reference",
    "stress_case",
    "noise_sensitivity",
    "monte_carlo",
    "write_results_md",
    "render_results_md",
]

Progress = Callable[[int, int, str], None]
CONTROLLERS = ("online", "offline", "lf")
_DISTURBANCE_TAG = 0xD157


def _tick(progress: Progress | None, done: int, total: int, label: str) -> None:
    if progress is not None:
        progress(done, total, label)


def tqdm_progress():
    """A ``progress(done, total, label)`` callable drawing one tqdm bar per label (tqdm needed)."""
    from tqdm import tqdm  # (optional display: the progress bar)

    bars: dict = {}

    def progress(done: int, total: int, label: str) -> None:
        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = tqdm(total=total, desc=label, leave=True)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return progress


# ---------------------------------------------------------------------------------------------
# scenarios and designs


def paper_scenario(name: str | Scenario) -> Scenario:
    """The scenario of a study: a shipped name, a TOML path, or a :class:`Scenario` as is."""
    return load_scenario(name) if isinstance(name, (str, Path)) else name


def _artefact(scenario: Scenario, artefact=None, cache_dir=None):
    if artefact is not None:
        return artefact

    return design_for(scenario, cache_dir)[0]


def _truncated(scenario: Scenario, steps: int | None) -> Scenario:
    if steps is None:
        return scenario
    T = len(build_reference(dataclasses.replace(scenario, trajectory=dataclasses.replace(
        scenario.trajectory, steps=None))))  # fmt: skip
    steps = min(int(steps), T)
    return dataclasses.replace(
        scenario, trajectory=dataclasses.replace(scenario.trajectory, steps=steps)
    )


class DisturbedPlant(Plant):
    """The simulation plant with its own slip profile, noise seed and disturbances in ``W``.

    Parameters
    ----------
    scenario : the scenario (its trajectory and ``seed`` fix the reference).
    run_seed : seed of this run's slip profile, measurement noise and disturbances.
    slip_kind : "smooth" | "abrupt" | "constant" (default: the scenario's).
    disturbance : add, after each step, a pose disturbance at a random vertex of ``W``
        (``(w1, w2)`` in the robot frame rotated by the heading, ``w3`` on the heading).
    reference : optional :class:`~tubempc.robot.trajectories.Reference` replacing the scenario's.
    """

    def __init__(
        self,
        scenario: Scenario,
        run_seed: int | None = None,
        *,
        slip_kind: str | None = None,
        disturbance: bool = False,
        reference: Reference | None = None,
    ):
        super().__init__(scenario, seed=run_seed)
        if reference is not None:
            self.ref = reference
            self.T = len(reference)
        seed = scenario.seed if run_seed is None else int(run_seed)
        slip_spec = scenario.slip if slip_kind is None else dataclasses.replace(
            scenario.slip, kind=slip_kind)  # fmt: skip
        self.slip = build_slip(dataclasses.replace(scenario, seed=seed, slip=slip_spec), self.T)
        self.disturbance = bool(disturbance)
        self._w_rng = np.random.default_rng([seed, _DISTURBANCE_TAG])
        self.w_applied: list[np.ndarray] = []

    def apply(self, V: np.ndarray) -> np.ndarray:
        Va = super().apply(V)
        if self.disturbance:
            w = self._w_rng.choice([-1.0, 1.0], size=3) * self.scenario.W_half  # a vertex of W
            c, s = math.cos(self.pose[2]), math.sin(self.pose[2])
            self.pose = self.pose + np.array([c * w[0] - s * w[1], s * w[0] + c * w[1], w[2]])
            self.w_applied.append(w)
        return Va


def _run(scenario, name, artefact, N=None, plant=None, **kw) -> SimResult:
    ctrl = make_controller(name, scenario, artefact, N, **kw)
    return _quiet_loop(plant if plant is not None else Plant(scenario), ctrl)


def _quiet_loop(plant, ctrl) -> SimResult:
    """:func:`run_loop` without its start warning: the studies run infeasible starts and
    horizons on purpose, and report the fallbacks they cause in their tables."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StartOutsideWarning)
        return run_loop(plant, ctrl)


def run_controllers(
    scenario: Scenario,
    controllers: Iterable[str] = CONTROLLERS,
    *,
    N: int | None = None,
    artefact=None,
    progress: Progress | None = None,
) -> dict[str, SimResult]:
    """One closed-loop run per controller on the same plant seed: ``{name: SimResult}``."""
    controllers = tuple(controllers)
    art = _artefact(scenario, artefact) if any(c != "lf" for c in controllers) else None
    out = {}
    for i, c in enumerate(controllers):
        out[c] = _run(scenario, c, art, N)
        _tick(progress, i + 1, len(controllers), f"runs {scenario.name}")
    return out


# ---------------------------------------------------------------------------------------------
# compare


def _peak_signed(e: np.ndarray) -> list[float]:
    """The signed value of largest magnitude per column (the paper quotes e.g. -0.10 m)."""
    if not e.size:
        return [0.0, 0.0, 0.0]
    idx = np.argmax(np.abs(e), axis=0)
    return [float(e[idx[i], i]) for i in range(e.shape[1])]


def _metrics(result: SimResult, scenario: Scenario) -> dict:
    m = result.metrics(scenario)
    pk = _peak_signed(result.e)
    m["peak_signed_error"] = {
        "longitudinal_m": pk[0],
        "lateral_m": pk[1],
        "orientation_deg": math.degrees(pk[2]),
    }
    m["max_abs_V_requested"] = float(np.max(np.abs(result.V_req))) if result.V_req.size else 0.0
    return m


def metrics_table(metrics: dict[str, dict]) -> str:
    """Markdown table of the metrics of several controllers (``{name: compute_metrics dict}``)."""
    head = (
        "| controller | N | max \\|e_x\\| [m] | max \\|e_y\\| [m] | max \\|e_θ\\| [°] "
        "| RMS e_x [m] | RMS e_y [m] | RMS e_θ [°] | violations state / track | max \\|V\\| [m/s] "
        "| infeasible steps | step time median / p99 [ms] |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for name, m in metrics.items():
        mx, rms, v = m["max_abs_error"], m["rms_error"], m["constraint_violations"]
        vmax = m.get("max_abs_V_requested", float("nan"))
        rows.append(
            f"| {name} | {m['horizon'] if name != 'lf' else '–'} "
            f"| {mx['longitudinal_m']:.4f} | {mx['lateral_m']:.4f} | {mx['orientation_deg']:.2f} "
            f"| {rms['longitudinal_m']:.4f} | {rms['lateral_m']:.4f} "
            f"| {rms['orientation_deg']:.2f} | {v['state']} / {v['track_velocity']} "
            f"| {vmax:.2f} | {m['infeasible_steps']} "
            f"| {m['step_time_ms']['median']:.2f} / {m['step_time_ms']['p99']:.2f} |"
        )
    return head + "\n".join(rows) + "\n"


def _figures_of(results: dict, scenario: Scenario, out: Path, prefix: str) -> list[str]:
    paths = [
        figures.plot_trajectories(results, out / f"{prefix}trajectories.png"),
        figures.plot_errors(results, out / f"{prefix}errors.png", e_max=scenario.E_half),
        figures.plot_tracks(results, out / f"{prefix}tracks.png", scenario.robot.v_track_max),
    ]
    if "online" in results and "offline" in results:
        paths.append(
            figures.plot_tightened_sets(
                results["online"], results["offline"], scenario, out / f"{prefix}sets.png"
            )
        )
    return [str(p) for p in paths]


def compare(
    scenario: Scenario,
    out_dir,
    *,
    N: int | None = None,
    artefact=None,
    prefix: str = "",
    progress: Progress | None = None,
    results: dict[str, SimResult] | None = None,
) -> dict:
    """Online, offline and LF on one scenario: figures, ``metrics.md`` and ``metrics.json``.

    Returns ``{"scenario", "horizon", "metrics": {name: metrics}, "figures": [paths],
    "tightened_set_volumes": ...}``. ``results`` (optional) reuses runs already made.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if results is None:
        results = run_controllers(scenario, CONTROLLERS, N=N, artefact=artefact, progress=progress)
    metrics = {name: _metrics(r, scenario) for name, r in results.items()}
    figs = _figures_of(results, scenario, out, prefix)
    volumes = (
        tightened_set_volumes(scenario, results=results)
        if "online" in results and "offline" in results
        else None
    )
    horizon = next((r.horizon for n, r in results.items() if n != "lf"), scenario.horizon)
    summary = {
        "scenario": scenario.name,
        "horizon": int(horizon),
        "metrics": metrics,
        "figures": figs,
        "tightened_set_volumes": volumes,
    }
    title = f"# Comparison — scenario '{scenario.name}', N = {horizon}\n\n"
    (out / f"{prefix}metrics.md").write_text(title + metrics_table(metrics))
    (out / f"{prefix}metrics.json").write_text(json.dumps(summary, indent=2))
    return summary


# ---------------------------------------------------------------------------------------------
# horizon sweep


def _record_terminal_offsets(ctrl) -> list:
    """Wrap ``ctrl.core.step`` to keep the offsets of ``Ω ⊖ R_N`` (31) of every step."""
    log: list = []
    inner = ctrl.core.step

    def step(x, A_seq, hu_seq):
        res = inner(x, A_seq, hu_seq)
        log.append(np.asarray(res.hf, float))
        return res

    ctrl.core.step = step
    return log


def _nonempty(A: np.ndarray, b: np.ndarray) -> bool:
    """``{x : A x <= b}`` non-empty: 0 inside is enough, else one exact LP."""
    if np.all(b >= 0.0):
        return True
    return not Polytope(A, b).is_empty()


def _sets_nonempty(result: SimResult, Omega_A: np.ndarray, hf_log: list, b: float) -> dict:
    hx = result.tightened_x_b
    n = hx.shape[1] // 2
    x_ok = bool(np.all(hx[:, :n] + hx[:, n:] >= 0.0)) if hx.size else False
    H_u = input_set_normals(b)[:4]
    u_ok = bool(all(_nonempty(H_u, h) for h in result.tightened_u_b)) if hx.size else False
    uniq = {tuple(np.round(h, 12)) for h in hf_log}
    f_ok = bool(all(_nonempty(Omega_A, np.array(h)) for h in uniq)) if uniq else False
    return {"E_tilde_N": x_ok, "U_tilde": u_ok, "terminal": f_ok, "all": x_ok and u_ok and f_ok}


def horizon_sweep(
    scenario: Scenario,
    horizons: Iterable[int] = range(1, 16),
    controllers: Iterable[str] = ("online", "offline"),
    *,
    quick: bool = False,
    steps: int | None = None,
    artefact=None,
    progress: Progress | None = None,
) -> dict:
    """Closed-loop runs per horizon ``N`` and tube controller.

    Each row: ``feasible`` (the QP solved at every step), ``infeasible_steps``,
    ``fallback_steps``, max/RMS errors, violations, step time median/p99 [ms], and
    ``sets_nonempty`` (``Ẽ_N``, every ``Ũ`` and ``Ω ⊖ R_N`` non-empty at every step; exact).
    ``quick`` (or ``steps``) truncates the reference (120 steps when quick).
    """
    horizons = [int(N) for N in horizons]
    controllers = tuple(controllers)
    if quick and steps is None:
        steps = 120
    s = _truncated(scenario, steps)
    art = _artefact(s, artefact)
    rows = []
    total = len(horizons) * len(controllers)
    for N in horizons:
        for c in controllers:
            ctrl = make_controller(c, s, art, N)
            hf_log = _record_terminal_offsets(ctrl)
            r = _quiet_loop(Plant(s), ctrl)
            m = r.metrics(s)
            rows.append(
                {
                    "controller": c,
                    "N": N,
                    "feasible": m["infeasible_steps"] == 0,
                    "infeasible_steps": m["infeasible_steps"],
                    "fallback_steps": m["fallback_steps"],
                    "steps": m["steps"],
                    "max_abs_error": m["max_abs_error"],
                    "rms_error": m["rms_error"],
                    "constraint_violations": m["constraint_violations"],
                    "step_time_ms": m["step_time_ms"],
                    "sets_nonempty": _sets_nonempty(r, art.Omega.A, hf_log, s.robot.b),
                }
            )
            _tick(progress, len(rows), total, f"horizon sweep {s.name}")
    return {"scenario": s.name, "steps": len(build_reference(s)) - 1, "rows": rows}


# ---------------------------------------------------------------------------------------------
# offline bounding-set sweep


def offline_bound_sweep(
    scenario: Scenario,
    fractions: Iterable[float] = (0.05, 0.08, 0.1, 0.25, 0.5, 1.0),
    horizons: Iterable[int] = range(1, 16),
    *,
    qp_check: bool = True,
    artefact=None,
    progress: Progress | None = None,
) -> dict:
    """The offline tube MPC's feasible horizon against the set ``S = f·E`` bounding ``D``.

    Feasible at ``(f, N)``: every ``X ⊖ R_i`` (i = 1..N) and ``Ω ⊖ R_N`` non-empty (exact LPs,
    :meth:`Polytope.is_empty`) and, with ``qp_check``, the nominal QP solved at ``e = 0`` on the
    first reference step. Also the horizons for which the self-consistent bound
    (``bound="fixed_point"``) exists. Returns ``{"rows", "largest_feasible_N", "fixed_point"}``
    (``largest_feasible_N[f]``: the largest N such that every horizon up to N is feasible; 0 if
    none).
    """
    fractions = [float(f) for f in fractions]
    horizons = [int(N) for N in horizons]
    art = _artefact(scenario, artefact)
    H_x = np.vstack([np.eye(3), -np.eye(3)])
    ref = build_reference(scenario)
    rows = []
    total = len(fractions) * len(horizons) + len(horizons)
    done = 0
    for f in fractions:
        for N in horizons:
            ctrl = OfflineTubeController(scenario, art, N, bound=f)
            core = ctrl.core
            x_ok = all(not Polytope(H_x, core._hx[i]).is_empty() for i in range(1, N + 1))
            f_ok = not Polytope(art.Omega.A, core._hf).is_empty()
            qp = None
            if qp_check:
                obs = Observation(
                    k=0,
                    t=0.0,
                    pose=np.asarray(ref.pose[0], float),
                    slip_measured=np.full(2, scenario.sets.slip_nominal),
                    ref=ref.window(0, N),
                )
                qp = str(ctrl.step(obs).diag.qp_status)
            rows.append(
                {
                    "bound": f,
                    "N": N,
                    "X_tightened_nonempty": bool(x_ok),
                    "terminal_nonempty": bool(f_ok),
                    "qp_at_zero": qp,
                    "feasible": bool(x_ok and f_ok and (qp in (None, "solved"))),
                }
            )
            done += 1
            _tick(progress, done, total, "offline bound sweep")
    largest = {}
    for f in fractions:
        best = 0
        for N in sorted(horizons):
            row = next(r for r in rows if r["bound"] == f and r["N"] == N)
            if not row["feasible"]:
                break
            best = N
        largest[f"{f:g}"] = best
    fixed = []
    for N in horizons:
        half, ok = offline_bounding_set(scenario, art, N, "fixed_point")
        fixed.append({"N": N, "consistent": bool(ok), "half_widths": [float(x) for x in half]})
        done += 1
        _tick(progress, done, total, "offline bound sweep")
    return {
        "scenario": scenario.name,
        "rows": rows,
        "largest_feasible_N": largest,
        "fixed_point": fixed,
    }


# ---------------------------------------------------------------------------------------------
# tightened-set volumes


def _stats(x) -> dict:
    x = np.asarray(x, float)
    return {"median": float(np.median(x)), "min": float(np.min(x)), "max": float(np.max(x))}


def tightened_set_volumes(
    scenario: Scenario,
    N: int | None = None,
    *,
    steps: int | None = None,
    artefact=None,
    results: dict[str, SimResult] | None = None,
) -> dict:
    """Volumes of ``Ẽ_N = E ⊖ R_N`` (3-D box) and areas of ``Ũ`` (2-D polygon), online vs offline.

    Over one run of each (or the given ``results``): median, min and max per controller; the
    per-step ratio online / offline (same step, same ``U_k``); and the volume of ``E``. The
    paper claims the online sets are larger.
    """
    if results is None:
        s = _truncated(scenario, steps)
        results = run_controllers(s, ("online", "offline"), N=N, artefact=artefact)
    H_u = input_set_normals(scenario.robot.b)[:4]
    vols, areas = {}, {}
    for name in ("online", "offline"):
        r = results[name]
        vols[name] = figures.box_volumes(r.tightened_x_b)
        areas[name] = figures.polygon_areas(H_u, r.tightened_u_b)
    T = min(len(vols["online"]), len(vols["offline"]))
    with np.errstate(divide="ignore", invalid="ignore"):
        rx = vols["online"][:T] / vols["offline"][:T]
        ru = areas["online"][:T] / areas["offline"][:T]
    E = scenario.E_half
    return {
        "N": int(results["online"].horizon),
        "E_volume": float(np.prod(2 * E)),
        "E_tilde_volume": {k: _stats(v) for k, v in vols.items()},
        "U_tilde_area": {k: _stats(v) for k, v in areas.items()},
        "ratio_online_over_offline": {"E_tilde": _stats(rx), "U_tilde": _stats(ru)},
        "online_larger_every_step": {
            "E_tilde": bool(np.all(vols["online"][:T] >= vols["offline"][:T])),
            "U_tilde": bool(np.all(areas["online"][:T] >= areas["offline"][:T])),
        },
    }


# ---------------------------------------------------------------------------------------------
# stress case


def weave_reference(Ts: float, b: float, steps: int = 150, period_s: float = 6.0) -> Reference:
    """A fast, tight-turning reference: ``v_r = 1.4`` m/s, ``v_l = 0.75 + 0.65 sin(2πt/period)``.

    Both track velocities stay in Γ = [0.1, 1.4]; the turn rate reaches 2.6 rad/s (radius
    ≈ 0.29 m) and alternates between sharp and gentle every ``period_s``.
    """
    t = np.arange(int(steps)) * Ts
    v_r = np.full(t.shape, 1.4)
    v_l = np.clip(0.75 + 0.65 * np.sin(2.0 * np.pi * t / period_s), 0.1, 1.4)
    return Reference.from_velocities(v_r, v_l, Ts, b)


def stress_case(
    scenario: Scenario,
    *,
    initial_pose_deg: tuple[float, float, float] = (-0.3, 0.3, -15.0),
    steps: int = 150,
    horizons: Iterable[int] = (3, 10),
    out_dir=None,
    n_figures: int = 2,
    t_zoom_s: float | None = 12.0,
    artefact=None,
    progress: Progress | None = None,
) -> dict:
    """A constraint stress case: a start off the path on a fast, tight-turning reference.

    The robot starts at ``initial_pose_deg`` (m, m, deg; the error is inside E) on
    :func:`weave_reference` with the scenario's slip. Per controller (LF once, each tube MPC per
    horizon): the steps whose *requested* track velocity is beyond ``±v_max`` (the plant clips
    what it applies), the largest requested ``|V|``, state violations, infeasible and fallback
    steps, max errors. With ``out_dir``: figures of the track commands over the first
    ``t_zoom_s`` seconds and (``n_figures = 2``) of the trajectories.
    """
    x, y, th = initial_pose_deg
    s = dataclasses.replace(scenario, initial_pose=(float(x), float(y), math.radians(th)))
    art = _artefact(s, artefact)
    ref = weave_reference(s.robot.Ts, s.robot.b, steps)

    e0 = tracking_error(np.asarray(s.initial_pose), ref.pose[0])
    jobs = [("lf", None)] + [(c, int(N)) for N in horizons for c in ("online", "offline")]
    runs, results = [], {}
    for i, (c, N) in enumerate(jobs):
        r = _run(s, c, art, N, plant=DisturbedPlant(s, reference=ref))
        m = _metrics(r, s)
        runs.append(
            {
                "controller": c,
                "N": N,
                "track_violation_steps": m["constraint_violations"]["track_velocity"],
                "state_violation_steps": m["constraint_violations"]["state"],
                "max_abs_V_requested": m["max_abs_V_requested"],
                "max_abs_V_applied": float(np.max(np.abs(r.V_applied))),
                "infeasible_steps": m["infeasible_steps"],
                "fallback_steps": m["fallback_steps"],
                "max_abs_error": m["max_abs_error"],
            }
        )
        if c == "lf" or N == min(horizons):
            results[c] = r
        _tick(progress, i + 1, len(jobs), "stress case")
    figs = []
    if out_dir is not None:
        out = Path(out_dir)
        order = {k: results[k] for k in ("online", "offline", "lf") if k in results}
        figs = [
            str(
                figures.plot_tracks(
                    order, out / "stress_tracks.png", s.robot.v_track_max, t_max=t_zoom_s
                )
            )
        ]
        if n_figures >= 2:
            figs.append(str(figures.plot_trajectories(order, out / "stress_trajectories.png")))
    return {
        "scenario": s.name,
        "reference": (
            f"weave: v_r = 1.4 m/s, v_l = 0.75 + 0.65 sin(2πt/6 s), {steps} steps "
            f"({ref.total_distance_m:.1f} m)"
        ),
        "initial_pose": {"x_m": x, "y_m": y, "theta_deg": th},
        "initial_error": {
            "longitudinal_m": float(e0[0]),
            "lateral_m": float(e0[1]),
            "orientation_deg": math.degrees(float(e0[2])),
        },
        "slip": {"kind": s.slip.kind, "mean": s.slip.mean},
        "runs": runs,
        "figures": figs,
    }


# ---------------------------------------------------------------------------------------------
# sensitivity of the errors to the noise levels (why our LF errors are smaller than the paper's)


DEFAULT_NOISE_CASES = (
    {"slip_noise_std": 0.0, "state_noise_scale": 0.0, "reference": "scenario"},
    {"slip_noise_std": 0.0, "state_noise_scale": 1.0, "reference": "scenario"},
    {"slip_noise_std": 0.005, "state_noise_scale": 1.0, "reference": "scenario"},
    {"slip_noise_std": 0.005, "state_noise_scale": 10.0, "reference": "scenario"},
    {"slip_noise_std": 0.02, "state_noise_scale": 1.0, "reference": "scenario"},
    {"slip_noise_std": 0.05, "state_noise_scale": 1.0, "reference": "scenario"},
    {"slip_noise_std": 0.005, "state_noise_scale": 1.0, "reference": "weave"},
)


def noise_sensitivity(
    scenario: Scenario,
    cases: Iterable[dict] = DEFAULT_NOISE_CASES,
    *,
    controllers: Iterable[str] = CONTROLLERS,
    artefact=None,
    progress: Progress | None = None,
) -> dict:
    """Max and RMS errors per controller against the noise levels and the reference.

    Each case: ``slip_noise_std`` (std of the slip measurement), ``state_noise_scale`` (factor on
    the scenario's pose-noise std) and ``reference`` ("scenario", or "weave" for
    :func:`weave_reference` with as many steps as the scenario's reference, capped at 300).
    Explains where the errors come from (our LF errors are far below the paper's).
    """
    controllers = tuple(controllers)
    cases = [dict(c) for c in cases]
    art = _artefact(scenario, artefact)
    T = len(build_reference(scenario))
    rows = []
    for i, case in enumerate(cases):
        sn, k = float(case["slip_noise_std"]), float(case["state_noise_scale"])
        s = dataclasses.replace(
            scenario,
            slip=dataclasses.replace(scenario.slip, measurement_noise_std=sn),
            noise=dataclasses.replace(
                scenario.noise, state_std=tuple(k * x for x in scenario.noise.state_std)
            ),
        )
        ref = None
        if case.get("reference", "scenario") == "weave":
            ref = weave_reference(s.robot.Ts, s.robot.b, min(T, 300))
        for c in controllers:
            m = _metrics(_run(s, c, art, plant=DisturbedPlant(s, reference=ref)), s)
            rows.append(
                {
                    **case,
                    "controller": c,
                    "max_abs_error": m["max_abs_error"],
                    "peak_signed_error": m["peak_signed_error"],
                    "rms_error": m["rms_error"],
                    "constraint_violations": m["constraint_violations"],
                    "infeasible_steps": m["infeasible_steps"],
                }
            )
        _tick(progress, i + 1, len(cases), f"noise sensitivity {scenario.name}")
    return {"scenario": scenario.name, "rows": rows}


# ---------------------------------------------------------------------------------------------
# Monte Carlo


def _mc_one(args) -> dict:
    """One Monte-Carlo run of every controller (module level: runs in worker processes)."""
    scenario, controllers, seed, kind, disturbance, cache_dir, artefact = args
    if artefact is None and any(c != "lf" for c in controllers):
        artefact = _artefact(scenario, None, cache_dir)
    out = {"seed": seed, "slip_kind": kind}
    for c in controllers:
        plant = DisturbedPlant(scenario, seed, slip_kind=kind, disturbance=disturbance)
        r = _run(scenario, c, artefact, plant=plant)
        m = r.metrics(scenario)
        out[c] = {
            "max_abs_error": m["max_abs_error"],
            "rms_error": m["rms_error"],
            "violations": m["constraint_violations"],
            "infeasible_steps": m["infeasible_steps"],
            "fallback_steps": m["fallback_steps"],
            "step_time_ms": m["step_time_ms"],
            "max_abs_V_requested": float(np.max(np.abs(r.V_req))),
            "mean_slip": float(np.mean(plant.slip.as_array())),
        }
    return out


def _percentiles(x) -> dict:
    x = np.asarray(x, float)
    return {
        "p50": float(np.percentile(x, 50)),
        "p90": float(np.percentile(x, 90)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def monte_carlo(
    scenario: Scenario,
    runs: int = 200,
    controllers: Iterable[str] = CONTROLLERS,
    seed0: int = 0,
    *,
    steps: int | None = None,
    disturbance: bool = True,
    workers: int = 1,
    artefact=None,
    cache_dir=None,
    progress: Progress | None = None,
) -> dict:
    """Seeded runs with random slip profiles, measurement noise and disturbances at vert(W).

    Run ``i`` uses seed ``seed0 + i`` for its slip profile (kind alternating "smooth" and
    "abrupt"), its pose and slip measurement noise and its disturbances
    (:class:`DisturbedPlant`); the reference is the scenario's (truncated to ``steps``). Reports
    per controller: total violations (state / track / any) and the runs with any, total
    infeasible and fallback steps, percentiles (p50, p90, p99, max over runs) of the per-run
    max and RMS errors, the step time. Nothing is asserted. ``workers > 1`` runs in processes
    (each loads the design from the cache).
    """
    controllers = tuple(controllers)
    s = _truncated(scenario, steps)
    art = _artefact(s, artefact, cache_dir) if any(c != "lf" for c in controllers) else None
    kinds = ("smooth", "abrupt")
    jobs = [
        (s, controllers, int(seed0 + i), kinds[i % 2], bool(disturbance), cache_dir, None)
        for i in range(int(runs))
    ]
    per_run: list[dict] = []
    t0 = time.perf_counter()
    label = f"monte carlo {s.name}"
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=int(workers)) as pool:
            futures = [pool.submit(_mc_one, j) for j in jobs]
            for f in as_completed(futures):
                per_run.append(f.result())
                _tick(progress, len(per_run), len(jobs), label)
    else:
        for j in jobs:
            per_run.append(_mc_one(j[:-1] + (art,)))
            _tick(progress, len(per_run), len(jobs), label)
    per_run.sort(key=lambda d: d["seed"])
    summary = {}
    comps = ("longitudinal_m", "lateral_m", "orientation_deg")
    for c in controllers:
        rs = [d[c] for d in per_run]
        viol = {
            k: int(sum(r["violations"][k] for r in rs)) for k in ("state", "track_velocity", "any")
        }
        summary[c] = {
            "violations": viol,
            "runs_with_violation": int(sum(r["violations"]["any"] > 0 for r in rs)),
            "infeasible_steps": int(sum(r["infeasible_steps"] for r in rs)),
            "fallback_steps": int(sum(r["fallback_steps"] for r in rs)),
            "max_abs_error": {k: _percentiles([r["max_abs_error"][k] for r in rs]) for k in comps},
            "rms_error": {k: _percentiles([r["rms_error"][k] for r in rs]) for k in comps},
            "max_abs_V_requested": _percentiles([r["max_abs_V_requested"] for r in rs]),
            "step_time_ms": {
                "median_of_medians": float(np.median([r["step_time_ms"]["median"] for r in rs])),
                "p99_max": float(np.max([r["step_time_ms"]["p99"] for r in rs])),
                "max": float(np.max([r["step_time_ms"]["max"] for r in rs])),
            },
        }
    return {
        "scenario": s.name,
        "runs": int(runs),
        "steps": len(build_reference(s)) - 1,
        "seed0": int(seed0),
        "slip_kinds": list(kinds),
        "disturbance": bool(disturbance),
        "mean_slip_range": [
            float(min(d[controllers[0]]["mean_slip"] for d in per_run)),
            float(max(d[controllers[0]]["mean_slip"] for d in per_run)),
        ]
        if per_run
        else [],
        "wall_time_s": time.perf_counter() - t0,
        "summary": summary,
        "per_run": per_run,
    }


# ---------------------------------------------------------------------------------------------
# results.md


def _fmt_err(e: dict, nd: int = 3) -> str:
    return (
        f"{e['lateral_m']:+.{nd}f} m lat., {e['longitudinal_m']:+.{nd}f} m long., "
        f"{e['orientation_deg']:+.2f}° orient."
    )


def _fmt_abs(e: dict, nd: int = 3) -> str:
    return (
        f"{e['lateral_m']:.{nd}f} m / {e['longitudinal_m']:.{nd}f} m / {e['orientation_deg']:.2f}°"
    )


def _scenario_facts(s: Scenario) -> str:
    ref = build_reference(s)
    slip = build_slip(s, len(ref)).as_array()
    return (
        f"`{s.name}` (seed {s.seed}): {s.trajectory.kind} reference, {len(ref) - 1} steps of "
        f"Ts = {s.robot.Ts} s, {ref.total_distance_m:.1f} m; N = {s.horizon}; slip "
        f"{s.slip.kind}, mean {s.slip.mean:.2f} ± {s.slip.spread:.2f} (realised mean "
        f"{slip.mean():.3f}, range [{slip.min():.3f}, {slip.max():.3f}]); slip measurement noise "
        f"std {s.slip.measurement_noise_std}; pose noise std ({s.noise.state_std[0] * 1e3:g} mm, "
        f"{s.noise.state_std[1] * 1e3:g} mm, {math.degrees(s.noise.state_std[2]):.3g}°); "
        f"initial pose {tuple(round(x, 3) for x in s.initial_pose)}"
    )


def _rel(path: str, root: Path) -> str:
    """``path`` relative to the results directory (figure links, and no machine paths stored)."""
    p = Path(path)
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return p.as_posix()


def write_results_md(
    out_dir,
    quick: bool = False,
    *,
    runs: int | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
) -> str:
    """Run every study and write ``out_dir/results.md``, figures in ``out_dir/figures``.

    The one command behind ``docs/results.md``: ``tubempc results --out docs``; ``--quick``
    uses 120-step references, fewer horizons and bounds, and 6 Monte-Carlo runs (a smoke check,
    minutes → seconds). Every number goes to ``out_dir/figures/results.json`` too.
    ``runs`` overrides the Monte-Carlo count (default 200, 6 when quick); ``workers`` the
    Monte-Carlo processes (default: up to 2). Returns the markdown text.
    """
    t_start = time.perf_counter()
    root = Path(out_dir)
    fig_dir = root / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    steps = 120 if quick else None
    runs = int(runs if runs is not None else (6 if quick else 200))
    workers = int(workers if workers is not None else max(1, min(2, os.cpu_count() or 1)))
    horizons = (1, 3, 5, 6, 10, 11, 15) if quick else tuple(range(1, 16))
    fractions = (0.05, 0.08, 0.25) if quick else (0.05, 0.08, 0.1, 0.25, 0.5, 1.0)
    sims = {"sim1": paper_scenario("challenging"), "sim2": paper_scenario("agriculture")}
    data: dict = {"quick": quick, "runs": runs}
    arts = {k: _artefact(s) for k, s in sims.items()}
    for key, s in sims.items():
        s_run = _truncated(s, steps)
        results = run_controllers(s_run, CONTROLLERS, artefact=arts[key], progress=progress)
        data[key] = {
            "facts": _scenario_facts(s_run),
            "compare": compare(
                s_run, fig_dir, artefact=arts[key], prefix=f"{key}_", results=results
            ),
            "noise": noise_sensitivity(s_run, artefact=arts[key], progress=progress)
            if key == "sim1"
            else None,
            "horizon_sweep": horizon_sweep(
                s, horizons, steps=steps, artefact=arts[key], progress=progress
            ),
            "bound_sweep": offline_bound_sweep(
                s, fractions, horizons, artefact=arts[key], progress=progress
            ),
            "monte_carlo": monte_carlo(
                s, runs, steps=steps, workers=workers, artefact=arts[key], progress=progress
            ),
        }
        for f in fig_dir.glob(f"{key}_metrics.*"):
            f.unlink()  # the tables are in results.md and results.json
    data["stress"] = stress_case(
        sims["sim1"], out_dir=fig_dir, n_figures=1, artefact=arts["sim1"], progress=progress
    )
    for key in sims:
        data[key]["compare"]["figures"] = [_rel(p, root) for p in data[key]["compare"]["figures"]]
    data["stress"]["figures"] = [_rel(p, root) for p in data["stress"]["figures"]]
    data["Ts"] = sims["sim1"].robot.Ts
    data["names"] = {k: s.name for k, s in sims.items()}
    data["wall_time_s"] = time.perf_counter() - t_start
    slim = json.loads(json.dumps(data, default=str))
    for key in sims:
        slim[key]["monte_carlo"].pop("per_run", None)
    (fig_dir / "results.json").write_text(json.dumps(slim, indent=1))
    text = _results_markdown(slim, root)
    (root / "results.md").write_text(text)
    return text


def _head(*cols: str) -> str:
    """A markdown table header (``|`` inside a cell must be written ``\\|``)."""
    return "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols)


def _verdict(ok: bool | None) -> str:
    return {True: "agrees", False: "**differs**", None: "partly"}[ok]


def render_results_md(out_dir) -> str:
    """Rewrite ``out_dir/results.md`` from the stored ``out_dir/figures/results.json`` (no runs)."""
    root = Path(out_dir)
    data = json.loads((root / "figures" / "results.json").read_text())
    text = _results_markdown(data, root)
    (root / "results.md").write_text(text)
    return text


def _results_markdown(data: dict, root: Path) -> str:  # noqa: C901 (a report)
    Ts = data["Ts"]
    sims = data["names"]
    c1, c2 = data["sim1"]["compare"], data["sim2"]["compare"]
    m1, m2 = c1["metrics"], c2["metrics"]
    L = []
    w = L.append
    w("# Results: the paper's section 4 beside our measurements\n")
    w(
        "Regenerate everything on this page (text, tables and figures) with one command:\n\n"
        "```\ntubempc results --out docs                   # full: 200 Monte-Carlo runs each\n"
        "tubempc results --out results-quick --quick  # smoke check: short, 6 runs\n"
        "```\n\n"
        "(the same as `python -c 'from tubempc.studies import write_results_md; "
        'write_results_md("docs")\'`). Every number is also in `figures/results.json`. '
        f"This page: {'**quick mode** (short references, few runs), ' if data['quick'] else ''}"
        f"{data['runs']} Monte-Carlo runs per simulation, generated in "
        f"{data['wall_time_s'] / 60:.1f} min.\n"
    )
    w("## What is ours, not the paper's\n")
    w(
        "The paper publishes its parameters (reference notes §3; ours are the same: Ts = 0.35 s, "
        "b = 0.5 m, W, E, Γ, U from |V| ≤ 2 m/s, Q, R, Φ, Λ, β = 1, ξ = 0.6, N = 3 and 5) but "
        "not its trajectories, slip profiles or noise levels. Ours (the shipped scenario files):\n"
    )
    w(f"- Simulation 1: {data['sim1']['facts']}.")
    w(f"- Simulation 2: {data['sim2']['facts']}.")
    w(
        "- Design input set over slip estimates [0, 0.1] (`sets.design_slip_range`): "
        "over [0, 0.2] the terminal set Ω is empty for this robot (found at iteration 58; the "
        "default cap of 50 iterations stops before, as not converged).\n"
        "- Offline tube MPC: fixed gain at the centre of 𝒜, variation set D bounded over "
        "S = 0.08·E (`OfflineTubeController`, default `bound=0.08`); the sweep below shows "
        "what other bounds give.\n"
        "- Both tube MPCs re-initialise the nominal state at the measurement every step (the "
        "paper's R_k = {0}).\n"
    )

    # ---- claims table
    w("## The paper's claims and what we measured\n")
    w("| # | the paper says | we measured | verdict |\n|---|---|---|---|")
    on1, lf1, on2, lf2 = m1["online"], m1["lf"], m2["online"], m2["lf"]
    w(
        '| 1 | online tube MPC errors "almost zero" (sim. 1 and 2) | max \\|e\\| (lat. / long. / '
        f"orient.): sim. 1 {_fmt_abs(on1['max_abs_error'])}, sim. 2 "
        f"{_fmt_abs(on2['max_abs_error'])}; RMS lat. {on1['rms_error']['lateral_m'] * 1e3:.1f} mm"
        f" and {on2['rms_error']['lateral_m'] * 1e3:.1f} mm | agrees (errors of the order of the "
        "noise, about 1 cm) |"
    )
    for i, (m, paper) in enumerate(
        ((lf1, "−0.10 m lat., 0.07 m long., −3.16°"), (lf2, "−0.07 m lat., 0.09 m long., −2.61°"))
    ):
        w(
            f"| {2 + i} | LF max errors, sim. {i + 1}: {paper} | peak signed: "
            f"{_fmt_err(m['peak_signed_error'])} | **differs**: ours about "
            f"{(0.10, 0.07)[i] / max(m['max_abs_error']['lateral_m'], 1e-9):.0f}× "
            "smaller laterally (noise levels, see below) |"
        )
    ratio1 = lf1["max_abs_error"]["lateral_m"] / max(on1["max_abs_error"]["lateral_m"], 1e-12)
    ratio2 = lf2["max_abs_error"]["lateral_m"] / max(on2["max_abs_error"]["lateral_m"], 1e-12)
    rr1 = lf1["rms_error"]["lateral_m"] / max(on1["rms_error"]["lateral_m"], 1e-12)
    rr2 = lf2["rms_error"]["lateral_m"] / max(on2["rms_error"]["lateral_m"], 1e-12)
    several = min(ratio1, ratio2) >= 3
    w(
        "| 4 | online errors several times smaller than the LF's | LF / online, max lateral: "
        f"{ratio1:.2f} (sim. 1), {ratio2:.2f} (sim. 2); RMS lateral {rr1:.2f}, {rr2:.2f}; "
        "longitudinal and orientation about equal | "
        f"{'agrees' if several else '**differs**: smaller, not several times'} |"
    )
    v1, v2 = c1["tightened_set_volumes"], c2["tightened_set_volumes"]
    larger = all(
        v["online_larger_every_step"]["E_tilde"] and v["online_larger_every_step"]["U_tilde"]
        for v in (v1, v2)
    )
    w(
        "| 5 | online tightened sets larger than offline (Ẽ_N slightly, Ũ_N larger) | "
        f"vol(Ẽ_N) online/offline median {v1['ratio_online_over_offline']['E_tilde']['median']:.2f}"
        f" (sim. 1, N = {v1['N']}), {v2['ratio_online_over_offline']['E_tilde']['median']:.2f} "
        f"(sim. 2, N = {v2['N']}); area(Ũ) "
        f"{v1['ratio_online_over_offline']['U_tilde']['median']:.2f}, "
        f"{v2['ratio_online_over_offline']['U_tilde']['median']:.2f}; online larger at every "
        f"step: {'yes' if larger else 'no'} | {_verdict(larger)}"
        + (
            " (ours: Ẽ_N clearly, not slightly, larger; how much depends on the offline bound S)"
            if min(v["ratio_online_over_offline"]["E_tilde"]["median"] for v in (v1, v2)) > 1.2
            else ""
        )
        + " |"
    )
    lf_off = {k: data[k]["bound_sweep"]["largest_feasible_N"] for k in sims}
    hs = {k: data[k]["horizon_sweep"]["rows"] for k in sims}

    def last_feasible(rows, c):
        best = 0
        for r in sorted((r for r in rows if r["controller"] == c), key=lambda r: r["N"]):
            if not (r["feasible"] and r["sets_nonempty"]["all"]):
                break
            best = r["N"]
        return best

    off_N = {k: last_feasible(hs[k], "offline") for k in sims}
    on_N = {k: last_feasible(hs[k], "online") for k in sims}
    maxN = max(r["N"] for r in hs["sim1"])
    w(
        "| 6 | offline tube MPC infeasible for N > 5 | with S = 0.08·E feasible (closed loop, "
        f"every QP solved, sets non-empty) up to N = {off_N['sim1']} (sim. 1), {off_N['sim2']} "
        f"(sim. 2); largest feasible N against S: "
        + ", ".join(f"{f}·E → {n}" for f, n in lf_off["sim1"].items())
        + f" | {_verdict(off_N['sim1'] == 5 and off_N['sim2'] == 5)} (the limit is set by S, "
        "a choice the paper does not publish) |"
    )
    w(
        f"| 7 | online tube MPC feasible for N > 10 | feasible at every step for every N up to "
        f"{on_N['sim1']} (sim. 1) and {on_N['sim2']} (sim. 2) of the {maxN} tried | "
        f"{_verdict(on_N['sim1'] == maxN and on_N['sim2'] == maxN)} |"
    )

    def mc_time(c, what):
        return max(data[k]["monte_carlo"]["summary"][c]["step_time_ms"][what] for k in sims)

    p99_on, p99_off = mc_time("online", "p99_max"), mc_time("offline", "p99_max")
    max_on, max_off, max_lf = mc_time("online", "max"), mc_time("offline", "max"), mc_time(
        "lf", "max")  # fmt: skip
    single_max = max(m[c]["step_time_ms"]["max"] for m in (m1, m2) for c in ("online", "offline"))
    slower = (
        on1["step_time_ms"]["median"] > m1["offline"]["step_time_ms"]["median"]
        and on2["step_time_ms"]["median"] > m2["offline"]["step_time_ms"]["median"]
    )
    w(
        "| 8 | computation below Ts, online slightly slower than offline | step time median / p99 "
        f"[ms], sim. 1: online {on1['step_time_ms']['median']:.2f} / "
        f"{on1['step_time_ms']['p99']:.2f}, offline "
        f"{m1['offline']['step_time_ms']['median']:.2f} / "
        f"{m1['offline']['step_time_ms']['p99']:.2f}; sim. 2: online "
        f"{on2['step_time_ms']['median']:.2f} / {on2['step_time_ms']['p99']:.2f}, offline "
        f"{m2['offline']['step_time_ms']['median']:.2f} / "
        f"{m2['offline']['step_time_ms']['p99']:.2f}; max {single_max:.1f} ms. Over all "
        f"Monte-Carlo runs (two processes in parallel): worst per-run p99 online {p99_on:.1f} ms, "
        f"offline {p99_off:.1f} ms; worst single step online {max_on:.0f} ms, offline "
        f"{max_off:.0f} ms, LF {max_lf:.0f} ms — the LF solves nothing, so single-step maxima of "
        f"that size are the machine's scheduling stalls, not the controller | "
        f"{_verdict(p99_on < Ts * 1e3 and single_max < Ts * 1e3)} (Ts = {Ts * 1e3:.0f} ms)"
        f"{'' if slower else '; online not slower in the median on both simulations'}"
        " (medians within tenths of a millisecond: which is faster varies between runs) |"
    )
    mc_ok = all(
        data[k]["monte_carlo"]["summary"][c]["violations"]["any"] == 0
        for k in sims
        for c in ("online", "offline")
    )
    w(
        f"| 9 | (the tube's guarantee) no constraint violation | Monte Carlo, {data['runs']} runs "
        "per simulation: violations online / offline "
        + "; ".join(
            f"sim. {i + 1}: {data[k]['monte_carlo']['summary']['online']['violations']['any']} / "
            f"{data[k]['monte_carlo']['summary']['offline']['violations']['any']}"
            for i, k in enumerate(sims)
        )
        + f" | {_verdict(mc_ok)} |\n"
    )

    # ---- per simulation
    for i, key in enumerate(sims):
        c = data[key]["compare"]
        w(f"## Simulation {i + 1}: {sims[key]}, N = {c['horizon']}\n")
        w(metrics_table(c["metrics"]))
        w(
            "Violations count the steps whose error leaves E (state) or whose *requested* track "
            "velocity is beyond ±2 m/s (track). Step time is the controller's compute time per "
            "step on the machine that generated this page.\n"
        )
        names = ("trajectories", "errors", "tracks", "sets")
        captions = (
            f"Trajectories and slip (paper fig. {2 if i == 0 else 6})",
            f"Errors against travelled distance (fig. {3 if i == 0 else 7})",
            f"Track commands (fig. {4 if i == 0 else 8})",
            f"Tightened sets Ẽ_N, Ũ online vs offline (fig. {5 if i == 0 else 9})",
        )
        for p, cap in zip(c["figures"], captions):
            assert Path(p).stem.endswith(names[captions.index(cap)])
            w(f"![{cap}]({_rel(p, root)})\n")
        same = (
            abs(
                c["metrics"]["online"]["max_abs_error"]["lateral_m"]
                - c["metrics"]["offline"]["max_abs_error"]["lateral_m"]
            )
            < 1e-6
        )
        if same:
            w(
                "The online and offline tube MPCs give the same trajectory here: with the nominal "
                "state re-initialised at the measurement, both solve the same nominal QP (same "
                "A_{k+i}, cost and terminal cost) and differ only in the tightened constraints, "
                "none of which binds when the errors stay at the centimetre level. The difference "
                "between the two is in the sets (figure above, claim 5) and in when they become "
                "infeasible (claims 6 and 7, the stress case).\n"
            )

    # ---- why our errors are small
    w("## Why our LF errors are much smaller than the paper's\n")
    rows = data["sim1"]["noise"]["rows"]
    lf_lat = data["sim1"]["compare"]["metrics"]["lf"]["max_abs_error"]["lateral_m"]
    w(
        f"The paper's LF lateral error in simulation 1 (0.10 m) is {0.10 / max(lf_lat, 1e-9):.0f} "
        f"times ours ({lf_lat:.3f} m). On simulation 1 we varied the noise levels and the "
        "reference, every other parameter fixed (max \\|e\\|, lateral / longitudinal / "
        "orientation):\n"
    )
    w(
        "| slip meas. noise std | pose noise | reference | online | offline | LF |\n"
        "|---|---|---|---|---|---|"
    )
    for j in range(0, len(rows), 3):
        grp = {r["controller"]: r for r in rows[j : j + 3]}
        r0 = rows[j]
        k = r0["state_noise_scale"]
        w(
            f"| {r0['slip_noise_std']:g} | {'none' if k == 0 else f'{k:g}× default'} | "
            f"{r0['reference']} | "
            + " | ".join(_fmt_abs(grp[c]["max_abs_error"]) for c in CONTROLLERS)
            + " |"
        )

    def case(sn, k, ref, c):
        for r in rows:
            key = (r["slip_noise_std"], r["state_noise_scale"], r["reference"], r["controller"])
            if key == (sn, k, ref, c):
                return r["max_abs_error"]
        return None

    base = case(0.005, 1.0, "scenario", "lf")
    s02 = case(0.02, 1.0, "scenario", "lf")
    s05 = case(0.05, 1.0, "scenario", "lf")
    x10 = case(0.005, 10.0, "scenario", "lf")
    weave = case(0.005, 1.0, "weave", "lf")
    on05 = case(0.05, 1.0, "scenario", "online")
    if None in (base, s02, s05, x10, weave, on05):
        w("\n(The default sensitivity cases were not all run.)\n")
    else:
        w(
            "\nWhat this shows:\n\n"
            "- Without noise every controller tracks exactly: the slip-compensated set-points "
            "cancel the measured slip, and the reference is feasible. The slip profile itself "
            "(its mean, smooth or abrupt) hardly matters because the controllers see it, with a "
            "small error, at every step.\n"
            "- The errors are set mostly by the **slip measurement error**: LF max lateral error "
            f"{base['lateral_m']:.3f} m at std 0.005 (ours), {s02['lateral_m']:.3f} m and "
            f"{s02['orientation_deg']:.1f}° at std 0.02, {s05['lateral_m']:.3f} m and "
            f"{s05['orientation_deg']:.1f}° at std 0.05 — the paper's order of magnitude "
            "(0.10 m, 3.16°) lies in that range. Ten times our pose noise (1 cm, 0.5°) gives "
            f"{x10['lateral_m']:.3f} m.\n"
            "- The trajectory is not the cause: on the fast, tight-turning weave reference "
            f"(below) the LF's max lateral error is {weave['lateral_m']:.3f} m.\n\n"
            "So the paper's LF errors suggest a slip estimate a few percent off (its noise levels "
            "are not published); ours is 0.5 % off (std). With larger slip noise the online tube "
            f"MPC's lateral error is below the LF's ({on05['lateral_m']:.3f} m vs "
            f"{s05['lateral_m']:.3f} m at std 0.05), but not several times smaller: the error "
            "floor is the one-step disturbance (slip error × speed × Ts), which no feedback "
            "cancels within the step it happens in; the MPC only corrects it faster afterwards "
            "than the overdamped LF (ξ = 0.6).\n"
        )

    # ---- horizon sweep
    w("## Horizon sweep (claims 6 and 7)\n")
    w(
        "Closed-loop runs per N"
        + (" on 120-step references" if data["quick"] else " on the full references")
        + ". *feasible*: the QP solved at every step; *sets*: Ẽ_N, every Ũ and Ω ⊖ R_N "
        "non-empty at every step (exact). Cells: feasible / sets / infeasible steps / max "
        "lateral error [m] / step time p99 [ms].\n"
    )
    w(
        "| N | "
        + " | ".join(f"sim. {i + 1} {c}" for i in range(2) for c in ("online", "offline"))
        + " |"
    )
    w("|---|" + "---|" * 4)
    for N in sorted({r["N"] for r in hs["sim1"]}):
        cells = []
        for key in sims:
            for c in ("online", "offline"):
                r = next(x for x in hs[key] if x["N"] == N and x["controller"] == c)
                cells.append(
                    f"{'yes' if r['feasible'] else 'no'} / "
                    f"{'yes' if r['sets_nonempty']['all'] else 'no'} / {r['infeasible_steps']} / "
                    f"{r['max_abs_error']['lateral_m']:.3f} / {r['step_time_ms']['p99']:.2f}"
                )
        w(f"| {N} | " + " | ".join(cells) + " |")
    grow = [
        max(
            r["max_abs_error"]["lateral_m"]
            for r in hs[k]
            if r["controller"] == "online" and r["N"] == n
        )  # fmt: skip
        for k in sims
        for n in (min(r["N"] for r in hs[k]), max(r["N"] for r in hs[k]))
    ]
    w(
        f"\nThe online max lateral error goes from {grow[0]:.3f} m to {grow[1]:.3f} m (sim. 1) and "
        f"from {grow[2]:.3f} m to {grow[3]:.3f} m (sim. 2) between the shortest and the longest "
        "horizon. We did not analyse it further; a likely cause is that the terminal cost Υ of the "
        "design is not the unconstrained cost-to-go of Φ, Λ, so the first move depends on N and "
        "longer horizons correct more gently."
    )
    w(
        "\nWhen the offline QP is infeasible the controller falls back (the previous plan shifted, "
        "then the local gain, scaled into U), so it still runs and still requests admissible "
        "track velocities; it is no longer an MPC.\n"
    )
    w("### Offline tube MPC against its bounding set S = f·E\n")
    w(
        "Feasible at (f, N): every X ⊖ R_i (i ≤ N) and Ω ⊖ R_N non-empty and the QP at e = 0 "
        "solved. Largest N (of those tried) up to which every horizon is feasible:\n"
    )
    w("| f | " + " | ".join(lf_off["sim1"]) + " |\n|---|" + "---|" * len(lf_off["sim1"]))
    for i, key in enumerate(sims):
        w(f"| sim. {i + 1} | " + " | ".join(str(n) for n in lf_off[key].values()) + " |")
    fp = [r["N"] for r in data["sim1"]["bound_sweep"]["fixed_point"] if r["consistent"]]
    sweep = {float(f): n for f, n in lf_off["sim1"].items()}
    exact = [f for f, n in sweep.items() if n == 5]
    above = [f for f, n in sweep.items() if n > 5]
    below = [f for f, n in sweep.items() if n < 5 and (not above or f > max(above))]
    if exact:
        paper_txt = f"is reproduced exactly with f = {', '.join(f'{f:g}' for f in exact)}"
    elif above and below:
        a, c = max(above), min(below)
        paper_txt = f"falls between f = {a:g} (N ≤ {sweep[a]}) and f = {c:g} (N ≤ {sweep[c]})"
    else:
        paper_txt = "is not met by any f we tried"
    w(
        "\nThe self-consistent bound (the smallest box S that contains every R_i built with D(S), "
        f'`bound="fixed_point"`) exists only for N ∈ {fp or "none"}: the variation of ε over '
        "Γ is so large that D(S) outgrows S. Any S is therefore a design choice; with 0.08·E "
        f"the offline controller is feasible up to N = {sweep.get(0.08, '?')} (sim. 1) here. "
        f'The paper\'s "infeasible for N > 5" {paper_txt}: the offline horizon limit measures '
        "the choice of S (not published) more than the method. This sweep tests the QP at e = 0 "
        "on the first step only; the closed-loop sweep above, every step of the run.\n"
    )

    # ---- tightened sets
    w("## Tightened sets online vs offline (claim 5)\n")
    w(
        _head(
            "",
            "N",
            "vol(E)",
            "vol(Ẽ_N) online median [min, max]",
            "vol(Ẽ_N) offline",
            "area(Ũ) online",
            "area(Ũ) offline",
        )
    )
    for i, v in enumerate((v1, v2)):
        eo, ef = v["E_tilde_volume"]["online"], v["E_tilde_volume"]["offline"]
        uo, uf = v["U_tilde_area"]["online"], v["U_tilde_area"]["offline"]
        w(
            f"| sim. {i + 1} | {v['N']} | {v['E_volume']:.3f} | {eo['median']:.3f} "
            f"[{eo['min']:.3f}, {eo['max']:.3f}] | {ef['median']:.3f} [{ef['min']:.3f}, "
            f"{ef['max']:.3f}] | {uo['median']:.2f} [{uo['min']:.2f}, {uo['max']:.2f}] | "
            f"{uf['median']:.2f} [{uf['min']:.2f}, {uf['max']:.2f}] |"
        )
    w(
        "\nUnits: m·m·rad for Ẽ_N, (m/s)·(rad/s) for Ũ (the last set of the horizon, "
        "U_{N-1} ⊖ K R_{N-1}). The online reachable sets use the known A_{k+i} and the adaptive "
        "gains, so R_N is millimetres wide; the offline R_N must also contain the variation set D, "
        "so it is centimetres wide and Ẽ_N is smaller at every step.\n"
    )

    # ---- stress
    st = data["stress"]
    w("## Constraint stress case: a start off the path on fast tight turns\n")
    e0 = st["initial_error"]
    w(
        f"Simulation 1's robot and slip (mean {st['slip']['mean']:.2f}), reference "
        f"{st['reference']}"
        f"; start at x = {st['initial_pose']['x_m']} m, y = {st['initial_pose']['y_m']} m, "
        f"θ = {st['initial_pose']['theta_deg']}° (initial error {e0['longitudinal_m']:+.2f} m "
        f"long., {e0['lateral_m']:+.2f} m lat., {e0['orientation_deg']:+.1f}°: inside E). The "
        "plant clips what it applies to ±2 m/s; the table counts what the controllers *request*.\n"
    )
    w(
        _head(
            "controller",
            "N",
            "steps with requested \\|V\\| > 2 m/s",
            "max requested \\|V\\| [m/s]",
            "state violations",
            "infeasible / fallback steps",
            "max \\|e\\| lat. / long. / orient.",
        )
    )
    for r in st["runs"]:
        w(
            f"| {r['controller']} | {r['N'] or '–'} | {r['track_violation_steps']} | "
            f"{r['max_abs_V_requested']:.2f} | {r['state_violation_steps']} | "
            f"{r['infeasible_steps']} / {r['fallback_steps']} | {_fmt_abs(r['max_abs_error'])} |"
        )
    lf_r = next(r for r in st["runs"] if r["controller"] == "lf")
    tube_bad = sum(r["track_violation_steps"] for r in st["runs"] if r["controller"] != "lf")
    w(
        f"\nThe LF controller asks for {lf_r['max_abs_V_requested']:.2f} m/s "
        f"({lf_r['track_violation_steps']} step(s) beyond the limit"
        + (
            ", and its orientation error then leaves E: "
            f"{lf_r['max_abs_error']['orientation_deg']:.1f}° > 20°"
            if lf_r["state_violation_steps"]
            else ""
        )
        + f"); the tube MPCs request {'nothing' if tube_bad == 0 else f'{tube_bad} steps'} beyond "
        "it: their input sets U_k are built from the limit, for the reference, the slip estimate "
        "and every e_θ in E."
        + "".join(
            f" The offline controller at N = {r['N']} is infeasible at {r['infeasible_steps']} "
            "step(s) and runs on its fallback there."
            for r in st["runs"]
            if r["controller"] == "offline" and r["infeasible_steps"] > 0
        )
        + "\n"
    )
    for p in st["figures"]:
        w(f"![stress case]({_rel(p, root)})\n")

    # ---- Monte Carlo
    w("## Monte Carlo\n")
    mc1 = data["sim1"]["monte_carlo"]
    w(
        f"{data['runs']} seeded runs per simulation (seeds {mc1['seed0']}.."
        f"{mc1['seed0'] + data['runs'] - 1}"
        "), on the simulation's reference: run i has its own slip profile (smooth for even i, "
        "abrupt jumps for odd i, the scenario's mean and spread), its own pose and slip "
        "measurement noise, and after every step an additive pose disturbance at a random vertex "
        "of W (w1, w2 in the robot frame, rotated by the heading; w3 on the heading; "
        "`tubempc.studies.DisturbedPlant`). This comes on top of the noise and the linearisation "
        "mismatch that W is meant to cover alone, so it is harder than the guarantee assumes. "
        "Nothing is asserted; we report.\n"
    )
    w(
        _head(
            "",
            "controller",
            "violations state / track",
            "runs with any",
            "infeasible steps",
            "max \\|e_y\\| p50 / p90 / p99 / max [m]",
            "max \\|e_x\\| p50 / p99 [m]",
            "max \\|e_θ\\| p50 / p99 [°]",
            "RMS e_y p50 [m]",
            "max \\|V\\| max [m/s]",
            "step time max [ms]",
        )
    )
    for i, key in enumerate(sims):
        mc = data[key]["monte_carlo"]
        for c in CONTROLLERS:
            sm = mc["summary"][c]
            ey, ex, et = (
                sm["max_abs_error"][k] for k in ("lateral_m", "longitudinal_m", "orientation_deg")
            )
            w(
                f"| sim. {i + 1} | {c} | {sm['violations']['state']} / "
                f"{sm['violations']['track_velocity']} | {sm['runs_with_violation']} | "
                f"{sm['infeasible_steps']} | {ey['p50']:.3f} / {ey['p90']:.3f} / {ey['p99']:.3f} / "
                f"{ey['max']:.3f} | {ex['p50']:.3f} / {ex['p99']:.3f} | {et['p50']:.2f} / "
                f"{et['p99']:.2f} | {sm['rms_error']['lateral_m']['p50']:.4f} | "
                f"{sm['max_abs_V_requested']['max']:.2f} | {sm['step_time_ms']['max']:.1f} |"
            )
    w(
        f"\nWall time: {data['sim1']['monte_carlo']['wall_time_s']:.0f} s (sim. 1) and "
        f"{data['sim2']['monte_carlo']['wall_time_s']:.0f} s (sim. 2).\n"
    )
    w("## Where we differ, in short\n")
    w(
        "- Our errors are small for every controller because our slip measurement is good "
        "(std 0.005); the paper's noise levels are not published. With a slip error of a few "
        "percent the LF errors reach the paper's.\n"
        "- Our online tube MPC is better than the LF laterally, not several times better; the "
        "online and offline tube MPCs track identically while no tightened constraint binds.\n"
        "- The offline controller's feasible horizon depends on the bounding set S it is built "
        "with, which the paper does not publish; we show the whole sweep.\n"
        "- Step times are from Python with PIQP on the generating machine, not Matlab's LMI and "
        "MPT toolboxes; they are far below Ts either way.\n"
    )
    return "\n".join(L) + "\n"
