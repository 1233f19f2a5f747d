"""A system's in-process commands (``tubempc simulate``, ``compare``, ``results`` with
``--system FILE``): the online tube MPC on the system's own plant over seeded runs, the
comparison with its comparators, and the results page. What
:class:`~tubempc.kinds.system.SystemSpec` answers; the CLI prints."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np

from ...artefact import cached_design
from ...controllers.system import SYSTEM_CONTROLLERS
from ...errors import TubeMPCError
from ...loop.lockstep import recorded
from ...systems import StartOutsideWarning, load_system, simulate_system
from .compare import compare_system, format_comparison
from .compare import write_results as write_system_results
from .paper_figures import plot_system_run

__all__ = ["simulate", "simulation_text", "compare", "write_results"]


def _say(quiet: bool):
    return None if quiet else (lambda name: print(f"running {name} ...", file=sys.stderr))


def _check_counts(opts) -> None:
    if opts.runs < 1 or (opts.steps is not None and opts.steps < 1):
        raise TubeMPCError("--runs and --steps must be positive")


def simulate(opts, bar) -> tuple[dict, list[str]]:
    """``opts.controller`` on the system's plant, ``opts.runs`` seeded runs from ``--seed``
    (the first run's metrics, the runs' aggregate; ``--out``: its data, design, metrics and
    figures), and the warnings of infeasible starts."""
    if opts.controller not in SYSTEM_CONTROLLERS:
        raise TubeMPCError(f"--controller {opts.controller} is the robot's; a system runs "
                           f"{', '.join(SYSTEM_CONTROLLERS)}")  # fmt: skip
    _check_counts(opts)
    if opts.seed is not None and opts.seed < 0:
        raise TubeMPCError(f"--seed must be >= 0, got {opts.seed}")
    if getattr(opts, "record", None) and opts.runs != 1:
        raise TubeMPCError(f"--record writes one run, not --runs {opts.runs}")
    system = load_system(opts.system)
    design, cached = cached_design(system.design_problem())
    seed0 = int(opts.seed or 0)
    runs, warned = [], []
    with recorded(getattr(opts, "record", None)) as record, \
            bar(opts.runs * (opts.steps or system.steps), system.name) as b:  # fmt: skip
        for r in range(opts.runs):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", StartOutsideWarning)
                run = simulate_system(system, design=design, horizon=opts.horizon,
                                      steps=opts.steps, seed=seed0 + r,
                                      progress=lambda k, T: b.update(1),
                                      controller=opts.controller, record=record)  # fmt: skip
            warned += [str(w.message) for w in caught if w.category is StartOutsideWarning]
            runs.append(run)
    metrics = runs[0].metrics()
    metrics["design"] = {
        "problem_hash": design.problem_hash,
        "omega_facets": int(design.Omega.A.shape[0]),
        "from_cache": bool(cached),
    }
    if opts.runs > 1:
        metrics["runs"] = _aggregate(runs, seed0)
    if opts.out:
        out = Path(opts.out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "run.npz", t=runs[0].t, x=runs[0].x, u=runs[0].u,
                            theta=runs[0].theta, status=runs[0].status)  # fmt: skip
        design.save(out / "design.json")
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))  # before the figures
        metrics["figures"] = [str(p) for p in plot_system_run(runs[0], design, out)]
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics, list(dict.fromkeys(warned))


def _aggregate(runs, seed0: int) -> dict:
    """Over seeded runs: steps with violations, infeasible QPs and fallbacks, in total."""
    ms = [r.metrics() for r in runs]
    return {
        "count": len(runs),
        "seeds": [seed0, seed0 + len(runs) - 1],
        "constraint_violations": {
            k: sum(m["constraint_violations"][k] for m in ms) for k in ("state", "input", "any")
        },
        "runs_with_violations": sum(m["constraint_violations"]["any"] > 0 for m in ms),
        "infeasible_steps": sum(m["infeasible_steps"] for m in ms),
        "fallback_steps": sum(m["fallback_steps"] for m in ms),
        "step_time_ms_median": float(np.median(np.concatenate([r.step_time_s for r in runs]))
                                     * 1e3),
    }


def simulation_text(m: dict) -> str:
    cv, t = m["constraint_violations"], m["step_time_ms"]
    lines = [
        f"online on {m['system']}: N={m['horizon']}, {m['steps']} steps, seed {m['seed']}, "
        f"Omega {m['design']['omega_facets']} facets",
        "  max |x|: " + ", ".join(f"{v:.4g}" for v in m["max_abs_state"])
        + "; max |u|: " + ", ".join(f"{v:.4g}" for v in m["max_abs_input"]),
        f"  violations: state {cv['state']}, input {cv['input']}; "
        f"infeasible QPs {m['infeasible_steps']}, fallbacks {m['fallback_steps']}",
        f"  step time: median {t['median']:.3f} ms, p99 {t['p99']:.3f} ms, max {t['max']:.3f} ms",
    ]
    if "runs" in m:
        r = m["runs"]
        lines.append(f"  {r['count']} runs (seeds {r['seeds'][0]}..{r['seeds'][1]}): "
                     f"{r['constraint_violations']['any']} steps with violations in "
                     f"{r['runs_with_violations']} runs, {r['infeasible_steps']} infeasible QPs")
    return "\n".join(lines)


def compare(opts, quiet: bool) -> tuple[dict, str]:
    """The online tube MPC and its comparators on the system, over ``--runs`` seeded runs
    (:func:`tubempc.kinds.system.compare.compare_system`): the result and its table."""
    _check_counts(opts)
    result = compare_system(load_system(opts.system), opts.out, runs=opts.runs,
                            seed=int(opts.seed or 0), steps=opts.steps, horizon=opts.horizon,
                            progress=_say(quiet))  # fmt: skip
    return result, format_comparison(result)


def write_results(opts, quick: bool) -> str:
    """The system's results page (its comparison, horizon sweep, tightened-set volumes)."""
    out = getattr(opts, "out", None) or f"runs/{Path(opts.system).stem}-results"
    return str(write_system_results(load_system(opts.system), out, runs=2 if quick else 5,
                     steps=60 if quick else None, progress=_say(False)))  # fmt: skip
