"""The loop in one process: the plant's rules and the controller's, with the wire's bytes
between them — what the plant service and a controller service do over the bus in lockstep,
without one.

Each step, :class:`Lockstep` has the plant (:class:`~tubempc.loop.plant.PlantSteps`) publish
every agent's state, encodes it, hands the bytes to the controller's session
(:class:`~tubempc.loop.session.ControllerSession`: which state to answer, the observation,
the controller), steps the batch (:class:`~tubempc.controllers.fleet.FleetStepper`), turns
the answers into the wire's commands and diagnostics, encodes each command into the plant's
inbox and has the plant apply what its policy decides. The in-process simulations
(``tubempc simulate``: :func:`tubempc.sim.run_loop`; ``compare``, the studies) run this loop,
so what they compute is what the services compute, by the same code on the same bytes, and
every message of the run is at hand (:class:`LoopStep`) for a record of it.

In one process a failure is the caller's to see: a state the controller refuses, a
controller that raises, are raised (the services count and log them instead); a command the
wire refuses (a non-finite input) is no command, and the plant stops the agent, as it would
over the bus.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from ..controllers.fleet import FleetStepper
from ..errors import TubeMPCError
from ..wire import keys
from ..wire import messages as m
from .plant import Decision, PlantSteps
from .session import ControllerSession, ControllerStats

__all__ = ["Lockstep", "LoopStep"]


@dataclass(frozen=True, slots=True)
class LoopStep:
    """One agent's step ``k`` as the loop ran it: the ``state`` the plant published (as the
    controller decoded it), the controller's own ``answer`` (what the wire does not carry
    too: a system's flags), the ``command`` the plant took and its ``diagnostics`` (``None``
    when there was none: the plant stopped the agent), the plant's ``decision`` (its
    ``V`` the input applied before the plant's own clipping), and ``final``, the state the
    agent published last when this step brought it to the end of its reference."""

    agent: str
    k: int
    state: m.Message
    answer: object | None
    command: m.Message | None
    diagnostics: m.Message | None
    decision: Decision
    final: m.Message | None = None


def _no_new_controller():
    raise TubeMPCError("the in-process loop serves only the controllers it was given")


class Lockstep:
    """A run of ``spec`` in one process: ``plants`` (agent → simulator) and ``controllers``
    (agent → its controller) for ``steps`` steps of the reference (the run's by default);
    ``stepper`` steps the batches (a :class:`~tubempc.controllers.fleet.FleetStepper`);
    ``diagnostics``: build each command's :class:`~tubempc.wire.messages.Diagnostics` too
    (a caller that reads the controllers' own answers needs none: a third of the wire's cost
    per step)."""

    def __init__(self, spec, plants: dict, controllers: dict, *, steps: int | None = None,
                 stepper: FleetStepper | None = None, diagnostics: bool = True):  # fmt: skip
        self.diag_every = 1 if diagnostics else 1 << 62
        self.plant = PlantSteps(spec, list(plants), spec.steps if steps is None else steps,
                                "lockstep", plants=dict(plants))  # fmt: skip
        self.stats = ControllerStats()
        self.session = ControllerSession(spec, _no_new_controller, self.stats,
                                         ready_made=controllers)  # fmt: skip
        self.stepper = stepper if stepper is not None else FleetStepper()
        self.session.announce(m.encode(self.plant.run_info(time.time_ns())))

    @property
    def running(self) -> bool:
        return self.plant.progress.running

    def step(self, before=None) -> list[LoopStep]:
        """One step of every agent still on its way; ``before(k, batch)`` is called with the
        planned :class:`~tubempc.loop.session.Batch` before it is stepped (its
        ``observations`` are what each controller is about to see)."""
        plant, sess = self.plant, self.session
        k = plant.progress.k
        plant.inbox.begin(k)
        active = plant.progress.active()
        newest: dict = {}
        stamp = time.time_ns()
        for r in active:
            sess.take(keys.state(r), m.encode(plant.state(r, stamp)), newest)
        refused = [r for r in active if r not in newest]
        if refused:
            raise TubeMPCError(f"the controller refused the state of {refused[0]} at step {k}: "
                               f"{sess.last_error}")  # fmt: skip
        batch = sess.plan(newest)
        for _agent, _st, e in batch.errors:
            raise e
        if before is not None:
            before(k, batch)
        answers = batch.step(self.stepper)
        by_agent = {}
        for j, a in answers.items():
            if isinstance(a, Exception):
                raise a
            by_agent[batch.agents[j]] = a
        cmds, diags, _no_command = sess.answer(batch, answers, time.time_ns(),
                                               diag_every=self.diag_every)  # fmt: skip
        for agent, c in cmds:
            plant.inbox.put(keys.cmd(agent), m.encode(c), time.time_ns())
        decided, done = plant.apply(k, active)
        diag_of = dict(diags)
        finals = {r: plant.state(r, time.time_ns(), "done") for r in done}
        return [LoopStep(agent=r, k=k, state=newest[r], answer=by_agent.get(r),
                         command=decided[r][0], diagnostics=diag_of.get(r),
                         decision=decided[r][1], final=finals.get(r))
                for r in active]  # fmt: skip
