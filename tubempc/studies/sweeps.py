"""Sweeps over the design's free choices: the horizon N, the offline tube's bounding set,
and the tightened sets' volumes along a run."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..controllers import make_controller
from ..controllers.base import Observation
from ..controllers.robot import OfflineTubeController, offline_bounding_set
from ..kinds.robot import paper_figures as figures
from ..robot.inputs import input_set_normals
from ..scenario import Scenario, build_reference
from ..sets import Polytope
from ..sim import Plant, SimResult
from .common import Progress, _artefact, _quiet_loop, _tick, _truncated, run_controllers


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
