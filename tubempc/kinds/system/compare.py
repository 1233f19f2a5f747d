"""Your own system judged as the paper judges the robot: the online tube MPC beside the
offline tube MPC, the linear feedback and the nominal MPC with no tube
(:data:`tubempc.controllers.system.SYSTEM_CONTROLLERS`), over seeded runs of the system's own
plant, in one process (``tubempc compare --system FILE``).

Per controller, over the runs: the largest deviation of each state and input from the
reference, the constraint violations of ``X`` and ``U``, the infeasible and fallback steps, the
cost (:meth:`tubempc.systems.SystemRun.metrics`), the step time, and the size of the nominal
MPC's feasible set at step 0 (a tube MPC's: the fraction of seeded points of ``X`` from which
its QP is feasible, one LP each — exact per point, an estimate of the set's share of ``X``).
A comparator that cannot be built for the system (no fixed gain bounds the offline tube) is
reported with its reason, as the design reports an infeasible problem.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ...artefact import DesignArtefact, cached_design
from ...controllers.system import SYSTEM_CONTROLLERS, SystemObservation, system_controller
from ...errors import DesignError
from ...feasibility import StartOutsideWarning, is_feasible
from ...sets import Polytope
from ...systems.description import System
from ...systems.plant import SystemPlant
from ...systems.run import SystemRun, simulate_system
from .paper_figures import plot_comparison

__all__ = ["compare_system", "format_comparison", "format_sweep", "horizon_sweep",
           "tightened_volumes", "write_results", "FEASIBLE_SAMPLES"]  # fmt: skip

FEASIBLE_SAMPLES = 200
"""Points of ``X`` at which each tube MPC's feasibility at step 0 is tested."""


def _feasible_share(ctrl, system: System, samples: int, seed: int) -> float | None:
    """The share of ``samples`` points drawn uniformly in ``X`` (by rejection from its
    bounding box) from which the nominal QP of ``ctrl`` is feasible at step 0."""
    if not hasattr(ctrl, "core"):
        return None  # the linear feedback solves no QP: it has no feasible set
    rng = np.random.default_rng(seed)
    V = system.X.vertices()
    lo, hi = V.min(axis=0), V.max(axis=0)
    pts = []
    while len(pts) < samples:
        cand = rng.uniform(lo, hi, (4 * samples, system.n))
        pts += [c for c in cand if system.X.contains(c)][: samples - len(pts)]
    _, A_seq, hu_seq, _ = ctrl.step_data(_obs0(system))
    return float(np.mean([is_feasible(ctrl.core, p, A_seq, hu_seq) for p in pts]))


def _obs0(system: System):
    """What the controller sees at step 0 (the plant's own measurement)."""
    x, theta = SystemPlant(system, seed=0).measure()
    return SystemObservation(k=0, x=x, theta=theta)


def compare_system(
    system: System,
    out: str | Path | None = None,
    *,
    runs: int = 5,
    seed: int = 0,
    steps: int | None = None,
    horizon: int | None = None,
    design: DesignArtefact | None = None,
    controllers: tuple[str, ...] = SYSTEM_CONTROLLERS,
    feasible_samples: int = FEASIBLE_SAMPLES,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run every controller of ``controllers`` on ``runs`` seeded runs (``seed``,
    ``seed + 1``, ...) of ``system``; with ``out``, write ``metrics.json``, ``metrics.md``
    and ``compare.png`` there. Returns ``{"system", "runs", "seeds", "horizon", "steps",
    "controllers": {name: summary or {"error": why}}}``."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    S = system.for_run(steps, horizon)
    if design is None:
        design, _ = cached_design(S.design_problem())
    seeds = [seed + r for r in range(runs)]
    result: dict = {"system": S.name, "runs": runs, "seeds": seeds, "horizon": S.horizon,
                    "steps": S.steps, "controllers": {}}  # fmt: skip
    first_runs: dict[str, SystemRun] = {}
    for name in controllers:
        if progress is not None:
            progress(name)
        try:
            ctrl = system_controller(name, S, design, S.horizon)
        except DesignError as e:
            result["controllers"][name] = {"error": str(e)}
            continue
        with warnings.catch_warnings():  # (a start outside: in the summary, feasible_start)
            warnings.simplefilter("ignore", StartOutsideWarning)
            done = [simulate_system(S, design=design, seed=sd, controller=name) for sd in seeds]
        first_runs[name] = done[0]
        result["controllers"][name] = _summary(done, _feasible_share(ctrl, S, feasible_samples,
                                                                      seed))  # fmt: skip
    tubes = {k: r for k, r in first_runs.items() if k in ("online", "offline")}
    if tubes:
        result["tightened_volumes"] = tightened_volumes(tubes)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(result, indent=2))
        (out / "metrics.md").write_text(format_comparison(result) + "\n")
        if first_runs:
            try:
                result["figures"] = [str(plot_comparison(first_runs, out / "compare.png"))]
            except Exception as e:  # noqa: BLE001 - a figure must not lose the numbers
                result["figures"] = [f"compare.png failed: {type(e).__name__}: {e}"]
    return result


def _summary(done: list[SystemRun], feasible: float | None) -> dict:
    mets = [r.metrics() for r in done]
    times = np.concatenate([r.step_time_s for r in done]) * 1e3
    return {
        "max_abs_state": np.max([m["max_abs_state"] for m in mets], axis=0).tolist(),
        "max_abs_input": np.max([m["max_abs_input"] for m in mets], axis=0).tolist(),
        "constraint_violations": {
            k: int(sum(m["constraint_violations"][k] for m in mets))
            for k in ("state", "input", "any")
        },
        "runs_with_violations": int(sum(m["constraint_violations"]["any"] > 0 for m in mets)),
        "infeasible_steps": int(sum(m["infeasible_steps"] for m in mets)),
        "fallback_steps": int(sum(m["fallback_steps"] for m in mets)),
        "cost": {"mean": float(np.mean([m["cost"] for m in mets])),
                 "max": float(np.max([m["cost"] for m in mets]))},  # fmt: skip
        "step_time_ms": {"median": float(np.median(times)),
                         "p99": float(np.percentile(times, 99))},  # fmt: skip
        "feasible_share_of_X": feasible,
        "feasible_start": bool(all(m["feasible_start"] for m in mets)),
    }


def format_comparison(result: dict) -> str:
    """A Markdown table of :func:`compare_system`'s result, and why a comparator is missing."""
    lines = [
        f"# {result['system']}: the online tube MPC and its comparators",
        "",
        f"{result['runs']} seeded run(s) (seeds {result['seeds'][0]}..{result['seeds'][-1]}), "
        f"{result['steps']} steps, N = {result['horizon']}.",
        "",
        "| controller | violations X / U (runs) | infeasible | fallback | cost (mean) "
        "| max abs(x − x_ref) | max abs(u − u_ref) | step [ms] median | feasible share of X |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    missing = []
    for name, c in result["controllers"].items():
        if "error" in c:
            missing.append(f"- **{name}**: {c['error']}")
            lines.append(f"| {name} | — | — | — | — | — | — | — | cannot be built |")
            continue
        v = c["constraint_violations"]
        share = "—" if c["feasible_share_of_X"] is None else f"{c['feasible_share_of_X']:.2f}"
        lines.append(
            f"| {name} | {v['state']} / {v['input']} ({c['runs_with_violations']}) "
            f"| {c['infeasible_steps']} | {c['fallback_steps']} | {c['cost']['mean']:.4g} "
            f"| {', '.join(f'{x:.3g}' for x in c['max_abs_state'])} "
            f"| {', '.join(f'{x:.3g}' for x in c['max_abs_input'])} "
            f"| {c['step_time_ms']['median']:.3f} | {share} |"
        )
    if missing:
        lines += ["", *missing]
    vol = result.get("tightened_volumes")
    if vol and vol.get("share_of_X"):
        parts = [f"{k} median {v['median']:.3g} (min {v['min']:.3g}, max {v['max']:.3g})"
                 for k, v in vol["share_of_X"].items()]  # fmt: skip
        lines += ["", "Volume of the tightened X ⊖ R_N as a share of X's, over seed "
                  f"{result['seeds'][0]}'s run: " + "; ".join(parts) + "."]  # fmt: skip
        if "online_at_least_offline_every_step" in vol:
            verdict = "yes" if vol["online_at_least_offline_every_step"] else "no"
            lines.append(f"The online tube leaves at least the offline's at every step: {verdict}.")
    lines += ["", "online: the paper's online tube MPC; offline: the offline tube MPC (a fixed "
              "gain, the tube computed once); lf: the linear feedback of the gain (23) alone; "
              "nominal: the nominal MPC with no tube. The feasible share is the fraction of "
              "seeded points of X from which the controller's QP is feasible at step 0 (the "
              "linear feedback has none)."]  # fmt: skip
    return "\n".join(lines)


def horizon_sweep(
    system: System,
    horizons=(1, 2, 3, 5, 8, 10, 15, 20),
    controllers: tuple[str, ...] = ("online", "offline"),
    *,
    design: DesignArtefact | None = None,
    seed: int = 0,
    steps: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """One closed-loop run of each tube controller per horizon ``N`` (the paper's horizon
    sweep, online against offline): per row ``feasible`` (the QP solved at every step),
    ``infeasible_steps``, ``fallback_steps``, the violations and the median step time; a
    controller that cannot be built at that horizon has its reason (``error``) instead."""
    S0 = system.for_run(steps)
    if design is None:
        design, _ = cached_design(S0.design_problem())
    rows = []
    for N in [int(n) for n in horizons]:
        S = system.for_run(steps, N)
        for name in controllers:
            if progress is not None:
                progress(f"{name} N={N}")
            try:
                system_controller(name, S, design, N)
            except DesignError as e:
                rows.append({"controller": name, "N": N, "error": str(e)})
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", StartOutsideWarning)
                met = simulate_system(S, design=design, seed=seed, controller=name).metrics()
            rows.append({
                "controller": name, "N": N,
                "feasible": met["infeasible_steps"] == 0,
                "infeasible_steps": met["infeasible_steps"],
                "fallback_steps": met["fallback_steps"],
                "constraint_violations": met["constraint_violations"]["any"],
                "step_time_ms": met["step_time_ms"]["median"],
            })  # fmt: skip
    return {"system": S0.name, "steps": S0.steps, "seed": seed, "rows": rows}


def tightened_volumes(runs: dict[str, SystemRun]) -> dict:
    """The volume of ``X ⊖ R_N`` at every step of each run (``runs``: controller name → run;
    exact, from the vertices of ``{x : A x <= b - what the tube takes}``), as a share of
    ``X``'s volume: median, min and max per controller, and whether the online tube's set is
    at least the offline's at every step (the paper's claim)."""
    first = next(iter(runs.values()))
    S = first.system
    vol_X = S.X.volume()
    shares = {}
    for name, run in runs.items():
        v = []
        for t in run.tightening:
            if not np.all(np.isfinite(t)):
                v.append(np.nan)
                continue
            P = Polytope(S.X.A, S.X.b - t)
            v.append(0.0 if P.is_empty() else P.volume() / vol_X)
        shares[name] = np.array(v, float)
    out = {"X_volume": float(vol_X), "share_of_X": {
        k: {"median": float(np.nanmedian(v)), "min": float(np.nanmin(v)),
            "max": float(np.nanmax(v))} for k, v in shares.items() if np.isfinite(v).any()}}
    if "online" in shares and "offline" in shares:
        a, b = shares["online"], shares["offline"]
        T = min(len(a), len(b))
        ok = np.isfinite(a[:T]) & np.isfinite(b[:T])
        out["online_at_least_offline_every_step"] = bool(np.all(a[:T][ok] >= b[:T][ok] - 1e-12))
    return out


def format_sweep(sweep: dict) -> str:
    """A Markdown table of :func:`horizon_sweep`'s rows."""
    lines = ["| controller | N | feasible at every step | infeasible | fallback | violations "
             "| step [ms] median |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in sweep["rows"]:
        if "error" in r:
            lines.append(f"| {r['controller']} | {r['N']} | cannot be built | — | — | — | — |")
            continue
        lines.append(f"| {r['controller']} | {r['N']} | {'yes' if r['feasible'] else 'no'} "
                     f"| {r['infeasible_steps']} | {r['fallback_steps']} "
                     f"| {r['constraint_violations']} | {r['step_time_ms']:.3f} |")  # fmt: skip
    return "\n".join(lines)


def write_results(system: System, out: str | Path, *, runs: int = 5, seed: int = 0,
                  steps: int | None = None, horizons=(1, 2, 3, 5, 8, 10, 15, 20),
                  progress: Callable[[str], None] | None = None) -> Path:  # fmt: skip
    """``results --system``: the paper's claims page for ``system`` — the comparison of
    :func:`compare_system` (with ``compare.png``), the horizon sweep online against offline,
    the tightened sets' volumes — as ``results.md`` in ``out`` (with ``results.json``)."""
    out = Path(out)
    S = system.for_run(steps)
    design, _ = cached_design(S.design_problem())
    comp = compare_system(S, out, runs=runs, seed=seed, design=design, progress=progress)
    sweep = horizon_sweep(system, horizons, design=design, seed=seed, steps=steps,
                          progress=progress)  # fmt: skip
    online = [r["N"] for r in sweep["rows"] if r["controller"] == "online" and r.get("feasible")]
    offline = [r["N"] for r in sweep["rows"]
               if r["controller"] == "offline" and r.get("feasible")]  # fmt: skip
    text = [
        f"# {S.name}: the paper's claims, measured on this system",
        "",
        "Generated by `tubempc results --system`; every number below is a run of this "
        "system's own plant in one process (the services give the same numbers bit for bit).",
        "",
        "## The online tube MPC against its comparators",
        "",
        format_comparison(comp).split("\n", 2)[2].strip(),
        "",
        "![compare](compare.png)",
        "",
        "## Horizons: where each tube MPC stays feasible",
        "",
        format_sweep(sweep),
        "",
        f"Feasible at every step: online at N = {online or 'none'}; offline at "
        f"N = {offline or 'none'} (the paper's claim: the online tube MPC stays feasible where "
        "the offline one does not).",
        "",
    ]
    (out / "results.md").write_text("\n".join(text))
    (out / "results.json").write_text(json.dumps({"comparison": comp, "horizon_sweep": sweep},
                                                 indent=2))  # fmt: skip
    return out / "results.md"
