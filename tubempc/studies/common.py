"""What every study shares: the scenario and its design, the studies' plant
(:class:`DisturbedPlant`), one closed-loop run per controller, progress reporting."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from ..controllers import make_controller
from ..feasibility import StartOutsideWarning
from ..robot.design import design_for
from ..robot.trajectories import Reference
from ..scenario import Scenario, build_reference, build_slip, load_scenario
from ..sim import Plant, SimResult, run_loop

Progress = Callable[[int, int, str], None]
CONTROLLERS = ("online", "offline", "lf")
_DISTURBANCE_TAG = 0xD157


def _tick(progress: Progress | None, done: int, total: int, label: str) -> None:
    if progress is not None:
        progress(done, total, label)


def tqdm_progress():
    """A ``progress(done, total, label)`` callable drawing one tqdm bar per label (tqdm needed)."""
    from tqdm import tqdm  # (optional display: the progress bar)

    bars: dict = {}

    def progress(done: int, total: int, label: str) -> None:
        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = tqdm(total=total, desc=label, leave=True)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return progress


def paper_scenario(name: str | Scenario) -> Scenario:
    """The scenario of a study: a shipped name, a TOML path, or a :class:`Scenario` as is."""
    return load_scenario(name) if isinstance(name, (str, Path)) else name


def _artefact(scenario: Scenario, artefact=None, cache_dir=None):
    if artefact is not None:
        return artefact

    return design_for(scenario, cache_dir)[0]


def _truncated(scenario: Scenario, steps: int | None) -> Scenario:
    if steps is None:
        return scenario
    T = len(build_reference(dataclasses.replace(scenario, trajectory=dataclasses.replace(
        scenario.trajectory, steps=None))))  # fmt: skip
    steps = min(int(steps), T)
    return dataclasses.replace(
        scenario, trajectory=dataclasses.replace(scenario.trajectory, steps=steps)
    )


class DisturbedPlant(Plant):
    """The simulation plant with its own slip profile, noise seed and disturbances in ``W``.

    Parameters
    ----------
    scenario : the scenario (its trajectory and ``seed`` fix the reference).
    run_seed : seed of this run's slip profile, measurement noise and disturbances.
    slip_kind : "smooth" | "abrupt" | "constant" (default: the scenario's).
    disturbance : add, after each step, a pose disturbance at a random vertex of ``W``
        (``(w1, w2)`` in the robot frame rotated by the heading, ``w3`` on the heading).
    reference : optional :class:`~tubempc.robot.trajectories.Reference` replacing the scenario's.
    """

    def __init__(
        self,
        scenario: Scenario,
        run_seed: int | None = None,
        *,
        slip_kind: str | None = None,
        disturbance: bool = False,
        reference: Reference | None = None,
    ):
        super().__init__(scenario, seed=run_seed)
        if reference is not None:
            self.ref = reference
            self.T = len(reference)
        seed = scenario.seed if run_seed is None else int(run_seed)
        slip_spec = scenario.slip if slip_kind is None else dataclasses.replace(
            scenario.slip, kind=slip_kind)  # fmt: skip
        self.slip = build_slip(dataclasses.replace(scenario, seed=seed, slip=slip_spec), self.T)
        self.disturbance = bool(disturbance)
        self._w_rng = np.random.default_rng([seed, _DISTURBANCE_TAG])
        self.w_applied: list[np.ndarray] = []

    def apply(self, V: np.ndarray) -> np.ndarray:
        Va = super().apply(V)
        if self.disturbance:
            w = self._w_rng.choice([-1.0, 1.0], size=3) * self.scenario.W_half  # a vertex of W
            c, s = math.cos(self.pose[2]), math.sin(self.pose[2])
            self.pose = self.pose + np.array([c * w[0] - s * w[1], s * w[0] + c * w[1], w[2]])
            self.w_applied.append(w)
        return Va


def _run(scenario, name, artefact, N=None, plant=None, **kw) -> SimResult:
    ctrl = make_controller(name, scenario, artefact, N, **kw)
    return _quiet_loop(plant if plant is not None else Plant(scenario), ctrl)


def _quiet_loop(plant, ctrl) -> SimResult:
    """:func:`run_loop` without its start warning: the studies run infeasible starts and
    horizons on purpose, and report the fallbacks they cause in their tables."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StartOutsideWarning)
        return run_loop(plant, ctrl)


def run_controllers(
    scenario: Scenario,
    controllers: Iterable[str] = CONTROLLERS,
    *,
    N: int | None = None,
    artefact=None,
    progress: Progress | None = None,
) -> dict[str, SimResult]:
    """One closed-loop run per controller on the same plant seed: ``{name: SimResult}``."""
    controllers = tuple(controllers)
    art = _artefact(scenario, artefact) if any(c != "lf" for c in controllers) else None
    out = {}
    for i, c in enumerate(controllers):
        out[c] = _run(scenario, c, art, N)
        _tick(progress, i + 1, len(controllers), f"runs {scenario.name}")
    return out


# ---------------------------------------------------------------------------------------------
