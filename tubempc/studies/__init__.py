"""Studies of the paper's section 4: comparison, horizon sweep, tightened sets, stress, Monte Carlo.

A package by study: :mod:`~tubempc.studies.common` (the scenario and its design, the studies'
plant, one run per controller, progress), :mod:`~tubempc.studies.comparison`,
:mod:`~tubempc.studies.sweeps` (horizon, offline bounding set, tightened-set volumes),
:mod:`~tubempc.studies.stress` (the stress case, noise sensitivity),
:mod:`~tubempc.studies.monte_carlo`, and :mod:`~tubempc.studies.results` (``docs/results.md``:
a template, ``results.md.in``, and one function per claim of the paper). Every name is here
too.

Every study runs in one process on the in-process closed loop (:mod:`tubempc.sim`), returns plain
JSON-able dicts, and takes an optional ``progress(done, total, label)`` callable, called after
each unit of work (one closed-loop run, one horizon, ...) with the running count, so that a CLI
can drive a progress bar per ``label`` (:func:`tqdm_progress` makes one with tqdm).

:func:`write_results_md` is the one command behind ``docs/results.md``
(``tubempc results --out DIR [--quick]``).

Scenario used by every study: :func:`paper_scenario` — the shipped scenario, whose design
input set covers slip estimates ``[0, 0.1]`` (over ``[0, 0.2]`` the terminal set Ω of (25) is
empty for the robot; over ``[0, 0.1]`` it converges in 4 iterations).

Monte-Carlo plant (:class:`DisturbedPlant`): the plant of :mod:`tubempc.sim`, with the true slip
profile of the run's own seed and kind, and after every step an additive pose disturbance at a
random vertex of ``W``: ``(w1, w2)`` are taken in the robot frame and rotated by the heading into
the world frame, ``w3`` is added to the heading. This comes on top of the pose and slip
measurement noise and of the linearisation mismatch, which the design's ``W`` is meant to cover
alone, so it is a harder test than the tube's guarantee assumes.
"""

from .common import (
    CONTROLLERS,
    DisturbedPlant,
    Progress,
    paper_scenario,
    run_controllers,
    tqdm_progress,
)
from .comparison import compare, metrics_table
from .monte_carlo import monte_carlo
from .results import render_results_md, write_results_md
from .stress import DEFAULT_NOISE_CASES, noise_sensitivity, stress_case, weave_reference
from .sweeps import horizon_sweep, offline_bound_sweep, tightened_set_volumes

__all__ = [
    "paper_scenario",
    "tqdm_progress",
    "DisturbedPlant",
    "run_controllers",
    "compare",
    "metrics_table",
    "horizon_sweep",
    "offline_bound_sweep",
    "tightened_set_volumes",
    "weave_reference",
    "stress_case",
    "noise_sensitivity",
    "monte_carlo",
    "write_results_md",
    "render_results_md",
    "CONTROLLERS",
    "DEFAULT_NOISE_CASES",
    "Progress",
]
