"""The paper's tracked robot under slip as a simulator: :class:`Plant`, stepped by track
set-points — the same simulator behind the plant service and in an in-process run
(:func:`tubempc.sim.run_loop`), so both produce the same states for a scenario and seed."""

from __future__ import annotations

import numpy as np

from ...controllers.base import Observation
from ...robot.error import tracking_error
from ...robot.model import clip_tracks, plant_step
from ...robot.slip import measure
from ...scenario import Scenario, build_reference, build_slip

__all__ = ["Plant"]

_NOISE_TAG = 0x5EED


class Plant:
    """The tracked robot under slip, stepped by track set-points.

    Deterministic for ``(scenario.seed, robot_index)``: the noise streams do not depend on
    the controller or on timing.
    """

    def __init__(self, scenario: Scenario, robot_index: int = 0, seed: int | None = None):
        self.scenario = scenario
        self.ref = build_reference(scenario)
        self.T = len(self.ref)
        self.slip = build_slip(scenario, self.T)
        seed = scenario.seed if seed is None else seed
        self.seed = int(seed)
        self._rng = np.random.default_rng([int(seed), int(robot_index), _NOISE_TAG])
        self.pose = np.asarray(scenario.initial_pose, float).copy()
        self.k = 0
        self.V_applied = np.zeros(2)
        self.t = 0.0

    @property
    def steps(self) -> int:
        """Number of control steps in the run."""
        return self.T - 1

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """(pose_measured (3,), slip_measured (2,)) at the current step."""
        s = self.scenario
        pose_m = self.pose + self._rng.normal(0.0, 1.0, 3) * np.asarray(s.noise.state_std)
        slip_m = measure(self.slip.at(self.k), self._rng, s.slip.measurement_noise_std)
        return pose_m, slip_m

    def observation(self, pose_m: np.ndarray, slip_m: np.ndarray, N: int) -> Observation:
        return Observation(
            k=self.k,
            t=self.k * self.scenario.robot.Ts,
            pose=pose_m,
            slip_measured=slip_m,
            ref=self.ref.window(self.k, N),
        )

    def apply(self, V: np.ndarray) -> np.ndarray:
        """Apply set-points ``V (2,)`` (clipped; non-finite → stop) over one period."""
        r = self.scenario.robot
        V = np.asarray(V, float)
        if V.shape != (2,) or not np.all(np.isfinite(V)):
            V = np.zeros(2)
        Va = clip_tracks(V, r.v_track_max)
        self.pose = plant_step(self.pose, Va, self.slip.at(self.k), r.Ts, r.b, r.substeps)
        self.V_applied = Va
        self.k += 1
        return Va

    def true_error(self) -> np.ndarray:
        return tracking_error(self.pose, self.ref.pose[min(self.k, self.T - 1)])
