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
every message of the run is at hand (:class:`LoopStep`) for a record of it: ``record`` is
called with each message as it is published (the run's announcement, every state, command
and diagnostics), which :func:`recorded` writes into an MCAP file as the recorder service
would (``tubempc simulate --record FILE``: analysis, report and export of an in-process run).

In one process a failure is the caller's to see: a state the controller refuses, a
controller that raises, are raised (the services count and log them instead); a command the
wire refuses (a non-finite input) is no command, and the plant stops the agent, as it would
over the bus.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from ..controllers.fleet import FleetStepper
from ..errors import TubeMPCError
from ..wire import keys
from ..wire import messages as m
from ..wire.recording import RecordingWriter
from .plant import Decision, PlantSteps
from .session import ControllerSession, ControllerStats

__all__ = ["Lockstep", "LoopStep", "Record", "recorded"]

Record = Callable[[str, m.Message, bytes], None]
"""What receives each message a run publishes: ``(key, message, payload)``."""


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
    per step); ``record`` receives every message as it is published (:data:`Record`; the
    diagnostics are then built whatever ``diagnostics`` says); ``design_hash``: the design
    the controllers serve with, which every command names (``""``: none said)."""

    def __init__(self, spec, plants: dict, controllers: dict, *, steps: int | None = None,
                 stepper: FleetStepper | None = None, diagnostics: bool = True,
                 record: Record | None = None, design_hash: str = ""):  # fmt: skip
        self.record = record
        self.diag_every = 1 if diagnostics or record is not None else 1 << 62
        self.plant = PlantSteps(spec, list(plants), spec.steps if steps is None else steps,
                                "lockstep", plants=dict(plants))  # fmt: skip
        self.stats = ControllerStats(design_hash=design_hash)
        self.session = ControllerSession(spec, _no_new_controller, self.stats,
                                         ready_made=controllers)  # fmt: skip
        self.stepper = stepper if stepper is not None else FleetStepper()
        info = self.plant.run_info(time.time_ns())
        self.session.announce(self._published(keys.RUN_INFO, info))
        self._seq: dict[str, int] = {}
        if record is not None:  # what runs, as the plant service says
            self._event("plant", "started", f"{spec.agents_text(len(plants))}, "
                        f"{self.plant.progress.steps} steps, clock lockstep")  # fmt: skip
        if record is not None and controllers:  # who answers, as a controller service says
            ctrl = next(iter(controllers.values()))
            self._event("controller", "started", self.session.started_text(
                ctrl.name, getattr(ctrl, "horizon", None)))  # (its own: N may be given)

    def _event(self, service: str, kind: str, text: str) -> None:
        """A service's :class:`~tubempc.wire.messages.Event`, recorded (its own sequence)."""
        seq = self._seq.get(service, 0)
        self._seq[service] = seq + 1
        self._published(keys.events(service), m.Event(seq=seq, stamp_ns=time.time_ns(),
                                                      service=service, kind=kind, text=text))

    def _published(self, key: str, msg: m.Message) -> bytes:
        """``msg``'s bytes, recorded when a record is kept."""
        payload = m.encode(msg)
        if self.record is not None:
            self.record(key, msg, payload)
        return payload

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
            key = keys.state(r)
            sess.take(key, self._published(key, plant.state(r, stamp)), newest)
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
            key = keys.cmd(agent)
            plant.inbox.put(key, self._published(key, c), time.time_ns())
        for agent, d in diags:  # (after every command, as the controller service puts them)
            if self.record is not None:
                self._published(keys.diag(agent), d)
        decided, done = plant.apply(k, active)
        diag_of = dict(diags)
        finals = {r: plant.state(r, time.time_ns(), "done") for r in done}
        if self.record is not None:
            for r, final in finals.items():
                self._published(keys.state(r), final)
            if not self.running:  # the run's end, as the plant service closes it
                self._event("plant", "finished", json.dumps(plant.counts()))
        return [LoopStep(agent=r, k=k, state=newest[r], answer=by_agent.get(r),
                         command=decided[r][0], diagnostics=diag_of.get(r),
                         decision=decided[r][1], final=finals.get(r))
                for r in active]  # fmt: skip


@contextlib.contextmanager
def recorded(path) -> Iterator[Record | None]:
    """A :data:`Record` writing every message into a new MCAP file at ``path``, as the
    recorder service writes what it hears (each message on its key's channel with its
    schema, logged when published); the file is finished when the block ends, also on an
    error (what was recorded is kept). ``path`` ``None``: no record (``None``). An existing
    file is never overwritten (:class:`~tubempc.errors.RecordingError`)."""
    if path is None:
        yield None
        return
    with RecordingWriter(path) as writer:

        def record(key: str, msg: m.Message, payload: bytes) -> None:
            now = time.time_ns()
            writer.write(key, payload, now, now, msg.seq, schema=msg.SCHEMA)

        yield record
