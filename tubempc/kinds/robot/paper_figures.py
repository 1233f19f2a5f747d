"""The robot's figures as PNG files: the analogues of the paper's figures 2-9 (section 4)
for ``compare`` and the studies, and the figures of one ``simulate --out`` run. They are the
one set of :mod:`tubempc.kinds.robot.figures` (the report of a recording draws the same),
over runs (:class:`tubempc.sim.SimResult`) keyed by controller name.

Each function writes its PNG and returns the path:

- :func:`plot_trajectories` — reference and followed paths, and the slip profile (figs. 2, 6);
- :func:`plot_errors` — ``e_x``, ``e_y``, ``e_θ`` against the travelled distance (figs. 3, 7);
- :func:`plot_tracks` — requested track set-points with the limits ``±v_max`` (figs. 4, 8);
- :func:`plot_tightened_sets` — ``Ẽ_N = E ⊖ R_N`` and ``Ũ`` online vs offline (figs. 5, 9);
- :func:`plot_run` — the figures of one ``simulate --out`` run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...analysis.drawing import box_volumes, representative_step, save_png
from ...scenario import build_reference
from ...sets import Polytope
from . import figures as _figures
from .figures import STYLE, Frame

__all__ = [
    "STYLE",
    "plot_trajectories",
    "plot_errors",
    "plot_tracks",
    "plot_tightened_sets",
    "plot_run",
    "box_volumes",
    "polygon_areas",
    "representative_step",
    "original_input_offsets",
]

DPI = 120


def _save(fig, path) -> Path:
    return save_png(fig, path, DPI)


def _labels(results: dict, field: str) -> dict:
    """Legend labels; a curve equal to an earlier one (within 0.1 %) says so."""
    pen = _figures.Pens(results)
    return {name: pen(name, same=field)["label"] for name in results}


def plot_trajectories(results: dict, path) -> Path:
    """Reference (dashed) and followed paths, equal axes, and the slip of both tracks (figs. 2,
    6): the true slip (lines) and the controller's noisy measurement (dots) of the first
    result (every controller of a comparison runs on the same slip profile and seed)."""
    return _save(_figures.fig_trajectory(results), path)


def plot_errors(results: dict, path, e_max=None) -> Path:
    """Tracking errors ``e_x``, ``e_y`` [m] and ``e_θ`` [deg] against distance (figs. 3, 7).

    ``e_max (3,)`` the half-widths of E [m, m, rad]: drawn as light bands when the errors reach at
    least a third of them, otherwise written in the panel (the band would flatten the curves).
    """
    frame = Frame(E_half=None if e_max is None else np.asarray(e_max, float))
    return _save(_figures.fig_errors(results, frame), path)


def plot_tracks(results: dict, path, v_max: float, t_max: float | None = None) -> Path:
    """Requested track set-points ``V_R``, ``V_L`` against time with ``±v_max`` (figs. 4, 8).

    The dashed line is the reference track velocity (ground speed, no slip); set-points above it
    compensate the slip. Steps whose request is beyond the limit are marked with a cross.
    ``t_max`` [s] shows only the start of the run (a transient).
    """
    return _save(_figures.fig_tracks(results, Frame(v_max=float(v_max)), t_max=t_max), path)


def polygon_areas(H: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Areas ``(T,)`` of the polygons ``{u : H u <= b_k}`` for offsets ``(T, r)`` (exact)."""
    return np.array([Polytope(H, b).volume() for b in np.atleast_2d(offsets)])


def original_input_offsets(result, scenario, k: int) -> np.ndarray:
    """Offsets (4,) of ``U_{k+N-1}`` as the controller built it at step ``k`` (rows
    ``input_set_normals(b)[:4]``): the reference at ``k+N-1``, the slip measured at ``k``
    (:func:`tubempc.kinds.robot.figures.input_offsets`)."""
    return _figures.input_offsets(result, Frame.of(scenario), k)


def _frame(scenario) -> Frame:
    return Frame.of(scenario, build_reference(scenario))


def plot_tightened_sets(online, offline, scenario, path) -> Path:
    """``Ẽ_N = E ⊖ R_N`` and ``Ũ`` of the online and offline tube MPC (figs. 5, 9).

    Parameters
    ----------
    online, offline : SimResult of the two tube controllers (same scenario and N).
    scenario : the Scenario (E, b, v_max).

    The boxes ``Ẽ_N`` come from ``tightened_x_b`` (rows ``[I; -I]``), projected on
    ``(e_x, e_y)`` and ``(e_x, e_θ)``; ``Ũ`` are polygons from the H-representation with rows
    ``input_set_normals(b)[:4]`` and offsets ``tightened_u_b``, beside the original ``U`` of the
    same step. The step shown is the median-volume step of the online run (both controllers at
    that step); dashed and dotted boxes are the smallest and largest offsets over the run.
    """
    results = {"online": online, "offline": offline}
    if _figures.tube_names(results)[1] is None:
        raise ValueError("no result carries tightened sets (tube controllers only)")
    return _save(_figures.fig_sets(results, _frame(scenario)), path)


#: the file name of each of the run view's figures (``simulate --out``)
_RUN_FILES = {"trajectory": "trajectory", "errors": "errors", "tracks": "tracks",
              "tube": "tube", "sets": "tightened_sets", "solver": "solver"}  # fmt: skip


def plot_run(result, scenario, out_dir) -> list[Path]:
    """The figures of one run (``tubempc simulate --out DIR``): the run view's
    (:data:`tubempc.kinds.robot.figures.RUN_FIGURES`: trajectory, errors, tracks, tube,
    tightened sets, solver; the tube's two only for a tube MPC), as
    ``<controller>_<figure>.png``."""
    out = Path(out_dir)
    name = result.controller
    results = {name: result}
    frame = _frame(scenario)
    tube = _figures.tube_names(results)[1] is not None
    return [_save(func(results, frame), out / f"{name}_{_RUN_FILES[stem]}.png")
            for stem, _title, func, _caption in _figures.RUN_FIGURES
            if tube or stem not in ("tube", "sets")]  # fmt: skip
