"""Online, offline and LF on one scenario: their metrics, figures and tables (the paper's
figures 3-6 and its comparison)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..kinds.robot import paper_figures as figures
from ..scenario import Scenario
from ..sim import SimResult
from .common import CONTROLLERS, Progress, run_controllers
from .sweeps import tightened_set_volumes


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
