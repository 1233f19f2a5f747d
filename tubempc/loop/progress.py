"""Where each robot is along its reference: the plant's re-timing of the path after outages.

The reference of a run is sampled at ``Ts``: sample ``j`` is where the robot should be at step
``j``. Tracked against the clock alone, a robot that is stopped (the plant's safe stop: no
valid command in time) falls behind a reference that keeps moving, and when commands return
its error may have left the state set ``E`` (the tube MPC is then infeasible: fallbacks and
state violations after a fault the system is designed to survive).

:class:`PathProgress` is the documented policy against that: the reference *pauses* while the
robot stands. Each robot has its own reference index ``ref_k``: it advances by one sample per
step in which the robot moved (a command applied, or the last set-points held within the
watchdog) and stays where it is for a step in which the plant stopped the robot. The robot
resumes tracking from the sample where it stopped; the run ends when every robot has reached
the end of its reference (``ref_k == steps``), or after ``max_steps`` steps in all (a run
whose controller never returns still ends). Without outages ``ref_k == k`` throughout: the
same run as before, command for command. The plant publishes ``ref_k`` in every State
(``docs/wire.md``); the controller tracks that sample and the analysis measures the error
against it.
"""

from __future__ import annotations

__all__ = ["PathProgress", "EXTRA_STEPS_FACTOR"]

EXTRA_STEPS_FACTOR = 2
"""A run lasts at most this many times its reference's steps (``max_steps``)."""


class PathProgress:
    """The reference index of each robot of a run (module docstring).

    robots : the robot ids. steps : the reference's steps (the run without outages).
    max_steps : the most steps the run may take in all (default ``EXTRA_STEPS_FACTOR *
    steps``).
    """

    def __init__(self, robots, steps: int, max_steps: int | None = None):
        self.steps = int(steps)
        self.max_steps = EXTRA_STEPS_FACTOR * self.steps if max_steps is None else int(max_steps)
        if self.max_steps < self.steps:
            raise ValueError(f"max_steps {self.max_steps} < steps {self.steps}")
        self.ref_k = {r: 0 for r in robots}
        self.k = 0
        self.paused = {r: 0 for r in robots}  # steps each robot's reference stood still

    def active(self) -> list[str]:
        """The robots still on their way (``ref_k < steps``), in order."""
        return [r for r, j in self.ref_k.items() if j < self.steps]

    @property
    def running(self) -> bool:
        """Is there a step to run: a robot on its way and steps left?"""
        return self.k < self.max_steps and bool(self.active())

    def step(self, stopped: dict[str, bool]) -> None:
        """After step ``k``: advance the reference of every active robot that moved
        (``stopped[r]`` False); a stopped robot's reference stays."""
        for r in self.active():
            if stopped.get(r, False):
                self.paused[r] += 1
            else:
                self.ref_k[r] += 1
        self.k += 1
