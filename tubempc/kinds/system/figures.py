"""A system's figures of a recorded run, what :meth:`~tubempc.kinds.system.SystemSpec.figures`
draws for the report: the same as ``simulate --system --out``
(:mod:`tubempc.kinds.system.paper_figures`), from the plant's record of its first agent."""

from __future__ import annotations

import tempfile

from ...analysis.drawing import new_figure, note, png_bytes
from ...analysis.load import RunLog
from ...artefact import cached_design
from ...wire.keys import robot_order
from .paper_figures import plot_system_run

__all__ = ["SYSTEM_FIGURES", "system_figures"]

DPI = 110


SYSTEM_FIGURES = {
    "states": ("States", "Each state's deviation from the reference, against the bounds of X."),
    "inputs": ("Inputs", "The inputs the plant applied, against the bounds of U."),
    "parameters": ("Parameters", "The scheduling parameters the plant measured, in their box."),
    "tube": ("Tube", "What the tube takes from each bound of X at the horizon's end (26)."),
    "sets": ("Sets", "X, the tightened X, Ω, the feasible set of the nominal MPC at step 0 and "
             "the states of the run (for more than two states: projected on pairs of them)."),
}


def system_figures(run: RunLog, design=None) -> list[tuple[str, str, str, bytes]]:
    """The figures of a system's recording (of its first agent, from the plant's record):
    the same as ``simulate --system --out``; ``design`` for the sets figure (default: the
    system's design, from the cache or computed)."""
    agents = sorted(run.robots, key=robot_order)
    if not agents:
        fig = note(new_figure((9.5, 2.0), DPI), "no agent")
        return [("states", "States", "", png_bytes(fig, DPI))]
    if design is None:
        design, _ = cached_design(run.system.design_problem())
    captions = dict(SYSTEM_FIGURES)
    if run.system.x_ref is None:  # no reference: the states themselves, not deviations
        captions["states"] = ("States", "Each state against the bounds of X.")
    with tempfile.TemporaryDirectory() as tmp:
        paths = plot_system_run(run.recorded_run(agents[0]), design, tmp)
        return [(p.stem, *captions.get(p.stem, (p.stem, "")), p.read_bytes()) for p in paths]
