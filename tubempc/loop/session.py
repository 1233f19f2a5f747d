"""The controller side of the loop, per agent, without a network: which state to answer, when
to start afresh, what to hand the controller, and which wire messages come back.

A :class:`ControllerSession` serves the agents (robots, or any system's) of one controller
process; what a state means and which messages answer it is the run's
:class:`~tubempc.loop.spec.RunSpec` (the robot's ``State``/``Command``, a system's
``SystemState``/``SystemCommand``). One path for every kind and every size — a single agent is
a batch of one: the service feeds it the payloads that came together (:meth:`take`, into a
dict of the newest state per agent), asks it for the batch to step (:meth:`plan`: a
controller per agent, a reset after a gap), steps it (:meth:`Batch.step`: a
:class:`tubempc.controllers.fleet.FleetStepper` batches what it can, the rest alone) and turns
every answer into its :class:`~tubempc.wire.messages.Command` and
:class:`~tubempc.wire.messages.Diagnostics` (:meth:`answer`). The rerun of ``replay --check``
(the recorded states fed again) goes the same way. The rules:

- a payload that does not decode as the run's state, whose robot is not its key's, whose
  ``k`` is outside the run's bounds (:class:`tubempc.loop.admission.StepFilter`), whose reference
  sample is beyond the run's or whose sizes are not the system's
  (:meth:`~tubempc.loop.spec.RunSpec.check_state`) is refused (``invalid_states``,
  ``last_error``);
- each agent's states are bound to one plant run, by the run nonce they carry (``State.run``):
  the first run seen, or, once the plant announced its run (a ``RunInfo`` handed to
  :meth:`announce`), an announced one. A state of another run is refused before it touches
  the step (``foreign_states``; one ``conflict`` event per agent and run): a stale simulator
  or a second process holding the plant's credentials cannot move the step. A plant that
  restarts announces a new run (a new nonce) for the same description: its agents' states
  then start afresh, a fresh controller, nothing kept (``resets``; event ``new_run``). The
  announcement and the states travel apart (another priority, another subscription), so
  a new run's first state may come before it: the newest state of a run never announced is
  held (one per agent, counted foreign) and taken once that run is announced
  (``released_states``: the restarted plant's first step is answered, not lost); it is
  foreign for good — its ``conflict`` event then — once a state of the agent's own run, or
  of yet another run, comes after it. Only a
  state that carries no nonce (a plant of wire version 1, or one of one's own that sets none)
  starts a new run by ``k = 0, seq = 0``, unlike its last;
- a duplicate, reordered or delayed state is skipped (``skipped_states``), as is all but the
  newest state of a robot in one burst; a ``done`` state is not answered;
- a step that does not follow the last one answered re-initialises the controller's nominal
  state (``resets``);
- commands and diagnostics share one sequence per robot; the robot's set-points are clipped
  to the wire's bound, a non-finite input is an error (no command).

The service logs :meth:`drain_events` and counts in the same :class:`ControllerStats`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from ..wire import keys
from ..wire import messages as m
from ..wire.messages import floats as _floats
from .admission import StepFilter
from .progress import EXTRA_STEPS_FACTOR
from .spec import RunSpec

__all__ = ["ControllerStats", "ControllerSession", "Batch", "MAX_RUNS"]

MAX_RUNS = 64
"""Run announcements a controller remembers (the oldest forgotten first)."""
MAX_CONFLICTS = 1000
"""``conflict`` events a controller raises for states of foreign runs (then only counted)."""
MAX_HELD = 10_000
"""Agents whose state of a run not yet announced a controller holds (beyond: refused)."""


class _Foreign(Exception):
    """A state of a run its agent is not bound to."""

    def __init__(self, run: str, bound: str | None):
        super().__init__(run)
        self.run, self.bound = run, bound


@dataclass
class ControllerStats:
    """What one controller run did. ``invalid_states`` / ``invalid_design_info``: payloads
    refused by validation (each counted, logged, reported in a ``rejected`` Event);
    ``skipped_states``: valid states not answered (duplicated, reordered, or superseded by a
    newer one of the same robot); ``resets``: nominal states re-initialised after a gap, or
    fresh controllers built for a robot whose plant started a new run (its ``k`` and ``seq``
    back at 0); ``plant_lost``: plant liveliness tokens seen going away;
    ``robots_started``: per-robot controllers created (new, so a restarted process starts
    every robot afresh); ``errors``: steps that raised (logged, no command sent);
    ``batches`` / ``batched_steps``: fleet batches stepped and the robot steps in them;
    ``solver_setups``: PIQP set-ups of their stacks (done when the fleet is known or grows, and
    again after a failed solve: not per step); ``foreign_states``: valid states of a run
    other than the one their agent is bound to (refused); ``run_announcements`` /
    ``refused_announcements``: RunInfo taken (a run this controller may serve) or refused (it
    describes another run, or carries no nonce); ``released_states``: foreign states held
    for a run not yet announced, taken when it was (a restarted plant's first states);
    ``dropped_samples``: samples the service's bounded intake dropped (a flood past its
    bounds, :class:`tubempc.loop.intake.Intake`)."""

    commands: int = 0
    invalid_states: int = 0
    invalid_design_info: int = 0
    skipped_states: int = 0
    resets: int = 0
    robots_started: int = 0
    errors: int = 0
    batches: int = 0
    batched_steps: int = 0
    solver_setups: int = 0
    rejected_events: int = 0
    bad_design_replies: int = 0
    plant_lost: int = 0
    foreign_states: int = 0
    run_announcements: int = 0
    refused_announcements: int = 0
    released_states: int = 0
    dropped_samples: int = 0
    design_hash: str = ""
    design_source: str = ""



class ControllerSession:
    """The per-robot rules of a controller process (see the module docstring).

    ``spec`` is the run's :class:`~tubempc.loop.spec.RunSpec` (its states, observations and
    commands); ``make_controller()`` builds one robot's controller; ``ready_made`` maps robots
    of a known fleet to controllers built ahead.
    """

    def __init__(self, spec: RunSpec, make_controller, stats: ControllerStats, *,
                 ready_made=None):  # fmt: skip
        self.spec = spec
        self._make = make_controller
        self.stats = stats
        self.ready_made = dict(ready_made or {})
        # (a run re-timed after outages lasts at most EXTRA_STEPS_FACTOR times its steps)
        self.gate = StepFilter(max_k=EXTRA_STEPS_FACTOR * (spec.steps + 1))
        self.controllers: dict = {}
        self._last_seen: dict[str, tuple[int, int]] = {}
        self._runs: dict[str, str] = {}  # agent -> the run nonce its states are bound to
        self._announced: dict[str, int] = {}  # run nonce -> order of its announcement
        self._conflicts: set[tuple[str, str]] = set()  # (agent, run) already reported
        # agent -> (run, key, payload): its newest state of a run not announced (yet)
        self._held: dict[str, tuple[str, str, bytes]] = {}
        self._description = json.dumps(spec.describe(), sort_keys=True)
        self._seqs: dict[str, int] = {}
        self.last_error = ""
        self._events: list[tuple[str, str]] = []

    # ----------------------------------------------------------------------- events
    def started_text(self, controller: str, horizon: int | None = None) -> str:
        """The text of the controller's ``started`` Event: what it serves with (the analysis
        and ``replay --check`` read it); ``horizon`` its controllers' own (the run's by
        default), 0 for a controller without a design."""
        spec, stats = self.spec, self.stats
        horizon = spec.horizon if horizon is None else int(horizon)
        return json.dumps({
            "controller": controller, "design_hash": stats.design_hash,
            "design_source": stats.design_source,
            "horizon": horizon if spec.needs_design(controller) else 0, "kind": spec.kind,
        })  # fmt: skip

    def drain_events(self) -> list[tuple[str, str]]:
        """``(kind, text)`` of the events since the last call (``new_run``, ``serving``)."""
        out, self._events = self._events, []
        return out

    def refuse(self, key: str, err: Exception) -> None:
        """Count a refused state and keep its reason for the next ``rejected`` report."""
        self.stats.invalid_states += 1
        self.last_error = f"{str(key)[:100]}: {err}"[:500]

    # ----------------------------------------------------------------------- intake
    def announce(self, payload: bytes, newest: dict | None = None) -> bool:
        """A plant's announcement (``RunInfo``) heard: its nonce is a run the agents may be
        bound to, if it describes this very run. Returns whether it was taken; a payload that
        does not decode, has no nonce or describes another run is refused (counted,
        ``last_error``), never raised. The states held for that run are taken now, into
        ``newest`` (the batch being gathered, as :meth:`take` would)."""
        try:
            info = m.decode(payload, m.RunInfo)
            if not info.run:
                raise m.MessageError("no run nonce: cannot bind states to it", "run")
            if json.dumps(info.scenario, sort_keys=True) != self._description:
                raise m.MessageError("describes another run than this controller's", "scenario")
        except Exception as e:  # noqa: BLE001 - any bad announcement: refused, counted
            self.stats.refused_announcements += 1
            self.last_error = f"{keys.RUN_INFO}: {e}"[:500]
            return False
        if info.run not in self._announced:
            if len(self._announced) >= MAX_RUNS:  # the oldest announcement is forgotten
                self._announced.pop(next(iter(self._announced)))
            self._announced[info.run] = self.stats.run_announcements
            self.stats.run_announcements += 1
        waiting = [(a, held) for a, held in self._held.items() if held[0] == info.run]
        for agent, (_, key, state) in waiting:
            del self._held[agent]
            self.stats.released_states += 1
            if newest is not None:
                self.take(key, state, newest)
        return True

    def _bind(self, robot: str, st: m.State) -> bool:
        """The run rule (module docstring): True when ``st`` starts a new run of an agent
        already served; raises :class:`_Foreign` for a state of a run it is not bound to."""
        run = st.run
        if not run:  # no nonce (wire version 1, a plant of one's own): k = 0, seq = 0
            return self._new_run_unbound(robot, st)
        bound = self._runs.get(robot)
        if bound == run:
            return False
        order = self._announced.get(run)
        if bound is None and (order is not None or not self._announced):
            self._runs[robot] = run  # the first run seen (announced, if any was)
            return False
        if bound is not None and order is not None and order > self._announced.get(bound, -1):
            self._runs[robot] = run  # a run announced after the one served: a restart
            return robot in self.controllers
        raise _Foreign(run, bound)

    def _new_run_unbound(self, robot: str, st: m.State) -> bool:
        """Is ``st`` (a state without a run nonce) the state of a new plant run for a robot
        already served? A new run starts again at k = 0 and seq = 0 (a reordered or delayed
        state of the same run has a lower seq but is not a new run: it is skipped as
        stale)."""
        prev = self._last_seen.get(robot)
        self._last_seen[robot] = (st.seq, st.stamp_ns)
        if robot not in self.controllers or prev is None:
            return False
        return st.k == 0 and st.seq == 0 and (st.seq, st.stamp_ns) != prev

    def waiting(self) -> set[str]:
        """The runs whose states are held for their announcement (the service asks the plant
        for it when it does not come: a ``RunInfo`` may be dropped on the way)."""
        return {run for run, _, _ in self._held.values()}

    def _hold_or_refuse(self, robot: str, err: _Foreign, key: str, payload: bytes) -> None:
        """A state of a run its agent is not bound to: counted foreign; held if its run was
        never announced (its announcement may be on its way), else refused for good."""
        self.stats.foreign_states += 1
        self.last_error = f"{keys.state(robot)}: a state of run {err.run!r}, not of run " \
                          f"{err.bound!r}"[:500]  # fmt: skip
        if err.run in self._announced:
            self._conflict(robot, err.run, err.bound)
            return
        held = self._held.get(robot)
        if held is not None and held[0] != err.run:  # yet another run: that one was foreign
            self._conflict(robot, held[0], err.bound)
        if held is not None or len(self._held) < MAX_HELD:
            self._held[robot] = (err.run, key, payload)
        else:
            self._conflict(robot, err.run, err.bound)

    def _conflict(self, robot: str, run: str, bound: str | None) -> None:
        """One ``conflict`` event per agent and foreign run (at most :data:`MAX_CONFLICTS`)."""
        if (robot, run) not in self._conflicts and len(self._conflicts) < MAX_CONFLICTS:
            self._conflicts.add((robot, run))
            self._events.append(("conflict", json.dumps(
                {"robot": robot, "run": run, "bound": bound,
                 "what": "states of another run than the one served: refused"})))  # fmt: skip

    def take(self, key: str, payload: bytes, newest: dict) -> None:
        """Decode one state and keep it in ``newest`` (robot -> state) if it is to be
        answered; a refused one is counted (:meth:`refuse`), never raised."""
        try:
            robot = keys.robot_of(key)
            st = m.decode(payload, self.spec.state_type)
            if st.robot != robot:
                raise m.MessageError("robot id does not match the key", "robot")
            new_run = self._bind(robot, st)  # before the step rule: another run's state
            # never moves this one's step
            verdict = self.gate.classify(robot, st.k) if not new_run else "new"
            self.spec.check_state(st)  # the reference's length, the system's sizes
        except _Foreign as e:
            self._hold_or_refuse(robot, e, key, payload)
            return
        except Exception as e:  # noqa: BLE001 - any bad payload: refused, counted
            self.refuse(key, e)
            return
        if robot in self._held:  # its own run goes on: the held state was foreign
            run, _, _ = self._held.pop(robot)
            self._conflict(robot, run, self._runs.get(robot))
        self._admit(robot, st, verdict, newest, new_run)

    def _admit(self, robot: str, st: m.State, verdict: str, newest: dict,
               new_run: bool) -> None:  # fmt: skip
        """The rules of :meth:`take` after a state was decoded and checked."""
        if new_run:
            # A new plant run restarts at k = 0: nothing of the old one is kept.
            self.gate.forget(robot)
            newest.pop(robot, None)
            self.controllers[robot] = self._make()
            self.stats.resets += 1
            self._events.append(
                ("new_run", json.dumps({"robot": robot, "k": st.k, "seq": st.seq}))
            )
            verdict = "new"
        if st.status == "done":
            return
        if verdict == "old":
            self.stats.skipped_states += 1  # duplicate or reordered
            return
        if robot in newest:
            self.stats.skipped_states += 1
        if robot not in newest or st.k > newest[robot].k:
            newest[robot] = st

    def forget(self, robot: str) -> None:
        """Serve ``robot`` afresh, as a restarted controller process would: a new controller,
        a new step track, sequence numbers from 0."""
        self.controllers.pop(robot, None)
        self.gate.forget(robot)
        self._seqs.pop(robot, None)
        self._runs.pop(robot, None)
        self._last_seen.pop(robot, None)

    # ----------------------------------------------------------------------- steps
    def plan(self, newest: dict) -> Batch:
        """The steps for the states of ``newest`` (agent -> state): a :class:`Batch` of their
        controllers, by the rules of the module docstring (a controller per agent, a reset
        after a gap). An agent whose planning raised is left out and reported in
        ``batch.errors``; ``batch.first`` are the agents served for the first time (their
        publishers are to be made)."""
        agents, states, ctrls, first, errors = [], [], [], [], []
        for agent, st in newest.items():
            try:
                if agent not in self.controllers:
                    first.append(agent)
                ctrl = self._planned(agent, st)
            except Exception as e:  # noqa: BLE001 - one agent's failure, not the batch's
                errors.append((agent, st, e))
                continue
            agents.append(agent)
            states.append(st)
            ctrls.append(ctrl)
        return Batch(self.spec, agents, states, ctrls, first, errors)

    def _planned(self, robot: str, st: m.State):
        """The controller of ``robot`` for ``st``, by :meth:`plan`'s rules."""
        if robot not in self.controllers:  # a new nominal state: nothing carried over
            self.controllers[robot] = self.ready_made.pop(robot, None) or self._make()
            self._seqs[robot] = 0
            self.stats.robots_started += 1
            self._events.append(("serving", json.dumps({"robot": robot, "k": st.k})))
        ctrl = self.controllers[robot]
        previous = self.gate.answered(robot, st.k)
        if previous is not None and st.k != previous + 1:
            ctrl.reset()  # a gap: the nominal state no longer follows
            self.stats.resets += 1
        return ctrl

    def command(self, agent: str, st, answer, stamp_ns: int) -> m.Message:
        """The command of one answer (the next sequence number of its agent). Raises for an
        answer that is an exception or has a non-finite input: no command is sent."""
        if isinstance(answer, Exception):
            raise answer
        command = self.spec.command(
            agent, self._seqs[agent], stamp_ns, st, answer, self.stats.design_hash
        )
        self._seqs[agent] += 1
        return command

    @staticmethod
    def diagnostics(agent: str, st, answer, command: m.Message) -> m.Diagnostics:
        """The diagnostics of an answer whose ``command`` was sent (its sequence number and
        time)."""
        d = answer.diag  # a tubempc.tube_mpc.StepDiagnostics
        return m.Diagnostics(
            robot=agent,
            seq=command.seq,
            stamp_ns=command.stamp_ns,
            k=st.k,
            qp_status=d.qp_status or "none",
            qp_iterations=int(d.qp_iterations),
            qp_time_ms=float(d.qp_time_ms),
            tube_time_ms=float(d.tube_time_ms),
            fallback="none" if answer.status == "ok" else answer.status,
            tube_support=_floats(d.tube_support),
            tightened_x_b=_floats(d.tightened_x_b),
            tightened_u_b=_floats(d.tightened_u_b),
            nominal_state=_floats(d.nominal_state),
            nominal_plan=_floats(d.nominal_plan),
        )

    def answer(
        self, batch: Batch, answers, stamp_ns: int, *, diag_every: int = 1
    ) -> tuple[list, list, list]:
        """The wire messages of a batch's answers (``answers``:
        :class:`tubempc.controllers.fleet.Answers`): ``(commands, diagnostics, errors)``,
        lists of ``(agent, message)`` and of ``(agent, k, exception)`` (no command for those;
        a failure of the diagnostics costs only them). Commands and diagnostics share one
        sequence per agent; with ``diag_every`` = n > 1 only the diagnostics of every n-th
        command of an agent (its sequence number a multiple of n) are built."""
        agents, states = batch.agents, batch.states
        cmds: list = []
        diags: list = []
        errors: list = []
        for j, ans in answers.items():
            agent, st = agents[j], states[j]
            try:
                command = self.command(agent, st, ans, stamp_ns)
            except Exception as e:  # noqa: BLE001 - no command for this agent
                errors.append((agent, st.k, e))
                continue
            cmds.append((agent, command))
            if command.seq % diag_every == 0:
                try:
                    diags.append((agent, self.diagnostics(agent, st, ans, command)))
                except Exception as e:  # noqa: BLE001 - the command is out; only this is lost
                    errors.append((agent, st.k, e))
        return cmds, diags, errors


class Batch:
    """The agents of one batch, planned (:meth:`ControllerSession.plan`): row ``j`` is
    ``agents[j]``, its state ``states[j]``, its controller ``controllers[j]``;
    ``observations[j]`` what that controller sees (built when asked: an agent stepped in a
    batch needs none), :meth:`inputs` the batch form of every row (the kind's
    :meth:`~tubempc.loop.spec.RunSpec.inputs`: for the robot one fancy index into the
    reference). ``first``: agents served for the first time; ``errors``: ``(agent, state,
    exception)`` of those whose planning raised (left out)."""

    __slots__ = ("spec", "agents", "states", "controllers", "first", "errors", "observations")

    def __init__(self, spec: RunSpec, agents, states, controllers, first, errors):
        self.spec = spec
        self.agents, self.states, self.controllers = agents, states, controllers
        self.first, self.errors = first, errors
        self.observations = _Observations(self)

    def __len__(self) -> int:
        return len(self.agents)

    def inputs(self):
        """The kind's batch form of every row (over the longest horizon served)."""
        H = max((c.horizon for c in self.controllers), default=0)
        return self.spec.inputs(self.states, H)

    def step(self, stepper):
        """Step the batch with ``stepper`` (a :class:`tubempc.controllers.fleet.FleetStepper`):
        its :class:`~tubempc.controllers.fleet.Answers`."""
        return stepper.step(self.controllers, self.observations, self.inputs)


class _Observations:
    """``batch.observations[j]``: the kind's observation of row ``j``, built when asked."""

    __slots__ = ("_b",)

    def __init__(self, batch: Batch):
        self._b = batch

    def __len__(self) -> int:
        return len(self._b.agents)

    def __getitem__(self, j: int):
        b = self._b
        return b.spec.observation(b.states[j], b.controllers[j].horizon)
