"""Monte Carlo: many runs of each controller, each with its own slip profile, noise and
disturbances in ``W`` (:class:`~tubempc.studies.common.DisturbedPlant`)."""

from __future__ import annotations

import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from ..scenario import Scenario, build_reference
from .common import CONTROLLERS, DisturbedPlant, Progress, _artefact, _run, _tick, _truncated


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
