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

from ..artefact import DesignArtefact, cached_design
from ..controllers.system import SYSTEM_CONTROLLERS, system_controller
from ..errors import DesignError
from ..feasibility import StartOutsideWarning, is_feasible
from .description import System
from .run import SystemRun, simulate_system

__all__ = ["compare_system", "format_comparison", "FEASIBLE_SAMPLES"]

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
    from ..controllers.system import SystemObservation
    from .plant import SystemPlant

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
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(result, indent=2))
        (out / "metrics.md").write_text(format_comparison(result) + "\n")
        if first_runs:
            from ..analysis.system_figures import plot_comparison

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
    lines += ["", "online: the paper's online tube MPC; offline: the offline tube MPC (a fixed "
              "gain, the tube computed once); lf: the linear feedback of the gain (23) alone; "
              "nominal: the nominal MPC with no tube. The feasible share is the fraction of "
              "seeded points of X from which the controller's QP is feasible at step 0 (the "
              "linear feedback has none)."]  # fmt: skip
    return "\n".join(lines)
