"""The robot's in-process commands (``tubempc simulate``, ``compare``, ``results`` on a
scenario): one controller on the scenario's plant, the paper's comparison, and
``docs/results.md``. What :class:`~tubempc.kinds.robot.RobotSpec` answers; the CLI prints."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from ...controllers import NAMES, make_controller
from ...errors import TubeMPCError
from ...loop.lockstep import recorded
from ...robot.design import design_for
from ...scenario import load_scenario
from .paper_figures import plot_run
from .plant import Plant
from .run import run_loop

__all__ = ["simulate", "simulation_text", "compare", "write_results"]


def _scenario(opts):
    s = load_scenario(getattr(opts, "scenario", None) or "challenging")
    if getattr(opts, "seed", None) is not None:
        s = dataclasses.replace(s, seed=int(opts.seed))
    if getattr(opts, "horizon", None) is not None:
        s = dataclasses.replace(s, controller=dataclasses.replace(s.controller,
                                                                  N=int(opts.horizon)))  # fmt: skip
    return s


def simulate(opts, bar) -> tuple[dict, list[str]]:
    """``opts.controller`` on the scenario's plant: its metrics (``--out``: the run's data,
    metrics and figures written there) and no warnings. ``bar(total, desc)`` is a progress
    bar (a context manager with ``update``)."""
    if getattr(opts, "steps", None) is not None or getattr(opts, "runs", 1) != 1:
        raise TubeMPCError("--steps and --runs are options of --system runs")
    if opts.controller not in NAMES:
        raise TubeMPCError(f"--controller {opts.controller} is a system's; the robot runs "
                           f"{', '.join(NAMES)}")  # fmt: skip
    scenario = _scenario(opts)
    artefact = design_for(scenario)[0] if opts.controller != "lf" else None
    ctrl = make_controller(opts.controller, scenario, artefact)
    plant = Plant(scenario)
    with recorded(getattr(opts, "record", None)) as record, \
            bar(plant.steps, f"{scenario.name}/{opts.controller}") as b:  # fmt: skip
        result = run_loop(plant, ctrl, progress=b.update, record=record,
                          design_hash=artefact.content_hash if artefact is not None else "")
    metrics = result.metrics(scenario)
    if getattr(opts, "out", None):
        out = Path(opts.out)
        out.mkdir(parents=True, exist_ok=True)
        result.save(out / f"{scenario.name}-{opts.controller}.npz")
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        metrics["figures"] = [str(p) for p in plot_run(result, scenario, out)]
    return metrics, []


def simulation_text(m: dict) -> str:
    mx, rms = m["max_abs_error"], m["rms_error"]
    cv, t = m["constraint_violations"], m["step_time_ms"]
    return "\n".join([
        f"{m['controller']} on {m.get('scenario', '?')}: N={m['horizon']}, {m['steps']} steps, "
        f"{m['distance_m']:.1f} m",
        f"  max |e|: {mx['longitudinal_m']:.4f} m, {mx['lateral_m']:.4f} m, "
        f"{mx['orientation_deg']:.3f} deg",
        f"  rms  e : {rms['longitudinal_m']:.4f} m, {rms['lateral_m']:.4f} m, "
        f"{rms['orientation_deg']:.3f} deg",
        f"  violations: state {cv['state']}, track velocity {cv['track_velocity']}; "
        f"infeasible QPs {m['infeasible_steps']}, fallbacks {m['fallback_steps']}",
        f"  step time: median {t['median']:.3f} ms, p99 {t['p99']:.3f} ms, max {t['max']:.3f} ms",
    ])  # fmt: skip


def compare(opts, quiet: bool) -> tuple[dict, str]:
    """Online, offline and LF on the scenario (:func:`tubempc.studies.compare`): the result
    and its table (``metrics.md``)."""
    from ... import studies  # (imported when asked: ~50 ms the services need not pay)

    if getattr(opts, "runs", 1) != 1 or getattr(opts, "steps", None) is not None:
        raise TubeMPCError("--runs and --steps are options of --system comparisons")
    result = studies.compare(_scenario(opts), opts.out,
                             progress=None if quiet else studies.tqdm_progress())  # fmt: skip
    return result, (Path(opts.out) / "metrics.md").read_text()


def write_results(opts, quick: bool) -> str:
    """``docs/results.md`` (or ``--out``'s): every study of the paper."""
    from ... import studies  # (imported when asked: ~50 ms the services need not pay)

    out = getattr(opts, "out", None) or "docs"
    studies.write_results_md(out, quick=quick, progress=studies.tqdm_progress())
    return str(out)
