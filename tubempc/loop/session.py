"""The controller side of the loop, per agent, without a network: which state to answer, when
to start afresh, what to hand the controller, and which wire messages come back.

A :class:`ControllerSession` serves the agents (robots, or any system's) of one controller
process; what a state means and which messages answer it is the run's
:class:`~tubempc.loop.spec.RunSpec` (the robot's ``State``/``Command``, a system's
``SystemState``/``SystemCommand``). The service feeds it
the payloads of a burst (:meth:`take`, into a dict of the newest state per robot), asks it for
the steps to take (:meth:`plan`: a controller per robot, a reset after a gap, the
observation), steps them (alone or as a batch) and turns each answer into its
:class:`~tubempc.wire.messages.Command` and :class:`~tubempc.wire.messages.Diagnostics`
(:meth:`command`, then :meth:`diagnostics`). The rules:

- a payload that does not decode as the run's state, whose robot is not its key's, whose
  ``k`` is outside the run's bounds (:class:`tubempc.loop.admission.StepFilter`), whose reference
  sample is beyond the run's or whose sizes are not the system's
  (:meth:`~tubempc.loop.spec.RunSpec.check_state`) is refused (``invalid_states``,
  ``last_error``);
- a state at ``k = 0, seq = 0`` of a robot already served, unlike its last, starts a new plant
  run: a fresh controller, nothing kept (``resets``; event ``new_run``);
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

import numpy as np

from ..wire import keys
from ..wire import messages as m
from .admission import StepFilter
from .progress import EXTRA_STEPS_FACTOR
from .spec import RunSpec

__all__ = ["ControllerStats", "Step", "ControllerSession", "Burst"]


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
    again after a failed solve: not per step)."""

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
    design_hash: str = ""
    design_source: str = ""



@dataclass(frozen=True, slots=True)
class Step:
    """One state to answer: the robot, its state, its controller, the observation."""

    robot: str
    state: m.Message
    controller: object
    observation: object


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
        self._seqs: dict[str, int] = {}
        self.last_error = ""
        self._events: list[tuple[str, str]] = []

    # ----------------------------------------------------------------------- events
    def drain_events(self) -> list[tuple[str, str]]:
        """``(kind, text)`` of the events since the last call (``new_run``, ``serving``)."""
        out, self._events = self._events, []
        return out

    def refuse(self, key: str, err: Exception) -> None:
        """Count a refused state and keep its reason for the next ``rejected`` report."""
        self.stats.invalid_states += 1
        self.last_error = f"{str(key)[:100]}: {err}"[:500]

    # ----------------------------------------------------------------------- intake
    def _new_run(self, robot: str, st: m.State) -> bool:
        """Is ``st`` the state of a new plant run for a robot already served? A new run
        starts again at k = 0 and seq = 0 (a reordered or delayed state of the same run has
        a lower seq but is not a new run: it is skipped as stale)."""
        prev = self._last_seen.get(robot)
        self._last_seen[robot] = (st.seq, st.stamp_ns)
        if robot not in self.controllers or prev is None:
            return False
        return st.k == 0 and st.seq == 0 and (st.seq, st.stamp_ns) != prev

    def take(self, key: str, payload: bytes, newest: dict) -> None:
        """Decode one state and keep it in ``newest`` (robot -> state) if it is to be
        answered; a refused one is counted (:meth:`refuse`), never raised."""
        try:
            robot = keys.robot_of(key)
            st = m.decode(payload, self.spec.state_type)
            if st.robot != robot:
                raise m.MessageError("robot id does not match the key", "robot")
            verdict = self.gate.classify(robot, st.k)  # the run's bounds on k
            self.spec.check_state(st)  # the reference's length, the system's sizes
        except Exception as e:  # noqa: BLE001 - any bad payload: refused, counted
            self.refuse(key, e)
            return
        self._admit(robot, st, verdict, newest)

    def _admit(self, robot: str, st: m.State, verdict: str, newest: dict) -> None:
        """The rules of :meth:`take` after a state was decoded and checked."""
        if self._new_run(robot, st):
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

    def take_burst(self, items, newest: dict) -> None:
        """:meth:`take` of every ``(key, payload)`` of a burst, in order."""
        for key, payload in items:
            self.take(key, payload, newest)

    def forget(self, robot: str) -> None:
        """Serve ``robot`` afresh, as a restarted controller process would: a new controller,
        a new step track, sequence numbers from 0."""
        self.controllers.pop(robot, None)
        self.gate.forget(robot)
        self._seqs.pop(robot, None)

    # ----------------------------------------------------------------------- steps
    def plan(self, robot: str, st: m.State) -> tuple[Step, bool]:
        """The step for ``robot``'s state: ``(step, first)``, ``first`` when this robot is
        served for the first time (its controller is new: its publishers are to be made)."""
        first = robot not in self.controllers
        ctrl = self._planned(robot, st)
        obs = self.spec.observation(st, ctrl.horizon)
        return Step(robot, st, ctrl, obs), first

    def command(self, step: Step, cmd, stamp_ns: int) -> m.Message:
        """The command of one answer (the next sequence number of its robot). Raises for an
        answer that is an exception or has a non-finite input: no command is sent."""
        if isinstance(cmd, Exception):
            raise cmd
        robot, st = step.robot, step.state
        command = self.spec.command(
            robot, self._seqs[robot], stamp_ns, st, cmd, self.stats.design_hash
        )
        self._seqs[robot] += 1
        return command

    @staticmethod
    def diagnostics(step: Step, cmd, command: m.Message) -> m.Diagnostics:
        """The diagnostics of an answer whose ``command`` was sent (its sequence number and
        time); built after every command of a burst is out, so a failure here costs no
        command."""
        d = cmd.diag  # a tubempc.tube_mpc.StepDiagnostics
        return m.Diagnostics(
            robot=step.robot,
            seq=command.seq,
            stamp_ns=command.stamp_ns,
            k=step.state.k,
            qp_status=d.qp_status or "none",
            qp_iterations=int(d.qp_iterations),
            qp_time_ms=float(d.qp_time_ms),
            tube_time_ms=float(d.tube_time_ms),
            fallback="none" if cmd.status == "ok" else cmd.status,
            tube_support=np.asarray(d.tube_support, float),
            tightened_x_b=np.asarray(d.tightened_x_b, float),
            tightened_u_b=np.asarray(d.tightened_u_b, float),
            nominal_state=np.asarray(d.nominal_state, float).ravel(),
            nominal_plan=np.asarray(d.nominal_plan, float).ravel(),
        )

    # ----------------------------------------------------------------------- bursts
    def plan_burst(self, newest: dict) -> tuple[Burst, list[str]]:
        """:meth:`plan` of every robot of ``newest`` at once: ``(burst, first)``, ``first``
        the robots served for the first time. The reference windows of the whole burst are
        one fancy index into the reference (``Reference.window``'s samples). A robot whose
        planning raised is left out and reported in ``burst.errors``."""
        robots, states, ctrls, first, errors = [], [], [], [], []
        for robot, st in newest.items():
            try:
                if robot not in self.controllers:
                    first.append(robot)
                ctrl = self._planned(robot, st)
            except Exception as e:  # noqa: BLE001 - one robot's failure, not the burst's
                errors.append((robot, st, e))
                continue
            robots.append(robot)
            states.append(st)
            ctrls.append(ctrl)
        H = max((c.horizon for c in ctrls), default=0)
        ref_i = np.array([st.ref_index for st in states], dtype=int).reshape(-1, 1)
        ref = self.spec.ref
        idx = np.minimum(ref_i + np.arange(H + 1), len(ref) - 1)
        burst = Burst(
            robots=robots,
            states=states,
            controllers=ctrls,
            ks=[st.k for st in states],
            ts=[st.t for st in states],
            poses=np.array([st.pose for st in states], float).reshape(-1, 3),
            slips=np.array([st.slip_measured for st in states], float).reshape(-1, 2),
            ref_pose=ref.pose[idx],
            ref_v_r=ref.v_r[idx],
            ref_v_l=ref.v_l[idx],
            errors=errors,
        )
        return burst, first

    def _planned(self, robot: str, st: m.State):
        """The controller of ``robot`` for ``st``, by :meth:`plan`'s rules (without the
        observation)."""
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

    def encode_burst(
        self, burst: Burst, answers, stamp_ns: int, *, diag_every: int = 1
    ) -> tuple[list, list, list]:
        """The wire bytes of a burst's answers (``answers``:
        :class:`tubempc.controllers.fleet.BurstAnswers`): ``(commands, diagnostics,
        errors)``, lists of ``(robot, payload)`` and of ``(robot, k, exception)`` (no command
        for those). The same messages as :meth:`command` and :meth:`diagnostics` answer by
        answer — same sequence numbers, same bytes — encoded a batch at a time; with
        ``diag_every`` = n > 1 only the diagnostics of every n-th command of a robot (its
        sequence number a multiple of n) are built."""
        robots, states = burst.robots, burst.states
        cmds: list = []
        diags: list = []
        errors: list = []
        design_hash = self.stats.design_hash
        pending = []  # (robot, payload) of the diagnostics of the per-robot answers
        for block in answers.blocks:
            Vraw = block.V
            finite = np.isfinite(Vraw).all(axis=1)
            rows = np.flatnonzero(finite)
            for p in np.flatnonzero(~finite):
                j = int(block.index[p])
                errors.append((robots[j], states[j].k, FloatingPointError("non-finite command")))
            if not rows.size:
                continue
            js = block.index[rows].tolist()
            names = [robots[j] for j in js]
            seqs = []
            for r in names:
                q = self._seqs[r]
                self._seqs[r] = q + 1
                seqs.append(q)
            ks = [states[j].k for j in js]
            V = np.clip(Vraw[rows], -m.MAX_SET_POINT, m.MAX_SET_POINT)
            step_time_ms = block.step_time_s * 1e3
            sent = []
            for p, j in enumerate(js):
                r, k = names[p], ks[p]
                try:
                    cmds.append((r, m.encode(m.Command(
                        robot=r, seq=seqs[p], stamp_ns=stamp_ns, k=k, V=V[p], u=block.u[rows[p]],
                        e=block.e[rows[p]], status="ok", step_time_ms=step_time_ms,
                        design_hash=design_hash, run=states[j].run,
                    ))))  # fmt: skip
                except m.MessageError as exc:
                    errors.append((r, k, exc))
                    continue
                if seqs[p] % diag_every == 0:
                    sent.append(p)
            for p in sent:
                i = rows[p]
                try:
                    diags.append((names[p], m.encode(m.Diagnostics(
                        robot=names[p], seq=seqs[p], stamp_ns=stamp_ns, k=ks[p],
                        qp_status="solved", qp_iterations=int(block.qp_iterations[i]),
                        qp_time_ms=float(block.qp_time_ms[i]),
                        tube_time_ms=float(block.tube_time_ms), fallback="none",
                        tube_support=block.tube_support[i], tightened_x_b=block.tightened_x_b[i],
                        tightened_u_b=block.tightened_u_b[i],
                        nominal_state=block.nominal_state[i], nominal_plan=block.nominal_plan[i],
                    ))))  # fmt: skip
                except m.MessageError as exc:
                    errors.append((names[p], ks[p], exc))
        for j, cmd in sorted(answers.results.items()):
            step = Step(robots[j], states[j], burst.controllers[j], None)
            try:
                command = self.command(step, cmd, stamp_ns)
                cmds.append((step.robot, m.encode(command)))
            except Exception as e:  # noqa: BLE001 - no command for this robot
                errors.append((step.robot, step.state.k, e))
                continue
            if command.seq % diag_every == 0:
                try:
                    pending.append((step.robot, m.encode(self.diagnostics(step, cmd, command))))
                except Exception as e:  # noqa: BLE001 - the command is out; only this is lost
                    errors.append((step.robot, step.state.k, e))
        diags += pending
        return cmds, diags, errors


@dataclass(slots=True)
class Burst:
    """The robots of one burst, planned (:meth:`ControllerSession.plan_burst`): row ``j``
    of every column is ``robots[j]``; ``ref_*`` their reference windows over the longest
    horizon served; ``errors``: ``(robot, state, exception)`` of those whose planning
    raised (left out)."""

    robots: list
    states: list
    controllers: list
    ks: list
    ts: list
    poses: np.ndarray
    slips: np.ndarray
    ref_pose: np.ndarray
    ref_v_r: np.ndarray
    ref_v_l: np.ndarray
    errors: list
