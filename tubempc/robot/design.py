"""The offline design problem of the tracked robot, built from a scenario, and its cache.

``design_problem(scenario)`` assembles the inputs of (17)-(18) and (25) for the robot:
the four vertex matrices of 𝒜 over Γ (33), ``B``, the weights, ``X = E``, ``W`` and the design
input set ``U`` of :func:`tubempc.robot.inputs.design_input_set`. ``design_for`` computes the
artefact or loads it from a cache directory keyed by the problem's hash.
"""

from __future__ import annotations

from pathlib import Path

from ..artefact import DesignProblem, cached_design, default_cache_dir
from ..sets import Polytope
from .error import A_vertices, B_matrix
from .inputs import design_input_set

__all__ = ["design_problem", "design_for", "default_cache_dir"]


def design_problem(scenario) -> DesignProblem:
    """The robot's :class:`~tubempc.artefact.DesignProblem` for ``scenario``."""
    r, s = scenario.robot, scenario.sets
    m = scenario.controller.matrices()
    E, W = scenario.E_half, scenario.W_half
    return DesignProblem(
        A_vertices=A_vertices(s.gamma[0], s.gamma[1], s.slip_nominal, r.Ts, r.b),
        B=B_matrix(r.Ts),
        Q=m["Q"],
        R=m["R"],
        Phi=m["Phi"],
        Lambda=m["Lambda"],
        X=Polytope.from_box(-E, E),
        W=Polytope.from_box(-W, W),
        U=design_input_set(
            s.gamma[0], s.gamma[1], tuple(s.design_slip_range), r.b, r.v_track_max, float(E[2])
        ),
        meta={"scenario": scenario.name},
    )


def design_for(scenario, cache_dir: str | Path | None = None, *, use_cache: bool = True):
    """The design artefact of ``scenario``: from ``cache_dir/<problem_hash>.json`` or computed.

    Returns ``(artefact, from_cache)``; see :func:`tubempc.artefact.cached_design`.
    """
    return cached_design(design_problem(scenario), cache_dir, use_cache=use_cache)
