"""The stress case (a weaving reference at the edge of the input set) and the errors'
sensitivity to the noise levels (why our LF errors are smaller than the paper's)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..kinds.robot import paper_figures as figures
from ..robot.error import tracking_error
from ..robot.trajectories import Reference
from ..scenario import Scenario, build_reference
from .common import CONTROLLERS, DisturbedPlant, Progress, _artefact, _run, _tick
from .comparison import _metrics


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
