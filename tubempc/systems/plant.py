"""A system's own plant, simulated: what the in-process run and the plant service step.

``x_{k+1} = A(theta_k) x_k + B u_k + w_k`` with the system's true parameter schedule and a
disturbance drawn in ``W`` (uniformly in a box; for an H-representation, a random convex
combination of its vertices). The plant measures ``x_k`` and ``theta_k`` exactly. A seed makes
a run repeatable: agent 0 of a fleet draws the disturbances of ``simulate_system(seed=seed)``,
agent ``i`` its own stream.
"""

from __future__ import annotations

import numpy as np

from ..tube import TubeW
from .description import System

__all__ = ["SystemPlant", "disturbance_sampler"]


def disturbance_sampler(W, rng):
    """Uniform in a box (on the zonotope form the tube uses for it); for another polytope, a
    random convex combination of its vertices."""
    tw = TubeW.from_polytope(W)
    if tw.is_zonotope:  # a box: its generators are axis-aligned half-widths
        G = tw.generators
        return lambda: tw.center + G @ rng.uniform(-1.0, 1.0, G.shape[1])
    V = tw.vertices
    return lambda: rng.dirichlet(np.ones(len(V))) @ V


class SystemPlant:
    """The plant of one agent of ``system`` (already :meth:`System.for_run` for its run).

    ``k`` is the step the plant is at, ``x`` its state, ``u_applied`` the last input (empty
    before the first). :meth:`measure` gives ``(x, theta)`` at ``k``; :meth:`apply` steps it.
    """

    def __init__(self, system: System, *, seed: int = 0, index: int = 0):
        self.system = S = system
        self.seed, self.index = int(seed), int(index)
        self.steps = S.steps
        rng = np.random.default_rng(int(seed) if index == 0 else [int(seed), int(index)])
        self._draw_w = disturbance_sampler(S.W, rng)
        self._theta = S.schedule.at(np.arange(S.steps))
        self.x = np.asarray(S.x0, float).copy()
        self.k = 0
        self.u_applied = np.empty(0)

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    def theta(self, k: int | None = None) -> np.ndarray:
        """The true parameter at step ``k`` (the current one by default)."""
        k = self.k if k is None else k
        return self._theta[min(max(k, 0), len(self._theta) - 1)]

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x (n,), theta (p,))`` at the current step (exact)."""
        return self.x.copy(), self.theta().copy()

    def safe_input(self, ref_k: int | None = None) -> np.ndarray:
        """The input of a safe stop: the reference input (zero without a reference)."""
        return np.asarray(self.system.reference(self.k if ref_k is None else ref_k)[1], float)

    def apply(self, u) -> np.ndarray:
        """Apply ``u (m,)`` over one step (a non-finite or misshapen one: the safe input)."""
        S = self.system
        u = np.asarray(u, float)
        if u.shape != (S.m,) or not np.all(np.isfinite(u)):
            u = self.safe_input()
        self.x = S.A(self.theta()) @ self.x + S.B @ u + self._draw_w()
        self.u_applied = u
        self.k += 1
        return u
